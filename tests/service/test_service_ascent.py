"""Rules of the path a user gets in a plan reply, checked through the service's
request path (Engine.handle): the ascent's tie order (N, E, S, W, NE, SE, SW, NW) and
its tolerance (1e-11 relative), and the robot radius (a cell at exactly the radius
from an obstacle is inflated: distance <= radius)."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

import mu_schemas as s
from mu_service.engine import Engine
from mu_service.planner import GridMap, Planner

DATA = Path(__file__).resolve().parents[1] / "data" / "movingai"
DR = (-1, 0, 1, 0, -1, 1, 1, -1)  # N, E, S, W, NE, SE, SW, NW
DC = (0, 1, 0, -1, 1, 1, -1, -1)
TIE_REL = 1e-11  # README: "within 1e-11 max(1, |log u|) of the best are ties"


def serve(grid: GridMap, name: str = "m") -> Engine:
    e = Engine(cache_mb=64)
    e.add_map(name, grid)
    return e


def plan(engine: Engine, start, goal, name: str = "m", **kw):
    resp = engine.handle("plan", name, s.packb({"start": list(start), "goal": list(goal), **kw}))
    return resp.ok, s.unpackb(resp.payload)


def reference_path(planner: Planner, start, goal) -> list[tuple[int, int]]:
    """The documented ascent, written out: the highest allowed neighbour, ties within
    TIE_REL * max(1, |best|) to the first in the order N, E, S, W, NE, SE, SW, NW."""
    f = planner.field(goal)
    logu, moves = f.log_mu, planner.moves
    r, c = start
    path = [(r, c)]
    while (r, c) != tuple(goal):
        cur = logu[r, c]
        cand = [(k, logu[r + DR[k], c + DC[k]]) for k in range(8) if (int(moves[r, c]) >> k) & 1]
        best = max(v for _, v in cand)
        assert best > cur, "stalled"
        tol = TIE_REL * max(1.0, abs(best))
        k = next(k for k, v in cand if v > cur and v >= best - tol)
        r, c = r + DR[k], c + DC[k]
        path.append((r, c))
    return path


def test_ties_go_to_east_before_west_and_north_before_south():
    # a room symmetric about its middle column, a block on that column between start
    # and goal: going round by the east or the west is an exact tie (rounding apart)
    room = np.zeros((13, 13), bool)
    room[5:8, 3:10] = True
    e = serve(GridMap.from_array(room))
    try:
        ok, rep = plan(e, (1, 6), (11, 6))
        assert ok, rep
        beside = [c for r, c in rep["cells"] if 5 <= r <= 7]
        assert beside and all(c > 6 for c in beside), rep["cells"]  # east, not west
        assert rep["cells"] == [list(p) for p in reference_path(Planner(GridMap.from_array(room)), (1, 6),
                                                                 (11, 6))]
    finally:
        e.close()
    e = serve(GridMap.from_array(room.T.copy()))  # the same, turned: north or south
    try:
        ok, rep = plan(e, (6, 1), (6, 11))
        assert ok, rep
        beside = [r for r, c in rep["cells"] if 5 <= c <= 7]
        assert beside and all(r < 6 for r in beside), rep["cells"]  # north, not south
    finally:
        e.close()


@pytest.mark.parametrize("name", ["room-32-32-4.map", "random-32-32-20.map", "maze-32-32-2.map"])
def test_plans_follow_the_documented_ascent_cell_for_cell(name):
    grid = GridMap.load(DATA / name)
    planner = Planner(grid)
    e = serve(grid)
    rng = random.Random(7)
    free = [tuple(int(v) for v in c) for c in np.argwhere(~grid.occupied)]
    try:
        checked = 0
        for _ in range(200):
            a, b = rng.sample(free, 2)
            ok, rep = plan(e, a, b)
            if not ok:
                assert rep["name"] == "NO_VALID_PATH", rep
                continue
            assert rep["cells"] == [list(p) for p in reference_path(planner, a, b)], (a, b)
            checked += 1
        assert checked >= 100
    finally:
        e.close()


def test_a_cell_exactly_at_the_robot_radius_is_inflated():
    occ = np.zeros((11, 11), bool)
    occ[5, 5] = True
    grid = GridMap.from_array(occ, resolution=0.5)  # 2 cells = 1.0 m exactly
    e = serve(grid)
    try:
        ok, rep = plan(e, (5, 7), (5, 2), robot_radius=1.0)  # the start is exactly 2 cells away
        assert not ok and rep["name"] == "START_OCCUPIED" and "inflation" in rep["message"], rep
        ok, rep = plan(e, (5, 2), (5, 7), robot_radius=1.0)
        assert not ok and rep["name"] == "GOAL_OCCUPIED" and "inflation" in rep["message"], rep
        ok, rep = plan(e, (5, 7), (5, 2), robot_radius=0.99)  # just inside: free
        assert ok, rep
        ok, rep = plan(e, (3, 6), (7, 4), robot_radius=1.0)  # sqrt(5) = 2.24 cells away: free
        assert ok, rep
        d = np.hypot(*(np.asarray(rep["cells"]) - [5, 5]).T)
        assert d.min() > 2.0, rep["cells"]  # no path cell within (or at) the radius
    finally:
        e.close()
