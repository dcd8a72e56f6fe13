"""Where a slow plan's time went: the slow-plan log (``mu-service --log-slow-ms MS``).

A plan that takes at least ``MS`` milliseconds from arrival to reply is logged at
WARNING with its parts: the time queued before a worker took it, the time it waited
for a map version's factorization, the fields it solved (or waited for another
request's solve of), and why it climbed more than one field (a path blocked since,
costs risen since, a field beyond the staleness bounds, an older field that does not
reach the start).  Cached plans answered on Zenoh's callback thread are logged with
their queue time only (they solve nothing).

The trace of the plan a thread is working on is thread-local (:func:`active`), so
that :meth:`mu_service.slot.MapSlot.wait_ready` records its waits without a change of
signature.
"""

from __future__ import annotations

import logging
import threading

__all__ = ["PlanTrace", "active", "begin", "end"]

log = logging.getLogger("mu_service")

_local = threading.local()


class PlanTrace:
    """The parts of one plan's time (milliseconds) and its retries."""

    __slots__ = ("factor_wait_ms", "factor_waits", "field_ms", "fields_solved", "fields_joined",
                 "retries", "queued_ms", "outcome", "version", "field_version")

    def __init__(self) -> None:
        self.factor_wait_ms = 0.0
        self.factor_waits = 0
        self.field_ms = 0.0
        self.fields_solved = 0
        self.fields_joined = 0
        self.retries: list[str] = []
        self.queued_ms = 0.0
        self.outcome = "OK"
        self.version: int | None = None
        self.field_version: int | None = None

    def waited(self, ms: float) -> None:
        """A wait for a version's factorization."""
        self.factor_wait_ms += ms
        self.factor_waits += 1

    def field(self, ms: float, solved: bool) -> None:
        """A field not found in the cache: solved here, or another request's awaited."""
        self.field_ms += ms
        if solved:
            self.fields_solved += 1
        else:
            self.fields_joined += 1

    def describe(self, total_ms: float) -> str:
        parts = [f"{total_ms:.1f} ms", f"queued {self.queued_ms:.1f} ms"]
        if self.factor_waits:
            parts.append(f"waited {self.factor_wait_ms:.1f} ms for factorizations ({self.factor_waits})")
        if self.fields_solved or self.fields_joined:
            parts.append(f"fields {self.field_ms:.1f} ms ({self.fields_solved} solved, "
                         f"{self.fields_joined} awaited)")
        if self.retries:
            parts.append("retried: " + "; ".join(self.retries))
        if self.version is not None:
            parts.append(f"version {self.version}, field version {self.field_version}")
        parts.append(self.outcome)
        return ", ".join(parts)


def begin() -> PlanTrace:
    """A new trace for the plan this thread starts."""
    trace = PlanTrace()
    _local.trace = trace
    return trace


def end() -> None:
    _local.trace = None


def active() -> PlanTrace | None:
    """The trace of the plan this thread is working on, if any."""
    return getattr(_local, "trace", None)
