"""Engine rules a user sees in replies: the path re-check against an update that lands
mid-plan, no-op updates, the version bound, and error messages that say what is wrong
in the request's own terms (unknown cells, metres)."""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest
from PIL import Image

import mu_schemas as s
from mu_schemas.limits import MAX_VERSION
from mu_service.engine import Engine
from mu_service.planner import GridMap, Planner
from mu_service.store import StateStore

from svc_helpers import reachable_pairs


@pytest.fixture
def engine(cave, cave_planner):
    e = Engine(cache_mb=16)
    e.add_map("cave", cave, planner=cave_planner)
    yield e
    e.close()


def ok(resp, model):
    assert resp.ok, s.unpackb(resp.payload)
    return s.decode(model, resp.payload, max_bytes=1 << 26)


def err(resp):
    assert not resp.ok, s.unpackb(resp.payload)
    return s.decode(s.ErrorReply, resp.payload)


def plan(engine, **req):
    return engine.handle("plan", "cave", s.packb(req))


def _detour_pair(cave, planner):
    """(start, goal, path, cell): blocking ``cell`` (mid-path) leaves another way."""
    for start, goal in reachable_pairs(cave, planner, 40, seed=11, min_steps=12):
        path = planner.plan(start, goal).cells
        for cell in path[len(path) // 3: 2 * len(path) // 3]:
            other = Planner(cave.with_cells(occupied=[cell]))
            if np.isfinite(other.field(goal).log_mu[start]):
                return start, goal, path, cell, other
    raise AssertionError("no detour pair on cave")


def test_an_update_between_the_solve_and_the_path_check_is_planned_around(engine, cave, cave_planner,
                                                                          monkeypatch):
    """Deterministic: the update lands after the field is solved and the path is about
    to be extracted on the old version.  The invariant: every path cell is free in
    the version the reply states.  The rule (#12, #16): a path crossing a cell the
    newest version occupies is planned again on a field of a version that knows it."""
    start, goal, old_path, cell, new_planner = _detour_pair(cave, cave_planner)
    solve = engine._solve
    acks = []

    def solve_then_update(*args, **kw):
        out = solve(*args, **kw)
        if not acks:  # once: the first solve, on version 0
            acks.append(ok(engine.handle("update", "cave", s.packb({"set_occupied": [list(cell)]})),
                           s.UpdateAck))
        return out

    monkeypatch.setattr(engine, "_solve", solve_then_update)
    rep = ok(plan(engine, start=list(start), goal=list(goal)), s.PlanReply)
    assert acks and acks[0].version == 1 and cell in old_path
    grids = {0: cave.occupied, 1: cave.with_cells(occupied=[cell]).occupied}
    assert not any(grids[rep.version][r, c] for r, c in rep.cells), "a path cell is blocked in its version"
    assert rep.version == 1 and cell not in rep.cells  # re-planned on the newest version
    assert rep.cells == new_planner.plan(start, goal).cells


def test_an_update_off_the_path_keeps_the_reply(engine, cave, cave_planner, monkeypatch):
    start, goal, old_path, _cell, _ = _detour_pair(cave, cave_planner)
    far = next(tuple(int(v) for v in c) for c in np.argwhere(~cave.occupied)
               if all(max(abs(int(c[0]) - r), abs(int(c[1]) - cc)) > 2 for r, cc in old_path))
    solve = engine._solve
    done = []

    def solve_then_update(*args, **kw):
        out = solve(*args, **kw)
        if not done:
            done.append(ok(engine.handle("update", "cave", s.packb({"set_occupied": [list(far)]})), s.UpdateAck))
        return out

    monkeypatch.setattr(engine, "_solve", solve_then_update)
    rep = ok(plan(engine, start=list(start), goal=list(goal)), s.PlanReply)
    # free in version 0, and in version 1 too: valid now, the reply states the newest
    # version it was checked against (#16), and the field it climbed
    assert rep.cells == old_path and (rep.version, rep.field_version) == (1, 0)


def test_a_no_op_update_is_acknowledged_with_the_current_version(engine, cave, tmp_path):
    events = []
    engine.on_event = lambda name, data: events.append(data)
    free = [int(v) for v in np.argwhere(~cave.occupied)[0]]
    wall = [int(v) for v in np.argwhere(cave.occupied)[0]]
    for update in ({"set_free": [free]}, {"set_occupied": [wall]}, {"set_free": [free], "set_occupied": [wall]},
                   {"grid": {"height": cave.height, "width": cave.width,
                             "data": cave.occupied.astype(np.uint8).tobytes()}},
                   {"set_free": [free], "base_version": 0, "id": "n"}):
        ack = ok(engine.handle("update", "cave", s.packb(update)), s.UpdateAck)
        assert (ack.version, ack.previous_version, ack.changed) == (0, 0, 0), update
        assert ack.free_space_hash == cave.free_space_hash()
    assert ack.id == "n"
    assert events == [] and engine.maps["cave"].updates_applied == 0
    # a real change after them is version 1, and the base_version check still applies
    e = err(engine.handle("update", "cave", s.packb({"set_free": [free], "base_version": 3})))
    assert e.code is s.ErrorCode.STALE_VERSION
    ack = ok(engine.handle("update", "cave", s.packb({"set_free": [wall]})), s.UpdateAck)
    assert (ack.version, ack.changed, len(events)) == (1, 1, 1)


def test_no_op_updates_are_not_persisted_as_versions(cave, tmp_path):
    e = Engine(state_dir=str(tmp_path))
    try:
        e.add_map("cave", cave)
        free = [int(v) for v in np.argwhere(~cave.occupied)[0]]
        assert ok(e.handle("update", "cave", s.packb({"set_free": [free]})), s.UpdateAck).version == 0
        assert StateStore(tmp_path).load("cave", cave.shape).version == 0
    finally:
        e.close()


def test_the_last_version_refuses_updates(cave, tmp_path):
    StateStore(tmp_path).save("cave", MAX_VERSION, cave.occupied)
    e = Engine(state_dir=str(tmp_path))
    try:
        e.add_map("cave", cave)
        cell = [int(v) for v in np.argwhere(~cave.occupied)[0]]
        rej = err(e.handle("update", "cave", s.packb({"set_occupied": [cell]})))
        assert rej.code is s.ErrorCode.INVALID_REQUEST and "2^53" in rej.message
        info = ok(e.handle("info", "cave", b""), s.MapInfo)
        assert info.version == MAX_VERSION and info.free_space_hash == cave.free_space_hash()
    finally:
        e.close()


def test_errors_in_world_coordinates_are_in_metres(engine, cave):
    res = cave.resolution
    blocked = tuple(int(v) for v in np.argwhere(cave.occupied)[-1])
    free = tuple(int(v) for v in np.argwhere(~cave.occupied)[0])
    bx, by = cave.cell_to_world(*blocked)
    fx, fy = cave.cell_to_world(*free)
    e = err(plan(engine, start=[bx, by], goal=[fx, fy], coords="world"))
    assert e.code is s.ErrorCode.START_OCCUPIED
    assert f"({bx:g}, {by:g}) m" in e.message and str(list(blocked)) in e.message
    e = err(plan(engine, start=[fx, fy], goal=[-3.5, 1.0], coords="world"))
    assert e.code is s.ErrorCode.GOAL_OUTSIDE_MAP
    assert "(-3.5, 1) m" in e.message and f"x 0..{cave.width * res:g} m" in e.message, e.message
    # in cells, as before
    e = err(plan(engine, start=list(blocked), goal=list(free)))
    assert e.code is s.ErrorCode.START_OCCUPIED and " m " not in e.message and str(list(blocked)) in e.message


def test_an_unknown_goal_cell_is_reported_as_unknown(tmp_path):
    img = np.full((12, 16), 254, np.uint8)  # free
    img[0, :] = img[-1, :] = img[:, 0] = img[:, -1] = 0  # walls
    img[4:8, 10:14] = 128  # unknown (grey)
    Image.fromarray(img).save(tmp_path / "m.png")
    (tmp_path / "m.yaml").write_text("image: m.png\nresolution: 0.1\norigin: [0, 0, 0]\nnegate: 0\n"
                                     "occupied_thresh: 0.65\nfree_thresh: 0.25\n")
    grid = GridMap.load(tmp_path / "m.yaml")
    e = Engine()
    try:
        e.add_map("m", grid)
        rej = err(e.handle("plan", "m", s.packb({"start": [2, 2], "goal": [5, 11]})))
        assert rej.code is s.ErrorCode.GOAL_OCCUPIED and "unknown cell" in rej.message, rej.message
        rej = err(e.handle("plan", "m", s.packb({"start": [2, 2], "goal": [0, 5]})))
        assert rej.code is s.ErrorCode.GOAL_OCCUPIED and "occupied cell" in rej.message, rej.message
    finally:
        e.close()


def test_a_rejected_published_update_is_logged_with_its_reason(engine, caplog):
    caplog.set_level(logging.WARNING, logger="mu_service")
    assert engine.submit_update("cave", s.packb({"set_occupied": [[999, 999]]}), None)  # a put's path
    ran = threading.Event()
    assert engine.maps["cave"].submit(ran.set, None)  # the applier is ordered: this runs after it
    assert ran.wait(10)
    assert "rejected: INVALID_REQUEST" in caplog.text, caplog.text
    assert "(999, 999) is outside the 56x64 map" in caplog.text, caplog.text
