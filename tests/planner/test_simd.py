"""The vector kernels of the batched fields (planner._simd: the backward pass, the
outputs' u, the certificates' ratios) against the scalar code they replace, bit for
bit: the exponents' whole range (normal, subnormal, zero and past the table), zeros
of both signs, NaN, values out of the mantissa's range, goal and inactive lanes, and
batches wider than eight (the second group of eight)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from mu_service.planner._multisolve import _gather_rows, _scale_rows
from mu_service.planner._simd import gather8, gather8_rows, put8, ratio4, scale8, solve_col8, u8
from mu_service.planner._solves import _HI, _LO, _SAFE, _ZE, _u_of


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.int64)


@njit
def _scale_vec(M, E, n, R, g, Emax, Y):
    scale8(M, E, n, R, g, Emax, g, Y)


@njit
def _scale_ref(M, E, n, R, g, Emax, Y):
    _scale_rows(M, E, n, g, g + 8, Emax, Y)  # the scalar code of the columns past a multiple of 8


@pytest.mark.parametrize("R, g", [(8, 0), (12, 0), (16, 8)])
def test_scale8_is_the_tables_product_over_the_whole_exponent_range(R, g):
    rng = np.random.default_rng(R + g)
    ds = np.arange(0, 1210)  # normal to 1022, subnormal to 1074, zero to 1100, 0.0 past
    n = len(ds)
    M = rng.uniform(0.5, 1.0, (n, R))
    M[::7] = 0.0
    M[3::11] = -0.0
    M[5::13] = np.nextafter(1.0, 0.0)
    Emax = rng.integers(-3000, 3000, R).astype(np.int64)
    E = (Emax[None, :] - np.roll(ds, 5)[:, None] - np.arange(R)[None, :]).astype(np.int64)
    E[::9] = Emax + 40  # d < 0: only where M is zero (Emax is the largest nonzero's exponent)
    M[::9] = 0.0
    Y, Yref = np.full((n, R), 7.0), np.full((n, R), 7.0)
    _scale_vec(M, E, n, R, g, Emax, Y)
    _scale_ref(M, E, n, R, g, Emax, Yref)
    assert np.array_equal(bits(Y), bits(Yref))
    assert (Y[:, :g] == 7.0).all() and (Y[:, g + 8:] == 7.0).all()  # only its eight lanes
    d = Emax[g:g + 8][None, :] - E[:, g:g + 8]
    assert (Y[:, g:g + 8][(d > 1022) & (d <= 1074) & (M[:, g:g + 8] != 0)] != 0).any()  # subnormals were made


@njit
def _gather_vec(XM, XE, idx, q0, b, p0, k, R, g, mR, eR, mP, eP, E):
    gather8(XM, XE, idx, q0, b, R, g, mR, eR, 0, E, g)
    gather8_rows(XM, XE, idx, p0, k, R, g, mP, eP, 0, E, g)


@njit
def _gather_ref(XM, XE, idx, q0, b, p0, k, R, g, mR, eR, mP, eP, E):
    _gather_rows(XM, XE, idx, q0, b, True, g, g + 8, mR, eR, E)  # the scalar code, as above
    _gather_rows(XM, XE, idx, p0, k, False, g, g + 8, mP, eP, E)


@pytest.mark.parametrize("R, g, dtype", [(8, 0, np.int64), (16, 8, np.int64), (12, 0, np.int32)])
def test_gather8_copies_the_rows_and_takes_the_largest_nonzero_exponent(R, g, dtype):
    rng = np.random.default_rng(R)
    n = 500
    XM = rng.uniform(0.5, 1.0, (n, R))
    XM[rng.random((n, R)) < 0.4] = 0.0
    XM[rng.random((n, R)) < 0.05] = np.nan  # != 0 is true for NaN, in both
    XE = rng.integers(-5000, 5000, (n, R)).astype(np.int64)
    XE[XM == 0] = rng.integers(5000, 9000, int((XM == 0).sum()))  # zeros' exponents must not count
    XM[:, g + 3] = 0.0  # a column with no nonzero input keeps _ZE
    idx = rng.permutation(n).astype(dtype)
    q0, b, p0, k = 17, 40, 200, 25
    out = []
    for fn in (_gather_vec, _gather_ref):
        mR, mP = np.full((64, R), 3.0), np.full((64, R), 3.0)
        eR, eP = np.full((64, R), 3), np.full((64, R), 3)
        E = np.full(R, _ZE, dtype=np.int64)
        fn(XM, XE, idx, q0, b, p0, k, R, g, mR, eR, mP, eP, E)
        out.append((mR, eR, mP, eP, E))
    for a, b_ in zip(*out):
        assert np.array_equal(bits(a) if a.dtype == np.float64 else a, bits(b_) if b_.dtype == np.float64 else b_)
    E = out[0][4]
    assert E[g + 3] == _ZE and (E[g:g + 8] != _ZE).sum() == 7
    assert (out[0][0][:b, g:g + 8] == 3.0).sum() == 0 and (out[0][0][:, :g] == 3.0).all()


@njit
def _col_vec(Lx, base, c, k, b, yP, yR, R, g):
    return solve_col8(Lx, base, c, k, b, yP, yR, R, g, _SAFE)


@njit
def _col_ref(Lx, base, c, k, b, yP, yR, R, g):
    mask = 0
    dg = Lx[base + c]
    for r in range(g, g + 8):
        a = 0.0
        for i in range(c + 1, k):
            a += Lx[base + i] * yP[i, r]
        for t in range(b):
            a += Lx[base + k + t] * yR[t, r]
        v = (yP[c, r] - a) / dg
        yP[c, r] = v
        if not v >= _SAFE:
            mask |= 1 << (r - g)
    return mask


@pytest.mark.parametrize("R, g", [(8, 0), (16, 8), (12, 0)])
def test_solve_col8_sums_in_the_scalar_order_and_flags_the_unsafe_lanes(R, g):
    rng = np.random.default_rng(3 * R + g)
    k, b = 13, 29
    m = k + b
    Lx = -rng.random(k * m) * 0.3
    Lx[::5] = 0.0
    for c in range(k):
        Lx[c * m + c] = 1.0 + rng.random()
    yP0 = rng.random((k, R)) * 2.0 ** rng.integers(-40, 40, (k, R))
    yR = rng.random((b, R)) * 2.0 ** rng.integers(-40, 40, (b, R))
    yP0[:, g + 2] = 0.0  # a lane of exact zeros: flagged (0 is not >= _SAFE)
    yR[:, g + 2] = 0.0
    yP0[:, g + 5] = 0.0
    yR[:, g + 5] = 0.0
    yP0[4, g + 5] = -1e-300  # a negative result from column 4 on: flagged
    yR[0, g + 6] = np.nan  # NaN: flagged
    masks = []
    for c in range(k - 1, -1, -1):
        res = []
        for fn in (_col_vec, _col_ref):
            yP = yP0.copy()
            res.append((fn(Lx, c * m, c, k, b, yP, yR, R, g), yP))
        assert res[0][0] == res[1][0]
        assert np.array_equal(bits(res[0][1]), bits(res[1][1]))
        masks.append(res[0][0])
        yP0 = res[0][1]  # solve on, column by column, as the pass does
    assert all(mk & (1 << 2) for mk in masks) and all(mk & (1 << 6) for mk in masks)
    assert any(mk & (1 << 5) for mk in masks) and not any(mk & 1 for mk in masks)


@njit
def _put_vec(XM, XE, q, R, g, yP, t, E):
    return put8(XM, XE, q, R, g, yP, t, E, _LO, _HI)


@pytest.mark.parametrize("R, g", [(8, 0), (16, 8)])
def test_put8_stores_eight_in_range_values_or_nothing(R, g):
    yP = np.ones((4, R)) * 0.75
    E = np.arange(R, dtype=np.int64) + 100
    for t, bad in [(0, None), (1, 0.0), (2, _HI * 2.0), (3, _LO / 2.0)]:
        if bad is not None:
            yP[t, g + t] = bad
        XM, XE = np.full((8, R), 5.0), np.full((8, R), 5, dtype=np.int64)
        stored = _put_vec(XM, XE, 6, R, g, yP, t, E)
        assert stored == (bad is None)
        if bad is None:
            assert (XM[6, g:g + 8] == 0.75).all() and np.array_equal(XE[6, g:g + 8], E[g:g + 8])
            XM[6, g:g + 8], XE[6, g:g + 8] = 5.0, 5
        assert (XM == 5.0).all() and (XE == 5).all()  # nothing else written
    assert math.isclose(_LO, 2.0 ** -64) and math.isclose(_HI, 2.0 ** 64)


def test_a_wrong_dtype_is_refused_when_compiled():
    from numba.core.errors import TypingError

    @njit
    def f(M, E, Y):
        scale8(M, E, 1, 8, 0, E[0], 0, Y)

    with pytest.raises(TypingError):
        f(np.zeros((1, 8)), np.zeros((1, 8), dtype=np.int64), np.zeros((1, 8), dtype=np.float32))


@njit
def _u_vec(XM, XE, R, mg, eg, UP, P, qs):
    fell = 0
    for k in range(XM.shape[0]):
        if not u8(XM, XE, k, R, 0, mg, eg, UP, P, qs[k]):
            fell += 1
    return fell


@njit
def _u_ref(XM, XE, R, mg, eg, UP, P, qs):
    for k in range(XM.shape[0]):
        for r in range(8):
            UP[r >> 2, qs[k], r & 3] = _u_of(XM[k, r], XE[k, r], mg[r], eg[r])


def test_u8_is_the_scalar_u_over_the_whole_exponent_range_and_falls_back_above_it():
    rng = np.random.default_rng(8)
    es = np.arange(-1210, 1030)  # zero below -1099, subnormal, normal, and above 1023 (the fallback)
    n, R = len(es), 8
    XM = rng.uniform(2.0 ** -64, 2.0 ** 64, (n, R))
    XM[::7] = 0.0
    mg = rng.uniform(0.5, 1.0, R)
    eg = rng.integers(-500, 500, R).astype(np.int64)
    XE = (eg[None, :] + np.roll(es, 3)[:, None] + np.arange(R)[None, :]).astype(np.int64)
    P = n + 5
    qs = rng.permutation(P)[:n].astype(np.int64)
    UP, UPref = np.full((2, P, 4), 7.0), np.full((2, P, 4), 7.0)
    fell = _u_vec(XM, XE, R, mg, eg, UP, P, qs)
    high = ((XE - eg[None, :]) > 1023).any(axis=1)
    assert fell == int(high.sum()) > 0
    _u_ref(XM, XE, R, mg, eg, UPref, P, qs)
    rows = qs[~high]  # where it did not fall back, every lane is the scalar value
    assert np.array_equal(bits(UP[:, rows]), bits(UPref[:, rows]))
    assert (UP[:, np.setdiff1d(np.arange(P), qs)] == 7.0).all()  # nothing else written


@njit
def _ratio_vec(U, W2, cells, moves, dls, ws, wd, gp, nact, acc):
    taken = 0
    for j in range(len(cells)):
        taken += ratio4(U, cells[j], W2, moves[j], dls[j], ws, wd, gp, 0, nact, acc)
    return taken


@njit
def _ratio_ref(U, W2, cells, moves, dls, ws, wd, gp, nact, acc):
    taken = 0
    for j in range(len(cells)):
        i = cells[j]
        mv = moves[j]
        for ln in range(4):
            b = [float((mv >> t) & 1) for t in range(8)]
            ui = U[i, ln] * dls[j]
            s = (ws * (b[0] * U[i - W2, ln] + b[1] * U[i + 1, ln] + b[2] * U[i + W2, ln] + b[3] * U[i - 1, ln])
                 + wd * (b[4] * U[i - W2 + 1, ln] + b[5] * U[i + W2 + 1, ln] + b[6] * U[i + W2 - 1, ln]
                         + b[7] * U[i - W2 - 1, ln]))
            counted = ln < nact and i != gp[ln]
            plain = ui > 1e-290 and s > 1e-290 and counted
            zero = ui == 0.0 and s == 0.0
            q = (s if plain else 1.0) / (ui if plain else 1.0)
            acc[ln] = max(acc[ln], q)
            acc[4 + ln] = min(acc[4 + ln], q)
            taken += plain or zero or not counted
    return taken


@pytest.mark.parametrize("nact", [4, 3, 1])
def test_ratio4_is_the_lane_by_lane_ratio_and_extremes(nact):
    rng = np.random.default_rng(nact)
    W2 = 40
    U = rng.uniform(0.0, 1.0, (W2 * 30, 4))
    U[rng.random(U.shape) < 0.1] = 0.0
    U[rng.random(U.shape) < 0.05] = 1e-300  # near underflow: not taken
    cells = rng.integers(W2 + 1, W2 * 29 - 1, 3000).astype(np.int64)
    moves = rng.integers(0, 256, len(cells)).astype(np.uint8)
    dls = rng.uniform(0.5, 1.5, len(cells))
    gp = np.array([cells[10], cells[20], -1, cells[30]], dtype=np.int64)
    accs = [np.ones(8), np.ones(8)]
    t_vec = _ratio_vec(U, W2, cells, moves, dls, 0.2, 0.05, gp, nact, accs[0])
    t_ref = _ratio_ref(U, W2, cells, moves, dls, 0.2, 0.05, gp, nact, accs[1])
    assert t_vec == t_ref < 4 * len(cells)
    assert np.array_equal(bits(accs[0]), bits(accs[1]))
    assert accs[0][0] > 1.0 and accs[0][4] < 1.0
