"""Client-side balancing over the replicas of a map (scale-out).

Every ``mu-service`` instance declares a liveliness token ``mu/replicas/{zid}/maps/{map}``
per map it serves, and serves that map under ``mu/replicas/{zid}/maps/{map}/{kind}``.
:class:`ReplicaSet` follows the tokens (a liveliness subscriber with history: the
replicas already up, then joins and leaves) and picks, for each query, the replica
with the fewest outstanding queries of this client (round-robin among equals).  A
replica that failed a query (no reply, a Zenoh error, ``OVERLOADED`` / ``UNKNOWN``) is
avoided for :data:`SUSPECT_SECONDS` unless it is the only one; a replica whose token
goes away is dropped at once.

Used by ``PlannerClient(..., balance=True)``; also usable on its own with any Zenoh
session.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from typing import Any, Iterable, Sequence, TypeVar

import zenoh

from mu_schemas import MapInfo
from mu_schemas.keys import REPLICA_TOKEN_GLOB, parse_replica_token

from ._base import Call
from .errors import MuError

__all__ = ["ReplicaSet", "SUSPECT_SECONDS", "BALANCED_KINDS", "route", "retryable", "newest_per_map"]

T = TypeVar("T")

#: How long a replica that failed a query is avoided (seconds).
SUSPECT_SECONDS = 3.0

#: The query kinds a balancing client spreads over the replicas of a map.
BALANCED_KINDS = frozenset({"plan", "info", "field", "validate"})


def route(rs: ReplicaSet, call: Call[T], exclude: Sequence[str] | tuple[()]) -> tuple[Call[T], str | None]:
    """``call`` aimed at a replica of its map picked by ``rs`` (``(call, None)`` if none)."""
    from dataclasses import replace

    from mu_schemas import parse_map_key
    from mu_schemas.keys import replica_key

    parsed = parse_map_key(call.key)
    if parsed is None:
        return call, None
    zid = rs.pick(parsed[0], exclude)
    if zid is None:
        return call, None
    return replace(call, key=replica_key(zid, parsed[0], parsed[1])), zid


def retryable(exc: MuError) -> bool:
    """True for failures of one replica that another may not have (transport, OVERLOADED,
    UNKNOWN)."""
    from mu_schemas import ErrorCode

    from .errors import TransportError

    if isinstance(exc, TransportError):
        return True
    code = getattr(exc, "code", None)
    return code in (ErrorCode.OVERLOADED, ErrorCode.UNKNOWN)


def newest_per_map(infos: Iterable[MapInfo]) -> list[MapInfo]:
    """One MapInfo per map name (the newest version when several replicas answered),
    sorted by name."""
    best: dict[str, MapInfo] = {}
    for info in infos:
        have = best.get(info.name)
        if have is None or info.version > have.version:
            best[info.name] = info
    return [best[n] for n in sorted(best)]


class ReplicaSet:
    """Live replicas per map, from liveliness tokens, with least-outstanding picking."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._maps: dict[str, dict[str, None]] = {}
        self._outstanding: Counter[str] = Counter()
        self._suspect: dict[str, float] = {}
        self._rr = 0
        #: queries sent per replica by this set (for tools and tests)
        self.sent: Counter[str] = Counter()
        self._sub: Any = session.liveliness().declare_subscriber(
            REPLICA_TOKEN_GLOB, zenoh.handlers.Callback(self._on_token, indirect=False), history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        parsed = parse_replica_token(str(sample.key_expr))
        if parsed is None:
            return
        zid, name = parsed
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._maps.setdefault(name, {})[zid] = None
                self._suspect.pop(zid, None)
            else:
                self._maps.get(name, {}).pop(zid, None)
            self._changed.notify_all()

    # ------------------------------------------------------------ queries
    def replicas(self, name: str) -> list[str]:
        """The zids of the live replicas of map ``name`` (sorted)."""
        with self._lock:
            return sorted(self._maps.get(name, {}))

    def maps(self) -> dict[str, list[str]]:
        with self._lock:
            return {m: sorted(z) for m, z in self._maps.items() if z}

    def wait(self, name: str, count: int = 1, timeout: float = 10.0) -> list[str]:
        """Block until ``name`` has at least ``count`` live replicas (or ``timeout``)."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while len(self._maps.get(name, {})) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._changed.wait(remaining)
            return sorted(self._maps.get(name, {}))

    def pick(self, name: str, exclude: Iterable[str] = ()) -> str | None:
        """The replica to send the next query for ``name`` to (None if none is known)."""
        now = time.monotonic()
        skip = set(exclude)
        with self._lock:
            live = [z for z in self._maps.get(name, {}) if z not in skip]
            if not live:
                return None
            healthy = [z for z in live if self._suspect.get(z, 0.0) <= now]
            pool = healthy or live
            self._rr += 1
            k = self._rr % len(pool)
            pool = pool[k:] + pool[:k]
            best = min(pool, key=lambda z: self._outstanding[z])
            self._outstanding[best] += 1
            self.sent[best] += 1
            return best

    def done(self, zid: str, *, failed: bool = False) -> None:
        """The query sent to ``zid`` (by :meth:`pick`) ended; ``failed`` marks it suspect."""
        with self._lock:
            self._outstanding[zid] -= 1
            if self._outstanding[zid] <= 0:
                del self._outstanding[zid]
            if failed:
                self._suspect[zid] = time.monotonic() + SUSPECT_SECONDS

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass
