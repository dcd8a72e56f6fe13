"""What a map update reuses from the old planner (issue 13, update latency): the
symbolic analysis redone only on the affected nodes, and the solve scratch handed
from the old planner to the new one.  Each must give exactly what a fresh
computation gives."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from mu_service.planner import Planner
from mu_service.planner._symbolic import _symbolic, _tiles
from mu_service.planner.generate import maze, random_obstacles
from mu_service.planner.operator import CORNER_RULES, move_mask
from mu_service.planner.supernodal import SupernodalFactor, TreeOutgrown


def _flip(occ: np.ndarray, rng: np.random.Generator, k: int) -> np.ndarray:
    new = occ.copy()
    h, w = occ.shape
    r, c = rng.integers(0, h, k), rng.integers(0, w, k)
    new[r, c] = ~new[r, c]
    return new


@pytest.mark.parametrize("corners", CORNER_RULES)
def test_symbolic_update_equals_a_full_symbolic_analysis(corners: str) -> None:
    rng = np.random.default_rng(len(corners))
    maps = [random_obstacles(int(rng.integers(20, 70)), int(rng.integers(20, 70)), float(rng.uniform(0.05, 0.45)),
                             seed=s) for s in range(6)] + [maze(15, 1, seed=1), maze(12, 2, seed=2)]
    checked = 0
    for occ in maps:
        f = SupernodalFactor(~occ, moves=move_mask(~occ, corners), tile=7)  # many tiles per front
        for k in (1, 5, 25):
            new = _flip(occ, rng, k)
            if not (~new).any():
                continue
            diff = np.argwhere(new != occ)
            mv = move_mask(~new, corners)
            try:
                g = f.updated(~new, diff[:, 0], diff[:, 1], moves=mv)
            except TreeOutgrown:
                continue
            t = f.tree
            ref = _symbolic(~new, mv, t.box, t.kind, t.line, t.parent)
            got = (g.node_ptr, g.cells, g.ring_ptr, g.ring, g.child_ptr, g.child, g.sub, g.L_off, g.cpos)
            for a, b in zip(ref, got):
                assert a.dtype == b.dtype and np.array_equal(a, b)
            ref_t = _tiles(ref[0], ref[1], ref[2], ref[3], occ.shape[1], 7, g.JUMP)
            for a, b in zip(ref_t, (g.tile_ptr, g.tbs, g.ntk)):
                assert a.dtype == b.dtype and np.array_equal(a, b)
            assert np.array_equal(g.rpos, g.cpos[g.ring])
            # and the factor on it is the fresh one on the same tree, bit for bit
            fresh = SupernodalFactor(~new, moves=mv, tree=t, tile=7)
            assert np.array_equal(g.entries(), fresh.entries())
            checked += 1
    assert checked >= 12


def _goal_and_closures(occ: np.ndarray, goal: tuple[int, int], log_mu: np.ndarray, k: int) -> np.ndarray:
    """Close k free cells where the goal's field is finite (u > 0 in the scratch)."""
    cand = np.argwhere(np.isfinite(log_mu) & ~occ)
    cand = cand[np.any(cand != goal, axis=1)]
    pick = cand[np.linspace(0, len(cand) - 1, k).astype(int)]
    new = occ.copy()
    new[pick[:, 0], pick[:, 1]] = True
    return new


def test_an_updated_planner_takes_the_old_planners_solve_scratch_and_equals_a_fresh_planner() -> None:
    occ = random_obstacles(96, 96, 0.2, seed=5)
    occ[48, 48] = False
    goal = (48, 48)
    p = Planner(occ)
    before = p.field(goal)
    (scratch,) = p._upads  # one solve: one scratch
    new = _goal_and_closures(occ, goal, before.log_mu, 20)
    new[10:14, 10:14] = False  # and open a few cells
    q = p.updated(new)
    assert p._upads == [] and len(q._upads) == 1 and q._upads[0] is scratch  # handed over, not shared
    closed = np.argwhere(new & ~occ)
    assert not scratch[0][closed[:, 0] + 1, closed[:, 1] + 1].any()  # blocked cells are 0 again
    f = q.field(goal)
    ref = Planner(new).field(goal)
    assert np.array_equal(np.isfinite(f.log_mu), np.isfinite(ref.log_mu))
    fin = np.isfinite(ref.log_mu)
    np.testing.assert_allclose(f.log_mu[fin], ref.log_mu[fin], rtol=0, atol=1e-11)
    assert f.residual <= 1e-9
    assert q._upads[0] is scratch
    # the old planner still answers, with a scratch of its own
    again = p.field(goal)
    assert np.array_equal(again.log_mu, before.log_mu) and again.residual == before.residual
    assert len(p._upads) == 1 and p._upads[0] is not scratch


def test_the_old_planner_keeps_serving_while_updates_take_its_scratch() -> None:
    occ = random_obstacles(64, 64, 0.25, seed=2)
    occ[32, 32] = False
    goal = (32, 32)
    p = Planner(occ)
    ref = p.field(goal).log_mu.copy()
    stop = threading.Event()
    bad: list[str] = []

    def serve() -> None:
        while not stop.is_set():
            f = p.field(goal)
            if not np.array_equal(f.log_mu, ref):
                bad.append("old planner's field changed")

    th = threading.Thread(target=serve)
    th.start()
    try:
        rng = np.random.default_rng(3)
        for _ in range(12):
            new = _goal_and_closures(occ, goal, ref, int(rng.integers(1, 20)))
            q = p.updated(new)
            f = q.field(goal)
            fresh = Planner(new).field(goal)
            fin = np.isfinite(fresh.log_mu)
            assert np.array_equal(np.isfinite(f.log_mu), fin)
            np.testing.assert_allclose(f.log_mu[fin], fresh.log_mu[fin], rtol=0, atol=1e-11)
    finally:
        stop.set()
        th.join()
    assert not bad


def test_the_source_index_without_the_index_grid() -> None:
    occ = random_obstacles(37, 53, 0.3, seed=1)
    p = Planner(occ)
    idx = p.index
    for r, c in np.argwhere(~occ):
        assert p._free_index(int(r), int(c)) == idx[r, c]
