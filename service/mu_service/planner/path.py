"""Greedy ascent on the μ field (eq. 30) and the resulting plan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _kernels as K
from .field import Field
from .metrics import path_metrics


@dataclass(frozen=True, eq=False)
class Plan:
    """A path from ``start`` to a goal cell, with the paper's metrics (in cells)."""

    start: tuple[int, int]
    goal: tuple[int, int]
    cells: list[tuple[int, int]]
    n_steps: int
    length: float
    d_min: float
    d_avg: float
    log_mu: list[float]

    def world_points(self, grid) -> list[tuple[float, float]]:  # type: ignore[no-untyped-def]
        return [grid.cell_to_world(r, c) for r, c in self.cells]


def ascend(field: Field, free: np.ndarray, start: tuple[int, int]) -> list[tuple[int, int]] | None:
    """Cells visited by greedy ascent from ``start``; None if it stalls.

    At each step the robot moves to the free 8-neighbour with the highest
    ``log_mu``, which must be strictly higher than the current cell's.  Exact
    ties go to the first neighbour in the order N, E, S, W, NE, SE, SW, NW
    (straight moves before diagonal ones).  The walk ends on a goal cell.
    """
    h, w = free.shape
    maxsteps = int(np.count_nonzero(free)) + 1
    out = np.empty((maxsteps, 2), dtype=np.int64)
    m = K.ascend(field.log_mu, free, field.goal_mask, int(start[0]), int(start[1]), maxsteps, out)
    if m < 0:
        return None
    return [(int(r), int(c)) for r, c in out[:m]]


def make_plan(cells: list[tuple[int, int]], field: Field, distance: np.ndarray) -> Plan:
    pm = path_metrics(cells, distance)
    lm = [float(field.log_mu[r, c]) for r, c in cells]
    return Plan(
        start=cells[0],
        goal=cells[-1],
        cells=cells,
        n_steps=pm.n_steps,
        length=pm.length,
        d_min=pm.d_min,
        d_avg=pm.d_avg,
        log_mu=lm,
    )


__all__ = ["Plan", "ascend", "make_plan"]
