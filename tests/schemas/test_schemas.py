"""The wire contract: models, codec, keys, error codes and the exported JSON Schema."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import mu_schemas as s
from mu_schemas import jsonschema as js

ROOT = Path(__file__).resolve().parents[2]


def _decode_err(model, obj):
    limit = s.limits.max_payload_for("update" if model is s.MapUpdate else "plan")
    with pytest.raises(s.DecodeError) as info:
        s.decode(model, obj if isinstance(obj, bytes) else s.packb(obj), max_bytes=limit)
    assert info.value.code is s.ErrorCode.INVALID_REQUEST
    return info.value.message


# ---------------------------------------------------------------- error codes

def test_error_codes_have_nav2_names_values_and_phrases():
    names = [c.name for c in s.ErrorCode]
    assert names == [
        "UNKNOWN", "INVALID_REQUEST", "UNKNOWN_MAP", "START_OUTSIDE_MAP", "GOAL_OUTSIDE_MAP",
        "START_OCCUPIED", "GOAL_OCCUPIED", "NO_VALID_PATH", "TIMEOUT", "OVERLOADED", "STALE_VERSION",
        "MEMORY_BUDGET_EXCEEDED",
    ]
    assert [int(c) for c in s.ErrorCode] == list(range(12))
    assert all(c.phrase and isinstance(c.phrase, str) for c in s.ErrorCode)
    assert len({c.phrase for c in s.ErrorCode}) == 12
    assert s.ErrorCode(7) is s.ErrorCode.NO_VALID_PATH


def test_error_code_from_core_exception_names():
    from mu_service.planner import errors as core

    for cls in (core.InvalidRequest, core.StartOutsideMap, core.GoalOutsideMap, core.StartOccupied,
                core.GoalOccupied, core.NoValidPath, core.MemoryBudgetExceeded, core.PlannerError):
        assert s.ErrorCode.from_name(cls.code).name == cls.code
    assert s.ErrorCode.from_name("NOT_A_CODE") is s.ErrorCode.UNKNOWN


# ---------------------------------------------------------------- keys

@pytest.mark.parametrize("name", ["cave", "a", "Map_1.v2-x", "0", "x" * 64])
def test_valid_map_names(name):
    assert s.is_valid_map_name(name)
    assert s.plan_key(name) == f"mu/maps/{name}/plan"
    assert s.parse_map_key(s.update_key(name)) == (name, "update")


@pytest.mark.parametrize("name", ["", "-a", ".a", "a/b", "*", "a*", "$*", "a b", "x" * 65, "é", "a?", "a#"])
def test_invalid_map_names(name):
    assert not s.is_valid_map_name(name)
    with pytest.raises(ValueError, match="invalid map name"):
        s.plan_key(name)


def test_key_layout():
    assert s.info_key("cave") == "mu/maps/cave/info"
    assert s.field_key("cave") == "mu/maps/cave/field"
    assert s.events_key("cave") == "mu/maps/cave/events"
    assert s.STATUS_KEY == "mu/status"
    assert s.liveliness_key("abc") == "mu/service/abc"
    assert s.keys.map_glob("plan") == "mu/maps/*/plan"
    assert s.parse_map_key("mu/maps/cave/nope") is None
    assert s.parse_map_key("mu/maps/a/b/plan") is None
    assert s.parse_map_key("mu/maps/*/plan") == ("*", "plan")
    with pytest.raises(ValueError):
        s.liveliness_key("a/b")


# ---------------------------------------------------------------- codec

def test_roundtrip_every_message_kind():
    t = s.Timings(queued_ms=0.1, solve_ms=0.2, total_ms=0.4)
    msgs = [
        s.PlanRequest(start=(1, 2), goal=(3, 4), id="r1", deadline_ms=50.0, min_version=2),
        s.PlanRequest(start=(0.5, -1.25), goals=[(1.0, 2.0), (3, 4)], coords="world", id=7),
        s.PlanReply(map="cave", id=3, version=2, cells=[(1, 2), (2, 3)], world=[(0.1, 0.2), (0.3, 0.4)],
                    start=(1, 2), goal=(2, 3), n_steps=1, length=math.sqrt(2), d_min=1.0, d_avg=1.5,
                    resolution=0.05, cache_hit=True, timings=t),
        s.MapInfo(name="cave", width=4, height=3, resolution=0.05, origin=(0.0, 0.0, 0.0), version=0,
                  ready_version=0, n_free=5, free_space_hash="ab", source="maps/cave.png"),
        s.FieldRequest(goal=(1, 1), downsample=2, format="png"),
        s.FieldReply(map="cave", version=1, goals=[(1, 1)], shape=(2, 2), downsample=2, format="f32",
                     data=b"\x00" * 16, residual=1e-9, cache_hit=False, timings=t),
        s.MapUpdate(set_occupied=[(1, 1)], set_free=[(2, 2)], rects=[s.Rect(r0=0, c0=0, r1=1, c1=1, occupied=False)],
                    base_version=3, id="u"),
        s.MapUpdate(grid=s.GridData(height=2, width=3, data=bytes([0, 1, 0, 0, 0, 1]))),
        s.UpdateAck(map="cave", version=4, previous_version=3, changed=2, n_free=3, free_space_hash="cd",
                    persisted=True),
        s.MapEvent(map="cave", version=4, previous_version=3, occupied=[(1, 1)], freed=[], truncated=False,
                   bbox=(1, 1, 1, 1), n_free=3, free_space_hash="cd"),
        s.ErrorReply(code=s.ErrorCode.NO_VALID_PATH, message="walled in", details={"start": [1, 2]}, version=3),
    ]
    for msg in msgs:
        data = s.encode(msg)
        assert isinstance(data, bytes)
        back = s.decode(type(msg), data)
        assert back == msg
        # plain msgpack sees a map with string keys: raw clients need nothing else
        raw = msgpack.unpackb(data, raw=False)
        assert isinstance(raw, dict) and raw["protocol"] == s.PROTOCOL_VERSION


def test_error_reply_wire_form_is_plain_ints_and_strings():
    raw = msgpack.unpackb(s.encode(s.ErrorReply(code=s.ErrorCode.OVERLOADED, message="full")), raw=False)
    assert raw["code"] == 9 and type(raw["code"]) is int
    assert raw["name"] == "OVERLOADED"


def test_empty_payload_allowed_only_when_asked():
    assert s.decode(s.InfoRequest, b"", allow_empty=True) == s.InfoRequest()
    assert "empty payload" in _decode_err(s.PlanRequest, b"")


@pytest.mark.parametrize("raw", [b"\xc1", b"\x93\x01", b"\x81\xa1a", b"\xd4\x05\x00", b"\x81\x01\x02",
                                 b"\x92\x01\x02", b"\xa3abc", b"\x81\xa1a\xc1"])
def test_malformed_msgpack_is_invalid_request(raw):
    _decode_err(s.PlanRequest, raw)


@pytest.mark.parametrize("raw, reason", [(b"\xc1\xff\x00", "0xc1 is never used"),
                                        (b"\x91" * 50_000, "nested deeper than the decoder's limit"),
                                        (b"\x92\x01", "incomplete input")])
def test_malformed_msgpack_says_what_is_wrong(raw, reason):
    # msgpack raises FormatError and StackError without a message: the reply still gives one
    msg = _decode_err(s.PlanRequest, raw)
    assert msg.startswith("malformed msgpack: ") and reason in msg and not msg.endswith(": ")


def test_oversized_payload_rejected_before_decoding():
    big = s.packb({"start": [1, 2], "goal": [3, 4], "id": "x" * (s.limits.MAX_PAYLOAD_BYTES)})
    assert "exceeds the limit" in _decode_err(s.PlanRequest, big)


@pytest.mark.parametrize("obj, text", [
    ({"start": [1, 2]}, "exactly one of 'goal' and 'goals'"),
    ({"start": [1, 2], "goal": [1, 1], "goals": [[2, 2]]}, "exactly one"),
    ({"start": [1.5, 2], "goal": [1, 1]}, "integers"),
    ({"start": [1, 2], "goal": [1.0, 1]}, "integers"),
    ({"start": [float("nan"), 2], "goal": [1, 1], "coords": "world"}, "finite"),
    ({"start": [float("inf"), 2], "goal": [1, 1], "coords": "world"}, "finite"),
    ({"start": [1, 2], "goal": [1, 1], "bogus": 1}, "Extra inputs"),
    ({"start": [True, 2], "goal": [1, 1]}, "number"),
    ({"start": ["1", 2], "goal": [1, 1]}, "number"),
    ({"start": [1, 2, 3], "goal": [1, 1]}, "at most 2"),
    ({"start": [1, 2], "goal": [1, 1], "protocol": 2}, "protocol version 2"),
    ({"start": [1, 2], "goal": [1, 1], "coords": "pixels"}, "coords"),
    ({"start": [1, 2], "goals": []}, "goals"),
    ({"start": [1, 2], "goals": [[1, 1]] * (s.limits.MAX_GOALS + 1)}, "goals"),
    ({"start": [1, 2], "goal": [1, 1], "deadline_ms": -1}, "deadline_ms"),
    ({"start": [1, 2], "goal": [1, 1], "deadline_ms": float("nan")}, "deadline_ms"),
    ({"start": [1, 2], "goal": [1, 1], "id": "x" * 129}, "id"),
    ({"start": [1, 2], "goal": [1, 1], "min_version": -1}, "min_version"),
])
def test_bad_plan_requests(obj, text):
    assert text in _decode_err(s.PlanRequest, obj)


def test_world_coordinates_accept_ints_and_floats():
    r = s.decode(s.PlanRequest, s.packb({"start": [1, 2.5], "goal": [-3.0, 4], "coords": "world"}))
    assert r.start == (1, 2.5) and r.goal_list() == [(-3.0, 4)]


def test_huge_cells_pass_schema_and_are_left_to_range_checks():
    r = s.decode(s.PlanRequest, s.packb({"start": [2**62, -(2**62)], "goal": [0, 0]}))
    assert r.start == (2**62, -(2**62))


@pytest.mark.parametrize("obj, text", [
    ({}, "empty update"),
    ({"set_occupied": [], "set_free": []}, "empty update"),
    ({"set_occupied": [[1, 1]], "grid": {"height": 1, "width": 1, "data": b"\x00"}}, "not both"),
    ({"grid": {"height": 2, "width": 2, "data": b"\x00"}}, "expected height*width"),
    ({"grid": {"height": 0, "width": 2, "data": b""}}, "height"),
    ({"grid": {"height": 9000, "width": 9000, "data": b""}}, "exceeds"),
    ({"grid": {"height": 20000, "width": 20, "data": b""}}, "less than or equal to 16384"),
    ({"rects": [{"r0": 2, "c0": 0, "r1": 1, "c1": 0}]}, "r0 <= r1"),
    ({"set_occupied": [[1, 1.0]]}, "integer"),
    ({"set_occupied": [[1]]}, "set_occupied"),
    ({"set_occupied": [[0, 0]] * (s.limits.MAX_UPDATE_CELLS + 1)}, "set_occupied"),
    ({"set_occupied": [[1, 1]], "base_version": -2}, "base_version"),
    ({"set_occupied": [[1, 1]], "rects": [{"r0": 0, "c0": 0, "r1": 0, "c1": 0, "occupied": 1}]}, "occupied"),
])
def test_bad_updates(obj, text):
    msg = _decode_err(s.MapUpdate, s.packb(obj))
    assert text in msg, msg


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_escape_as_other_exceptions(data):
    for model in (s.PlanRequest, s.MapUpdate, s.FieldRequest, s.InfoRequest):
        try:
            s.decode(model, data, allow_empty=model is s.InfoRequest)
        except s.DecodeError as exc:
            assert exc.code is s.ErrorCode.INVALID_REQUEST


# ---------------------------------------------------------------- JSON Schema

def test_exported_json_schema_is_up_to_date():
    for stem, schema in js.all_schemas().items():
        path = ROOT / "schemas" / f"{stem}.json"
        assert path.exists(), f"run python -m mu_schemas.jsonschema: {path} missing"
        assert json.loads(path.read_text()) == json.loads(json.dumps(schema)), f"{path} is stale"


def test_json_schema_describes_the_plan_request():
    schema = js.schema_of(s.PlanRequest)
    assert {"start", "goal", "goals", "coords", "id", "deadline_ms", "map", "protocol"} <= set(schema["properties"])
    assert schema["required"] == ["start"]
    assert schema["additionalProperties"] is False
    codes = js.all_schemas()["error_codes"]
    assert codes["x-names"]["STALE_VERSION"] == 10


# ---------------------------------------------------------------- typing

@pytest.mark.skipif(shutil.which("mypy") is None, reason="mypy not installed")
def test_mypy_strict_clean():
    out = subprocess.run([sys.executable, "-m", "mypy", "--strict", str(ROOT / "schemas" / "mu_schemas")],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr


def test_all_is_explicit_and_complete():
    for name in s.__all__:
        assert hasattr(s, name), name
    public = {n for n in dir(s) if not n.startswith("_") and n not in ("annotations",)}
    submodules = {"codec", "errors", "keys", "limits", "messages", "jsonschema", "fastpath", "runtime", "status"}
    assert public - set(s.__all__) <= submodules
