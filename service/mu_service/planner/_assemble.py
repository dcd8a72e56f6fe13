"""The operator's rows in a front: the one place the supernodal factor reads the
operator's entries (both the plain and the extended-range fronts call it).

The entries are read off the grid (see :func:`.operator.move_mask`): the
diagonal of free cell (r, c) is ``dlut[level[r, c]]`` (1 without costs); each move
set in ``moves[r, c]`` is an off-diagonal ``-ws`` (straight) or ``-wd``
(diagonal).  The sparse matrix is never built.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .operator import NEIGHBOURS

_DR = np.array([d[0] for d in NEIGHBOURS], dtype=np.int64)
_DC = np.array([d[1] for d in NEIGHBOURS], dtype=np.int64)


@njit(cache=True, nogil=True)
def _assemble_operator(Ls, E, tof, k, m, p0, perm, cpos, where, moves, level, dlut, ws, wd):
    """Add the operator's rows of the front's pivots (the lower triangle of their
    columns, m x k column-major ``Ls``), entry (u, t) in units of
    ``2**E[tof[u], tof[t]]`` (tile exponents; all zero for a plain front)."""
    w = moves.shape[1]
    for t in range(k):
        q = perm[p0 + t]
        r = q // w
        c = q - r * w
        I = tof[t]
        Ls[t + t * m] += dlut[level[r, c]] * _unit(E[I, I])
        mv = moves[r, c]
        for d in range(8):
            if not (mv >> d) & 1:
                continue
            q2 = (r + _DR[d]) * w + c + _DC[d]
            if cpos[q2] < p0:
                continue  # eliminated in a descendant: assembled there
            u = where[q2]
            if u > t:
                Ls[u + t * m] -= (wd if d >= 4 else ws) * _unit(E[tof[u], I])


@njit(cache=True, nogil=True, inline="always")
def _unit(e):
    """2**-e (e >= 0 here: tile exponents are at least the operator entries' own)."""
    return 1.0 if e == 0 else math.ldexp(1.0, -e)


@njit(cache=True, nogil=True)
def _operator_entry(qi, qc, moves, level, dlut, ws, wd):
    """|A[qi, qc]| for grid cells qi != qc (0 if they are not joined by a move)."""
    w = moves.shape[1]
    r = qc // w
    c = qc - r * w
    mv = moves[r, c]
    for d in range(8):
        if (mv >> d) & 1 and (r + _DR[d]) * w + c + _DC[d] == qi:
            return wd if d >= 4 else ws
    return 0.0
