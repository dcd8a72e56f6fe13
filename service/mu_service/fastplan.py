"""The plan fast path: a simple plan whose goal field is cached, answered in tens of
microseconds on Zenoh's callback thread (:meth:`mu_service.engine.Engine.handle` with
``cached_only``).

:func:`plan_fast` takes the requests :func:`mu_schemas.fastpath.simple_plan_request`
accepts, climbs the newest cached field of the goal within the staleness bounds, checks
the path against the newest version (cells and corner rule) and packs the reply bytes
directly (the same bytes as the model path's ``packb`` of its reply dict).  Everything
else returns None, and the model path answers it.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from mu_schemas import PROTOCOL_VERSION, DecodeError, limits, packb, unpackb
from mu_schemas.fastpath import simple_plan_request
from mu_service import _hot
from mu_service.planner import _kernels
from mu_service.responses import Response

if TYPE_CHECKING:
    from mu_service.engine import Engine

__all__ = ["plan_fast"]

_SQRT2 = float(np.sqrt(2.0))
#: msgpack map16 header of a PlanReply's 21 entries, and two of its keys
_REPLY_MAP21 = b"\xde\x00\x15"
_K_CELLS = packb("cells")
_K_WORLD = packb("world")


def plan_fast(engine: "Engine", map_name: str | None, payload: bytes | None, arrived: float) -> Response | None:
    """The reply of a simple plan request whose goal field is cached, or None.

    The shortcut of ``handle(kind="plan", cached_only=True)`` for requests of the
    form :func:`mu_schemas.fastpath.simple_plan_request` accepts, whose goal has a
    cached field within the staleness bounds, whose newest version's obstacle
    distance is known, and whose path is free in the newest version.  Everything
    else (every error included) returns None and takes the model path, which
    answers it as before.  When it answers, the reply is the one :meth:`Engine._plan <mu_service.engine.Engine._plan>`
    builds (same fields, values and order; tests/service/test_fastpath.py), and the
    same counters are updated.
    """
    started = time.monotonic()
    slot = engine.maps.get(map_name) if map_name is not None else None
    if slot is None or not payload or len(payload) > limits.MAX_PAYLOAD_BYTES:
        return None
    try:
        obj = unpackb(payload)
    except DecodeError:
        return None
    req = simple_plan_request(obj)
    if req is None or (req.map is not None and req.map != slot.name):
        return None
    ms = engine.default_deadline_ms if req.deadline_ms is None else req.deadline_ms
    if started > arrived + ms / 1e3:
        return None  # TIMEOUT: the model path says so
    with slot.lock:
        grid, version = slot.grid, slot.version
    if req.min_version is not None and version < req.min_version:
        return None
    occ = grid.occupied
    h, w = occ.shape
    (sr, sc), (gr, gc) = req.start, req.goal
    if not (0 <= sr < h and 0 <= sc < w and 0 <= gr < h and 0 <= gc < w) or occ[sr, sc] or occ[gr, gc]:
        return None
    ox, oy, yaw = grid.origin
    if yaw != 0.0:
        return None
    now = time.monotonic()
    distance = slot.metric_distance()
    if distance is None:
        return None  # a worker computes the first one
    t0 = time.perf_counter()
    family = (slot.name, ((gr, gc),), 0.0, "uniform")
    engine.refresher.demand(family)
    got = engine.cache.newest(family)
    if got is None:
        return None
    key, cf = got
    fv = key[1]  # type: ignore[index]
    if fv > version or not engine.bounds.ok(slot, fv, version, now):
        return None  # (a field newer than the grid read: installed meanwhile; a worker answers)
    field = cf.field
    if not math.isfinite(field.log_mu[sr, sc]):
        return None
    n = int(field.log_mu.size) + 1
    cells = np.empty((n, 2), dtype=np.int64)
    m = _kernels.ascend(field.log_mu, cf.moves, field.goal_mask, sr, sc, n, cells)
    if m < 1:
        return None  # stalled: the model path reports it
    world = np.empty((m, 2))
    n_steps, n_diag, d_min, d_sum, connected, clear = _hot.path_reply_arrays(
        cells, m, distance, occ, ox, oy, grid.resolution, h, world)
    if not (connected and clear and _hot.diagonals_clear(cells, m, occ, slot.corner_rule)):
        return None  # blocked in the newest version: the model path climbs a newer field
    if slot.cost_raised_since is not None and slot.costlier_since(cells, m) > fv:
        return None  # costs rose on the path since its field: the model path climbs a newer one
    if engine.cache.get(key, count=True) is None:  # the hit, counted once (as the model path does)
        return None  # evicted meanwhile: the model path decides
    yaw = np.empty(m)
    _hot.pose_yaws(world, m, math.nan if req.goal_yaw is None else req.goal_yaw, yaw)
    if req.packed:  # binaries of little-endian numbers (PlanRequest.packed)
        cb, wb, yv = cells[:m].astype("<i4").tobytes(), world.astype("<f8").tobytes(), yaw.astype("<f8").tobytes()
    else:
        buf = np.empty(_hot.path_buffer_size(m), dtype=np.uint8)
        end_cells, end_world = _hot.pack_path(cells, m, world.view(np.int64), buf)
        yv = yaw.tolist()
    solve_ms = (time.perf_counter() - t0) * 1e3
    engine.staleness.record(*engine.bounds.behind(slot, fv, version, now))
    head = {"protocol": PROTOCOL_VERSION, "map": slot.name, "id": req.id, "version": version, "field_version": fv}
    tail = {
        "start": (sr, sc), "goal": (int(cells[m - 1, 0]), int(cells[m - 1, 1])),
        "n_steps": int(n_steps), "length": float((n_steps - n_diag) + _SQRT2 * n_diag),
        "d_min": float(d_min), "d_avg": float(d_sum / m), "resolution": float(grid.resolution),
        "cache_hit": True,
        "timings": {"queued_ms": (started - arrived) * 1e3, "solve_ms": solve_ms,
                    "total_ms": (time.monotonic() - arrived) * 1e3},
        "robot_radius": 0.0, "smooth_world": None, "stencil": "uniform",
        "yaw": yv, "smooth_yaw": None,
    }
    if req.packed:
        data = packb({**head, "cells": cb, "world": wb, **tail})
    else:
        # the bytes of packb() of _plan's reply dict, built in three parts: maps are
        # packed entry by entry, so the entries of a smaller dict (its 1-byte fixmap
        # header dropped) are the same bytes; cells and world come from pack_path
        view = memoryview(buf)
        data = b"".join((_REPLY_MAP21, packb(head)[1:], _K_CELLS, view[:end_cells], _K_WORLD,
                         view[end_cells:end_world], packb(tail)[1:]))
    total_ms = (time.monotonic() - arrived) * 1e3
    engine.stats.record("plan", "OK", total_ms)
    if engine.slow_log.slow(total_ms):
        engine.slow_log.emit(slot.name, f"{total_ms:.1f} ms, queued {(started - arrived) * 1e3:.1f} ms, cached "
                             f"(fast path), version {version}, field version {fv}, OK")
    return Response(True, data, "OK")
