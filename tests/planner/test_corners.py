"""The corner rule (issue 14): "allow" (the paper's), "no-squeeze" (the default) and
"forbid" (Moving AI's), in the operator, the field, the ascent, components, updates
and ν*."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.sparse.csgraph import connected_components

from mu_service.planner import GridMap, InvalidRequest, NoValidPath, Planner
from mu_service.planner.footprint import components
from mu_service.planner.generate import random_obstacles
from mu_service.planner.metrics import corner_moves
from mu_service.planner.operator import NEIGHBOURS, build_operator, move_mask, paper_system

RULES = ("allow", "no-squeeze", "forbid")
DATA = Path(__file__).resolve().parents[1] / "data" / "movingai"


def step_allowed(occ: np.ndarray, a, b, corners: str) -> bool:
    """The rule written out (independently of operator.move_mask)."""
    (r0, c0), (r1, c1) = a, b
    h, w = occ.shape
    if not (0 <= r1 < h and 0 <= c1 < w) or occ[r1, c1] or max(abs(r1 - r0), abs(c1 - c0)) != 1:
        return False
    if r0 == r1 or c0 == c1 or corners == "allow":
        return True
    sides = [not occ[r1, c0], not occ[r0, c1]]
    return any(sides) if corners == "no-squeeze" else all(sides)


def rule_graph_labels(occ: np.ndarray, corners: str) -> np.ndarray:
    """Component of every free cell in the graph of the rule's allowed steps
    (scipy.sparse.csgraph on the explicit edge list), -1 on blocked cells."""
    h, w = occ.shape
    idx = -np.ones((h, w), dtype=np.int64)
    idx[~occ] = np.arange(int((~occ).sum()))
    src, dst = [], []
    for r, c in np.argwhere(~occ):
        for dr, dc in NEIGHBOURS:
            if step_allowed(occ, (r, c), (r + dr, c + dc), corners):
                src.append(idx[r, c])
                dst.append(idx[r + dr, c + dc])
    n = int((~occ).sum())
    g = sp.coo_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    out = -np.ones((h, w), dtype=np.int64)
    out[~occ] = lab
    return out


def same_partition(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> bool:
    """Two labelings of the cells of ``mask`` define the same components."""
    pairs = set(zip(a[mask].tolist(), b[mask].tolist()))
    return len(pairs) == len(set(a[mask].tolist())) == len(set(b[mask].tolist()))


# ------------------------------------------------------------- reproducers

def test_two_diagonal_cells_between_blocked_ones():
    g = GridMap.from_ascii(".@\n@.")
    assert Planner(g, corners="allow").plan((0, 0), (1, 1)).cells == [(0, 0), (1, 1)]
    for corners in ("no-squeeze", "forbid"):
        with pytest.raises(NoValidPath, match=r"\(0, 0\) is not connected"):
            Planner(g, corners=corners).plan((0, 0), (1, 1))
    with pytest.raises(NoValidPath):
        Planner(g).plan((0, 0), (1, 1))  # the default is "no-squeeze"


DIAMOND = """
    ...........
    .....#.....
    ....#.#....
    ...#...#...
    ..#.....#..
    ...#...#...
    ....#.#....
    .....#.....
    ...........
"""


def test_diamond_room_closed_by_diagonal_walls():
    occ = GridMap.from_ascii(DIAMOND).occupied
    inside, outside = (4, 5), (0, 0)
    f = Planner(occ, corners="allow").field(outside)
    assert np.isfinite(f.log_mu[inside])  # the paper's model leaks through the wall
    plan = Planner(occ, corners="allow").plan(inside, outside)
    assert corner_moves(plan.cells, occ)[0] >= 1
    for corners in ("no-squeeze", "forbid"):
        p = Planner(occ, corners=corners)
        f = p.field(outside)
        room = np.zeros_like(occ)
        room[2:7, 3:8] = True
        room &= ~occ
        room[2, 3] = room[2, 7] = room[6, 3] = room[6, 7] = False
        room[3, 3] = room[3, 7] = room[5, 3] = room[5, 7] = False
        room[2, 4] = room[2, 6] = room[6, 4] = room[6, 6] = False
        assert room.sum() == 13
        assert np.all(f.log_mu[room] == -np.inf), corners
        assert np.all(np.isfinite(f.log_mu[~occ & ~room]))
        with pytest.raises(NoValidPath):
            p.plan(inside, outside, field=f)
        # and a goal inside the room is reached from every cell of the room only
        g = p.field(inside)
        assert np.array_equal(np.isfinite(g.log_mu), room)


ISLAND = """
    ..........
    .######...
    .#....#...
    .#....#...
    .#...#....
    .#####....
    ..........
"""


def test_island_joined_only_through_a_diagonal_gap():
    # the walled island's only link to the rest is the squeeze (3, 5) -> (4, 6)
    # between the blocked cells (3, 6) and (4, 5)
    occ = GridMap.from_ascii(ISLAND).occupied
    start, goal = (2, 2), (6, 9)
    plan = Planner(occ, corners="allow").plan(start, goal)
    assert ((3, 5), (4, 6)) in set(zip(plan.cells, plan.cells[1:]))
    assert corner_moves(plan.cells, occ) == (1, 0) or corner_moves(plan.cells, occ)[0] == 1
    for corners in ("no-squeeze", "forbid"):
        p = Planner(occ, corners=corners)
        with pytest.raises(NoValidPath):
            p.plan(start, goal)
        island = p.field(start).log_mu
        assert np.isfinite(island).sum() == 4 * 3 - 1  # rows 2-4, cols 2-5, minus (4, 5)


def test_archipelago_style_island_from_moving_ai():
    # Berlin_1_256 (tests/data): 9 components 8-connected, 10 4-connected: one
    # region is joined to another only through diagonal gaps
    grid = GridMap.load(DATA / "Berlin_1_256.map")
    occ = grid.occupied
    eight, n8 = ndimage.label(~occ, structure=np.ones((3, 3), bool))
    four, n4 = ndimage.label(~occ)
    assert n4 > n8  # there are islands joined only through diagonal gaps
    p = Planner(grid)
    # pick a cell of a 4-component that shares its 8-component with a bigger one
    sizes = np.bincount(four.ravel())
    for lab in range(1, n4 + 1):
        cells = np.argwhere(four == lab)
        other = np.argwhere((eight == eight[tuple(cells[0])]) & (four != lab) & ~occ)
        if len(other):
            break
    else:  # pragma: no cover - the assertion above guarantees one
        raise AssertionError
    s, g = tuple(map(int, cells[0])), tuple(map(int, other[0]))
    assert sizes[lab] > 0
    Planner(grid, corners="allow").plan(s, g)  # joined through the gap in the paper's model
    with pytest.raises(NoValidPath):
        p.plan(s, g)


# --------------------------------------------------------- the operator

@pytest.mark.parametrize("corners", RULES)
def test_move_mask_and_operator_match_the_rule_written_out(corners):
    occ = random_obstacles(17, 23, 0.35, seed=3)
    mv = move_mask(~occ, corners)
    for r in range(occ.shape[0]):
        for c in range(occ.shape[1]):
            for d, (dr, dc) in enumerate(NEIGHBOURS):
                want = (not occ[r, c]) and step_allowed(occ, (r, c), (r + dr, c + dc), corners)
                assert bool((mv[r, c] >> d) & 1) == want
    A, idx = build_operator(~occ, moves=mv)
    assert (A != A.T).nnz == 0
    # the dense reference's operator I - Pi, the goal row aside, is A's
    goal = tuple(map(int, np.argwhere(~occ)[0]))
    Pi, _, _ = paper_system(~occ, goal, corners=corners)
    D = np.eye(len(Pi)) - Pi
    gi = idx[goal]
    keep = np.arange(len(Pi)) != gi
    np.testing.assert_array_equal(D[np.ix_(keep, keep)], A.toarray()[np.ix_(keep, keep)])


def test_unknown_corner_rule_rejected():
    with pytest.raises(InvalidRequest, match="corner rule"):
        Planner(np.zeros((3, 3), bool), corners="squeeze")
    with pytest.raises(ValueError, match="corner rule"):
        move_mask(np.ones((3, 3), bool), "none")


@pytest.mark.parametrize("corners", RULES)
def test_log_and_scalar_factors_follow_the_rule(corners):
    occ = random_obstacles(20, 25, 0.3, seed=8)
    goal = tuple(map(int, np.argwhere(~occ)[5]))
    ref = Planner(occ, corners=corners).field(goal)
    for mode in ("log", "scalar"):
        f = Planner(occ, corners=corners, mode=mode).field(goal)
        assert np.array_equal(np.isfinite(f.log_mu), np.isfinite(ref.log_mu))
        fin = np.isfinite(ref.log_mu)
        np.testing.assert_allclose(f.log_mu[fin], ref.log_mu[fin], rtol=1e-11, atol=1e-11)
        assert f.residual < 1e-11


# ---------------------------------------------------- components (property)

@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(h=st.integers(2, 9), w=st.integers(2, 9), density=st.floats(0.1, 0.6), seed=st.integers(0, 10**6),
       corners=st.sampled_from(RULES))
def test_planner_components_are_the_rule_graphs_components(h, w, density, seed, corners):
    occ = np.random.default_rng(seed).random((h, w)) < density
    if occ.all():
        return
    ref = rule_graph_labels(occ, corners)
    free = ~occ
    # scipy.ndimage labels of the same graph: 8-connected for "allow", else 4-connected
    assert same_partition(ref, components(free, corners), free)
    nd, _ = ndimage.label(free, structure=np.ones((3, 3), bool) if corners == "allow" else None)
    assert same_partition(ref, nd, free)
    p = Planner(occ, corners=corners)
    for g in np.argwhere(free)[:: max(1, int(free.sum()) // 4)]:
        g = tuple(map(int, g))
        f = p.field(g)
        assert np.array_equal(np.isfinite(f.log_mu), ref == ref[g]), (corners, g)
        for s in np.argwhere(free):
            s = tuple(map(int, s))
            if ref[s] == ref[g]:
                plan = p.plan(s, g, field=f)
                assert all(step_allowed(occ, a, b, corners) for a, b in zip(plan.cells, plan.cells[1:]))
                assert plan.cells[-1] == g
            else:
                with pytest.raises(NoValidPath):
                    p.plan(s, g, field=f)


# --------------------------------------------------------------- updates

@pytest.mark.parametrize("corners", RULES)
def test_updates_equal_a_fresh_planner_under_each_rule(corners):
    occ = random_obstacles(48, 56, 0.3, seed=11)
    p = Planner(occ, corners=corners)
    rng = np.random.default_rng(2)
    free = np.argwhere(~occ)
    goal = tuple(map(int, free[len(free) // 2]))
    cur = occ.copy()
    for step in range(4):
        new = cur.copy()
        # a handful of flips, some of them corner cells of diagonal pairs
        for r, c in rng.integers(1, (47, 55), size=(6, 2)):
            if (r, c) != goal:
                new[r, c] = ~new[r, c]
        q = p.updated(new)
        assert q.corners == corners
        fresh = Planner(new, corners=corners)
        assert np.array_equal(q.moves, fresh.moves)
        a, b = q.field(goal), fresh.field(goal)
        fa = np.isfinite(a.log_mu)
        assert np.array_equal(fa, np.isfinite(b.log_mu))
        np.testing.assert_allclose(a.log_mu[fa], b.log_mu[fa], rtol=1e-11, atol=1e-11)
        assert a.residual < 1e-11
        p, cur = q, new


def test_update_opening_a_corner_cell_reconnects_under_no_squeeze():
    occ = GridMap.from_ascii(DIAMOND).occupied.copy()
    p = Planner(occ)
    with pytest.raises(NoValidPath):
        p.plan((4, 5), (0, 0))
    # freeing a wall cell of the diamond opens a 4-connected way out
    new = occ.copy()
    new[2, 4] = False
    q = p.updated(new)
    plan = q.plan((4, 5), (0, 0))
    assert plan.cells[-1] == (0, 0)
    assert corner_moves(plan.cells, new)[0] == 0
    np.testing.assert_allclose(q.field((0, 0)).log_mu[~new], Planner(new).field((0, 0)).log_mu[~new],
                               rtol=1e-11, atol=1e-11)


# ------------------------------------------------------------------- ν*

@pytest.mark.parametrize("corners", RULES)
def test_nustar_follows_the_corner_rule(corners):
    from mu_service.planner.nustar import nustar_plan

    occ = GridMap.from_ascii(DIAMOND).occupied
    inside, outside = (4, 5), (0, 0)
    res = nustar_plan(occ, inside, outside, theta=1e-3, corners=corners)
    if corners == "allow":
        assert res.success and corner_moves(res.cells, occ)[0] >= 1
    else:
        assert not res.success and "corner rule" in res.reason
    # an open map with a lone wall: a path exists under every rule, and obeys it
    occ2 = random_obstacles(12, 12, 0.25, seed=4)
    lab = components(~occ2, corners)
    free = np.argwhere(~occ2)
    g = tuple(map(int, free[-1]))
    s = tuple(map(int, next(c for c in free if lab[tuple(c)] == lab[g] and tuple(c) != g)))
    res = nustar_plan(occ2, s, g, theta=1e-3, corners=corners)
    assert res.success, res.reason
    assert all(step_allowed(occ2, a, b, corners) for a, b in zip(res.cells, res.cells[1:]))


# ----------------------------------------------------------- Moving AI rule

def test_forbid_never_cuts_a_corner_on_moving_ai_maps():
    for name in ("room-32-32-4.map", "random-32-32-20.map", "maze-32-32-2.map"):
        grid = GridMap.load(DATA / name)
        p = Planner(grid, corners="forbid")
        q = Planner(grid)
        free = np.argwhere(grid.free)
        rng = np.random.default_rng(1)
        goal = tuple(map(int, free[len(free) // 2]))
        f, fq = p.field(goal), q.field(goal)
        for s in free[rng.choice(len(free), 40, replace=False)]:
            s = tuple(map(int, s))
            if np.isfinite(f.log_mu[s]):
                assert corner_moves(p.plan(s, goal, field=f).cells, grid.occupied) == (0, 0)
            if np.isfinite(fq.log_mu[s]):
                assert corner_moves(q.plan(s, goal, field=fq).cells, grid.occupied)[0] == 0
