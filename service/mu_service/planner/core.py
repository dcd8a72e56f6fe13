"""The μ-planner: one factorization per map, an exact field per goal, greedy ascent.

Factorization (see :mod:`.supernodal`): a multifrontal Cholesky over the grid's
nested-dissection box tree with dense BLAS-3 fronts, in double precision, and
fronts whose entries leave double range in extended range (tiles with binary
exponents, :mod:`._extended`): the factor is provably exact at any map size.
On mazes with 1-2 cell corridors (most front entries are exact zeros) the
scalar log-domain LDL^T of :mod:`.factor` is faster and is used instead
(:data:`MAZE_FRACTION`).  Every field is still accepted on its residual
certificate; a factor that is not provably exact (no floating-point status
flags on the platform) switches to the log-domain factor when one fails.

Map updates (for the service)::

    new_planner = planner.updated(new_grid, changed=[(r, c), ...])   # changed is optional

returns a new :class:`Planner` for the new map and leaves ``planner`` intact and
usable from other threads meanwhile (the two share every unchanged factor
block, read-only).  Only the fronts whose boxes contain or touch a changed cell
and their ancestors are refactorized, so a local change of ~20 cells costs a
fraction of a full factorization (bench/results/scale.md).  Cached fields of
the old planner are *not* valid for the new one: recompute them with
``new_planner.field(goal)``.  The results equal ``Planner(new_grid)``'s to
rounding; on a log-domain planner (a maze) ``updated`` refactorizes in the log
domain, and a map of another shape is factorized from scratch.
"""

from __future__ import annotations

import numbers
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from . import _kernels as K
from .errors import (
    GoalOccupied,
    GoalOutsideMap,
    InvalidRequest,
    NoValidPath,
    StartOccupied,
    StartOutsideMap,
)
from .factor import Factorization
from .field import Field
from ._memory import empty_small_pages
from ._solves import _grid_positions
from .supernodal import ExtendedBudgetExceeded, SupernodalFactor, TreeOutgrown
from .metrics import obstacle_distance, obstacle_distance_updated
from .costs import DEFAULT_COST_WEIGHT, as_cost_array, blocked_by_cost, check_cost_weight, cost_levels, diagonal_table
from .operator import CORNER_RULES, STENCILS, build_operator, free_index, move_mask
from .ordering import nested_dissection
from .path import Plan, ascend_array, make_plan

if TYPE_CHECKING:
    from ._lazy import LazyField

Cell = tuple[int, int]

#: The default corner rule: a diagonal step needs one of its two orthogonal cells free
#: (no robot fits between two diagonally touching blocked cells).
DEFAULT_CORNERS = "no-squeeze"

#: ``mode="auto"``: a map on which more than this fraction of the supernodal factor's
#: entries needs an exact recomputation (1-2 cell mazes: mostly exact zeros) gets the
#: scalar log-domain factor instead, which is faster there (bench/results/scale.md)
MAZE_FRACTION = 0.01


def _as_cell(value: Any, what: str) -> Cell:
    """Validate a (row, col) pair of integers; raise InvalidRequest naming it."""
    try:
        r, c = value
    except (TypeError, ValueError):
        raise InvalidRequest(f"{what} must be a (row, col) pair, got {value!r}") from None
    for v in (r, c):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            if isinstance(v, float) and float(v).is_integer():
                continue
            raise InvalidRequest(f"{what} must hold integer cells, got {value!r}")
    return int(r), int(c)


def _cost_layer(grid: Any, cost: Any, shape: tuple[int, ...]) -> tuple[np.ndarray | None, np.ndarray]:
    """(cost layer or None, level grid) of a Planner's map: ``cost`` if given, else the grid's."""
    if cost is None:
        cost = getattr(grid, "cost", None)
    if cost is None:
        return None, np.zeros(shape, dtype=np.uint8)
    try:
        c = as_cost_array(cost, shape)  # type: ignore[arg-type]
    except ValueError as exc:
        raise InvalidRequest(str(exc)) from None
    return c, cost_levels(c, c.shape, bool(getattr(grid, "unknown_as_free", False)))


def residual_tolerance(log_mu: np.ndarray) -> float:
    """Largest residual certificate accepted from an inexact factor.

    The log-space residual of an exact field is a few ulps of the largest
    |log u| (about 1e-11 at log u = -30,000); underflowed factor entries that
    matter leave residuals of order 1 or infinity.
    """
    fin = log_mu[np.isfinite(log_mu)]
    scale = float(-fin.min()) if fin.size else 0.0
    return 1e-9 + 1e-13 * scale


class Planner:
    """μ-planner over one occupancy grid.

    ``Planner(grid)`` builds the operator ``A = I - P`` over the free cells and
    factorizes it once; :meth:`field` and :meth:`plan` then serve any goal.
    ``grid`` is a :class:`~mu_service.planner.grid.GridMap` (or any object with a
    boolean ``occupied`` array, or the array itself; True = blocked).

    ``mode``: ``"auto"`` (the supernodal factor, or the scalar log-domain factor
    on 1-2 cell mazes where it is faster: :attr:`factor_choice` says why),
    ``"double"`` (the supernodal factor always), ``"log"`` (the scalar
    log-domain factor from the start) or ``"scalar"`` (the previous core's
    scalar double LDL^T, kept as a reference).  :meth:`updated` builds the
    planner of a new map version.

    K1 < K2 are the paper's obstacle and goal measures.  The path does not
    depend on them (``log_mu`` is their affine normalisation), but they are kept
    for :meth:`Field.mu` and for reporting.
    """

    def __init__(
        self,
        grid: Any,
        *,
        k1: float = -1.0,
        k2: float = 1.0,
        mode: str = "auto",
        progress: Callable[[float], None] | None = None,
        stencil: str = "uniform",
        corners: str = DEFAULT_CORNERS,
        cost_weight: float = DEFAULT_COST_WEIGHT,
        cost: Any = None,
        keep_cells: int | None = None,
        log_guard: Callable[["Planner", np.ndarray], None] | None = None,
        _factor: Any = None,
        _moves: np.ndarray | None = None,
    ) -> None:
        if corners not in CORNER_RULES:
            raise InvalidRequest(f"unknown corner rule {corners!r}; expected one of {list(CORNER_RULES)}")
        if stencil not in STENCILS:
            raise InvalidRequest(f"unknown stencil {stencil!r}; expected one of {sorted(STENCILS)}")
        if not (np.isfinite(k1) and np.isfinite(k2)) or not k2 > k1:
            raise InvalidRequest(f"need finite K1 < K2, got K1={k1!r}, K2={k2!r}")
        if mode not in ("auto", "double", "log", "scalar"):
            raise ValueError(f"mode must be 'auto', 'double', 'log' or 'scalar', got {mode!r}")
        occ = getattr(grid, "occupied", grid)
        occ = np.asarray(occ)
        if occ.ndim != 2 or occ.size == 0:
            raise InvalidRequest(f"occupancy grid must be a non-empty 2-D array, got shape {occ.shape}")
        self.grid = grid
        self.k1 = float(k1)
        self.k2 = float(k2)
        self.mode = mode
        #: event weights: "uniform" (the paper's 1/8) or "isotropic" (4/20 straight,
        #: 1/20 diagonal); see operator.STENCILS
        self.stencil = stencil
        self.weights = STENCILS[stencil]
        self.occupied = np.ascontiguousarray(occ, dtype=bool)
        #: the cost layer (Nav2 units, uint8 (H, W)) or None: the grid's, or ``cost``
        self.cost, self.level = _cost_layer(grid, cost, self.occupied.shape)
        if self.cost is not None:  # its blocked cells are blocked (a GridMap has them already)
            self.occupied = self.occupied | blocked_by_cost(self.cost, bool(getattr(grid, "unknown_as_free", False)))
        self.free = ~self.occupied
        self.shape = self.occupied.shape
        #: the corner rule: "allow", "no-squeeze" or "forbid" (see operator.move_mask)
        self.corners = corners
        #: the automaton's events: bit d of moves[r, c] is the move NEIGHBOURS[d]
        self.moves = move_mask(self.free, corners) if _moves is None else _moves
        #: decay rate of the field per cell of cost 252 (see mu_service.planner.costs)
        self.cost_weight = check_cost_weight(cost_weight)
        #: the diagonal of each free cell is dlut[level[r, c]] = 1 / (1 - k): 1 at cost 0
        self.dlut = diagonal_table(self.cost_weight, stencil)
        #: update matrices of subtrees with at least this many free cells are kept for
        #: fast :meth:`updated` (None: the factor's default); memory against update speed
        self.keep_cells = None if keep_cells is None else int(keep_cells)
        t0 = time.perf_counter()
        self.n_free = int(np.count_nonzero(self.free))
        self._index: np.ndarray | None = None
        self._rowcol: tuple[np.ndarray, np.ndarray] | None = None
        self.factor: Any = None
        #: why this factor (empty: the default for the mode)
        self.factor_choice = ""
        if _factor is not None:
            self.factor = _factor
        elif self.n_free:
            if mode in ("auto", "double"):
                # multifrontal Cholesky by dense fronts (see .supernodal), extended range where needed
                keep: dict[str, Any] = {} if self.keep_cells is None else {"keep_cells": self.keep_cells}
                try:
                    self.factor = SupernodalFactor(self.free, progress=progress, stencil=stencil, moves=self.moves,
                                                   level=self.level, dlut=self.dlut,
                                                   max_suspicious=MAZE_FRACTION if mode == "auto" else None, **keep)
                except ExtendedBudgetExceeded as e:
                    # 1-2 cell mazes: the scalar log-domain factor is faster (bench/results/scale.md)
                    self.factor_choice = f"log: {e}"
                if self.factor is None:  # built outside the except clause: the attempt is freed first
                    perm = nested_dissection(self.free)
                    if log_guard is not None:
                        log_guard(self, perm)  # may refuse (a memory budget)
                    self.factor = Factorization(self._operator(), perm, mode="log", progress=progress)
            else:
                # the scalar up-looking LDL^T: the log-domain factor ("log") and
                # its double-precision twin kept as a reference ("scalar")
                A = self._operator()
                perm = nested_dissection(self.free)
                self.factor = Factorization(A, perm, mode="log" if mode == "log" else "double",
                                            progress=progress)
        #: called with (planner, elimination order) before any log-domain factor is built
        self.log_guard = log_guard
        if self.factor is not None:
            self._set_positions(self.factor.perm)
        self.factor_seconds = time.perf_counter() - t0
        self._distance: np.ndarray | None = None
        self._lock = threading.Lock()

    def _operator(self, free: np.ndarray | None = None, moves: np.ndarray | None = None,
                  level: np.ndarray | None = None) -> Any:
        """The CSR operator ``S = D - P`` of this planner's map (or of the given arrays)."""
        free = self.free if free is None else free
        moves = self.moves if moves is None else moves
        level = self.level if level is None else level
        A, _ = build_operator(free, self.stencil, moves=moves, diag=self.dlut[level])
        return A

    def _set_positions(self, perm: np.ndarray) -> None:
        # flat grid position of each permuted unknown (plain and one-cell padded grid)
        cells = getattr(self.factor, "cells", None)
        self._pos = cells if cells is not None else np.flatnonzero(self.free.ravel())[perm]
        # ... and the free cells row by row (the certificate's scan): columns and row pointers
        self._pos_pad, self._free_rows, self._free_cols = _grid_positions(self.free, self._pos)
        #: scratch of the solves, one [padded u, mantissas, exponents] per concurrent solve
        #: (taken and given back under the lock; :meth:`updated` may hand one to the new
        #: planner): warm memory instead of fresh pages for every planner's first field
        self._upads: list[list[Any]] = []
        self._upads_lock = threading.Lock()

    def _free_index(self, r: int, c: int) -> int:
        """Unknown index of the free cell (r, c) (row-major), without :attr:`index`."""
        lo, hi = int(self._free_rows[r]), int(self._free_rows[r + 1])
        return lo + int(np.searchsorted(self._free_cols[lo:hi], c))

    @property
    def index(self) -> np.ndarray:
        """(H, W) unknown index of each free cell (row-major), -1 elsewhere."""
        if self._index is None:
            self._index = free_index(self.free)
        return self._index

    @property
    def rows(self) -> np.ndarray:
        return self._cells()[0]

    @property
    def cols(self) -> np.ndarray:
        return self._cells()[1]

    def _cells(self) -> tuple[np.ndarray, np.ndarray]:
        if self._rowcol is None:
            self._rowcol = np.nonzero(self.free)
        return self._rowcol

    # --------------------------------------------------------------- updates
    def updated(self, grid_or_occupied: Any, *, changed: Iterable[Cell] | None = None,
                cost: Any = None) -> "Planner":
        """A new Planner for a new version of the map, reusing this one's work.

        ``grid_or_occupied`` is the new map (a GridMap, an object with a boolean
        ``occupied`` array, or the array itself) of the same shape; its cost
        layer is the GridMap's (``cost`` overrides it; a bare array keeps this
        planner's layer).  ``changed`` optionally lists the (row, col) cells
        that differ (they are checked against the grids' difference, which is
        always computed: it costs a millisecond at 1024²).  ``self`` is not
        modified and stays valid: it can keep answering, from any thread, while
        the new Planner is built.  The corner rule, stencil and cost weight carry
        over.

        With the (default) supernodal double factor, only the fronts whose
        boxes grown by one cell contain a changed cell (a change of state or of
        cost), and their ancestors, are recomputed (see
        :meth:`.supernodal.SupernodalFactor.updated`): a changed cell is an
        orthogonal cell of the diagonal moves between its neighbours, and each
        of those neighbours lies in such a box, so their rows are assembled
        again too.  The results equal, to rounding, those of
        ``Planner(new_grid)`` (which may order the unknowns differently).  A
        planner on a log-domain factor (a maze) refactorizes the new map in the
        log domain; a map of another shape is factorized from scratch.
        """
        occ = getattr(grid_or_occupied, "occupied", grid_or_occupied)
        occ = np.ascontiguousarray(np.asarray(occ), dtype=bool)
        if cost is None and getattr(grid_or_occupied, "cost", None) is None and not hasattr(grid_or_occupied, "level"):
            cost = self.cost  # a bare occupancy: the cost layer stays
        kw: dict[str, Any] = dict(k1=self.k1, k2=self.k2, stencil=self.stencil, corners=self.corners,
                                  cost_weight=self.cost_weight, cost=cost, keep_cells=self.keep_cells,
                                  log_guard=self.log_guard)
        if occ.shape != self.shape or self.factor is None or not np.any(~occ):
            return Planner(grid_or_occupied, mode=self.mode, **kw)
        new_cost, level = _cost_layer(grid_or_occupied, cost, occ.shape)
        if new_cost is not None:
            occ = occ | blocked_by_cost(new_cost, bool(getattr(grid_or_occupied, "unknown_as_free", False)))
        free = ~occ
        diff = np.argwhere((occ != self.occupied) | ((level != self.level) & free))
        if changed is not None:
            listed = {_as_cell(c, "changed cell") for c in changed}
            missing = [tuple(map(int, d)) for d in diff if tuple(map(int, d)) not in listed]
            if missing:
                raise InvalidRequest(f"changed omits {len(missing)} differing cells, e.g. {missing[0]}")
        t0 = time.perf_counter()
        factor: Any = None
        moves = move_mask(free, self.corners)
        if not diff.size:
            factor = self.factor  # immutable: shared
        elif not np.any(free):
            factor = None
        elif isinstance(self.factor, SupernodalFactor):
            try:
                factor = self.factor.updated(free, diff[:, 0], diff[:, 1], moves=moves, level=level, dlut=self.dlut)
            except TreeOutgrown:
                factor = None
        elif self.factor.kind == "log":
            perm = nested_dissection(free)
            if self.log_guard is not None:  # a new log factor beside this one (same size to ~the change)
                self.log_guard(self, perm)
            A = self._operator(free, moves, level)
            factor = Factorization(A, perm, mode="log")
        if factor is None:
            p = Planner(grid_or_occupied, mode=self.mode, **kw)
        else:
            p = Planner(grid_or_occupied, mode=self.mode, _factor=factor, _moves=moves, **kw)
            p.factor_seconds = time.perf_counter() - t0
            self._hand_scratch(p, diff)
        old = self._distance
        if old is not None:  # the obstacle distance, recomputed around the change only
            moved = np.argwhere(occ != self.occupied)
            p._distance = obstacle_distance_updated(old, occ, moved[:, 0], moved[:, 1]) if moved.size else old
        return p

    def _hand_scratch(self, new: "Planner", changed: np.ndarray) -> None:
        """Give one of this planner's idle solve scratches (padded u, extended vectors) to ``new`` (same shape; its
        first field then writes warm memory instead of faulting in a fresh buffer).

        Only a buffer no solve is using is taken (in use, it is not in the pool), and
        it leaves this planner's pool: a buffer is never shared.  The cells that
        ``new`` blocks (among ``changed``) are zeroed: the solves leave blocked cells
        at 0 and never write them.
        """
        with self._upads_lock:
            scratch = self._upads.pop() if self._upads else None
        if scratch is None:
            return
        r, c = changed[:, 0], changed[:, 1]
        gone = new.occupied[r, c]
        scratch[0][r[gone] + 1, c[gone] + 1] = 0.0
        with new._upads_lock:
            new._upads.append(scratch)

    # ------------------------------------------------------------------ info
    @property
    def factor_kind(self) -> str:
        """"double" or "log" (the current factor; may switch once, see field())."""
        return self.factor.kind if self.factor is not None else "empty"

    @property
    def nbytes(self) -> int:
        f = self.factor.nbytes if self.factor is not None else 0
        h, w = self.shape
        # positions (plain, padded, row-major) and one thread's padded u scratch
        grids = self.occupied.nbytes * 2 + self.moves.nbytes + self.level.nbytes
        return int(f + self._pos.nbytes * 2 + self._free_cols.nbytes + 8 * (h + 2) * (w + 2) + grids
                   if self.factor is not None else grids)

    @property
    def peak_bytes(self) -> int:
        """Accounted high-water mark of the factorization that built this planner (its
        factor's ``peak_bytes`` beside the planner's masks; a log-domain factor: its size)."""
        grids = self.occupied.nbytes * 2 + self.moves.nbytes + self.level.nbytes
        f = self.factor
        if f is None:
            return grids
        if hasattr(f, "peak_bytes"):
            return int(f.peak_bytes + grids)
        # the scalar factor: its arrays, plus the operator, its permuted copy and the
        # symbolic analysis it is built from (about 400 bytes per unknown)
        return int(self.nbytes + 400 * self.n_free)

    @classmethod
    def estimate_bytes(cls, grid: Any, *, keep_cells: "int | Sequence[int] | None" = None,
                       corners: str = DEFAULT_CORNERS, threads: int = 2, cost: Any = None) -> Any:
        """Memory of ``Planner(grid, keep_cells=..., corners=...)`` before anything large
        is allocated (:class:`._memory.PlannerEstimate`: ``resident``, ``peak``,
        ``kept_updates``, ``update_peak``, ``solve``, ``seconds``), from the symbolic
        analysis only; ``keep_cells`` a sequence gives a dict per threshold."""
        from ._memory import PlannerEstimate

        occ = np.ascontiguousarray(np.asarray(getattr(grid, "occupied", grid)), dtype=bool)
        cost_arr, level = _cost_layer(grid, cost, occ.shape)
        if cost_arr is not None:
            occ = occ | blocked_by_cost(cost_arr, bool(getattr(grid, "unknown_as_free", False)))
        free = ~occ
        h, w = occ.shape
        kc: Any = 6000 if keep_cells is None else keep_cells
        est = SupernodalFactor.estimate(free, moves=move_mask(free, corners), keep_cells=kc, threads=threads)
        n = int(np.count_nonzero(free))
        grids = 4 * h * w
        planner = 16 * n + 4 * n + 8 * (h + 1) + 8 * (h + 2) * (w + 2) + grids

        def one(e: Any) -> Any:
            return PlannerEstimate(factor=e, planner=planner, grids=grids)

        return {k: one(e) for k, e in est.items()} if isinstance(est, dict) else one(est)

    @property
    def distance(self) -> np.ndarray:
        """Obstacle distance of every cell (cells; border counts as boundary)."""
        if self._distance is None:
            with self._lock:
                if self._distance is None:
                    self._distance = obstacle_distance(self.occupied)
        return self._distance

    # ------------------------------------------------------------ validation
    def _check(self, cell: Any, outside: type, occupied: type, what: str) -> Cell:
        r, c = _as_cell(cell, what)
        h, w = self.shape
        if not (0 <= r < h and 0 <= c < w):
            raise outside(f"{what} {(r, c)} is outside the {h}x{w} map")
        if self.occupied[r, c]:
            raise occupied(f"{what} {(r, c)} is an occupied cell")
        return r, c

    def _goals(self, goal: Any) -> list[Cell]:
        if isinstance(goal, tuple) and len(goal) == 2 and not isinstance(goal[0], (tuple, list)):
            return [self._check(goal, GoalOutsideMap, GoalOccupied, "goal")]  # the common case, fast
        g = np.asarray(goal, dtype=object) if not isinstance(goal, np.ndarray) else goal
        if g.ndim == 1:
            cells = [goal]
        elif g.ndim == 2 and g.shape[1] == 2 and g.shape[0] >= 1:
            cells = list(goal)
        else:
            raise InvalidRequest(f"goal must be a (row, col) pair or a list of them, got {goal!r}")
        out = [self._check(c, GoalOutsideMap, GoalOccupied, "goal") for c in cells]
        return sorted(set(out))

    # ----------------------------------------------------------------- field
    def field(self, goal: Cell | Sequence[Cell]) -> Field:
        """The exact log-μ field of a goal cell or goal set (see :class:`Field`).

        With a double factor, the field is accepted only if its residual
        certificate is within :func:`residual_tolerance` (a double factor with
        entries near underflow, ``factor.exact == False``, may fail it);
        otherwise the planner switches, once and for good, to a log-domain
        factor and solves again.
        """
        goals = self._goals(goal)
        t0 = time.perf_counter()
        factor = self.factor
        assert factor is not None  # a valid goal means a free cell exists
        f = self._field(goals, factor, t0)
        if factor.kind == "double" and not (f.residual <= 1e-9 or f.residual <= residual_tolerance(f.log_mu)):
            self._switch_to_log(factor)
            assert self.factor is not None
            f = self._field(goals, self.factor, t0)
        return f

    def verify(self) -> str:
        """Settle the factor now rather than at some later query.

        A double factor with entries near underflow (``factor.tiny > 0``: very
        large open maps, narrow mazes) is checked on the fields of two far-apart
        goals, the first and the last free cell in row-major order, whose fields
        span the widest range; if either fails its certificate the planner
        switches to the log-domain factor here (see :meth:`field`), instead of
        inside the first plan query that needs it.  Other fields are still
        checked one by one as always.  Returns :attr:`factor_kind`.
        """
        f = self.factor
        if f is not None and f.kind == "double" and getattr(f, "tiny", 0) > 0:
            cells = np.flatnonzero(self.free.ravel())
            w = self.shape[1]
            for q in (int(cells[0]), int(cells[-1])):
                self.field((q // w, q % w))
                if self.factor_kind != "double":
                    break
        return self.factor_kind

    def _switch_to_log(self, failed: Factorization) -> None:
        with self._lock:
            if self.factor is failed:
                if self.log_guard is not None:
                    self.log_guard(self, failed.perm)
                A = self._operator()
                # same elimination order, so the unknowns' grid positions stay valid
                factor = Factorization(A, failed.perm, mode="log")
                self.factor = factor
                self.factor_seconds += factor.seconds

    def lazy_field(self, goal: Cell) -> "LazyField | None":
        """The field of one goal cell, solved only where an ascent goes
        (:class:`._lazy.LazyField`: ``ascend`` gives the path :meth:`field` gives,
        after ~10 % of its work), or None when this factor cannot prove it exact
        (then use :meth:`field`, whose certificate decides)."""
        g = self._check(goal, GoalOutsideMap, GoalOccupied, "goal")
        factor = self.factor
        if not isinstance(factor, SupernodalFactor) or not factor.exact:
            return None
        from ._lazy import LazyField

        return LazyField(factor, g, int(factor.iperm[self._free_index(*g)]), self._pos,
                         (self._free_rows, self._free_cols, factor.iperm), self.shape)

    def fields(self, goals: Sequence[Cell]) -> list[Field]:
        """``[self.field(g) for g in goals]`` for single goal cells, solved together
        where the factor allows it (:mod:`._multisolve`: one backward pass over a
        supernodal factor for all of them); each field is accepted on its own
        residual certificate as in :meth:`field` (one that fails it is solved again
        by :meth:`field`, which may switch to the log-domain factor)."""
        return list(self.iter_fields(goals))

    def iter_fields(self, goals: Sequence[Cell]) -> Iterator[Field]:
        """:meth:`fields` one by one, each as soon as it is ready (all goals are
        checked first)."""
        cells = [self._check(g, GoalOutsideMap, GoalOccupied, "goal") for g in goals]
        factor = self.factor
        if len(cells) < 2 or not isinstance(factor, SupernodalFactor):
            for g in cells:
                yield self.field(g)
            return
        from ._multisolve import blocked_cells, solve_many

        t0 = time.perf_counter()
        grid = (self.shape, *blocked_cells(self.free), self.moves, self.level, self.dlut,
                self._free_rows, self._free_cols)
        for g, (log_mu, residual) in zip(cells, solve_many(factor, [self._free_index(*g) for g in cells], self._pos,
                                                           self._pos_pad, grid, self.weights)):
            gmask = np.zeros(self.shape, dtype=bool)
            gmask[g] = True
            f = _sealed_field([g], gmask, log_mu, residual, "extended", factor, t0)
            if factor.kind == "double" and not (f.residual <= 1e-9 or f.residual <= residual_tolerance(f.log_mu)):
                f = self.field(g)
            yield f

    def _field(self, goals: list[Cell], factor: Factorization, t0: float) -> Field:
        h, w = self.shape
        gmask = np.zeros(self.shape, dtype=bool)
        for r, c in goals:
            gmask[r, c] = True
        # Only goal cells with a non-goal neighbour carry flux; the rest of a goal
        # region is at u = 1 by harmonicity, so it is left out of the dense system.
        src = []
        for r, c in goals:
            edge = False
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if (dr or dc) and not (0 <= rr < h and 0 <= cc < w and gmask[rr, cc]):
                        edge = True
            if edge:
                src.append(self._free_index(r, c))
        if not src:  # cannot happen on a finite grid, kept for safety
            src = [self._free_index(r, c) for r, c in goals]
        # a new grid per field, first-touch memory more often than not (see empty_small_pages)
        log_mu = empty_small_pages(h * w).reshape(self.shape)
        log_mu.fill(-np.inf)
        # u on the padded grid, reused: the solve writes every free cell, the
        # blocked cells and the padding stay 0; one buffer per concurrent solve
        with self._upads_lock:
            scratch = self._upads.pop() if self._upads else None
        if scratch is None:
            scratch = [np.zeros((h + 2, w + 2)), None, None]
        upad = scratch[0]
        kw: dict[str, Any] = {}
        if isinstance(factor, SupernodalFactor):
            if scratch[1] is None or len(scratch[1]) < factor.n:  # room for a few more cells after updates
                cap = factor.n + max(1024, factor.n >> 8)
                scratch[1:] = [np.empty(cap), np.empty(cap, dtype=np.int64)]
            kw["out"] = (scratch[1], scratch[2])
        try:
            how, xm, xe = factor.solve_into(src, self._pos, log_mu.reshape(-1), self._pos_pad, upad.reshape(-1),
                                            **kw)
            return self._certify(goals, gmask, log_mu, upad, xm, xe, how, factor, t0)
        finally:
            with self._upads_lock:
                self._upads.append(scratch)

    def _certify(self, goals: list[Cell], gmask: np.ndarray, log_mu: np.ndarray, upad: np.ndarray,
                 xm: np.ndarray, xe: np.ndarray, how: str, factor: Any, t0: float) -> Field:
        """The Field of a solve (log μ and u written, by :meth:`_field` or
        :meth:`iter_fields`), with its residual certificate."""
        # goal cells are exactly u = 1 (goal-region interiors included)
        for r, c in goals:
            log_mu[r, c] = 0.0
            upad[r + 1, c + 1] = 1.0
        residual = float(K.residual_padded(log_mu, upad, self.moves, self.level, self.dlut, gmask, self._pos_pad,
                                            xm, xe, self._free_rows, self._free_cols, *self.weights))
        return _sealed_field(goals, gmask, log_mu, residual, how, factor, t0)

    def field_double(self, goal: Cell) -> np.ndarray:
        """Plain double-precision μ-normalised field ``u`` (for comparison only)."""
        (g,) = self._goals(goal)
        assert self.factor is not None
        b = np.zeros(self.n_free)
        b[self.index[g]] = 1.0
        with np.errstate(all="ignore"):
            x = self.factor.solve_double(b)
            x = x / x[self.index[g]]
        u = np.zeros(self.shape)
        u[self.rows, self.cols] = x
        return u

    # ------------------------------------------------------------------ plan
    def plan(self, start: Cell, goal: Cell | Sequence[Cell], *, field: Field | None = None) -> Plan:
        """Greedy ascent from ``start`` on the field of ``goal`` (eq. 30).

        Raises StartOutsideMap, StartOccupied, GoalOutsideMap, GoalOccupied or
        NoValidPath (start not connected to the goal).
        """
        s = self._check(start, StartOutsideMap, StartOccupied, "start")
        if field is None:
            field = self.field(goal)
        else:
            goals = self._goals(goal)
            if tuple(goals) != field.goals:
                raise InvalidRequest(f"field is for goals {field.goals}, not {tuple(goals)}")
        if not np.isfinite(field.log_mu[s]):
            raise NoValidPath(f"start {s} is not connected to the goal {self._goal_text(field)}")
        cells = ascend_array(field, self.moves, s)
        if cells is None:  # pragma: no cover - excluded by the maximum principle
            raise NoValidPath(f"greedy ascent from {s} stalled (field residual {field.residual:.3g})")
        return make_plan(cells, field, self.distance)

    @staticmethod
    def _goal_text(field: Field) -> str:
        g = field.goals
        return str(g[0]) if len(g) == 1 else f"set of {len(g)} cells"


def _sealed_field(goals: Sequence[Cell], gmask: np.ndarray, log_mu: np.ndarray, residual: float, how: str,
                  factor: Any, t0: float) -> Field:
    """The Field of a solve's outputs and certificate, its arrays made read-only."""
    log_mu.setflags(write=False)
    gmask.setflags(write=False)
    return Field(log_mu=log_mu, goals=tuple(goals), residual=residual, seconds=time.perf_counter() - t0,
                 method=f"{factor.kind}-factor/{how}-substitution", goal_mask=gmask)


__all__ = ["Planner", "Cell"]
