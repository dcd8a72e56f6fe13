"""Both cores on the top fronts (issue 13, item 4): a tiled front's tile work shared
between the calling thread and a helper thread gives bitwise the factor of one thread
per front.

The maps are the extended-factor tests' (a 201 x 201 maze with 1-cell corridors: lossy
tiles, exact recomputations, exceptions; a random map with the corner rule and costs),
with every front tiled in small tiles and every top front of 64 variables or more shared,
so that the shared path meets every kind of tile."""

from __future__ import annotations

import numpy as np
import pytest

from mu_service.planner import Planner
from mu_service.planner.generate import maze, random_obstacles
from mu_service.planner.operator import move_mask
from mu_service.planner.supernodal import SupernodalFactor


def snapshot(f: SupernodalFactor) -> list[np.ndarray]:
    """Everything a factorization computes: entries, tile exponents, exceptions per node."""
    out = [f.entries(), f.EL.copy(), f.EU.copy(), f.isext.copy(), f.xn.copy(), f.xu.copy()]
    for j in np.flatnonzero(f.xn):
        B, s, n = int(f.xbuf[j]), int(f.xs[j]), int(f.xn[j])
        out += [np.asarray(f.KB[B])[s:s + n].copy(), np.asarray(f.MB[B])[s:s + n].copy(),
                np.asarray(f.EB[B])[s:s + n].copy()]
    return out


def assert_bitwise(a: SupernodalFactor, b: SupernodalFactor) -> None:
    sa, sb = snapshot(a), snapshot(b)
    assert len(sa) == len(sb)
    for x, y in zip(sa, sb):
        assert x.dtype == y.dtype and np.array_equal(x, y)


def maze_case() -> dict:
    return dict(free=~maze(100, 1, seed=3))


def costs_case() -> dict:
    occ = random_obstacles(90, 110, 0.3, seed=21)
    level = np.random.default_rng(3).integers(0, 4, occ.shape).astype(np.uint8)
    return dict(free=~occ, moves=move_mask(~occ, "no-squeeze"), level=level, dlut=1.0 + 0.05 * np.arange(256))


@pytest.fixture
def share_small_fronts(monkeypatch):
    """Share every top front of 64 variables or more; returns a switch to turn sharing off."""
    monkeypatch.setattr(SupernodalFactor, "PARALLEL_MIN", 64)

    def off() -> None:
        monkeypatch.setattr(SupernodalFactor, "PARALLEL_MIN", 1 << 62)

    return off


@pytest.mark.parametrize("case", [maze_case, costs_case])
def test_shared_top_fronts_give_bitwise_the_one_thread_factor(case, share_small_fronts):
    kw = case()
    shared = SupernodalFactor(threads=2, tile=16, _force_ext=1, **kw)
    assert shared.shared_fronts > 0 and shared.exact
    share_small_fronts()
    alone = SupernodalFactor(threads=2, tile=16, _force_ext=1, **kw)
    single = SupernodalFactor(threads=1, tile=16, _force_ext=1, **kw)
    assert alone.shared_fronts == 0 and single.shared_fronts == 0
    assert_bitwise(shared, alone)
    assert_bitwise(shared, single)
    if "moves" not in kw:  # the maze: the shared fronts met lossy tiles and exact recomputations
        assert shared.ext_stats[0] > 0 and shared.ext_stats[1] > 0 and shared.ext_stats[2] > 0
        assert shared.isext.any()
    assert np.array_equal(shared.ext_stats, alone.ext_stats)


def test_shared_fronts_in_a_partial_refactorization_are_bitwise_too(share_small_fronts):
    free = ~maze(100, 1, seed=3)
    new = free.copy()
    rng = np.random.default_rng(4)
    walls = np.argwhere(~free[1:-1, 1:-1]) + 1
    rows, cols = walls[rng.choice(len(walls), 6, replace=False)].T
    new[rows, cols] = True  # open six walls
    a = SupernodalFactor(free, threads=2, tile=16, _force_ext=1)
    qa = a.updated(new, rows, cols)
    assert qa.shared_fronts > 0
    share_small_fronts()
    b = SupernodalFactor(free, threads=2, tile=16, _force_ext=1)
    qb = b.updated(new, rows, cols)
    assert qb.shared_fronts == 0
    assert_bitwise(qa, qb)
    assert_bitwise(qa, SupernodalFactor(new, tree=a.tree, threads=1, tile=16, _force_ext=1))  # = a fresh one


def test_fields_of_a_planner_with_shared_fronts_certify(monkeypatch, share_small_fronts):
    monkeypatch.setattr(SupernodalFactor, "TILED_MIN", 64)  # tile the planner's own top fronts
    monkeypatch.setattr(SupernodalFactor, "TILE", 24)
    occ = maze(100, 1, seed=3)
    p = Planner(occ, mode="double")
    assert p.factor.shared_fronts > 0 and p.factor.exact
    ref = Planner(occ, mode="log")
    free = [tuple(map(int, x)) for x in np.argwhere(~occ)]
    for goal in (free[0], free[len(free) // 2], [free[5], free[-7]]):
        f = p.field(goal)
        assert f.residual < 1e-9
        g = ref.field(goal)
        fin = np.isfinite(g.log_mu)
        assert np.array_equal(np.isfinite(f.log_mu), fin)
        np.testing.assert_allclose(f.log_mu[fin], g.log_mu[fin], rtol=0, atol=1e-11 * np.abs(g.log_mu[fin]).max())
    assert p.verify() == "double"



@pytest.mark.parametrize("occ", [maze(100, 1, seed=3), random_obstacles(180, 150, 0.25, seed=4)],
                         ids=["maze", "random"])
def test_the_two_thread_back_substitution_is_bitwise_the_one_thread_one(occ: np.ndarray,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Large maps split the back substitution below the top fronts between two threads
    (SupernodalFactor.PARALLEL_SOLVE); forced here on small maps: the same fields, bit
    for bit, single goals and goal sets, extended fronts included (the maze)."""
    p = Planner(occ, mode="double")
    free = np.argwhere(~occ)
    goals = [tuple(free[0]), tuple(free[len(free) // 2]), [tuple(free[3]), tuple(free[-4])]]
    serial = [p.field(g) for g in goals]
    monkeypatch.setattr(SupernodalFactor, "PARALLEL_SOLVE", 0)
    for g, ref in zip(goals, serial):
        f = p.field(g)
        assert np.array_equal(f.log_mu, ref.log_mu) and f.residual == ref.residual
    top, mid = p.factor._split
    assert 0 < mid < top < len(p.factor.node_ptr) - 1  # both halves and the top are non-empty
