"""Several goals' fields in one pass over the supernodal factor (background refresh).

A single goal's solve (:meth:`.supernodal.SupernodalFactor.solve_into`) is a sparse
forward pass from the goal's node to the root, then a full backward pass
``L^T x = z`` over every front.  The backward pass reads the whole factor for one
right-hand side, so it is bound by memory bandwidth (about 25 ms for the 77 MB factor
of a 512² map).  :func:`solve_many_into` runs the backward pass for ``R`` goals at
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
"""

from __future__ import annotations

import math
import threading
from typing import Any, Callable, Iterator, Sequence

import numpy as np
from numba import njit

from ._solves import _P2N, _SAFE, _ZE, _add_aligned, _backward_node_ext, _output_pos, _put

__all__ = ["solve_many_into"]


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
def _dots(Lx, base, c, k, b, yP, yR, s, R):
    """``s[r] = sum_i L[i, c] yP[i, r] + sum_t L[k + t, c] yR[t, r]`` for the R columns
    (i over c+1..k-1, t over the b ring entries), each column's sum in the same order
    as a plain loop (so bit for bit the same), 8 and then 4 columns at a time with
    their sums in registers: one read of L's column per 8 right-hand sides, and no
    load and store of the sums at every term (the plain loop's; about 2x slower)."""
    r0 = 0
    while r0 + 8 <= R:
        a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = 0.0
        for i in range(c + 1, k):
            lv = Lx[base + i]
            a0 += lv * yP[i, r0]
            a1 += lv * yP[i, r0 + 1]
            a2 += lv * yP[i, r0 + 2]
            a3 += lv * yP[i, r0 + 3]
            a4 += lv * yP[i, r0 + 4]
            a5 += lv * yP[i, r0 + 5]
            a6 += lv * yP[i, r0 + 6]
            a7 += lv * yP[i, r0 + 7]
        for t in range(b):
            lv = Lx[base + k + t]
            a0 += lv * yR[t, r0]
            a1 += lv * yR[t, r0 + 1]
            a2 += lv * yR[t, r0 + 2]
            a3 += lv * yR[t, r0 + 3]
            a4 += lv * yR[t, r0 + 4]
            a5 += lv * yR[t, r0 + 5]
            a6 += lv * yR[t, r0 + 6]
            a7 += lv * yR[t, r0 + 7]
        s[r0] = a0
        s[r0 + 1] = a1
        s[r0 + 2] = a2
        s[r0 + 3] = a3
        s[r0 + 4] = a4
        s[r0 + 5] = a5
        s[r0 + 6] = a6
        s[r0 + 7] = a7
        r0 += 8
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
    m1P = np.empty(mx)
    e1P = np.empty(mx, dtype=np.int64)
    m1R = np.empty(mx)
    e1R = np.empty(mx, dtype=np.int64)
    nn = len(node_ptr) - 1
    redone = 0
    for j in range(nn - 1, -1, -1):
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        if k == 0:
            continue
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        Lx = Lb[j]
        for r in range(R):
            E[r] = _ZE
        for t in range(b):
            q = rpos[q0 + t]
            for r in range(R):
                mm = XM[q, r]
                ee = XE[q, r]
                mR[t, r] = mm
                eR[t, r] = ee
                if mm != 0.0 and ee > E[r]:
                    E[r] = ee
        for t in range(k):
            for r in range(R):
                mm = XM[p0 + t, r]
                ee = XE[p0 + t, r]
                mP[t, r] = mm
                eP[t, r] = ee
                if mm != 0.0 and ee > E[r]:
                    E[r] = ee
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
        for t in range(b):
            for r in range(R):
                d = E[r] - eR[t, r]
                yR[t, r] = mR[t, r] * _P2N[d] if d <= 1100 else 0.0
        for t in range(k):
            for r in range(R):
                d = E[r] - eP[t, r]
                yP[t, r] = mP[t, r] * _P2N[d] if d <= 1100 else 0.0
        for r in range(R):
            ok[r] = E[r] != _ZE
        for c in range(k - 1, -1, -1):
            base = c * m
            _dots(Lx, base, c, k, b, yP, yR, s, R)
            dg = Lx[base + c]
            for r in range(R):
                v = (yP[c, r] - s[r]) / dg
                yP[c, r] = v
                if ok[r] and not v >= _SAFE:
                    if v != 0.0 or mP[c, r] != 0.0:
                        ok[r] = False
                        continue
                    for i in range(c + 1, m):  # an exact zero only if every term has a zero factor
                        if Lx[base + i] != 0.0 and (yP[i, r] if i < k else mR[i - k, r]) != 0.0:
                            ok[r] = False
                            break
        for r in range(R):
            if E[r] == _ZE or ok[r]:
                continue
            # exact redo with per-entry exponents, this column only
            redone += 1
            _take_column(mP, eP, mR, eR, r, k, b, m1P, e1P, m1R, e1R)
            _redo_exact(Lx, k, m, m1P, e1P, m1R, e1R)
            _give_column(m1P, e1P, XM, XE, p0, k, r)
        # the accepted columns' outputs, row by row (XM's rows are contiguous)
        for t in range(k):
            row_m, row_e = XM[p0 + t], XE[p0 + t]
            for r in range(R):
                if E[r] != _ZE and ok[r]:
                    _put(row_m, row_e, r, yP[t, r], E[r])
    return redone


_local = threading.local()


def _scratch(n: int, R: int) -> tuple[np.ndarray, ...]:
    """Per-thread work arrays (reused: their pages are touched once, not per batch):
    (XM, XE) position-major (n, R), zero; their transposes (R, n); one (xm, xe) zero.

    They are C-contiguous views of flat buffers with room for a few more unknowns and
    for the largest batch seen, so that batches of another size, and the same map after
    an update (a few unknowns more or fewer), reuse them: new buffers of this size cost
    first-touch page faults (1024² batches of 8 after each update: 87-93 ms a field with
    new buffers, 72-78 ms reused; bench/refresh_batches.py).  A map of less than half the
    room gets new, smaller ones."""
    w = getattr(_local, "work", None)
    if w is None or n > w[0] or R > w[1] or n < w[0] // 2:
        n_cap = n + max(1024, n >> 8)
        r_cap = max(R, w[1] if w is not None else 0)
        _local.work = None  # the old ones go first
        size = n_cap * r_cap
        w = (n_cap, r_cap, np.empty(size), np.empty(size, dtype=np.int64), np.empty(size),
             np.empty(size, dtype=np.int64), np.zeros(n_cap), np.full(n_cap, _ZE, dtype=np.int64))
        _local.work = w
    _n_cap, _r_cap, bm, be, bmt, bet, xm, xe = w
    XM, XE = bm[:n * R].reshape(n, R), be[:n * R].reshape(n, R)
    XM.fill(0.0)
    XE.fill(_ZE)
    # xm, xe: zero everywhere between batches (the forward passes' entries are moved out)
    return XM, XE, bmt[:n * R].reshape(R, n), bet[:n * R].reshape(R, n), xm[:n], xe[:n]


@njit(cache=True, nogil=True)
def _transpose(XM, XE, XMt, XEt):
    n, R = XM.shape
    for p in range(n):
        for r in range(R):
            XMt[r, p] = XM[p, r]
            XEt[r, p] = XE[p, r]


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


def solve_many_into(factor: Any, sources: Sequence[int], pos: np.ndarray, posu: np.ndarray,
                    u: np.ndarray) -> Iterator[Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]]:
    """The single-cell goals ``sources`` (free-cell indices) of a supernodal ``factor``,
    solved together.  Yields, per source in order, a function that writes that
    column's ``log mu`` to the given flat array and ``u`` to ``u`` (through ``pos``
    and ``posu``, as :meth:`~.supernodal.SupernodalFactor.solve_into` of that one
    source does) and returns its position-indexed mantissas and exponents
    ``(xm, xe)`` for the residual certificate (valid until the next one is called:
    ``u`` and the work arrays are reused)."""
    src = np.asarray(sources, dtype=np.int64)
    if src.ndim != 1 or src.size == 0:
        raise ValueError("at least one source is required")
    if src.min() < 0 or src.max() >= factor.n:
        raise ValueError(f"source index out of range 0..{factor.n - 1}")
    R = int(src.size)
    n = int(factor.n)
    ps = factor.iperm[src]
    XM, XE, XMt, XEt, xm, xe = _scratch(n, R)
    for r in range(R):
        # the sparse forward pass of each goal, as the single solve's, one column at a time
        path, npath = factor._forward(int(ps[r]), xm, xe)
        _move_path(path, npath, factor.node_ptr, xm, xe, XM, XE, r)
    mx = int(max(np.diff(factor.node_ptr).max(initial=1), np.diff(factor.ring_ptr).max(initial=1)))
    factor.redone = _backward_multi(factor.node_ptr, factor.ring_ptr, factor.rpos, factor.Lb, XM, XE,
                                    factor._tl(), factor._xc(), mx)
    _transpose(XM, XE, XMt, XEt)
    for r in range(R):
        def write(logmu: np.ndarray, r: int = r) -> tuple[np.ndarray, np.ndarray]:
            g = int(ps[r])
            xm_r, xe_r = XMt[r], XEt[r]
            _output_pos(xm_r, xe_r, float(xm_r[g]), int(xe_r[g]), pos, logmu, posu, u)
            return xm_r, xe_r
        yield write
