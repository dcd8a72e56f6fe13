"""Typed errors of the planning core.

The class names follow Nav2's ``ComputePathToPose`` error codes; the service maps
each class to the wire code of the same name (see ``mu_schemas``).  Every error
carries a human-readable message naming the offending value.
"""

from __future__ import annotations


class PlannerError(Exception):
    """Base class of every planning-core error."""

    #: Nav2-style code name, mirrored by ``mu_schemas.ErrorCode``.
    code: str = "UNKNOWN"


class InvalidRequest(PlannerError, ValueError):
    code = "INVALID_REQUEST"


class StartOutsideMap(PlannerError, ValueError):
    code = "START_OUTSIDE_MAP"


class GoalOutsideMap(PlannerError, ValueError):
    code = "GOAL_OUTSIDE_MAP"


class StartOccupied(PlannerError, ValueError):
    code = "START_OCCUPIED"


class GoalOccupied(PlannerError, ValueError):
    code = "GOAL_OCCUPIED"


class NoValidPath(PlannerError):
    code = "NO_VALID_PATH"


class MemoryBudgetExceeded(PlannerError, MemoryError):
    """What was asked for does not fit the memory budget; raised before allocating it.

    ``estimate_bytes`` is the estimate of what it needs, ``budget_bytes`` the budget.
    """

    code = "MEMORY_BUDGET_EXCEEDED"

    def __init__(self, message: str, *, estimate_bytes: int, budget_bytes: int) -> None:
        super().__init__(message)
        self.estimate_bytes = int(estimate_bytes)
        self.budget_bytes = int(budget_bytes)


class MapLoadError(PlannerError, ValueError):
    """A map file could not be read: names the file and the problem."""

    code = "INVALID_REQUEST"

    def __init__(self, path: object, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


__all__ = [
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
