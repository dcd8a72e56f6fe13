"""mu_client: Python client of the mu-planner service over Zenoh.

Two twins over one I/O-free base: :class:`PlannerClient` (blocking, thread-safe) and
:class:`AsyncPlannerClient` (asyncio).  :class:`Fleet` keeps the plans of many robots
current as the map changes.  Errors are typed: see :mod:`mu_client.errors`.

    >>> from mu_client import PlannerClient
    >>> with PlannerClient() as client:                 # tcp/127.0.0.1:7447
    ...     plan = client.plan("cave", (10, 12), (40, 50))
    ...     print(plan.n_steps, plan.version)
"""

from __future__ import annotations

from mu_schemas import ErrorCode, FieldReply, MapEvent, MapGrid, MapInfo, Rect, Status, UpdateAck

from ._async import AsyncPlannerClient, AsyncWatch
from ._base import DEFAULT_ENDPOINT, DEFAULT_TIMEOUT, ClientState, Plan, PlanSpec
from ._sync import PlannerClient, Watch
from ._transport import build_config
from .errors import (
    ClientClosed,
    GoalOccupied,
    GoalOutsideMap,
    InvalidRequest,
    MemoryBudgetExceeded,
    MuError,
    NoService,
    NoValidPath,
    Overloaded,
    PlanError,
    QueryTimeout,
    StaleVersion,
    StartOccupied,
    StartOutsideMap,
    Timeout,
    TransportError,
    UnknownError,
    UnknownMap,
    ZenohError,
    error_for_code,
)
from .fleet import Fleet, RobotState, VersionChange
from .replicas import ReplicaSet
from .grids import VersionHistory, field_array, free_space_hash, grid_array

__version__ = "0.1.0"

__all__ = [
    "PlannerClient",
    "AsyncPlannerClient",
    "Watch",
    "AsyncWatch",
    "Fleet",
    "RobotState",
    "VersionChange",
    "ReplicaSet",
    "Plan",
    "PlanSpec",
    "ClientState",
    "DEFAULT_ENDPOINT",
    "DEFAULT_TIMEOUT",
    "build_config",
    "VersionHistory",
    "field_array",
    "grid_array",
    "free_space_hash",
    # errors
    "MuError",
    "PlanError",
    "UnknownError",
    "InvalidRequest",
    "UnknownMap",
    "StartOutsideMap",
    "GoalOutsideMap",
    "StartOccupied",
    "GoalOccupied",
    "NoValidPath",
    "Timeout",
    "Overloaded",
    "StaleVersion",
    "MemoryBudgetExceeded",
    "TransportError",
    "NoService",
    "ZenohError",
    "QueryTimeout",
    "ClientClosed",
    "error_for_code",
    # re-exported wire types
    "ErrorCode",
    "FieldReply",
    "MapEvent",
    "MapGrid",
    "MapInfo",
    "Rect",
    "Status",
    "UpdateAck",
]
