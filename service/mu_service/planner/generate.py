"""Synthetic occupancy grids for tests and benchmarks (deterministic by seed)."""

from __future__ import annotations

import numpy as np


def maze(n_cells: int, width: int | tuple[int, int] = 1, *, seed: int = 0, loops: float = 0.0) -> np.ndarray:
    """A perfect maze (a spanning tree of ``n_cells`` x ``n_cells`` rooms) as a bool grid.

    Corridors are ``width`` cells wide (an int, or a ``(lo, hi)`` range drawn per
    maze row/column band), walls 1 cell.  ``loops`` is the fraction of extra
    walls knocked down to make cycles.  True = blocked.
    """
    rng = np.random.default_rng(seed)
    m = int(n_cells)
    if isinstance(width, tuple):
        lo, hi = width
        rw = rng.integers(lo, hi + 1, size=m)
        cw = rng.integers(lo, hi + 1, size=m)
    else:
        rw = np.full(m, int(width))
        cw = np.full(m, int(width))
    r_start = np.concatenate([[1], 1 + np.cumsum(rw + 1)[:-1]])
    c_start = np.concatenate([[1], 1 + np.cumsum(cw + 1)[:-1]])
    H = int(r_start[-1] + rw[-1] + 1)
    W = int(c_start[-1] + cw[-1] + 1)
    occ = np.ones((H, W), dtype=bool)
    for i in range(m):
        for j in range(m):
            occ[r_start[i]:r_start[i] + rw[i], c_start[j]:c_start[j] + cw[j]] = False

    def knock(i: int, j: int, a: int, b: int) -> None:
        if a != i:  # vertical neighbour: wall row below the upper room
            k = min(i, a)
            rr = r_start[k] + rw[k]
            occ[rr, c_start[j]:c_start[j] + cw[j]] = False
        else:
            k = min(j, b)
            cc = c_start[k] + cw[k]
            occ[r_start[i]:r_start[i] + rw[i], cc] = False

    visited = np.zeros((m, m), dtype=bool)
    stack = [(0, 0)]
    visited[0, 0] = True
    moves = ((0, 1), (1, 0), (0, -1), (-1, 0))
    while stack:
        i, j = stack[-1]
        nb = [(i + di, j + dj) for di, dj in moves
              if 0 <= i + di < m and 0 <= j + dj < m and not visited[i + di, j + dj]]
        if not nb:
            stack.pop()
            continue
        a, b = nb[int(rng.integers(len(nb)))]
        visited[a, b] = True
        knock(i, j, a, b)
        stack.append((a, b))
    if loops > 0:
        n_extra = int(loops * m * m)
        for _ in range(n_extra):
            i, j = int(rng.integers(m)), int(rng.integers(m - 1))
            if rng.random() < 0.5:
                knock(i, j, i, j + 1)
            else:
                knock(j, i, j + 1, i)
    return occ


def random_obstacles(h: int, w: int, fraction: float, *, seed: int = 0) -> np.ndarray:
    """Uniform random blocked cells (True = blocked)."""
    rng = np.random.default_rng(seed)
    return rng.random((h, w)) < fraction


__all__ = ["maze", "random_obstacles"]
