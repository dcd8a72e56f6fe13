"""Robot footprints and goal tolerance.

**Inflation.** A round robot of radius ``r`` metres cannot stand on a cell
whose centre lies within ``r`` of the centre of a blocked cell: following
Nav2's inflation layer for lethal cost (the inscribed radius), obstacles are
inflated with a Euclidean distance transform before the operator is built.
The map border counts as an obstacle here too, so that no part of the robot
leaves the map.  Each radius gets its own occupancy grid, and so its own
factorization.

**Goal tolerance.** As NavFn's ``tolerance``: when the requested goal is
blocked (or inflated) and a tolerance is given, the goal becomes the free cell
nearest to it (Euclidean, in cells) that lies within the tolerance and in the
start's connected component; ties go to the lower (row, col).

**Components** follow the corner rule of the planner (:func:`components`).
Under ``"no-squeeze"`` and ``"forbid"`` every allowed diagonal step has a free
orthogonal cell, through which its two cells are also 4-connected, and every
4-step is allowed: the components are the 4-connected ones.  Under ``"allow"``
(the paper's model) they are the 8-connected ones.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .errors import GoalOccupied, InvalidRequest, StartOccupied
from .metrics import obstacle_distance
from .operator import CORNER_RULES

#: 8-connectivity structure for component labelling
EIGHT = np.ones((3, 3), dtype=bool)
#: 4-connectivity structure
FOUR = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)


def inflate(occupied: np.ndarray, radius_cells: float) -> np.ndarray:
    """Occupancy grid with every cell within ``radius_cells`` of an obstacle blocked.

    Distances are between cell centres; the map border counts as an obstacle.
    ``radius_cells <= 0`` returns a copy of the grid.
    """
    occ = np.asarray(occupied, dtype=bool)
    if not np.isfinite(radius_cells):
        raise InvalidRequest(f"robot radius must be finite, got {radius_cells!r}")
    if radius_cells <= 0:
        return occ.copy()
    return occ | (obstacle_distance(occ) <= radius_cells)


def radius_to_cells(radius_m: float, resolution: float) -> float:
    if not (np.isfinite(radius_m) and radius_m >= 0):
        raise InvalidRequest(f"robot radius must be a finite number >= 0 metres, got {radius_m!r}")
    if not (np.isfinite(resolution) and resolution > 0):
        raise InvalidRequest(f"map resolution must be > 0, got {resolution!r}")
    return float(radius_m) / float(resolution)


def check_not_inflated(occupied: np.ndarray, inflated: np.ndarray, cell: tuple[int, int],
                       what: str, radius_m: float) -> None:
    """Raise START_/GOAL_OCCUPIED naming inflation when ``cell`` is free but inflated."""
    r, c = cell
    h, w = inflated.shape
    if 0 <= r < h and 0 <= c < w and inflated[r, c] and not occupied[r, c]:
        exc = StartOccupied if what == "start" else GoalOccupied
        raise exc(f"{what} {(r, c)} is free but within the robot radius {radius_m:g} m of an "
                  "obstacle (inflation)")


def components(free: np.ndarray, corners: str = "no-squeeze") -> np.ndarray:
    """Component label of every free cell (0 for blocked cells) under the corner
    rule ``corners``: 8-connected for ``"allow"``, 4-connected otherwise (see the
    module docstring)."""
    if corners not in CORNER_RULES:
        raise InvalidRequest(f"unknown corner rule {corners!r}; expected one of {list(CORNER_RULES)}")
    labels, _ = ndimage.label(np.asarray(free, dtype=bool), structure=EIGHT if corners == "allow" else FOUR)
    return labels


def resolve_goal(free: np.ndarray, labels: np.ndarray, start: tuple[int, int],
                 goal: tuple[int, int], tolerance_cells: float) -> tuple[int, int]:
    """The goal to plan to, applying the tolerance when the goal is not usable.

    A free goal in the start's component is returned as is.  Otherwise the
    nearest free cell of the start's component within ``tolerance_cells`` of
    the goal is returned; GoalOccupied is raised when there is none.
    """
    h, w = free.shape
    gr, gc = goal
    comp = labels[start] if (0 <= start[0] < h and 0 <= start[1] < w) else 0
    inside = 0 <= gr < h and 0 <= gc < w
    if inside and free[gr, gc] and (labels[gr, gc] == comp or tolerance_cells <= 0):
        return goal
    if tolerance_cells <= 0:
        raise GoalOccupied(f"goal {goal} is an occupied cell")
    t = float(tolerance_cells)
    k = int(np.floor(t))
    r0, r1 = max(0, gr - k), min(h, gr + k + 1)
    c0, c1 = max(0, gc - k), min(w, gc + k + 1)
    if r0 >= r1 or c0 >= c1:
        raise GoalOccupied(f"goal {goal} is outside the map and no free cell lies within the tolerance")
    rr, cc = np.mgrid[r0:r1, c0:c1]
    d2 = (rr - gr) ** 2 + (cc - gc) ** 2
    ok = free[r0:r1, c0:c1] & (d2 <= t * t) & (labels[r0:r1, c0:c1] == comp) & (comp > 0)
    if not ok.any():
        raise GoalOccupied(f"goal {goal} is occupied and no free cell reachable from the start lies "
                           f"within the tolerance of {t:g} cells")
    cand = np.argwhere(ok)
    dd = d2[ok]
    order = np.lexsort((cand[:, 1], cand[:, 0], dd))
    r, c = cand[order[0]]
    return int(r + r0), int(c + c0)


__all__ = ["inflate", "radius_to_cells", "check_not_inflated", "components", "resolve_goal"]
