"""Shared helpers of the service tests."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
#: The cave map with its metadata (resolution 0.05); the service resolves
#: ``maps/cave.png`` to it as well.
CAVE = ROOT / "maps" / "cave.yaml"


def free_cells(grid) -> np.ndarray:
    return np.argwhere(~np.asarray(grid.occupied))


def reachable_pairs(grid, planner, n, *, seed=0, min_steps=1):
    """``n`` (start, goal) pairs of free cells joined by a path of >= min_steps moves."""
    rng = random.Random(seed)
    cells = [tuple(int(v) for v in c) for c in free_cells(grid)]
    out = []
    while len(out) < n:
        a, b = rng.sample(cells, 2)
        f = planner.field(b)
        if not np.isfinite(f.log_mu[a]):
            continue
        if planner.plan(a, b, field=f).n_steps >= min_steps and (a, b) not in out:
            out.append((a, b))
    return out
