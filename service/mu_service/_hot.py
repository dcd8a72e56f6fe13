"""Numba kernels of the service's hot path (cached-goal plans).

:func:`path_reply_arrays` turns the cells of a greedy ascent into everything a plan
reply needs in one call: the path metrics of eqs. 31-34 (as
:func:`mu_service.planner.metrics.path_metrics` computes them), the world points of
the cell centres (as :meth:`GridMap.cell_to_world` for an unrotated map), and whether
the path is still clear on the newest grid.  The arithmetic is the same, operation
for operation, as the reference code, so the results are bit-identical (tested).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["path_reply_arrays"]


@njit(cache=True, nogil=True)
def path_reply_arrays(cells, m, distance, newest_occ, ox, oy, res, height, world):  # type: ignore[no-untyped-def]
    """Metrics, world points and clearance of ``cells[:m]`` (an 8-connected path).

    Writes ``world[:m]`` and returns ``(n_steps, n_diag, d_min, d_sum, connected, clear)``:
    ``connected`` False if some move is not to an 8-neighbour; ``clear`` False if a
    cell is occupied in ``newest_occ``.
    """
    n_diag = 0
    connected = True
    clear = True
    d_min = distance[cells[0, 0], cells[0, 1]]
    d_sum = 0.0
    for k in range(m):
        r = cells[k, 0]
        c = cells[k, 1]
        if k > 0:
            dr = abs(r - cells[k - 1, 0])
            dc = abs(c - cells[k - 1, 1])
            if dr > 1 or dc > 1:
                connected = False
            if dr == 1 and dc == 1:
                n_diag += 1
        d = distance[r, c]
        d_sum += d
        if d < d_min:
            d_min = d
        if newest_occ[r, c]:
            clear = False
        # GridMap.cell_to_world / engine._world_points, yaw 0: same operations, same order
        world[k, 0] = ox + (c + 0.5) * res
        world[k, 1] = oy + ((height - 1 - r) + 0.5) * res
    return m - 1, n_diag, d_min, d_sum, connected, clear


def warm() -> None:
    """Compile (or load from numba's cache) before the first request needs it."""
    cells = np.zeros((2, 2), dtype=np.int64)
    cells[1, 1] = 1
    world = np.empty((2, 2))
    path_reply_arrays(cells, 2, np.ones((2, 2)), np.zeros((2, 2), dtype=np.bool_), 0.0, 0.0, 1.0, 2, world)
