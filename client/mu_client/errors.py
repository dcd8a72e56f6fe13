"""Typed exceptions of the client.

The hierarchy::

    MuError
    ├── PlanError                  the service answered with an ErrorReply
    │   ├── UnknownError           UNKNOWN (0)
    │   ├── InvalidRequest         INVALID_REQUEST (1)
    │   ├── UnknownMap             UNKNOWN_MAP (2)
    │   ├── StartOutsideMap        START_OUTSIDE_MAP (3)
    │   ├── GoalOutsideMap         GOAL_OUTSIDE_MAP (4)
    │   ├── StartOccupied          START_OCCUPIED (5)
    │   ├── GoalOccupied           GOAL_OCCUPIED (6)
    │   ├── NoValidPath            NO_VALID_PATH (7)
    │   ├── Timeout                TIMEOUT (8): the *service's* deadline passed
    │   ├── Overloaded             OVERLOADED (9)
    │   ├── StaleVersion           STALE_VERSION (10)
    │   └── MemoryBudgetExceeded   MEMORY_BUDGET_EXCEEDED (11)
    ├── TransportError             no usable answer came back over Zenoh
    │   ├── NoService              no service answered (none running, or it vanished)
    │   ├── ZenohError             Zenoh itself failed (session, config, bad reply)
    │   └── QueryTimeout           the query got no reply within the client's timeout
    └── ClientClosed               the client was used after ``close()``

Every :class:`PlanError` carries the wire ``code`` (a :class:`mu_schemas.ErrorCode`), the
service's ``message`` and ``details``, and the decoded :class:`mu_schemas.ErrorReply`
as ``reply``.  :func:`error_for_code` maps a code to its class; unknown future codes
map to :class:`PlanError` itself.

A :class:`TransportError` carries ``sent``: False when the query was never delivered to
any service (so retrying, even an update, cannot apply anything twice); True when it
was sent and its outcome is unknown.
"""

from __future__ import annotations

from typing import Any

from mu_schemas import ErrorCode, ErrorReply

__all__ = [
    "MuError",
    "PlanError",
    "UnknownError",
    "InvalidRequest",
    "UnknownMap",
    "StartOutsideMap",
    "GoalOutsideMap",
    "StartOccupied",
    "GoalOccupied",
    "NoValidPath",
    "Timeout",
    "Overloaded",
    "StaleVersion",
    "MemoryBudgetExceeded",
    "TransportError",
    "NoService",
    "ZenohError",
    "QueryTimeout",
    "ClientClosed",
    "ERROR_CLASSES",
    "known_code",
    "error_for_code",
    "error_from_reply",
]


class MuError(Exception):
    """Base of every exception raised by :mod:`mu_client`."""


class PlanError(MuError):
    """The service answered with an :class:`mu_schemas.ErrorReply`."""

    #: The wire code of this class (overridden by each subclass).
    code: ErrorCode = ErrorCode.UNKNOWN

    def __init__(self, message: str, *, code: ErrorCode | None = None,
                 details: dict[str, Any] | None = None, reply: ErrorReply | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code
        self.message = message
        self.details: dict[str, Any] = dict(details or {})
        self.reply = reply

    @property
    def name(self) -> str:
        """The code's name, e.g. ``"NO_VALID_PATH"``."""
        return self.code.name

    @property
    def version(self) -> int | None:
        """The map version the failure refers to, when the service gave one."""
        return None if self.reply is None else self.reply.version

    def __str__(self) -> str:
        return f"{self.code.name}: {self.message}"


class UnknownError(PlanError):
    """UNKNOWN: an internal error of the service."""

    code = ErrorCode.UNKNOWN


class InvalidRequest(PlanError):
    """INVALID_REQUEST: malformed, wrong types, or beyond a limit."""

    code = ErrorCode.INVALID_REQUEST


class UnknownMap(PlanError):
    """UNKNOWN_MAP: no map of that name is served."""

    code = ErrorCode.UNKNOWN_MAP


class StartOutsideMap(PlanError):
    """START_OUTSIDE_MAP."""

    code = ErrorCode.START_OUTSIDE_MAP


class GoalOutsideMap(PlanError):
    """GOAL_OUTSIDE_MAP."""

    code = ErrorCode.GOAL_OUTSIDE_MAP


class StartOccupied(PlanError):
    """START_OCCUPIED."""

    code = ErrorCode.START_OCCUPIED


class GoalOccupied(PlanError):
    """GOAL_OCCUPIED."""

    code = ErrorCode.GOAL_OCCUPIED


class NoValidPath(PlanError):
    """NO_VALID_PATH: start and goal are not connected through free space."""

    code = ErrorCode.NO_VALID_PATH


class Timeout(PlanError):
    """TIMEOUT: the request's deadline passed inside the service."""

    code = ErrorCode.TIMEOUT


class Overloaded(PlanError):
    """OVERLOADED: the service's queue was full; retry later."""

    code = ErrorCode.OVERLOADED


class StaleVersion(PlanError):
    """STALE_VERSION: a ``min_version`` or ``base_version`` did not hold."""

    code = ErrorCode.STALE_VERSION


class MemoryBudgetExceeded(PlanError):
    """MEMORY_BUDGET_EXCEEDED: what the request needs (e.g. a footprint variant's
    factorization) does not fit the service's memory budget; ``details`` carries
    ``estimate_bytes`` and ``budget_bytes``."""

    code = ErrorCode.MEMORY_BUDGET_EXCEEDED


class TransportError(MuError):
    """No usable answer came back over Zenoh."""

    def __init__(self, message: str, *, key: str | None = None, sent: bool = True) -> None:
        super().__init__(message)
        self.message = message
        #: The key expression of the query, when there was one.
        self.key = key
        #: False when the query reached no service at all (safe to retry anything).
        self.sent = sent


class NoService(TransportError):
    """No service answered: none is running or reachable, or it went away mid-query."""


class ZenohError(TransportError):
    """Zenoh failed: opening the session, sending, or an undecodable reply."""


class QueryTimeout(TransportError):
    """The query got no reply within the client-side timeout."""


class ClientClosed(MuError):
    """The client was used after ``close()``."""


#: ErrorCode -> exception class.
ERROR_CLASSES: dict[ErrorCode, type[PlanError]] = {
    cls.code: cls
    for cls in (UnknownError, InvalidRequest, UnknownMap, StartOutsideMap, GoalOutsideMap,
                StartOccupied, GoalOccupied, NoValidPath, Timeout, Overloaded, StaleVersion,
                MemoryBudgetExceeded)
}


def known_code(code: int) -> ErrorCode | None:
    """The :class:`ErrorCode` of a wire value, or None for a code this client lacks."""
    member = ErrorCode._value2member_map_.get(int(code))
    return member if isinstance(member, ErrorCode) else None


def error_for_code(code: int) -> type[PlanError]:
    """The exception class of a wire code (:class:`PlanError` for a code this client lacks)."""
    member = known_code(code)
    return PlanError if member is None else ERROR_CLASSES.get(member, PlanError)


def error_from_reply(reply: ErrorReply) -> PlanError:
    """The typed exception of a decoded :class:`mu_schemas.ErrorReply`."""
    cls = error_for_code(int(reply.code))
    return cls(reply.message, code=known_code(int(reply.code)), details=reply.details, reply=reply)
