"""Smooth paths: gradient ascent of log μ in continuous space.

The path follows the gradient of the bilinear interpolant of ``log_mu`` over
cell centres with a fixed step (``step`` cells).  Where the interpolation
square touches a blocked cell, where the gradient is flat, or where a step
fails to increase the interpolated value (oscillation), the walker falls back
to the discrete greedy step: it heads for the best neighbour's centre of the
current cell (by at most one step), which always increases μ at cell centres.  Every position stays inside a free cell and every segment only
crosses free cells; the walk ends at the goal cell's centre, so the guarantee
of reaching the goal is kept.  If the continuous walk has not arrived within
its step budget, it finishes along the discrete path.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from . import _kernels as K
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


def _best_neighbour(lm: np.ndarray, moves: np.ndarray, r: int, c: int) -> tuple[int, int] | None:
    """The discrete greedy step (same corner rule and tie order as :func:`path.ascend`)."""
    k = int(K.best_step(lm, moves, r, c))
    if k < 0:
        return None
    dr, dc = NEIGHBOURS[k]
    return r + dr, c + dc


def segment_cells(p: tuple[float, float], q: tuple[float, float]) -> list[tuple[int, int]]:
    """Every cell whose closed square meets the segment p-q (cell (r, c) is
    the square [r - 1/2, r + 1/2] x [c - 1/2, c + 1/2]); a grid traversal
    (Amanatides-Woo) that also takes both side cells where it passes exactly
    through a corner."""
    y0, x0 = p[0] + 0.5, p[1] + 0.5
    y1, x1 = q[0] + 0.5, q[1] + 0.5
    r, c = int(math.floor(y0)), int(math.floor(x0))
    r1, c1 = int(math.floor(y1)), int(math.floor(x1))
    dy, dx = y1 - y0, x1 - x0
    sr = 1 if dy > 0 else -1
    sc = 1 if dx > 0 else -1
    tdy = abs(1.0 / dy) if dy != 0 else math.inf
    tdx = abs(1.0 / dx) if dx != 0 else math.inf
    ty = ((r + 1 - y0) if dy > 0 else (y0 - r)) * tdy if dy != 0 else math.inf
    tx = ((c + 1 - x0) if dx > 0 else (x0 - c)) * tdx if dx != 0 else math.inf
    out = [(r, c)]
    # points lying exactly on a cell border also touch the neighbour square
    if y0 == math.floor(y0):
        out.append((r - 1, c))
    if x0 == math.floor(x0):
        out.append((r, c - 1))
    for _ in range(4 * (abs(r1 - r) + abs(c1 - c)) + 4):
        if (r, c) == (r1, c1) or min(ty, tx) > 1.0:
            break
        if abs(ty - tx) < 1e-12:
            out.append((r + sr, c))
            out.append((r, c + sc))
            r += sr
            c += sc
            ty += tdy
            tx += tdx
        elif ty < tx:
            r += sr
            ty += tdy
        else:
            c += sc
            tx += tdx
        out.append((r, c))
    return out


def _segment_free(free: np.ndarray, p: tuple[float, float], q: tuple[float, float]) -> bool:
    """True when every cell the segment p-q touches is free (exact traversal)."""
    h, w = free.shape
    for r, c in segment_cells(p, q):
        if not (0 <= r < h and 0 <= c < w and free[r, c]):
            return False
    return True


def smooth_path(field, free: np.ndarray, cells: Sequence[tuple[int, int]], *,  # type: ignore[no-untyped-def]
                moves: np.ndarray, step: float = 0.5) -> list[tuple[float, float]]:
    """Continuous points (row, col in cell units, cell centres at integers)
    from the discrete path's start to its goal cell.

    ``moves`` is the planner's move mask (:attr:`Planner.moves`): the discrete
    fallback steps only as its corner rule allows.  A gradient step never
    touches a blocked cell (not even at a corner point), so the continuous path
    cannot slip through a diagonal gap either; a fallback step goes from cell
    centre to cell centre along an allowed move (under ``"no-squeeze"`` a
    diagonal one may touch the corner point of one blocked cell, never two)."""
    if not 0 < step <= 0.7:
        raise ValueError(f"step must be in (0, 0.7] cells, got {step!r}")
    lm = field.log_mu
    goalmask = field.goal_mask
    start = cells[0]
    goal = cells[-1]
    pts: list[tuple[float, float]] = [(float(start[0]), float(start[1]))]
    y, x = pts[0]
    # V: the walker's value, strictly increasing over accepted moves (the
    # interpolated log mu after a gradient step, the cell's log mu after a
    # discrete one), which rules out oscillation
    V = float(lm[start])
    budget = 8 * len(cells) + 100
    for _ in range(budget):
        cr, cc = int(round(y)), int(round(x))
        if goalmask[cr, cc]:
            if (y, x) != (float(cr), float(cc)):
                pts.append((float(cr), float(cc)))
            return pts
        cur = _bilinear(lm, free, y, x)
        if cur is not None:
            v, gy, gx = cur
            g = math.hypot(gy, gx)
            if g > 1e-12:
                ny, nx = y + step * gy / g, x + step * gx / g
                nxt = _bilinear(lm, free, ny, nx)
                if nxt is not None and nxt[0] > max(v, V) and _segment_free(free, (y, x), (ny, nx)):
                    y, x, V = ny, nx, float(nxt[0])
                    pts.append((y, x))
                    continue
        # discrete fallback: move to the best neighbour B of the current cell C;
        # lm[B] is at least any interpolated value around C, so V still grows
        nb = _best_neighbour(lm, moves, cr, cc)
        if nb is None:  # pragma: no cover - excluded by the maximum principle
            break
        if not _segment_free(free, (y, x), (float(nb[0]), float(nb[1]))) and (y, x) != (float(cr), float(cc)):
            pts.append((float(cr), float(cc)))  # back to C's centre first
        y, x, V = float(nb[0]), float(nb[1]), max(V, float(lm[nb]))
        pts.append((y, x))
    # budget exhausted: finish along the discrete path from the current cell
    cr, cc = int(round(y)), int(round(x))
    if (y, x) != (float(cr), float(cc)):
        pts.append((float(cr), float(cc)))
    rest = ascend(field, moves, (cr, cc)) or [(cr, cc), goal]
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


__all__ = ["smooth_path", "segment_cells", "path_length", "total_turning"]
