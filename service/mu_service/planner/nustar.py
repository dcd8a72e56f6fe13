"""ν* — the baseline planner the paper compares μ-planner against.

ν* (Chattopadhyay, Mallapragada and Ray, *ν\\*: a robot path planning algorithm
based on renormalised measure of probabilistic regular languages*, Int. J.
Control 2009) as the μ-planner paper summarises it in its §3.  This module is a
self-contained re-implementation for the benchmark in ``bench/paper.py``; it
imports only numpy and scipy.

Grid model (eq. 16)
-------------------
Every cell of the ``H×W`` grid, free or occupied, is a state; cell ``(r, c)`` is
state ``r*W + c``.  There are no border states: a cell on the edge simply has
fewer neighbours.  One extra state, ``Ob`` (index ``H*W``), is the collision
state.

* A **free** cell ``i`` has one *controllable* move to each of its ``n_i`` 8-
  neighbours that lie inside the grid (``n_i`` is 8 inside, 5 on an edge, 3 in a
  corner).  Free neighbours and occupied neighbours alike: moving into an
  obstacle is allowed by the plant and has to be disabled by the supervisor.
  With every move enabled (the initial supervisor) each move has probability
  ``π_ij = 1/n_i`` — eq. 16's ``1/|enabled controllable moves|`` evaluated for
  the all-enabled plant.  **Disabling** a move does *not* renormalise the
  others: as the issue specifies, the probability ``π_ij`` of a disabled move is
  added to the self-loop ``π_ii`` (the robot stays put instead).  This is the
  supervisory-control convention of Chattopadhyay & Ray's language-measure
  optimal control, where disabling an event makes the state re-enter itself.
  So every row of Π keeps summing to 1.
* An **occupied** cell has no controllable moves, only one *uncontrollable*
  event, with probability 1, to ``Ob``.
* ``Ob`` is **absorbing**: a self-loop with probability 1, and ``χ(Ob) = 0``.
  So Π is a proper stochastic matrix on ``H*W + 1`` states, ``(1−θ)Π`` has every
  row summing to ``1−θ < 1`` for ``θ ∈ (0, 1]`` (strictly substochastic), its
  spectral radius is ``1−θ`` and ``I − (1−θ)Π`` is invertible (strictly
  diagonally dominant by rows, in fact).  ``Ob`` carries no measure:
  ``ν(Ob) = θ·0 + (1−θ)ν(Ob)`` gives ``ν(Ob) = 0``, hence every occupied cell
  has exactly ``ν = −θ``.  (Giving ``Ob`` an empty row instead would yield the
  same ν; the self-loop keeps Π stochastic.)

Characteristic vector (eq. 17): ``χ = +1`` on the goal, ``−1`` on occupied
cells, ``0`` on other free cells and on ``Ob``.

Measure (eq. 18): ``ν = θ [I − (1−θ)Π]⁻¹ χ``, one sparse LU (SuperLU via
:func:`scipy.sparse.linalg.splu`) per solve.

Supervisor loop
---------------
1. Start with every controllable move enabled; solve for ν.
2. For every controllable move ``i→j`` with ``d = ν_j − ν_i``: *enable* it if
   ``d > tol``, *disable* it if ``d < −tol``, and otherwise (a tie, ``|d| ≤
   tol``) keep its current state.  Re-solve.  ("Disable where ν_i > ν_j" in the
   issue; a move to a better cell is re-enabled — this is the policy-iteration
   step of language-measure optimal control.)
3. Stop when two successive enabled/disabled sets are equal (``converged``).

The **tolerance** is relative to the scale of the current measure::

    tol = rtol * max(|ν|)            (rtol defaults to 1e-9)

``max|ν| ≥ θ`` always (occupied cells have ``ν = −θ``), so the test scales with
θ, as ν itself does.  A strict ``d > 0`` comparison flips moves between cells
whose ν differ only by round-off and can oscillate forever; with the tolerance
and "keep the current choice on ties", a move changes only on a real
difference.  As a second guard the loop remembers (a hash of) every supervisor
it has visited and stops with ``reason="supervisor cycle ..."`` when one
repeats, and it stops after ``max_iter`` iterations with
``reason="iteration cap ..."``.  Neither case is ``converged``.

Path
----
Greedy ascent on the final ν from the start: at each step move along the
enabled move whose target has the largest ν; targets within a relative
``rtol`` of the largest (``ν ≥ top − rtol·|top|``) count as tied and the first in
move order wins (N, S, W, E, then NW, NE, SW, SE), so round-off never picks the
direction (cells next to the goal, for instance, all have exactly the same ν in
exact arithmetic).  The target must have *strictly* larger ν than the current
cell.  The ascent stops with a failure reason if no enabled move
increases ν (a local maximum, or a flat ν where it underflowed — reported as
underflow when ν there is below the smallest normal float), if a cell repeats,
or after ``H*W`` steps.  A failed ascent is a *result* (``success=False`` with
the reason), never an exception and never a hang.

θ* — what we compute
--------------------
Chattopadhyay & Ray's θ* is a *closed-form critical lower bound* of the
termination probability: from norm bounds on the inverse of the plant matrix
(involving its Cesàro limit) they derive a θ* such that, for every
``θ ∈ (0, θ*]``, the optimal supervisor is the same as in the limit θ → 0; the
ν* paper recomputes that bound at every supervisor iteration.  We do **not**
implement that bound.  Instead, at every iteration, for the current supervisor,
:func:`estimate_theta` computes an *empirical* critical θ:

    θ*  =  the largest θ in [theta_min, theta_max] at which ν_θ decides every
           controllable move the way ν_{θ/10} does, wherever ν_{θ/10} decides
           it at all,

where a move ``i→j`` is *decided* by ν as "enable" if ``ν_j − ν_i > tol``,
"disable" if ``ν_j − ν_i < −tol`` and undecided (a tie) otherwise — the update
rule of the supervisor loop.  So θ agrees with θ/10 when it gives the same
enable/disable decision on every move that θ/10 decides: a sign conflict is a
disagreement, and so is a move that θ/10 decides but θ leaves as a tie (ν
decays along the path faster for larger θ and far-away differences drop under
the tolerance — information lost).  A move that θ/10 leaves as a tie is not
compared: the differences of ν shrink in proportion to θ as θ → 0, so at θ/10
some differences fall under the (fixed, relative-to-max|ν|) tolerance without
any change in the ordering.

θ* is found by bisection on ``log10 θ`` to a resolution of
``theta_resolution`` decades (0.1 by default).  If agreement already holds at
``theta_max`` that is θ*; if it fails even at ``theta_min`` we use
``theta_min`` and record the note in ``NuStarResult.theta_notes`` (typically the
first, all-enabled iteration, whose far-field ordering is decided by
differences too small to settle at any θ).  Each bisection probe costs up to
two sparse factorizations (θ and θ/10, cached), so, like the paper's, this
variant is expensive on purpose: some 10-20 solves per iteration instead of
one.  Differences from the closed-form bound:
ours is a numerical test on the actual map rather than a guaranteed bound; it
assumes agreement is monotone in θ (bisection finds *a* boundary, not
necessarily the largest agreeing θ if agreement comes and goes); "agree"
compares the decisions on the controllable moves — the sign of ``ν_j − ν_i``
beyond the tolerance between neighbours — not the full total order of ν; and
it is meant to be much larger (closer to the usable θ) than the analytical
bound, which is very conservative.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import splu

from .errors import (
    GoalOccupied,
    GoalOutsideMap,
    InvalidRequest,
    StartOccupied,
    StartOutsideMap,
)
from .metrics import PathMetrics, obstacle_distance, path_metrics
from .operator import CORNER_RULES, NEIGHBOURS, move_mask

#: The 8 move directions (dr, dc), in tie-break order: straight moves first.
OFFSETS: tuple[tuple[int, int], ...] = (
    (-1, 0),
    (1, 0),
    (0, -1),
    (0, 1),
    (-1, -1),
    (-1, 1),
    (1, -1),
    (1, 1),
)

#: bit of each move in operator.move_mask
_BIT_OF = {d: i for i, d in enumerate(NEIGHBOURS)}

DEFAULT_RTOL = 1e-9
DEFAULT_MAX_ITER = 200
DEFAULT_THETA_MIN = 1e-6
DEFAULT_THETA_MAX = 0.5
DEFAULT_THETA_RESOLUTION = 0.1


# ---------------------------------------------------------------------------
# inputs


def _occupancy(grid: Any) -> np.ndarray:
    """A (H, W) bool array, True = blocked, from a GridMap-like or an array."""
    occ = getattr(grid, "occupied", grid)
    occ = np.asarray(occ)
    if occ.ndim != 2 or occ.shape[0] < 1 or occ.shape[1] < 1:
        raise InvalidRequest(f"occupancy must be a non-empty 2-D array, got shape {occ.shape}")
    return occ.astype(bool, copy=False)


def _cell(value: Any, shape: tuple[int, int], what: str) -> tuple[int, int]:
    try:
        r, c = value
        r_i, c_i = int(r), int(c)
    except (TypeError, ValueError):
        raise InvalidRequest(f"{what} must be a (row, col) pair, got {value!r}") from None
    if (r_i, c_i) != (r, c):
        raise InvalidRequest(f"{what} must have integer coordinates, got {value!r}")
    h, w = shape
    if not (0 <= r_i < h and 0 <= c_i < w):
        err = StartOutsideMap if what == "start" else GoalOutsideMap
        raise err(f"{what} {(r_i, c_i)} is outside the {h}x{w} map")
    return r_i, c_i


def _check_theta(theta: float) -> float:
    t = float(theta)
    if not (0.0 < t <= 1.0) or math.isnan(t):
        raise InvalidRequest(f"theta must be in (0, 1], got {theta!r}")
    return t


# ---------------------------------------------------------------------------
# the model


class NuStarModel:
    """The PFSA of one map and goal: Π's structure, χ, and sparse solves.

    Moves are indexed ``cell*8 + k`` for direction ``OFFSETS[k]``; ``valid`` is
    True for the controllable moves that exist (free source, target in grid).
    """

    def __init__(self, occupied: np.ndarray, goal: tuple[int, int], corners: str = "allow") -> None:
        if corners not in CORNER_RULES:
            raise InvalidRequest(f"unknown corner rule {corners!r}; expected one of {list(CORNER_RULES)}")
        occ = np.asarray(occupied, dtype=bool)
        self.corners = corners
        self.occupied = occ
        self.shape = occ.shape
        h, w = occ.shape
        n = h * w
        self.n_cells = n
        self.ob = n  # index of the collision state
        self.goal = goal
        rr, cc = np.divmod(np.arange(n), w)
        free = ~occ.ravel()
        dst = np.full((n, 8), -1, dtype=np.int64)
        for k, (dr, dc) in enumerate(OFFSETS):
            r2, c2 = rr + dr, cc + dc
            inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
            dst[inside, k] = r2[inside] * w + c2[inside]
            if dr and dc and corners != "allow":
                # a diagonal move past a blocked corner cell collides with it: its
                # target is that (first blocked) orthogonal cell, whose ν is -θ
                ra = np.clip(rr + dr, 0, h - 1) * w + cc  # the cell (r + dr, c)
                cb = rr * w + np.clip(cc + dc, 0, w - 1)  # the cell (r, c + dc)
                a_blk = ~free[ra]
                b_blk = ~free[cb]
                hit = inside & ((a_blk & b_blk) if corners == "no-squeeze" else (a_blk | b_blk))
                dst[hit, k] = np.where(a_blk[hit], ra[hit], cb[hit])
        in_grid = dst >= 0
        n_nbr = in_grid.sum(axis=1)  # n_i: 3, 5 or 8
        valid = in_grid & free[:, None]
        self.valid = valid.ravel()  # (8n,)
        self.move_ids = np.flatnonzero(self.valid)
        self.src = self.move_ids // 8
        self.dst = dst.ravel()[self.move_ids]
        self.prob = 1.0 / n_nbr[self.src]  # eq. 16 with all moves enabled
        self.dst_table = dst  # (n, 8), -1 outside the grid

        occ_idx = np.flatnonzero(~free)
        free_idx = np.flatnonzero(free)
        self.free_idx = free_idx
        self.occ_idx = occ_idx
        m = len(self.move_ids)
        # Fixed sparsity pattern of A = I - (1-θ)Π: moves, then the diagonal of
        # every state (cells and Ob), then occupied -> Ob.
        rows = np.concatenate([self.src, np.arange(n + 1), occ_idx])
        cols = np.concatenate([self.dst, np.arange(n + 1), np.full(len(occ_idx), n)])
        self._m = m
        self._nnz = len(rows)
        # CSC slots of the entries (column-major keys; duplicates, e.g. a diagonal
        # move redirected to a blocked corner cell another move also enters, share
        # a slot and are summed)
        keys = cols.astype(np.int64) * (n + 1) + rows
        uniq, self._slot = np.unique(keys, return_inverse=True)
        self._nslots = len(uniq)
        self._indices = (uniq % (n + 1)).astype(np.int32)
        self._indptr = np.zeros(n + 2, dtype=np.int64)
        np.cumsum(np.bincount(uniq // (n + 1), minlength=n + 1), out=self._indptr[1:])

        chi = np.zeros(n + 1)
        chi[occ_idx] = -1.0
        chi[goal[0] * w + goal[1]] = 1.0
        self.chi = chi  # eq. 17
        self.n_solves = 0

    # -- Π and ν --------------------------------------------------------------

    def all_enabled(self) -> np.ndarray:
        return np.ones(self._m, dtype=bool)

    def pi_matrix(self, enabled: np.ndarray) -> sp.csr_matrix:
        """Π (sparse, stochastic) for a supervisor given as a move mask."""
        n = self.n_cells
        self_loop = np.zeros(n + 1)
        np.add.at(self_loop, self.src[~enabled], self.prob[~enabled])
        self_loop[n] = 1.0
        rows = np.concatenate([self.src[enabled], np.arange(n + 1), self.occ_idx])
        cols = np.concatenate([self.dst[enabled], np.arange(n + 1), np.full(len(self.occ_idx), n)])
        vals = np.concatenate([self.prob[enabled], self_loop, np.ones(len(self.occ_idx))])
        pi = sp.coo_matrix((vals, (rows, cols)), shape=(n + 1, n + 1)).tocsr()
        pi.eliminate_zeros()
        return pi

    def solve(self, theta: float, enabled: np.ndarray) -> np.ndarray:
        """ν = θ [I − (1−θ)Π]⁻¹ χ on all H*W+1 states (eq. 18)."""
        n = self.n_cells
        a = 1.0 - theta
        move_vals = np.where(enabled, -a * self.prob, 0.0)
        disabled_mass = np.zeros(n + 1)
        np.add.at(disabled_mass, self.src[~enabled], self.prob[~enabled])
        diag = 1.0 - a * disabled_mass
        diag[n] = theta  # Ob: 1 - (1-θ)*1
        occ_vals = np.full(len(self.occ_idx), -a)
        data = np.bincount(self._slot, weights=np.concatenate([move_vals, diag, occ_vals]), minlength=self._nslots)
        mat = sp.csc_matrix((data, self._indices, self._indptr), shape=(n + 1, n + 1))
        self.n_solves += 1
        lu = splu(mat)
        return theta * lu.solve(self.chi)

    # -- supervisor ------------------------------------------------------------

    def decisions(self, nu: np.ndarray, rtol: float) -> np.ndarray:
        """Per move: +1 enable (``d > tol``), −1 disable (``d < −tol``), 0 tie."""
        tol = rtol * float(np.max(np.abs(nu)))
        d = nu[self.dst] - nu[self.src]
        return (d > tol).astype(np.int8) - (d < -tol).astype(np.int8)

    def update(self, enabled: np.ndarray, nu: np.ndarray, rtol: float) -> np.ndarray:
        """One supervisor update with tolerance ``rtol * max|ν|``; ties keep."""
        dec = self.decisions(nu, rtol)
        new = enabled.copy()
        new[dec > 0] = True
        new[dec < 0] = False
        return new

    def enabled_grid(self, enabled: np.ndarray) -> np.ndarray:
        """The move mask as an (H, W, 8) bool array (False where no move)."""
        full = np.zeros(self.n_cells * 8, dtype=bool)
        full[self.move_ids] = enabled
        return full.reshape(self.shape[0], self.shape[1], 8)


# ---------------------------------------------------------------------------
# θ*


@dataclass(frozen=True)
class ThetaEstimate:
    theta: float
    probes: int  # number of θ values solved for (one sparse solve each, cached)
    note: str | None  # None, or why the estimate sits at a bracket end
    upper: float | None = None  # the disagreeing θ closing the bracket (None at theta_max)


def estimate_theta(
    model: NuStarModel,
    enabled: np.ndarray,
    *,
    rtol: float = DEFAULT_RTOL,
    theta_min: float = DEFAULT_THETA_MIN,
    theta_max: float = DEFAULT_THETA_MAX,
    resolution: float = DEFAULT_THETA_RESOLUTION,
) -> ThetaEstimate:
    """The empirical θ* for one supervisor (see the module docstring).

    The largest θ in ``[theta_min, theta_max]`` whose move decisions agree with
    those at θ/10 wherever θ/10 decides, by bisection on log10 θ to
    ``resolution`` decades.
    """
    cache: dict[float, np.ndarray] = {}

    def decided(log_t: float) -> np.ndarray:
        key = round(log_t, 12)
        if key not in cache:
            cache[key] = model.decisions(model.solve(10.0**log_t, enabled), rtol)
        return cache[key]

    def agree(log_t: float) -> bool:
        ref = decided(log_t - 1.0)  # the decisions at θ/10 are the reference
        mask = ref != 0
        return bool(np.array_equal(decided(log_t)[mask], ref[mask]))

    lo, hi = math.log10(theta_min), math.log10(theta_max)
    if agree(hi):
        return ThetaEstimate(10.0**hi, len(cache), "agreement holds at theta_max")
    if not agree(lo):
        return ThetaEstimate(10.0**lo, len(cache), "no agreement even at theta_min", 10.0**lo)
    while hi - lo > resolution:
        mid = 0.5 * (lo + hi)
        if agree(mid):
            lo = mid
        else:
            hi = mid
    return ThetaEstimate(10.0**lo, len(cache), None, 10.0**hi)


# ---------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class NuStarResult:
    """The outcome of the supervisor loop for one map and goal."""

    nu: np.ndarray  # (H, W) final ν (occupied cells: -θ)
    theta: float  # θ of the final solve
    thetas: tuple[float, ...]  # θ used at each iteration (all equal if fixed)
    theta_star: bool  # True if θ was estimated (θ*), False if fixed
    iterations: int  # supervisor iterations (one ν solve each, plus θ* probes)
    converged: bool  # two successive supervisors were equal
    n_disabled: int  # disabled controllable moves in the final supervisor
    n_moves: int  # controllable moves in the plant
    reason: str | None  # None if converged, else why the loop stopped
    elapsed: float  # seconds: model build + all solves (+ θ* probes)
    n_solves: int  # sparse factorizations done, θ* probes included
    goal: tuple[int, int]
    enabled: np.ndarray  # (H, W, 8) final supervisor, direction order OFFSETS
    theta_notes: tuple[str | None, ...] = field(default=())
    rtol: float = DEFAULT_RTOL  # the tolerance used (also for ascent near-ties)
    corners: str = "allow"  # the corner rule of the plant (see nustar())
    moves: np.ndarray | None = None  # (H, W) operator.move_mask of the plant under that rule


@dataclass(frozen=True)
class NuStarPlan:
    """A ν* plan: the greedy-ascent path on the final ν, or a failure."""

    success: bool
    cells: list[tuple[int, int]]  # the path (partial on failure)
    metrics: PathMetrics | None  # eqs. 31-34, None on failure
    reason: str | None  # None on success
    result: NuStarResult

    @property
    def n_steps(self) -> int:
        return len(self.cells) - 1


# ---------------------------------------------------------------------------
# the algorithm


def nustar(
    grid: Any,
    goal: Sequence[int],
    *,
    theta: float | None = None,
    rtol: float = DEFAULT_RTOL,
    max_iter: int = DEFAULT_MAX_ITER,
    theta_min: float = DEFAULT_THETA_MIN,
    theta_max: float = DEFAULT_THETA_MAX,
    theta_resolution: float = DEFAULT_THETA_RESOLUTION,
    corners: str = "allow",
) -> NuStarResult:
    """Run the ν* supervisor loop for ``goal`` (row, col).

    ``corners`` is the corner rule (see :func:`.operator.move_mask`): under
    ``"no-squeeze"`` or ``"forbid"`` a diagonal move past blocked corner cells
    collides with the first of them (it enters that occupied state, ν = -θ),
    so the supervisor disables it as any move into an obstacle.  ``"allow"`` is
    the model the μ-planner paper compares against.

    ``grid`` is a (H, W) bool occupancy array (True = blocked) or any object with
    an ``.occupied`` such array (e.g. ``GridMap``).  ``theta=None`` estimates θ*
    at every iteration (:func:`estimate_theta`); a number fixes θ ∈ (0, 1].
    Stops after ``max_iter`` iterations at most; a loop that did not converge is
    returned with ``converged=False`` and a ``reason``.
    """
    t0 = time.perf_counter()
    occ = _occupancy(grid)
    g = _cell(goal, occ.shape, "goal")
    if occ[g]:
        raise GoalOccupied(f"goal {g} is an occupied cell")
    if theta is not None:
        theta = _check_theta(theta)
    if int(max_iter) < 1:
        raise InvalidRequest(f"max_iter must be >= 1, got {max_iter!r}")
    if not (rtol >= 0.0):
        raise InvalidRequest(f"rtol must be >= 0, got {rtol!r}")
    if theta is None:
        _check_theta(theta_min)
        _check_theta(theta_max)
        if not theta_min < theta_max or not theta_resolution > 0:
            raise InvalidRequest("need theta_min < theta_max and theta_resolution > 0")

    model = NuStarModel(occ, g, corners)
    enabled = model.all_enabled()
    seen = {hashlib.blake2b(enabled.tobytes(), digest_size=16).digest()}
    thetas: list[float] = []
    notes: list[str | None] = []
    converged = False
    reason: str | None = None
    nu = np.zeros(model.n_cells + 1)
    th = theta if theta is not None else theta_max
    iterations = 0
    for iterations in range(1, int(max_iter) + 1):
        if theta is None:
            est = estimate_theta(
                model,
                enabled,
                rtol=rtol,
                theta_min=theta_min,
                theta_max=theta_max,
                resolution=theta_resolution,
            )
            th = est.theta
            notes.append(est.note)
        thetas.append(th)
        nu = model.solve(th, enabled)
        new = model.update(enabled, nu, rtol)
        if np.array_equal(new, enabled):
            converged = True
            break
        key = hashlib.blake2b(new.tobytes(), digest_size=16).digest()
        if key in seen:
            reason = f"supervisor cycle: iteration {iterations} returned to an earlier supervisor"
            enabled = new
            break
        seen.add(key)
        enabled = new
    else:
        reason = (
            f"iteration cap reached: the supervisor did not converge in max_iter={max_iter} iterations"
        )
    if not converged and reason is None:  # pragma: no cover - defensive
        reason = "did not converge"
    h, w = occ.shape
    return NuStarResult(
        nu=nu[: model.n_cells].reshape(h, w).copy(),
        theta=float(th),
        thetas=tuple(thetas),
        theta_star=theta is None,
        iterations=iterations,
        converged=converged,
        n_disabled=int(np.count_nonzero(~enabled)),
        n_moves=int(enabled.size),
        reason=reason,
        elapsed=time.perf_counter() - t0,
        n_solves=model.n_solves,
        goal=g,
        enabled=model.enabled_grid(enabled),
        theta_notes=tuple(notes),
        rtol=float(rtol),
        corners=corners,
        moves=move_mask(~occ, corners),
    )


def ascend(
    result: NuStarResult, start: tuple[int, int], *, max_steps: int | None = None
) -> tuple[list[tuple[int, int]], str | None]:
    """Greedy ascent on ``result.nu`` over enabled moves; (cells, failure reason)."""
    nu = result.nu
    h, w = nu.shape
    goal = result.goal
    cap = h * w if max_steps is None else int(max_steps)
    cur = (int(start[0]), int(start[1]))
    cells = [cur]
    visited = {cur}
    tiny = np.finfo(np.float64).tiny
    rtol = result.rtol
    for _ in range(cap):
        if cur == goal:
            return cells, None
        r, c = cur
        # under "no-squeeze"/"forbid" only the rule's moves (the others enter a
        # blocked corner cell); "allow" keeps every enabled move, as the paper's plant
        allowed = int(result.moves[r, c]) if result.moves is not None and result.corners != "allow" else 0xFF
        cand = [
            (nu[r + dr, c + dc], (r + dr, c + dc))
            for k, (dr, dc) in enumerate(OFFSETS)
            if result.enabled[r, c, k] and (allowed >> _BIT_OF[(dr, dc)]) & 1
        ]
        best: tuple[int, int] | None = None
        best_nu = -np.inf
        if cand:
            # near-ties (relative difference <= rtol) go to the first move in
            # OFFSETS order, so round-off does not pick the direction
            top = max(v for v, _ in cand)
            tied = [(v, cell) for v, cell in cand if v >= top - rtol * abs(top) and v > nu[cur]]
            best_nu, best = tied[0] if tied else max(cand)
        if best is None:
            return cells, f"no enabled move at {cur}: every move out of it is disabled"
        if not best_nu > nu[cur]:
            if abs(nu[cur]) < tiny:
                return cells, (
                    f"ν underflowed at {cur} (ν={nu[cur]:.3g}): θ={result.theta:.3g} is too large"
                    " for a path this long"
                )
            return cells, f"greedy ascent stuck at {cur}: no enabled neighbour has a larger ν (local maximum)"
        if best in visited:  # cannot happen with a strict increase; kept as a guard
            return cells, f"greedy ascent revisits {best}"
        visited.add(best)
        cells.append(best)
        cur = best
    if cur == goal:
        return cells, None
    return cells, f"greedy ascent did not reach the goal within {cap} steps"


def _connected(occ: np.ndarray, a: tuple[int, int], b: tuple[int, int], corners: str = "allow") -> bool:
    """Whether free cells ``a`` and ``b`` share a free component under the corner
    rule (8-connected for "allow", 4-connected otherwise; see footprint.components)."""
    four = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)
    labels, _ = ndimage.label(~occ, structure=np.ones((3, 3), dtype=bool) if corners == "allow" else four)
    return bool(labels[a] == labels[b])


def nustar_plan(
    grid: Any,
    start: Sequence[int],
    goal: Sequence[int],
    *,
    result: NuStarResult | None = None,
    **kwargs: Any,
) -> NuStarPlan:
    """ν* from ``start`` to ``goal`` (row, col): supervisor loop + greedy ascent.

    ``kwargs`` go to :func:`nustar`.  Pass ``result`` (from :func:`nustar` for
    the same map and goal) to reuse a computed ν.  ``success`` requires a
    converged supervisor and an ascent that reaches the goal; otherwise
    ``reason`` says what went wrong and ``cells`` holds the partial path.
    Raises the core's typed errors for a start/goal outside the map or occupied.
    """
    occ = _occupancy(grid)
    s = _cell(start, occ.shape, "start")
    g = _cell(goal, occ.shape, "goal")
    if occ[s]:
        raise StartOccupied(f"start {s} is an occupied cell")
    if occ[g]:
        raise GoalOccupied(f"goal {g} is an occupied cell")
    if result is None:
        result = nustar(occ, g, **kwargs)
    elif result.goal != g or result.nu.shape != occ.shape:
        raise InvalidRequest("result was computed for another goal or map")
    cells, why = ascend(result, s)
    corners = result.corners
    if why is not None and not _connected(occ, s, g, corners):
        why = f"goal {g} is unreachable from start {s} (no free path under the corner rule {corners!r}); {why}"
    if not result.converged:
        why = result.reason if why is None else f"{result.reason}; {why}"
    if why is not None:
        return NuStarPlan(False, cells, None, why, result)
    metrics = path_metrics(cells, obstacle_distance(occ))
    return NuStarPlan(True, cells, metrics, None, result)


__all__ = [
    "OFFSETS",
    "NuStarModel",
    "NuStarResult",
    "NuStarPlan",
    "ThetaEstimate",
    "estimate_theta",
    "nustar",
    "ascend",
    "nustar_plan",
]
