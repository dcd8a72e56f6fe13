"""Map updates, one at a time: decode, check, apply, persist, stage (issue #11's
order: the state file is synced before the version is installed or acknowledged), and
the ``MapEvent`` a new version announces (the slot installs, announces and
acknowledges it, :meth:`mu_service.slot.MapSlot._acknowledge`).  Runs on each map's applier thread
(:class:`~mu_service.slot.MapSlot`); the engine records the outcome and publishes the
event."""

from __future__ import annotations

import logging
import traceback
from typing import TYPE_CHECKING, Any

import numpy as np

from mu_schemas import PROTOCOL_VERSION, DecodeError, ErrorCode, MapUpdate, decode, limits, packb
from mu_service.budget import Budget, MemoryBudgetExceeded
from mu_service.responses import Response, ServiceError, error_bytes
from mu_service.store import StateStore
from mu_service.updates import UpdateRejected, apply_update

if TYPE_CHECKING:
    from mu_service.slot import MapSlot

__all__ = ["apply_one", "budget_details", "event_bytes"]

log = logging.getLogger("mu_service")


def apply_one(slot: MapSlot, payload: bytes, *, store: StateStore | None, budget: Budget,
              announce: bool) -> tuple[Response, bytes | None]:
    """Validate, persist and stage one update on ``slot`` (its applier thread only).

    Returns the acknowledgement (or the typed error; the map unchanged) and, with
    ``announce``, the ``MapEvent`` of a new version (None for a no-op or an error).
    """
    req_id = None
    try:
        try:
            # no array may be longer than the longest list an update allows: caps
            # the Python objects a payload of many tiny arrays decodes into
            upd = decode(MapUpdate, payload, max_bytes=limits.MAX_UPDATE_PAYLOAD_BYTES,
                         max_array_len=limits.MAX_UPDATE_CELLS)
        except DecodeError as exc:
            raise ServiceError(exc.code, exc.message, exc.details) from None
        req_id = upd.id
        if upd.map is not None and upd.map != slot.name:
            raise ServiceError(ErrorCode.INVALID_REQUEST,
                               f"payload names map {upd.map!r} but the key names {slot.name!r}")
        grid, version = slot.staged_snapshot()
        if upd.base_version is not None and upd.base_version != version:
            raise ServiceError(ErrorCode.STALE_VERSION,
                               f"update is based on version {upd.base_version} but map "
                               f"{slot.name!r} is at version {version}",
                               {"base_version": upd.base_version}, version)
        try:
            applied = apply_update(grid.occupied, upd, cost=grid.cost,
                                   unknown_as_free=grid.unknown_as_free)
        except UpdateRejected as exc:
            raise ServiceError(ErrorCode.INVALID_REQUEST, exc.message, dict(exc.details), version) from None
        same_cost = (applied.cost is None) == (grid.cost is None) and (
            applied.cost is None or bool(np.array_equal(applied.cost, grid.cost)))
        if applied.changed == 0 and applied.cost_changed == 0 and same_cost:
            # a no-op: acknowledged with the current version; no new version, no event
            return Response(True, packb({
                "protocol": PROTOCOL_VERSION, "map": slot.name, "id": upd.id, "version": version,
                "previous_version": version, "changed": 0, "n_free": int(grid.n_free),
                "free_space_hash": grid.free_space_hash(), "persisted": store is not None,
                "cost_changed": 0, "cost_hash": grid.cost_hash(),
            })), None
        if version >= limits.MAX_VERSION:
            raise ServiceError(ErrorCode.INVALID_REQUEST,
                               f"map {slot.name!r} is at version {version}, the last one "
                               f"(versions stay below 2^53); no update can apply", version=version)
        try:  # an update that frees much space is estimated again: its factor must fit
            budget.check_update(slot.name, applied.occupied, len(applied.newly_freed))
        except MemoryBudgetExceeded as exc:
            raise ServiceError(ErrorCode.MEMORY_BUDGET_EXCEEDED, str(exc), budget_details(exc), version) from None
        new_version = version + 1
        new_grid = grid.with_grid(applied.occupied, applied.cost)
        if store is not None:
            store.save(slot.name, new_version, new_grid.occupied, new_grid.cost)
        slot.stage(new_grid, new_version)
    except ServiceError as exc:
        return Response(False, error_bytes(exc.code, exc.message, details=exc.details, req_id=req_id,
                                           map_name=slot.name, version=exc.version), exc.code.name), None
    except Exception as exc:
        log.error("update of %r failed:\n%s", slot.name, traceback.format_exc())
        return Response(False, error_bytes(ErrorCode.UNKNOWN, f"update failed, map unchanged: "
                                           f"{type(exc).__name__}: {exc}", req_id=req_id,
                                           map_name=slot.name), "UNKNOWN"), None
    fsh = new_grid.free_space_hash()
    csh = new_grid.cost_hash()
    n_free = int(new_grid.n_free)
    event = event_bytes(slot.name, new_version, version, applied, fsh, n_free, upd.id, csh) if announce else None
    return Response(True, packb({
        "protocol": PROTOCOL_VERSION, "map": slot.name, "id": upd.id, "version": new_version,
        "previous_version": version, "changed": applied.changed, "n_free": n_free,
        "free_space_hash": fsh, "persisted": store is not None,
        "cost_changed": applied.cost_changed, "cost_hash": csh,
    })), event


def budget_details(exc: Exception) -> dict[str, Any]:
    """``estimate_bytes`` and ``budget_bytes`` of a MemoryBudgetExceeded, else {}."""
    if hasattr(exc, "estimate_bytes"):
        return {"estimate_bytes": int(exc.estimate_bytes), "budget_bytes": int(exc.budget_bytes)}  # type: ignore[attr-defined]
    return {}


def event_bytes(name: str, version: int, previous: int, applied: Any, fsh: str, n_free: int,
                update_id: Any, cost_hash: str = "") -> bytes:
    """The ``MapEvent`` of a new version (its cell lists capped at ``MAX_EVENT_CELLS``)."""
    occ, freed = applied.newly_occupied, applied.newly_freed
    costs = getattr(applied, "cost_changes", np.zeros((0, 3), dtype=np.int64))
    cap = limits.MAX_EVENT_CELLS
    truncated = len(occ) > cap or len(freed) > cap or len(costs) > cap
    parts = [a for a in (occ, freed, costs[:, :2]) if len(a)]
    both = np.concatenate(parts) if parts else None
    bbox = None if both is None else [int(both[:, 0].min()), int(both[:, 1].min()),
                                      int(both[:, 0].max()), int(both[:, 1].max())]
    return packb({
        "protocol": PROTOCOL_VERSION, "map": name, "version": version, "previous_version": previous,
        "occupied": occ[:cap].tolist(), "freed": freed[:cap].tolist(), "truncated": truncated,
        "bbox": bbox, "n_free": n_free, "free_space_hash": fsh, "update_id": update_id,
        "costs": costs[:cap].tolist(), "cost_hash": cost_hash,
    })
