"""Fields across map versions: staleness bounds, background refresh, staleness figures.

Under the engine's valid-now rule (see :mod:`mu_service.engine`) a plan may climb the
field of an older map version, as long as its path is free in the newest version.  This
module decides which older fields may still be used and keeps them fresh:

* :class:`StalenessBounds`: a field may be used while its version is at most
  ``max_versions`` versions behind the map's newest and was superseded (the next
  version installed) at most ``max_ms`` milliseconds ago.  Beyond either bound it is
  never used: the plan computes a newer one first.  Without a ``max_ms``, each map's
  time bound is by its size (:func:`default_stale_ms`): a field's solve takes time in
  proportion to the map's free cells, and so does the refresh of a fleet's fields, so
  that a fixed bound which a 512² map keeps with a fraction of a core is out of reach
  of a 1024² one on the same cores (``bench/results/loadtest.md``).
* :class:`Refresher`: one background thread for every map of an engine.  It re-solves
  cached fields on their map's newest factorized version: first those whose ascent
  just crossed a newly blocked cell, then those past half a bound (oldest first), then
  by time behind times a weight of requests (counts with a half-life) that saturates
  (:func:`demand_weight`): among the fields a fleet keeps asking for, the oldest first
  (which bounds the time between two refreshes of each: the staleness its plans see),
  and a field asked for only now and then after them; none starves.  It spends at most
  ``cpu_share`` of one core (it sleeps in proportion to the CPU time each solve took),
  so that the rest is left to plans.  Fields nobody asked for lately are left to age
  out of the cache.
* :class:`StaleWindow`: how far behind (versions, milliseconds) the fields of recent
  plans were, for ``mu/status``.

Field cache keys are ``(map, version, goals, radius, stencil)``; their *family* is the
key without the version (:func:`family_of`), and the cache keeps the newest version of
each family only.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Hashable, Iterator, Mapping

import numpy as np

if TYPE_CHECKING:
    from mu_service.engine import Engine
    from mu_service.slot import MapSlot

__all__ = ["CachedField", "StalenessBounds", "StaleWindow", "Refresher", "default_stale_ms", "demand_weight",
           "family_of"]

log = logging.getLogger("mu_service")

#: install times kept per map (versions further behind count as beyond any bound)
INSTALL_HISTORY = 1024
#: the default time bound (:func:`default_stale_ms`): 5 s per 200,000 free cells, 5-60 s
DEFAULT_STALE_MS = 5000.0
STALE_MS_FREE_CELLS = 200_000
MAX_DEFAULT_STALE_MS = 60_000.0
#: the most fields one refresh batch solves, and the most memory its work arrays take.
#: A batch's fields come out together at its end, so a field is as stale as the time
#: between its batches plus its batch's own time: batches of 8 instead of 16 cost 5-12 %
#: more per field and halve the second term (512², 4 Hz: field staleness p50 230-340 ms
#: against 320-360, p99 670-970 against 660-970; bench/results/loadtest.md)
MAX_BATCH = 8
BATCH_BYTES = 256 << 20
#: requests (counts with a half-life) at which a field's refresh priority is half that
#: of a field asked for all the time (:func:`demand_weight`): one request every 4 s
#: or so, with the default half-life of 10 s, counts about 4
DEMAND_HALF = 4.0


def family_of(key: Hashable) -> tuple[Hashable, int]:
    """``(family, version)`` of a field cache key ``(map, version, goals, radius, stencil)``."""
    k: Any = key
    return (k[0], *k[2:]), int(k[1])


@dataclass(frozen=True, eq=False)
class CachedField:
    """A cached field and what climbing it needs: its own version's masks."""

    field: Any
    #: the (H, W) free mask and move mask (corner rule) of the planner that solved it
    #: (its version's, inflated for a robot radius); the ascent walks on them, so the
    #: path is the one that version gives (arrays the planner holds anyway)
    free: np.ndarray
    moves: np.ndarray

    @classmethod
    def solve(cls, planner: Any, goals: Any) -> "CachedField":
        return cls(planner.field(list(goals)), planner.free, planner.moves)

    @property
    def nbytes(self) -> int:
        return int(self.field.nbytes)


def demand_weight(demand: float) -> float:
    """The weight of a field's requests (a count with a half-life) in its refresh
    priority, which is this times its time behind: ``demand / (demand + DEMAND_HALF)``.
    It saturates: fields asked for often (a fleet's goal stations, hundreds of requests
    per half-life) weigh nearly the same, so they are refreshed oldest first, each at
    about the same interval, and the staleness of their plans stays bounded by that
    interval.  Weighing by the raw count instead refreshed a goal asked for 10 % less
    about 10 % less often: at 512², 4 Hz, the intervals spread from 0.54 s (median) to
    1.2 s (p99), and the field staleness of plans with them (bench/results/loadtest.md).
    A field asked for now and then weighs less and waits longer."""
    d = max(0.0, float(demand))
    return d / (d + DEMAND_HALF)


def default_stale_ms(n_free: int) -> float:
    """The default time bound of a map of ``n_free`` free cells: 5 s up to 200,000 free
    cells (a 512² map), growing in proportion to them beyond (19.7 s at 1024²:
    786,659), at most 60 s."""
    return float(round(min(MAX_DEFAULT_STALE_MS,
                           DEFAULT_STALE_MS * max(1.0, int(n_free) / STALE_MS_FREE_CELLS))))


@dataclass(frozen=True)
class StalenessBounds:
    """How far behind the map's newest version a field may be and still be climbed.

    A map's time bound (:meth:`ms_for`) is its own in ``per_map`` (map name ->
    milliseconds: ``--map-option NAME:max_stale_ms=MS``), else ``max_ms``, else (None)
    :func:`default_stale_ms` of its free cells."""

    max_versions: int = 64
    max_ms: float | None = None
    per_map: Mapping[str, float] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (0 <= self.max_versions <= INSTALL_HISTORY):
            raise ValueError(f"max_versions must be within 0..{INSTALL_HISTORY}, got {self.max_versions}")
        if self.max_ms is not None and not (self.max_ms >= 0 and np.isfinite(self.max_ms)):
            raise ValueError(f"max_ms must be a finite number >= 0, got {self.max_ms}")
        for name, ms in self.per_map.items():
            if not (isinstance(ms, (int, float)) and ms >= 0 and np.isfinite(ms)):
                raise ValueError(f"the time bound of map {name!r} must be a finite number >= 0, got {ms!r}")
        object.__setattr__(self, "per_map", {str(k): float(v) for k, v in self.per_map.items()})

    def ms_for(self, slot: "MapSlot") -> float:
        """The time bound of ``slot``'s map, in milliseconds."""
        own = self.per_map.get(slot.name)
        if own is not None:
            return own
        if self.max_ms is not None:
            return self.max_ms
        return default_stale_ms(getattr(slot.planner, "n_free", 0))

    def behind(self, slot: "MapSlot", field_version: int, version: int, now: float) -> tuple[int, float]:
        """(versions, milliseconds) the field of ``field_version`` is behind ``version``:
        the milliseconds since the version after it was installed (inf if not known)."""
        if field_version >= version:
            return 0, 0.0
        t = slot.installed_at.get(field_version + 1)
        return version - field_version, (np.inf if t is None else max(0.0, (now - t) * 1e3))

    def ok(self, slot: "MapSlot", field_version: int, version: int, now: float) -> bool:
        if field_version >= version:
            return True
        v, ms = self.behind(slot, field_version, version, now)
        return v <= self.max_versions and ms <= self.ms_for(slot)

    def used(self, slot: "MapSlot", field_version: int, version: int, now: float) -> float:
        """The larger share of either bound the field has used (0 = fresh, 1 = at a bound)."""
        v, ms = self.behind(slot, field_version, version, now)
        if v == 0:
            return 0.0
        return max(v / max(self.max_versions, 1e-9), ms / max(self.ms_for(slot), 1e-9))


class StaleWindow:
    """Versions and milliseconds behind of the fields of the most recent plans."""

    def __init__(self, window: int = 8192) -> None:
        self._lock = threading.Lock()
        self._v = np.zeros(window, dtype=np.float64)
        self._ms = np.zeros(window, dtype=np.float64)
        self._n = 0
        #: plans answered from an older version's field, and all plans
        self.stale = 0
        self.total = 0

    def record(self, versions: int, ms: float) -> None:
        with self._lock:
            i = self._n % self._v.size
            self._v[i] = versions
            self._ms[i] = ms
            self._n += 1
            self.total += 1
            if versions:
                self.stale += 1

    def summary(self) -> dict[str, Any]:
        with self._lock:
            n = min(self._n, self._v.size)
            v, ms = self._v[:n].copy(), self._ms[:n].copy()
            stale, total = self.stale, self.total

        def pct(a: np.ndarray) -> dict[str, float]:
            if a.size == 0:
                return {"p50": 0.0, "p99": 0.0, "max": 0.0}
            p50, p99 = np.percentile(a, [50, 99])
            return {"p50": float(p50), "p99": float(p99), "max": float(a.max())}
        return {"plans": total, "stale_plans": stale, "versions_behind": pct(v), "ms_behind": pct(ms)}


class Refresher:
    """Re-solves cached fields on their map's newest factor, in the background."""

    def __init__(self, engine: "Engine", cpu_share: float = 0.75, half_life_s: float = 10.0) -> None:
        if not (0.0 <= cpu_share <= 1.0):
            raise ValueError(f"the refresh CPU share must be within [0, 1], got {cpu_share}")
        self.engine = engine
        self.cpu_share = float(cpu_share)
        self.half_life_s = float(half_life_s)
        self._cond = threading.Condition()
        self._stop = False
        #: requests per family since the last decay (incremented without a lock, from
        #: the request path: a lost increment only shifts a priority)
        self._hits: dict[Hashable, int] = {}
        self._demand: dict[Hashable, float] = {}
        self._decayed = time.monotonic()
        self._urgent: set[Hashable] = set()
        #: fields solved here, the CPU seconds they took, and how many were urgent
        self.refreshed = 0
        self.cpu_seconds = 0.0
        self.urgent_refreshed = 0
        #: batches solved (several fields in one pass over the factor)
        self.batches = 0
        #: the refresh thread's OS thread id, once it runs (its priority: Engine.lower_priority)
        self.native_id: int | None = None
        self._working = False
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------ control
    def start(self) -> None:
        if self.cpu_share > 0 and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="mu-refresh", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5)

    @property
    def running(self) -> bool:
        """The refresh thread runs (``cpu_share`` > 0 and started)."""
        return self._thread is not None

    def demand(self, family: Hashable) -> None:
        """A plan asked for ``family`` (called on every plan, on the hot path)."""
        hits = self._hits
        hits[family] = hits.get(family, 0) + 1

    def invalid(self, family: Hashable) -> None:
        """``family``'s field gave a path through a newly blocked cell: refresh it first."""
        with self._cond:
            self._urgent.add(family)
            self._cond.notify_all()

    def wake(self) -> None:
        """A map has a newer factorization."""
        with self._cond:
            self._cond.notify_all()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until the refresher has nothing to do (no field it would refresh now)
        and is not solving one; False after ``timeout`` seconds.  With refresh off,
        True at once."""
        if self._thread is None:
            return True
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._working or self._has_work():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(min(remaining, 0.02))
            return True

    def _has_work(self) -> bool:
        for fam, _key, v in self.engine.cache.families():
            slot = self.engine.maps.get(fam[0])  # type: ignore[index]
            if slot is None or v >= slot.ready_version:
                continue
            if fam in self._urgent or self._demand.get(fam, 0.0) + self._hits.get(fam, 0) >= 0.05:
                return True
        return False

    def pending(self) -> int:
        """Cached fields older than their map's newest factorized version."""
        n = 0
        for fam, _key, v in self.engine.cache.families():
            slot = self.engine.maps.get(fam[0])  # type: ignore[index]
            if slot is not None and v < slot.ready_version:
                n += 1
        return n

    def status(self) -> dict[str, Any]:
        return {"cpu_share": self.cpu_share, "refreshed": self.refreshed, "urgent_refreshed": self.urgent_refreshed,
                "cpu_seconds": self.cpu_seconds, "pending": self.pending(), "urgent_pending": len(self._urgent)}

    # ------------------------------------------------------------ the thread
    def _decay(self, now: float) -> None:
        dt = now - self._decayed
        if dt < 1.0:
            return
        self._decayed = now
        f = 0.5 ** (dt / self.half_life_s)
        hits, self._hits = self._hits, {}
        demand = {fam: d * f for fam, d in self._demand.items() if d * f >= 0.01}
        for fam, n in hits.items():
            demand[fam] = demand.get(fam, 0.0) + n
        self._demand = demand

    def _next(self) -> list[tuple["MapSlot", Hashable, Hashable]]:
        """(slot, family, key of its cached entry) of the most pressing refreshes: the
        most pressing one, and with it (when its field can be solved in a batch: one
        goal cell, no footprint, the uniform stencil) the next most pressing ones of
        the same map that can, up to :func:`batch_size`: urgent ones first, and the rest
        of the batch filled with the next most pressing (one backward pass serves them
        all, for a fraction of a pass per field, and the urgent ones' fields come out
        first; a cut plan does not wait for them meanwhile, it climbs a lazy field).
        Empty when there is nothing to do."""
        now = time.monotonic()
        self._decay(now)
        bounds = self.engine.bounds
        ranked: list[tuple[tuple[int, int, float], Any]] = []
        for fam, key, v in self.engine.cache.families():
            slot = self.engine.maps.get(fam[0])  # type: ignore[index]
            if slot is None:
                continue
            if v >= slot.ready_version:
                if fam in self._urgent:
                    with self._cond:
                        self._urgent.discard(fam)
                continue
            urgent = fam in self._urgent
            demand = self._demand.get(fam, 0.0) + self._hits.get(fam, 0)
            if not urgent and demand < 0.05:
                continue  # nobody asks for it: let it age out of the cache
            used = bounds.used(slot, v, slot.version, now)
            _vb, ms = bounds.behind(slot, v, slot.version, now)
            # past half a bound: oldest first; else time behind, weighted by requests
            # (saturating: among often requested fields the oldest first; none starves)
            due = used >= 0.5
            score = (int(urgent), int(due), -float(v) if due else demand_weight(demand) * (1.0 + min(ms, 1e12)))
            ranked.append((score, (slot, fam, key)))
        if not ranked:
            return []
        ranked.sort(key=lambda t: t[0], reverse=True)
        top = ranked[0][1]
        if not _batchable(top[1]):
            return [top]
        planner = top[0].planner
        cells = int(getattr(getattr(planner, "free", None), "size", 0))
        n = batch_size(int(getattr(planner, "n_free", 0)), cells or None)
        return [job for _score, job in ranked if job[0] is top[0] and _batchable(job[1])][:n]

    def _run(self) -> None:
        self.engine.lower_priority()
        self.native_id = threading.get_native_id()
        while True:
            with self._cond:
                if self._stop:
                    return
            jobs = []
            try:
                jobs = self._next()
            except Exception:
                log.exception("field refresh: choosing the next field failed")
            if not jobs:
                with self._cond:
                    if not self._stop:
                        self._cond.wait(0.25)
                continue
            t0 = time.thread_time()
            self._working = True
            try:
                self.refresh(jobs)
            finally:
                with self._cond:
                    self._working = False
                    self._cond.notify_all()
            used = time.thread_time() - t0
            self.cpu_seconds += used
            if self.cpu_share < 1.0:
                with self._cond:
                    if not self._stop:
                        self._cond.wait(used * (1.0 / self.cpu_share - 1.0))

    def refresh(self, jobs: list[tuple["MapSlot", Hashable, Hashable]]) -> None:
        """Re-solve the fields of ``jobs`` (one of :meth:`_next`'s answers): several in
        one batch, else one; a field that cannot be refreshed is dropped."""
        if len(jobs) > 1:
            try:
                self._refresh_many(jobs[0][0], [(fam, key) for _slot, fam, key in jobs])
                return
            except Exception:
                log.exception("batched field refresh failed; refreshing the first one alone")
        slot, fam, old_key = jobs[0]
        try:
            self._refresh(slot, fam, old_key)
        except Exception as exc:  # e.g. the goal became occupied: drop the field
            log.debug("field refresh of %r failed (%s); dropping it", fam, exc)
            self.engine.cache.purge(lambda k: k == old_key)

    def _refresh(self, slot: "MapSlot", fam: Hashable, old_key: Hashable) -> None:
        with slot.lock:
            planner, rv = slot.planner, slot.ready_version
        _name, goals, radius, stencil = fam  # type: ignore[misc]
        if radius > 0 or stencil != "uniform":
            planner, _labels = slot.variant(radius, planner, rv, stencil)
        key = (slot.name, rv, goals, radius, stencil)
        urgent = fam in self._urgent
        self.engine.cache.get_or_compute(key, lambda: CachedField.solve(planner, goals))
        with self._cond:
            self._urgent.discard(fam)
        self.refreshed += 1
        self.urgent_refreshed += int(urgent)

    def _refresh_many(self, slot: "MapSlot", jobs: list[tuple[Hashable, Hashable]]) -> None:
        """Re-solve several single-goal fields of ``slot`` in one batch on its newest
        factor (:meth:`~mu_service.planner.core.Planner.iter_fields`); each is cached
        (and a plan waiting for it woken) as soon as it is ready.  A field whose goal
        the newest factorized version blocks is dropped."""
        with slot.lock:
            planner, rv = slot.planner, slot.ready_version
        keys: dict[Hashable, tuple[Hashable, tuple[int, int]]] = {}
        for fam, old_key in jobs:
            _name, goals, _radius, _stencil = fam  # type: ignore[misc]
            goal = goals[0]
            if planner.occupied[goal]:
                self.engine.cache.purge(lambda k, old=old_key: k == old)
                with self._cond:
                    self._urgent.discard(fam)
                continue
            keys[(slot.name, rv, goals, 0.0, "uniform")] = (fam, goal)

        def compute(todo: list[Hashable]) -> Iterator[tuple[Hashable, CachedField]]:
            fields = planner.iter_fields([keys[k][1] for k in todo])
            for key, field in zip(todo, fields):
                yield key, CachedField(field, planner.free, planner.moves)
                fam = keys[key][0]
                with self._cond:
                    urgent = fam in self._urgent
                    self._urgent.discard(fam)
                self.refreshed += 1
                self.urgent_refreshed += int(urgent)

        self.engine.cache.compute_many(list(keys), compute)
        self.batches += 1


def _batchable(fam: Hashable) -> bool:
    """A family whose fields :meth:`Refresher._refresh_many` solves: one goal cell, no
    footprint, the uniform stencil."""
    _name, goals, radius, stencil = fam  # type: ignore[misc]
    return len(goals) == 1 and radius == 0 and stencil == "uniform"


def batch_size(n_free: int, cells: int | None = None) -> int:
    """Fields re-solved in one batch on a map of ``n_free`` free cells among ``cells``
    grid cells (``n_free`` when not given): :data:`MAX_BATCH`, fewer on large maps
    (the batch's work arrays take 16 bytes per free cell and field for the solve, and
    16 per grid cell and field for the outputs; at most :data:`BATCH_BYTES`)."""
    per_field = 16 * max(int(n_free), 0) + 16 * max(int(cells if cells is not None else n_free), 0)
    return max(1, min(MAX_BATCH, BATCH_BYTES // max(per_field, 1)))
