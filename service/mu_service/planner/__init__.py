"""The pure planning core of mu-planner (no zenoh, no I/O beyond map files).

maps -> operator -> factorization -> field -> path -> metrics, plus the ν*
baseline (:mod:`.nustar`).
"""

from __future__ import annotations

from typing import Any

from ._lazy import LazyField
from .core import Planner
from .errors import (
    GoalOccupied,
    GoalOutsideMap,
    InvalidRequest,
    MapLoadError,
    MemoryBudgetExceeded,
    NoValidPath,
    PlannerError,
    StartOccupied,
    StartOutsideMap,
)
from .field import Field
from .metrics import PathMetrics, obstacle_distance, path_metrics
from .path import Plan


def __getattr__(name: str) -> Any:
    if name == "GridMap":  # lazily, so the core imports while grid.py is optional
        from .grid import GridMap

        return GridMap
    raise AttributeError(name)


__all__ = [
    "GridMap",
    "Planner",
    "Field",
    "LazyField",
    "Plan",
    "PathMetrics",
    "obstacle_distance",
    "path_metrics",
    "PlannerError",
    "InvalidRequest",
    "StartOutsideMap",
    "GoalOutsideMap",
    "StartOccupied",
    "GoalOccupied",
    "NoValidPath",
    "MapLoadError",
    "MemoryBudgetExceeded",
]
