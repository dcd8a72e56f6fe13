"""Costs and corner rules through the service engine (no Zenoh): cost updates
(atomic, versioned, persisted, announced), the state-file migration, MapInfo."""

from __future__ import annotations

import hashlib

import msgpack
import numpy as np
import pytest

import mu_schemas as s
from mu_service.engine import Engine
from mu_service.planner import GridMap, Planner
from mu_service.store import StateStore


def room(h=30, w=40):
    return GridMap(np.zeros((h, w), bool), resolution=0.05)


def plan(engine, name, start, goal, **kw):
    r = engine.handle("plan", name, s.packb({"start": list(start), "goal": list(goal), **kw}))
    return r


def ok_plan(engine, name, start, goal, **kw):
    r = plan(engine, name, start, goal, **kw)
    assert r.ok, s.unpackb(r.payload)
    return s.decode(s.PlanReply, r.payload)


def update(engine, name, **upd):
    return engine.handle("update", name, s.packb(upd))


def ok_ack(resp):
    assert resp.ok, s.unpackb(resp.payload)
    return s.decode(s.UpdateAck, resp.payload)


def err(resp):
    assert not resp.ok
    return s.decode(s.ErrorReply, resp.payload)


@pytest.fixture
def engine():
    e = Engine(cache_mb=16)
    e.add_map("room", room())
    e.add_map("strict", room(), corners="forbid", cost_weight=1.5)
    events = []
    e.on_event = lambda name, data: events.append((name, s.decode(s.MapEvent, data)))
    e.events = events  # type: ignore[attr-defined]
    yield e
    e.close()


def test_map_info_reports_the_rule_and_the_cost_layer(engine):
    info = s.decode(s.MapInfo, engine.handle("info", "room", b"").payload)
    assert (info.corners, info.cost_weight, info.cost_hash) == ("no-squeeze", 3.0, "")
    info = s.decode(s.MapInfo, engine.handle("info", "strict", b"").payload)
    assert (info.corners, info.cost_weight) == ("forbid", 1.5)
    assert engine.maps["strict"].planner.corners == "forbid"


def test_a_cost_band_pushed_by_update_is_avoided(engine):
    start, goal = (10, 3), (10, 36)
    before = ok_plan(engine, "room", start, goal)
    assert any(r <= 24 and 17 <= c <= 22 for r, c in before.cells)  # through the band's cells-to-be
    # a band of cost 200, 6 columns deep, from the top to 5 rows above the bottom
    ack = ok_ack(update(engine, "room", rects=[{"r0": 0, "c0": 17, "r1": 24, "c1": 22, "cost": 200}]))
    assert ack.version == 1 and ack.changed == 0 and ack.cost_changed == 25 * 6
    assert ack.cost_hash and ack.cost_hash == engine.maps["room"].grid.cost_hash()
    after = ok_plan(engine, "room", start, goal, min_version=1)
    cost = engine.maps["room"].grid.cost
    assert all(cost[r, c] == 0 for r, c in after.cells)
    # the same plan as a fresh planner of that grid gives
    ref = Planner(engine.maps["room"].grid).plan(start, goal)
    assert [tuple(c) for c in after.cells] == ref.cells
    name, ev = engine.events[-1]
    assert name == "room" and ev.version == 1 and len(ev.costs) == 150 and ev.cost_hash == ack.cost_hash
    assert ev.bbox == (0, 17, 24, 22) and ev.occupied == [] and ev.freed == []
    info = s.decode(s.MapInfo, engine.handle("info", "room", b"").payload)
    assert info.cost_hash == ack.cost_hash


def test_blocking_costs_block_and_no_cost_frees_a_cell(engine):
    ack = ok_ack(update(engine, "room", set_cost=[[5, 5, 254], [5, 6, 253], [5, 7, 255], [5, 8, 100]]))
    assert ack.changed == 3 and ack.cost_changed == 4
    g = engine.maps["room"].grid
    assert g.occupied[5, 5:8].all() and not g.occupied[5, 8] and g.cost[5, 8] == 100
    assert err(plan(engine, "room", (0, 0), (5, 5), min_version=ack.version)).name == "GOAL_OCCUPIED"
    # a graded cost frees nothing: the cell keeps blocked, the layer records the cost
    ack = ok_ack(update(engine, "room", set_cost=[[5, 5, 10]], set_occupied=[[9, 9]]))
    g = engine.maps["room"].grid
    assert g.occupied[5, 5] and g.cost[5, 5] == 10 and ack.changed == 1 and ack.cost_changed == 1
    # ... nor does painting a cost rectangle over walls
    ack = ok_ack(update(engine, "room", rects=[{"r0": 8, "c0": 8, "r1": 10, "c1": 10, "cost": 120}]))
    assert engine.maps["room"].grid.occupied[9, 9] and ack.changed == 0 and ack.cost_changed == 9
    # set_free frees: a blocking cost is reset to 0, a graded one given with it stays
    ack = ok_ack(update(engine, "room", set_free=[[5, 5], [5, 6]], set_cost=[[5, 5, 30]]))
    g = engine.maps["room"].grid
    assert not g.occupied[5, 5] and g.cost[5, 5] == 30
    assert not g.occupied[5, 6] and g.cost[5, 6] == 0
    assert ack.changed == 2 and ack.cost_changed == 2
    _, ev = engine.events[-1]
    assert sorted(map(tuple, ev.freed)) == [(5, 5), (5, 6)]
    assert sorted(map(tuple, ev.costs)) == [(5, 5, 30), (5, 6, 0)]


@pytest.mark.parametrize("upd, what", [
    ({"set_free": [[3, 3]], "set_cost": [[3, 3, 254]]}, "set free and given a cost that blocks it"),
    ({"set_cost": [[3, 3, 10], [3, 3, 11]]}, "given the costs 10 and 11"),
    ({"rects": [{"r0": 0, "c0": 0, "r1": 4, "c1": 4, "cost": 7}], "set_cost": [[3, 3, 8]]},
     "given the costs 7 and 8"),
    ({"set_cost": [[30, 0, 1]]}, "outside the 30x40 map"),
])
def test_contradictory_or_bad_cost_updates_change_nothing(engine, upd, what):
    e = err(update(engine, "room", **upd))
    assert e.name == "INVALID_REQUEST" and what in e.message
    assert engine.maps["room"].version == 0 and engine.maps["room"].grid.cost is None


@pytest.mark.parametrize("bad", [
    {"set_cost": [[1, 1, 256]]}, {"set_cost": [[1, 1, -1]]}, {"set_cost": [[1, 1]]},
    {"rects": [{"r0": 0, "c0": 0, "r1": 1, "c1": 1, "cost": 5, "occupied": False}]},
])
def test_malformed_cost_updates_are_invalid_requests(engine, bad):
    assert err(update(engine, "room", **bad)).name == "INVALID_REQUEST"


def test_cost_layer_persists_and_old_state_files_migrate(tmp_path):
    cost = np.zeros((30, 40), np.uint8)
    cost[:, 30] = 120
    grid = GridMap(np.zeros((30, 40), bool), resolution=0.05, cost=cost)
    e = Engine(state_dir=str(tmp_path))
    e.add_map("room", grid)
    ack = ok_ack(update(e, "room", set_cost=[[2, 2, 254], [3, 3, 9]], set_occupied=[[4, 4]]))
    layer = e.maps["room"].grid.cost.copy()
    e.close()
    e2 = Engine(state_dir=str(tmp_path))
    slot = e2.add_map("room", grid)
    assert slot.version == ack.version
    assert np.array_equal(slot.grid.cost, layer) and slot.grid.occupied[2, 2] and slot.grid.occupied[4, 4]
    assert s.decode(s.MapInfo, e2.handle("info", "room", b"").payload).cost_hash == ack.cost_hash
    e2.close()
    # a mu-state/1 file (occupancy only): the map keeps its file's cost layer
    occ = np.zeros((30, 40), bool)
    occ[7, 7] = True
    bits = np.packbits(occ, axis=None).tobytes()
    (tmp_path / "room.state").write_bytes(msgpack.packb({
        "format": "mu-state/1", "map": "room", "version": 5, "height": 30, "width": 40, "occupied": bits,
        "sha256": hashlib.sha256(bits).hexdigest()}, use_bin_type=True))
    e3 = Engine(state_dir=str(tmp_path))
    slot = e3.add_map("room", grid)
    assert slot.version == 5 and slot.grid.occupied[7, 7] and np.array_equal(slot.grid.cost, cost)
    ok_ack(update(e3, "room", set_cost=[[1, 1, 3]]))
    e3.close()
    saved = StateStore(tmp_path).load("room")
    assert saved.version == 6 and saved.has_cost_field and saved.cost[1, 1] == 3 and saved.cost[0, 30] == 120
    raw = msgpack.unpackb((tmp_path / "room.state").read_bytes(), raw=False)
    assert raw["format"] == "mu-state/3"  # the written format (mu_service.store)


def test_whole_grid_update_with_a_cost_layer(engine):
    occ = np.zeros((30, 40), np.uint8)
    occ[0, 0] = 1
    cost = np.zeros((30, 40), np.uint8)
    cost[10, 10] = 254
    cost[11, 11] = 77
    data = {"height": 30, "width": 40, "data": occ.tobytes(), "cost": cost.tobytes()}
    ack = ok_ack(update(engine, "room", grid=data))
    g = engine.maps["room"].grid
    assert g.occupied[0, 0] and g.occupied[10, 10] and g.cost[11, 11] == 77
    assert ack.cost_changed == 2
    bad = dict(data, cost=b"\x00" * 10)
    assert err(update(engine, "room", grid=bad)).name == "INVALID_REQUEST"


def test_footprint_variants_keep_the_cost_layer_and_rule(engine):
    ok_ack(update(engine, "strict", rects=[{"r0": 0, "c0": 17, "r1": 24, "c1": 22, "cost": 200}]))
    rep = ok_plan(engine, "strict", (10, 3), (10, 36), robot_radius=0.1, min_version=1)
    planner, _ = engine.maps["strict"].variant(0.1, engine.maps["strict"].planner, 1)
    assert planner.corners == "forbid" and planner.cost_weight == 1.5 and planner.cost is not None
    ref = Planner(engine.maps["strict"].grid.with_grid(planner.occupied), corners="forbid",
                  cost_weight=1.5).plan((10, 3), (10, 36))
    assert [tuple(c) for c in rep.cells] == ref.cells


# ------------------------------------------------------------------ validate

def validate(engine, name, **req):
    return engine.handle("validate", name, s.packb(req))


def ok_valid(resp):
    assert resp.ok, s.unpackb(resp.payload)
    return s.decode(s.ValidateReply, resp.payload)


def test_validate_a_plan_then_after_updates(engine):
    rep = ok_plan(engine, "room", (10, 3), (10, 36))
    cells = [list(c) for c in rep.cells]
    v = ok_valid(validate(engine, "room", path=cells, version=rep.version, id="v1"))
    assert v.valid and v.invalid_indices == [] and v.max_cost == 0 and v.changed_since is False
    assert v.id == "v1" and v.n_poses == len(cells) and v.version == 0
    # a cost on the path: still valid by default, invalid under max_cost
    ok_ack(update(engine, "room", set_cost=[[*cells[5], 150]]))
    v = ok_valid(validate(engine, "room", path=cells, version=rep.version))
    assert v.valid and v.max_cost == 150 and v.changed_since is True and v.version == 1
    v = ok_valid(validate(engine, "room", path=cells, max_cost=150))
    assert not v.valid and v.invalid_indices == [5] and "cost" in v.reason
    # a blocked path cell
    ok_ack(update(engine, "room", set_occupied=[cells[9]]))
    v = ok_valid(validate(engine, "room", path=cells))
    assert v.invalid_indices == [9] and v.max_cost == 254
    # world points (the reply's world list), with a robot radius
    v = ok_valid(validate(engine, "room", path=[list(p) for p in rep.world], coords="world"))
    assert not v.valid and 9 in v.invalid_indices
    v = ok_valid(validate(engine, "room", path=[[0, 0]], robot_radius=0.05))
    assert v.invalid_indices == [0] and "radius" in v.reason and v.robot_radius == 0.05


@pytest.mark.parametrize("req, code", [
    ({"path": []}, "INVALID_REQUEST"),
    ({"path": [[0.5, 1]]}, "INVALID_REQUEST"),
    ({"path": [[1, 1]], "max_cost": 300}, "INVALID_REQUEST"),
    ({"path": [[1, 1]], "robot": "nobody"}, "INVALID_REQUEST"),
    ({"path": [[1, 1]], "robot": "x", "robot_radius": 0.1}, "INVALID_REQUEST"),
    ({"path": [[1, 1]], "version": 7}, "STALE_VERSION"),
    ({"path": [[1, 1]], "map": "strict"}, "INVALID_REQUEST"),
    ({"path": [[1, 1]], "unknown": 1}, "INVALID_REQUEST"),
])
def test_validate_errors_are_typed(engine, req, code):
    e = err(validate(engine, "room", **req))
    assert e.name == code
    assert err(validate(engine, "nowhere", path=[[0, 0]])).name == "UNKNOWN_MAP"


def test_validate_huge_or_hostile_paths_are_answered(engine):
    # far outside: the steps to and from it leave the map; answered at once
    far = [[0.5, 0.5], [1e12, -1e12], [0.5, 0.5], [float(2**62), 3.0]]
    v = ok_valid(validate(engine, "room", path=far, coords="world"))
    assert v.invalid_indices == [1, 2, 3] and "outside" in v.reason
    # (0, 0) m is the map's corner point: a pose on it stands in an outside cell too
    assert ok_valid(validate(engine, "room", path=[[0.0, 0.0]], coords="world")).invalid_indices == [0]
    big = [[i % 30, 0] for i in range(65536)]
    v = ok_valid(validate(engine, "room", path=big))
    assert not v.valid  # jumps from row 29 back to 0
    assert err(validate(engine, "room", path=big + [[0, 0]])).name == "INVALID_REQUEST"
    v = ok_valid(validate(engine, "room", path=[[2**63 - 1, -2**63]]))
    assert v.invalid_indices == [0]
