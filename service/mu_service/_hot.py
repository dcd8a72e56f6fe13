"""Numba kernels of the service's hot path (cached-goal plans).

:func:`path_reply_arrays` turns the cells of a greedy ascent into everything a plan
reply needs in one call: the path metrics of eqs. 31-34 (as
:func:`mu_service.planner.metrics.path_metrics` computes them), the world points of
the cell centres (as :meth:`GridMap.cell_to_world` for an unrotated map), and whether
the path is still clear on the newest grid.  The arithmetic is the same, operation
for operation, as the reference code, so the results are bit-identical (tested).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["path_reply_arrays", "diagonals_clear", "pack_path", "path_buffer_size", "pose_yaws"]


def path_buffer_size(m: int) -> int:
    """Bytes :func:`pack_path` may write for a path of ``m`` cells."""
    return 10 + m * 30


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


@njit(cache=True, nogil=True)
def pose_yaws(world, m, goal_yaw, out):  # type: ignore[no-untyped-def]
    """The heading of each of the ``m`` poses ``world[:m]`` (x, y) into ``out[:m]``:
    towards the next pose (``atan2(dy, dx)``); the last pose ``goal_yaw`` unless it is
    NaN, else the approach direction (the last step's; 0 for a single pose).  The one
    computation of the plan reply's yaws, on the fast and the model path alike."""
    for k in range(m - 1):
        out[k] = math.atan2(world[k + 1, 1] - world[k, 1], world[k + 1, 0] - world[k, 0])
    if m > 0:
        if not math.isnan(goal_yaw):
            out[m - 1] = goal_yaw
        elif m > 1:
            out[m - 1] = out[m - 2]
        else:
            out[m - 1] = 0.0
    return m


def yaws_of(points, goal_yaw) -> list[float]:  # type: ignore[no-untyped-def]
    """:func:`pose_yaws` of a list of (x, y) points, as a list of floats."""
    arr = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 2))
    out = np.empty(len(arr))
    pose_yaws(arr, len(arr), math.nan if goal_yaw is None else float(goal_yaw), out)
    return out.tolist()  # type: ignore[no-any-return]


@njit(cache=True, nogil=True)
def diagonals_clear(cells, m, occ, rule):  # type: ignore[no-untyped-def]
    """True when every diagonal move of ``cells[:m]`` is allowed by the corner rule
    ``rule`` (the index of ``operator.CORNER_RULES``: 0 allow, 1 no-squeeze: not between
    two blocked cells, 2 forbid: not past any blocked cell) in the occupancy ``occ``.
    The cells themselves are checked by :func:`path_reply_arrays`."""
    if rule == 0:
        return True
    for k in range(1, m):
        r0 = cells[k - 1, 0]
        c0 = cells[k - 1, 1]
        r1 = cells[k, 0]
        c1 = cells[k, 1]
        if r0 != r1 and c0 != c1:
            a = occ[r1, c0]
            b = occ[r0, c1]
            if (rule == 1 and a and b) or (rule == 2 and (a or b)):
                return False
    return True


def warm() -> None:
    """Compile (or load from numba's cache) before the first request needs it."""
    cells = np.zeros((2, 2), dtype=np.int64)
    cells[1, 1] = 1
    world = np.empty((2, 2))
    occ = np.zeros((2, 2), dtype=np.bool_)
    path_reply_arrays(cells, 2, np.ones((2, 2)), occ, 0.0, 0.0, 1.0, 2, world)
    diagonals_clear(cells, 2, occ, 1)
    pack_path(cells, 2, world.view(np.int64), np.empty(64, dtype=np.uint8))
    yaws_of([(0.0, 0.0), (1.0, 1.0)], None)


@njit(cache=True, nogil=True)
def _pack_uint(buf, p, v):  # type: ignore[no-untyped-def]
    """msgpack's smallest encoding of a non-negative int (as msgpack-python packs it)."""
    if v < 128:
        buf[p] = v
        return p + 1
    if v < 256:
        buf[p] = 0xCC
        buf[p + 1] = v
        return p + 2
    if v < 65536:
        buf[p] = 0xCD
        buf[p + 1] = v >> 8
        buf[p + 2] = v & 0xFF
        return p + 3
    buf[p] = 0xCE
    for i in range(4):
        buf[p + 1 + i] = (v >> (24 - 8 * i)) & 0xFF
    return p + 5


@njit(cache=True, nogil=True)
def _pack_array_header(buf, p, n):  # type: ignore[no-untyped-def]
    if n < 16:
        buf[p] = 0x90 | n
        return p + 1
    if n < 65536:
        buf[p] = 0xDC
        buf[p + 1] = n >> 8
        buf[p + 2] = n & 0xFF
        return p + 3
    buf[p] = 0xDD
    for i in range(4):
        buf[p + 1 + i] = (n >> (24 - 8 * i)) & 0xFF
    return p + 5


@njit(cache=True, nogil=True)
def _pack_double(buf, p, bits):  # type: ignore[no-untyped-def]
    buf[p] = 0xCB
    for i in range(8):
        buf[p + 1 + i] = (bits >> (56 - 8 * i)) & 0xFF
    return p + 9


@njit(cache=True, nogil=True)
def pack_path(cells, m, world_bits, buf):  # type: ignore[no-untyped-def]
    """msgpack of ``cells[:m]`` (non-negative ints) then of the world points whose
    float64 bit patterns are ``world_bits[:m]`` (int64 view), as two arrays of pairs,
    into ``buf``; returns the end of each: ``(end_cells, end_world)``.  The bytes are
    those ``msgpack.packb`` writes for ``cells.tolist()`` and ``world.tolist()``."""
    p = _pack_array_header(buf, 0, m)
    for k in range(m):
        buf[p] = 0x92
        p = _pack_uint(buf, p + 1, cells[k, 0])
        p = _pack_uint(buf, p, cells[k, 1])
    end_cells = p
    p = _pack_array_header(buf, p, m)
    for k in range(m):
        buf[p] = 0x92
        p = _pack_double(buf, p + 1, world_bits[k, 0])
        p = _pack_double(buf, p, world_bits[k, 1])
    return end_cells, p
