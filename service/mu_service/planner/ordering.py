"""Geometric nested-dissection ordering for 8-connected grids.

One full row (or column) of cells separates an 8-connected grid into two
halves, so the ordering recursively splits the bounding box along its longer
side, eliminating both halves first and the separator last.  Among the lines
near the middle (within 1/8 of the side) it picks the one with the fewest free
cells, which makes separators follow walls on mazes and buildings.  Boxes with
at most ``leaf`` free cells are ordered row-major.

:func:`nd_tree` returns the ordering together with its tree of boxes (the
supernodal factorization's assembly tree, see :mod:`.supernodal`);
:func:`nested_dissection` returns the ordering alone.  Both are compiled
(numba): a 1024 x 1024 map is ordered in a few tens of milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

#: node kinds
LEAF, ROW_SEP, COL_SEP = 0, 1, 2


@njit(cache=True, nogil=True)
def _nd_tree(free, leaf, keep_empty):
    h, w = free.shape
    nmax = 2 * h * w + 2
    # per node (preorder ids): box, kind, line, parent
    box = np.empty((nmax, 4), dtype=np.int32)
    kind = np.empty(nmax, dtype=np.int8)
    line = np.empty(nmax, dtype=np.int32)
    parent = np.empty(nmax, dtype=np.int32)
    post = np.empty(nmax, dtype=np.int32)  # postorder sequence of preorder ids
    perm = np.empty(h * w, dtype=np.int64)  # grid linear indices
    # per node postorder position -> pivot range start
    npiv = 0
    nnodes = 0
    npost = 0
    # stack entries: r0, r1, c0, c1, stage (0 split, 1 emit separator), node id / parent id
    st = np.empty((4 * (h + w) + 64 + 2 * 64 * 64, 6), dtype=np.int64)
    sp = 0
    st[0, 0] = 0
    st[0, 1] = h
    st[0, 2] = 0
    st[0, 3] = w
    st[0, 4] = 0
    st[0, 5] = -1
    sp = 1
    colcnt = np.zeros(max(h, w) + 1, dtype=np.int64)
    while sp > 0:
        sp -= 1
        r0 = st[sp, 0]
        r1 = st[sp, 1]
        c0 = st[sp, 2]
        c1 = st[sp, 3]
        stage = st[sp, 4]
        ident = st[sp, 5]
        if stage == 1:
            # emit the separator's free cells
            if kind[ident] == ROW_SEP:
                s = line[ident]
                for c in range(c0, c1):
                    if free[s, c]:
                        perm[npiv] = s * w + c
                        npiv += 1
            else:
                s = line[ident]
                for r in range(r0, r1):
                    if free[r, s]:
                        perm[npiv] = r * w + s
                        npiv += 1
            post[npost] = ident
            npost += 1
            continue
        nfree = 0
        for r in range(r0, r1):
            for c in range(c0, c1):
                if free[r, c]:
                    nfree += 1
        if nfree == 0 and not keep_empty:
            continue
        me = nnodes
        nnodes += 1
        box[me, 0] = r0
        box[me, 1] = r1
        box[me, 2] = c0
        box[me, 3] = c1
        parent[me] = ident
        if nfree <= leaf or (r1 - r0 <= 2 and c1 - c0 <= 2):
            kind[me] = LEAF
            line[me] = -1
            for r in range(r0, r1):
                for c in range(c0, c1):
                    if free[r, c]:
                        perm[npiv] = r * w + c
                        npiv += 1
            post[npost] = me
            npost += 1
            continue
        rows = (r1 - r0) >= (c1 - c0)
        if rows:
            n = r1 - r0
            for i in range(n):
                cnt = 0
                for c in range(c0, c1):
                    if free[r0 + i, c]:
                        cnt += 1
                colcnt[i] = cnt
        else:
            n = c1 - c0
            for i in range(n):
                cnt = 0
                for r in range(r0, r1):
                    if free[r, c0 + i]:
                        cnt += 1
                colcnt[i] = cnt
        mid = n // 2
        span = max(1, n // 8)
        lo = max(1, mid - span)
        hi = min(n - 1, mid + span + 1)
        if hi > lo:
            best = lo
            for i in range(lo + 1, hi):
                if colcnt[i] < colcnt[best] or (colcnt[i] == colcnt[best]
                                                and abs(i - mid) < abs(best - mid)):
                    best = i
        else:
            best = mid
        # popped in reverse: first half, second half, then separator
        st[sp, 0] = r0
        st[sp, 1] = r1
        st[sp, 2] = c0
        st[sp, 3] = c1
        st[sp, 4] = 1
        st[sp, 5] = me
        sp += 1
        if rows:
            s = r0 + best
            kind[me] = ROW_SEP
            line[me] = s
            st[sp] = (s + 1, r1, c0, c1, 0, me)
            sp += 1
            st[sp] = (r0, s, c0, c1, 0, me)
            sp += 1
        else:
            s = c0 + best
            kind[me] = COL_SEP
            line[me] = s
            st[sp] = (r0, r1, s + 1, c1, 0, me)
            sp += 1
            st[sp] = (r0, r1, c0, s, 0, me)
            sp += 1
    # renumber nodes in postorder
    newid = np.empty(nnodes, dtype=np.int32)
    for i in range(npost):
        newid[post[i]] = i
    obox = np.empty((npost, 4), dtype=np.int32)
    okind = np.empty(npost, dtype=np.int8)
    oline = np.empty(npost, dtype=np.int32)
    opar = np.empty(npost, dtype=np.int32)
    for i in range(npost):
        p = post[i]
        obox[i] = box[p]
        okind[i] = kind[p]
        oline[i] = line[p]
        opar[i] = newid[parent[p]] if parent[p] >= 0 else -1
    return perm[:npiv].copy(), obox, okind, oline, opar


@dataclass(frozen=True)
class NDTree:
    """The nested-dissection tree of boxes, nodes in postorder (children first).

    ``box[j] = (r0, r1, c0, c1)``; ``kind[j]`` is LEAF (the box's free cells,
    row-major), ROW_SEP or COL_SEP (the free cells of grid row / column
    ``line[j]`` inside the box); ``parent[j]`` is -1 at the root(s).  With
    ``keep_empty`` every cell of the grid lies in exactly one node's pivot set
    whatever the occupancy, so the tree can serve later versions of the map.
    ``perm`` lists the free cells (grid linear indices) in elimination order.
    """

    shape: tuple[int, int]
    leaf: int
    box: np.ndarray
    kind: np.ndarray
    line: np.ndarray
    parent: np.ndarray
    perm: np.ndarray


def nd_tree(free: np.ndarray, leaf: int = 48, keep_empty: bool = False) -> NDTree:
    free = np.ascontiguousarray(free, dtype=np.bool_)
    perm, box, kind, line, parent = _nd_tree(free, int(leaf), bool(keep_empty))
    return NDTree(free.shape, int(leaf), box, kind, line, parent, perm)


def nested_dissection(free: np.ndarray, leaf: int = 48) -> np.ndarray:
    """Elimination order of the free cells: an array of free-cell indices.

    Free cells are indexed row-major (as :func:`operator.free_index`).  The
    result ``perm`` lists, in elimination order, the index of each free cell.
    """
    free = np.ascontiguousarray(free, dtype=np.bool_)
    t = nd_tree(free, leaf)
    idx = np.cumsum(free.ravel(), dtype=np.int64) - 1
    return idx[t.perm]


def _nested_dissection_reference(free: np.ndarray, leaf: int = 48) -> np.ndarray:
    """The original pure-Python ordering (kept for tests)."""
    free = np.asarray(free, dtype=bool)
    h, w = free.shape
    idx = np.full(free.shape, -1, dtype=np.int64)
    idx[free] = np.arange(int(free.sum()))
    out: list[np.ndarray] = []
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
            out.append(idx[r0:r1, c0:c1][box])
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
            stack.append((0, 0, 0, 0, idx[s, c0:c1][free[s, c0:c1]]))
            stack.append((s + 1, r1, c0, c1, None))
            stack.append((r0, s, c0, c1, None))
        else:
            s = c0 + int(best)
            stack.append((0, 0, 0, 0, idx[r0:r1, s][free[r0:r1, s]]))
            stack.append((r0, r1, s + 1, c1, None))
            stack.append((r0, r1, c0, s, None))
    perm = np.concatenate(out) if out else np.zeros(0, dtype=np.int64)
    return perm.astype(np.int64)


__all__ = ["nested_dissection", "nd_tree", "NDTree", "LEAF", "ROW_SEP", "COL_SEP"]
