"""The field cache: an LRU bounded in bytes, with single-flight computation.

Keys are ``(map, version, goals, ...)``.  Concurrent :meth:`FieldCache.get_or_compute`
calls for the same missing key run the computation once; the others wait for it
(counted as ``coalesced``).  A value larger than the whole capacity is returned but
not kept.

With a ``family`` function (key -> (family, version)), the cache keeps at most one
entry per family, the newest version's: inserting a newer version replaces the older
entry, and a value older than the kept one is returned but not kept.
:meth:`FieldCache.newest` finds a family's entry whatever its version.  The engine's
families are a map's fields of one goal set for one robot footprint and stencil, so a
field stays usable (see the engine's consistency rule) until a newer one replaces it.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable, Hashable, Iterator

__all__ = ["FieldCache", "CacheTimeout", "CacheStats", "LazyFields", "LAZY_SHARE", "split_capacity"]


class CacheTimeout(TimeoutError):
    """Waiting for an in-flight computation exceeded the caller's deadline."""


@dataclass
class CacheStats:
    entries: int
    bytes: int
    capacity_bytes: int
    hits: int
    misses: int
    coalesced: int
    computed: int
    evictions: int

    @property
    def hit_rate(self) -> float:
        total = self.hits + self.misses + self.coalesced
        return self.hits / total if total else 0.0


class _Abandoned(Exception):
    """A batched computation gave up a key: its waiters compute it themselves."""


_ABANDONED = _Abandoned()


class _Flight:
    __slots__ = ("done", "value", "error", "batch")

    def __init__(self, batch: bool = False) -> None:
        self.done = threading.Event()
        self.value: Any = None
        self.error: BaseException | None = None
        #: taken by compute_many (its value comes when the whole batch's pass is done)
        self.batch = batch


def _nbytes(value: Any) -> int:
    return int(getattr(value, "nbytes", 0) or 0)


class FieldCache:
    def __init__(self, capacity_bytes: int, sizeof: Callable[[Any], int] = _nbytes,
                 family: Callable[[Hashable], tuple[Hashable, int]] | None = None) -> None:
        if capacity_bytes < 0:
            raise ValueError("cache capacity must be >= 0")
        self.capacity_bytes = int(capacity_bytes)
        self._sizeof = sizeof
        self._family = family
        self._lock = threading.Lock()
        self._items: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        #: family -> (key, version) of its one entry (with ``family``)
        self._newest: dict[Hashable, tuple[Hashable, int]] = {}
        self._flights: dict[Hashable, _Flight] = {}
        self._bytes = 0
        self.hits = self.misses = self.coalesced = self.computed = self.evictions = 0

    def get(self, key: Hashable, *, count: bool = False) -> Any | None:
        """The cached value or None (never computes); ``count`` records a hit."""
        with self._lock:
            item = self._items.get(key)
            if item is None:
                return None
            self._items.move_to_end(key)
            if count:
                self.hits += 1
            return item[0]

    def peek(self, key: Hashable) -> Any | None:
        """The cached value or None, without taking the lock, counting or touching
        the LRU order (a single dict read, atomic under the GIL); follow a useful
        peek with ``get(key, count=True)``."""
        item = self._items.get(key)
        return None if item is None else item[0]

    def newest(self, family: Hashable) -> tuple[Hashable, Any] | None:
        """``(key, value)`` of the family's entry, or None; like :meth:`peek`, without
        the lock, counting or touching the LRU order (two dict reads, each atomic under
        the GIL; an entry replaced in between reads as None)."""
        kv = self._newest.get(family)
        if kv is None:
            return None
        item = self._items.get(kv[0])
        return None if item is None else (kv[0], item[0])

    def families(self) -> list[tuple[Hashable, Hashable, int]]:
        """``(family, key, version)`` of every family's entry."""
        with self._lock:
            return [(fam, k, v) for fam, (k, v) in self._newest.items()]

    def get_or_compute(self, key: Hashable, compute: Callable[[], Any],
                       deadline: float | None = None, *, join_batch: bool = True) -> tuple[Any, bool]:
        """``(value, hit)``; ``hit`` is True when no computation was needed by this call.

        ``deadline`` (``time.monotonic()`` seconds) bounds the wait for another
        caller's in-flight computation; raises :class:`CacheTimeout` past it.
        Exceptions of ``compute`` propagate to every waiter and nothing is cached.
        With ``join_batch`` False, a key in flight in a :meth:`compute_many` batch
        is computed here instead of waited for (one field alone is ready sooner
        than the batch's pass over all of them).
        """
        while True:
            with self._lock:
                item = self._items.get(key)
                if item is not None:
                    self._items.move_to_end(key)
                    self.hits += 1
                    return item[0], True
                flight = self._flights.get(key)
                owner = flight is None
                alone = not owner and flight.batch and not join_batch  # type: ignore[union-attr]
                if owner:
                    flight = _Flight()
                    self._flights[key] = flight
                    self.misses += 1
                elif alone:
                    self.misses += 1
                else:
                    self.coalesced += 1
            assert flight is not None
            if owner:
                break
            if alone:
                value = compute()
                with self._lock:
                    self.computed += 1
                    self._insert(key, value)
                return value, False
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not flight.done.wait(timeout):
                raise CacheTimeout("timed out waiting for an identical in-flight computation")
            if flight.error is _ABANDONED:
                continue  # a batch gave it up (compute_many): compute it here
            if flight.error is not None:
                raise flight.error
            return flight.value, False
        try:
            value = compute()
        except BaseException as exc:
            flight.error = exc
            with self._lock:
                self._flights.pop(key, None)
            flight.done.set()
            raise
        self._land(key, flight, value)
        return value, False

    def _land(self, key: Hashable, flight: "_Flight", value: Any) -> None:
        """Insert the value a flight computed and wake its waiters."""
        flight.value = value
        with self._lock:
            self.computed += 1
            self._flights.pop(key, None)
            self._insert(key, value)
        flight.done.set()

    def compute_many(self, keys: list[Hashable],
                     compute: Callable[[list[Hashable]], Iterator[tuple[Hashable, Any]]]) -> int:
        """Compute several missing keys in one go (the background refresh's batches).

        The keys neither cached nor in flight are taken as in flight at once (so a
        :meth:`get_or_compute` of one of them waits for it instead of computing it
        again) and passed to ``compute``, which yields ``(key, value)`` pairs; each
        value is inserted, and its waiters woken, as soon as it is yielded.  The
        waiters of a key it does not yield (every remaining one when it raises)
        compute it themselves, as if nothing had been in flight.  Returns how many
        values were inserted; exceptions of ``compute`` propagate to the caller only.
        """
        owned: dict[Hashable, _Flight] = {}
        with self._lock:
            for key in keys:
                if key in self._items or key in self._flights or key in owned:
                    continue
                flight = _Flight(batch=True)
                self._flights[key] = flight
                owned[key] = flight
                self.misses += 1
        if not owned:
            return 0
        done = 0
        try:
            for key, value in compute(list(owned)):
                flight = owned.pop(key, None)  # type: ignore[assignment]
                if flight is None:
                    continue
                self._land(key, flight, value)
                done += 1
        finally:
            for key, flight in owned.items():
                flight.error = _ABANDONED
                with self._lock:
                    self._flights.pop(key, None)
                flight.done.set()
        return done

    def _insert(self, key: Hashable, value: Any) -> None:
        size = self._sizeof(value)
        if size > self.capacity_bytes:
            return
        if self._family is not None:
            fam, version = self._family(key)
            have = self._newest.get(fam)
            if have is not None:
                if have[1] > version:
                    return  # a newer version of the family is kept
                if have[0] != key:
                    self._drop(have[0])
            self._newest[fam] = (key, version)
        old = self._items.pop(key, None)
        if old is not None:
            self._bytes -= old[1]
        self._items[key] = (value, size)
        self._bytes += size
        while self._bytes > self.capacity_bytes and self._items:
            k, (_, s) = self._items.popitem(last=False)
            self._bytes -= s
            self._forget(k)
            self.evictions += 1

    def resize(self, capacity_bytes: int) -> None:
        """Set the capacity; the least recently used entries go until it holds."""
        if capacity_bytes < 0:
            raise ValueError("cache capacity must be >= 0")
        with self._lock:
            self.capacity_bytes = int(capacity_bytes)
            while self._bytes > self.capacity_bytes and self._items:
                k, (_, s) = self._items.popitem(last=False)
                self._bytes -= s
                self._forget(k)
                self.evictions += 1

    def _forget(self, key: Hashable) -> None:
        """Drop ``key``'s family record (the entry itself is gone already)."""
        if self._family is not None:
            fam = self._family(key)[0]
            have = self._newest.get(fam)
            if have is not None and have[0] == key:
                del self._newest[fam]

    def _drop(self, key: Hashable) -> None:
        item = self._items.pop(key, None)
        if item is not None:
            self._bytes -= item[1]
        self._forget(key)

    def purge(self, predicate: Callable[[Hashable], bool]) -> int:
        """Drop every entry whose key satisfies ``predicate``; returns how many."""
        with self._lock:
            dead = [k for k in self._items if predicate(k)]
            for k in dead:
                self._drop(k)
            return len(dead)

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(
                entries=len(self._items), bytes=self._bytes, capacity_bytes=self.capacity_bytes,
                hits=self.hits, misses=self.misses, coalesced=self.coalesced,
                computed=self.computed, evictions=self.evictions,
            )

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


#: the share of the fields' memory (the budget's ``cache_bytes``) that lazy fields may
#: hold; whole fields get the rest (:func:`split_capacity`)
LAZY_SHARE = 0.25


def split_capacity(cache_bytes: int) -> tuple[int, int]:
    """``(whole fields, lazy fields)`` capacity in bytes of the fields' memory
    ``cache_bytes``: a quarter for the lazy fields (8 of Berlin 512² within the
    default 256 MiB, none of a 6,711 x 2,394 map within 1 GiB: each of those serves
    only the plan that made it), the rest for the cached whole fields."""
    lazy = int(cache_bytes * LAZY_SHARE)
    return int(cache_bytes) - lazy, lazy


class LazyFields:
    """The partly solved fields (:class:`~mu_service.planner.LazyField`) that plans are
    climbing, shared by key: a second plan on the same key solves only the fronts the
    first did not (the top fronts, the dearest, are everyone's), so the plans of a goal
    whose whole field is not cached yet cost together at most about one whole solve.

    At most ``capacity`` of them and ``capacity_bytes`` of their memory (None: no
    byte bound), least recently used out first: each holds a mantissa and an exponent
    per free cell and a log μ grid (up to 24 bytes per cell: 385 MB at 6,711 x 2,394),
    and is of use only until the whole field of its key is cached.  One larger than
    ``capacity_bytes`` serves the plan that made it and is not kept.  With ``family``
    (key -> (family, version), as :class:`FieldCache`'s), a new version's lazy field
    replaces its family's older ones, which no plan climbs any more.
    """

    def __init__(self, capacity: int = 8,
                 family: Callable[[Hashable], tuple[Hashable, int]] | None = None,
                 capacity_bytes: int | None = None) -> None:
        if capacity_bytes is not None and capacity_bytes < 0:
            raise ValueError(f"lazy field capacity must be >= 0 bytes, got {capacity_bytes}")
        self.capacity = int(capacity)
        self.capacity_bytes = None if capacity_bytes is None else int(capacity_bytes)
        self._family = family
        self._lock = threading.Lock()
        self._items: OrderedDict[Hashable, Any] = OrderedDict()
        self._sizes: dict[Hashable, int] = {}
        self._bytes = 0
        #: plans that got one, and how many of those shared one made before
        self.plans = self.shared = 0
        #: lazy fields dropped to keep the bounds (not those a newer version replaced)
        self.evictions = 0

    @staticmethod
    def _sizeof(value: Any) -> int:
        lf = value[0] if isinstance(value, tuple) else value  # the engine's (field, free, moves)
        return int(getattr(lf, "nbytes", 0) or 0)

    def _drop(self, key: Hashable) -> None:
        del self._items[key]
        self._bytes -= self._sizes.pop(key, 0)

    def _trim(self) -> None:
        cap = self.capacity_bytes
        while self._items and (len(self._items) > self.capacity or (cap is not None and self._bytes > cap)):
            self._drop(next(iter(self._items)))
            self.evictions += 1

    def get(self, key: Hashable, make: Callable[[], Any]) -> Any | None:
        """The key's lazy field, made by ``make`` (outside the lock) when there is none;
        None when ``make`` gives None."""
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
                self.plans += 1
                self.shared += 1
                return value
        value = make()
        if value is None:
            return None
        size = self._sizeof(value)
        with self._lock:
            self.plans += 1
            if self._family is not None:  # a newer version's made meanwhile: this one serves this plan only
                fam, version = self._family(key)
                if any(f == fam and v > version for f, v in map(self._family, self._items)):
                    return value
            kept = self._items.get(key)
            if kept is not None:  # another plan's, made first
                self._items.move_to_end(key)
                self.shared += 1
                return kept
            if self.capacity <= 0 or (self.capacity_bytes is not None and size > self.capacity_bytes):
                return value  # too large to keep: this plan's only
            if self._family is not None:
                fam, version = self._family(key)
                for old in [k for k, (f, v) in ((k, self._family(k)) for k in self._items)
                            if f == fam and v < version]:
                    self._drop(old)
            self._items[key] = value
            self._sizes[key] = size
            self._bytes += size
            self._trim()
            return value

    def resize(self, capacity_bytes: int | None) -> None:
        """Set the byte bound; the least recently used go until it holds."""
        if capacity_bytes is not None and capacity_bytes < 0:
            raise ValueError(f"lazy field capacity must be >= 0 bytes, got {capacity_bytes}")
        with self._lock:
            self.capacity_bytes = None if capacity_bytes is None else int(capacity_bytes)
            self._trim()

    def stats(self) -> tuple[int, int]:
        """``(entries, bytes)`` kept now."""
        with self._lock:
            return len(self._items), self._bytes

    def newest(self, family: Hashable, min_version: int,
               ok: Callable[[int], bool] = lambda version: True) -> tuple[Hashable, Any] | None:
        """``(key, lazy field)`` of ``family``'s lazy field when its version is at least
        ``min_version`` and ``ok(version)`` (counted as a plan that got one, shared),
        else None.  A plan may climb it while a newer version is the newest: its path is checked against
        the newest version as any older field's is (the valid-now rule), and its top
        fronts, the dearest part of a lazy field, are solved once for the family
        rather than once per version (at 4 updates a second, most cut plans would
        otherwise each solve them again)."""
        if self._family is None:
            return None
        with self._lock:
            best: tuple[int, Hashable] | None = None
            for key in self._items:  # the family's newest version (two may be kept: see get)
                fam, version = self._family(key)
                if fam == family and version >= min_version and (best is None or version > best[0]):
                    best = (version, key)
            if best is None or not ok(best[0]):
                return None
            key = best[1]
            self._items.move_to_end(key)
            self.plans += 1
            self.shared += 1
            return key, self._items[key]

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
