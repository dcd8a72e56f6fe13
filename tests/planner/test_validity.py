"""Path validity (issue 14, Nav2 IsPathValid style) against hand-built cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mu_service.planner import GridMap, InvalidRequest, Planner
from mu_service.planner.generate import random_obstacles
from mu_service.planner.smooth import smooth_path
from mu_service.planner.validity import _traverse, check_path

ROOM = GridMap.from_ascii("""
    ........
    .#......
    ..#.....
    ........
    ........
""")


def test_a_free_cell_path_is_valid_and_reports_no_cost():
    r = check_path([(0, 0), (0, 1), (0, 2), (1, 3)], ROOM.occupied)
    assert r.valid and r.invalid == [] and r.max_cost_met == 0 and r.reason == ""


def test_the_invalid_index_is_the_blocked_pose():
    r = check_path([(0, 0), (1, 0), (1, 1), (2, 1), (3, 1)], ROOM.occupied)
    assert not r.valid and r.invalid == [2] and r.max_cost_met == 254
    assert "pose 2 [1, 1]" in r.reason and "blocked" in r.reason


def test_steps_jumps_and_the_corner_rule():
    # (1, 2) -> (2, 1) squeezes between (1, 1) and (2, 2)
    path = [(0, 2), (1, 2), (2, 1), (3, 1)]
    assert check_path(path, ROOM.occupied, corners="allow").valid
    for corners in ("no-squeeze", "forbid"):
        r = check_path(path, ROOM.occupied, corners=corners)
        assert r.invalid == [2] and "corner rule" in r.reason
    # (0, 0) -> (1, ... ) cutting the corner of (1, 1): fine under no-squeeze, not forbid
    cut = [(0, 1), (1, 2)]  # sides (1, 1) blocked and (0, 2) free
    assert check_path(cut, ROOM.occupied).valid
    assert check_path(cut, ROOM.occupied, corners="forbid").invalid == [1]
    r = check_path([(0, 0), (0, 3)], ROOM.occupied)
    assert r.invalid == [1] and "not to an 8-neighbour" in r.reason


def test_outside_poses_are_invalid():
    r = check_path([(0, 0), (-1, 0), (0, 0), (4, 8)], ROOM.occupied)
    assert r.invalid == [1, 3] and "outside" in r.reason and r.max_cost_met == 254


def test_max_cost():
    cost = np.zeros(ROOM.shape, np.uint8)
    cost[3, 2] = 100
    cost[3, 3] = 200
    g = GridMap(ROOM.occupied, cost=cost)
    path = [(3, 0), (3, 1), (3, 2), (3, 3), (3, 4)]
    r = check_path(path, g.occupied, cost=g.cost)
    assert r.valid and r.max_cost_met == 200  # the default 254 only flags blocked cells
    r = check_path(path, g.occupied, cost=g.cost, max_cost=200)
    assert r.invalid == [3] and "cost" in r.reason and r.max_cost_met == 200
    r = check_path(path, g.occupied, cost=g.cost, max_cost=100)
    assert r.invalid == [2, 3]
    with pytest.raises(InvalidRequest, match="max_cost"):
        check_path(path, g.occupied, max_cost=256)


def test_unknown_cells():
    cost = np.zeros(ROOM.shape, np.uint8)
    cost[4, 4] = 255
    blocked = GridMap(ROOM.occupied, cost=cost)                       # unknown blocked
    free = GridMap(ROOM.occupied, cost=cost, unknown_as_free=True)    # unknown planned as free
    path = [(4, 3), (4, 4), (4, 5)]
    # None (default): as the map plans them
    r = check_path(path, blocked.occupied, cost=blocked.cost)
    assert r.invalid == [1] and "unknown" in r.reason and r.max_cost_met == 255
    assert check_path(path, free.occupied, cost=free.cost, unknown_as_free=True).valid
    # True: always obstacles; False: never (Nav2's default)
    assert check_path(path, free.occupied, cost=free.cost, unknown_as_free=True,
                      consider_unknown_as_obstacle=True).invalid == [1]
    assert check_path(path, blocked.occupied, cost=blocked.cost, consider_unknown_as_obstacle=False).valid
    # without a cost layer, the map file's unknown mask says which cells are unknown
    unknown = np.zeros(ROOM.shape, bool)
    unknown[4, 4] = True
    occ = ROOM.occupied | unknown
    assert check_path(path, occ, unknown=unknown).invalid == [1]
    assert check_path(path, occ, unknown=unknown, consider_unknown_as_obstacle=False).valid
    # an unknown cell counted as free is still no costly cell for max_cost
    assert check_path(path, blocked.occupied, cost=blocked.cost, consider_unknown_as_obstacle=False,
                      max_cost=200).valid


def test_robot_radius():
    occ = np.zeros((9, 9), bool)
    occ[4, 4] = True
    path = [(2, 2), (2, 3), (3, 3), (3, 2)]  # (3, 3) is sqrt(2) from the obstacle
    assert check_path(path, occ, radius_cells=1.0).valid
    r = check_path(path, occ, radius_cells=1.5)
    assert r.invalid == [2] and "robot radius" in r.reason
    # the border counts, as for footprints
    assert check_path([(0, 4)], np.zeros((9, 9), bool), radius_cells=1.0).invalid == [0]


def test_continuous_paths_check_the_cells_each_segment_meets():
    occ = ROOM.occupied
    # straight along row 0: free
    assert check_path([(0.0, 0.0), (0.0, 7.0)], occ, continuous=True).valid
    # through (2, 2)
    r = check_path([(2.0, 0.0), (2.0, 7.0)], occ, continuous=True)
    assert r.invalid == [1]
    # a segment along the edge between row 0 and the blocked (1, 1) meets it
    assert check_path([(0.5, 0.0), (0.5, 3.0)], occ, continuous=True).invalid == [1]
    # diagonally through the corner point between (1, 1) and (2, 2) (a squeeze)
    sq = [(1.0, 2.0), (2.0, 1.0)]
    assert check_path(sq, occ, continuous=True, corners="allow").valid
    assert check_path(sq, occ, continuous=True).invalid == [1]
    # past the corner of one blocked cell: only forbid objects
    cut = [(0.0, 1.0), (1.0, 2.0)]
    assert check_path(cut, occ, continuous=True).valid
    assert check_path(cut, occ, continuous=True, corners="forbid").invalid == [1]


@settings(max_examples=200, deadline=None)
@given(st.floats(-1.5, 6.5), st.floats(-1.5, 8.5), st.floats(-1.5, 6.5), st.floats(-1.5, 8.5),
       st.sampled_from(["allow", "no-squeeze", "forbid"]), st.booleans())
def test_the_compiled_traversal_matches_the_reference(y0, x0, y1, x1, corners, snap):
    if snap:  # exact grid points and corners, the hard cases
        y0, x0, y1, x1 = (round(v * 2) / 2 for v in (y0, x0, y1, x1))
    occ = ROOM.occupied
    h, w = occ.shape
    cells, crossings = _traverse((y0, x0), (y1, x1))
    bad = any(not (0 <= r < h and 0 <= c < w) or occ[r, c] for r, c in cells)
    for (ra, ca), (rb, cb) in crossings:
        sa = not (0 <= ra < h and 0 <= ca < w) or occ[ra, ca]
        sb = not (0 <= rb < h and 0 <= cb < w) or occ[rb, cb]
        if corners != "allow" and ((sa and sb) if corners == "no-squeeze" else (sa or sb)):
            bad = True
    p0_bad = any(not (0 <= r < h and 0 <= c < w) or occ[r, c] for r, c in _traverse((y0, x0), (y0, x0))[0])
    got = check_path([(y0, x0), (y1, x1)], occ, continuous=True, corners=corners)
    assert (1 in got.invalid) == bad
    assert (0 in got.invalid) == p0_bad


@pytest.mark.parametrize("corners", ["allow", "no-squeeze", "forbid"])
def test_planned_paths_are_valid_and_a_blocked_cell_invalidates_them(corners):
    occ = random_obstacles(40, 50, 0.25, seed=6)
    p = Planner(occ, corners=corners)
    free = np.argwhere(~occ)
    goal = tuple(map(int, free[-1]))
    f = p.field(goal)
    for s in free[:: len(free) // 15]:
        s = tuple(map(int, s))
        if not np.isfinite(f.log_mu[s]):
            continue
        plan = p.plan(s, goal, field=f)
        assert check_path(plan.cells, occ, corners=corners).valid
        pts = smooth_path(f, p.free, plan.cells, moves=p.moves)
        assert check_path(pts, occ, corners=corners, continuous=True).valid
        if len(plan.cells) > 4:
            mid = plan.cells[len(plan.cells) // 2]
            occ2 = occ.copy()
            occ2[mid] = True
            r = check_path(plan.cells, occ2, corners=corners)
            assert len(plan.cells) // 2 in r.invalid


def test_a_path_of_far_jumps_is_refused_before_any_work():
    occ = np.zeros((50, 60), bool)
    jumps = [(0.0, 0.0), (49.0, 59.0)] * 300
    with pytest.raises(InvalidRequest, match="grid lines"):
        check_path(jumps, occ, continuous=True)
    # a dense path across the map is fine
    line = [(t * 49 / 500, t * 59 / 500) for t in range(501)]
    assert check_path(line, occ, continuous=True).valid
