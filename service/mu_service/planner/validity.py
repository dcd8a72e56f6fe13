"""Path validity, in the spirit of Nav2's ``IsPathValid``: is a path (cells, or
continuous points) still free on a map version, under its corner rule, for a robot
of a given radius, below a cost limit?

A pose is **invalid** when its cell

* lies outside the map, or is blocked (occupied, or a blocking cost);
* lies within the robot radius of a blocked cell or the border (the footprint
  inflation of :func:`.footprint.inflate`);
* has a cost ``>= max_cost`` (Nav2's rule; the default 254 flags only what blocks
  anyway: 253 and 254 are blocked, and 255 is governed by the next rule);
* is unknown and unknown cells count as obstacles: ``consider_unknown_as_obstacle``
  True always, False never (Nav2's default), None (ours) as the map plans them
  (blocked unless the map plans unknown cells as free).  Unknown cells are the cost
  layer's 255 cells, or, for a map without a cost layer, its file's unknown cells;

or when the **step** from the previous pose is impossible: for cell paths, a jump to a
cell that is not an 8-neighbour, or a diagonal step the map's corner rule forbids;
for continuous paths, a segment that crosses an invalid cell (every cell whose closed
square it meets, an exact traversal) or passes exactly through a cell corner in a way
the corner rule forbids (between two blocked cells under ``"no-squeeze"``, past one
under ``"forbid"``).  The step's invalid index is the later pose's.

``max_cost_met`` is the highest cost over the poses' cells and the cells the steps
traverse: the cost layer's value, 254 for a cell blocked without a cost (and for a
pose outside the map), 0 without a cost layer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numba import njit

from .costs import LETHAL, UNKNOWN
from .errors import InvalidRequest
from .operator import CORNER_RULES

__all__ = ["PathValidity", "check_path", "effective_cost", "unknown_cells", "warm"]


@dataclass(frozen=True)
class PathValidity:
    valid: bool
    #: indices of the invalid poses, ascending
    invalid: list[int]
    #: the highest cost met along the path (see the module docstring)
    max_cost_met: int
    #: why the first invalid pose is invalid ("" when valid)
    reason: str = ""


def effective_cost(occupied: np.ndarray, cost: np.ndarray | None) -> np.ndarray:
    """(H, W) uint8: the cost layer's value, and at least 254 where the occupancy
    blocks a cell that the layer does not (blocked without a cost)."""
    occ = np.asarray(occupied, dtype=bool)
    if cost is None:
        return np.where(occ, np.uint8(LETHAL), np.uint8(0)).astype(np.uint8)
    c = np.asarray(cost, dtype=np.uint8)
    return np.where(occ & (c < 253), np.uint8(LETHAL), c).astype(np.uint8)


def unknown_cells(shape: tuple[int, int], cost: np.ndarray | None, unknown: np.ndarray | None) -> np.ndarray:
    """Unknown cells: the cost layer's 255, else the map file's unknown mask (else none)."""
    if cost is not None:
        return np.asarray(cost) == UNKNOWN
    if unknown is not None:
        return np.asarray(unknown, dtype=bool)
    return np.zeros(shape, dtype=bool)


def _traverse(p: tuple[float, float], q: tuple[float, float]) -> tuple[list[tuple[int, int]],
                                                                        list[tuple[tuple[int, int], tuple[int, int]]]]:
    """Cells whose closed square the segment p-q meets, except those it touches only
    at a corner point, and the (side, side) cell pairs of each exact corner passage.

    Cell (r, c) is the square [r - 1/2, r + 1/2] x [c - 1/2, c + 1/2].  Points on a
    cell edge (not a corner) meet both cells.
    """
    y0, x0 = p[0] + 0.5, p[1] + 0.5
    y1, x1 = q[0] + 0.5, q[1] + 0.5
    cells: list[tuple[int, int]] = []
    corners: list[tuple[tuple[int, int], tuple[int, int]]] = []
    dy, dx = y1 - y0, x1 - x0
    n = max(abs(dy), abs(dx))
    if n == 0:
        r, c = math.floor(y0), math.floor(x0)
        cells.append((r, c))
        if y0 == r:
            cells.append((r - 1, c))
        if x0 == c:
            cells.append((r, c - 1))
        if y0 == r and x0 == c:  # a corner point: all four cells
            cells.append((r - 1, c - 1))
        return cells, corners
    # walk the grid lines crossed, in order of the parameter t along the segment
    ts = {0.0, 1.0}
    if dy:
        lo, hi = sorted((y0, y1))
        for k in range(math.ceil(lo), math.floor(hi) + 1):
            ts.add((k - y0) / dy)
    if dx:
        lo, hi = sorted((x0, x1))
        for k in range(math.ceil(lo), math.floor(hi) + 1):
            ts.add((k - x0) / dx)
    order = sorted(t for t in ts if 0.0 <= t <= 1.0)
    for a, b in zip(order, order[1:]):  # the interior of each piece lies in one cell
        tm = 0.5 * (a + b)
        cells.append((math.floor(y0 + tm * dy), math.floor(x0 + tm * dx)))
    for t in order:  # the crossing points themselves
        y, x = y0 + t * dy, x0 + t * dx
        on_h, on_v = y == math.floor(y), x == math.floor(x)
        r, c = math.floor(y), math.floor(x)
        if on_h and on_v:
            # a corner point of four cells: the segment passes from one quadrant to
            # the diagonally opposite one (or runs along a grid line through it)
            if dy and dx:
                sr = 1 if dy > 0 else -1
                sc = 1 if dx > 0 else -1
                before = (r - (1 if sr > 0 else 0), c - (1 if sc > 0 else 0))
                after = (before[0] + sr, before[1] + sc)
                if 0.0 < t < 1.0:
                    corners.append(((after[0], before[1]), (before[0], after[1])))
                else:  # an end point on a corner: it stands in all four cells
                    cells += [(r - 1, c - 1), (r - 1, c), (r, c - 1), (r, c)]
            else:  # along a grid line through the corner: both sides, as an edge
                cells += [(r - 1, c - 1), (r - 1, c), (r, c - 1), (r, c)]
        elif on_h:
            cells += [(r - 1, c), (r, c)]
        elif on_v:
            cells += [(r, c - 1), (r, c)]
    return cells, corners


# codes of a cell's problem (0: none), in the order they are tested
_OUTSIDE, _UNKNOWN, _BLOCKED, _RADIUS, _COST = 1, 2, 3, 4, 5


@njit(cache=True, nogil=True)
def _cell_code(r, c, occ, unk, eff, dist, radius, max_cost, unk_obstacle):
    """(problem code, cost met) of cell (r, c)."""
    h, w = occ.shape
    if r < 0 or r >= h or c < 0 or c >= w:
        return _OUTSIDE, 254
    v = np.int64(eff[r, c])
    if unk[r, c]:
        if unk_obstacle:
            return _UNKNOWN, v
        if radius > 0.0 and dist[r, c] <= radius:
            return _RADIUS, v
        return 0, v  # unknown as free space: neither blocked nor costly
    if occ[r, c]:
        return _BLOCKED, v
    if radius > 0.0 and dist[r, c] <= radius:
        return _RADIUS, v
    if v >= max_cost:
        return _COST, v
    return 0, v


@njit(cache=True, nogil=True)
def _side_blocked(r, c, occ, unk, unk_obstacle):
    h, w = occ.shape
    if r < 0 or r >= h or c < 0 or c >= w:
        return True
    return occ[r, c] and (unk_obstacle or not unk[r, c])


@njit(cache=True, nogil=True)
def _corner_bad(ra, ca, rb, cb, occ, unk, unk_obstacle, rule):
    """A diagonal passage between the side cells a and b against the corner rule
    (rule 0 allow, 1 no-squeeze, 2 forbid)."""
    if rule == 0:
        return False
    sa = _side_blocked(ra, ca, occ, unk, unk_obstacle)
    sb = _side_blocked(rb, cb, occ, unk, unk_obstacle)
    return (sa and sb) if rule == 1 else (sa or sb)


@njit(cache=True, nogil=True)
def _check_cells(path, occ, unk, eff, dist, radius, max_cost, unk_obstacle, rule, code, step):
    """Cell paths: ``code[i]`` the pose cell's problem, ``step[i]`` 1 for a jump, 2 for
    a diagonal against the rule; returns the highest cost met."""
    met = 0
    for i in range(path.shape[0]):
        r = path[i, 0]
        c = path[i, 1]
        k, v = _cell_code(r, c, occ, unk, eff, dist, radius, max_cost, unk_obstacle)
        code[i] = k
        if v > met:
            met = v
        step[i] = 0
        if i > 0:
            dr = r - path[i - 1, 0]
            dc = c - path[i - 1, 1]
            if abs(dr) > 1 or abs(dc) > 1:
                step[i] = 1
            elif dr != 0 and dc != 0 and _corner_bad(r, path[i - 1, 1], path[i - 1, 0], c, occ, unk,
                                                    unk_obstacle, rule):
                step[i] = 2
    return met


@njit(cache=True, nogil=True)
def _check_segments(pts, occ, unk, eff, dist, radius, max_cost, unk_obstacle, rule, code, step, ts):
    """Continuous paths: as :func:`_check_cells`, the cells of each step being every
    cell whose closed square the segment meets (``code[i]`` the first problem met by
    the segment into pose i, or of pose 0's own cells), ``step[i]`` 2 for a corner
    passage against the rule.  ``ts`` is scratch of at least 2 * (H + W) + 4 floats."""
    h, w = occ.shape
    met = 0
    n = pts.shape[0]
    for i in range(n):
        y1 = pts[i, 0] + 0.5
        x1 = pts[i, 1] + 0.5
        if i == 0:
            y0, x0 = y1, x1
        else:
            y0 = pts[i - 1, 0] + 0.5
            x0 = pts[i - 1, 1] + 0.5
        code[i] = 0
        step[i] = 0
        dy = y1 - y0
        dx = x1 - x0
        # the crossing parameters t of the grid lines, bounded by the map (a segment
        # reaching outside is stopped there: its pose is outside anyway)
        m = 0
        ts[m] = 0.0
        m += 1
        ts[m] = 1.0
        m += 1
        if dy != 0.0:
            lo = max(min(y0, y1), -1.0)
            hi = min(max(y0, y1), h + 1.0)
            k = math.ceil(lo)
            while k <= hi and m < ts.shape[0]:
                t = (k - y0) / dy
                if 0.0 < t < 1.0:
                    ts[m] = t
                    m += 1
                k += 1
        if dx != 0.0:
            lo = max(min(x0, x1), -1.0)
            hi = min(max(x0, x1), w + 1.0)
            k = math.ceil(lo)
            while k <= hi and m < ts.shape[0]:
                t = (k - x0) / dx
                if 0.0 < t < 1.0:
                    ts[m] = t
                    m += 1
                k += 1
        srt = np.sort(ts[:m])
        worst = 0
        for j in range(m):
            t = srt[j]
            y = y0 + t * dy
            x = x0 + t * dx
            r = math.floor(y)
            c = math.floor(x)
            # the piece after this point (inside one cell)
            if j + 1 < m and srt[j + 1] > t:
                tm = 0.5 * (t + srt[j + 1])
                kk, v = _cell_code(math.floor(y0 + tm * dy), math.floor(x0 + tm * dx), occ, unk, eff, dist,
                                   radius, max_cost, unk_obstacle)
                if v > met:
                    met = v
                if kk and not worst:
                    worst = kk
            on_h = y == r
            on_v = x == c
            if on_h and on_v:
                if dy != 0.0 and dx != 0.0 and 0.0 < t < 1.0:
                    sr = 1 if dy > 0 else -1
                    sc = 1 if dx > 0 else -1
                    br = r - (1 if sr > 0 else 0)
                    bc = c - (1 if sc > 0 else 0)
                    if _corner_bad(br + sr, bc, br, bc + sc, occ, unk, unk_obstacle, rule):
                        step[i] = 2
                else:
                    for rr in (r - 1, r):
                        for cc in (c - 1, c):
                            kk, v = _cell_code(rr, cc, occ, unk, eff, dist, radius, max_cost, unk_obstacle)
                            if v > met:
                                met = v
                            if kk and not worst:
                                worst = kk
            elif on_h or on_v:
                for q in range(2):
                    rr = r - 1 + q if on_h else r
                    cc = c - 1 + q if on_v else c
                    kk, v = _cell_code(rr, cc, occ, unk, eff, dist, radius, max_cost, unk_obstacle)
                    if v > met:
                        met = v
                    if kk and not worst:
                        worst = kk
        code[i] = worst
    return met


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.setflags(write=False)
    return v


_REASONS = {_OUTSIDE: "is outside the map", _UNKNOWN: "is unknown (counted as an obstacle)",
            _BLOCKED: "is blocked", _RADIUS: "is within the robot radius of an obstacle",
            _COST: "has a cost >= max_cost"}


def check_path(path: Sequence[Sequence[float]] | np.ndarray, occupied: np.ndarray, *, corners: str = "no-squeeze",
               cost: np.ndarray | None = None, unknown: np.ndarray | None = None, unknown_as_free: bool = False,
               max_cost: int = 254, consider_unknown_as_obstacle: bool | None = None,
               distance: np.ndarray | None = None, radius_cells: float = 0.0,
               continuous: bool = False) -> PathValidity:
    """The validity of ``path`` (see the module docstring).

    ``path``: (n, 2) cells (row, col) or, with ``continuous``, points in cell units
    (cell centres at integers).  ``occupied`` is the map version's blocked mask (a
    GridMap's ``occupied``: cost-blocked cells included); ``cost`` its cost layer;
    ``unknown`` the file's unknown mask; ``distance`` the obstacle distance
    (:func:`.metrics.obstacle_distance`) of ``occupied``, computed when needed and
    not given.
    """
    if corners not in CORNER_RULES:
        raise InvalidRequest(f"unknown corner rule {corners!r}; expected one of {list(CORNER_RULES)}")
    if isinstance(max_cost, bool) or not isinstance(max_cost, (int, np.integer)) or not 0 <= max_cost <= 255:
        raise InvalidRequest(f"max_cost must be an integer in 0..255, got {max_cost!r}")
    if not (math.isfinite(radius_cells) and radius_cells >= 0):
        raise InvalidRequest(f"robot radius must be finite and >= 0, got {radius_cells!r}")
    occ = np.ascontiguousarray(occupied, dtype=np.bool_)
    h, w = occ.shape
    eff = effective_cost(occ, cost)
    unk = np.ascontiguousarray(unknown_cells((h, w), cost, unknown))
    unk_obstacle = (not unknown_as_free) if consider_unknown_as_obstacle is None else bool(consider_unknown_as_obstacle)
    dist = np.zeros((1, 1))
    if radius_cells > 0:
        from .metrics import obstacle_distance

        if not unk_obstacle and np.any(unk & occ):
            dist = obstacle_distance(occ & ~unk)  # unknown cells are no obstacles here
        else:
            dist = obstacle_distance(occ) if distance is None else np.asarray(distance, dtype=np.float64)
    dist = np.ascontiguousarray(dist, dtype=np.float64)
    eff = np.ascontiguousarray(eff, dtype=np.uint8)
    # read-only views throughout (a GridMap's arrays are): one compiled signature per kernel
    occ, unk, eff, dist = (_readonly(a) for a in (occ, unk, eff, dist))
    rule = CORNER_RULES.index(corners)
    if continuous:
        pts = np.ascontiguousarray(path, dtype=np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(pts)):
            raise InvalidRequest("the path has a non-finite coordinate")
    else:
        raw = np.asarray(path)
        if raw.size and not np.issubdtype(raw.dtype, np.integer):
            if not (np.all(np.isfinite(raw.astype(np.float64))) and np.all(raw == np.round(raw))):
                raise InvalidRequest("a cell path must hold integer cells")
        pts = np.ascontiguousarray(np.clip(raw.astype(np.float64), -2.0**62, 2.0**62), dtype=np.float64)
        pts = pts.astype(np.int64).reshape(-1, 2)
    if len(pts) == 0:
        raise InvalidRequest("the path has no poses")
    n = len(pts)
    code = np.zeros(n, dtype=np.int64)
    step = np.zeros(n, dtype=np.int64)
    if continuous:
        # the traversal's work is the grid lines the steps cross: bounded, so that a
        # path of far jumps cannot hold a worker (a robot's poses are close together)
        d = np.abs(np.diff(pts, axis=0))
        work = float(np.minimum(d[:, 0], h + 2).sum() + np.minimum(d[:, 1], w + 2).sum()) if n > 1 else 0.0
        limit = 4.0 * (n + h + w)
        if work > limit:
            raise InvalidRequest(f"the path's steps cross {work:.0f} grid lines, more than the {limit:.0f} a "
                                 f"path of {n} poses on a {h}x{w} map may (4 x (poses + height + width)): "
                                 "send poses closer together")
        ts = np.empty(2 * (h + w) + 8)
        met = _check_segments(pts, occ, unk, eff, dist, float(radius_cells), int(max_cost), unk_obstacle, rule,
                              code, step, ts)
    else:
        met = _check_cells(pts, occ, unk, eff, dist, float(radius_cells), int(max_cost), unk_obstacle, rule,
                           code, step)
    bad = (code != 0) | (step != 0)
    invalid = np.flatnonzero(bad).tolist()
    reason = ""
    if invalid:
        i = invalid[0]
        where = f"pose {i} {pts[i].tolist()}"
        if code[i]:
            what = _REASONS[int(code[i])]
            reason = (f"{where}: {'the step to it crosses a cell that ' if continuous and i else 'its cell '}{what}"
                      + (f" ({max_cost})" if code[i] == _COST else ""))
        elif step[i] == 1:
            reason = f"{where}: the step from {pts[i - 1].tolist()} is not to an 8-neighbour"
        else:
            reason = f"{where}: the step to it passes diagonally between two cells against the corner rule {corners!r}"
    return PathValidity(not invalid, invalid, int(met), reason)


def warm() -> None:
    """Compile (or load from numba's cache) both kernels before a query needs them."""
    occ = np.zeros((3, 3), dtype=bool)
    check_path([(1, 1), (1, 2)], occ, radius_cells=0.5)
    check_path([(1.0, 1.0), (1.5, 2.0)], occ, continuous=True, radius_cells=0.5)
