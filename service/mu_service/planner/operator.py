"""The μ-planner automaton and its operator (paper eqs. 19 and 25-27).

States are the free cells of the 8-connected occupancy grid.  Every free cell has
one event to each of its 8 neighbours, each with probability 1/8.  An event that
leads to a blocked cell or out of the grid (the border) ends in a state of fixed
measure K1; an event that leads to the goal ends in the goal, of fixed measure K2.
So, for a free non-goal cell ``i`` (eq. 25-27)::

    mu_i = sum_{j free, non-goal neighbour} mu_j / 8 + chi_i,
    chi_i = (K1 * #(blocked or outside neighbours) + K2 * #(goal neighbours)) / 8,

and ``mu = (I - Pi)^-1 chi`` (eq. 19).  Writing ``u = (mu - K1)/(K2 - K1)`` turns
this into the Dirichlet problem ``u = 0`` on blocked cells and the border,
``u = 1`` on the goal, and ``u_i = mean of its 8 neighbours`` elsewhere: ``u`` is
the probability that the walk reaches the goal before it hits an obstacle, which
does not depend on K1 < K2.

**Corner rule** (:func:`move_mask`).  The paper's automaton has an event to every
free 8-neighbour (``"allow"``).  A robot cannot pass between two diagonally
touching blocked cells, so the default ``"no-squeeze"`` drops a diagonal event
whose two orthogonal cells are both blocked, and ``"forbid"`` (Moving AI's rule)
one with either blocked.  A dropped event leads to K1, for both of its cells, so
``P`` stays symmetric and ``A`` an M-matrix.  **Graded cost** (:mod:`.costs`)
scales a row's events by ``1 - k`` (absorption), which after the diagonal
scaling is ``S = diag(1 / (1 - k)) - P``, symmetric again.

The solver works on ``A = I - P`` over *all* free cells (goal included), with
``P_ij = 1/8`` between free 8-neighbours.  ``A`` is a symmetric, irreducibly
diagonally dominant M-matrix on every component that touches a blocked cell or
the border, and ``x = A^-1 e_g`` is harmonic everywhere but at ``g``, so
``u = x / x_g``.  One factorization of ``A`` serves every goal.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numba import njit

#: The 8 moves (dr, dc) in the planner's fixed order: orthogonal first
#: (N, E, S, W), then diagonal (NE, SE, SW, NW).  Greedy ascent breaks exact
#: ties by this order.
NEIGHBOURS: tuple[tuple[int, int], ...] = (
    (-1, 0), (0, 1), (1, 0), (0, -1),
    (-1, 1), (1, 1), (1, -1), (-1, -1),
)


def free_index(free: np.ndarray) -> np.ndarray:
    """(H, W) int64 array: the unknown index of each free cell, -1 elsewhere (row-major)."""
    free = np.asarray(free, dtype=bool)
    idx = np.full(free.shape, -1, dtype=np.int64)
    idx[free] = np.arange(int(free.sum()), dtype=np.int64)
    return idx


def neighbour_pairs(free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat-index pairs (a, b) of free 8-neighbours, each unordered pair once."""
    free = np.asarray(free, dtype=bool)
    h, w = free.shape
    lin = np.arange(h * w, dtype=np.int64).reshape(h, w)
    src, dst = [], []
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
        r0, r1 = max(0, -dr), h - max(0, dr)
        c0, c1 = max(0, -dc), w - max(0, dc)
        a = free[r0:r1, c0:c1] & free[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
        src.append(lin[r0:r1, c0:c1][a])
        dst.append(lin[r0 + dr:r1 + dr, c0 + dc:c1 + dc][a])
    return np.concatenate(src), np.concatenate(dst)


#: bit index in :func:`move_mask` of the move (dr, dc), as ``_BIT[dr + 1, dc + 1]`` (-1: none)
_BIT = np.full((3, 3), -1, dtype=np.int64)
for _d, (_dr, _dc) in enumerate(NEIGHBOURS):
    _BIT[_dr + 1, _dc + 1] = _d


@njit(cache=True, nogil=True)
def _operator_csr(free, moves, diag, ws, wd, bit):
    """CSR arrays of ``S = D - P`` over the free cells (row-major, sorted columns):
    ``D = diag[r, c]`` and ``-ws``/``-wd`` for each move set in ``moves``."""
    h, w = free.shape
    idx = np.full((h, w), -1, dtype=np.int64)
    n = 0
    for r in range(h):
        for c in range(w):
            if free[r, c]:
                idx[r, c] = n
                n += 1
    indptr = np.zeros(n + 1, dtype=np.int64)
    nnz = 0
    for r in range(h):
        for c in range(w):
            if free[r, c]:
                m = moves[r, c]
                nnz += 1
                for d in range(8):
                    if (m >> d) & 1:
                        nnz += 1
    indices = np.empty(nnz, dtype=np.int32)
    data = np.empty(nnz, dtype=np.float64)
    p = 0
    for r in range(h):
        for c in range(w):
            i = idx[r, c]
            if i < 0:
                continue
            m = moves[r, c]
            # neighbours in row-major order are in increasing column index
            for dr in range(-1, 2):
                rr = r + dr
                for dc in range(-1, 2):
                    cc = c + dc
                    if dr == 0 and dc == 0:
                        indices[p] = i
                        data[p] = diag[r, c]
                        p += 1
                        continue
                    if not (m >> bit[dr + 1, dc + 1]) & 1:
                        continue
                    indices[p] = idx[rr, cc]
                    data[p] = -wd if (dr != 0 and dc != 0) else -ws
                    p += 1
            indptr[i + 1] = p
    return indptr, indices, data, idx


#: Event weights (straight, diagonal) of each stencil.  ``uniform`` is the
#: paper's 1/8 to each of the 8 neighbours; ``isotropic`` is the 9-point
#: Laplacian's 4/20 straight and 1/20 diagonal, which penalises needless
#: diagonals.  Both sum to 1 over the 8 neighbours and are positive, so
#: ``A = I - P`` stays a symmetric M-matrix and every exactness argument holds.
STENCILS: dict[str, tuple[float, float]] = {"uniform": (0.125, 0.125), "isotropic": (0.2, 0.05)}


_DR = np.array([d[0] for d in NEIGHBOURS], dtype=np.int64)
_DC = np.array([d[1] for d in NEIGHBOURS], dtype=np.int64)


#: Rules for diagonal moves (see :func:`move_mask`).
CORNER_RULES: tuple[str, ...] = ("allow", "no-squeeze", "forbid")


@njit(cache=True, nogil=True)
def _move_mask(free, rule):
    h, w = free.shape
    out = np.zeros((h, w), dtype=np.uint8)
    for r in range(h):
        for c in range(w):
            if not free[r, c]:
                continue
            m = 0
            for d in range(8):
                dr = _DR[d]
                dc = _DC[d]
                rr = r + dr
                cc = c + dc
                if rr < 0 or rr >= h or cc < 0 or cc >= w or not free[rr, cc]:
                    continue
                if d >= 4 and rule > 0:
                    a = free[r + dr, c]
                    b = free[r, c + dc]
                    if rule == 1 and not (a or b):
                        continue  # no-squeeze: both orthogonal cells blocked
                    if rule == 2 and not (a and b):
                        continue  # forbid: either orthogonal cell blocked
                m |= 1 << d
            out[r, c] = m
    return out


def move_mask(free: np.ndarray, corners: str = "allow") -> np.ndarray:
    """(H, W) uint8: bit ``d`` set when the move ``NEIGHBOURS[d]`` from a free cell is an
    event of the automaton (the neighbour is inside the grid, free, and, for a
    diagonal, allowed by the corner rule ``corners``).

    A disallowed diagonal is boundary (K1) for both of its cells, so the mask is
    symmetric: bit d of a cell is set iff the opposite bit of that neighbour is.
    """
    if corners not in CORNER_RULES:
        raise ValueError(f"unknown corner rule {corners!r}; expected one of {list(CORNER_RULES)}")
    free = np.ascontiguousarray(free, dtype=np.bool_)
    return _move_mask(free, CORNER_RULES.index(corners))


def stencil_weights(stencil: str) -> tuple[float, float]:
    try:
        return STENCILS[stencil]
    except KeyError:
        raise ValueError(f"unknown stencil {stencil!r}; expected one of {sorted(STENCILS)}") from None


def build_operator(free: np.ndarray, stencil: str = "uniform", *, moves: np.ndarray | None = None,
                   diag: np.ndarray | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
    """``S = D - P`` over the free cells (row-major order) and the index map.

    ``moves`` (:func:`move_mask`; default: every free 8-neighbour, the rule
    ``"allow"``) gives the events, ``diag`` ((H, W) float64, default 1, i.e.
    ``A = I - P``) the diagonal: ``1 / (1 - k)`` for a cell of absorption ``k``
    (see :mod:`.costs`).  Returns ``(S, idx)`` with ``idx`` from :func:`free_index`.
    """
    ws, wd = stencil_weights(stencil)
    free = np.ascontiguousarray(free, dtype=np.bool_)
    mv = move_mask(free) if moves is None else np.ascontiguousarray(moves, dtype=np.uint8)
    dg = np.ones(free.shape) if diag is None else np.ascontiguousarray(diag, dtype=np.float64)
    if mv.shape != free.shape or dg.shape != free.shape:
        raise ValueError(f"moves and diag must be {free.shape}, got {mv.shape} and {dg.shape}")
    indptr, indices, data, idx = _operator_csr(free, mv, dg, ws, wd, _BIT)
    n = len(indptr) - 1
    A = sp.csr_matrix((data, indices, indptr), shape=(n, n))
    A.has_sorted_indices = True
    return A, idx


def _build_operator_reference(free: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """The original numpy construction (kept for tests)."""
    idx = free_index(free)
    n = int((idx >= 0).sum())
    a, b = neighbour_pairs(free)
    ia = idx.ravel()[a]
    ib = idx.ravel()[b]
    rows = np.concatenate([ia, ib, np.arange(n)])
    cols = np.concatenate([ib, ia, np.arange(n)])
    vals = np.concatenate([np.full(2 * len(ia), -0.125), np.ones(n)])
    A = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    A.sort_indices()
    return A, idx


def paper_system(
    free: np.ndarray, goal: tuple[int, int], k1: float = -1.0, k2: float = 1.0, stencil: str = "uniform",
    corners: str = "allow", absorption: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's system (eqs. 25-27) built densely, for reference checks.

    Returns ``(Pi, chi, idx)`` over the free cells (row-major).  The goal state
    has no events and ``chi_goal = K2``; free cells have events of weight 1/8 to
    free non-goal neighbours and ``chi`` collects the K1/K2 neighbours.

    ``corners``: a diagonal event whose two orthogonal cells are both blocked
    (``"no-squeeze"``) or either blocked (``"forbid"``) leads to K1 instead of
    the neighbour; ``"allow"`` is the paper's model.  ``absorption`` ((H, W),
    values in [0, 1)) is graded cost: a cell of absorption k keeps its events
    with probability 1 - k and is absorbed at K1 otherwise,
    ``mu_i = (1 - k_i) (sum_j Pi_ij mu_j + chi_i) + k_i K1``.  Built cell by cell,
    independently of :func:`move_mask` and of the factor's assembly.
    Intended for small grids only (dense ``n x n``).
    """
    if corners not in CORNER_RULES:
        raise ValueError(f"unknown corner rule {corners!r}; expected one of {list(CORNER_RULES)}")
    free = np.asarray(free, dtype=bool)
    h, w = free.shape
    idx = free_index(free)
    n = int(free.sum())
    Pi = np.zeros((n, n))
    chi = np.zeros(n)
    gr, gc = goal
    ws, wd = stencil_weights(stencil)

    def is_free(r: int, c: int) -> bool:
        return 0 <= r < h and 0 <= c < w and bool(free[r, c])

    for r in range(h):
        for c in range(w):
            i = idx[r, c]
            if i < 0:
                continue
            if (r, c) == (gr, gc):
                chi[i] = k2
                continue
            for dr, dc in NEIGHBOURS:
                rr, cc = r + dr, c + dc
                wt = wd if (dr and dc) else ws
                ok = is_free(rr, cc)
                if ok and dr and dc:
                    side_a, side_b = is_free(r + dr, c), is_free(r, c + dc)
                    if corners == "no-squeeze":
                        ok = side_a or side_b
                    elif corners == "forbid":
                        ok = side_a and side_b
                if not ok:
                    chi[i] += k1 * wt
                elif (rr, cc) == (gr, gc):
                    chi[i] += k2 * wt
                else:
                    Pi[i, idx[rr, cc]] += wt
            if absorption is not None:
                k = float(absorption[r, c])
                Pi[i] *= 1.0 - k
                chi[i] = (1.0 - k) * chi[i] + k * k1
    return Pi, chi, idx


__all__ = ["NEIGHBOURS", "STENCILS", "CORNER_RULES", "move_mask", "stencil_weights", "free_index", "neighbour_pairs", "build_operator", "paper_system"]
