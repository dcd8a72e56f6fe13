"""Update payloads of many tiny arrays are refused before they are built."""

from __future__ import annotations

import tracemalloc

import msgpack

import mu_schemas as s
from mu_schemas import limits
from mu_service.engine import Engine
from mu_service.planner import GridMap

from svc_helpers import CAVE


def test_update_with_an_overlong_array_is_refused_without_building_it():
    e = Engine(cache_mb=4)
    e.add_map("cave", GridMap.load(CAVE))
    try:
        before = s.decode(s.MapInfo, e.handle("info", "cave", b"").payload)
        payload = msgpack.packb({"set_occupied": [[0, 0]] * (limits.MAX_UPDATE_CELLS * 16)})
        assert len(payload) < limits.MAX_UPDATE_PAYLOAD_BYTES  # within the byte limit
        tracemalloc.start()
        resp = e.handle("update", "cave", payload)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert not resp.ok
        err = s.decode(s.ErrorReply, resp.payload)
        assert err.code == s.ErrorCode.INVALID_REQUEST and "max_array_len" in err.message
        # decoding 4M tiny arrays would take hundreds of MB; refused, it takes almost none
        assert peak < 8 * 1024 * 1024
        after = s.decode(s.MapInfo, e.handle("info", "cave", b"").payload)
        assert (after.version, after.free_space_hash) == (before.version, before.free_space_hash)
        # the longest list an update allows still decodes
        ok = e.handle("update", "cave", msgpack.packb({"set_free": [[0, 0]] * limits.MAX_UPDATE_CELLS}))
        assert ok.outcome in ("OK", "INVALID_REQUEST")
        if not ok.ok:
            assert "max_array_len" not in s.decode(s.ErrorReply, ok.payload).message
    finally:
        e.close()
