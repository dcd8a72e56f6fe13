"""The vector kernels of the batched backward pass (planner._simd) against the scalar
code they replace, bit for bit: the exponents' whole range (normal, subnormal, zero
and past the table), zeros of both signs, NaN, values out of the mantissa's range,
and batches wider than eight (the second group of eight)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from mu_service.planner._simd import gather8, gather8_rows, put8, scale8, solve_col8
from mu_service.planner._solves import _HI, _LO, _P2N, _SAFE, _ZE


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.int64)


@njit
def _scale_vec(M, E, n, R, g, Emax, Y):
    scale8(M, E, n, R, g, Emax, g, Y)


@njit
def _scale_ref(M, E, n, R, g, Emax, Y):
    for t in range(n):
        for r in range(g, g + 8):
            d = Emax[r] - E[t, r]
            Y[t, r] = M[t, r] * _P2N[d] if d <= 1100 else 0.0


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
    for t in range(b):
        q = idx[q0 + t]
        for r in range(g, g + 8):
            mm = XM[q, r]
            ee = XE[q, r]
            mR[t, r] = mm
            eR[t, r] = ee
            if mm != 0.0 and ee > E[r]:
                E[r] = ee
    for t in range(k):
        for r in range(g, g + 8):
            mm = XM[p0 + t, r]
            ee = XE[p0 + t, r]
            mP[t, r] = mm
            eP[t, r] = ee
            if mm != 0.0 and ee > E[r]:
                E[r] = ee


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
