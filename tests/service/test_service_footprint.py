"""Robot footprints, goal tolerance and smooth paths through the service engine."""

from __future__ import annotations

import numpy as np
import pytest

import mu_schemas as s
from mu_service.engine import Engine
from mu_service.planner import GridMap, Planner
from mu_service.planner.footprint import inflate, resolve_goal, components

from svc_helpers import CAVE


@pytest.fixture(scope="module")
def scattered():
    return GridMap.load(CAVE.parent / "scattered.yaml")


@pytest.fixture
def engine(scattered):
    e = Engine(cache_mb=16, robots={"wide": 0.1})
    e.add_map("field", scattered)
    yield e
    e.close()


def call(engine, **req):
    return engine.handle("plan", "field", s.packb(req))


def ok(resp):
    assert resp.ok, s.unpackb(resp.payload)
    return s.decode(s.PlanReply, resp.payload)


def err(resp):
    assert not resp.ok
    return s.decode(s.ErrorReply, resp.payload)


def clear_pair(occ):
    """Two far-apart cells of the largest free component."""
    lab = components(~occ)
    big = np.argmax(np.bincount(lab.ravel())[1:]) + 1
    cells = np.argwhere(lab == big)
    return tuple(map(int, cells[0])), tuple(map(int, cells[-1]))


def test_radius_inflates_obstacles_and_matches_core(engine, scattered):
    radius = 0.1  # 2 cells at 0.05 m
    infl = inflate(scattered.occupied, 2.0)
    start, goal = clear_pair(infl)
    rep = ok(call(engine, start=list(start), goal=list(goal), robot_radius=radius))
    ref = Planner(infl).plan(start, goal)
    assert [tuple(c) for c in rep.cells] == ref.cells
    assert rep.robot_radius == radius
    assert all(not infl[r, c] for r, c in rep.cells)
    # the named profile gives the same plan, from the same cached variant
    rep2 = ok(call(engine, start=list(start), goal=list(goal), robot="wide"))
    assert rep2.cells == rep.cells and rep2.cache_hit


def test_start_and_goal_in_inflated_area_are_typed_errors(engine, scattered):
    infl = inflate(scattered.occupied, 2.0)
    near = np.argwhere(infl & ~scattered.occupied)
    start, goal = clear_pair(infl)
    r, c = map(int, near[len(near) // 2])
    e = err(call(engine, start=[r, c], goal=list(goal), robot_radius=0.1))
    assert e.code == s.ErrorCode.START_OCCUPIED and "inflation" in e.message
    e = err(call(engine, start=list(start), goal=[r, c], robot_radius=0.1))
    assert e.code == s.ErrorCode.GOAL_OCCUPIED and "inflation" in e.message
    # without a radius the same cells are fine
    ok(call(engine, start=[r, c], goal=list(goal)))


def test_unknown_profile_and_conflicting_fields(engine):
    e = err(call(engine, start=[25, 4], goal=[24, 55], robot="tank"))
    assert e.code == s.ErrorCode.INVALID_REQUEST and "tank" in e.message
    e = err(call(engine, start=[25, 4], goal=[24, 55], robot="wide", robot_radius=0.1))
    assert e.code == s.ErrorCode.INVALID_REQUEST


def test_goal_tolerance_plans_to_nearest_free_cell(engine, scattered):
    occ = scattered.occupied
    blocked = np.argwhere(occ)
    start, _ = clear_pair(occ)
    g = tuple(map(int, blocked[len(blocked) // 2]))
    e = err(call(engine, start=list(start), goal=list(g)))
    assert e.code == s.ErrorCode.GOAL_OCCUPIED
    rep = ok(call(engine, start=list(start), goal=list(g), tolerance=0.5))
    expect = resolve_goal(~occ, components(~occ), start, g, 0.5 / 0.05)
    assert tuple(rep.goal) == expect and tuple(rep.cells[-1]) == expect
    assert np.hypot(expect[0] - g[0], expect[1] - g[1]) <= 10.0


def test_smooth_path_in_reply(engine, scattered):
    start, goal = (25, 4), (24, 55)
    rep = ok(call(engine, start=list(start), goal=list(goal), smooth=True))
    assert rep.smooth_world is not None and len(rep.smooth_world) >= 2
    assert tuple(rep.smooth_world[0]) == pytest.approx(scattered.cell_to_world(*start))
    assert tuple(rep.smooth_world[-1]) == pytest.approx(scattered.cell_to_world(*goal))
    for x, y in rep.smooth_world:
        r, c = scattered.world_to_cell(x, y)
        assert not scattered.occupied[r, c]
    assert ok(call(engine, start=list(start), goal=list(goal))).smooth_world is None


def test_updates_apply_to_footprint_variants(engine, scattered):
    infl = inflate(scattered.occupied, 2.0)
    start, goal = clear_pair(infl)
    rep = ok(call(engine, start=list(start), goal=list(goal), robot_radius=0.1))
    # block a cell of the path (away from the ends) that leaves another way
    # round under the corner rule: the variant must see it
    def still_joined(cell):
        lab = components(~inflate(scattered.with_cells(occupied=[tuple(cell)]).occupied, 2.0))
        return lab[start] == lab[goal] != 0

    half = len(rep.cells) // 2
    mid = next(c for k in range(half - 2) for c in (rep.cells[half + k], rep.cells[half - k]) if still_joined(c))
    up = engine.handle("update", "field", s.packb({"set_occupied": [list(mid)]}))
    assert up.ok
    v = s.decode(s.UpdateAck, up.payload).version
    rep2 = ok(call(engine, start=list(start), goal=list(goal), robot_radius=0.1, min_version=v))
    assert rep2.version >= v
    new_infl = inflate(scattered.with_cells(occupied=[tuple(mid)]).occupied, 2.0)
    assert all(not new_infl[r, c] for r, c in rep2.cells)
    ref = Planner(new_infl).plan(start, goal)
    assert [tuple(c) for c in rep2.cells] == ref.cells


def test_isotropic_stencil_through_the_service(engine, scattered):
    start, goal = (25, 4), (24, 55)
    rep = ok(call(engine, start=list(start), goal=list(goal), stencil="isotropic"))
    ref = Planner(scattered, stencil="isotropic").plan(start, goal)
    assert [tuple(c) for c in rep.cells] == ref.cells and rep.stencil == "isotropic"
    uni = ok(call(engine, start=list(start), goal=list(goal)))
    assert uni.stencil == "uniform"
    assert [tuple(c) for c in uni.cells] == Planner(scattered).plan(start, goal).cells
    e = err(call(engine, start=list(start), goal=list(goal), stencil="hex"))
    assert e.code == s.ErrorCode.INVALID_REQUEST
