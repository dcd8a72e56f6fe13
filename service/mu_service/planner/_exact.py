"""Exact values for the extended-range fronts (:mod:`._extended`): extended
accumulators, exception keys and lookups, the exact assembled entry of a front,
the term-by-term recomputation of suspicious entries and their absorption into
the tiles.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._assemble import _operator_entry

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


@njit(cache=True, nogil=True, inline="always")
def _taddr(I, J, ntk, tb, k, m, b):
    """(in F22?, offset, lda) of tile (I, J) of a front."""
    if J < ntk:
        return False, tb[I] + tb[J] * m, m
    return True, (tb[I] - k) + (tb[J] - k) * b, b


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
        tt = _find_ring(ring, cq, bc, where, np.int64(c))  # i's type: one compilation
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
    x = _xfind(xk, np.int64(0), x1, _xkey(I, K, nt, r - tb[I], c - tb[K]))  # not a literal: one compilation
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
                am, ae = _pair_sum(am, ae, Ls, m, r, I, c, J, Kp, tb[Kp], np.int64(tb[Kp + 1]), E, nt, tb, xcnt, xk,
                                   xm, xe, x1, fe)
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
