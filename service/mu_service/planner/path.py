"""Greedy ascent on the μ field (eq. 30) and the resulting plan."""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dc_field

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
    #: ``cells`` as an (n, 2) int64 array (read-only)
    array: np.ndarray = dc_field(default=None, repr=False)  # type: ignore[assignment]

    def world_points(self, grid) -> list[tuple[float, float]]:  # type: ignore[no-untyped-def]
        return [grid.cell_to_world(r, c) for r, c in self.cells]


def ascend(field: Field, moves: np.ndarray, start: tuple[int, int]) -> list[tuple[int, int]] | None:
    """Cells visited by greedy ascent from ``start``; None if it stalls.

    ``moves`` is the planner's move mask (:attr:`Planner.moves`,
    :func:`.operator.move_mask`): only the moves its corner rule allows are
    taken.  At each step the robot moves to the allowed neighbour with the
    highest ``log_mu``, which must be strictly higher than the current cell's.
    Exact ties go to the first neighbour in the order N, E, S, W, NE, SE, SW,
    NW (straight moves before diagonal ones).  The walk ends on a goal cell.
    """
    arr = ascend_array(field, moves, start)
    return None if arr is None else list(map(tuple, arr.tolist()))


def ascend_array(field: Field, moves: np.ndarray, start: tuple[int, int]) -> np.ndarray | None:
    """:func:`ascend` as an (m, 2) int64 array of (row, col)."""
    if moves.dtype != np.uint8:
        raise TypeError(f"moves must be a uint8 move mask (operator.move_mask), got dtype {moves.dtype}")
    # a strictly increasing walk visits each free cell at most once
    maxsteps = int(np.count_nonzero(moves)) + 2
    out = np.empty((maxsteps, 2), dtype=np.int64)
    m = K.ascend(field.log_mu, moves, field.goal_mask, int(start[0]), int(start[1]), maxsteps, out)
    if m < 0:
        return None
    return out[:m]


def make_plan(cells: list[tuple[int, int]] | np.ndarray, fld: Field, distance: np.ndarray) -> Plan:
    arr = np.array(cells, dtype=np.int64).reshape(-1, 2)
    arr.setflags(write=False)
    pm = path_metrics(arr, distance)
    lm = fld.log_mu[arr[:, 0], arr[:, 1]].tolist()
    cells = list(map(tuple, arr.tolist()))
    return Plan(
        start=cells[0],
        goal=cells[-1],
        cells=cells,
        n_steps=pm.n_steps,
        length=pm.length,
        d_min=pm.d_min,
        d_avg=pm.d_avg,
        log_mu=lm,
        array=arr,
    )


__all__ = ["Plan", "ascend", "ascend_array", "make_plan"]
