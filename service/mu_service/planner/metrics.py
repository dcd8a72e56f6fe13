"""Path metrics of the paper (eqs. 31-34).

All distances are in **cells** (multiply by the map resolution for metres):

* ``n_steps`` (eq. 31): the number of moves, ``len(cells) - 1``.
* ``length`` (eq. 32, *p_len*): the sum of the Euclidean lengths of the moves,
  1 for a straight move and sqrt(2) for a diagonal one.
* ``d_min`` (eq. 33): the smallest obstacle distance over the cells of the path.
* ``d_avg`` (eq. 34): the mean obstacle distance over the cells of the path.

The obstacle distance of a cell is the Euclidean distance between its centre and
the centre of the nearest *blocked* cell, where the map border counts as
boundary: the grid is padded by one ring of blocked cells before the distance
transform, so a free cell on the edge of the map has distance 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numba import njit
from scipy import ndimage


def obstacle_distance(occupied: np.ndarray) -> np.ndarray:
    """Euclidean distance (cells) from every cell to the nearest blocked cell.

    The border counts as boundary; blocked cells get 0.
    """
    occ = np.asarray(occupied, dtype=bool)
    padded = np.pad(~occ, 1, mode="constant", constant_values=False)
    dist = ndimage.distance_transform_edt(padded)
    return np.asarray(dist[1:-1, 1:-1], dtype=np.float64)


@dataclass(frozen=True)
class PathMetrics:
    n_steps: int
    length: float
    d_min: float
    d_avg: float


def path_metrics(cells: Sequence[tuple[int, int]], distance: np.ndarray) -> PathMetrics:
    """Metrics of eqs. 31-34 for a cell path, given :func:`obstacle_distance`."""
    arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    if len(arr) == 0:
        raise ValueError("path_metrics: empty path")
    n_steps, n_diag, d_min, d_sum, ok = _metrics(arr, np.asarray(distance, dtype=np.float64))
    if not ok:
        raise ValueError("path_metrics: path is not 8-connected")
    return PathMetrics(
        n_steps=int(n_steps),
        length=float((n_steps - n_diag) + np.sqrt(2.0) * n_diag),
        d_min=float(d_min),
        d_avg=float(d_sum / len(arr)),
    )


@njit(cache=True, nogil=True)
def _metrics(arr, distance):  # type: ignore[no-untyped-def]
    m = arr.shape[0]
    n_diag = 0
    ok = True
    d_min = distance[arr[0, 0], arr[0, 1]]
    d_sum = d_min
    for k in range(1, m):
        dr = abs(arr[k, 0] - arr[k - 1, 0])
        dc = abs(arr[k, 1] - arr[k - 1, 1])
        if dr > 1 or dc > 1:
            ok = False
        if dr == 1 and dc == 1:
            n_diag += 1
        d = distance[arr[k, 0], arr[k, 1]]
        d_sum += d
        if d < d_min:
            d_min = d
    return m - 1, n_diag, d_min, d_sum, ok


__all__ = ["obstacle_distance", "PathMetrics", "path_metrics"]
