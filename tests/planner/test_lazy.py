"""A goal's field solved only where the ascent goes (Planner.lazy_field,
planner._lazy): the same path as the whole field, cell for cell, and the same
values, bit for bit, on every cell it solved; on plain and extended fronts, with
costs and both corner rules, after partial refactorizations, and where the goal
cannot be reached."""

from __future__ import annotations

import numpy as np
import pytest

from mu_service.planner import LazyField, Planner
from mu_service.planner.errors import GoalOccupied
from mu_service.planner.generate import maze, random_obstacles
from mu_service.planner.path import ascend_array


def free_cells(occ: np.ndarray) -> list[tuple[int, int]]:
    return [tuple(map(int, x)) for x in np.argwhere(~occ)]


def check_same(planner: Planner, goal, starts) -> list[LazyField]:
    """Every start's lazy path equals the whole field's, and so do the solved values."""
    whole = planner.field(goal)
    out = []
    for s in starts:
        lf = planner.lazy_field(goal)
        assert isinstance(lf, LazyField)
        cells = lf.ascend(planner.moves, s)
        ref = ascend_array(whole, planner.moves, s)
        if ref is None:
            assert cells is None
        else:
            assert cells is not None and np.array_equal(cells, ref)
        solved = np.isfinite(lf.log_mu)
        assert np.array_equal(lf.log_mu[solved], whole.log_mu[solved])  # bit for bit
        assert solved[goal] and lf.log_mu[goal] == 0.0
        out.append(lf)
    return out


def test_lazy_paths_equal_the_whole_fields_paths_and_solve_a_fraction():
    occ = random_obstacles(160, 160, 0.3, seed=4)
    p = Planner(occ)
    cells = free_cells(occ)
    rng = np.random.default_rng(7)
    for _ in range(4):
        goal = cells[rng.integers(len(cells))]
        starts = [cells[i] for i in rng.integers(len(cells), size=5)]
        for lf in check_same(p, goal, starts):
            assert 0 < lf.fronts_solved < lf.fronts // 4  # a path needs a small part of the tree


def test_unreached_start_and_other_component():
    occ = random_obstacles(90, 90, 0.25, seed=11)
    occ[:, 30] = True  # a wall: a room the goal's field is exactly zero in
    p = Planner(occ)
    left = [c for c in free_cells(occ) if c[1] < 30]
    right = [c for c in free_cells(occ) if c[1] > 30]
    lf = check_same(p, right[len(right) // 2], [left[0], right[0], right[-1]])[0]
    assert lf.log_mu[left[0]] == -np.inf  # solved: an exact zero, as in the whole field
    lf.reach(left[5])
    assert lf.log_mu[left[5]] == -np.inf and p.field(right[len(right) // 2]).log_mu[left[5]] == -np.inf


def test_extended_fronts():
    occ = maze(60, 1, seed=3)  # 1-cell corridors: fronts in extended range, values far below double range
    p = Planner(occ, mode="double")
    assert p.factor.isext.any() and p.factor.exact
    cells = free_cells(occ)
    lfs = check_same(p, cells[0], [cells[-1], cells[len(cells) // 2], cells[len(cells) // 3]])
    assert min(float(lf.log_mu[np.isfinite(lf.log_mu)].min()) for lf in lfs) < -700


@pytest.mark.parametrize("corners", ["allow", "no-squeeze", "forbid"])
def test_costs_and_corner_rules(corners):
    occ = random_obstacles(80, 80, 0.2, seed=2)
    cost = np.zeros(occ.shape, dtype=np.uint8)
    cost[20:60, 20:60] = 180  # an expensive room the paths should go round
    p = Planner(occ, cost=cost, corners=corners)
    cells = free_cells(p.occupied)
    rng = np.random.default_rng(3)
    check_same(p, cells[rng.integers(len(cells))], [cells[i] for i in rng.integers(len(cells), size=4)])


def test_after_partial_refactorizations():
    occ = random_obstacles(120, 120, 0.25, seed=5)
    p = Planner(occ)
    cells = free_cells(occ)
    rng = np.random.default_rng(9)
    goal = cells[0]
    for _ in range(3):
        o = p.occupied.copy()
        r, c = cells[rng.integers(len(cells))]
        o[r:r + 3, c:c + 3] = True
        o[goal] = False
        p = p.updated(o)
        check_same(p, goal, [x for x in (cells[i] for i in rng.integers(len(cells), size=4)) if not o[x]])


def test_not_for_a_factor_without_proof_and_goals_checked():
    occ = random_obstacles(40, 40, 0.2, seed=1)
    assert Planner(occ, mode="log").lazy_field(free_cells(occ)[0]) is None
    with pytest.raises(GoalOccupied):
        Planner(occ).lazy_field(tuple(map(int, np.argwhere(occ)[0])))
    lf = Planner(occ).lazy_field(free_cells(occ)[0])
    with pytest.raises(TypeError):
        lf.ascend(np.zeros(occ.shape, dtype=np.int64), free_cells(occ)[1])
