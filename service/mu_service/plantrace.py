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
signature.  The log itself is rate-limited (:class:`SlowLog`: at most ``per_s`` lines a
second, then one line saying how many were left out), so that a flood of slow plans
cannot flood the service's log.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

__all__ = ["PlanTrace", "SlowLog", "active", "begin", "end"]

log = logging.getLogger("mu_service")

_local = threading.local()


class PlanTrace:
    """The parts of one plan's time (milliseconds) and its retries."""

    __slots__ = ("factor_wait_ms", "factor_waits", "field_ms", "fields_solved", "fields_joined",
                 "fields_lazy", "retries", "queued_ms", "outcome", "version", "field_version")

    def __init__(self) -> None:
        self.factor_wait_ms = 0.0
        self.factor_waits = 0
        self.field_ms = 0.0
        self.fields_solved = 0
        self.fields_joined = 0
        #: of the solved ones, those solved lazily (along the path only)
        self.fields_lazy = 0
        self.retries: list[str] = []
        self.queued_ms = 0.0
        self.outcome = "OK"
        self.version: int | None = None
        self.field_version: int | None = None

    def waited(self, ms: float) -> None:
        """A wait for a version's factorization."""
        self.factor_wait_ms += ms
        self.factor_waits += 1

    def field(self, ms: float, solved: bool, lazy: bool = False) -> None:
        """A field not found in the cache: solved here (``lazy``: along the path only,
        the time then its start; the ascent solves the rest), or another request's
        awaited."""
        self.field_ms += ms
        if solved:
            self.fields_solved += 1
            self.fields_lazy += int(lazy)
        else:
            self.fields_joined += 1

    def describe(self, total_ms: float) -> str:
        parts = [f"{total_ms:.1f} ms", f"queued {self.queued_ms:.1f} ms"]
        if self.factor_waits:
            parts.append(f"waited {self.factor_wait_ms:.1f} ms for factorizations ({self.factor_waits})")
        if self.fields_solved or self.fields_joined:
            lazy = f", {self.fields_lazy} of them lazily" if self.fields_lazy else ""
            parts.append(f"fields {self.field_ms:.1f} ms ({self.fields_solved} solved{lazy}, "
                         f"{self.fields_joined} awaited)")
        if self.retries:
            parts.append("retried: " + "; ".join(self.retries))
        if self.version is not None:
            parts.append(f"version {self.version}, field version {self.field_version}")
        parts.append(self.outcome)
        return ", ".join(parts)


class SlowLog:
    """The slow-plan log lines, at most ``per_s`` a second (WARNING, logger ``mu_service``)."""

    def __init__(self, threshold_ms: float = 0.0, per_s: int = 20,
                 clock: Callable[[], float] = time.monotonic) -> None:
        #: plans at least this slow (ms, arrival to reply) are logged; 0: none
        self.threshold_ms = float(threshold_ms)
        self.per_s = int(per_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._window = -float("inf")
        self._n = 0
        #: lines left out since the last one logged, and in all
        self._left_out = 0
        self.left_out = 0

    def slow(self, total_ms: float) -> bool:
        """Whether a plan of ``total_ms`` is to be logged."""
        return 0 < self.threshold_ms <= total_ms

    def emit(self, map_name: str, text: str) -> bool:
        """Log ``slow plan on <map>: <text>`` unless this second's lines are used up."""
        now = self._clock()
        with self._lock:
            if now - self._window >= 1.0:
                self._window, self._n = now, 0
            if self._n >= self.per_s:
                self._left_out += 1
                self.left_out += 1
                return False
            self._n += 1
            left, self._left_out = self._left_out, 0
        if left:
            log.warning("slow plan on %r: %s (and %d slow plans not logged before it: at most %d lines a "
                        "second)", map_name, text, left, self.per_s)
        else:
            log.warning("slow plan on %r: %s", map_name, text)
        return True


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
