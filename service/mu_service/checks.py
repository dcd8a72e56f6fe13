"""Plan and field requests checked against one version of a map: cells from cells or
metres, bounds, blocked cells, the robot's footprint and the goal tolerance.  Each
check raises :class:`~mu_service.responses.ServiceError` with the typed code and a
message that names the value (in metres when the request gave metres)."""

from __future__ import annotations

from typing import Any

from mu_schemas import ErrorCode
from mu_service.responses import ServiceError

__all__ = ["check_cells", "footprint_goals", "to_cell"]


def to_cell(grid: Any, value: tuple[Any, Any], coords: str, what: str) -> tuple[int, int]:
    """The cell of a request's ``start`` or ``goal`` (``what``), given as a cell or in metres."""
    if coords == "world":
        try:
            r, c = grid.world_to_cell(float(value[0]), float(value[1]))
        except (OverflowError, ValueError):
            code = ErrorCode.START_OUTSIDE_MAP if what == "start" else ErrorCode.GOAL_OUTSIDE_MAP
            raise ServiceError(code, f"{what} {list(value)} m is outside the map") from None
        if abs(r) >= 2**63 or abs(c) >= 2**63:  # far outside; also beyond msgpack's ints
            code = ErrorCode.START_OUTSIDE_MAP if what == "start" else ErrorCode.GOAL_OUTSIDE_MAP
            raise ServiceError(code, f"{what} {list(value)} m is outside the map")
        return int(r), int(c)
    return int(value[0]), int(value[1])


def check_cells(name: str, grid: Any, version: int, start: tuple[int, int] | None,
                goals: list[tuple[int, int]], coords: str = "cell",
                given: dict[tuple[str, tuple[int, int]], Any] | None = None) -> None:
    """Bounds, then blocked cells of ``version`` (START/GOAL_OUTSIDE_MAP, START/GOAL_OCCUPIED
    naming map ``name``); with ``coords="world"`` the messages say metres (``given``: each
    cell's world point as the request gave it)."""
    h, w = grid.shape
    occ = grid.occupied
    unknown = getattr(grid, "unknown", None)

    def where(what: str, cell: tuple[int, int]) -> str:
        if coords != "world":
            return f"{what} {list(cell)}"
        xy = (given or {}).get((what, cell))
        point = [float(v) for v in xy] if xy is not None else list(grid.cell_to_world(*cell))
        return f"{what} ({point[0]:g}, {point[1]:g}) m (cell {list(cell)})"

    def extent() -> str:
        if coords != "world":
            return f"the {h}x{w} map {name!r}"
        x0, y0 = grid.cell_to_world(h - 1, 0)
        x1, y1 = grid.cell_to_world(0, w - 1)
        half = float(grid.resolution) / 2
        return (f"map {name!r} (x {x0 - half:g}..{x1 + half:g} m, y {y0 - half:g}..{y1 + half:g} m, "
                f"{h}x{w} cells)")

    def blocked(what: str, cell: tuple[int, int]) -> str:
        if unknown is not None and unknown[cell]:
            return (f"{where(what, cell)} is an unknown cell in version {version} "
                    f"(unknown space counts as blocked)")
        return f"{where(what, cell)} is an occupied cell in version {version}"

    if start is not None:
        r, c = start
        if not (0 <= r < h and 0 <= c < w):
            raise ServiceError(ErrorCode.START_OUTSIDE_MAP,
                               f"{where('start', start)} is outside {extent()}",
                               {"start": list(start), "shape": [h, w]}, version)
    for g in goals:
        r, c = g
        if not (0 <= r < h and 0 <= c < w):
            raise ServiceError(ErrorCode.GOAL_OUTSIDE_MAP,
                               f"{where('goal', g)} is outside {extent()}",
                               {"goal": list(g), "shape": [h, w]}, version)
    if start is not None and occ[start]:
        raise ServiceError(ErrorCode.START_OCCUPIED, blocked("start", start), {"start": list(start)}, version)
    for g in goals:
        if occ[g]:
            raise ServiceError(ErrorCode.GOAL_OCCUPIED, blocked("goal", g), {"goal": list(g)}, version)


def footprint_goals(grid: Any, planner: Any, labels: Any, start: tuple[int, int] | None,
                    goals: list[tuple[int, int]], radius: float, tol_cells: float,
                    version: int) -> list[tuple[int, int]]:
    """Inflation errors for start and goals (the robot's footprint on ``planner``'s
    inflated grid), and the goals a request with a goal tolerance resolves to."""
    from mu_service.planner import PlannerError
    from mu_service.planner.footprint import check_not_inflated, components, resolve_goal

    occ = grid.occupied
    infl = planner.occupied
    try:
        if start is not None:
            check_not_inflated(occ, infl, start, "start", radius)
        if tol_cells <= 0:
            for g in goals:
                check_not_inflated(occ, infl, g, "goal", radius)
            return goals
        if labels is None:
            labels = components(planner.free, planner.corners)
        anchor = start if start is not None else goals[0]
        return sorted({resolve_goal(planner.free, labels, anchor, g, tol_cells) for g in goals})
    except PlannerError as exc:
        raise ServiceError(ErrorCode.from_name(exc.code), str(exc), version=version) from None
