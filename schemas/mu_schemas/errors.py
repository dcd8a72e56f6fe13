"""Wire error codes, in the style of Nav2's ``ComputePathToPose`` action.

The numeric values are part of the protocol and never change; new codes are only
ever appended.  Each code carries a short English phrase (``ErrorCode.X.phrase``),
like an HTTP status.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["ErrorCode"]


class ErrorCode(IntEnum):
    """Error codes carried by :class:`mu_schemas.ErrorReply` (``code`` field)."""

    phrase: str

    def __new__(cls, value: int, phrase: str) -> "ErrorCode":
        obj = int.__new__(cls, value)
        obj._value_ = value
        obj.phrase = phrase
        return obj

    UNKNOWN = (0, "unknown or internal error")
    INVALID_REQUEST = (1, "the request is malformed, has wrong types, or breaks a limit")
    UNKNOWN_MAP = (2, "no map of that name is served")
    START_OUTSIDE_MAP = (3, "the start lies outside the map")
    GOAL_OUTSIDE_MAP = (4, "the goal lies outside the map")
    START_OCCUPIED = (5, "the start cell is occupied")
    GOAL_OCCUPIED = (6, "the goal cell is occupied")
    NO_VALID_PATH = (7, "no collision-free path joins start and goal")
    TIMEOUT = (8, "the request's deadline passed before it could be answered")
    OVERLOADED = (9, "the service's request queue is full; retry later")
    STALE_VERSION = (10, "the map version does not match the one the request requires")
    MEMORY_BUDGET_EXCEEDED = (11, "what the request needs does not fit the service's memory budget")

    @classmethod
    def from_name(cls, name: str) -> "ErrorCode":
        """The code named ``name`` (e.g. a core exception's ``.code``); UNKNOWN if none."""
        try:
            return cls[name]
        except KeyError:
            return cls.UNKNOWN
