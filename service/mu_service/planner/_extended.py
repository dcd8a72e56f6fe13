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
thread's sticky underflow flag: a clear flag means no term of that operation
fell below 2**-1022 (in the destination's units); a set flag, an alignment
that dropped a non-zero value, a skipped update whose every term is below
2**-1022, or an operand tile with *exceptions* (below) marks the destination
tile *lossy*.  Every off-diagonal of an M-matrix factor is a sum of terms of
one sign, so a lost term only makes a result smaller by less than 2**-1022
units: an entry of a lossy tile that is at least 2**-900 of its tile's scale is
exact to 2**-110 relative (with thousands of terms).  Smaller entries of a
lossy tile, exact zeros included, are *suspicious*; each is recomputed exactly,
term by term in extended range (mantissa + exponent), from the assembled front
(operator entries + children's update matrices, read again) and the finished
columns, *before* any later operation uses it (right after the ``dtrsm`` of its
tile column; for the update matrix at the end).  Rows without any non-zero in
a tile column are skipped (so the exact zeros between cells that the box does
not connect cost a few tests each).  A recomputed value that does not fit its
tile's range becomes an *exception* (mantissa, exponent) kept per node beside
the block (the block holds 0 there).  The factor is therefore exact entry by
entry, without a residual check; the planner's certificate still checks every
field.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._assemble import _assemble_operator, _operator_entry
from .operator import NEIGHBOURS

#: exponent of an all-zero tile
ZERO = -(1 << 30)
#: ``lossy[I, J]`` of a tile where nothing was lost (else: the largest tile exponent
#: at which something was)
NOLOSS = -(1 << 62)
#: exponent of zero in the extended accumulators
_ZA = -(1 << 60)
#: column-maximum exponent of an all-zero column
_NOEXP = -(1 << 40)
#: 2**-i for i = 0..1022 (normal numbers only: a subnormal factor would read as
#: zero under denormals-are-zero, silently)
_P2N = np.array([math.ldexp(1.0, -i) for i in range(1023)])
_DR = np.array([d[0] for d in NEIGHBOURS], dtype=np.int64)
_DC = np.array([d[1] for d in NEIGHBOURS], dtype=np.int64)


# ------------------------------------------------------------ small helpers
@njit(cache=True, nogil=True, inline="always")
def _pow2(e):
    """2**e for -1022 <= e <= 1023 (a power of two, exact)."""
    return _P2N[-e] if e <= 0 else math.ldexp(1.0, e)


@njit(cache=True, nogil=True, inline="always")
def _xacc(am, ae, t, te):
    """Extended accumulator ``am * 2**ae += t * 2**te`` (t >= 0; am in [0.5, 2**40))."""
    if t == 0.0:
        return am, ae
    fm, fe = math.frexp(t)
    te += fe
    if am == 0.0:
        return fm, te
    if te > ae:
        d = te - ae
        am = (am * _P2N[d] if d <= 1000 else 0.0) + fm
        ae = te
    else:
        d = ae - te
        if d <= 1000:
            am += fm * _P2N[d]
    if am >= 1099511627776.0:
        am, e2 = math.frexp(am)
        ae += e2
    return am, ae


@njit(cache=True, nogil=True, inline="always")
def _xkey(I, J, nt, il, cl):
    """Exception key: tile (I, J) of an nt-tile front, local row il, column cl.
    Resolution order (tile column, tile row, column, row) is key order."""
    return ((J * nt + I) << 32) | (cl << 16) | il


@njit(cache=True, nogil=True)
def _xfind(keys, lo, hi, key):
    """Index of ``key`` in the sorted ``keys[lo:hi]``, or -1."""
    while lo < hi:
        mid = (lo + hi) >> 1
        v = keys[mid]
        if v < key:
            lo = mid + 1
        elif v > key:
            hi = mid
        else:
            return mid
    return -1


@njit(cache=True, nogil=True)
def _xrange(keys, lo, hi, tkey):
    """Range [a, b) of ``keys[lo:hi]`` (sorted) whose tile part (key >> 32) is tkey."""
    a = lo
    b = hi
    while a < b:
        mid = (a + b) >> 1
        if (keys[mid] >> 32) < tkey:
            a = mid + 1
        else:
            b = mid
    e = a
    b = hi
    while e < b:
        mid = (e + b) >> 1
        if (keys[mid] >> 32) <= tkey:
            e = mid + 1
        else:
            b = mid
    return a, e


@njit(cache=True, nogil=True, inline="always")
def _tile_of(tb, nt, pos):
    """Tile index of front position ``pos`` (binary search in the boundaries)."""
    lo = 0
    hi = nt
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if tb[mid] <= pos:
            lo = mid
        else:
            hi = mid
    return lo


class ExtState:
    """Documentation only: the tuple layouts the kernels pass around.

    ``tl = (tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext)``: every node's
    tile boundaries and pivot tile count, the flat tile-exponent arrays of the
    factor blocks (nt x ntk per node, column-major) and of the update matrices
    (nr x nr, nr = nt - ntk), and whether the node is extended.
    ``xc = (xbuf, xs, xn, xu, KB, MB, EB)``: node j's exceptions are entries
    ``xs[j] .. xs[j] + xn[j]`` of buffer ``xbuf[j]`` (keys ``KB[xbuf[j]]``, see
    :func:`_xkey`, sorted; mantissas in [0.5, 1) of the magnitudes ``MB``;
    exponents ``EB``): first the ``xu[j]`` of the factor block, then those of
    the update matrix.
    """


# ------------------------------------------------------------ exact values
@njit(cache=True, nogil=True)
def _child_val(ch, t, tt, U, bc, ring_ptr, node_ptr, tl, xc):
    """Magnitude (mantissa, exponent) of entry (t, tt), t >= tt, of child ch's update matrix."""
    v = U[t + tt * bc]
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    if not isext[ch]:
        if v == 0.0:
            return 0.0, _ZA
        return abs(v), 0
    kc = node_ptr[ch + 1] - node_ptr[ch]
    nt = tile_ptr[ch + 1] - tile_ptr[ch]
    o = tile_ptr[ch] + ch
    ntk = ntks[ch]
    nr = nt - ntk
    I = _tile_of(tbs[o:o + nt + 1], nt, kc + t)
    J = _tile_of(tbs[o:o + nt + 1], nt, kc + tt)
    E = EU[EU_off[ch] + (I - ntk) + nr * (J - ntk)]
    if v != 0.0:
        return abs(v), E
    xbuf, xs, xn, xu, KB, MB, EB = xc
    lo = xs[ch] + xu[ch]
    hi = xs[ch] + xn[ch]
    if hi == lo:
        return 0.0, _ZA
    B = xbuf[ch]
    x = _xfind(KB[B], lo, hi, _xkey(I, J, nt, kc + t - tbs[o + I], kc + tt - tbs[o + J]))
    if x < 0:
        return 0.0, _ZA
    return MB[B][x], EB[B][x]


@njit(cache=True, nogil=True)
def _find_ring(ring, cq, bc, where, pos):
    """Index t of the child ring cell at parent front position ``pos``, or -1."""
    lo = 0
    hi = bc
    while lo < hi:
        mid = (lo + hi) >> 1
        v = where[ring[cq + mid]]
        if v < pos:
            lo = mid + 1
        elif v > pos:
            hi = mid
        else:
            return mid
    return -1


@njit(cache=True, nogil=True)
def _assembled(j, i, c, k, sym, op, where, Ub, stack, coff, tl, xc):
    """Magnitude (mantissa, exponent) of the assembled front entry (i, c), i > c, of node j:
    the operator's entry plus every child's update-matrix entry, exactly."""
    node_ptr, cells, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    moves, level, dlut, ws, wd = op
    h, w = moves.shape
    am = 0.0
    ae = _ZA
    p0 = node_ptr[j]
    q0 = ring_ptr[j]
    if c < k:
        qi = cells[p0 + i] if i < k else ring[q0 + i - k]
        am, ae = _xacc(am, ae, _operator_entry(qi, cells[p0 + c], moves, level, dlut, ws, wd), 0)
    for ci in range(child_ptr[j], child_ptr[j + 1]):
        ch = child[ci]
        if not has_u[ch]:
            continue
        cq = ring_ptr[ch]
        bc = ring_ptr[ch + 1] - cq
        t = _find_ring(ring, cq, bc, where, i)
        if t < 0:
            continue
        tt = _find_ring(ring, cq, bc, where, c)
        if tt < 0:
            continue
        o = coff[ci - child_ptr[j]]
        U = Ub[ch] if o < 0 else stack[o:o + bc * bc]
        vm, ve = _child_val(ch, t, tt, U, bc, ring_ptr, node_ptr, tl, xc)
        am, ae = _xacc(am, ae, vm, ve)
    return am, ae


@njit(cache=True, nogil=True, inline="always")
def _lval(Ls, m, r, c, I, K, E, nt, tb, xk, xm, xe, x1):
    """Magnitude (mantissa, exponent) of factor-block entry (r, c) in tile (I, K) of
    the front being factorized (exceptions: the node's list xk[:x1])."""
    v = Ls[r + c * m]
    if v != 0.0:
        return abs(v), E[I, K]
    if x1 == 0:
        return 0.0, _ZA
    x = _xfind(xk, 0, x1, _xkey(I, K, nt, r - tb[I], c - tb[K]))
    if x < 0:
        return 0.0, _ZA
    return xm[x], xe[x]


@njit(cache=True, nogil=True)
def _pair_sum(am, ae, Ls, m, r1, I1, r2, I2, K, c_lo, c_hi, E, nt, tb, xcnt, xk, xm, xe, x1, fe):
    """``acc += sum_{c_lo <= c < c_hi} |L[r1, c]| |L[r2, c]|`` (tile column K), exactly."""
    feclear, fetest, under, sink = fe
    if xcnt[I1, K] == 0 and xcnt[I2, K] == 0:
        feclear(under)
        s = 0.0
        for c in range(c_lo, c_hi):
            s += Ls[r1 + c * m] * Ls[r2 + c * m]
        sink[0] = s  # a store to an argument: the loop cannot move past the flag test
        if fetest(under) == 0:
            return _xacc(am, ae, abs(s), E[I1, K] + E[I2, K])
    for c in range(c_lo, c_hi):
        a, ea = _lval(Ls, m, r1, c, I1, K, E, nt, tb, xk, xm, xe, x1)
        if a == 0.0:
            continue
        bm, eb = _lval(Ls, m, r2, c, I2, K, E, nt, tb, xk, xm, xe, x1)
        if bm == 0.0:
            continue
        fa, e1 = math.frexp(a)
        fb, e2 = math.frexp(bm)
        am, ae = _xacc(am, ae, fa * fb, ea + eb + e1 + e2)
    return am, ae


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


@njit(cache=True, nogil=True, inline="always")
def _taddr(I, J, ntk, tb, k, m, b):
    """(in F22?, offset, lda) of tile (I, J) of a front."""
    if J < ntk:
        return False, tb[I] + tb[J] * m, m
    return True, (tb[I] - k) + (tb[J] - k) * b, b


@njit(cache=True, nogil=True)
def _push(xk, xm, xe, x1, key, vm, ve):
    """Append an exception (growing the buffers); returns the buffers and count."""
    if x1 == len(xk):
        nk = np.empty(2 * len(xk) + 16, dtype=np.int64)
        nm = np.empty(2 * len(xk) + 16)
        ne = np.empty(2 * len(xk) + 16, dtype=np.int64)
        nk[:x1] = xk[:x1]
        nm[:x1] = xm[:x1]
        ne[:x1] = xe[:x1]
        xk, xm, xe = nk, nm, ne
    xk[x1] = key
    xm[x1] = vm
    xe[x1] = ve
    return xk, xm, xe, x1 + 1


@njit(cache=True, nogil=True)
def _front_ext(j, k, b, m, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, coff, where, sym, op, Ub, stack,
               tl, xc, blas, fe, stats):
    """Assemble and factorize front j in extended range (see the module docstring).

    ``Ls`` (m x k) and ``F22`` (b x b) receive the mantissas; ``E`` (nt x nt) the
    tile exponents; returns the node's exceptions (keys, mantissas, exponents,
    count) and -1, or the front's position of a non-positive pivot.
    ``stats``: [lossy tiles, suspicious entries recomputed, exceptions, exact terms,
    updates skipped below range].
    """
    node_ptr, cells, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    moves, level, dlut, ws, wd = op
    potrf, trsm, syrk, gemm = blas
    feclear, fetest, under, sink = fe
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    h, w = moves.shape
    p0 = node_ptr[j]
    q0 = ring_ptr[j]
    xk = np.empty(16, dtype=np.int64)
    xm = np.empty(16)
    xe = np.empty(16, dtype=np.int64)
    x1 = 0
    tof = np.empty(m, dtype=np.int64)
    for I in range(nt):
        for p in range(tb[I], tb[I + 1]):
            tof[p] = I
    for I in range(nt):
        for J in range(nt):
            E[I, J] = ZERO
            lossy[I, J] = NOLOSS
            xcnt[I, J] = 0
    # ---------------------------------------------------------- assembly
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
    # children: every parent tile pair gets the largest exponent of the entries landing
    # in it (tile maxima in double per child tile pair, one frexp per tile pair)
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
                    for t in range(max(s0, tt), s1):
                        v = abs(U[t + tt * bc])
                        if v != 0.0:
                            I = tof[where[ring[cq + t]]]
                            if v > mxv[I, J]:
                                mxv[I, J] = v
                for J in range(jlo, jhi + 1):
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
            if ee > E[tof[ii], tof[jj]]:
                E[tof[ii], tof[jj]] = ee
    # then the mantissas, aligned to their tile's exponent
    Ls[:] = 0.0
    for jj in range(b):
        F22[jj * b + jj:(jj + 1) * b] = 0.0
    _assemble_operator(Ls, E, tof, k, m, p0, cells, cpos, where, moves, level, dlut, ws, wd)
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
    for J in range(nt):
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
    # ---------------------------------------------------- tiled Cholesky
    chars = np.array([ord('L'), ord('R'), ord('T'), ord('N')], dtype=np.uint8)
    iv = np.zeros(8, dtype=np.int32)
    dv = np.array([1.0, -1.0, 0.0])
    mxk = 1
    for K in range(ntk):
        mxk = max(mxk, tb[K + 1] - tb[K])
    cx = np.empty((nt, mxk), dtype=np.int64)
    for K in range(ntk):
        c0 = tb[K]
        nk = tb[K + 1] - c0
        # the diagonal tile in units of 1 (its pivots are O(1))
        feclear(under)
        if E[K, K] != 0 and E[K, K] != ZERO:
            _scale_tile(Ls, c0 + c0 * m, m, nk, nk, True, E[K, K])
        E[K, K] = 0
        iv[0] = m
        iv[1] = nk
        iv[3] = 0
        cp = chars.ctypes.data
        potrf(cp, iv[1:].ctypes.data, Ls[c0 + c0 * m:].ctypes.data, iv.ctypes.data, iv[3:].ctypes.data)
        if iv[3] != 0:
            return xk, xm, xe, x1, c0 + iv[3] - 1
        if fetest(under) != 0:
            lossy[K, K] = max(lossy[K, K], 0)
        if lossy[K, K] != NOLOSS:
            xk, xm, xe, x1 = _resolve(j, K, K, k, m, b, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, coff, where, sym, op,
                                      Ub, stack, tl, xc, xk, xm, xe, x1, fe, stats)
            xk, xm, xe, x1 = _absorb(K, K, Ls, c0 + c0 * m, m, tb, nt, E, xcnt, xk, xm, xe, x1)
        for I in range(K + 1, nt):
            if E[I, K] == ZERO and lossy[I, K] == NOLOSS:
                continue
            inf22, off, lda = _taddr(I, K, ntk, tb, k, m, b)
            ni = tb[I + 1] - tb[I]
            feclear(under)
            Eb = E[I, K]
            if E[I, K] != ZERO:
                iv[2] = ni
                trsm(cp + 1, cp, cp + 2, cp + 3, iv[2:].ctypes.data, iv[1:].ctypes.data, dv.ctypes.data,
                     Ls[c0 + c0 * m:].ctypes.data, iv.ctypes.data, Ls[off:].ctypes.data, iv.ctypes.data)
                s, lost = _renorm(Ls, off, m, ni, nk, False)
                E[I, K] = ZERO if s == ZERO else E[I, K] + s
            if fetest(under) != 0 or xcnt[K, K] > 0:
                lossy[I, K] = max(lossy[I, K], Eb, E[I, K])
            if lossy[I, K] != NOLOSS:
                xk, xm, xe, x1 = _resolve(j, I, K, k, m, b, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, coff, where, sym,
                                          op, Ub, stack, tl, xc, xk, xm, xe, x1, fe, stats)
                xk, xm, xe, x1 = _absorb(I, K, Ls, off, m, tb, nt, E, xcnt, xk, xm, xe, x1)
        # rows with a non-zero (or an exception) in this tile column, and the
        # exponent of each column's largest entry per tile (product bounds below)
        for I in range(K, nt):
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
        # trailing updates (I, J) -= (I, K) (J, K)^T, in units where the product fits:
        # every term is at most 2**(E_IK + E_JK + max_c (cx_I[c] + cx_J[c])), and
        # within a factor nk of it (all terms have one sign)
        lgk = 1
        while (1 << lgk) < nk:
            lgk += 1
        for J in range(K + 1, nt):
            if E[J, K] == ZERO and xcnt[J, K] == 0:
                continue
            nj = tb[J + 1] - tb[J]
            _, offj, _ = _taddr(J, K, ntk, tb, k, m, b)
            for I in range(J, nt):
                if E[I, K] == ZERO and xcnt[I, K] == 0:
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
    return xk, xm, xe, x1, -1


@njit(cache=True, nogil=True)
def _resolve(j, I, J, k, m, b, Ls, F22, tb, nt, ntk, E, lossy, xcnt, rownz, coff, where, sym, op, Ub, stack, tl,
             xc, xk, xm, xe, x1, fe, stats):
    """Recompute the suspicious entries of the lossy tile (I, J) exactly, column by column.

    Factor-block tiles (J < ntk) are resolved right after their ``dtrsm`` (the
    entries of earlier tile columns are final and exact); update-matrix tiles
    at the end.  Every non-zero exact value is appended as an exception (the
    block holds 0 there), so that later entries of the same tile read it;
    :func:`_absorb` then moves those that fit the tile's range into the block.
    """
    inf22, off, lda = _taddr(I, J, ntk, tb, k, m, b)
    A = F22 if inf22 else Ls
    # suspicious: below 2**-900 of the largest units in which something was lost
    d = lossy[I, J] - 900 - E[I, J] if E[I, J] != ZERO else 0
    thr = np.inf if d >= 0 else _pow2(max(d, -1022))
    if d > -1022:
        stats[7] += 1
    for c in range(tb[J], tb[J + 1]):
        for r in range(max(tb[I], c + 1 if I == J else 0), tb[I + 1]):
            pos = off + (r - tb[I]) + (c - tb[J]) * lda
            if abs(A[pos]) >= thr:
                continue
            stats[1] += 1
            am, ae = _assembled(j, r, c, k, sym, op, where, Ub, stack, coff, tl, xc)
            # the Schur terms of all finished columns (all pivots for the update matrix)
            clim = c if J < ntk else k
            Klim = J if J < ntk else ntk
            for Kp in range(Klim):
                if rownz[r, Kp] == 0 or rownz[c, Kp] == 0:
                    continue
                stats[3] += tb[Kp + 1] - tb[Kp]
                am, ae = _pair_sum(am, ae, Ls, m, r, I, c, J, Kp, tb[Kp], tb[Kp + 1], E, nt, tb, xcnt, xk, xm, xe,
                                   x1, fe)
            if J < ntk and clim > tb[J]:
                stats[3] += clim - tb[J]
                am, ae = _pair_sum(am, ae, Ls, m, r, I, c, J, J, tb[J], clim, E, nt, tb, xcnt, xk, xm, xe, x1, fe)
            if am == 0.0:
                A[pos] = 0.0
                stats[5] += 1
                continue
            stats[6] += 1
            if J < ntk:  # divide by the pivot (diagonal tile, units of 1)
                am = am / Ls[c + c * m]
            fm, fe2 = math.frexp(am)
            A[pos] = 0.0
            xk, xm, xe, x1 = _push(xk, xm, xe, x1, _xkey(I, J, nt, r - tb[I], c - tb[J]), fm, ae + fe2)
            xcnt[I, J] += 1
    return xk, xm, xe, x1


@njit(cache=True, nogil=True)
def _absorb(I, J, A, off, lda, tb, nt, E, xcnt, xk, xm, xe, x1):
    """Move the exceptions of tile (I, J) (the last ``xcnt[I, J]`` of the list) that
    fit its range into the block.  An all-zero tile takes the largest one's
    exponent; a tile whose recomputed values lie far above its units is rescaled
    first (entries that would underflow become exceptions).  Returns the buffers
    and the new count."""
    n = xcnt[I, J]
    x0 = x1 - n
    if n == 0:
        return xk, xm, xe, x1
    ni = tb[I + 1] - tb[I]
    nj = tb[J + 1] - tb[J]
    emax = xe[x0]
    for x in range(x0, x1):
        if xe[x] > emax:
            emax = xe[x]
    Et = E[I, J]
    resort = False
    if Et == ZERO:
        Et = emax
    elif emax > Et + 40:
        sh = emax - Et
        for cc in range(nj):
            for rr in range(cc if I == J else 0, ni):
                p = off + rr + cc * lda
                v = A[p]
                if v == 0.0:
                    continue
                nv = v * _pow2(-sh) if sh <= 1022 else 0.0
                A[p] = nv
                if nv == 0.0:
                    fm, fe2 = math.frexp(-v)
                    xk, xm, xe, x1 = _push(xk, xm, xe, x1, _xkey(I, J, nt, rr, cc), fm, Et + fe2)
                    resort = True
        Et = emax
    E[I, J] = Et
    if resort:
        o = np.argsort(xk[x0:x1])
        k2 = xk[x0:x1][o].copy()
        m2 = xm[x0:x1][o].copy()
        e2 = xe[x0:x1][o].copy()
        xk[x0:x1] = k2
        xm[x0:x1] = m2
        xe[x0:x1] = e2
    y = x0
    for x in range(x0, x1):
        d = xe[x] - Et
        key = xk[x]
        if d >= -1021:
            rr = key & 0xFFFF
            cc = (key >> 16) & 0xFFFF
            A[off + rr + cc * lda] = -(xm[x] * _pow2(d))
        else:
            xk[y] = key
            xm[y] = xm[x]
            xe[y] = xe[x]
            y += 1
    xcnt[I, J] = y - x0
    return xk, xm, xe, y
