"""Geometric nested-dissection ordering for 8-connected grids.

One full row (or column) of cells separates an 8-connected grid into two
halves, so the ordering recursively splits the bounding box along its longer
side, eliminating both halves first and the separator last.  Among the lines
near the middle (within 1/8 of the side) it picks the one with the fewest free
cells, which makes separators follow walls on mazes and buildings.  Boxes with
at most ``leaf`` free cells are ordered row-major.
"""

from __future__ import annotations

import numpy as np


def nested_dissection(free: np.ndarray, leaf: int = 48) -> np.ndarray:
    """Elimination order of the free cells: an array of free-cell indices.

    Free cells are indexed row-major (as :func:`operator.free_index`).  The
    result ``perm`` lists, in elimination order, the index of each free cell.
    """
    free = np.asarray(free, dtype=bool)
    h, w = free.shape
    idx = np.full(free.shape, -1, dtype=np.int64)
    idx[free] = np.arange(int(free.sum()))
    out: list[np.ndarray] = []

    # explicit stack: (r0, r1, c0, c1, stage); stage 0 = split, 1 = emit separator
    stack: list[tuple[int, int, int, int, np.ndarray | None]] = [(0, h, 0, w, None)]
    while stack:
        r0, r1, c0, c1, sep = stack.pop()
        if sep is not None:
            out.append(sep)
            continue
        box = free[r0:r1, c0:c1]
        nfree = int(box.sum())
        if nfree == 0:
            continue
        if nfree <= leaf or (r1 - r0 <= 2 and c1 - c0 <= 2):
            sub = idx[r0:r1, c0:c1]
            out.append(sub[box])
            continue
        if (r1 - r0) >= (c1 - c0):
            counts = box.sum(axis=1)
            n = r1 - r0
        else:
            counts = box.sum(axis=0)
            n = c1 - c0
        mid = n // 2
        span = max(1, n // 8)
        lo, hi = max(1, mid - span), min(n - 1, mid + span + 1)
        cand = np.arange(lo, hi) if hi > lo else np.array([mid])
        best = cand[np.lexsort((np.abs(cand - mid), counts[cand]))[0]]
        if (r1 - r0) >= (c1 - c0):
            s = r0 + int(best)
            sepcells = idx[s, c0:c1][free[s, c0:c1]]
            # popped in reverse: first half, second half, then separator
            stack.append((0, 0, 0, 0, sepcells))
            stack.append((s + 1, r1, c0, c1, None))
            stack.append((r0, s, c0, c1, None))
        else:
            s = c0 + int(best)
            sepcells = idx[r0:r1, s][free[r0:r1, s]]
            stack.append((0, 0, 0, 0, sepcells))
            stack.append((r0, r1, s + 1, c1, None))
            stack.append((r0, r1, c0, s, None))
    perm = np.concatenate(out) if out else np.zeros(0, dtype=np.int64)
    return perm.astype(np.int64)


__all__ = ["nested_dissection"]
