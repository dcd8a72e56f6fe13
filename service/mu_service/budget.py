"""The service's memory budget (``mu-service --memory-mb``, ``Engine(memory_mb=)``).

Every map is *estimated* from its symbolic analysis (the nested-dissection tree and
the front sizes: no factor entry is allocated) before it is factorized, and the
service fills the budget in this order:

1. **required**: the process baseline (its RSS when the engine starts, plus a
   reserve for Zenoh), every map's grid, factor and index arrays, one field solve's
   scratch per worker, the largest transient (a factorization or an update: with a
   budget the engine runs them one at a time), ``--cache-mb`` when it was given
   explicitly, else room for :data:`CACHE_FLOOR_FIELDS` fields of the largest map.
   A map whose required part does not fit is refused with
   :class:`MemoryBudgetExceeded` naming the estimate and the budget, before its
   factorization allocates anything large;
2. **kept update matrices** (fast partial refactorization): the finest
   ``keep_cells`` threshold of :data:`KEEP_CHOICES` that fits, the same for the
   maps admitted together; with fewer kept, an update recomputes more fronts;
3. **footprint variants** (planners per robot radius and stencil): built on demand,
   each admitted on its own estimate; the least recently used variants are dropped
   to make room, and a variant that still does not fit is refused
   (``MEMORY_BUDGET_EXCEEDED``);
4. **the field cache** (when ``--cache-mb`` is not given): room for
   :data:`CACHE_DEFAULT_FIELDS` fields of the largest map, at least 256 MiB and at
   most 1 GiB, or what is left if less, but never below its floor.  These are the
   fields' memory: three quarters for the cached whole fields, a quarter for the lazy
   fields plans climb (:func:`mu_service.cache.split_capacity`).

Without a budget (``memory_mb=None``) nothing is refused and the choices are the
defaults (``keep_cells`` 6000, the requested cache), but the estimates and the
accounting are still reported in ``mu/status``.

The estimate (:func:`estimate_map`) is the planner's own (``Planner.estimate_bytes``,
from the factor's symbolic analysis) plus what the service builds beside it.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from mu_service.planner.errors import MemoryBudgetExceeded

__all__ = ["KEEP_CHOICES", "KEEP_NONE", "KEEP_DEFAULT", "MapEstimate", "estimate_map", "Budget",
           "MemoryBudgetExceeded", "build_planner", "process_memory", "baseline_now", "mib"]

#: keep nothing: every update refactorizes the whole map
KEEP_NONE = 1 << 62
#: kept-update thresholds tried, finest (most memory, fastest updates) first: update
#: matrices are kept for subtrees of at least this many free cells
KEEP_CHOICES = (1000, 6000, 30000, 150000, KEEP_NONE)
#: the planner's default
KEEP_DEFAULT = 6000
#: RSS the process grows by after the engine starts without any map (Zenoh session and
#: its buffers, the worker threads' stacks, lazily compiled kernels)
RUNTIME_RESERVE = 96 << 20
#: a map whose updates freed more cells than this (or half a percent of the map) since
#: its last estimate is estimated again before the update applies (Budget.check_update)
REESTIMATE_FREED = 1_000
#: an update freeing more cells than this may outgrow a leaf of the factor's tree
#: (``TreeOutgrown``: a leaf beyond 128 free cells), so that the new version is
#: factorized afresh beside the old one: it is estimated and admitted as such
OUTGROW_FREED = 100
#: the field cache's default capacity when --cache-mb is not given: room for
#: CACHE_DEFAULT_FIELDS fields of the largest map (a fleet's goal stations, each in the
#: newest version and the one before: the valid-now rule climbs older fields), at least
#: DEFAULT_CACHE_BYTES and at most DEFAULT_CACHE_MAX_BYTES.  A flat 256 MiB holds 28
#: fields of a 1024² map: 32 goals thrashed it (bench/results/loadtest.md, issue 16)
DEFAULT_CACHE_BYTES = 256 << 20
DEFAULT_CACHE_MAX_BYTES = 1 << 30
CACHE_DEFAULT_FIELDS = 64
#: a default cache keeps room for this many fields of the largest map, whatever else
#: the budget holds (footprint variants may squeeze it down to that)
CACHE_FLOOR_FIELDS = 4


def mib(n: float | None) -> str:
    """``n`` bytes as a short human figure."""
    if n is None:
        return "unlimited"
    if n >= 10 << 30:
        return f"{n / (1 << 30):.1f} GiB"
    return f"{n / (1 << 20):.0f} MiB" if n >= 10 << 20 else f"{n / (1 << 20):.1f} MiB"


def process_memory() -> tuple[int, int]:
    """(RSS, peak RSS) of this process in bytes (Linux /proc; else getrusage)."""
    rss = hwm = 0
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) * 1024
                elif line.startswith("VmHWM:"):
                    hwm = int(line.split()[1]) * 1024
    except OSError:
        pass
    if not hwm:
        import resource

        hwm = int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
        rss = rss or hwm
    return rss, hwm


@dataclass(frozen=True)
class MapEstimate:
    """What one map (or footprint variant) costs, in bytes, before it is factorized."""

    height: int
    width: int
    n_free: int
    #: resident once factorized, without kept update matrices: factor, index arrays,
    #: grid masks, obstacle distance
    base_bytes: int
    #: keep_cells threshold -> bytes of the kept update matrices
    kept_bytes: dict[int, int]
    #: keep_cells -> transient above the resident while factorizing
    factor_peak_bytes: dict[int, int]
    #: keep_cells -> transient above the resident while one update refactorizes
    update_peak_bytes: dict[int, int]
    #: one concurrent field solve: per-thread scratch and the field itself
    solve_bytes: int
    #: of which the scratch each thread keeps per planner once it has solved on it
    #: one cached field
    field_bytes: int
    scratch_bytes: int = 0
    #: False for :meth:`unknown`
    known: bool = True

    @classmethod
    def unknown(cls, height: int, width: int, n_free: int) -> "MapEstimate":
        """No estimate (a service without a budget does not make one): all zero but the
        field's size; the planner's own figures are accounted once it is built."""
        zero = {k: 0 for k in KEEP_CHOICES}
        return cls(height=height, width=width, n_free=n_free, base_bytes=0, kept_bytes=zero,
                   factor_peak_bytes=dict(zero), update_peak_bytes=dict(zero), solve_bytes=0,
                   field_bytes=9 * height * width, known=False)

    def resident(self, keep: int) -> int:
        return self.base_bytes + self.kept_bytes[keep]

    def transient(self, keep: int) -> int:
        return max(self.factor_peak_bytes[keep], self.update_peak_bytes[keep])

    def total(self, keep: int) -> int:
        """Resident plus the transient of factorizing it."""
        return self.resident(keep) + self.factor_peak_bytes[keep]


def estimate_map(grid: Any, *, threads: int = 2) -> MapEstimate:
    """The memory a :class:`~mu_service.planner.Planner` of ``grid`` (a GridMap, or an
    occupancy array) and the service's arrays for it will take, for every kept-update
    choice of :data:`KEEP_CHOICES`.

    The planner's own estimate (:meth:`Planner.estimate_bytes`: one symbolic pass,
    nothing large allocated; the corner rule ``"allow"`` bounds every rule), plus what
    the service and the planner build later: the grid (occupied and unknown masks), the
    lazily built free-cell index and obstacle distance, a field solve's transient.
    """
    from mu_service.planner import Planner

    occ = np.asarray(getattr(grid, "occupied", grid), dtype=bool)
    h, w = occ.shape
    cells = h * w
    est = Planner.estimate_bytes(grid, keep_cells=KEEP_CHOICES, corners="allow", threads=threads)
    e0 = est[KEEP_CHOICES[0]]
    n = int(e0.free_cells)
    pad = 8 * (h + 2) * (w + 2)
    # later: the service's grid masks, the free-cell index (int64), the obstacle distance
    later = 2 * cells + 8 * cells + pad
    base = e0.resident - e0.kept_updates + later
    # a thread keeps, per planner it solved on, the factor's work vectors and a padded
    # u (the planner's estimate holds one padded u already); a solve allocates the
    # extended vectors, the field (log mu, goal mask), the ascent's path buffer
    # (n_free + 1 cells) and the certificate's temporaries
    scratch = int(e0.solve) + pad
    solve = scratch + 16 * n + 9 * cells + 16 * n + 9 * cells
    return MapEstimate(
        height=h, width=w, n_free=n, base_bytes=int(base),
        kept_bytes={k: int(e.kept_updates) for k, e in est.items()},
        factor_peak_bytes={k: int(e.peak - e.resident) for k, e in est.items()},
        update_peak_bytes={k: int(e.update_peak) for k, e in est.items()},
        solve_bytes=int(solve), scratch_bytes=int(scratch), field_bytes=9 * cells)


#: bytes per free cell that building the scalar log-domain factor's symbolic analysis
#: takes (the operator, its permuted copy, their int64 index arrays): the first stage
#: of building it (see :meth:`Budget.log_guard`)
LOG_SYMBOLIC_BYTES_PER_CELL = 400


def _log_factor_bytes(planner: Any, perm: np.ndarray) -> int:
    """Bytes the planner's switch to the log-domain factor allocates: the exact size
    of its L from the elimination tree's column counts, plus its per-cell arrays and
    the operator it is built from (provisional, until the planner reports it)."""
    from mu_service.planner import _kernels as K

    A = planner._operator()
    perm = np.asarray(perm, dtype=np.int64)
    C = A[perm][:, perm].tocsc()
    C.sort_indices()
    n = C.shape[0]
    parent = np.empty(n, dtype=np.int64)
    lnz = np.empty(n, dtype=np.int64)
    flag = np.empty(n, dtype=np.int64)
    K.ldl_symbolic(n, C.indptr.astype(np.int64), C.indices.astype(np.int64), parent, lnz, flag)
    nnz = int(lnz.sum())
    operator = int(A.data.nbytes + A.indices.nbytes + A.indptr.nbytes)
    # L: int32 rows, float64 mantissas, int32 exponents; per unknown ~15 arrays of 8 bytes;
    # the operator, its permuted copy and their int64/float64 working copies
    return 16 * nnz + 120 * n + 4 * operator


@dataclass
class _MapAccount:
    est: MapEstimate
    keep: int = KEEP_DEFAULT
    #: footprint variants: key -> (resident bytes, transient bytes) accounted
    variants: dict[Any, tuple[int, int]] = field(default_factory=dict)
    #: what the planner reports once built (``Planner.nbytes``; 0 before)
    actual: int = 0
    #: accounted peak of the newest factorization
    peak: int = 0
    #: kept update matrices the planner reports (bytes)
    kept: int = 0
    #: cells freed by updates since the map was last estimated
    freed: int = 0
    #: transient of a fresh factorization pending (an update that may outgrow the tree)
    pending: int = 0

    def resident(self) -> int:
        return max(self.est.resident(self.keep), self.actual)


def _largest_field(maps: dict[str, _MapAccount]) -> int:
    """Bytes of one cached field of the largest of ``maps`` (0 without maps)."""
    return max((a.est.field_bytes for a in maps.values()), default=0)


class Budget:
    """The accounting behind ``--memory-mb``; see the module docstring.

    ``limit_bytes`` None: unlimited (everything is accounted, nothing refused).
    ``cache_bytes`` None: the default cache (64 fields of the largest map, 256 MiB to
    1 GiB), shrunk to fit; a number: an
    explicit cache, required.  ``baseline_bytes``: the process's own memory (see
    :func:`baseline_now`).  Thread-safe.
    """

    def __init__(self, limit_bytes: int | None, *, baseline_bytes: int, workers: int = 1,
                 cache_bytes: int | None = None) -> None:
        if limit_bytes is not None and limit_bytes <= 0:
            raise ValueError(f"memory budget must be > 0 bytes, got {limit_bytes}")
        self.limit = None if limit_bytes is None else int(limit_bytes)
        self.baseline = int(baseline_bytes)
        self.workers = max(1, int(workers))
        self.cache_explicit = cache_bytes is not None
        self.cache_request = DEFAULT_CACHE_BYTES if cache_bytes is None else int(cache_bytes)
        self.maps: dict[str, _MapAccount] = {}
        self.refused = 0
        self._lock = threading.RLock()
        #: with a budget, factorizations and updates run one at a time, so their
        #: transient is reserved once, for the largest
        self.heavy = threading.RLock()
        if self.limit is not None and self._required(self.maps) > self.limit:
            raise MemoryBudgetExceeded(
                f"the memory budget {mib(self.limit)} (--memory-mb) does not hold the process itself "
                f"({mib(self.baseline)}){' and the cache ' + mib(self.cache_request) + ' (--cache-mb)' if self.cache_explicit else ''}",
                estimate_bytes=self._required(self.maps), budget_bytes=self.limit)

    # ------------------------------------------------------------ accounting
    def _need(self, maps: dict[str, _MapAccount]) -> int:
        """Everything but the default cache: baseline, maps, kept updates, solves,
        the largest transient, variants, an explicit cache."""
        total = self.baseline + (self.cache_request if self.cache_explicit else 0)
        if not maps:
            return total
        # every thread keeps a scratch per planner (maps and variants) it solved on,
        # and one solve at a time per thread allocates the rest
        ests = [a.est for a in maps.values()]
        total += self.workers * max(e.solve_bytes - e.scratch_bytes for e in ests)
        transient = 0
        for a in maps.values():
            total += a.resident() + self.workers * a.est.scratch_bytes
            transient = max(transient, a.est.transient(a.keep), a.pending)
            for res, tr in a.variants.values():
                total += res + self.workers * a.est.scratch_bytes
                transient = max(transient, tr)
        return total + transient

    def _floor(self, maps: dict[str, _MapAccount]) -> int:
        """The least a default cache keeps: :data:`CACHE_FLOOR_FIELDS` fields of the
        largest map (footprint variants may squeeze the cache down to it)."""
        if self.limit is None or self.cache_explicit:
            return 0
        return min(self._request(maps), CACHE_FLOOR_FIELDS * _largest_field(maps))

    def _request(self, maps: dict[str, _MapAccount]) -> int:
        """The cache asked for: ``--cache-mb``, else the default for these maps."""
        if self.cache_explicit:
            return self.cache_request
        return max(DEFAULT_CACHE_BYTES, min(DEFAULT_CACHE_MAX_BYTES, CACHE_DEFAULT_FIELDS * _largest_field(maps)))

    def _required(self, maps: dict[str, _MapAccount]) -> int:
        """What must fit: :meth:`_need` and the default cache's floor."""
        return self._need(maps) + self._floor(maps)

    def _cache(self, maps: dict[str, _MapAccount]) -> int:
        if self.limit is None or self.cache_explicit:
            return self._request(maps)
        return max(self._floor(maps), min(self._request(maps), self.limit - self._need(maps)))

    @property
    def cache_bytes(self) -> int:
        """The field cache's capacity the budget leaves."""
        with self._lock:
            return self._cache(self.maps)

    def committed(self) -> int:
        """Bytes accounted now (the cache at its capacity)."""
        with self._lock:
            return self._need(self.maps) + (0 if self.cache_explicit else self._cache(self.maps))

    def _refusal(self, what: str, need: int, parts: str = "",
                 maps: "dict[str, _MapAccount] | None" = None) -> MemoryBudgetExceeded:
        assert self.limit is not None
        self.refused += 1
        maps = self.maps if maps is None else maps
        used = self._need(maps) - self.baseline - (self.cache_request if self.cache_explicit else 0)
        floor = self._floor(maps)
        cache = f", cache {mib(self.cache_request)} (--cache-mb)" if self.cache_explicit else ""
        return MemoryBudgetExceeded(
            f"{what} needs an estimated {mib(need)}{' (' + parts + ')' if parts else ''}, but the memory "
            f"budget is {mib(self.limit)} (--memory-mb) and {mib(max(0, self.limit - self._required(maps)))} of "
            f"it is left (process {mib(self.baseline)}, maps and variants {mib(used)}{cache}"
            f"{', the least field cache ' + mib(floor) if floor else ''})",
            estimate_bytes=need, budget_bytes=self.limit)

    def admit(self, entries: "list[tuple[str, MapEstimate]]") -> int:
        """Account new maps; returns the keep_cells to factorize them with.

        One threshold for all of ``entries`` (the finest of :data:`KEEP_CHOICES` that
        fits beside the maps already admitted).  Raises :class:`MemoryBudgetExceeded`
        naming the first map that does not fit even keeping no update matrices;
        nothing is admitted then.
        """
        with self._lock:
            if self.limit is None:
                for name, est in entries:
                    self.maps[name] = _MapAccount(est, KEEP_DEFAULT)
                return KEEP_DEFAULT
            for kc in KEEP_CHOICES:
                trial = dict(self.maps)
                for name, est in entries:
                    trial[name] = _MapAccount(est, kc)
                if self._required(trial) <= self.limit:
                    self.maps = trial
                    return kc
            trial = dict(self.maps)
            for name, est in entries:  # the first one that breaks it, alone, at its cheapest
                before = self._required(trial)
                need, kc = min((self._required({**trial, name: _MapAccount(est, kc)}), kc) for kc in KEEP_CHOICES)
                trial[name] = _MapAccount(est, kc)
                if need > self.limit:
                    old = dict(trial)
                    del old[name]
                    kept = "no update matrices kept" if kc >= KEEP_NONE else \
                        f"update matrices {mib(est.kept_bytes[kc])} kept for subtrees of {kc}+ cells"
                    raise self._refusal(
                        f"map {name!r} ({est.height}x{est.width} cells, {est.n_free} free)", need - before,
                        f"factor, grid and index arrays {mib(est.base_bytes)}, field solves "
                        f"{mib(self.workers * est.solve_bytes)} for {self.workers} threads, factorization "
                        f"transient {mib(est.transient(kc))}, {kept}"
                        + (f", the least field cache {mib(self._floor(trial))}" if self._floor(trial) else ""), old)
            raise self._refusal("the maps together", self._required(trial) - self._required(self.maps), "", self.maps)

    def estimate(self, grid: Any) -> MapEstimate:
        """:func:`estimate_map` with a budget; :meth:`MapEstimate.unknown` without one."""
        if self.limit is None:
            occ = np.asarray(getattr(grid, "occupied", grid), dtype=bool)
            h, w = occ.shape
            return MapEstimate.unknown(h, w, int(occ.size - np.count_nonzero(occ)))
        return estimate_map(grid)

    def admit_grids(self, maps: "list[tuple[str, Any]]") -> int:
        """:meth:`admit` of grids (GridMaps or occupancy arrays): estimates them first."""
        return self.admit([(name, self.estimate(grid)) for name, grid in maps])

    def keep_of(self, name: str) -> int:
        with self._lock:
            return self.maps[name].keep

    def log_guard(self, what: str, grow: "Callable[[int], None]") -> "Callable[[Any, np.ndarray], None] | None":
        """The ``Planner(log_guard=)`` of a map or variant: admits a log-domain factor.

        The planner calls it before it builds a log-domain factor (the constructor's
        choice on mazes, a switch after a failed certificate, a maze's update): its
        symbolic analysis is admitted first (:data:`LOG_SYMBOLIC_BYTES_PER_CELL`),
        then its exact size (:func:`_log_factor_bytes`); either not fitting raises
        :class:`MemoryBudgetExceeded`, before anything is allocated.  ``grow(bytes)``
        accounts what was admitted until the planner's own figures replace it.
        None without a budget.
        """
        if self.limit is None:
            return None

        def guard(planner: Any, perm: np.ndarray) -> None:
            n = int(planner.n_free)
            with self.heavy:
                for stage, need in (("its symbolic analysis", LOG_SYMBOLIC_BYTES_PER_CELL * n), ("", 0)):
                    if not stage:  # the exact size, once the symbolic analysis fits
                        need, stage = _log_factor_bytes(planner, perm), "the factor"
                    with self._lock:
                        assert self.limit is not None
                        if self._required(self.maps) + need > self.limit:
                            raise self._refusal(f"{what}: the log-domain factor", need, stage)
                grow(need)

        return guard

    def map_guard(self, name: str) -> "Callable[[Any, np.ndarray], None] | None":
        """:meth:`log_guard` of map ``name`` (what it admits stays accounted until the
        next :meth:`factorized`)."""

        def grow(need: int) -> None:
            with self._lock:
                acc = self.maps.get(name)
                if acc is not None:
                    acc.pending = max(acc.pending, need)

        return self.log_guard(f"map {name!r}", grow)

    def factorized(self, name: str, planner: Any) -> None:
        """Record what a newly built planner of map ``name`` reports."""
        with self._lock:
            a = self.maps.get(name)
            if a is None:
                return
            a.actual = int(getattr(planner, "nbytes", 0))
            a.pending = 0
            a.peak = int(getattr(planner, "peak_bytes", 0) or a.est.total(a.keep))
            a.kept = 8 * int(getattr(getattr(planner, "factor", None), "update_entries", 0) or 0)

    def adopt(self, name: str, planner: Any) -> None:
        """Account a map whose planner was built outside the service (``add_map(planner=)``)."""
        with self._lock:
            if name not in self.maps:
                keep = int(getattr(getattr(planner, "factor", None), "keep_cells", KEEP_DEFAULT))
                self.maps[name] = _MapAccount(self.estimate(planner.occupied),
                                              keep if keep in KEEP_CHOICES else KEEP_DEFAULT)
            self.factorized(name, planner)

    def check_update(self, name: str, occupied: np.ndarray, freed: int) -> None:
        """Refuse a map update whose new version would not fit.

        The map is estimated again once its updates have freed more than
        :data:`REESTIMATE_FREED` cells or half a percent of the map since its last
        estimate, or one update frees more than :data:`OUTGROW_FREED` (it must then
        fit a fresh factorization beside the old planner); the new estimate replaces
        the map's.
        Raises :class:`MemoryBudgetExceeded` (the update is then not applied).
        """
        if self.limit is None:
            return
        with self._lock:
            acc = self.maps.get(name)
            if acc is None or (freed <= OUTGROW_FREED
                               and acc.freed + freed <= max(REESTIMATE_FREED, occupied.size // 200)):
                if acc is not None:
                    acc.freed += freed
                return
        est = estimate_map(np.asarray(occupied, dtype=bool))
        with self._lock:
            acc = self.maps.get(name)
            if acc is None:
                return
            trial = dict(self.maps)
            # so many freed cells may outgrow the factor's tree: then the new version is
            # factorized afresh while the old planner still serves
            pending = est.total(acc.keep) if freed > OUTGROW_FREED else 0
            trial[name] = _MapAccount(est, acc.keep, dict(acc.variants), 0, acc.peak, acc.kept, 0, pending)
            if self._required(trial) > self.limit:
                before = self._required({k: v for k, v in self.maps.items() if k != name})
                raise self._refusal(f"this update of map {name!r} frees {freed} cells; the new version",
                                    self._required(trial) - before,
                                    f"factor, grid and index arrays {mib(est.base_bytes)}, kept update matrices "
                                    f"{mib(est.kept_bytes[acc.keep])}", {k: v for k, v in self.maps.items()
                                                                          if k != name})
            acc.est, acc.freed, acc.pending = est, 0, max(acc.pending, pending)

    def forget(self, name: str) -> None:
        with self._lock:
            self.maps.pop(name, None)

    def admit_variant(self, name: str, key: Any, est: MapEstimate,
                      evict: "Callable[[], bool] | None" = None) -> int:
        """Account a footprint variant of map ``name``; returns its keep_cells.

        Variants use what the cache leaves.  While the variant does not fit,
        ``evict()`` (optional) drops the least recently used variant of any map
        (calling :meth:`drop_variant`) and returns True, or False when there is
        none to drop.  Raises :class:`MemoryBudgetExceeded` if it still does not fit.
        """
        with self._lock:
            acc = self.maps[name]
            keep = acc.keep
            if self.limit is None:
                acc.variants[key] = (est.resident(keep), est.transient(keep))
                return keep
            while True:
                for kc in dict.fromkeys((keep, KEEP_NONE)):
                    acc.variants[key] = (est.resident(kc), est.transient(kc))
                    if self._required(self.maps) <= self.limit:
                        return kc
                    del acc.variants[key]
                if evict is None or not evict():
                    before = self._required(self.maps)
                    acc.variants[key] = (est.resident(KEEP_NONE), est.transient(KEEP_NONE))
                    need = self._required(self.maps) - before
                    del acc.variants[key]
                    radius, stencil = key if isinstance(key, tuple) and len(key) == 2 else (key, "")
                    raise self._refusal(
                        f"the footprint variant of map {name!r} for a {radius:g} m robot ({stencil} stencil)",
                        need, "its own factor on the inflated grid, no update matrices kept")

    def variant_guard(self, name: str, key: Any) -> "Callable[[Any, np.ndarray], None] | None":
        """:meth:`log_guard` of a footprint variant (what it admits joins the variant's bytes)."""
        radius, stencil = key if isinstance(key, tuple) and len(key) == 2 else (key, "")

        def grow(need: int) -> None:
            with self._lock:
                acc = self.maps.get(name)
                if acc is not None and key in acc.variants:
                    res, tr = acc.variants[key]
                    acc.variants[key] = (res + need, tr)

        return self.log_guard(f"the {radius:g} m {stencil} variant of map {name!r}", grow)

    def variant_built(self, name: str, key: Any, planner: Any) -> None:
        """Record a footprint variant's planner."""
        with self._lock:
            acc = self.maps.get(name)
            if acc is not None and key in acc.variants:
                res, tr = acc.variants[key]
                acc.variants[key] = (max(res, int(getattr(planner, "nbytes", 0))), tr)

    def drop_variant(self, name: str, key: Any) -> None:
        with self._lock:
            acc = self.maps.get(name)
            if acc is not None:
                acc.variants.pop(key, None)

    # --------------------------------------------------------------- report
    def map_report(self, name: str) -> dict[str, Any] | None:
        with self._lock:
            a = self.maps.get(name)
            if a is None:
                return None
            return {
                "resident_bytes": int(a.resident()),
                "kept_update_bytes": int(a.kept or a.est.kept_bytes[a.keep]),
                "keep_cells": None if a.keep >= KEEP_NONE else int(a.keep),
                "estimate_bytes": int(a.est.total(a.keep)) if a.est.known else None,
                "peak_bytes": int(a.peak),
                "variants": len(a.variants),
                "variant_bytes": int(sum(r for r, _ in a.variants.values())),
            }

    def report(self) -> dict[str, Any]:
        rss, hwm = process_memory()
        with self._lock:
            committed = self.committed()
            transient = 0
            for a in self.maps.values():
                transient = max([transient, a.est.transient(a.keep), a.pending] + [t for _, t in a.variants.values()])
            return {
                "limit_bytes": self.limit,
                "baseline_bytes": self.baseline,
                "committed_bytes": int(committed),
                "available_bytes": None if self.limit is None else int(self.limit - committed),
                "cache_bytes": int(self._cache(self.maps)),
                "transient_bytes": int(transient),
                "rss_bytes": int(rss),
                "peak_rss_bytes": int(hwm),
                "refused": int(self.refused),
            }


def build_planner(grid: Any, *, keep_cells: int | None = None, progress: Any = None, **kw: Any) -> Any:
    """``Planner(grid, **kw)`` whose factor keeps update matrices for subtrees of at
    least ``keep_cells`` free cells (:data:`KEEP_NONE`: none; None: the planner's
    default); ``Planner.updated`` keeps the threshold."""
    from mu_service.planner import Planner

    if keep_cells is None or keep_cells == KEEP_DEFAULT:
        return Planner(grid, progress=progress, **kw)
    return Planner(grid, progress=progress, keep_cells=int(keep_cells), **kw)


def baseline_now() -> int:
    """The process's RSS now plus :data:`RUNTIME_RESERVE` (the baseline of a budget)."""
    return process_memory()[0] + RUNTIME_RESERVE
