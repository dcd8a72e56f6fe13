"""The engine's read-only replies: map info, a map's grid, and the service's status.

Each is built from the engine's and its maps' state under their locks, packed as its
``mu_schemas`` reply model (whose fields ``tests/service/test_service_reply_fields.py``
checks), and changes nothing.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from mu_schemas import PROTOCOL_VERSION, packb
from mu_service.refresh import DEFAULT_STALE_MS

if TYPE_CHECKING:
    from mu_service.engine import Engine
    from mu_service.slot import MapSlot

__all__ = ["grid_bytes", "map_info", "status"]


def map_info(engine: "Engine", slot: "MapSlot", staged: bool = False) -> bytes:
    """The MapInfo of ``slot`` (with ``staged``, of its newest persisted version: a
    replica's view)."""
    with slot.lock:
        grid, version, ready = slot.grid, slot.version, slot.ready_version
        if staged:  # a replica's view: persisted versions are never rolled back
            grid, version = slot.staged_grid, slot.staged_version
    h, w = grid.shape
    return packb({
        "protocol": PROTOCOL_VERSION, "name": slot.name, "width": int(w), "height": int(h),
        "resolution": float(grid.resolution), "origin": [float(v) for v in grid.origin],
        "version": version, "ready_version": ready, "n_free": int(grid.n_free),
        "free_space_hash": grid.free_space_hash(), "source": str(grid.source or ""),
        "memory": engine.budget.map_report(slot.name),
        "corners": slot.corners, "cost_weight": float(slot.cost_weight), "cost_hash": grid.cost_hash(),
    })


def grid_bytes(slot: "MapSlot", staged: bool = False) -> bytes:
    """The MapGrid of the newest version (with ``staged``, the newest persisted one:
    the replicas' catch-up payload)."""
    with slot.lock:
        grid, version = (slot.staged_grid, slot.staged_version) if staged else (slot.grid, slot.version)
    occ = np.ascontiguousarray(grid.occupied, dtype=bool)
    h, w = occ.shape
    return packb({
        "protocol": PROTOCOL_VERSION, "map": slot.name, "version": version, "height": int(h),
        "width": int(w), "resolution": float(grid.resolution), "origin": [float(v) for v in grid.origin],
        "occupied": np.packbits(occ.reshape(-1)).tobytes(), "free_space_hash": grid.free_space_hash(),
        "cost": None if grid.cost is None else np.ascontiguousarray(grid.cost, dtype=np.uint8).tobytes(),
        "cost_hash": grid.cost_hash(),
    })


def status(engine: "Engine") -> bytes:
    """The Status reply: every map, the field cache, the queue, requests, memory and the
    fields' freshness."""
    cs = engine.cache.stats()
    lazy_entries, lazy_bytes = engine.lazy_fields.stats()
    depth, capacity, workers, busy = engine.queue_info()
    maps = []
    for slot in engine.maps.values():
        with slot.lock:
            grid, version, ready, planner, applied = (slot.grid, slot.version, slot.ready_version,
                                                      slot.planner, slot.updates_applied)
            refactorizations, absorbed, absorbed_max = (slot.refactorizations, slot.versions_absorbed,
                                                        slot.absorbed_max)
            staged, unfactorized = slot.staged_version, slot.installed_unfactorized
        h, w = grid.shape
        maps.append({"name": slot.name, "version": version, "ready_version": ready,
                     "height": int(h), "width": int(w), "n_free": int(grid.n_free),
                     "factor_seconds": float(getattr(planner, "factor_seconds", 0.0)),
                     "factor_bytes": int(getattr(planner, "nbytes", 0)),
                     "updates_applied": applied, "memory": engine.budget.map_report(slot.name),
                     "refactorizations": refactorizations, "versions_absorbed": absorbed,
                     "absorbed_max": absorbed_max, "staged_version": staged,
                     "installed_unfactorized": unfactorized, "max_stale_ms": engine.bounds.ms_for(slot)})
    return packb({
        "protocol": PROTOCOL_VERSION, "instance": engine.instance,
        "uptime_s": time.monotonic() - engine.started, "maps": maps,
        "cache": {"entries": cs.entries, "bytes": cs.bytes, "capacity_bytes": cs.capacity_bytes,
                  "hits": cs.hits, "misses": cs.misses, "coalesced": cs.coalesced,
                  "computed": cs.computed, "evictions": cs.evictions, "hit_rate": cs.hit_rate,
                  "lazy_entries": lazy_entries, "lazy_bytes": lazy_bytes,
                  "lazy_capacity_bytes": engine.lazy_fields.capacity_bytes or 0,
                  "lazy_evictions": engine.lazy_fields.evictions},
        "queue": {"depth": depth, "capacity": capacity, "workers": workers, "busy": busy},
        "requests": engine.stats.counts(), "latency_ms": engine.stats.latency(),
        "memory": engine.budget.report(),
        "freshness": {"max_stale_versions": engine.bounds.max_versions,
                      "max_stale_ms": engine.bounds.max_ms if engine.bounds.max_ms is not None else
                      max([m["max_stale_ms"] for m in maps], default=DEFAULT_STALE_MS),
                      "max_stale_ms_by_size": engine.bounds.max_ms is None,
                      "ack_wait_ms": engine.ack_wait_ms,
                      **engine.refresher.status(), **engine.staleness.summary(), "lazy_plans": engine.lazy_fields.plans},
    })
