"""Extended-range fronts of the supernodal factor: tiles with binary exponents.

A front whose entries leave double range (the top fronts of large open maps:
entries between separator cells decay like exp(-c * distance)) is processed as
tiles: its variables are cut into tiles of consecutive variables along grid
lines (:func:`._symbolic._tiles`) and every tile pair (I, J) holds mantissas
``M`` (in place, in the node's factor block or update matrix) and one binary
exponent ``E[I, J]``: value = M * 2**E, max|M| about 1 (an all-zero tile has
exponent :data:`ZERO`).  The partial Cholesky is right-looking by tile column:
``dpotrf`` on the diagonal tile, ``dtrsm`` below it, then ``dsyrk``/``dgemm``
trailing updates with alpha = -2**(E_IK + E_JK - E_IJ) (the destination is
rescaled first when that exponent would be positive).  Children's update
matrices are extend-added with their own tile exponents aligned.

**No loss goes unnoticed.**  Flush-to-zero is on, BLAS runs single-threaded in
the calling thread, and every tile operation clears and then tests the
thread's sticky underflow flag.  A set flag (some product or result fell below
2**-1022 in the units it was computed in), an alignment or rescaling that
dropped a non-zero value, an update whose every term is below the
destination's range (skipped), or an operand tile with *exceptions* (below)
makes the destination tile *lossy*, and ``lossy[I, J]`` records the largest
exponent of the units in which anything was lost.  Every off-diagonal of an
M-matrix factor is a sum of terms of one sign, so lost terms only make a result
smaller, each by less than 2**(lossy - 1022): an entry of at least
2**(lossy - 900) is exact to 2**-110 relative (with thousands of terms).
Smaller entries of a lossy tile, exact zeros included, are *suspicious*; each
is recomputed exactly, term by term in extended range (mantissa + exponent),
from the assembled front (operator entries + children's update matrices, read
again) and the finished columns, *before* any later operation uses it (right
after the ``dtrsm`` of its tile column; for the update matrix at the end).
Rows without any non-zero in a tile column are skipped, so the exact zeros
between cells that the box does not connect cost a few tests each.  A
recomputed value that does not fit its tile's range becomes an *exception*
(mantissa, exponent) kept per node beside the block (the block holds 0 there).
The factor is therefore exact entry by entry, without a residual check; the
planner's certificate still checks every field.

Tile exponents are kept tight, since losses are judged in the units they
happen in: a tile's exponent comes from the largest entry landing in it at
assembly, and a trailing update's from ``max_c (|A[:, c]| |B[:, c]|)`` (within a
factor nk of the product's largest entry: all terms have one sign); an update
whose operands share no non-zero column is skipped (its product is exactly 0).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._assemble import _assemble_operator
from ._exact import _NOEXP, NOLOSS, ZERO, _absorb, _pow2, _resolve, _taddr, _tile_of
from .operator import NEIGHBOURS

_DR = np.array([d[0] for d in NEIGHBOURS], dtype=np.int64)
_DC = np.array([d[1] for d in NEIGHBOURS], dtype=np.int64)


# --------------------------------------------------------------- front ops
@njit(cache=True, nogil=True)
def _renorm(A, off, lda, nr, nc, diag):
    """Scale a tile so that max|M| is in [0.5, 1); returns (exponent shift, or ZERO
    if the tile is all zero; whether a non-zero entry underflowed to 0 on the way
    down).  ``diag``: lower triangle only."""
    mx = 0.0
    for cc in range(nc):
        base = off + cc * lda
        for rr in range(cc if diag else 0, nr):
            v = abs(A[base + rr])
            if v > mx:
                mx = v
    if mx == 0.0:
        return ZERO, False
    s = math.frexp(mx)[1]
    lost = False
    if s != 0:
        f = _pow2(-s)
        for cc in range(nc):
            base = off + cc * lda
            for rr in range(cc if diag else 0, nr):
                v = A[base + rr]
                A[base + rr] = v * f
                if s > 0 and v != 0.0 and A[base + rr] == 0.0:
                    lost = True
    return s, lost


@njit(cache=True, nogil=True)
def _scale_tile(A, off, lda, nr, nc, diag, e):
    """Multiply a tile by 2**e (e <= 0 may underflow: the caller tests the flag)."""
    while e != 0:
        s = max(-1000, min(1000, e))
        f = _pow2(s)
        for cc in range(nc):
            base = off + cc * lda
            for rr in range(cc if diag else 0, nr):
                A[base + rr] *= f
        e -= s


@njit(cache=True, nogil=True)
def _ext_context(j, k, b, m, Ls, F22, tb, nt, ntk, coff, where):
    """The front's working state ``F`` for the phases below (tile exponents ``E``, loss
    exponents, exception counts per tile, row/column information, tile of each position)."""
    E = np.empty((nt, nt), dtype=np.int64)
    lossy = np.empty((nt, nt), dtype=np.int64)
    xcnt = np.empty((nt, nt), dtype=np.int64)
    rownz = np.empty((m, max(ntk, 1)), dtype=np.uint8)
    mxk = 1
    for K in range(ntk):
        mxk = max(mxk, tb[K + 1] - tb[K])
    cx = np.empty((nt, mxk), dtype=np.int64)
    tof = np.empty(m, dtype=np.int64)
    for I in range(nt):
        for p in range(tb[I], tb[I + 1]):
            tof[p] = I
    for I in range(nt):
        for J in range(nt):
            E[I, J] = ZERO
            lossy[I, J] = NOLOSS
            xcnt[I, J] = 0
    # nt and ntk as int64 whatever the caller's integers: kernels taking them (and
    # the tile indices ranging over them) are compiled once, not per integer type
    return (j, k, b, m, Ls, F22, tb, np.int64(nt), np.int64(ntk), E, lossy, xcnt, rownz, cx, tof, coff, where)


@njit(cache=True, nogil=True)
def _ext_assemble(F, V):
    """Assemble the front: tile exponents from the entries that land in each tile,
    then the mantissas aligned to them (children's update matrices, the operator's
    rows), each tile renormalized; a dropped value makes its tile lossy.

    Five phases; the children's two (:func:`_asm_child_exponents`,
    :func:`_asm_child_mantissas`) and the zeroing (:func:`_asm_zero`: the first touch of
    a new factor block's pages, a large part of the time) can be shared between threads by parent tile
    column (each tile written by one thread, each entry's terms added in the same
    order: the operator's, then the children's, last child first)."""
    _asm_own_exponents(F, V)
    _asm_child_exponents(F, V, 0, 1)
    _asm_zero(F, 0, 1)
    _asm_operator(F, V)
    _asm_child_mantissas(F, V, 0, 1)


@njit(cache=True, nogil=True)
def _asm_own_exponents(F, V):
    """Tile exponents of the operator's entries (the diagonal's; 0 for off-diagonals)."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    sym, op, Ub, stack, tl, xc = V
    node_ptr, cells, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    moves, level, dlut, ws, wd = op
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    h, w = moves.shape
    p0 = node_ptr[j]
    # exponents first: every tile pair a child's tile can reach gets at least its exponent
    for t in range(k):
        q = cells[p0 + t]
        r = q // w
        c = q - r * w
        I = tof[t]
        e = math.frexp(dlut[level[r, c]])[1]
        if e > E[I, I]:
            E[I, I] = e
        mv = moves[r, c]
        for d in range(8):
            if (mv >> d) & 1:
                q2 = (r + _DR[d]) * w + c + _DC[d]
                if cpos[q2] < p0:
                    continue
                u = where[q2]
                if u > t and E[tof[u], I] < 0:
                    E[tof[u], I] = 0


@njit(cache=True, nogil=True)
def _asm_child_exponents(F, V, part, nparts):
    """Children: every parent tile pair gets the largest exponent of the entries landing
    in it (tile maxima in double per child tile pair, one frexp per tile pair); parent
    tile columns J = part, part + nparts, ... (one share of a thread pool)."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    sym, op, Ub, stack, tl, xc = V
    node_ptr, cells, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    moves, level, dlut, ws, wd = op
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    h, w = moves.shape
    p0 = node_ptr[j]
    mxv = np.zeros((nt, nt))
    for ci in range(child_ptr[j], child_ptr[j + 1]):
        ch = child[ci]
        if not has_u[ch]:
            continue
        cq = ring_ptr[ch]
        bc = ring_ptr[ch + 1] - cq
        o = coff[ci - child_ptr[j]]
        U = Ub[ch] if o < 0 else stack[o:o + bc * bc]
        ext = isext[ch]
        if ext:
            kc = node_ptr[ch + 1] - node_ptr[ch]
            ntc = tile_ptr[ch + 1] - tile_ptr[ch]
            oc = tile_ptr[ch] + ch
            ntkc = ntks[ch]
            nrc = ntc - ntkc
            tb_c = tbs[oc:oc + ntc + 1]
        else:
            kc = 0
            ntc = 1
            ntkc = 0
            nrc = 1
            tb_c = np.array([0, bc], dtype=np.int32)
        for Jc in range(ntkc, ntc):
            t0 = tb_c[Jc] - kc
            t1 = tb_c[Jc + 1] - kc
            jlo = tof[where[ring[cq + t0]]]
            jhi = tof[where[ring[cq + t1 - 1]]]
            for Ic in range(Jc, ntc):
                ec = EU[EU_off[ch] + (Ic - ntkc) + nrc * (Jc - ntkc)] if ext else 0
                if ec == ZERO:
                    continue
                s0 = tb_c[Ic] - kc
                s1 = tb_c[Ic + 1] - kc
                ilo = tof[where[ring[cq + s0]]]
                ihi = tof[where[ring[cq + s1 - 1]]]
                for tt in range(t0, t1):
                    J = tof[where[ring[cq + tt]]]
                    if J % nparts != part:
                        continue
                    for t in range(max(s0, tt), s1):
                        v = abs(U[t + tt * bc])
                        if v != 0.0:
                            I = tof[where[ring[cq + t]]]
                            if v > mxv[I, J]:
                                mxv[I, J] = v
                for J in range(jlo, jhi + 1):
                    if J % nparts != part:
                        continue
                    for I in range(max(ilo, J), ihi + 1):
                        if mxv[I, J] != 0.0:
                            e = ec + math.frexp(mxv[I, J])[1]
                            if e > E[I, J]:
                                E[I, J] = e
                            mxv[I, J] = 0.0
        if not ext:
            continue
        xbuf, xs, xn, xu, KB, MB, EB = xc
        B = xbuf[ch]
        for x in range(xs[ch] + xu[ch], xs[ch] + xn[ch]):  # children's exceptions: the largest counts too
            key = KB[B][x]
            tk = key >> 32
            Jc = tk // ntc
            Ic = tk - Jc * ntc
            ii = where[ring[cq + tbs[oc + Ic] + (key & 0xFFFF) - kc]]
            jj = where[ring[cq + tbs[oc + Jc] + ((key >> 16) & 0xFFFF) - kc]]
            ee = EB[B][x]
            if tof[jj] % nparts == part and ee > E[tof[ii], tof[jj]]:
                E[tof[ii], tof[jj]] = ee


@njit(cache=True, nogil=True)
def _asm_zero(F, part, nparts):
    """The front's tile columns J = part, part + nparts, ... zeroed (factor block
    columns whole, update-matrix columns their lower triangle)."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    for J in range(part, nt, nparts):
        if J < ntk:
            Ls[tb[J] * m:tb[J + 1] * m] = 0.0
        else:
            for jj in range(tb[J] - k, tb[J + 1] - k):
                F22[jj * b + jj:(jj + 1) * b] = 0.0


@njit(cache=True, nogil=True)
def _asm_operator(F, V):
    """The mantissas: the operator's entries aligned to their tile's exponent (all
    exponents are known: after the two exponent phases), into the zeroed front."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    sym, op, Ub, stack, tl, xc = V
    node_ptr, cells, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    moves, level, dlut, ws, wd = op
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    h, w = moves.shape
    p0 = node_ptr[j]
    _assemble_operator(Ls, E, tof, k, m, p0, cells, cpos, where, moves, level, dlut, ws, wd)


@njit(cache=True, nogil=True)
def _asm_child_mantissas(F, V, part, nparts):
    """The children's update matrices added, aligned to their tile's exponent (last
    child first), then every tile renormalized; parent tile columns J = part,
    part + nparts, ... (one share of a thread pool)."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    sym, op, Ub, stack, tl, xc = V
    node_ptr, cells, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    moves, level, dlut, ws, wd = op
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    h, w = moves.shape
    p0 = node_ptr[j]
    for ci in range(child_ptr[j + 1] - 1, child_ptr[j] - 1, -1):
        ch = child[ci]
        if not has_u[ch]:
            continue
        cq = ring_ptr[ch]
        bc = ring_ptr[ch + 1] - cq
        o = coff[ci - child_ptr[j]]
        U = Ub[ch] if o < 0 else stack[o:o + bc * bc]
        ext = isext[ch]
        if ext:
            kc = node_ptr[ch + 1] - node_ptr[ch]
            ntc = tile_ptr[ch + 1] - tile_ptr[ch]
            oc = tile_ptr[ch] + ch
            ntkc = ntks[ch]
            nrc = ntc - ntkc
        for tt in range(bc):
            pc = where[ring[cq + tt]]
            J = tof[pc]
            if J % nparts != part:
                continue
            if ext:
                Jc = _tile_of(tbs[oc:oc + ntc + 1], ntc, kc + tt)
                Ic = Jc
            for t in range(tt, bc):
                v = U[t + tt * bc]
                if v == 0.0:
                    continue
                pr = where[ring[cq + t]]
                I = tof[pr]
                if ext:
                    while tbs[oc + Ic + 1] <= kc + t:
                        Ic += 1
                    d = E[I, J] - EU[EU_off[ch] + (Ic - ntkc) + nrc * (Jc - ntkc)]
                else:
                    d = E[I, J]
                if d > 1022:
                    lossy[I, J] = max(lossy[I, J], E[I, J])
                    continue
                vv = v * _pow2(-d)
                if vv == 0.0:
                    lossy[I, J] = max(lossy[I, J], E[I, J])
                    continue
                if pc < k:
                    Ls[pr + pc * m] += vv
                else:
                    F22[(pr - k) + (pc - k) * b] += vv
        if ext:
            xbuf, xs, xn, xu, KB, MB, EB = xc
            B = xbuf[ch]
            for x in range(xs[ch] + xu[ch], xs[ch] + xn[ch]):
                key = KB[B][x]
                tk = key >> 32
                Jc = tk // ntc
                Ic = tk - Jc * ntc
                pr = where[ring[cq + tbs[oc + Ic] + (key & 0xFFFF) - kc]]
                pc = where[ring[cq + tbs[oc + Jc] + ((key >> 16) & 0xFFFF) - kc]]
                I = tof[pr]
                J = tof[pc]
                if J % nparts != part:
                    continue
                d = EB[B][x] - E[I, J]
                vv = -MB[B][x] * _pow2(d) if d >= -1022 else 0.0
                if vv == 0.0:
                    lossy[I, J] = max(lossy[I, J], E[I, J])
                    continue
                if pc < k:
                    Ls[pr + pc * m] += vv
                else:
                    F22[(pr - k) + (pc - k) * b] += vv
    # (scaling by a power of two is exact unless it underflows, which the loops above test)
    for J in range(part, nt, nparts):
        for I in range(J, nt):
            if E[I, J] == ZERO:
                continue
            inf22, off, lda = _taddr(I, J, ntk, tb, k, m, b)
            A = F22 if inf22 else Ls
            s, lost = _renorm(A, off, lda, tb[I + 1] - tb[I], tb[J + 1] - tb[J], I == J)
            if s == ZERO:
                E[I, J] = ZERO
            else:
                E[I, J] += s
            if lost:
                lossy[I, J] = max(lossy[I, J], E[I, J])


@njit(cache=True, nogil=True)
def _ext_diag(K, F, V, X, blas, fe, stats):
    """Diagonal tile K: in units of 1, ``dpotrf``, its suspicious entries resolved.
    Returns the exceptions ``X`` and -1, or the position of a non-positive pivot."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    potrf, trsm, syrk, gemm = blas
    feclear, fetest, under, sink = fe
    xk, xm, xe, x1 = X
    chars = np.array([ord('L'), ord('R'), ord('T'), ord('N')], dtype=np.uint8)
    iv = np.zeros(4, dtype=np.int32)
    c0 = tb[K]
    nk = tb[K + 1] - c0
    feclear(under)
    if E[K, K] != 0 and E[K, K] != ZERO:
        _scale_tile(Ls, c0 + c0 * m, m, nk, nk, np.bool_(True), E[K, K])  # not a literal: one compilation
    E[K, K] = 0
    iv[0] = m
    iv[1] = nk
    iv[3] = 0
    potrf(chars.ctypes.data, iv[1:].ctypes.data, Ls[c0 + c0 * m:].ctypes.data, iv.ctypes.data, iv[3:].ctypes.data)
    chars[0] = ord('L')  # keeps ``chars`` alive past the call
    if iv[3] != 0:
        return (xk, xm, xe, x1), c0 + iv[3] - 1
    if fetest(under) != 0:
        lossy[K, K] = max(lossy[K, K], 0)
    if lossy[K, K] != NOLOSS:
        sym, op, Ub, stack, tl, xc = V
        xk, xm, xe, x1 = _resolve(j, K, K, k, m, b, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, coff, where, sym, op,
                                  Ub, stack, tl, xc, xk, xm, xe, x1, fe, stats)
        xk, xm, xe, x1 = _absorb(K, K, Ls, c0 + c0 * m, m, tb, nt, E, xcnt, xk, xm, xe, x1)
    return (xk, xm, xe, x1), -1


@njit(cache=True, nogil=True)
def _ext_trsm(K, part, nparts, F, blas, fe):
    """``dtrsm`` of the tiles (I, K), I = K + 1 + part, K + 1 + part + nparts, ...
    (one share of a thread pool), renormalized; losses recorded per tile."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    potrf, trsm, syrk, gemm = blas
    feclear, fetest, under, sink = fe
    chars = np.array([ord('L'), ord('R'), ord('T'), ord('N')], dtype=np.uint8)
    iv = np.zeros(4, dtype=np.int32)
    dv = np.array([1.0])
    c0 = tb[K]
    nk = tb[K + 1] - c0
    iv[0] = m
    iv[1] = nk
    cp = chars.ctypes.data
    for I in range(K + 1 + part, nt, nparts):
        if E[I, K] == ZERO:
            continue  # 0 L^-T is exactly 0 (a lossy one is resolved after)
        _, off, lda = _taddr(I, K, ntk, tb, k, m, b)
        ni = tb[I + 1] - tb[I]
        feclear(under)
        Eb = E[I, K]
        iv[2] = ni
        trsm(cp + 1, cp, cp + 2, cp + 3, iv[2:].ctypes.data, iv[1:].ctypes.data, dv.ctypes.data,
             Ls[c0 + c0 * m:].ctypes.data, iv.ctypes.data, Ls[off:].ctypes.data, iv.ctypes.data)
        s, lost = _renorm(Ls, off, m, ni, nk, np.bool_(False))  # not a literal: one compilation
        E[I, K] = ZERO if s == ZERO else E[I, K] + s
        if fetest(under) != 0 or xcnt[K, K] > 0:
            lossy[I, K] = max(lossy[I, K], Eb, E[I, K])
    chars[0] = ord('L')  # keeps ``chars`` alive past the calls above


@njit(cache=True, nogil=True)
def _ext_resolve_col(K, F, V, X, fe, stats):
    """The suspicious entries of the lossy tiles (I, K), I > K, recomputed exactly (in
    tile order: the exceptions' keys stay sorted)."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    sym, op, Ub, stack, tl, xc = V
    xk, xm, xe, x1 = X
    for I in range(K + 1, nt):
        if lossy[I, K] != NOLOSS:
            _, off, lda = _taddr(I, K, ntk, tb, k, m, b)
            xk, xm, xe, x1 = _resolve(j, I, K, k, m, b, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, coff, where, sym,
                                      op, Ub, stack, tl, xc, xk, xm, xe, x1, fe, stats)
            xk, xm, xe, x1 = _absorb(I, K, Ls, off, m, tb, nt, E, xcnt, xk, xm, xe, x1)
    return (xk, xm, xe, x1)


@njit(cache=True, nogil=True)
def _ext_colinfo(K, part, nparts, F, X):
    """Rows with a non-zero (or an exception) in tile column K, and the exponent of
    each column's largest entry per tile (the product bounds of the updates), for
    the tiles I = K + part, K + part + nparts, ..."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    xk, xm, xe, x1 = X
    c0 = tb[K]
    nk = tb[K + 1] - c0
    for I in range(K + part, nt, nparts):
        for r in range(tb[I], tb[I + 1]):
            rownz[r, K] = 0
        for c in range(nk):
            cx[I, c] = _NOEXP
        if E[I, K] == ZERO and xcnt[I, K] == 0:
            continue
        for c in range(c0, c0 + nk):
            mx = 0.0
            for r in range(max(tb[I], c if I == K else 0), tb[I + 1]):
                v = Ls[r + c * m]
                if v != 0.0:
                    rownz[r, K] = 1
                    if abs(v) > mx:
                        mx = abs(v)
            if mx != 0.0:
                cx[I, c - c0] = math.frexp(mx)[1]
        if xcnt[I, K] > 0:
            for x in range(x1):
                key = xk[x]
                if (key >> 32) == K * nt + I:
                    rownz[tb[I] + (key & 0xFFFF), K] = 1


@njit(cache=True, nogil=True)
def _ext_update(K, part, nparts, F, blas, fe, stats):
    """Trailing updates (I, J) -= (I, K) (J, K)^T, J > K, I >= J: every ``nparts``-th
    tile pair from ``part`` on (one share of a thread pool; each destination tile is
    written by one thread only).  In units where the product fits: every term is at
    most 2**(E_IK + E_JK + max_c (cx_I[c] + cx_J[c])), within a factor nk of it (all
    terms have one sign)."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    potrf, trsm, syrk, gemm = blas
    feclear, fetest, under, sink = fe
    chars = np.array([ord('L'), ord('R'), ord('T'), ord('N')], dtype=np.uint8)
    iv = np.zeros(8, dtype=np.int32)
    dv = np.array([1.0, -1.0, 0.0])
    cp = chars.ctypes.data
    c0 = tb[K]
    nk = tb[K + 1] - c0
    iv[0] = m
    iv[1] = nk
    lgk = 1
    while (1 << lgk) < nk:
        lgk += 1
    task = -1
    for J in range(K + 1, nt):
        nj = tb[J + 1] - tb[J]
        _, offj, _ = _taddr(J, K, ntk, tb, k, m, b)
        for I in range(J, nt):
            task += 1
            if task % nparts != part:
                continue
            if (E[J, K] == ZERO and xcnt[J, K] == 0) or (E[I, K] == ZERO and xcnt[I, K] == 0):
                continue
            ni = tb[I + 1] - tb[I]
            _, offi, _ = _taddr(I, K, ntk, tb, k, m, b)
            inf22, off, lda = _taddr(I, J, ntk, tb, k, m, b)
            A = F22 if inf22 else Ls
            Ep = E[I, K] + E[J, K]  # units of the products of the two operands' mantissas
            bnd = _NOEXP
            for c in range(nk):
                if cx[I, c] != _NOEXP and cx[J, c] != _NOEXP and cx[I, c] + cx[J, c] > bnd:
                    bnd = cx[I, c] + cx[J, c]
            if xcnt[I, K] > 0 or xcnt[J, K] > 0:
                # an exception's terms are not in the product: below 2**(Ep - 1022)
                lossy[I, J] = max(lossy[I, J], Ep)
            if bnd == _NOEXP:
                stats[4] += 1
                continue  # no column with a non-zero in both: the product is exactly 0
            target = max(Ep + bnd + lgk, Ep - 1000)
            feclear(under)
            if E[I, J] == ZERO:
                E[I, J] = target
            elif target > E[I, J]:
                _scale_tile(A, off, lda, ni, nj, I == J, E[I, J] - target)
                E[I, J] = target
            if Ep + bnd < E[I, J] - 1022:
                lossy[I, J] = max(lossy[I, J], E[I, J])  # every term below the destination's range
                stats[4] += 1
                continue
            dv[2] = -_pow2(Ep - E[I, J])
            iv[4] = ni
            iv[5] = nj
            iv[6] = lda
            if I == J:
                syrk(cp, cp + 3, iv[4:].ctypes.data, iv[1:].ctypes.data, dv[2:].ctypes.data, Ls[offi:].ctypes.data,
                     iv.ctypes.data, dv.ctypes.data, A[off:].ctypes.data, iv[6:].ctypes.data)
            else:
                gemm(cp + 3, cp + 2, iv[4:].ctypes.data, iv[5:].ctypes.data, iv[1:].ctypes.data, dv[2:].ctypes.data,
                     Ls[offi:].ctypes.data, iv.ctypes.data, Ls[offj:].ctypes.data, iv.ctypes.data,
                     dv.ctypes.data, A[off:].ctypes.data, iv[6:].ctypes.data)
            if fetest(under) != 0:
                # products below 2**-1022 in their own units, or results below the destination's
                lossy[I, J] = max(lossy[I, J], E[I, J], Ep)
    chars[0] = ord('L')  # keeps ``chars`` alive past the calls above


@njit(cache=True, nogil=True)
def _ext_finish(F, V, X, fe, stats):
    """The update matrix's tiles renormalized and their suspicious entries resolved;
    the front's statistics.  Returns the exceptions."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    sym, op, Ub, stack, tl, xc = V
    xk, xm, xe, x1 = X
    # ------------------------------------------------ the update matrix
    for J in range(ntk, nt):
        for I in range(J, nt):
            inf22, off, lda = _taddr(I, J, ntk, tb, k, m, b)
            ni = tb[I + 1] - tb[I]
            nj = tb[J + 1] - tb[J]
            if E[I, J] != ZERO:
                s, lost = _renorm(F22, off, b, ni, nj, I == J)
                E[I, J] = ZERO if s == ZERO else E[I, J] + s
                if lost:
                    lossy[I, J] = max(lossy[I, J], E[I, J])
            if lossy[I, J] != NOLOSS:
                xk, xm, xe, x1 = _resolve(j, I, J, k, m, b, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, coff, where, sym,
                                          op, Ub, stack, tl, xc, xk, xm, xe, x1, fe, stats)
                xk, xm, xe, x1 = _absorb(I, J, F22, off, b, tb, nt, E, xcnt, xk, xm, xe, x1)
    for I in range(nt):
        for J in range(I + 1):
            stats[0] += lossy[I, J] != NOLOSS
    stats[2] += x1
    return (xk, xm, xe, x1)


@njit(cache=True, nogil=True)
def _front_ext(F, V, blas, fe, stats):
    """Assemble and factorize front ``F`` (:func:`_ext_context`) in extended range, in
    this thread.  ``Ls`` (m x k) and ``F22`` (b x b) receive the mantissas, ``E``
    (nt x nt) the tile exponents; returns the node's exceptions (keys, mantissas,
    exponents, count) and -1, or the front's position of a non-positive pivot.
    ``stats``: [lossy tiles, suspicious entries recomputed, exceptions, exact terms,
    updates skipped, zero recomputations, non-zero recomputations, resolved tiles]."""
    _ext_assemble(F, V)
    # the count as int64, not the literal 0: the kernels taking X compile once
    X = (np.empty(16, dtype=np.int64), np.empty(16), np.empty(16, dtype=np.int64), np.int64(0))
    ntk = F[8]
    for K in range(ntk):
        X, bad = _ext_diag(K, F, V, X, blas, fe, stats)
        if bad >= 0:
            return X[0], X[1], X[2], X[3], bad
        _ext_trsm(K, 0, 1, F, blas, fe)
        X = _ext_resolve_col(K, F, V, X, fe, stats)
        _ext_colinfo(K, 0, 1, F, X)
        _ext_update(K, 0, 1, F, blas, fe, stats)
    X = _ext_finish(F, V, X, fe, stats)
    return X[0], X[1], X[2], X[3], -1


@njit(cache=True, nogil=True)
def _demote(F, x1):
    """Turn a tiled front whose every value fits plain double (and that has no
    exceptions) into a plain one: mantissas times 2**E, exactly (scaling by a power
    of two only rounds when it underflows, which is tested first).  Returns whether
    it did; a plain front keeps the fast solves and gives its parent a plain child."""
    j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, cx, tof, coff, where = F
    if x1 > 0:
        return False
    for J in range(nt):
        for I in range(J, nt):
            e = E[I, J]
            if e == ZERO or e == 0:
                continue
            if e > 900 or e < -900:
                return False
            inf22, off, lda = _taddr(I, J, ntk, tb, k, m, b)
            A = F22 if inf22 else Ls
            mn = 1.0
            for cc in range(tb[J + 1] - tb[J]):
                for rr in range(cc if I == J else 0, tb[I + 1] - tb[I]):
                    v = abs(A[off + rr + cc * lda])
                    if v != 0.0 and v < mn:
                        mn = v
            if math.frexp(mn)[1] + e < -1020:
                return False
    for J in range(nt):
        for I in range(J, nt):
            e = E[I, J]
            if e == ZERO or e == 0:
                continue
            inf22, off, lda = _taddr(I, J, ntk, tb, k, m, b)
            _scale_tile(F22 if inf22 else Ls, off, lda, tb[I + 1] - tb[I], tb[J + 1] - tb[J], I == J, e)
            E[I, J] = 0
    return True
