"""numba kernels of the planning core: sparse LDL^T (double and log domain),
log-domain substitution, the harmonic residual and greedy ascent.

The factorization is the up-looking LDL^T of T. A. Davis's LDL package
(ACM TOMS 31(4), 2005), specialised to the μ-planner's M-matrix: every
off-diagonal of ``A`` and of ``L`` is <= 0, so the recurrences for the
off-diagonals only *add* terms of one sign.  The log-domain variant stores
``log|L_ij|`` and accumulates with log-add-exp, which keeps full relative
accuracy however small the entries get; the diagonal ``D`` stays O(1) on these
matrices (it is bounded below by each cell's leak to the boundary) and is kept
in double precision.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

NEG_INF = -np.inf
#: exponent of zero in the residual's padded exponent grid
_ZERO_EXP = -(1 << 40)
_ZERO_EXPF = -1e18
#: exponent of zero in the (mantissa, exponent) rows of the scalar solves
ZERO_EXPF = _ZERO_EXPF
_LN2 = math.log(2.0)
#: 2**-k for k = 0..1075 (the last entries are subnormal, then 0)
POW2NEG = np.ldexp(1.0, -np.arange(1077)).astype(np.float64)

# moves in the planner's fixed order: N, E, S, W, NE, SE, SW, NW
_DR = np.array([-1, 0, 1, 0, -1, 1, 1, -1], dtype=np.int64)
_DC = np.array([0, 1, 0, -1, 1, 1, -1, -1], dtype=np.int64)


@njit(cache=True, nogil=True)
def _lae(a: float, b: float) -> float:
    """log(exp(a) + exp(b)) without overflow or underflow."""
    if a < b:
        a, b = b, a
    if b == NEG_INF:
        return a
    d = b - a
    if d < -40.0:
        return a
    return a + math.log1p(math.exp(d))


@njit(cache=True, nogil=True)
def ldl_symbolic(n, Ap, Ai, parent, lnz, flag):
    """Elimination tree and column counts of L (Davis's ldl_symbolic)."""
    for k in range(n):
        parent[k] = -1
        flag[k] = k
        lnz[k] = 0
        for p in range(Ap[k], Ap[k + 1]):
            i = Ai[p]
            if i < k:
                while flag[i] != k:
                    if parent[i] == -1:
                        parent[i] = k
                    lnz[i] += 1
                    flag[i] = k
                    i = parent[i]


@njit(cache=True, nogil=True)
def ldl_numeric_double(k0, k1, Ap, Ai, Ax, Lp, parent, lnz, Li, Lx, D, Y, pattern, flag):
    """Rows k0..k1-1 of L and D in double precision (resumable)."""
    n = len(Lp) - 1
    for k in range(k0, k1):
        Y[k] = 0.0
        top = n
        flag[k] = k
        lnz[k] = 0
        for p in range(Ap[k], Ap[k + 1]):
            i = Ai[p]
            if i <= k:
                Y[i] += Ax[p]
                ln = 0
                while flag[i] != k:
                    pattern[ln] = i
                    ln += 1
                    flag[i] = k
                    i = parent[i]
                while ln > 0:
                    top -= 1
                    ln -= 1
                    pattern[top] = pattern[ln]
        dk = Y[k]
        Y[k] = 0.0
        while top < n:
            i = pattern[top]
            top += 1
            yi = Y[i]
            Y[i] = 0.0
            p2 = Lp[i] + lnz[i]
            for p in range(Lp[i], p2):
                Y[Li[p]] -= Lx[p] * yi
            lki = yi / D[i]
            dk -= lki * yi
            Li[p2] = k
            Lx[p2] = lki
            lnz[i] += 1
        D[k] = dk
        if not dk > 0.0:
            return k
    return -1


#: exponent of a zero entry of the extended-range factor: so negative that a
#: zero term never sets the scale of a sum
ZERO_LE = -(1 << 30)
#: exponent of zero in the (mantissa, int exponent) vectors of the extended-range kernels
ZERO_YE = -(1 << 60)
_BIG_M = 2.0 ** 64


@njit(cache=True, nogil=True, inline="always")
def _xadd(Ym, Ye, r, t, te):
    """``Y[r] += t * 2**te`` (t > 0) with Y = Ym * 2**Ye; mantissas stay in
    [0.25, 2^64) (renormalized outside)."""
    m = Ym[r]
    if m == 0.0:
        mm, e2 = math.frexp(t)
        Ym[r] = mm
        Ye[r] = te + e2
        return
    E = Ye[r]
    if te > E:
        d = te - E
        m = (m * POW2NEG[d] if d < 1077 else 0.0) + t
        E = te
    else:
        d = E - te
        if d < 1077:
            m += t * POW2NEG[d]
    if m >= _BIG_M or m < 0.25:
        m, e2 = math.frexp(m)
        E += e2
    Ym[r] = m
    Ye[r] = E


@njit(cache=True, nogil=True)
def ldl_numeric_ext(k0, k1, Ap, Ai, Ax, Lp, parent, lnz, Li, Lm, Le, D, logD, Ym, Ye, pattern, flag):
    """Rows k0..k1-1 of |L| (mantissa ``Lm`` in [0.5, 1), int32 exponent ``Le``)
    and D, subtraction-free on the off-diagonals, in extended exponent range.

    Every off-diagonal recurrence of the up-looking LDL^T of an M-matrix adds
    terms of one sign, so carrying each value as mantissa and binary exponent
    keeps full relative accuracy at any magnitude (and more of it than log-add-
    exp, whose rounding is relative to |log|).  ``Ym`` must hold 0 on entry (it
    is left so); ``Ye`` is scratch.  Off-diagonals of ``A`` must be negative.
    """
    n = len(Lp) - 1
    for k in range(k0, k1):
        top = n
        flag[k] = k
        lnz[k] = 0
        dk = 0.0
        for p in range(Ap[k], Ap[k + 1]):
            i = Ai[p]
            if i == k:
                dk += Ax[p]
            elif i < k:
                _xadd(Ym, Ye, i, -Ax[p], 0)
                ln = 0
                while flag[i] != k:
                    pattern[ln] = i
                    ln += 1
                    flag[i] = k
                    i = parent[i]
                while ln > 0:
                    top -= 1
                    ln -= 1
                    pattern[top] = pattern[ln]
        while top < n:
            i = pattern[top]
            top += 1
            yim = Ym[i]
            yie = Ye[i]
            Ym[i] = 0.0
            Ye[i] = ZERO_YE
            p2 = Lp[i] + lnz[i]
            if yim != 0.0:
                for p in range(Lp[i], p2):
                    _xadd(Ym, Ye, Li[p], Lm[p] * yim, Le[p] + yie)
                lm, e2 = math.frexp(yim / D[i])  # |L_ki| = y_i / D_i
                Lm[p2] = lm
                Le[p2] = yie + e2
                dk -= math.ldexp(lm * yim, max(yie + e2 + yie, -2000))
            else:
                Lm[p2] = 0.0
                Le[p2] = ZERO_LE
            Li[p2] = k
            lnz[i] += 1
        D[k] = dk
        if not dk > 0.0:
            return k
        logD[k] = math.log(dk)
    return -1


@njit(cache=True, nogil=True)
def forward_log(Lp, Li, Lx, Le, parent, g, y, touched, ext, Ym, Ye, D, X):
    """Sparse forward solve ``L y = e_g``; writes ``z = D^-1 y`` as
    mantissa/exponent rows of ``X`` when X has rows (the right-hand side of the
    back substitution, with no rounding through logs), else ``log y``.

    The etree path from ``g`` (the support of y) goes to ``touched``; returns
    its length.  Values are accumulated as mantissa ``Ym`` and binary exponent
    ``Ye`` (work arrays; ``Ym`` zero on entry and on return), every term of one
    sign, so nothing is lost at any magnitude.  When ``ext``, |L| is ``Lx * 2**Le`` (mantissa and exponent), else
    ``Lx`` holds the double entries of L (<= 0) and ``Le`` is ignored.
    """
    Ym[g] = 0.5
    Ye[g] = 1
    m = 0
    j = g
    while j != -1:
        touched[m] = j
        m += 1
        yjm = Ym[j]
        if yjm != 0.0:
            yje = Ye[j]
            for p in range(Lp[j], Lp[j + 1]):
                if ext:
                    lm = Lx[p]
                    le = Le[p]
                else:
                    lm = -Lx[p]
                    le = 0
                t = lm * yjm
                if t > 0.0:
                    _xadd(Ym, Ye, Li[p], t, le + yje)
        j = parent[j]
    for i in range(m):
        j = touched[i]
        if not X.shape[0]:
            y[j] = math.log(Ym[j]) + Ye[j] * _LN2 if Ym[j] != 0.0 else NEG_INF
        else:
            if Ym[j] != 0.0:
                X[j, 0] = Ym[j] / D[j]
                X[j, 1] = Ye[j]
            else:
                X[j, 0] = 0.0
                X[j, 1] = _ZERO_EXPF
        Ym[j] = 0.0
    return m


@njit(cache=True, nogil=True)
def forward_double(Lp, Li, Lx, parent, g, y, touched):
    """Sparse forward solve ``L y = e_g`` in plain double; ``y`` zero on entry.

    Returns the path length; the caller checks the values for underflow.
    """
    y[g] = 1.0
    m = 0
    j = g
    while j != -1:
        touched[m] = j
        m += 1
        yj = y[j]
        if yj != 0.0:
            for p in range(Lp[j], Lp[j + 1]):
                y[Li[p]] -= Lx[p] * yj
        j = parent[j]
    return m


@njit(cache=True, nogil=True)
def backward_double(Lp, Li, Lx, x, tiny):
    """In-place back solve ``L^T x = z`` in plain double, for z >= 0.

    Every term is non-negative, so the result is relatively accurate unless a
    value underflowed.  Returns the count of positive entries below ``tiny``
    (0 means no value came near underflow); exact zeros are checked by the
    caller against the size of the goal's connected component.
    """
    n = len(Lp) - 1
    small = 0
    for j in range(n - 1, -1, -1):
        s = x[j]
        for p in range(Lp[j], Lp[j + 1]):
            s -= Lx[p] * x[Li[p]]
        x[j] = s
        if 0.0 < s < tiny:
            small += 1
    return small


@njit(cache=True, nogil=True)
def count_positive(x):
    c = 0
    for v in x:
        if v > 0.0:
            c += 1
    return c


@njit(cache=True, nogil=True)
def solve_double(Lp, Li, Lx, D, b):
    """Plain double-precision solve ``L D L^T x = b`` in place (for comparison)."""
    n = len(Lp) - 1
    for j in range(n):
        bj = b[j]
        if bj != 0.0:
            for p in range(Lp[j], Lp[j + 1]):
                b[Li[p]] -= Lx[p] * bj
    for j in range(n):
        b[j] /= D[j]
    for j in range(n - 1, -1, -1):
        s = b[j]
        for p in range(Lp[j], Lp[j + 1]):
            s -= Lx[p] * b[Li[p]]
        b[j] = s


@njit(cache=True, nogil=True)
def log_to_x(logv, X):
    """log values -> X[:, 0] mantissa in [0.5, 1), X[:, 1] binary exponent."""
    for i in range(len(logv)):
        v = logv[i]
        if v == NEG_INF:
            X[i, 0] = 0.0
            X[i, 1] = _ZERO_EXPF
        else:
            e = math.floor(v / _LN2) + 1.0
            m, e2 = math.frexp(math.exp(v - e * _LN2))
            X[i, 0] = m
            X[i, 1] = e + e2


def _make_backward_x(ext):
    @njit(cache=True, nogil=True)
    def backward_x(Lp, Li, Lx, Le, X, pow2neg):
        n = len(Lp) - 1
        kmax = len(pow2neg) - 1
        for j in range(n - 1, -1, -1):
            s = X[j, 0]
            E = X[j, 1]
            for p in range(Lp[j], Lp[j + 1]):
                i = Li[p]
                if ext:
                    e = X[i, 1] + Le[p]
                    t = Lx[p] * X[i, 0]
                else:
                    e = X[i, 1]
                    t = -Lx[p] * X[i, 0]
                if e > E:
                    k = e - E
                    s = s * pow2neg[int(k) if k < kmax else kmax] + t
                    E = e
                else:
                    k = E - e
                    s += t * pow2neg[int(k) if k < kmax else kmax]
            if s == 0.0:
                X[j, 0] = 0.0
                X[j, 1] = _ZERO_EXPF
            else:
                mm, e2 = math.frexp(s)
                X[j, 0] = mm
                X[j, 1] = E + e2

    return backward_x


#: In-place back solve ``L^T x = z`` with x[i] = X[i,0] * 2**X[i,1].
#:
#: One pass per column: terms are summed scaled to the running largest binary
#: exponent (rescaling the partial sum when a larger one appears), so nothing
#: that matters over- or underflows.  Every term is non-negative.  |L| is
#: ``-Lx`` for a double factor (:data:`backward_x_double`) or ``Lx * 2**Le``
#: for a log-domain one (:data:`backward_x_ext`).  Zeros carry exponent -1e18,
#: so their scale factor is exactly 0.
backward_x_double = _make_backward_x(False)
backward_x_ext = _make_backward_x(True)


@njit(cache=True, nogil=True)
def output_x(X, mg, eg, pos, logmu_flat, posu, u_flat):
    """Write x / x_g (x = X[:,0] * 2**X[:,1], permuted order) into flat grids
    of log u (at ``pos``) and u (at ``posu``; underflows to 0 below ~1e-308)."""
    for k in range(X.shape[0]):
        q = pos[k]
        m = X[k, 0]
        if m == 0.0:
            logmu_flat[q] = NEG_INF
            u_flat[posu[k]] = 0.0
            continue
        m = m / mg
        e = X[k, 1] - eg
        logmu_flat[q] = math.log(m) + e * _LN2
        if e >= 0.0:
            u_flat[posu[k]] = math.ldexp(m, int(e))
        elif e > -1076.0:
            u_flat[posu[k]] = m * POW2NEG[int(-e)]
        else:
            u_flat[posu[k]] = 0.0


@njit(cache=True, nogil=True)
def output_double(x, xg, pos, logmu_flat, posu, u_flat):
    """Write x / x_g (permuted order) into flat grids of log u and u."""
    for k in range(len(x)):
        v = x[k] / xg
        u_flat[posu[k]] = v
        logmu_flat[pos[k]] = math.log(v) if v > 0.0 else NEG_INF


@njit(cache=True, nogil=True)
def _log_residual_at(logu, moves, r, c, ws, wd, dii):
    """|log(weighted sum of the neighbours' u / dii) - log u| at (r, c) over the
    moves of the cell, in the log domain; 0 for a cell with itself and all
    neighbours at -inf, +inf where exactly one side is -inf."""
    mv = moves[r, c]
    m = NEG_INF
    for k in range(8):
        if (mv >> k) & 1:
            v = logu[r + _DR[k], c + _DC[k]]
            if v > m:
                m = v
    li = logu[r, c]
    if m == NEG_INF and li == NEG_INF:
        return 0.0
    if m == NEG_INF or li == NEG_INF:
        return np.inf
    s = 0.0
    for k in range(8):
        if (mv >> k) & 1:
            s += (ws if k < 4 else wd) * math.exp(logu[r + _DR[k], c + _DC[k]] - m)
    return abs(m + math.log(s / dii) - li)


#: 2**(i - 1100) for i = 0..1900 (exponent differences of neighbours), then
#: +inf: a neighbour 2^800 times larger than the cell is a failed certificate
_P2 = np.concatenate([np.ldexp(1.0, np.arange(-1100, 801)), np.full(100, np.inf)])


@njit(cache=True, nogil=True, inline="always")
def _bitf(mv, k):
    """1.0 when bit k of the move mask is set, else 0.0 (branch-free)."""
    return float((mv >> k) & 1)


@njit(cache=True, nogil=True)
def _ratio_ext(mpad, epad, mv, r, c, ws, wd):
    """(sum_j w_j u_j) / u_i over the moves ``mv`` of grid cell (r, c), u_i > 0, u
    given as mantissa and binary exponent on the one-cell padded grid (zero and
    blocked cells: mantissa 0 and exponent ``_ZERO_EXP``); branch-free."""
    ei = epad[r + 1, c + 1]
    s = 0.0
    for k in range(8):
        d = epad[r + 1 + _DR[k], c + 1 + _DC[k]] - ei + 1100
        d = min(max(d, 0), 1999)
        s += (ws if k < 4 else wd) * _bitf(mv, k) * mpad[r + 1 + _DR[k], c + 1 + _DC[k]] * _P2[d]
    return s / mpad[r + 1, c + 1]


@njit(cache=True, nogil=True)
def residual_padded(logu, upad, moves, level, dlut, goalmask, posu, Xm, Xe, row_ptr, cols, ws=0.125, wd=0.125):
    """The residual certificate (see :func:`harmonic_residual`).

    ``upad`` is u on the grid padded by one ring of zeros (blocked cells 0).
    ``Xm``/``Xe`` hold u (up to a common factor) as mantissa and binary
    exponent per solve-vector position, and ``posu`` maps a position to its
    flat index in the padded grid.  The free cells of row r are
    ``cols[row_ptr[r]:row_ptr[r + 1]]``.  ``moves`` (:func:`.operator.move_mask`)
    are the events of each cell and ``dlut[level[r, c]] = 1 / (1 - k)`` its
    diagonal (absorption k; 1 without costs): the field must satisfy
    ``dlut[level] u_i = sum_j w_j u_j`` over the moves, the same operator the
    factor was built from.

    Where a cell and its neighbour sum are above 1e-290 the double sum is used
    (anything lost to underflow is below 1e-18 of it).  The other cells are
    taken again in extended exponent range once the whole field has been
    scanned (or, when most cells need it, as on mazes, straight away).  Either
    way only the ratio s/u is formed, in relative terms, and |log| of the
    extreme ratios is taken at the end, so the certificate of an exact field
    is a few ulps however small u is.  Cells at u = 0 use the exact log-domain
    rule.
    """
    h, w = logu.shape
    worst = 0.0
    # |log(s / u)| is monotone in the ratio: track its range, take two logs at the end
    rmax = 1.0
    rmin = 1.0
    slow_r = np.empty(0, dtype=np.int64)
    slow_c = np.empty(0, dtype=np.int64)
    nslow = 0
    seen = 0
    rest = h  # rows from here on go straight to the extended range
    for r in range(h):
        if nslow >= 4096 and 2 * nslow > seen:  # mostly underflowed (a maze): stop sorting
            rest = r
            break
        for t in range(row_ptr[r], row_ptr[r + 1]):
            c = cols[t]
            if goalmask[r, c]:
                continue
            seen += 1
            mv = moves[r, c]
            ui = upad[r + 1, c + 1] * dlut[level[r, c]]
            s = (ws * (_bitf(mv, 0) * upad[r, c + 1] + _bitf(mv, 1) * upad[r + 1, c + 2]
                       + _bitf(mv, 2) * upad[r + 2, c + 1] + _bitf(mv, 3) * upad[r + 1, c])
                 + wd * (_bitf(mv, 4) * upad[r, c + 2] + _bitf(mv, 5) * upad[r + 2, c + 2]
                         + _bitf(mv, 6) * upad[r + 2, c] + _bitf(mv, 7) * upad[r, c]))
            if ui > 1e-290 and s > 1e-290:
                q = s / ui
                if q > rmax:
                    rmax = q
                elif q < rmin:
                    rmin = q
            elif logu[r, c] == NEG_INF:  # u = 0: fine only if every neighbour is 0 too
                res = _log_residual_at(logu, moves, r, c, ws, wd, dlut[level[r, c]])
                if res > worst:
                    worst = res
                    if worst == np.inf:
                        return worst
            else:  # near or below underflow: redone in extended range below
                if nslow == len(slow_r):
                    m2 = max(1024, 2 * nslow)
                    g1 = np.empty(m2, dtype=np.int64)
                    g2 = np.empty(m2, dtype=np.int64)
                    g1[:nslow] = slow_r[:nslow]
                    g2[:nslow] = slow_c[:nslow]
                    slow_r = g1
                    slow_c = g2
                slow_r[nslow] = r
                slow_c[nslow] = c
                nslow += 1
    if nslow or rest < h:
        mpad = np.zeros(upad.shape)
        epad = np.full(upad.shape, _ZERO_EXP, dtype=np.int64)
        mf = mpad.reshape(-1)
        ef = epad.reshape(-1)
        for k in range(len(Xm)):
            mf[posu[k]] = Xm[k]
            ef[posu[k]] = int(Xe[k]) if Xm[k] != 0.0 else _ZERO_EXP
        for t in range(nslow):
            r = slow_r[t]
            c = slow_c[t]
            q = _ratio_ext(mpad, epad, moves[r, c], r, c, ws, wd) / dlut[level[r, c]]
            if q > rmax:
                rmax = q
            elif q < rmin:
                rmin = q
        for r in range(rest, h):
            for t in range(row_ptr[r], row_ptr[r + 1]):
                c = cols[t]
                if goalmask[r, c]:
                    continue
                if mpad[r + 1, c + 1] == 0.0:
                    res = _log_residual_at(logu, moves, r, c, ws, wd, dlut[level[r, c]])
                    if res > worst:
                        worst = res
                        if worst == np.inf:
                            return worst
                    continue
                q = _ratio_ext(mpad, epad, moves[r, c], r, c, ws, wd) / dlut[level[r, c]]
                if q > rmax:
                    rmax = q
                elif q < rmin:
                    rmin = q
    if rmin == 0.0 or rmax == np.inf:
        return np.inf
    return max(worst, math.log(rmax), -math.log(rmin))


@njit(cache=True, nogil=True)
def harmonic_residual(logu, moves, goalmask, ws=0.125, wd=0.125, diag=None):
    """max over free non-goal cells of |log(sum_j w_j u_j / d_i) - log u_i|, the
    sum over the cell's moves (:func:`.operator.move_mask`), weighted by the
    stencil (1/8 each for the paper's), with ``d_i = diag[r, c]`` (1 when
    ``diag`` is None), entirely in the log domain (the reference for
    :func:`residual_padded`).

    Free cells are those with a move or ``logu > -inf``; every other cell is
    skipped.  A free cell at -inf with a finite neighbour, or a finite cell with
    only -inf neighbours, gives +inf.
    """
    h, w = logu.shape
    worst = 0.0
    for r in range(h):
        for c in range(w):
            if goalmask[r, c] or (moves[r, c] == 0 and logu[r, c] == NEG_INF):
                continue
            dii = 1.0 if diag is None else diag[r, c]
            res = _log_residual_at(logu, moves, r, c, ws, wd, dii)
            if res > worst:
                worst = res
                if worst == np.inf:
                    return worst
    return worst


#: Relative tolerance under which two neighbours' log u count as tied.
TIE_REL = 1e-11


@njit(cache=True, nogil=True)
def best_step(logu, moves, r, c):
    """Index (0..7, order N, E, S, W, NE, SE, SW, NW) of the greedy step from
    (r, c) over the moves allowed there (``moves``, :func:`.operator.move_mask`),
    or -1 when no such neighbour is strictly higher; see :func:`ascend`."""
    mv = moves[r, c]
    cur = logu[r, c]
    best = cur
    for k in range(8):
        if (mv >> k) & 1:
            v = logu[r + _DR[k], c + _DC[k]]
            if v > best:
                best = v
    if not best > cur:
        return -1
    tol = TIE_REL * max(1.0, abs(best))
    for k in range(8):
        if (mv >> k) & 1:
            v = logu[r + _DR[k], c + _DC[k]]
            if v > cur and v >= best - tol:
                return k
    return -1  # pragma: no cover - the best neighbour always qualifies


@njit(cache=True, nogil=True)
def ascend(logu, moves, goalmask, r, c, maxsteps, out):
    """Greedy ascent from (r, c): step to the neighbour of highest log u among
    the moves allowed by the corner rule (``moves``, :func:`.operator.move_mask`).

    Neighbours within ``TIE_REL * max(1, |best|)`` of the best value are ties
    (values that close are rounding apart: two exact solvers may order them
    either way); ties go to the first neighbour in the order N, E, S, W, NE,
    SE, SW, NW.  The step must be strictly uphill.  Stops at a goal cell.
    Returns the number of cells written to ``out`` (shape (maxsteps, 2)); a
    negative count -m means the ascent stalled (no strictly higher neighbour)
    after m cells.
    """
    m = 0
    out[m, 0] = r
    out[m, 1] = c
    m += 1
    while not goalmask[r, c]:
        if m >= maxsteps:
            return -m
        k = best_step(logu, moves, r, c)
        if k < 0:
            return -m
        r = r + _DR[k]
        c = c + _DC[k]
        out[m, 0] = r
        out[m, 1] = c
        m += 1
    return m
