"""mu_schemas.fastpath agrees with the pydantic models it shortcuts.

* simple_plan_request: whenever it returns values, PlanRequest accepts the same
  payload with exactly those values (and the defaults the shortcut implies); on
  payloads of the simple form it always returns values.
* pack_plan_request: byte for byte encode(PlanRequest(...)).
* plan_reply_fields: whenever it returns fields, PlanReply accepts the payload and
  model_dump() equals them (values and types).
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

import mu_schemas as s
from mu_schemas.fastpath import pack_plan_request, plan_reply_fields, simple_plan_request

BIG = 2**63

# ------------------------------------------------------------------ values
ints = st.one_of(st.integers(-3, 70), st.sampled_from([BIG, -BIG, BIG + 1, -BIG - 1, 2**64 - 1]),
                 st.integers(-(2**64) + 1, 2**64 - 1))
scalars = st.one_of(ints, st.floats(allow_nan=True, allow_infinity=True), st.booleans(), st.none(),
                    st.text(max_size=5), st.binary(max_size=3))
cells = st.one_of(st.lists(ints, min_size=2, max_size=2), st.lists(scalars, max_size=3), scalars,
                  st.lists(st.lists(ints, min_size=2, max_size=2), min_size=1, max_size=2))
ids = st.one_of(st.none(), ints, st.text(max_size=130), st.sampled_from(["x" * 128, "x" * 129, "é" * 128]),
                scalars)
deadlines = st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 70_000),
                      st.sampled_from([0, 0.0, 60_000, 60_000.0, 60_000.000001, 5e-324, -0.0, True, "5"]), scalars)
versions = st.one_of(st.none(), st.integers(-3, 2**64 - 1), scalars)

FIELDS = {
    "protocol": st.one_of(st.just(1), st.sampled_from([0, 2, 1.0, True, "1"]), scalars),
    "map": st.one_of(st.none(), st.sampled_from(["cave", "other", ""]), scalars),
    "start": cells, "goal": cells,
    "goals": st.one_of(st.none(), st.lists(st.lists(ints, min_size=2, max_size=2), max_size=2), scalars),
    "coords": st.one_of(st.sampled_from(["cell", "world", "Cell"]), scalars),
    "robot_radius": st.one_of(st.none(), st.floats(-1, 11), scalars),
    "robot": st.one_of(st.none(), st.text(max_size=3), scalars),
    "tolerance": st.one_of(st.none(), st.floats(-1, 11), scalars),
    "stencil": st.one_of(st.sampled_from(["uniform", "isotropic", "other"]), scalars),
    "id": ids, "deadline_ms": deadlines, "min_version": versions,
    "smooth": st.one_of(st.booleans(), st.sampled_from([0, 1, "false"]), scalars),
    "goal_yaw": st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True), ints,
                          st.sampled_from([0, -0.0, 3.14159, BIG, BIG + 1, True])),
    "fresh": st.one_of(st.booleans(), st.sampled_from([0, 1, "false"]), scalars),
    "packed": st.one_of(st.booleans(), st.sampled_from([0, 1, "true"]), scalars),
    "extra": scalars,
}


@st.composite
def plan_payloads(draw):
    keys = draw(st.sets(st.sampled_from(sorted(FIELDS)), max_size=len(FIELDS)))
    obj = {k: draw(FIELDS[k]) for k in keys}
    # mostly the plausible core of a request, so that many draws are (nearly) valid
    if draw(st.booleans()):
        obj.setdefault("start", draw(st.lists(st.integers(-2, 70), min_size=2, max_size=2)))
        obj.setdefault("goal", draw(st.lists(st.integers(-2, 70), min_size=2, max_size=2)))
        for k in ("goals", "coords", "robot_radius", "robot", "tolerance", "stencil", "smooth", "extra"):
            if k in obj and draw(st.booleans()):
                del obj[k]
    return obj


def on_the_wire(obj):
    """The payload as the service decodes it (tuples become lists, bytes stay bytes)."""
    try:
        return s.unpackb(s.packb(obj))
    except (s.DecodeError, OverflowError, TypeError, ValueError):
        return None


def model(obj):
    try:
        return s.PlanRequest.model_validate(obj)
    except ValidationError:
        return None


def same(a, b):
    """Equal values of the same types (1 != 1.0 != True here; a NaN is the same as a NaN)."""
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and type(b) is float and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def check_request(obj):
    fast = simple_plan_request(obj)
    ref = model(obj)
    if fast is None:
        return ref
    assert ref is not None, f"fast path accepted a payload the model rejects: {obj!r}"
    got = (fast.map, fast.start, fast.goal, fast.id, fast.deadline_ms, fast.min_version, fast.goal_yaw, fast.packed)
    want = (ref.map, tuple(ref.start), tuple(ref.goal), ref.id, ref.deadline_ms, ref.min_version, ref.goal_yaw,
            ref.packed)
    assert same(got, want), (got, want)
    assert (ref.goals, ref.coords, ref.robot, ref.robot_radius, ref.tolerance, ref.stencil, ref.smooth,
            ref.protocol) == (None, "cell", None, None, None, "uniform", False, 1)
    return ref


@settings(max_examples=3000, deadline=None)
@given(plan_payloads())
def test_simple_plan_request_never_accepts_what_the_model_would_not(obj):
    wire = on_the_wire(obj)
    if wire is not None:
        check_request(wire)
    check_request(obj)


simple = st.fixed_dictionaries(
    {"start": st.lists(st.integers(-BIG, BIG), min_size=2, max_size=2),
     "goal": st.lists(st.integers(-BIG, BIG), min_size=2, max_size=2)},
    optional={"protocol": st.just(1), "map": st.one_of(st.none(), st.text(max_size=8)),
              "id": st.one_of(st.none(), st.integers(-(2**63), 2**64 - 1), st.text(max_size=128)),
              "deadline_ms": st.one_of(st.none(), st.integers(1, 60_000),
                                       st.floats(min_value=5e-324, max_value=60_000.0)),
              "min_version": st.one_of(st.none(), st.integers(0, 2**64 - 1)),
              "goals": st.none(), "coords": st.just("cell"), "robot": st.none(), "robot_radius": st.none(),
              "tolerance": st.none(), "stencil": st.just("uniform"), "smooth": st.just(False),
              "goal_yaw": st.one_of(st.none(), st.floats(allow_nan=False, allow_infinity=False),
                                    st.integers(-BIG, BIG)),
              "packed": st.booleans()})


@settings(max_examples=1000, deadline=None)
@given(simple)
def test_simple_requests_take_the_fast_path(obj):
    assert simple_plan_request(obj) is not None
    assert check_request(obj) is not None


@settings(max_examples=1000, deadline=None)
@given(st.lists(st.integers(-BIG, BIG), min_size=2, max_size=2), st.lists(st.integers(-BIG, BIG), min_size=2, max_size=2),
       st.one_of(st.none(), st.integers(-(2**63), 2**63), st.text(max_size=128)),
       st.one_of(st.none(), st.floats(min_value=1e-300, max_value=60_000.0)),
       st.one_of(st.none(), st.integers(0, 2**63)),
       st.one_of(st.none(), st.floats(allow_nan=False, allow_infinity=False)), st.booleans())
def test_pack_plan_request_is_the_model_encoding(start, goal, rid, deadline, minv, yaw, packed):
    ref = s.encode(s.PlanRequest(start=tuple(start), goal=tuple(goal), id=rid, deadline_ms=deadline,
                                 min_version=minv, goal_yaw=yaw, packed=packed))
    assert pack_plan_request(tuple(start), tuple(goal), id=rid, deadline_ms=deadline, min_version=minv,
                             goal_yaw=yaw, packed=packed) == ref


# ------------------------------------------------------------------ replies
def reply_obj(**over):
    obj = {
        "protocol": 1, "map": "cave", "id": None, "version": 3, "field_version": 2,
        "cells": [[1, 2], [2, 3], [3, 3]],
        "world": [[0.125, 2.875], [0.175, 2.825], [0.175, 2.775]], "start": [1, 2], "goal": [3, 3],
        "n_steps": 2, "length": 2.414213562373095, "d_min": 1.0, "d_avg": 1.4714045207910316,
        "resolution": 0.05, "cache_hit": True,
        "timings": {"queued_ms": 0.01, "solve_ms": 0.02, "total_ms": 0.05},
        "robot_radius": 0.0, "smooth_world": None, "stencil": "uniform",
        "yaw": [0.7853981633974483, -0.7853981633974483, -1.5707963267948966], "smooth_yaw": None,
    }
    obj.update(over)
    return obj


def check_reply(obj):
    fast = plan_reply_fields(obj)
    try:
        ref = s.PlanReply.model_validate(obj)
    except ValidationError:
        ref = None
    if fast is None:
        return ref
    assert ref is not None, f"fast reply path accepted what the model rejects: {obj!r}"
    want = ref.unpacked().model_dump()  # a packed reply: the fields as the model unpacks them
    assert set(fast) == set(want)
    for k in want:
        assert same(fast[k], want[k]) if not isinstance(want[k], dict) else (
            set(fast[k]) == set(want[k]) and all(same(fast[k][j], want[k][j]) for j in want[k])), (k, fast[k], want[k])
    return ref


def test_plain_reply_takes_the_fast_path():
    assert plan_reply_fields(reply_obj()) is not None
    check_reply(reply_obj())
    check_reply(reply_obj(id="r-1", length=3, d_min=1, world=[[0, 1], [2, 3], [4, 5]]))


REPLY_MUTATIONS = {
    "protocol": st.one_of(st.sampled_from([0, 2, 1.0, True]), scalars),
    "map": scalars, "id": ids, "version": st.one_of(ints, scalars, st.just(3.0)),
    "field_version": st.one_of(ints, scalars, st.just(2.0), st.none()),
    "cells": st.one_of(st.lists(cells, max_size=3), scalars),
    "world": st.one_of(st.lists(st.one_of(st.lists(scalars, max_size=3),
                                          st.lists(st.floats(), min_size=2, max_size=2)), max_size=3), scalars),
    "start": cells, "goal": cells, "n_steps": st.one_of(ints, scalars),
    "length": scalars, "d_min": scalars, "d_avg": scalars, "resolution": scalars, "cache_hit": scalars,
    "timings": st.one_of(scalars, st.dictionaries(st.sampled_from(["queued_ms", "solve_ms", "total_ms", "x"]),
                                                  scalars, max_size=4)),
    "robot_radius": scalars, "smooth_world": st.one_of(st.none(), st.lists(st.lists(st.floats(), min_size=2,
                                                                                    max_size=2), max_size=2)),
    "stencil": scalars,
    "yaw": st.one_of(scalars, st.lists(st.one_of(st.floats(), ints, scalars), max_size=3)),
    "smooth_yaw": st.one_of(st.none(), scalars, st.lists(st.floats(), max_size=2)),
}


@st.composite
def mutated_replies(draw):
    obj = reply_obj()
    for k in draw(st.sets(st.sampled_from(sorted(REPLY_MUTATIONS)), max_size=4)):
        obj[k] = draw(REPLY_MUTATIONS[k])
    for k in draw(st.sets(st.sampled_from(sorted(obj)), max_size=1)):
        del obj[k]
    if draw(st.integers(0, 9)) == 0:
        obj["extra"] = 1
    return obj


@settings(max_examples=3000, deadline=None)
@given(mutated_replies())
def test_plan_reply_fields_never_accepts_what_the_model_would_not(obj):
    check_reply(obj)
    wire = on_the_wire(obj)
    if wire is not None:
        check_reply(wire)


def test_replies_of_older_services_without_field_version_take_the_model_path():
    old = reply_obj()
    del old["field_version"]
    assert plan_reply_fields(old) is None
    assert s.PlanReply.model_validate(old).field_version is None


def test_fresh_is_sent_only_when_true():
    plain = s.unpackb(s.encode(s.PlanRequest(start=(1, 2), goal=(3, 4))))
    assert "fresh" not in plain  # a service that predates it accepts the request
    assert s.unpackb(s.encode(s.PlanRequest(start=(1, 2), goal=(3, 4), fresh=True)))["fresh"] is True
    assert simple_plan_request({"start": [1, 2], "goal": [3, 4], "fresh": True}) is None
    assert simple_plan_request({"start": [1, 2], "goal": [3, 4], "fresh": False}) is not None


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
def test_non_finite_reply_floats_take_the_model_path(value):
    assert plan_reply_fields(reply_obj(length=value)) is None
    assert s.PlanReply.model_validate(reply_obj(length=value)) is not None


# ------------------------------------------------------------------ packed paths
def packed_obj(**over):
    """reply_obj() in the packed form (PlanRequest.packed)."""
    plain = reply_obj()
    obj = reply_obj(cells=b"".join(s.PACKED_CELL.pack(*c) for c in plain["cells"]),
                    world=b"".join(s.PACKED_POINT.pack(*p) for p in plain["world"]),
                    yaw=b"".join(s.PACKED_YAW.pack(v) for v in plain["yaw"]))
    obj.update(over)
    return obj


def test_packed_reply_takes_the_fast_path_with_the_plain_replys_values():
    fast, plain = plan_reply_fields(packed_obj()), plan_reply_fields(reply_obj())
    assert fast is not None and plain is not None
    for k in plain:
        assert same(fast[k], plain[k]) if not isinstance(plain[k], dict) else fast[k] == plain[k], k
    ref = s.PlanReply.model_validate(packed_obj())
    assert ref.is_packed and not s.PlanReply.model_validate(reply_obj()).is_packed
    assert ref.unpacked().model_dump() == s.PlanReply.model_validate(reply_obj()).model_dump()
    check_reply(packed_obj())
    check_reply(s.unpackb(s.packb(packed_obj())))  # bytes stay bytes on the wire


@pytest.mark.parametrize("over, why", [
    ({"cells": b"\x00" * 23}, "not a whole number"),             # 2 cells and 7 bytes
    ({"world": b"\x00" * 32}, "world has 2 items for 3 cells"),
    ({"yaw": b"\x00" * 16}, "yaw has 2 items for 3 cells"),
    ({"world": [[0.0, 1.0], [1.0, 2.0], [2.0, 3.0]]}, "cells is packed but world is not"),
    ({"yaw": [0.0, 1.0, 2.0]}, "cells is packed but yaw is not"),
    ({"smooth_world": [[0.0, 1.0]], "smooth_yaw": b"\x00" * 8}, "smooth_world"),
    ({"smooth_world": b"\x00" * 32, "smooth_yaw": b"\x00" * 8}, "smooth_yaw has 1 items for 2"),
])
def test_malformed_packed_replies_are_refused_by_name(over, why):
    assert plan_reply_fields(packed_obj(**over)) is None
    with pytest.raises(ValidationError, match=why):
        s.PlanReply.model_validate(packed_obj(**over))


def test_a_packed_field_in_an_array_reply_is_refused():
    with pytest.raises(ValidationError, match="world is packed but cells is not"):
        s.PlanReply.model_validate(reply_obj(world=b"\x00" * 48))
    assert plan_reply_fields(reply_obj(world=b"\x00" * 48)) is None


PACKED_MUTATIONS = {
    "cells": st.one_of(st.binary(max_size=40), st.lists(cells, max_size=3), scalars),
    "world": st.one_of(st.binary(max_size=64), scalars),
    "yaw": st.one_of(st.binary(max_size=40), st.lists(st.floats(), max_size=3), scalars),
    "smooth_world": st.one_of(st.none(), st.binary(max_size=40)),
    "smooth_yaw": st.one_of(st.none(), st.binary(max_size=24)),
}


@settings(max_examples=1500, deadline=None)
@given(st.dictionaries(st.sampled_from(sorted(PACKED_MUTATIONS)), st.just(None), max_size=3), st.data())
def test_packed_plan_reply_fields_never_accepts_what_the_model_would_not(keys, data):
    obj = packed_obj(**{k: data.draw(PACKED_MUTATIONS[k]) for k in keys})
    check_reply(obj)


def test_packed_is_sent_only_when_true():
    assert "packed" not in s.unpackb(s.encode(s.PlanRequest(start=(1, 2), goal=(3, 4))))
    assert s.unpackb(s.encode(s.PlanRequest(start=(1, 2), goal=(3, 4), packed=True)))["packed"] is True
    assert simple_plan_request({"start": [1, 2], "goal": [3, 4], "packed": True}).packed is True
    assert simple_plan_request({"start": [1, 2], "goal": [3, 4], "packed": 1}) is None


def test_a_reply_with_a_nan_is_compared_as_the_model_reads_it():
    """Hypothesis found this draw on a fresh clone: both paths accept a NaN coordinate
    (pydantic floats allow it) and must give the same fields; NaN != NaN is no mismatch."""
    assert check_reply(reply_obj(world=[[0.0, math.nan]], field_version=0)) is not None
