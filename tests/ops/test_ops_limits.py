"""Payload and per-request limits (docs/protocol.md "Limits"; mu_schemas.limits): each
is enforced, and a request over a limit is refused before the service allocates
anything proportional to what the request claims (peak traced allocation measured
with tracemalloc, which also sees numpy's buffers).

Known limit, measured here: the msgpack decoding itself turns a payload into Python
objects, up to ~30-60x its size for arrays of tiny arrays.  A 16 MiB update of
``[[0, 0], ...]`` (5.6 million cells, refused for exceeding 262,144) peaks at about
440 MiB while it is decoded; see docs/deployment.md for the mitigation."""

from __future__ import annotations

import time
import tracemalloc

import msgpack
import numpy as np
import pytest

import mu_schemas as s
from mu_schemas import limits
from mu_service.engine import Engine
from mu_service.planner import GridMap, Planner

from ops_helpers import ROOT

MiB = 1 << 20


@pytest.fixture(scope="module")
def cave():
    return GridMap.load(ROOT / "maps" / "cave.yaml")


@pytest.fixture(scope="module")
def engine(cave):
    e = Engine(cache_mb=32)
    e.add_map("cave", cave)
    occ = np.ones((1030, 1030), bool)  # more than MAX_FIELD_CELLS cells, a small free room
    occ[500:520, 500:520] = False
    big = GridMap.from_array(occ)
    e.add_map("big", big, planner=Planner(big))
    yield e
    e.close()


def quiesce(engine):
    """Wait until no map is being refactorized and no field refreshed.

    tracemalloc.start()/stop() while another thread allocates without the GIL (the
    refactorer's numba kernels do) can crash CPython 3.11, so tracing only starts
    once the background refactorizations are done.
    """
    for slot in engine.maps.values():
        slot.wait_ready(slot.version, time.monotonic() + 60)
    assert engine.refresher.wait_idle(60)  # nor a cached field being re-solved in the background


def handle(engine, kind, name, payload):
    """(response, decoded body, peak bytes traced while handling it)."""
    quiesce(engine)
    tracemalloc.start()
    try:
        resp = engine.handle(kind, name, payload)
        peak = tracemalloc.get_traced_memory()[1]
        quiesce(engine)  # an accepted update starts a refactorization: let it finish
    finally:
        tracemalloc.stop()
    return resp, msgpack.unpackb(resp.payload, strict_map_key=False), peak


def state(engine, name="cave"):
    grid, version = engine.maps[name].snapshot()
    return version, grid.free_space_hash()


def refused(engine, kind, name, obj=None, raw=None, peak_limit=2 * MiB):
    payload = raw if raw is not None else msgpack.packb(obj, use_bin_type=True)
    before = state(engine)
    resp, body, peak = handle(engine, kind, name, payload)
    assert not resp.ok and body["name"] == "INVALID_REQUEST", body
    # decoding msgpack into Python objects costs up to ~64x the payload; nothing
    # proportional to a claimed size (a grid, a field) is ever allocated
    assert peak < peak_limit + 64 * len(payload), (peak, len(payload))
    assert state(engine) == before
    return body["message"]


def test_payload_size_limits(engine):
    assert limits.MAX_PAYLOAD_BYTES == 64 * 1024 and limits.MAX_UPDATE_PAYLOAD_BYTES == 16 * MiB
    for kind in ("plan", "field", "info", "status"):
        msg = refused(engine, kind, "cave", raw=bytes(limits.MAX_PAYLOAD_BYTES + 1))
        assert "exceeds the limit" in msg
    msg = refused(engine, "update", "cave", raw=bytes(limits.MAX_UPDATE_PAYLOAD_BYTES + 1))
    assert "exceeds the limit" in msg


def test_goal_count_limit(engine, cave):
    free = [[int(r), int(c)] for r, c in np.argwhere(~cave.occupied)]
    start = free[0]
    resp, body, _ = handle(engine, "plan", "cave", msgpack.packb({"start": start, "goals": free[1:1 + limits.MAX_GOALS]}))
    assert resp.ok, body
    refused(engine, "plan", "cave", {"start": start, "goals": free[1:2 + limits.MAX_GOALS]})
    refused(engine, "field", "cave", {"goals": free[1:2 + limits.MAX_GOALS]})
    refused(engine, "plan", "cave", {"start": start, "goals": [free[1]] * 10_000})


def test_field_limits_refuse_before_solving(engine):
    assert limits.MAX_DOWNSAMPLE == 64 and limits.MAX_FIELD_CELLS == 1024 * 1024
    refused(engine, "field", "cave", {"goal": [10, 12], "downsample": limits.MAX_DOWNSAMPLE + 1})
    # 1030x1030 cells after downsample 1 is over MAX_FIELD_CELLS: refused before any field
    computed = engine.cache.stats().computed
    msg = refused(engine, "field", "big", {"goal": [510, 510]})
    assert "downsample more" in msg and engine.cache.stats().computed == computed
    resp, body, _ = handle(engine, "field", "big", msgpack.packb({"goal": [510, 510], "downsample": 2}))
    assert resp.ok and body["shape"] == [515, 515] and len(body["data"]) == 4 * 515 * 515


def test_update_limits(engine, cave):
    h, w = cave.shape
    assert limits.MAX_UPDATE_CELLS == 262_144 and limits.MAX_UPDATE_RECTS == 4096
    refused(engine, "update", "cave", {"set_occupied": [[0, 0]] * (limits.MAX_UPDATE_CELLS + 1)})
    refused(engine, "update", "cave", {"rects": [{"r0": 0, "c0": 0, "r1": 0, "c1": 0}] * (limits.MAX_UPDATE_RECTS + 1)})
    # a grid claiming more than MAX_GRID_CELLS or MAX_GRID_SIDE, data of the wrong length, or
    # another shape: nothing of that size is made
    assert limits.MAX_GRID_CELLS == 8192 * 8192 and limits.MAX_GRID_SIDE == 16384
    refused(engine, "update", "cave", {"grid": {"height": 4097, "width": 4096, "data": b"\0"}})
    refused(engine, "update", "cave", {"grid": {"height": 8193, "width": 8192, "data": b"\0",
                                                "encoding": "bits"}})
    refused(engine, "update", "cave", {"grid": {"height": 16385, "width": 1, "data": b"\0" * 16385}})
    refused(engine, "update", "cave", {"grid": {"height": h, "width": w, "data": bytes(h * w),
                                                "encoding": "bits"}})
    refused(engine, "update", "cave", {"grid": {"height": 2**40, "width": 2**40, "data": b""}})
    refused(engine, "update", "cave", {"grid": {"height": h + 1, "width": w, "data": bytes((h + 1) * w)}})
    # cells and rectangles outside the map ("updates larger than the map")
    refused(engine, "update", "cave", {"set_occupied": [[h, 0]]})
    refused(engine, "update", "cave", {"set_free": [[0, -1]]})
    refused(engine, "update", "cave", {"rects": [{"r0": 0, "c0": 0, "r1": h, "c1": w - 1}]})
    refused(engine, "update", "cave", {"rects": [{"r0": 0, "c0": 0, "r1": 2**62, "c1": 2**62}]})
    # at the limits, it applies
    version, _ = state(engine)
    free = [int(v) for v in np.argwhere(~cave.occupied)[0]]
    resp, body, _ = handle(engine, "update", "cave", msgpack.packb(
        {"set_occupied": [free] * limits.MAX_UPDATE_CELLS}))
    assert resp.ok and body["version"] == version + 1 and body["changed"] == 1, body
    resp, body, _ = handle(engine, "update", "cave", msgpack.packb(
        {"rects": [{"r0": free[0], "c0": free[1], "r1": free[0], "c1": free[1], "occupied": False}]
         * limits.MAX_UPDATE_RECTS}))
    assert resp.ok and body["changed"] == 1 and body["free_space_hash"] == cave.free_space_hash()


def test_id_and_deadline_limits(engine):
    refused(engine, "plan", "cave", {"start": [10, 12], "goal": [40, 50], "id": "x" * (limits.MAX_ID_LENGTH + 1)})
    refused(engine, "plan", "cave", {"start": [10, 12], "goal": [40, 50], "deadline_ms": limits.MAX_DEADLINE_MS + 1})
    refused(engine, "plan", "cave", {"start": [10, 12], "goal": [40, 50], "deadline_ms": 0})
    resp, body, _ = handle(engine, "plan", "cave", msgpack.packb(
        {"start": [10, 12], "goal": [40, 50], "id": "x" * limits.MAX_ID_LENGTH, "deadline_ms": limits.MAX_DEADLINE_MS}))
    assert resp.ok and s.PlanReply.model_validate(body).id == "x" * limits.MAX_ID_LENGTH
