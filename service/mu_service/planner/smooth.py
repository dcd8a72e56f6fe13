"""Smooth paths: gradient ascent of log μ in continuous space.

The path follows the gradient of the bilinear interpolant of ``log_mu`` over
cell centres with a fixed step (``step`` cells).  Where the interpolation
square touches a blocked cell, where the gradient is flat, or where a step
fails to increase the interpolated value (oscillation), the walker falls back
to one discrete greedy step (to the best neighbour's centre), which always
increases μ.  Every position stays inside a free cell and every segment only
crosses free cells; the walk ends at the goal cell's centre, so the guarantee
of reaching the goal is kept.  If the continuous walk has not arrived within
its step budget, it finishes along the discrete path.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .operator import NEIGHBOURS
from .path import ascend


def _bilinear(lm: np.ndarray, free: np.ndarray, y: float, x: float):  # type: ignore[no-untyped-def]
    """Value and gradient (d/dy, d/dx) of the interpolant at (y, x); None near walls."""
    h, w = lm.shape
    r0 = int(math.floor(y))
    c0 = int(math.floor(x))
    if r0 < 0 or c0 < 0 or r0 + 1 >= h or c0 + 1 >= w:
        return None
    if not (free[r0, c0] and free[r0 + 1, c0] and free[r0, c0 + 1] and free[r0 + 1, c0 + 1]):
        return None
    a, b, c, d = lm[r0, c0], lm[r0, c0 + 1], lm[r0 + 1, c0], lm[r0 + 1, c0 + 1]
    if not (np.isfinite(a) and np.isfinite(b) and np.isfinite(c) and np.isfinite(d)):
        return None
    fy, fx = y - r0, x - c0
    v = a * (1 - fy) * (1 - fx) + b * (1 - fy) * fx + c * fy * (1 - fx) + d * fy * fx
    gy = (c - a) * (1 - fx) + (d - b) * fx
    gx = (b - a) * (1 - fy) + (d - c) * fy
    return v, gy, gx


def _best_neighbour(lm: np.ndarray, free: np.ndarray, r: int, c: int) -> tuple[int, int] | None:
    """The discrete greedy step (same rule and tie order as :func:`path.ascend`)."""
    h, w = lm.shape
    best, out = lm[r, c], None
    for dr, dc in NEIGHBOURS:
        rr, cc = r + dr, c + dc
        if 0 <= rr < h and 0 <= cc < w and free[rr, cc] and lm[rr, cc] > best:
            best, out = lm[rr, cc], (rr, cc)
    return out


def _segment_free(free: np.ndarray, p: tuple[float, float], q: tuple[float, float]) -> bool:
    """True when the cells under segment p-q (sampled finely) are all free."""
    n = max(2, int(math.ceil(4 * max(abs(q[0] - p[0]), abs(q[1] - p[1])))) + 1)
    h, w = free.shape
    for t in np.linspace(0.0, 1.0, n):
        r = int(round(p[0] + t * (q[0] - p[0])))
        c = int(round(p[1] + t * (q[1] - p[1])))
        if not (0 <= r < h and 0 <= c < w and free[r, c]):
            return False
    return True


def smooth_path(field, free: np.ndarray, cells: Sequence[tuple[int, int]], *,  # type: ignore[no-untyped-def]
                step: float = 0.5) -> list[tuple[float, float]]:
    """Continuous points (row, col in cell units, cell centres at integers)
    from the discrete path's start to its goal cell."""
    if not 0 < step <= 0.7:
        raise ValueError(f"step must be in (0, 0.7] cells, got {step!r}")
    lm = field.log_mu
    goalmask = field.goal_mask
    start = cells[0]
    goal = cells[-1]
    pts: list[tuple[float, float]] = [(float(start[0]), float(start[1]))]
    y, x = pts[0]
    budget = 8 * len(cells) + 100
    for _ in range(budget):
        cr, cc = int(round(y)), int(round(x))
        if goalmask[cr, cc]:
            if (y, x) != (float(cr), float(cc)):
                pts.append((float(cr), float(cc)))
            return pts
        cur = _bilinear(lm, free, y, x)
        moved = False
        if cur is not None:
            v, gy, gx = cur
            g = math.hypot(gy, gx)
            if g > 1e-12:
                ny, nx = y + step * gy / g, x + step * gx / g
                nxt = _bilinear(lm, free, ny, nx)
                if nxt is not None and nxt[0] > v and _segment_free(free, (y, x), (ny, nx)):
                    y, x = ny, nx
                    pts.append((y, x))
                    moved = True
        if not moved:
            # discrete fallback: snap to the current cell's centre, then one greedy step
            if (y, x) != (float(cr), float(cc)):
                if not _segment_free(free, (y, x), (cr, cc)):  # pragma: no cover - rounding keeps us inside
                    break
                y, x = float(cr), float(cc)
                pts.append((y, x))
                continue
            nb = _best_neighbour(lm, free, cr, cc)
            if nb is None:  # pragma: no cover - excluded by the maximum principle
                break
            y, x = float(nb[0]), float(nb[1])
            pts.append((y, x))
    # budget exhausted: finish along the discrete path from the current cell
    cr, cc = int(round(y)), int(round(x))
    if (y, x) != (float(cr), float(cc)):
        pts.append((float(cr), float(cc)))
    rest = ascend(field, free, (cr, cc)) or [(cr, cc), goal]
    pts.extend((float(r), float(c)) for r, c in rest[1:])
    return pts


def path_length(points: Sequence[Sequence[float]]) -> float:
    p = np.asarray(points, dtype=float)
    return float(np.sum(np.hypot(*np.diff(p, axis=0).T))) if len(p) > 1 else 0.0


def total_turning(points: Sequence[Sequence[float]]) -> float:
    """Sum of absolute heading changes (radians) along a polyline."""
    p = np.asarray(points, dtype=float)
    if len(p) < 3:
        return 0.0
    d = np.diff(p, axis=0)
    d = d[np.hypot(d[:, 0], d[:, 1]) > 1e-12]
    if len(d) < 2:
        return 0.0
    ang = np.arctan2(d[:, 0], d[:, 1])
    turn = np.diff(ang)
    turn = (turn + np.pi) % (2 * np.pi) - np.pi
    return float(np.sum(np.abs(turn)))


__all__ = ["smooth_path", "path_length", "total_turning"]
