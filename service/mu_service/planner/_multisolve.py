"""Several goals' fields in one pass over the supernodal factor (background refresh).

A single goal's solve (:meth:`.supernodal.SupernodalFactor.solve_into`) is a sparse
forward pass from the goal's node to the root, then a full backward pass
``L^T x = z`` over every front.  The backward pass reads the whole factor for one
right-hand side, so it is bound by memory bandwidth (about 25 ms for the 77 MB factor
of a 512² map).  :func:`solve_many` runs the backward pass for ``R`` goals at
once: each front's block is read once and applied to ``R`` columns (the inner loop
runs over the right-hand sides, contiguous in memory).  Most of the factor's entries
are in small fronts (a 512² map: 58% in fronts of fewer than 1024 entries), so the
fronts are solved by loops rather than BLAS (dgemm/dtrsm per front were no faster
there, measured).

The numerics are those of the single solve, column by column: each right-hand side
has its own front scale (its largest input exponent), its own acceptance test
(every output at least ``_SAFE`` of the scale, or an exact zero) and, where that
test fails, its own exact redo with per-entry exponents; extended fronts are solved
term by term per right-hand side with the single solve's kernel.  Only the order of
the additions in a front's dot products differs (the single solve's vectorized
``_dot`` reassociates), so the fields agree to rounding and carry their own residual
certificates.

The work per front is mostly per right-hand side: gathering each ring and pivot row
with its exponents, scaling it to the front's exponent, the dot products, the
division and acceptance test, and the stores.  For each eight right-hand sides it
runs in 4-wide vectors (:mod:`._simd`: numba leaves LLVM's SLP vectorizer off), the
same operations lane for lane, so the same bits.  A batch of another size is padded
with zero columns to a multiple of eight where its work arrays allow
(:data:`PAD_BYTES`); otherwise its last columns (fewer than eight) run in the scalar
loops.  A 512² batch of 8: 59 ms for the pass before, 34 ms with the vector kernels
(in-process alternation; batches of 16: 95 and 57 ms).

The outputs and the certificates are batched too (:func:`_output_many`,
:func:`_residual_many`): one pass over the positions writes every column's log μ and
u, the u of four columns interleaved, and one pass over the free cells per four
columns forms each cell's ratio s/u in all four, with their extremes in registers.
Each value is the one the single kernels give each column alone
(:func:`._solves._output_pos`, :func:`._kernels.residual_padded`), bit for bit (tested):
the same expressions, and where a column has a cell near or below underflow, that
column's certificate is the single kernel's, in extended range.  A 512² batch of 16:
2.4 ms a field for the transpose and the outputs before, and 1.8-2.1 for the
certificates; now 2.3 and 1.25 (the log of every cell is most of the outputs).
"""

from __future__ import annotations

import math
import threading
from typing import Any, Iterator, Sequence

import numpy as np
from numba import njit

from ._kernels import _log_residual_at, residual_padded
from ._simd import gather8, gather8_rows, put8, ratio4, scale8, solve_col8, u8
from ._solves import (
    _HI,
    _LO,
    _P2N,
    _SAFE,
    _ZE,
    _add_aligned,
    _backward_node_ext,
    _logmu_of,
    _put,
    _u_of,
)

__all__ = ["solve_many"]


@njit(cache=True, nogil=True)
def _redo_exact(Lx, k, m, mP, eP, mR, eR):
    """A plain front of ``L^T x = z`` term by term (z in (mP, eP) on entry, x on exit),
    as the single solve's exact redo."""
    for c in range(k - 1, -1, -1):
        base = c * m
        s = mP[c]
        Ec = eP[c] if s != 0.0 else _ZE
        for r in range(c + 1, m):
            lv = Lx[base + r]
            if r < k:
                mr = mP[r]
                er = eP[r]
            else:
                mr = mR[r - k]
                er = eR[r - k]
            if lv == 0.0 or mr == 0.0:
                continue
            s, Ec = _add_aligned(s, Ec, -lv * mr, er)
            if s > 1e200:
                s, e2 = math.frexp(s)
                Ec += e2
        if s == 0.0:
            mP[c] = 0.0
            eP[c] = _ZE
        else:
            mm, e2 = math.frexp(s / Lx[base + c])
            mP[c] = mm
            eP[c] = Ec + e2


@njit(cache=True, nogil=True)
def _take_column(mP, eP, mR, eR, r, k, b, m1P, e1P, m1R, e1R):
    """Right-hand side ``r`` of a front (its ``k`` pivots, ``b`` ring entries) into the
    single-column buffers the term-by-term kernels take."""
    for t in range(k):
        m1P[t] = mP[t, r]
        e1P[t] = eP[t, r]
    for t in range(b):
        m1R[t] = mR[t, r]
        e1R[t] = eR[t, r]


@njit(cache=True, nogil=True)
def _give_column(m1P, e1P, XM, XE, p0, k, r):
    """The front's ``k`` solved pivots of right-hand side ``r`` back into the outputs."""
    for t in range(k):
        XM[p0 + t, r] = m1P[t]
        XE[p0 + t, r] = e1P[t]


@njit(cache=True, nogil=True, inline="always")
def _dots(Lx, base, c, k, b, yP, yR, s, R, r0):
    """``s[r] = sum_i L[i, c] yP[i, r] + sum_t L[k + t, c] yR[t, r]`` for the columns
    r0..R-1 (i over c+1..k-1, t over the b ring entries), each column's sum in the
    same order as a plain loop (so bit for bit the same), 4 columns at a time with
    their sums in registers, then one by one.  The batch's first multiple of eight
    columns go through :func:`._simd.solve_col8` instead (the same sums, in vectors)."""
    while r0 + 4 <= R:
        a0 = a1 = a2 = a3 = 0.0
        for i in range(c + 1, k):
            lv = Lx[base + i]
            a0 += lv * yP[i, r0]
            a1 += lv * yP[i, r0 + 1]
            a2 += lv * yP[i, r0 + 2]
            a3 += lv * yP[i, r0 + 3]
        for t in range(b):
            lv = Lx[base + k + t]
            a0 += lv * yR[t, r0]
            a1 += lv * yR[t, r0 + 1]
            a2 += lv * yR[t, r0 + 2]
            a3 += lv * yR[t, r0 + 3]
        s[r0] = a0
        s[r0 + 1] = a1
        s[r0 + 2] = a2
        s[r0 + 3] = a3
        r0 += 4
    for r in range(r0, R):
        a = 0.0
        for i in range(c + 1, k):
            a += Lx[base + i] * yP[i, r]
        for t in range(b):
            a += Lx[base + k + t] * yR[t, r]
        s[r] = a


@njit(cache=True, nogil=True, inline="always")
def _gather_rows(XM, XE, idx, i0, n, indexed, r0, R, M, Ee, E):
    """Rows ``q = idx[i0 + t]`` (``indexed``, a front's ring) or ``q = i0 + t`` (its
    pivots), t < n, of the columns r0..R-1 of (XM, XE) into row t of (M, Ee), with
    ``E[r]`` raised to each nonzero entry's exponent (:func:`._simd.gather8`'s scalar
    form, for the columns past the last multiple of eight)."""
    for t in range(n):
        q = idx[i0 + t] if indexed else i0 + t
        for r in range(r0, R):
            mm = XM[q, r]
            ee = XE[q, r]
            M[t, r] = mm
            Ee[t, r] = ee
            if mm != 0.0 and ee > E[r]:
                E[r] = ee


@njit(cache=True, nogil=True, inline="always")
def _scale_rows(M, Ee, n, r0, R, E, Y):
    """``Y[t, r] = M[t, r] * 2**-(E[r] - Ee[t, r])`` (0.0 past 1100) for t < n and the
    columns r0..R-1 (:func:`._simd.scale8`'s scalar form)."""
    for t in range(n):
        for r in range(r0, R):
            d = E[r] - Ee[t, r]
            Y[t, r] = M[t, r] * _P2N[d] if d <= 1100 else 0.0


@njit(cache=True, nogil=True, inline="always")
def _accepts(Lx, base, c, k, m, yP, mP, mR, r, v):
    """Whether column r's new pivot value v (not >= _SAFE) still passes the acceptance
    test: an exact zero from an exact-zero input whose every term has a zero factor."""
    if v != 0.0 or mP[c, r] != 0.0:
        return False
    for i in range(c + 1, m):
        if Lx[base + i] != 0.0 and (yP[i, r] if i < k else mR[i - k, r]) != 0.0:
            return False
    return True


@njit(cache=True, nogil=True)
def _backward_multi(node_ptr, ring_ptr, rpos, Lb, XM, XE, tl, xc, mx):
    """In place ``L^T X = Z`` for the R columns of (XM, XE) (position-major: XM[p, r]).
    Returns the number of (front, column) pairs redone exactly or term by term."""
    n, R = XM.shape
    mP = np.empty((mx, R))
    eP = np.empty((mx, R), dtype=np.int64)
    mR = np.empty((mx, R))
    eR = np.empty((mx, R), dtype=np.int64)
    yP = np.empty((mx, R))
    yR = np.empty((mx, R))
    E = np.empty(R, dtype=np.int64)
    ok = np.empty(R, dtype=np.bool_)
    s = np.empty(R)
    # the right-hand sides 0..R8-1, eight at a time, by the vector kernels of ._simd;
    # the rest (fewer than eight) by the scalar loops
    R8 = R - R % 8
    allok = np.empty(R8 // 8 + 1, dtype=np.bool_)
    XMf, XEf = XM.reshape(-1), XE.reshape(-1)  # flat views for _put (no view per row)
    m1P = np.empty(mx)
    e1P = np.empty(mx, dtype=np.int64)
    m1R = np.empty(mx)
    e1R = np.empty(mx, dtype=np.int64)
    nn = len(node_ptr) - 1
    redone = 0
    # each front's block is first copied here, in one forward sweep: its columns are
    # solved last first, which the hardware prefetcher follows worse than the copy
    # (a 512² batch of 8: 57-60 against 61-63 ms for the whole pass in alternating
    # runs, the same bits); by a loop, not a slice assignment, which numba compiles
    # with an overlap check (the pass with the loop 51.9 ms, with the slice 57.2, in
    # in-process alternation)
    big = 0
    for j in range(nn):
        big = max(big, len(Lb[j]))
    Lbuf = np.empty(big)
    for j in range(nn - 1, -1, -1):
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        if k == 0:
            continue
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        for r in range(R):
            E[r] = _ZE
        for g in range(0, R8, 8):
            gather8(XM, XE, rpos, q0, b, R, g, mR, eR, 0, E, g)
            gather8_rows(XM, XE, rpos, p0, k, R, g, mP, eP, 0, E, g)
        if R8 < R:
            _gather_rows(XM, XE, rpos, q0, b, True, R8, R, mR, eR, E)
            _gather_rows(XM, XE, rpos, p0, k, False, R8, R, mP, eP, E)
        active = 0
        for r in range(R):
            if E[r] != _ZE:
                active += 1
        if active == 0:
            continue  # every input zero: the outputs are exactly zero
        if tl[7][j]:
            for r in range(R):
                if E[r] == _ZE:
                    continue
                redone += 1
                _take_column(mP, eP, mR, eR, r, k, b, m1P, e1P, m1R, e1R)
                _backward_node_ext(j, node_ptr, ring_ptr, Lb, m1P, e1P, m1R, e1R, tl, xc)
                _give_column(m1P, e1P, XM, XE, p0, k, r)
            continue
        Lsrc = Lb[j]
        Lx = Lbuf[:len(Lsrc)]
        for i in range(len(Lsrc)):
            Lx[i] = Lsrc[i]
        for g in range(0, R8, 8):
            scale8(mR, eR, b, R, g, E, g, yR)
            scale8(mP, eP, k, R, g, E, g, yP)
        if R8 < R:
            _scale_rows(mR, eR, b, R8, R, E, yR)
            _scale_rows(mP, eP, k, R8, R, E, yP)
        for r in range(R):
            ok[r] = E[r] != _ZE
        for c in range(k - 1, -1, -1):
            base = c * m
            for g in range(0, R8, 8):
                bad = solve_col8(Lx, base, c, k, b, yP, yR, R, g, _SAFE)
                if bad:
                    for r in range(g, g + 8):
                        if ok[r] and (bad >> (r - g)) & 1:
                            ok[r] = _accepts(Lx, base, c, k, m, yP, mP, mR, r, yP[c, r])
            if R8 < R:
                _dots(Lx, base, c, k, b, yP, yR, s, R, R8)
                dg = Lx[base + c]
                for r in range(R8, R):
                    v = (yP[c, r] - s[r]) / dg
                    yP[c, r] = v
                    if ok[r] and not v >= _SAFE:
                        ok[r] = _accepts(Lx, base, c, k, m, yP, mP, mR, r, v)
        for r in range(R):
            if E[r] == _ZE or ok[r]:
                continue
            # exact redo with per-entry exponents, this column only
            redone += 1
            _take_column(mP, eP, mR, eR, r, k, b, m1P, e1P, m1R, e1R)
            _redo_exact(Lx, k, m, m1P, e1P, m1R, e1R)
            _give_column(m1P, e1P, XM, XE, p0, k, r)
        # the accepted columns' outputs, row by row (XM's rows are contiguous), eight
        # columns at a time where all eight are accepted and in the mantissa's range
        for g in range(0, R8, 8):
            allok[g >> 3] = True
            for r in range(g, g + 8):
                if E[r] == _ZE or not ok[r]:
                    allok[g >> 3] = False
        for t in range(k):
            q = p0 + t
            for g in range(0, R8, 8):
                if allok[g >> 3] and put8(XM, XE, q, R, g, yP, t, E, _LO, _HI):
                    continue
                for r in range(g, g + 8):
                    if E[r] != _ZE and ok[r]:
                        _put(XMf, XEf, q * R + r, yP[t, r], E[r])
            for r in range(R8, R):
                if E[r] != _ZE and ok[r]:
                    _put(XMf, XEf, q * R + r, yP[t, r], E[r])
    return redone


_local = threading.local()

#: the most a batch's work arrays may take with their zero columns (16 bytes per
#: unknown and column, 16 per grid cell and field): the background refresh's own
#: bound on a batch (``mu_service.refresh.BATCH_BYTES``) is the same figure
PAD_BYTES = 256 << 20


def padded(R: int, n: int, cells: int) -> int:
    """The columns of a batch of ``R`` fields' solve (``n`` unknowns, ``cells`` grid
    cells): the backward pass runs eight at a time in vectors, so a batch of another
    size gets zero columns up to a multiple of eight where its work arrays stay within
    :data:`PAD_BYTES` (a zero column costs its share of the vector work: less than a
    column of the scalar loops); else ``R``."""
    Rp = -(-R // 8) * 8
    return Rp if (Rp * n + R * cells) * 16 <= PAD_BYTES else R


def _scratch(n: int, R: int, h: int, w: int) -> tuple[np.ndarray, ...]:
    """Per-thread work arrays (reused: their pages are touched once, not per batch):
    (XM, XE) position-major (n, R), zero; one (xm, xe) zero; the outputs' log μ
    (R, h, w) and u on the padded grid, four right-hand sides interleaved
    (ceil(R / 4), (h + 2) (w + 2), 4).

    XM and XE are C-contiguous views of flat buffers with room for a few more unknowns
    and right-hand sides than asked: batches of another size, and the same map after
    an update (a few unknowns more or fewer), reuse them: new buffers of this size cost
    first-touch page faults (1024² batches of 8 after each update: 87-93 ms a field with
    new buffers, 72-78 ms reused; bench/refresh_batches.py).  A map of less than half the
    room, or of another shape, gets new ones."""
    wk = getattr(_local, "work", None)
    if wk is None or n > wk[0] or R > wk[1] or n < wk[0] // 2 or (h, w) != wk[2]:
        n_cap = n + max(1024, n >> 8)
        r_cap = max(R, wk[1] if wk is not None else 0)
        _local.work = None  # the old ones go first
        size = n_cap * r_cap
        wk = (n_cap, r_cap, (h, w), np.empty(size), np.empty(size, dtype=np.int64), np.zeros(n_cap),
              np.full(n_cap, _ZE, dtype=np.int64), np.empty((r_cap, h, w)),
              np.empty(((r_cap + 3) // 4, (h + 2) * (w + 2), 4)))
        _local.work = wk
    _n_cap, r_cap, _hw, bm, be, xm, xe, logmu, up = wk
    XM, XE = bm[:n * R].reshape(n, R), be[:n * R].reshape(n, R)
    XM.fill(0.0)
    XE.fill(_ZE)
    # xm, xe: zero everywhere between batches (the forward passes' entries are moved out)
    return XM, XE, xm[:n], xe[:n], logmu, up


def blocked_cells(free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The blocked cells of the grid ``free`` and of its one-cell padded grid (padding
    included), flat: where :func:`_output_many` sets the reused output buffers.  Kept
    with this thread's batch scratch for the last grid asked: every refresh batch of a
    map version asks for the same (``np.flatnonzero`` of 2 x 262,144 cells at 512² was
    1.5 % of the service's CPU at 4 Hz), and work memory of the batch, not of every
    planner, is what holds them."""
    kept = getattr(_local, "blocked", None)
    if kept is not None and kept[0] is free:
        return kept[1]
    cells = (np.flatnonzero(~free).astype(np.int64), np.flatnonzero(~np.pad(free, 1)).astype(np.int64))
    _local.blocked = (free, cells)
    return cells


@njit(cache=True, nogil=True)
def _move_path(path, npath, node_ptr, xm, xe, XM, XE, r):
    """Column r of (XM, XE) = the forward pass's (xm, xe) on its path nodes; those
    entries of (xm, xe) are zeroed again (nothing else is nonzero there)."""
    for i in range(npath):
        j = path[i]
        for p in range(node_ptr[j], node_ptr[j + 1]):
            XM[p, r] = xm[p]
            XE[p, r] = xe[p]
            xm[p] = 0.0
            xe[p] = _ZE


@njit(cache=True, nogil=True)
def _output_many(XM, XE, ps, pos, posu, blocked, blocked_pad, LOGMU, UP):
    """Every column's log μ (``LOGMU[r]``, the grid flat) and u (``UP[r // 4, :, r % 4]``,
    the padded grid flat, four columns interleaved) in one pass over the positions,
    each value the single solve's (:func:`._solves._output_pos` of that column, goal
    included: log μ 0, u 1).  ``blocked``/``blocked_pad``: the grid's blocked cells and
    the padded grid's blocked cells and padding (log μ -inf, u 0: the buffers are
    reused).  The lanes of the last group beyond the R columns are set to 1 (their
    certificates are not used)."""
    n, RS = XM.shape  # RS >= R: the batch may be padded with zero columns (solve_many)
    R = len(ps)
    LM = LOGMU.reshape(LOGMU.shape[0], -1)
    mg = np.empty(R)
    eg = np.empty(R, dtype=np.int64)
    lmg = np.empty(R)
    for r in range(R):
        mg[r] = XM[ps[r], r]
        eg[r] = XE[ps[r], r]
        lmg[r] = math.log(mg[r])
    for r in range(R, 4 * ((R + 3) // 4)):
        UP[r >> 2, :, r & 3] = 1.0
    for t in range(len(blocked)):
        for r in range(R):
            LM[r, blocked[t]] = -np.inf
    for t in range(len(blocked_pad)):
        for r in range(R):
            UP[r >> 2, blocked_pad[t], r & 3] = 0.0
    P = UP.shape[1]
    R8 = R - R % 8  # u eight columns at a time in vectors (._simd.u8), the rest scalar
    for k in range(n):
        pk = pos[k]
        qk = posu[k]
        for g in range(0, R8, 8):
            if not u8(XM, XE, k, RS, g, mg, eg, UP, P, qk):
                for r in range(g, g + 8):
                    UP[r >> 2, qk, r & 3] = _u_of(XM[k, r], XE[k, r], mg[r], eg[r])
        for r in range(R8, R):
            UP[r >> 2, qk, r & 3] = _u_of(XM[k, r], XE[k, r], mg[r], eg[r])
        for r in range(R):
            LM[r, pk] = _logmu_of(XM[k, r], XE[k, r], eg[r], lmg[r])
    for r in range(R):
        LM[r, pos[ps[r]]] = 0.0
        UP[r >> 2, posu[ps[r]], r & 3] = 1.0


@njit(cache=True, nogil=True, inline="always")
def _move_bits(mv):
    """The eight moves of a move mask (:func:`.operator.move_mask`) as 0.0 / 1.0."""
    return (float(mv & 1), float((mv >> 1) & 1), float((mv >> 2) & 1), float((mv >> 3) & 1),
            float((mv >> 4) & 1), float((mv >> 5) & 1), float((mv >> 6) & 1), float((mv >> 7) & 1))


@njit(cache=True, nogil=True, inline="always")
def _sums(U, i, W2, ln, b0, b1, b2, b3, b4, b5, b6, b7, dl, ws, wd):
    """(sum_j w_j u_j, d_i u_i) of lane ``ln`` at padded index i, as
    :func:`._kernels.residual_padded` forms them."""
    ui = U[i, ln] * dl
    s = (ws * (b0 * U[i - W2, ln] + b1 * U[i + 1, ln] + b2 * U[i + W2, ln] + b3 * U[i - 1, ln])
         + wd * (b4 * U[i - W2 + 1, ln] + b5 * U[i + W2 + 1, ln] + b6 * U[i + W2 - 1, ln] + b7 * U[i - W2 - 1, ln]))
    return s, ui


@njit(cache=True, nogil=True, error_model="numpy")
def _residual_many(UP, LOGMU, R, gpad, moves, level, dlut, row_ptr, cols, ws, wd, res, full):
    """The residual certificates of the first ``R`` columns of :func:`_output_many`'s
    outputs, four columns per pass over the free cells (their extremes in registers,
    one test for the four where all are plain), each the value
    :func:`._kernels.residual_padded` gives that column alone (the same ratio s/u of
    each cell, the same extremes), or ``full[r]`` set where that column has a cell near
    or below underflow: its certificate is then :func:`~._kernels.residual_padded`'s
    (which takes those cells in extended range; the caller runs it).  ``gpad[r]``: the
    padded index of column r's goal (skipped, as the goal mask; -1 beyond R).

    A cell at u = 0 whose neighbour sum is 0 too (another component) is taken at once:
    the exact rule's 0, where its log μ and its neighbours' are -inf.  Where u only
    underflowed to 0 (log μ finite), that column's component also has a cell at u = 0
    next to one above it (on the way to the goal, at u = 1): a cell neither plain nor
    zero, so the column's certificate is ``full``, and this shortcut never reaches it."""
    h, w = LOGMU.shape[1], LOGMU.shape[2]
    W2 = w + 2
    for r in range(R):
        full[r] = False
        res[r] = 0.0
    acc = np.empty(8)  # the four lanes' maxima, then their minima (._simd.ratio4)
    for g in range((R + 3) // 4):
        U = UP[g]
        nact = min(4, R - 4 * g)  # the lanes beyond R (the last group's) are left out
        nslow = 0
        acc[:] = 1.0
        for rr in range(h):
            for t in range(row_ptr[rr], row_ptr[rr + 1]):
                c = cols[t]
                i = (rr + 1) * W2 + c + 1
                # the lanes not taken are only counted: the lane-by-lane pass below finds them
                nslow += 4 - ratio4(U, i, W2, moves[rr, c], dlut[level[rr, c]], ws, wd, gpad, 4 * g, nact, acc)
        if nslow:  # cells at u = 0 or near underflow in some lane: again, lane by lane
            for rr in range(h):
                for t in range(row_ptr[rr], row_ptr[rr + 1]):
                    c = cols[t]
                    i = (rr + 1) * W2 + c + 1
                    b0, b1, b2, b3, b4, b5, b6, b7 = _move_bits(moves[rr, c])
                    dl = dlut[level[rr, c]]
                    for ln in range(4):
                        r = 4 * g + ln
                        if r >= R or i == gpad[r] or full[r]:
                            continue
                        s, ui = _sums(U, i, W2, ln, b0, b1, b2, b3, b4, b5, b6, b7, dl, ws, wd)
                        if (ui > 1e-290 and s > 1e-290) or (ui == 0.0 and s == 0.0):
                            continue  # taken by the pass
                        if LOGMU[r, rr, c] == -np.inf:  # u = 0: fine only if every neighbour is 0 too
                            res[r] = max(res[r], _log_residual_at(LOGMU[r], moves, rr, c, ws, wd, dl))
                        else:
                            full[r] = True
        for ln in range(4):
            r = 4 * g + ln
            if r < R:
                if acc[4 + ln] == 0.0 or acc[ln] == np.inf:
                    res[r] = np.inf
                else:
                    res[r] = max(res[r], math.log(acc[ln]), -math.log(acc[4 + ln]))


def solve_many(factor: Any, sources: Sequence[int], pos: np.ndarray, posu: np.ndarray, grid: Any,
               weights: tuple[float, float]) -> Iterator[tuple[np.ndarray, float]]:
    """The single-cell goals ``sources`` (free-cell indices) of a supernodal ``factor``,
    solved together: yields, per source in order, its ``log mu`` (a new (h, w) array)
    and its residual certificate, each the single solve's
    (:meth:`~.supernodal.SupernodalFactor.solve_into` of that one source, and
    :func:`~._kernels.residual_padded`) to rounding.  ``pos``/``posu``: each position's
    flat index in the grid and in the one-cell padded grid; ``grid``: the planner's
    (shape, blocked cells, blocked padded cells, moves, level, dlut, free
    rows' pointers, free columns) for the outputs and certificates."""
    shape, blocked, blocked_pad, moves, level, dlut, row_ptr, cols = grid
    src = np.asarray(sources, dtype=np.int64)
    if src.ndim != 1 or src.size == 0:
        raise ValueError("at least one source is required")
    if src.min() < 0 or src.max() >= factor.n:
        raise ValueError(f"source index out of range 0..{factor.n - 1}")
    R = int(src.size)
    n = int(factor.n)
    h, w = shape
    ps = factor.iperm[src]
    XM, XE, xm, xe, LOGMU, UP = _scratch(n, padded(R, n, h * w), h, w)
    for r in range(R):
        # the sparse forward pass of each goal, as the single solve's, one column at a time
        path, npath = factor._forward(int(ps[r]), xm, xe)
        _move_path(path, npath, factor.node_ptr, xm, xe, XM, XE, r)
    mx = int(max(np.diff(factor.node_ptr).max(initial=1), np.diff(factor.ring_ptr).max(initial=1)))
    factor.redone = _backward_multi(factor.node_ptr, factor.ring_ptr, factor.rpos, factor.Lb, XM, XE,
                                    factor._tl(), factor._xc(), mx)
    _output_many(XM, XE, ps, pos, posu, blocked, blocked_pad, LOGMU, UP)
    gpad = np.full(4 * ((R + 3) // 4), -1, dtype=np.int64)
    gpad[:R] = posu[ps]
    res = np.empty(R)
    full = np.zeros(R, dtype=np.bool_)
    _residual_many(UP, LOGMU, R, gpad, moves, level, dlut, row_ptr, cols, weights[0], weights[1], res, full)
    for r in range(R):
        log_mu = np.empty(shape)
        np.copyto(log_mu, LOGMU[r])
        residual = float(res[r])
        if full[r]:  # cells near or below underflow: the single solve's certificate, in extended range
            gmask = np.zeros(shape, dtype=np.bool_)
            gmask.reshape(-1)[pos[ps[r]]] = True
            u = np.ascontiguousarray(UP[r // 4, :, r % 4]).reshape(h + 2, w + 2)
            residual = float(residual_padded(log_mu, u, moves, level, dlut, gmask, posu,
                                             np.ascontiguousarray(XM[:, r]), np.ascontiguousarray(XE[:, r]),
                                             row_ptr, cols, *weights))
        yield log_mu, residual
