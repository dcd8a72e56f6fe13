"""Extended-range supernodal factor (issue 13): fronts whose entries leave double
range carry tile exponents; the factor is exact entry by entry, without a fallback.

Maps: 1-cell corridors in a dense maze (201 x 201: log u reaches -5000, far below
double range, and the plain double fronts underflow), and small maps with every
front forced to the tiled path with small tiles (many tiles per front)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mu_service.planner import Planner
from mu_service.planner.factor import Factorization
from mu_service.planner.generate import maze, random_obstacles
from mu_service.planner.operator import build_operator, move_mask
from mu_service.planner.supernodal import SupernodalFactor

ZERO = -(1 << 30)


def thin_passages() -> np.ndarray:
    return maze(100, 1, seed=3)  # 201 x 201, 1-cell corridors


def block_logs(f: SupernodalFactor, j: int) -> np.ndarray:
    """log|L| of node j's block (m x k, [row, col]) with tile exponents and exceptions; -inf = 0."""
    k = int(f.node_ptr[j + 1] - f.node_ptr[j])
    m = k + int(f.ring_ptr[j + 1] - f.ring_ptr[j])
    M = np.asarray(f.Lb[j]).reshape(k, m).T
    with np.errstate(divide="ignore"):
        L = np.log(np.abs(M))
    if f.isext[j]:
        nt = int(f.tile_ptr[j + 1] - f.tile_ptr[j])
        o = int(f.tile_ptr[j] + j)
        tb = f.tbs[o:o + nt + 1]
        for K in range(int(f.ntk[j])):
            for I in range(nt):
                e = int(f.EL[f.EL_off[j] + I + nt * K])
                if e != ZERO:
                    L[tb[I]:tb[I + 1], tb[K]:tb[K + 1]] += e * math.log(2.0)
        B = int(f.xbuf[j])
        for x in range(int(f.xs[j]), int(f.xs[j] + f.xu[j])):
            key = int(f.KB[B][x])
            J, I = divmod(key >> 32, nt)
            r, c = tb[I] + (key & 0xFFFF), tb[J] + ((key >> 16) & 0xFFFF)
            assert M[r, c] == 0.0  # an exception's block entry is 0
            L[r, c] = math.log(f.MB[B][x]) + int(f.EB[B][x]) * math.log(2.0)
    return L


def assert_factor_equals_log_domain_reference(f: SupernodalFactor, occ: np.ndarray) -> None:
    """Every entry of the supernodal L (Cholesky) against the scalar log-domain LDL^T of
    the same elimination order: same zero pattern, equal to a few ulps of log|L|."""
    A, _ = build_operator(~occ, moves=f.moves, diag=f.dlut[f.level])
    F = Factorization(A, f.perm, mode="log")
    half_logd = 0.5 * np.log(F.D)
    local = np.full(f.n, -1, dtype=np.int64)
    worst = 0.0
    for j in range(len(f.node_ptr) - 1):
        p0, p1 = int(f.node_ptr[j]), int(f.node_ptr[j + 1])
        k = p1 - p0
        if k == 0:
            continue
        rows = np.concatenate([np.arange(p0, p1), f.rpos[f.ring_ptr[j]:f.ring_ptr[j + 1]]])
        local[rows] = np.arange(len(rows))
        ref = np.full((len(rows), k), -np.inf)
        for c in range(k):
            col = p0 + c
            ref[c, c] = half_logd[col]
            sl = slice(F.Lp[col], F.Lp[col + 1])
            li = local[F.Li[sl]]
            assert np.all(li >= 0), "the scalar factor has fill outside the front"
            ref[li, c] = np.log(F.Lx[sl]) + F.Le[sl] * math.log(2.0) + half_logd[col]
        local[rows] = -1
        ours = block_logs(f, j)
        low = np.tri(len(rows), k, dtype=bool)
        assert np.array_equal(np.isfinite(ours) & low, np.isfinite(ref) & low), f"zero pattern of node {j}"
        both = np.isfinite(ref) & low
        if both.any():
            worst = max(worst, float((np.abs(ours[both] - ref[both]) / np.maximum(1.0, np.abs(ref[both]))).max()))
    assert worst < 1e-13


def assert_same_field(a, b, rtol=1e-11):
    fa, fb = np.isfinite(a.log_mu), np.isfinite(b.log_mu)
    assert np.array_equal(fa, fb)
    scale = max(1.0, float(np.abs(b.log_mu[fb]).max()))
    np.testing.assert_allclose(a.log_mu[fa], b.log_mu[fa], rtol=0, atol=rtol * scale)


def test_double_fronts_underflow_and_the_extended_factor_is_exact(monkeypatch):
    occ = thin_passages()
    # without the floating-point status flags nothing proves the plain double factor
    # exact, and its entries do underflow
    import mu_service.planner.supernodal as S

    with monkeypatch.context() as m:
        m.setattr(S, "FE_UNDERFLOW", 0)
        plain = SupernodalFactor(~occ)
    assert plain.tiny > 0 and not plain.isext.any()
    f = SupernodalFactor(~occ)
    assert f.uflow.any() and f.isext.any()  # the fronts that underflowed were redone by tiles
    assert f.tiny == 0 and f.exact
    assert f.ext_stats[1] > 0  # suspicious entries were recomputed exactly
    assert_factor_equals_log_domain_reference(f, occ)


def test_extended_fields_certify_and_equal_the_log_domain_reference():
    occ = thin_passages()
    p = Planner(occ, mode="double")
    ref = Planner(occ, mode="log")
    factor = p.factor
    free = [tuple(map(int, x)) for x in np.argwhere(~occ)]
    for goal in (free[0], free[len(free) // 2], free[-1], [free[5], free[len(free) // 3], free[-7]]):
        f = p.field(goal)
        assert f.residual < 1e-9
        assert f.log_mu[np.isfinite(f.log_mu)].min() < -3000  # far beyond double range
        assert_same_field(f, ref.field(goal))
    assert p.factor is factor and p.verify() == "double"  # no fallback, nothing to settle


@pytest.mark.parametrize("tile", [8, 24])
def test_tiled_path_on_every_front_is_exact(tile):
    # every front through the tiled path, several tiles each; corner rule and costs
    occ = random_obstacles(70, 90, 0.3, seed=21)
    free = ~occ
    moves = move_mask(free, "no-squeeze")
    level = np.random.default_rng(3).integers(0, 4, occ.shape).astype(np.uint8)
    dlut = 1.0 + 0.05 * np.arange(256)
    f = SupernodalFactor(free, moves=moves, level=level, dlut=dlut, tile=tile, _force_ext=1)
    assert f.isext.all() and f.exact
    assert (np.diff(f.tile_ptr) > 2).any()
    assert_factor_equals_log_domain_reference(f, occ)
    ref = Factorization(build_operator(free, moves=moves, diag=dlut[level])[0], f.perm, mode="log")
    for sources in ([100], [7, 1500, 3000]):
        x, y = f.solve_log_sources(sources), ref.solve_log_sources(sources)
        fin = np.isfinite(y)
        assert np.array_equal(np.isfinite(x), fin)
        np.testing.assert_allclose(x[fin], y[fin], rtol=0, atol=1e-11)


def test_update_on_an_extended_factor_equals_a_fresh_planner():
    occ = thin_passages()
    p = Planner(occ, mode="double")
    goal = (1, 1)
    before = p.field(goal).log_mu.copy()
    new = occ.copy()
    walls = np.argwhere(occ[1:-1, 1:-1]) + 1
    rng = np.random.default_rng(4)
    for r, c in walls[rng.choice(len(walls), 6, replace=False)]:
        new[r, c] = False  # open six walls
    free = np.argwhere(~occ)
    for r, c in free[rng.choice(len(free), 4, replace=False)]:
        if (r, c) != goal:
            new[r, c] = True  # block four corridor cells
    q = p.updated(new)
    assert q.factor is not p.factor and q.factor.recomputed < len(q.factor.tree.kind)
    assert q.factor.exact and q.factor.isext.any()
    assert_same_field(q.field(goal), Planner(new, mode="double").field(goal))
    assert_same_field(q.field(goal), Planner(new, mode="log").field(goal))
    assert np.array_equal(p.field(goal).log_mu, before)  # the old planner is untouched
    back = q.updated(occ)  # changing back restores the factor bit for bit
    assert np.array_equal(back.factor.entries(), p.factor.entries())
    assert np.array_equal(back.factor.EL, p.factor.EL) and np.array_equal(back.factor.isext, p.factor.isext)


def test_threaded_extended_factor_is_bitwise_the_single_threaded_one():
    occ = thin_passages()
    a = SupernodalFactor(~occ, threads=1)
    b = SupernodalFactor(~occ, threads=2)
    assert a.isext.any()
    assert np.array_equal(a.entries(), b.entries()) and np.array_equal(a.EL, b.EL)
    assert np.array_equal(a.isext, b.isext) and int(a.xn.sum()) == int(b.xn.sum())
