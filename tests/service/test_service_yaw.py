"""Orientation along plans (issue 14): a yaw per pose, at corners and at the goal."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mu_schemas as s
from mu_service.engine import Engine
from mu_service.planner import GridMap

# an L-shaped corridor: east along row 1, then south down column 6
L_MAP = """
    ########
    #......#
    ######.#
    ######.#
    ######.#
    ########
"""
EAST, SOUTH, NORTH, WEST = 0.0, -math.pi / 2, math.pi / 2, math.pi


@pytest.fixture(scope="module")
def engine():
    e = Engine(cache_mb=8)
    e.add_map("l", GridMap.from_ascii(L_MAP, resolution=0.1), corners="forbid")
    e.add_map("cut", GridMap.from_ascii(L_MAP, resolution=0.1))  # no-squeeze: cuts the corner
    e.add_map("rot", GridMap.from_ascii(L_MAP, resolution=0.1, origin=(1.0, 2.0, 0.5)), corners="forbid")
    yield e
    e.close()


def plan(engine, name="l", **req):
    r = engine.handle("plan", name, s.packb({"start": [1, 1], "goal": [4, 6], **req}))
    assert r.ok, s.unpackb(r.payload)
    return s.decode(s.PlanReply, r.payload)


def test_yaw_follows_the_path_and_turns_at_the_corner(engine):
    rep = plan(engine)
    cells = [tuple(c) for c in rep.cells]
    assert cells == [(1, c) for c in range(1, 7)] + [(2, 6), (3, 6), (4, 6)]  # the only way
    assert len(rep.yaw) == len(rep.world) == len(cells)
    # towards the next pose: east along the row, south from the corner cell (1, 6) on
    assert rep.yaw[:5] == [EAST] * 5
    assert rep.yaw[5] == pytest.approx(SOUTH)  # the corner pose faces the way it leaves
    assert rep.yaw[6:8] == pytest.approx([SOUTH, SOUTH])
    # the goal takes the approach direction (Nav2's use_final_approach_orientation)
    assert rep.yaw[-1] == pytest.approx(SOUTH)
    # under "no-squeeze" the path cuts the corner (one orthogonal cell is free): the
    # pose before the diagonal faces south-east
    rep = plan(engine, "cut")
    assert [tuple(c) for c in rep.cells] == [(1, c) for c in range(1, 6)] + [(2, 6), (3, 6), (4, 6)]
    assert rep.yaw[:4] == [EAST] * 4 and rep.yaw[4] == pytest.approx(-math.pi / 4)
    assert rep.yaw[5:] == pytest.approx([SOUTH] * 3)


def test_the_goal_yaw_is_the_last_poses(engine):
    rep = plan(engine, goal_yaw=1.25)
    assert rep.yaw[-1] == 1.25 and rep.yaw[:-1] == plan(engine).yaw[:-1]
    rep = plan(engine, goal_yaw=-3)
    assert rep.yaw[-1] == -3.0
    one = s.decode(s.PlanReply, engine.handle("plan", "l", s.packb({"start": [1, 1], "goal": [1, 1]})).payload)
    assert one.yaw == [0.0]
    one = s.decode(s.PlanReply, engine.handle(
        "plan", "l", s.packb({"start": [1, 1], "goal": [1, 1], "goal_yaw": 2.0})).payload)
    assert one.yaw == [2.0]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "north", [1.0]])
def test_a_bad_goal_yaw_is_an_invalid_request(engine, bad):
    r = engine.handle("plan", "l", s.packb({"start": [1, 1], "goal": [4, 6], "goal_yaw": bad}))
    assert not r.ok and s.decode(s.ErrorReply, r.payload).name == "INVALID_REQUEST"


def test_smooth_paths_carry_their_yaws(engine):
    rep = plan(engine, smooth=True, goal_yaw=0.5)
    assert rep.smooth_world is not None and len(rep.smooth_yaw) == len(rep.smooth_world)
    pts = np.asarray(rep.smooth_world)
    d = np.diff(pts, axis=0)
    np.testing.assert_allclose(rep.smooth_yaw[:-1], np.arctan2(d[:, 1], d[:, 0]))
    assert rep.smooth_yaw[-1] == 0.5
    assert plan(engine).smooth_yaw is None


def test_yaw_is_in_the_world_frame_of_a_rotated_map(engine):
    a, b = plan(engine), plan(engine, "rot")
    turned = [(y + 0.5 + math.pi) % (2 * math.pi) - math.pi for y in a.yaw]
    np.testing.assert_allclose(b.yaw, turned, atol=1e-12)


def test_the_cached_fast_path_gives_the_same_yaws(engine):
    slow = plan(engine, goal_yaw=0.75)
    fast = engine.handle("plan", "l", s.packb({"start": [1, 1], "goal": [4, 6], "goal_yaw": 0.75}), cached_only=True)
    rep = s.decode(s.PlanReply, fast.payload)
    assert rep.cache_hit and rep.yaw == slow.yaw
