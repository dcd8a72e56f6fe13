"""Unit tests of the client's I/O-free half: request building, reply decoding, errors,
plans, version history.  No Zenoh involved."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

import mu_client
from mu_client import errors as E
from mu_client._base import BaseClient, Call, ClientState, Plan, PlanSpec, decode_error_reply
from mu_client.grids import VersionHistory, free_space_hash, load_grid
from mu_schemas import (
    PROTOCOL_VERSION,
    ErrorCode,
    GridData,
    MapUpdate,
    PlanRequest,
    decode,
    limits,
    packb,
)

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]


def _reply(**over):
    base = {
        "protocol": PROTOCOL_VERSION, "map": "cave", "id": 7, "version": 3,
        "cells": [[1, 1], [1, 2], [2, 3]], "world": [[0.1, 0.2], [0.1, 0.3], [0.2, 0.4]],
        "start": [1, 1], "goal": [2, 3], "n_steps": 2, "length": 2.0, "d_min": 1.0, "d_avg": 1.5,
        "resolution": 0.05, "cache_hit": True,
        "timings": {"queued_ms": 0.1, "solve_ms": 0.2, "total_ms": 0.4},
    }
    base.update(over)
    return packb(base)


def _error(code: int, message: str = "boom", **over) -> bytes:
    body = {"protocol": PROTOCOL_VERSION, "code": code, "name": "", "message": message, "details": {"x": 1},
            "id": None, "map": "cave", "version": 4}
    body.update(over)
    return packb(body)


def test_every_error_code_has_its_class():
    assert set(E.ERROR_CLASSES) == set(ErrorCode)
    names = {ErrorCode.NO_VALID_PATH: "NoValidPath", ErrorCode.START_OCCUPIED: "StartOccupied",
             ErrorCode.START_OUTSIDE_MAP: "StartOutsideMap", ErrorCode.GOAL_OCCUPIED: "GoalOccupied",
             ErrorCode.GOAL_OUTSIDE_MAP: "GoalOutsideMap", ErrorCode.UNKNOWN_MAP: "UnknownMap",
             ErrorCode.INVALID_REQUEST: "InvalidRequest", ErrorCode.TIMEOUT: "Timeout",
             ErrorCode.OVERLOADED: "Overloaded", ErrorCode.STALE_VERSION: "StaleVersion",
             ErrorCode.MEMORY_BUDGET_EXCEEDED: "MemoryBudgetExceeded", ErrorCode.UNKNOWN: "UnknownError"}
    for code, cls in E.ERROR_CLASSES.items():
        assert cls.__name__ == names[code]
        assert issubclass(cls, E.PlanError) and issubclass(cls, E.MuError)
        assert not issubclass(cls, E.TransportError)
        assert getattr(mu_client, cls.__name__) is cls
    for cls in (E.NoService, E.ZenohError, E.QueryTimeout):
        assert issubclass(cls, E.TransportError) and not issubclass(cls, E.PlanError)


def test_hierarchy_is_at_the_top_of_the_errors_module():
    src = inspect.getsource(E)
    first_def = src.index("\nclass ")
    assert "class MuError" in src[first_def:first_def + 40]
    doc = E.__doc__ or ""
    for name in ("PlanError", "NoValidPath", "TransportError", "NoService", "QueryTimeout"):
        assert name in doc


@pytest.mark.parametrize("code", list(ErrorCode))
def test_error_reply_decodes_to_typed_exception(code):
    err = decode_error_reply(_error(int(code)), "mu/maps/cave/plan")
    assert type(err) is E.ERROR_CLASSES[code]
    assert err.code is code and err.name == code.name
    assert err.message == "boom" and err.details == {"x": 1} and err.version == 4
    assert code.name in str(err)


def test_error_reply_edge_cases():
    assert isinstance(decode_error_reply(b"Timeout"), E.QueryTimeout)
    assert isinstance(decode_error_reply(b"\xc1garbage"), E.ZenohError)
    future = decode_error_reply(_error(99, "from the future"))
    assert type(future) is E.PlanError and future.details["wire_code"] == 99
    assert E.error_for_code(99) is E.PlanError


def test_plan_call_payload_and_decode():
    client = BaseClient(timeout=2.0)
    call = client._plan_call("cave", (np.int64(1), 1), (2, 3), id="r1", min_version=2)
    assert call.key == "mu/maps/cave/plan" and call.idempotent
    req = decode(PlanRequest, call.payload)
    assert req.start == (1, 1) and req.goal == (2, 3) and req.id == "r1" and req.min_version == 2
    assert req.deadline_ms == 2000.0
    assert call.zenoh_timeout > 2.0 and call.budget == 2.0
    plan = call.finish(True, _reply(), 1.25)
    assert isinstance(plan, Plan)
    assert plan.cells == ((1, 1), (1, 2), (2, 3)) and plan.version == 3 and plan.latency_ms == 1.25
    assert plan.length_m == pytest.approx(0.1)
    d = plan.to_dict()
    assert d["cells"] == [[1, 1], [1, 2], [2, 3]] and d["map_version"] == 3
    assert {"n_steps", "length", "d_min", "d_avg"} <= set(d["metrics"])
    with pytest.raises(E.NoValidPath):
        call.finish(False, _error(int(ErrorCode.NO_VALID_PATH)), 1.0)
    with pytest.raises(E.ZenohError):
        call.finish(True, b"\x93\x01\x02\x03", 1.0)


def test_world_and_goal_sets():
    client = BaseClient()
    req = decode(PlanRequest, client._plan_call("cave", (0.5, 1), None, goals=[(1, 2), (3.5, 4)],
                                                coords="world").payload)
    assert req.coords == "world" and req.goal is None and len(req.goals) == 2
    assert client._plan_call("cave", (1, 2), (3, 4), timeout=120).payload  # deadline capped
    assert decode(PlanRequest, client._plan_call("cave", (1, 2), (3, 4), timeout=120).payload
                  ).deadline_ms == limits.MAX_DEADLINE_MS


@pytest.mark.parametrize("kwargs", [
    dict(map="cave", start=(1.5, 2), goal=(3, 4)),            # float cell
    dict(map="bad/name", start=(1, 2), goal=(3, 4)),           # key grammar
    dict(map="cave", start=(1, 2), goal=None),                 # no goal
    dict(map="cave", start=(1, 2, 3), goal=(3, 4)),            # not a pair
    dict(map="cave", start=(float("nan"), 2.0), goal=(3, 4), coords="world"),
])
def test_invalid_requests_fail_client_side(kwargs):
    with pytest.raises(E.InvalidRequest):
        BaseClient()._plan_call(**kwargs)


def test_no_reply_is_timeout_or_no_service():
    call = BaseClient(timeout=1.0)._info_call("cave", None)
    assert isinstance(call.no_reply(1.0), E.QueryTimeout)
    err = call.no_reply(0.001, matched=False)
    assert isinstance(err, E.NoService) and err.sent is False
    assert call.no_reply(0.5, matched=True).sent is True


def test_update_message_forms():
    client = BaseClient()
    key, payload = client._update_message("cave", set_occupied=[(1, 2)], rects=[(0, 0, 1, 1), (3, 3, 4, 4, False)])
    upd = decode(MapUpdate, payload, max_bytes=limits.MAX_UPDATE_PAYLOAD_BYTES)
    assert key == "mu/maps/cave/update" and upd.set_occupied == [(1, 2)]
    assert [r.occupied for r in upd.rects] == [True, False]
    grid = np.zeros((3, 4), dtype=bool)
    grid[1, 2] = True
    _, payload = client._update_message("cave", grid=grid, base_version=5)
    upd = decode(MapUpdate, payload, max_bytes=limits.MAX_UPDATE_PAYLOAD_BYTES)
    assert isinstance(upd.grid, GridData) and upd.grid.data[1 * 4 + 2] == 1 and upd.base_version == 5
    with pytest.raises(E.InvalidRequest):
        client._update_message("cave")  # empty
    with pytest.raises(E.InvalidRequest):
        client._update_message("cave", grid=grid, set_free=[(0, 0)])  # both forms
    call = client._update_call("cave", timeout=None, set_free=[(0, 0)])
    assert not call.idempotent


def test_plan_spec_forms():
    client = BaseClient()
    for spec in [PlanSpec("cave", (1, 2), (3, 4)), ("cave", (1, 2), (3, 4)),
                 {"map": "cave", "start": (1, 2), "goal": (3, 4)},
                 PlanRequest(map="cave", start=(1, 2), goal=(3, 4))]:
        req = decode(PlanRequest, client._spec_call(spec, None).payload)
        assert req.start == (1, 2) and req.goal == (3, 4)
    with pytest.raises(E.InvalidRequest):
        client._spec_call(PlanRequest(start=(1, 2), goal=(3, 4)), None)


def test_state_forbids_use_after_close():
    client = BaseClient()
    assert client.state is ClientState.OPEN
    assert client._mark_closed() and not client._mark_closed()
    assert client.state is ClientState.CLOSED
    with pytest.raises(E.ClientClosed):
        client._plan_call("cave", (1, 2), (3, 4))
    with pytest.raises(ValueError):
        BaseClient(timeout=0)


def test_plan_touches():
    plan = Call("plan", "k", b"", 1, 1, True, lambda d, lat: Plan.from_reply(
        decode(__import__("mu_schemas").PlanReply, d), lat)).finish(True, _reply(), 0)
    assert plan.touches([(1, 2)]) and not plan.touches([(5, 5)])
    assert plan.touches(bbox=(2, 0, 9, 9)) and not plan.touches(bbox=(3, 0, 9, 9))


def test_version_history():
    base = np.zeros((4, 5), dtype=bool)
    base[0, 0] = True
    h = VersionHistory(base, 10)
    assert h.path_valid([(1, 1), (2, 2)], 10) and not h.path_valid([(0, 0)], 10)
    assert not h.path_valid([(9, 9)], 10)  # outside
    h.apply(11, occupied=[(1, 1)])
    h.apply(12, freed=[(1, 1), (0, 0)])
    assert not h.path_valid([(1, 1)], 11) and h.path_valid([(1, 1)], 10) and h.path_valid([(1, 1), (0, 0)], 12)
    assert h.blocked_cells([(0, 0), (1, 1), (2, 2)], 11) == [(0, 0), (1, 1)]
    with pytest.raises(ValueError):
        h.apply(14, occupied=[(2, 2)])
    with pytest.raises(KeyError):
        h.path_valid([(1, 1)], 13)
    new = h.grid(12).copy()
    new[3, 4] = True
    h.apply_grid(13, new)
    assert np.array_equal(h.grid(13), new) and np.array_equal(h.current(), new)
    assert np.array_equal(h.grid(11), np.pad([[True, False], [False, True]], ((0, 2), (0, 3))))


def test_free_space_hash_matches_the_service():
    planner = pytest.importorskip("mu_service.planner")
    g = planner.GridMap.load(ROOT / "maps" / "cave.yaml")
    assert free_space_hash(g.occupied) == g.free_space_hash()
    assert np.array_equal(load_grid(ROOT / "maps" / "cave.yaml"), np.asarray(g.occupied))


def test_public_api():
    for name in mu_client.__all__:
        assert hasattr(mu_client, name), name
    assert (ROOT / "client" / "mu_client" / "py.typed").exists()
