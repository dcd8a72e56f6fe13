"""Solves of the supernodal factor in extended range: position-indexed
mantissa/exponent vectors, fronts in scaled double with an exact redo.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.typed import List

from . import _kernels as K

_LN2 = math.log(2.0)
#: a front solved in scaled double is accepted when every output is at least
#: this fraction of the front's scale (see the module docstring of .supernodal)
_SAFE = 2.0 ** -900

#: zero's exponent in the (mantissa, exponent) vectors of the solves
_ZE = K.ZERO_YE
#: 2**-i for i = 0..1100 (0.0 past the subnormal range)
_P2N = np.array([math.ldexp(1.0, -i) for i in range(1101)])
_HI = 2.0 ** 64
_LO = 2.0 ** -64
#: exponent of an all-zero tile (see ._extended.ZERO)
_ZT = -(1 << 30)


@njit(cache=True, nogil=True)
def _put(Xm, Xe, q, v, E):
    """Store ``v * 2**E`` (v >= 0) at q, the mantissa kept within [2^-64, 2^64]."""
    if v == 0.0:
        Xm[q] = 0.0
        Xe[q] = _ZE
    elif v > _HI or v < _LO:
        mm, e2 = math.frexp(v)
        Xm[q] = mm
        Xe[q] = E + e2
    else:
        Xm[q] = v
        Xe[q] = E


@njit(cache=True, nogil=True, inline="always")
def _add_aligned(m, E, t, e):
    """``m * 2**E + t * 2**e`` (m, t >= 0) as (mantissa, exponent), at the larger
    exponent; a zero ``m`` carries exponent ``_ZE``."""
    if e > E:
        d = e - E
        return (m * _P2N[d] if d <= 1100 else 0.0) + t, e
    d = E - e
    return (m + t * _P2N[d] if d <= 1100 else m), E


@njit(cache=True, nogil=True)
def _acc(Xm, Xe, q, t, e):
    """``x[q] += t * 2**e`` (t > 0) with exponent alignment."""
    m, E = _add_aligned(Xm[q], Xe[q], t, e)
    _put(Xm, Xe, q, m, E)


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _dot(a, o, y, n):
    """``sum_r a[o + r] * y[r]`` for r < n, reassociated so that it vectorizes.

    Any order is exact to a few ulps: every term has the same sign (L's
    off-diagonals are <= 0 and y >= 0), so nothing cancels.
    """
    s = 0.0
    for r in range(n):
        s += a[o + r] * y[r]
    return s


@njit(cache=True, nogil=True, fastmath={"contract"})
def _axpy(a, o, v, y, n):
    """``y[r] -= a[o + r] * v`` for r < n."""
    for r in range(n):
        y[r] -= a[o + r] * v


@njit(cache=True, nogil=True)
def _forward_node_exact(j, c0, node_ptr, ring_ptr, rpos, Lb, Xm, Xe):
    """Node j of ``L w = e_g`` term by term, every entry with its own exponent."""
    p0 = node_ptr[j]
    k = node_ptr[j + 1] - p0
    q0 = ring_ptr[j]
    m = k + ring_ptr[j + 1] - q0
    Lx = Lb[j]
    for c in range(c0, k):
        q = p0 + c
        if Xm[q] == 0.0:
            continue
        base = c * m
        _put(Xm, Xe, q, Xm[q] / Lx[base + c], Xe[q])
        mq = Xm[q]
        eq = Xe[q]
        for r in range(c + 1, m):
            lv = Lx[base + r]
            if lv != 0.0:
                _acc(Xm, Xe, p0 + r if r < k else rpos[q0 + r - k], -lv * mq, eq)


@njit(cache=True, nogil=True, inline="always")
def _node_tiles(j, tl):
    """(nt, ntk, tile boundaries, offset of the node's factor-block exponents) of node j."""
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    nt = tile_ptr[j + 1] - tile_ptr[j]
    o = tile_ptr[j] + j
    return nt, ntks[j], tbs[o:o + nt + 1], EL_off[j]


@njit(cache=True, nogil=True)
def _forward_node_ext(j, c0, node_ptr, ring_ptr, rpos, Lb, Xm, Xe, tl, xc):
    """Node j (extended: tile exponents, exceptions) of ``L w = e_g`` term by term."""
    p0 = node_ptr[j]
    k = node_ptr[j + 1] - p0
    q0 = ring_ptr[j]
    m = k + ring_ptr[j + 1] - q0
    Lx = Lb[j]
    nt, ntk, tb, eo = _node_tiles(j, tl)
    EL = tl[3]
    xbuf, xs, xn, xu, KB, MB, EB = xc
    B = xbuf[j]
    x0 = xs[j]
    x1 = x0 + xu[j]
    K = 0
    for c in range(c0, k):
        while tb[K + 1] <= c:
            K += 1
        q = p0 + c
        if Xm[q] == 0.0:
            continue
        base = c * m
        _put(Xm, Xe, q, Xm[q] / Lx[base + c], Xe[q])  # the diagonal tile is in units of 1
        mq = Xm[q]
        eq = Xe[q]
        for I in range(K, nt):
            E = EL[eo + I + nt * K]
            if E == _ZT:
                continue
            for r in range(max(tb[I], c + 1), tb[I + 1]):
                lv = Lx[base + r]
                if lv != 0.0:
                    fm, fe = math.frexp(-lv)
                    _acc(Xm, Xe, p0 + r if r < k else rpos[q0 + r - k], fm * mq, eq + E + fe)
        if x1 > x0:
            cl = c - tb[K]
            for x in range(x0, x1):
                key = KB[B][x]
                tk = key >> 32
                if tk // nt == K and ((key >> 16) & 0xFFFF) == cl:
                    r = tb[tk - K * nt] + (key & 0xFFFF)
                    _acc(Xm, Xe, p0 + r if r < k else rpos[q0 + r - k], MB[B][x] * mq, eq + EB[B][x])


@njit(cache=True, nogil=True)
def _backward_node_ext(j, node_ptr, ring_ptr, Lb, mP, eP, mR, eR, tl, xc):
    """Node j (extended) of ``L^T x = z`` term by term: z in (mP, eP) on entry, x on exit;
    the ring's x in (mR, eR)."""
    p0 = node_ptr[j]
    k = node_ptr[j + 1] - p0
    m = k + ring_ptr[j + 1] - ring_ptr[j]
    Lx = Lb[j]
    nt, ntk, tb, eo = _node_tiles(j, tl)
    EL = tl[3]
    xbuf, xs, xn, xu, KB, MB, EB = xc
    B = xbuf[j]
    x0 = xs[j]
    x1 = x0 + xu[j]
    K = ntk - 1
    for c in range(k - 1, -1, -1):
        while tb[K] > c:
            K -= 1
        base = c * m
        s = mP[c]
        Ec = eP[c] if s != 0.0 else _ZE
        for I in range(K, nt):
            E = EL[eo + I + nt * K]
            if E == _ZT:
                continue
            for r in range(max(tb[I], c + 1), tb[I + 1]):
                lv = Lx[base + r]
                if lv == 0.0:
                    continue
                if r < k:
                    mr = mP[r]
                    er = eP[r]
                else:
                    mr = mR[r - k]
                    er = eR[r - k]
                if mr == 0.0:
                    continue
                fm, fe = math.frexp(-lv)
                s, Ec = _add_aligned(s, Ec, fm * mr, er + E + fe)
                if s > 1e200:
                    s, e2 = math.frexp(s)
                    Ec += e2
        if x1 > x0:
            cl = c - tb[K]
            for x in range(x0, x1):
                key = KB[B][x]
                tk = key >> 32
                if tk // nt == K and ((key >> 16) & 0xFFFF) == cl:
                    r = tb[tk - K * nt] + (key & 0xFFFF)
                    if r < k:
                        mr = mP[r]
                        er = eP[r]
                    else:
                        mr = mR[r - k]
                        er = eR[r - k]
                    if mr != 0.0:
                        s, Ec = _add_aligned(s, Ec, MB[B][x] * mr, er + EB[B][x])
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
def _forward_pos(gp, j0, node_ptr, ring_ptr, rpos, parent, Lb, Xm, Xe, path, yP, yR, tl, xc):
    """``L w = e_gp`` along gp's node and its ancestors (w zero on entry).

    Vectors are position-indexed mantissa ``Xm`` and binary exponent ``Xe``.
    Each front runs in double scaled by its largest input exponent and is
    accepted when every output is at least ``_SAFE`` of that scale, or is an
    exact zero (all its terms have a zero factor); otherwise it is redone term
    by term.  Writes the path's nodes to ``path``; returns (count, fronts redone).
    """
    Xm[gp] = 1.0
    Xe[gp] = 0
    j = j0
    npath = 0
    redone = 0
    c0 = gp - node_ptr[j0]
    while j != -1:
        path[npath] = j
        npath += 1
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        Lx = Lb[j]
        E = _ZE
        for t in range(c0, k):
            if Xm[p0 + t] != 0.0 and Xe[p0 + t] > E:
                E = Xe[p0 + t]
        if E != _ZE and tl[7][j]:
            redone += 1
            _forward_node_ext(j, c0, node_ptr, ring_ptr, rpos, Lb, Xm, Xe, tl, xc)
        elif E != _ZE:
            for t in range(c0, k):
                d = E - Xe[p0 + t]
                yP[t] = Xm[p0 + t] * _P2N[d] if d <= 1100 else 0.0
            for t in range(b):
                yR[t] = 0.0
            ok = True
            for c in range(c0, k):
                base = c * m
                v = yP[c] / Lx[base + c]
                yP[c] = v
                if not v >= _SAFE:
                    if v != 0.0 or Xm[p0 + c] != 0.0:
                        ok = False
                        break
                    for r in range(c0, c):  # an exact zero only if every term has a zero factor
                        if Lx[r * m + c] != 0.0 and yP[r] != 0.0:
                            ok = False
                    if not ok:
                        break
                    continue
                _axpy(Lx, base + c + 1, v, yP[c + 1:], k - c - 1)
                _axpy(Lx, base + k, v, yR, b)
            if ok:
                for r in range(b):
                    v = yR[r]
                    if not v >= _SAFE:
                        if v != 0.0:
                            ok = False
                            break
                        for c in range(c0, k):
                            if Lx[c * m + k + r] != 0.0 and yP[c] != 0.0:
                                ok = False
                        if not ok:
                            break
            if ok:
                for t in range(c0, k):
                    _put(Xm, Xe, p0 + t, yP[t], E)
                for r in range(b):
                    if yR[r] > 0.0:
                        _acc(Xm, Xe, rpos[q0 + r], yR[r], E)
            else:
                redone += 1
                _forward_node_exact(j, c0, node_ptr, ring_ptr, rpos, Lb, Xm, Xe)
        c0 = 0
        j = parent[j]
    return npath, redone


@njit(cache=True, nogil=True)
def _backward_pos(node_ptr, ring_ptr, rpos, Lb, Xm, Xe, yP, yR, mR, eR, mP, eP, tl, xc, lo, hi):
    """In-place ``L^T x = z`` (x, z >= 0, position-indexed mantissa/exponent) on the
    fronts ``lo <= j < hi``, last first: whole subtrees (a postorder range) whose
    ancestors are done; two such disjoint ranges may run at once (they write
    their own pivots and read only their ancestors').

    Each front runs in double scaled by its largest input exponent; it is
    accepted when every output is at least ``_SAFE`` of that scale (anything
    lost to underflow is then below 2^-140 relative) or an exact zero (every
    term has a zero factor), and redone term by term with per-entry exponents
    otherwise.  Returns the number of fronts redone.
    """
    redone = 0
    for j in range(hi - 1, lo - 1, -1):
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        if k == 0:
            continue
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        Lx = Lb[j]
        E = _ZE
        for t in range(b):
            q = rpos[q0 + t]
            mm = Xm[q]
            mR[t] = mm
            eR[t] = Xe[q]
            if mm != 0.0 and eR[t] > E:
                E = eR[t]
        for t in range(k):
            mm = Xm[p0 + t]
            mP[t] = mm
            eP[t] = Xe[p0 + t]
            if mm != 0.0 and eP[t] > E:
                E = eP[t]
        if E == _ZE:
            continue  # all inputs zero: the outputs are exactly zero
        if tl[7][j]:
            redone += 1
            _backward_node_ext(j, node_ptr, ring_ptr, Lb, mP, eP, mR, eR, tl, xc)
            for t in range(k):
                Xm[p0 + t] = mP[t]
                Xe[p0 + t] = eP[t]
            continue
        for t in range(b):
            d = E - eR[t]
            yR[t] = mR[t] * _P2N[d] if d <= 1100 else 0.0
        for t in range(k):
            d = E - eP[t]
            yP[t] = mP[t] * _P2N[d] if d <= 1100 else 0.0
        ok = True
        for c in range(k - 1, -1, -1):
            base = c * m
            # two vectorized dot products (pivot rows, then ring rows)
            s = _dot(Lx, base + c + 1, yP[c + 1:], k - c - 1) + _dot(Lx, base + k, yR, b)
            v = (yP[c] - s) / Lx[base + c]
            yP[c] = v
            if not v >= _SAFE:
                if v != 0.0 or mP[c] != 0.0:
                    ok = False
                    break
                for r in range(c + 1, m):  # an exact zero only if every term has a zero factor
                    if Lx[base + r] != 0.0 and (yP[r] if r < k else mR[r - k]) != 0.0:
                        ok = False
                        break
                if not ok:
                    break
        if ok:
            for t in range(k):
                _put(Xm, Xe, p0 + t, yP[t], E)
            continue
        # exact redo with per-entry exponents (mP/eP hold z)
        redone += 1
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
        for t in range(k):
            Xm[p0 + t] = mP[t]
            Xe[p0 + t] = eP[t]
    return redone


@njit(cache=True, nogil=True)
def _solve_split(parent, child_ptr, child, L_off):
    """Where the back substitution splits between two threads: below the first node
    (from the root down) with two or more children, its children's subtrees in two
    postorder ranges of about equal factor size.  Returns (top, mid): the fronts
    ``[top, nn)`` first, then ``[0, mid)`` and ``[mid, top)`` at once; (nn, 0) when
    the tree does not branch."""
    nn = len(parent)
    first = np.arange(nn)
    for j in range(nn):
        pj = parent[j]
        if pj >= 0 and first[j] < first[pj]:
            first[pj] = first[j]
    j = nn - 1
    while child_ptr[j + 1] - child_ptr[j] == 1:
        j = child[child_ptr[j]]
    if child_ptr[j + 1] - child_ptr[j] == 0 or first[j] != 0:
        return nn, 0
    best = L_off[j]
    mid = 0
    for ci in range(child_ptr[j], child_ptr[j + 1] - 1):  # split after child ci
        e = child[ci] + 1
        worst = max(L_off[e] - L_off[0], L_off[j] - L_off[e])
        if worst < best:
            best = worst
            mid = e
    return j, mid


@njit(cache=True, nogil=True)
def _path_cells(path, npath, node_ptr, Xm, Xe, cells, logv):
    """Positions and log w of the pivots of the path nodes; returns the count."""
    n = 0
    for i in range(npath):
        j = path[i]
        for p in range(node_ptr[j], node_ptr[j + 1]):
            cells[n] = p
            m = Xm[p]
            logv[n] = math.log(m) + Xe[p] * _LN2 if m > 0.0 else -np.inf
            n += 1
    return n


@njit(cache=True, nogil=True)
def _log_to_pos(logv, Xm, Xe):
    """log values -> mantissa in [0.5, 1) and binary exponent."""
    for i in range(len(logv)):
        v = logv[i]
        if v == -np.inf:
            Xm[i] = 0.0
            Xe[i] = _ZE
        else:
            e = math.floor(v / _LN2) + 1.0
            mm, e2 = math.frexp(math.exp(v - e * _LN2))
            Xm[i] = mm
            Xe[i] = int(e) + e2


@njit(cache=True, nogil=True, inline="always")
def _logmu_of(m, xe, eg, lmg):
    """log μ of an unknown with mantissa m and exponent xe, the goal's being
    ``exp(lmg) * 2**eg`` (the one expression of every solve and of ._lazy)."""
    if m == 0.0:
        return -np.inf
    return math.log(m) - lmg + (xe - eg) * _LN2


@njit(cache=True, nogil=True, inline="always")
def _u_of(m, xe, mg, eg):
    """u (μ normalised to the goal's) of an unknown with mantissa m and exponent xe,
    the goal's being ``mg * 2**eg``; 0 below double range (the one expression of the
    single and the batched outputs)."""
    if m == 0.0:
        return 0.0
    e = xe - eg
    if e >= 0:
        return math.ldexp(m / mg, e)
    if e > -1100:
        return (m / mg) * _P2N[-e]
    return 0.0


@njit(cache=True, nogil=True)
def _output_pos(Xm, Xe, mg, eg, pos, logmu_flat, posu, u_flat):
    lmg = math.log(mg)
    for k in range(len(Xm)):
        m = Xm[k]
        logmu_flat[pos[k]] = _logmu_of(m, Xe[k], eg, lmg)
        u_flat[posu[k]] = _u_of(m, Xe[k], mg, eg)


@njit(cache=True, nogil=True)
def _grid_positions(free, pos):
    """Where the solves write and the certificate reads, in one pass: each unknown's
    flat index in the one-cell padded grid (``pos``: its flat grid index), and the
    free cells row by row (their columns and the rows' pointers into them)."""
    h, w = free.shape
    pos_pad = np.empty(len(pos), dtype=np.int64)
    for k in range(len(pos)):
        pos_pad[k] = pos[k] + (pos[k] // w) * 2 + w + 3
    rows = np.zeros(h + 1, dtype=np.int64)
    for r in range(h):
        t = 0
        for c in range(w):
            if free[r, c]:
                t += 1
        rows[r + 1] = rows[r] + t
    cols = np.empty(rows[h], dtype=np.int32)
    t = 0
    for r in range(h):
        for c in range(w):
            if free[r, c]:
                cols[t] = c
                t += 1
    return pos_pad, rows, cols


@njit(cache=True, nogil=True)
def _solve_plain(node_ptr, ring_ptr, rpos, Lb, x, yR):
    """Plain double ``L L^T x = b`` in place (position-indexed), for comparison:
    the same front loops as the exact solves, without exponents or checks."""
    nn = len(node_ptr) - 1
    for j in range(nn):
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        Lx = Lb[j]
        yP = x[p0:p0 + k]
        for t in range(b):
            yR[t] = 0.0
        for c in range(k):
            base = c * m
            v = yP[c] / Lx[base + c]
            yP[c] = v
            _axpy(Lx, base + c + 1, v, yP[c + 1:], k - c - 1)
            _axpy(Lx, base + k, v, yR, b)
        for t in range(b):
            x[rpos[q0 + t]] += yR[t]
    for j in range(nn - 1, -1, -1):
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        Lx = Lb[j]
        yP = x[p0:p0 + k]
        for t in range(b):
            yR[t] = x[rpos[q0 + t]]
        for c in range(k - 1, -1, -1):
            base = c * m
            s = _dot(Lx, base + c + 1, yP[c + 1:], k - c - 1) + _dot(Lx, base + k, yR, b)
            yP[c] = (yP[c] - s) / Lx[base + c]




@njit(cache=True, nogil=True)
def _plain_blocks(Lb, node_ptr, ring_ptr, tl):
    """Lb with every extended node's block as plain doubles (mantissa * 2**E, whatever
    underflows to 0; exceptions dropped): for the comparison solve only."""
    out = List()
    for j in range(len(Lb)):
        if not tl[7][j]:
            out.append(Lb[j])
            continue
        k = node_ptr[j + 1] - node_ptr[j]
        m = k + ring_ptr[j + 1] - ring_ptr[j]
        nt, ntk, tb, eo = _node_tiles(j, tl)
        a = Lb[j].copy()
        for K in range(ntk):
            for I in range(nt):
                E = tl[3][eo + I + nt * K]
                for c in range(tb[K], tb[K + 1]):
                    for r in range(tb[I], tb[I + 1]):
                        a[r + c * m] = 0.0 if E == _ZT else math.ldexp(a[r + c * m], E)
        out.append(a)
    return out
