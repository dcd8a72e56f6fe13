"""The client's shortcuts for plan requests and replies equal the model path.

* ``BaseClient._plan_call`` packs simple cell requests without the PlanRequest model:
  the same bytes as ``encode(PlanRequest(...))``, and the same InvalidRequest (type
  and message) for every argument the model rejects.
* ``_decode_plan`` checks plain replies by hand: the same Plan as
  ``Plan.from_reply(decode(PlanReply, ...))``, and the same error for every payload
  the model rejects.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import mu_client._base as B
from mu_client import errors as E
from mu_schemas import PlanReply, PlanRequest, decode, encode, limits, packb, plan_key

SMALL = st.one_of(st.integers(-3, 80), st.sampled_from([2**63, -(2**63), 2**63 + 1, 2**64]))
coord_item = st.one_of(SMALL, st.floats(allow_nan=True), st.booleans(), st.none(), st.text(max_size=2),
                       st.builds(np.int64, st.integers(-5, 80)), st.builds(np.float64, st.floats(0, 5)))
coord = st.one_of(st.tuples(SMALL, SMALL), st.lists(coord_item, max_size=3), st.tuples(coord_item, coord_item),
                  st.builds(lambda a, b: np.array([a, b]), st.integers(0, 60), st.integers(0, 60)))
ids = st.one_of(st.none(), st.integers(-(2**65), 2**65), st.text(max_size=130), st.booleans(), st.floats())
versions = st.one_of(st.none(), st.integers(-2, 2**64), st.booleans(), st.floats(0, 3))
timeouts = st.one_of(st.none(), st.floats(1e-3, 100.0), st.sampled_from([1e-320, 60.0, 61.0]))


def reference_call(client, map, start, goal, id, min_version, timeout, goal_yaw=None):
    """_plan_call as it was before the shortcut: always through the model."""
    t, zt = client._timeouts(timeout)
    try:
        key = plan_key(map)
        req = PlanRequest(start=B._xy(start, "cell"), goal=B._xy(goal, "cell"), goals=None, coords="cell",
                          id=id, min_version=min_version, deadline_ms=min(t * 1e3, limits.MAX_DEADLINE_MS),
                          goal_yaw=goal_yaw, packed=client.packed_paths)
    except (Exception,) as exc:  # the same classes _plan_call catches
        if isinstance(exc, (ValueError, TypeError, IndexError)):
            raise B._invalid(exc, "plan request") from None
        raise
    return key, encode(req), zt, t


def outcome(fn):
    try:
        return ("ok", fn())
    except Exception as exc:  # noqa: BLE001 - compared by type and text (an id beyond msgpack's
        return ("err", type(exc), str(exc))  # ints is an OverflowError on both paths)


@settings(max_examples=2000, deadline=None)
@given(st.sampled_from(["cave", "bad name", "*", "m-2"]), coord, coord, ids, versions, timeouts,
       st.one_of(st.none(), st.floats(), st.integers(-3, 3), st.sampled_from([2**64, "1", True])))
def test_plan_call_equals_the_model_path(map, start, goal, rid, minv, timeout, yaw):
    client = B.BaseClient()
    client.packed_paths = bool(minv) if isinstance(minv, int) else True  # both forms (the default: packed)
    got = outcome(lambda: (lambda c: (c.key, c.payload, c.zenoh_timeout, c.budget, c.decoder))(
        client._plan_call(map, start, goal, id=rid, min_version=minv, timeout=timeout, goal_yaw=yaw)))
    want = outcome(lambda: reference_call(client, map, start, goal, rid, minv, timeout, yaw))
    if want[0] == "ok":
        assert got[0] == "ok", got
        assert got[1][:4] == want[1]
        assert got[1][4] is B._decode_plan
    else:
        assert got == want


def reply_dict(**over):
    base = {
        "protocol": 1, "map": "cave", "id": 7, "version": 3,
        "cells": [[1, 1], [1, 2], [2, 3]], "world": [[0.1, 0.2], [0.1, 0.3], [0.2, 0.4]],
        "start": [1, 1], "goal": [2, 3], "n_steps": 2, "length": 2.0, "d_min": 1.0, "d_avg": 1.5,
        "resolution": 0.05, "cache_hit": True,
        "timings": {"queued_ms": 0.1, "solve_ms": 0.2, "total_ms": 0.4},
        "robot_radius": 0.0, "smooth_world": None, "stencil": "uniform",
        "yaw": [1.5707963267948966, 0.7853981633974483, 0.7853981633974483], "smooth_yaw": None,
    }
    base.update(over)
    return base


def reference_plan(data, latency):
    return B.Plan.from_reply(decode(PlanReply, data), latency)


def decode_outcome(fn, data):
    try:
        plan = fn(data, 1.5)
        return ("ok", repr(plan), [type(v) for v in vars(plan).values()])  # repr: NaN-safe, exact floats
    except Exception as exc:  # noqa: BLE001 - compared by type and text
        return ("err", type(exc), str(exc))


scalar = st.one_of(st.none(), st.integers(-2, 2**64 - 1), st.floats(), st.booleans(), st.text(max_size=3))
MUT = {
    "protocol": st.one_of(st.just(2), scalar), "map": scalar, "id": st.one_of(scalar, st.text(max_size=130)),
    "version": st.one_of(st.just(3.0), scalar), "n_steps": scalar, "length": scalar, "d_min": scalar,
    "d_avg": scalar, "resolution": scalar, "cache_hit": scalar, "robot_radius": scalar, "stencil": scalar,
    "smooth_world": st.one_of(st.none(), st.just([[0.0, 1.0]]), scalar),
    "yaw": st.one_of(st.lists(st.one_of(st.floats(), scalar), max_size=3), scalar),
    "smooth_yaw": st.one_of(st.none(), st.just([0.5]), scalar),
    "cells": st.one_of(st.lists(st.lists(st.one_of(st.integers(-3, 5), scalar), max_size=3), max_size=3), scalar),
    "world": st.one_of(st.lists(st.lists(st.one_of(st.floats(), scalar), max_size=3), max_size=3), scalar),
    "start": st.one_of(st.lists(st.integers(-3, 5), min_size=2, max_size=2), scalar),
    "goal": st.one_of(st.lists(st.integers(-3, 5), min_size=2, max_size=2), scalar),
    "timings": st.one_of(scalar, st.dictionaries(st.sampled_from(["queued_ms", "solve_ms", "total_ms", "x"]),
                                                 st.one_of(st.floats(), scalar), max_size=4)),
}


@st.composite
def replies(draw):
    obj = reply_dict()
    for k in draw(st.sets(st.sampled_from(sorted(MUT)), max_size=3)):
        obj[k] = draw(MUT[k])
    if draw(st.integers(0, 5)) == 0:
        del obj[draw(st.sampled_from(sorted(obj)))]
    if draw(st.integers(0, 9)) == 0:
        obj["extra"] = 1
    return obj


@settings(max_examples=2000, deadline=None)
@given(replies())
def test_decode_plan_equals_the_model_path(obj):
    try:
        data = packb(obj)
    except (OverflowError, TypeError, ValueError):
        return
    assert decode_outcome(B._decode_plan, data) == decode_outcome(reference_plan, data)


@pytest.mark.parametrize("data", [b"", b"\xc1", packb([1]), packb(reply_dict())[:-3], b"\xc4" + b"x" * 5,
                                  packb(reply_dict(cells=[[0, 0]] * 9000))])
def test_bad_or_oversized_replies_fail_alike(data):
    assert decode_outcome(B._decode_plan, data) == decode_outcome(reference_plan, data)


def test_plain_reply_plan_is_equal_and_typed():
    data = packb(reply_dict())
    a, b = B._decode_plan(data, 2.0), reference_plan(data, 2.0)
    assert a == b
    assert a.cells == ((1, 1), (1, 2), (2, 3)) and type(a.cells[0][0]) is int
    assert a.world == ((0.1, 0.2), (0.1, 0.3), (0.2, 0.4)) and type(a.length) is float
    assert a.timings.total_ms == 0.4


def packed_dict(**over):
    """reply_dict() in the packed form (PlanRequest.packed)."""
    from mu_schemas import PACKED_CELL, PACKED_POINT, PACKED_YAW

    plain = reply_dict()
    obj = reply_dict(cells=b"".join(PACKED_CELL.pack(*c) for c in plain["cells"]),
                     world=b"".join(PACKED_POINT.pack(*p) for p in plain["world"]),
                     yaw=b"".join(PACKED_YAW.pack(v) for v in plain["yaw"]))
    obj.update(over)
    return obj


def test_packed_reply_gives_the_array_replys_plan():
    for data in (packb(packed_dict()), packb(packed_dict(field_version=2))):
        a, b = B._decode_plan(data, 2.0), reference_plan(data, 2.0)
        assert a == b == reference_plan(packb(s_unpacked(data)), 2.0)
        assert a.cells == ((1, 1), (1, 2), (2, 3)) and type(a.cells[0][0]) is int
        assert a.world == ((0.1, 0.2), (0.1, 0.3), (0.2, 0.4)) and type(a.world[0][0]) is float
        assert a.yaw == tuple(reply_dict()["yaw"])


def s_unpacked(data):
    """The array form of a packed reply's payload."""
    from mu_schemas import unpackb

    obj = unpackb(data)
    plain = reply_dict()
    obj.update(cells=plain["cells"], world=plain["world"], yaw=plain["yaw"])
    return obj


PACKED_MUT = {
    "cells": st.one_of(st.binary(max_size=30), scalar), "world": st.one_of(st.binary(max_size=60), scalar),
    "yaw": st.one_of(st.binary(max_size=30), st.lists(st.floats(), max_size=3), scalar),
    "smooth_world": st.one_of(st.none(), st.binary(max_size=20)), "smooth_yaw": st.one_of(st.none(), st.binary(max_size=10)),
}


@settings(max_examples=1000, deadline=None)
@given(st.dictionaries(st.sampled_from(sorted(PACKED_MUT)), st.just(None), max_size=3), st.data())
def test_decode_packed_plan_equals_the_model_path(keys, data):
    obj = packed_dict(**{k: data.draw(PACKED_MUT[k]) for k in keys})
    payload = packb(obj)
    assert decode_outcome(B._decode_plan, payload) == decode_outcome(reference_plan, payload)


# ------------------------------------------------------------ load test check
@settings(max_examples=1500, deadline=None)
@given(st.integers(0, 2**32), st.integers(1, 12), st.sampled_from(["walk", "jump", "stay", "wrong_end", "empty"]),
       st.sampled_from(["no-squeeze", "forbid", "allow"]))
def test_loadtest_fast_check_agrees_with_the_full_checks(seed, m, kind, corners):
    from mu_client.grids import VersionHistory
    from mu_client.loadtest import _path_ok, _path_problem, _shape_error

    rng = np.random.default_rng(seed)
    h, w = 6, 7
    occ = rng.random((h, w)) < 0.2
    hist = VersionHistory(occ, 0)
    blocked = frozenset(map(tuple, np.argwhere(occ).tolist()))
    path = [(int(rng.integers(-1, h + 1)), int(rng.integers(-1, w + 1)))]
    for _ in range(m - 1):
        r, c = path[-1]
        path.append((r + int(rng.integers(-1, 2)), c + int(rng.integers(-1, 2))))
    if kind == "jump":
        path.insert(int(rng.integers(1, len(path) + 1)), (path[-1][0] + 2, path[-1][1]))
    elif kind == "stay":
        path.append(path[-1])
    cells = tuple(path) if kind != "empty" else ()
    start = path[0]
    goal = path[-1] if kind != "wrong_end" else (path[-1][0], path[-1][1] + 1)
    full_ok = _shape_error(cells, start, goal) is None and _path_problem(hist, cells, 0, corners) is None
    assert _path_ok(cells, start, goal, blocked, h, w, corners) == full_ok


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32), st.sampled_from(["no-squeeze", "forbid", "allow"]))
def test_loadtest_corner_check_is_the_operators_rule(seed, corners):
    """Every diagonal step between two free cells: the load test's check forbids it
    exactly when the service's operator (``move_mask``) has no such move."""
    from mu_client.grids import VersionHistory
    from mu_service.planner.operator import NEIGHBOURS, move_mask

    rng = np.random.default_rng(seed)
    occ = rng.random((6, 7)) < 0.4
    mask = move_mask(~occ, corners)
    hist = VersionHistory(occ, 0)
    for r, c in np.argwhere(~occ).tolist():
        for d, (dr, dc) in enumerate(NEIGHBOURS):
            rr, cc = r + dr, c + dc
            if dr and dc and 0 <= rr < 6 and 0 <= cc < 7 and not occ[rr, cc]:
                allowed = bool(mask[r, c] >> d & 1)
                assert (hist.corner_violations([(r, c), (rr, cc)], 0, corners) == []) == allowed


@pytest.mark.parametrize("corners, squeeze_ok, cut_ok", [("no-squeeze", False, True), ("forbid", False, False),
                                                         ("allow", True, True)])
def test_loadtest_counts_a_corner_cutting_path_invalid(corners, squeeze_ok, cut_ok):
    """A diagonal step between two blocked cells (no-squeeze) or past a blocked cell
    (forbid) is invalid in the version whose grid blocks them, and only there; the
    path's own cells are all free."""
    from mu_client.grids import VersionHistory
    from mu_client.loadtest import _path_ok, _path_problem

    occ = np.zeros((4, 4), dtype=bool)
    occ[0, 1] = True  # version 0: one corner of the step (0, 0) -> (1, 1) blocked
    hist = VersionHistory(occ, 0)
    hist.apply(1, occupied=[(1, 0)])  # version 1: both corners blocked
    hist.apply(2, freed=[(0, 1), (1, 0)])  # version 2: none
    path = ((0, 0), (1, 1), (2, 2), (3, 3))
    for version, ok in ((0, cut_ok), (1, squeeze_ok), (2, True)):
        grid = hist.grid(version)
        blocked = set(map(tuple, np.argwhere(grid).tolist()))
        assert not any(grid[rc] for rc in path)
        why = _path_problem(hist, path, version, corners)
        assert (why is None) == ok and _path_ok(path, path[0], path[-1], blocked, 4, 4, corners) == ok
        if not ok:
            assert why["corner_rule"] == corners and why["steps"] == [[[0, 0], [1, 1]]]
    with pytest.raises(ValueError, match="corner rule"):
        hist.corner_violations(path, 0, "squeeze")


# ------------------------------------------------------------ reply inbox
def test_reply_inbox_batches_delivers_in_order_and_lets_loops_go():
    import asyncio
    import gc
    import threading
    import weakref

    from mu_client import _async as A

    got = []

    async def main():
        box = A._inbox(asyncio.get_running_loop())
        assert A._inbox(asyncio.get_running_loop()) is box
        done = asyncio.Event()

        def put(i):
            got.append(i)
            if i == 999:
                done.set()
        ts = [threading.Thread(target=lambda k=k: [box.post(put, k * 100 + j) for j in range(100)]) for k in range(10)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        await asyncio.wait_for(done.wait(), 5)
        return weakref.ref(asyncio.get_running_loop()), box

    ref, box = asyncio.run(main())
    assert sorted(got) == list(range(1000))
    for k in range(10):  # each thread's posts arrive in its order
        mine = [v for v in got if v // 100 == k]
        assert mine == sorted(mine)
    gc.collect()
    assert ref() is None  # the inbox does not keep the loop alive
    box.post(lambda v: None, 1)  # posting after the loop is gone is a no-op
    assert not box.items and not box.scheduled
