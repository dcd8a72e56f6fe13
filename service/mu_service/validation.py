"""The validate query (``mu/maps/{map}/validate``): a path checked on the newest map
version, in the spirit of Nav2's ``IsPathValid`` (see
:mod:`mu_service.planner.validity` for the rules)."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from mu_schemas import PROTOCOL_VERSION, ErrorCode, ValidateRequest, packb

__all__ = ["validate_reply"]


def validate_reply(engine: Any, slot: Any, req: ValidateRequest, arrived: float) -> bytes:
    """The msgpack ValidateReply of ``req`` on ``slot``'s newest installed version."""
    from mu_service.engine import ServiceError
    from mu_service.planner import PlannerError
    from mu_service.planner.validity import check_path

    started = time.monotonic()
    if req.map is not None and req.map != slot.name:
        raise ServiceError(ErrorCode.INVALID_REQUEST,
                           f"payload names map {req.map!r} but the key names {slot.name!r}")
    ms = engine.default_deadline_ms if req.deadline_ms is None else req.deadline_ms
    if started > arrived + ms / 1e3:
        raise ServiceError(ErrorCode.TIMEOUT, "the deadline passed while the request was queued")
    grid, version = slot.snapshot()
    if req.version is not None and req.version > version:
        raise ServiceError(ErrorCode.STALE_VERSION,
                           f"the path is of version {req.version} but map {slot.name!r} is at version {version}",
                           {"version": req.version}, version)
    radius = engine._radius(req)
    t0 = time.perf_counter()
    if req.coords == "world":
        pts = np.array([grid.world_to_point(float(x), float(y)) for x, y in req.path], dtype=np.float64)
    else:
        pts = np.array([[max(min(int(v), 2**62), -2**62) for v in p] for p in req.path], dtype=np.int64)
    res = float(grid.resolution)
    radius_cells = radius / res
    distance = slot.distance_of(grid, version) if radius_cells > 0 else None
    try:
        out = check_path(pts, grid.occupied, corners=slot.corners, cost=grid.cost, unknown=grid.unknown,
                         unknown_as_free=grid.unknown_as_free, max_cost=req.max_cost,
                         consider_unknown_as_obstacle=req.consider_unknown_as_obstacle, distance=distance,
                         radius_cells=radius_cells, continuous=req.coords == "world")
    except PlannerError as exc:
        raise ServiceError(ErrorCode.from_name(exc.code), str(exc), version=version) from None
    solve_ms = (time.perf_counter() - t0) * 1e3
    if not math.isfinite(solve_ms):  # pragma: no cover
        solve_ms = 0.0
    return packb({
        "protocol": PROTOCOL_VERSION, "map": slot.name, "id": req.id, "version": version,
        "valid": out.valid, "invalid_indices": out.invalid, "max_cost": out.max_cost_met, "reason": out.reason,
        "n_poses": len(req.path), "changed_since": None if req.version is None else req.version != version,
        "robot_radius": radius,
        "timings": {"queued_ms": (started - arrived) * 1e3, "solve_ms": solve_ms,
                    "total_ms": (time.monotonic() - arrived) * 1e3},
    })
