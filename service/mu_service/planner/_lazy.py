"""A goal's exact field evaluated only where an ascent needs it.

A path climbs ~10 % of a map's field: the cells it visits and their neighbours.
The back substitution of a supernodal factor computes a front from its own
input and its ancestors' outputs only, so the fronts of those cells and their
ancestors can be solved alone, on demand, as the ascent reaches them
(:class:`LazyField`).  Each front is solved by the same kernel as in the whole
solve (:func:`._solves._backward_pos` on a one-front range) from the same
inputs, and its log μ is formed by the same expression as
:func:`._solves._output_pos`, so every value, and so the path, is bit for bit
the one the whole field gives.  On Berlin 512² a path's fronts hold 7-13 % of
the factor (bench/results/lazy.md).

Only for a factor proven exact entry by entry (``SupernodalFactor.exact``),
whose fields need no certificate to be trusted for the ascent; the whole field,
certificate included, is still what every cached field is.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
from numba import njit

from ._kernels import _DC, _DR, best_step
from ._solves import _ZE, _backward_pos, _logmu_of

#: the ascent's node states
_UNSOLVED, _SOLVED = 0, 1


@njit(cache=True, nogil=True)
def _ensure(j, solved, parent, chain, node_ptr, ring_ptr, rpos, Lb, Xm, Xe, work, tl, xc,
            pos, logu_flat, lmg, eg, fill):
    """Solve node j and its unsolved ancestors (top first); with ``fill``, write the
    log μ of their pivots to ``logu_flat``.  Returns the number of fronts solved."""
    yP, yR, mR, eR, mP, eP = work
    n = 0
    while j != -1 and solved[j] == _UNSOLVED:
        chain[n] = j
        n += 1
        j = parent[j]
    for i in range(n - 1, -1, -1):
        jj = chain[i]
        _backward_pos(node_ptr, ring_ptr, rpos, Lb, Xm, Xe, yP, yR, mR, eR, mP, eP, tl, xc, jj, jj + 1)
        solved[jj] = _SOLVED
        if fill:
            for p in range(node_ptr[jj], node_ptr[jj + 1]):
                logu_flat[pos[p]] = _logmu_of(Xm[p], Xe[p], eg, lmg)
    return n


@njit(cache=True, nogil=True)
def _log(m):
    return math.log(m)  # the solves' log (numpy's may differ in the last bit)


@njit(cache=True, nogil=True)
def _fill_solved(solved, node_ptr, Xm, Xe, pos, logu_flat, lmg, eg):
    for j in range(len(solved)):
        if solved[j] == _SOLVED:
            for p in range(node_ptr[j], node_ptr[j + 1]):
                logu_flat[pos[p]] = _logmu_of(Xm[p], Xe[p], eg, lmg)


@njit(cache=True, nogil=True, inline="always")
def _position(r, c, rows, cols, iperm):
    """Elimination position of the free cell (r, c), or -1 (the free cells row by row:
    their columns ``cols``, the rows' pointers ``rows``; free index -> position ``iperm``)."""
    lo = rows[r]
    hi = rows[r + 1]
    i = lo + np.searchsorted(cols[lo:hi], c)
    if i < hi and cols[i] == c:
        return iperm[i]
    return -1


@njit(cache=True, nogil=True)
def _reach(cells, solved, parent, chain, node_of, node_ptr, ring_ptr, rpos, Lb, Xm, Xe, work, tl, xc,
           pos, cellpos, logu_flat, lmg, eg):
    """Make the log μ of the cells ``cells`` ((m, 2) row, col; free ones) available."""
    rows, cols, iperm = cellpos
    n = 0
    for i in range(len(cells)):
        q = _position(cells[i, 0], cells[i, 1], rows, cols, iperm)
        if q >= 0:
            n += _ensure(node_of[q], solved, parent, chain, node_ptr, ring_ptr, rpos, Lb, Xm, Xe, work, tl, xc,
                         pos, logu_flat, lmg, eg, True)
    return n


@njit(cache=True, nogil=True)
def _lazy_ascend(logu, moves, goalmask, r, c, maxsteps, out, solved, parent, chain, node_of, node_ptr,
                 ring_ptr, rpos, Lb, Xm, Xe, work, tl, xc, pos, cellpos, lmg, eg, nsolved):
    """:func:`._kernels.ascend` on a lazily solved field: the start's front first,
    and before each step the fronts of the neighbours its moves allow
    (``nsolved[0]`` counts them).  Same return convention."""
    rows, cols, iperm = cellpos
    logu_flat = logu.reshape(-1)
    q = _position(r, c, rows, cols, iperm)
    if q >= 0:
        nsolved[0] += _ensure(node_of[q], solved, parent, chain, node_ptr, ring_ptr, rpos, Lb, Xm, Xe, work, tl,
                              xc, pos, logu_flat, lmg, eg, True)
    m = 0
    out[m, 0] = r
    out[m, 1] = c
    m += 1
    while not goalmask[r, c]:
        if m >= maxsteps:
            return -m
        mv = moves[r, c]
        for k in range(8):
            if (mv >> k) & 1:
                q = _position(r + _DR[k], c + _DC[k], rows, cols, iperm)
                if q >= 0 and solved[node_of[q]] == _UNSOLVED:
                    nsolved[0] += _ensure(node_of[q], solved, parent, chain, node_ptr, ring_ptr, rpos, Lb, Xm, Xe,
                                          work, tl, xc, pos, logu_flat, lmg, eg, True)
        k = best_step(logu, moves, r, c)
        if k < 0:
            return -m
        r = r + _DR[k]
        c = c + _DC[k]
        out[m, 0] = r
        out[m, 1] = c
        m += 1
    return m


class LazyField:
    """The exact field of one goal cell on an exact supernodal factor, solved front by
    front where :meth:`ascend` (or :meth:`reach`) needs it.

    ``log_mu`` has the field's values on the cells solved so far and ``-inf``
    elsewhere; on those cells it equals ``Planner.field(goal).log_mu`` bit for bit.
    Built by :meth:`~.core.Planner.lazy_field`.  Thread-safe (one ascent at a time).
    """

    def __init__(self, factor: Any, goal: tuple[int, int], goal_position: int, pos: np.ndarray,
                 cellpos: tuple[np.ndarray, np.ndarray, np.ndarray], shape: tuple[int, int]) -> None:
        self._f = factor
        self._pos = pos
        self._cellpos = cellpos
        self.goals = (goal,)
        self.goal_mask = np.zeros(shape, dtype=bool)
        self.goal_mask[goal] = True
        #: not certified: the ascent trusts an exact factor; cached fields are whole
        self.residual = float("nan")
        self._lock = threading.Lock()
        n = int(factor.n)
        nn = len(factor.node_ptr) - 1
        self._Xm = np.zeros(n)
        self._Xe = np.full(n, _ZE, dtype=np.int64)
        factor._forward(int(goal_position), self._Xm, self._Xe)
        self._solved = np.zeros(nn, dtype=np.uint8)
        self._chain = np.empty(nn, dtype=np.int64)
        self.log_mu = np.full(shape, -np.inf)
        flat = self.log_mu.reshape(-1)
        self.fronts_solved = int(_ensure(int(factor.node_of[goal_position]), self._solved, factor.tree.parent,
                                         self._chain, factor.node_ptr, factor.ring_ptr, factor.rpos, factor.Lb,
                                         self._Xm, self._Xe, self._work(), factor._tl(), factor._xc(), pos, flat,
                                         0.0, 0, False))
        mg, eg = float(self._Xm[goal_position]), int(self._Xe[goal_position])
        self._lmg, self._eg = float(_log(mg)), eg
        _fill_solved(self._solved, factor.node_ptr, self._Xm, self._Xe, pos, flat, self._lmg, self._eg)
        self.log_mu[goal] = 0.0  # as Planner._certify: the goal is exactly u = 1

    def _work(self) -> tuple[np.ndarray, ...]:
        return tuple(self._f._work()[1:7])

    @property
    def nbytes(self) -> int:
        """The memory it holds beside its factor: a mantissa and an exponent per free
        cell, a state and a chain entry per front, the log μ grid and the goal mask
        (about 24 bytes per cell)."""
        return int(self._Xm.nbytes + self._Xe.nbytes + self._solved.nbytes + self._chain.nbytes
                   + self.log_mu.nbytes + self.goal_mask.nbytes)

    @property
    def fronts(self) -> int:
        """Fronts of the factor (the whole solve's count)."""
        return len(self._solved)

    def reach(self, *cells: tuple[int, int]) -> None:
        """Solve the fronts of ``cells`` so that ``log_mu`` has their values."""
        f = self._f
        flat_cells = np.array(cells, dtype=np.int64).reshape(-1, 2)
        with self._lock:
            self.fronts_solved += int(_reach(flat_cells, self._solved, f.tree.parent, self._chain, f.node_of,
                                             f.node_ptr, f.ring_ptr, f.rpos, f.Lb, self._Xm, self._Xe, self._work(),
                                             f._tl(), f._xc(), self._pos, self._cellpos, self.log_mu.reshape(-1),
                                             self._lmg, self._eg))

    def ascend(self, moves: np.ndarray, start: tuple[int, int]) -> np.ndarray | None:
        """:func:`.path.ascend_array` on this field: the same cells, solving the fronts
        the walk needs as it goes."""
        if moves.dtype != np.uint8:
            raise TypeError(f"moves must be a uint8 move mask (operator.move_mask), got dtype {moves.dtype}")
        f = self._f
        maxsteps = int(np.count_nonzero(moves)) + 2
        out = np.empty((maxsteps, 2), dtype=np.int64)
        count = np.zeros(1, dtype=np.int64)
        with self._lock:
            m = _lazy_ascend(self.log_mu, moves, self.goal_mask, int(start[0]), int(start[1]), maxsteps, out,
                             self._solved, f.tree.parent, self._chain, f.node_of, f.node_ptr, f.ring_ptr, f.rpos,
                             f.Lb, self._Xm, self._Xe, self._work(), f._tl(), f._xc(), self._pos, self._cellpos,
                             self._lmg, self._eg, count)
            self.fronts_solved += int(count[0])
        if m < 0:
            return None
        return out[:m]


__all__ = ["LazyField"]
