"""Robot footprints (inflation), goal tolerance, and smooth paths."""

from __future__ import annotations

import numpy as np
import pytest

from mu_service.planner import GoalOccupied, GridMap, InvalidRequest, NoValidPath, Planner, StartOccupied
from mu_service.planner.footprint import (
    check_not_inflated,
    components,
    inflate,
    radius_to_cells,
    resolve_goal,
)
from mu_service.planner.generate import maze, random_obstacles
from mu_service.planner.smooth import path_length, smooth_path, total_turning


def test_inflation_is_euclidean_and_border_counts():
    occ = np.zeros((9, 9), dtype=bool)
    occ[4, 4] = True
    inf = inflate(occ, 1.5)
    # cells within 1.5 of (4,4): the 3x3 block (diagonal distance sqrt 2)
    expect = np.zeros_like(occ)
    expect[3:6, 3:6] = True
    # border: distance 1 from the outside ring
    expect[0, :] = expect[-1, :] = expect[:, 0] = expect[:, -1] = True
    assert np.array_equal(inf, expect)
    assert np.array_equal(inflate(occ, 0.0), occ)


def test_radius_validation():
    assert radius_to_cells(0.25, 0.05) == pytest.approx(5.0)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(InvalidRequest, match="radius"):
            radius_to_cells(bad, 0.05)


def test_inflated_start_error_names_inflation():
    occ = np.zeros((10, 10), dtype=bool)
    occ[5, 5] = True
    inf = inflate(occ, 1.0)
    with pytest.raises(StartOccupied, match="inflation"):
        check_not_inflated(occ, inf, (5, 6), "start", 0.05)
    with pytest.raises(GoalOccupied, match="robot radius 0.05 m"):
        check_not_inflated(occ, inf, (4, 5), "goal", 0.05)
    check_not_inflated(occ, inf, (2, 2), "start", 0.05)  # free and not inflated


def test_inflated_planner_keeps_clearance():
    grid = GridMap.load(__import__("pathlib").Path(__file__).resolve().parents[2] / "maps" / "scattered.png")
    radius = 1.5
    occ_inf = inflate(grid.occupied, radius)
    p = Planner(occ_inf)
    free = np.argwhere(~occ_inf)
    plan = p.plan(tuple(map(int, free[0])), tuple(map(int, free[-1])))
    from mu_service.planner import obstacle_distance

    d = obstacle_distance(grid.occupied)
    assert min(d[r, c] for r, c in plan.cells) > radius


def test_goal_tolerance_picks_nearest_reachable_free_cell():
    occ = np.zeros((7, 11), dtype=bool)
    occ[:, 5] = True          # a wall splits the map
    occ[3, 7] = True          # the requested goal is blocked
    free = ~occ
    lab = components(free)
    # nearest free cells to (3,7) within 1: (2,7),(4,7),(3,6),(3,8); ties -> lowest (row, col)
    assert resolve_goal(free, lab, (0, 10), (3, 7), 1.0) == (2, 7)
    # from the other side of the wall nothing is reachable within 1.5 ...
    with pytest.raises(GoalOccupied, match="tolerance"):
        resolve_goal(free, lab, (0, 0), (3, 7), 1.5)
    # ... but (3,4) is, 3 cells away
    assert resolve_goal(free, lab, (0, 0), (3, 7), 3.0) == (3, 4)
    # a free goal is kept; no tolerance on a blocked goal is GOAL_OCCUPIED
    assert resolve_goal(free, lab, (0, 0), (1, 1), 0.0) == (1, 1)
    with pytest.raises(GoalOccupied):
        resolve_goal(free, lab, (0, 0), (3, 7), 0.0)


def _segments_free(free, pts, corners="no-squeeze"):
    h, w = free.shape
    for (y0, x0), (y1, x1) in zip(pts, pts[1:]):
        ends_on_centres = all(float(v).is_integer() for v in (y0, x0, y1, x1))
        if ends_on_centres and max(abs(y1 - y0), abs(x1 - x0)) == 1:
            # a discrete 8-connected move between free cell centres, allowed by the rule
            r0, c0, r1, c1 = int(y0), int(x0), int(y1), int(x1)
            assert free[r0, c0] and free[r1, c1]
            if r0 != r1 and c0 != c1 and corners != "allow":
                sides = [free[r1, c0], free[r0, c1]]
                assert (any(sides) if corners == "no-squeeze" else all(sides)), \
                    f"smooth path steps {(r0, c0)}->{(r1, c1)} against the corner rule {corners!r}"
            continue
        for t in np.linspace(0, 1, 101):
            r, c = int(round(y0 + t * (y1 - y0))), int(round(x0 + t * (x1 - x0)))
            assert 0 <= r < h and 0 <= c < w and free[r, c], f"point near ({r},{c}) is not free"
        # exactly: every cell whose closed square the segment meets (corner points included)
        from mu_service.planner.smooth import segment_cells

        for r, c in segment_cells((y0, x0), (y1, x1)):
            assert 0 <= r < h and 0 <= c < w and free[r, c], f"segment touches blocked ({r},{c})"


@pytest.mark.parametrize("corners", ["allow", "no-squeeze", "forbid"])
@pytest.mark.parametrize("occ", [random_obstacles(40, 50, 0.15, seed=2), maze(8, 3, seed=1),
                                 random_obstacles(30, 30, 0.35, seed=5)])
def test_smooth_path_stays_free_and_reaches_goal(occ, corners):
    p = Planner(occ, corners=corners)
    free = np.argwhere(~occ)
    lab = components(~occ, corners)
    goal = tuple(map(int, free[-1]))
    start = tuple(map(int, next(c for c in free if lab[tuple(c)] == lab[goal])))
    f = p.field(goal)
    plan = p.plan(start, goal, field=f)
    pts = smooth_path(f, p.free, plan.cells, moves=p.moves)
    assert pts[0] == (float(start[0]), float(start[1]))
    assert pts[-1] == (float(goal[0]), float(goal[1]))
    _segments_free(p.free, pts, corners)
    # a step goes at most from inside the current cell to a neighbour's centre
    steps = np.hypot(*np.diff(np.asarray(pts), axis=0).T)
    assert steps.max() <= 1.5 * np.sqrt(2) + 1e-9
    # log mu at the cell centres the walker visits increases (discrete moves
    # only ever go to a better cell), apart from snaps back to the current centre
    centres = [(int(y), int(x)) for y, x in pts if float(y).is_integer() and float(x).is_integer()]
    vals = [f.log_mu[c] for c in centres]
    assert vals[-1] == 0.0 and vals[0] == min(vals)


def test_turning_metric():
    assert total_turning([(0, 0), (0, 1), (0, 2)]) == 0.0
    assert total_turning([(0, 0), (0, 1), (1, 1)]) == pytest.approx(np.pi / 2)


def test_segment_cells_cover_dense_samples():
    from mu_service.planner.smooth import segment_cells

    rng = np.random.default_rng(3)
    for _ in range(300):
        p = tuple(rng.uniform(0, 10, 2))
        q = tuple(np.asarray(p) + rng.uniform(-1, 1, 2))
        cells = set(segment_cells(p, q))
        for t in np.linspace(0, 1, 401):
            y, x = p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])
            assert (int(np.floor(y + 0.5)), int(np.floor(x + 0.5))) in cells
    # passing exactly through a corner touches all four cells around it
    assert {(0, 0), (0, 1), (1, 0), (1, 1)} <= set(segment_cells((0.0, 0.0), (1.0, 1.0)))


def test_smooth_path_does_not_slip_through_a_diagonal_gap():
    # a pocket whose only exits towards the goal are diagonal squeezes between
    # two blocked cells: "allow" takes one, "no-squeeze" goes out at the bottom,
    # and the smooth path follows the rule too
    occ = GridMap.from_ascii("""
        ..............
        ..............
        ...#..........
        ..#.#.........
        ..###.........
        ..............
    """).occupied.copy()
    start, goal = (3, 3), (0, 3)
    a = Planner(occ, corners="allow")
    assert a.plan(start, goal).cells[:2] in ([(3, 3), (2, 4)], [(3, 3), (2, 2)])
    p = Planner(occ)
    f = p.field(goal)
    with pytest.raises(NoValidPath, match="not connected"):
        p.plan(start, goal, field=f)
    occ[4, 3] = False  # open the bottom
    p = Planner(occ)
    f = p.field(goal)
    plan = p.plan(start, goal, field=f)
    assert plan.cells[:2] == [(3, 3), (4, 3)]
    pts = smooth_path(f, p.free, plan.cells, moves=p.moves)
    _segments_free(p.free, pts, "no-squeeze")
    assert pts[-1] == (0.0, 3.0)
    # the smooth path leaves the pocket downwards too: it never passes row 2.5
    # between columns 2 and 4 before it is below row 4
    first_out = next(i for i, (y, x) in enumerate(pts) if y >= 4.0)
    assert all(y > 2.5 for y, x in pts[:first_out])
