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

import math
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
    # C-contiguous, as obstacle_distance_updated's results are: the metrics kernel then
    # has one signature (a strided view compiled a second one at the first map update)
    return np.ascontiguousarray(dist[1:-1, 1:-1], dtype=np.float64)


def obstacle_distance_updated(distance: np.ndarray, occupied: np.ndarray, rows: np.ndarray,
                              cols: np.ndarray) -> np.ndarray:
    """:func:`obstacle_distance` of ``occupied``, given ``distance`` of the
    previous version, which differed only at the cells ``(rows, cols)``.

    Recomputes a window around the changed cells' bounding box B, equal to the
    full transform cell for cell.  With B grown by M as the window W and W grown
    by M again as its context E: a cell outside W whose old distance is below its
    distance to B has its nearest obstacle outside B and no changed cell nearer,
    so it keeps its distance; a cell of W whose distance within E is at most M
    has its nearest obstacle inside E.  M doubles until both hold (checked), or
    the context covers most of the map, which is then transformed whole.
    """
    occ = np.asarray(occupied, dtype=bool)
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    h, w = occ.shape
    if rows.size == 0:
        return distance
    r0, r1, c0, c1 = int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1
    M = 8
    while True:
        wr0, wr1, wc0, wc1 = max(r0 - M, 0), min(r1 + M, h), max(c0 - M, 0), min(c1 + M, w)
        er0, er1, ec0, ec1 = max(wr0 - M, 0), min(wr1 + M, h), max(wc0 - M, 0), min(wc1 + M, w)
        if (er1 - er0) * (ec1 - ec0) > 0.5 * h * w:
            return obstacle_distance(occ)
        if _keeps_outside(distance, r0, r1, c0, c1, wr0, wr1, wc0, wc1, M):
            # the context, padded with blocked cells only where it meets the map border
            pad = ((1 if er0 == 0 else 0, 1 if er1 == h else 0), (1 if ec0 == 0 else 0, 1 if ec1 == w else 0))
            sub = np.pad(~occ[er0:er1, ec0:ec1], pad, mode="constant", constant_values=False)
            d = ndimage.distance_transform_edt(sub)
            d = d[pad[0][0]:d.shape[0] - pad[0][1], pad[1][0]:d.shape[1] - pad[1][1]]
            win = d[wr0 - er0:wr1 - er0, wc0 - ec0:wc1 - ec0]
            if win.size == 0 or float(win.max()) <= M:
                out = distance.copy()
                out[wr0:wr1, wc0:wc1] = win
                return out
        M *= 2


@njit(cache=True, nogil=True)
def _keeps_outside(distance, r0, r1, c0, c1, wr0, wr1, wc0, wc1, M):
    """Whether every cell outside the window ``W = [wr0, wr1) x [wc0, wc1)`` keeps its
    distance: it does when its old distance is below its distance to the changed
    cells' box ``B = [r0, r1) x [c0, c1)`` (its nearest obstacle is then outside B,
    and no changed cell is nearer).  Every cell outside W is more than M from B, so
    only distances >= M need a look.  One pass without temporaries: the update of
    a 512² map's distance after a 3x3 obstacle takes 1-6 ms with it, 9-15 ms with
    the numpy masks it replaced."""
    h, w = distance.shape
    for r in range(h):
        in_rows = wr0 <= r < wr1
        dr = max(r0 - r, r - (r1 - 1), 0)
        for c in range(w):
            d = distance[r, c]
            if not d >= M:
                continue
            if in_rows and wc0 <= c < wc1:
                continue
            dc = max(c0 - c, c - (c1 - 1), 0)
            if not d < math.sqrt(float(dr * dr + dc * dc)):
                return False
    return True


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


def corner_moves(cells: Sequence[tuple[int, int]] | np.ndarray, occupied: np.ndarray) -> tuple[int, int]:
    """``(squeezes, cuts)`` of a cell path on ``occupied``: its diagonal moves whose
    two orthogonal cells are both blocked (a squeeze between diagonal walls, which
    ``"no-squeeze"`` forbids) and those with exactly one blocked (cutting a corner,
    which ``"forbid"``, Moving AI's rule, also forbids)."""
    arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    if len(arr) < 2:
        return 0, 0
    occ = np.asarray(occupied, dtype=bool)
    a, b = arr[:-1], arr[1:]
    diag = (a[:, 0] != b[:, 0]) & (a[:, 1] != b[:, 1])
    a, b = a[diag], b[diag]
    side1 = occ[b[:, 0], a[:, 1]]
    side2 = occ[a[:, 0], b[:, 1]]
    return int(np.count_nonzero(side1 & side2)), int(np.count_nonzero(side1 ^ side2))


__all__ = ["obstacle_distance", "PathMetrics", "path_metrics", "corner_moves"]
