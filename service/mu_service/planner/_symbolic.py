"""Symbolic analysis of the supernodal factor: pivots, rings, children and
factor offsets of every node of the nested-dissection box tree; the
update-matrix stack; the nodes a map change affects.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .operator import NEIGHBOURS
from .ordering import LEAF, ROW_SEP


_DR = np.array([d[0] for d in NEIGHBOURS], dtype=np.int64)
_DC = np.array([d[1] for d in NEIGHBOURS], dtype=np.int64)


@njit(cache=True, nogil=True, inline="always")
def _touches(moves, r, c, r0, r1, c0, c1):
    """Whether cell (r, c) (outside the box) has a move into the box [r0, r1) x [c0, c1)."""
    mv = moves[r, c]
    if mv == 0:
        return False
    for d in range(8):
        if (mv >> d) & 1:
            rr = r + _DR[d]
            cc = c + _DC[d]
            if r0 <= rr < r1 and c0 <= cc < c1:
                return True
    return False


@njit(cache=True, nogil=True)
def _symbolic(free, moves, box, kind, line, parent):
    """Pivots, rings, children and factor offsets of every node for ``free``.

    A node's ring is the free cells outside its box with a move (``moves``, see
    :func:`.operator.move_mask`) into it: the only cells its Schur complement
    couples (a free cell next to the box whose box-side neighbours are all
    blocked would only add a zero row and column to the front).
    """
    h, w = free.shape
    nn = len(kind)
    node_ptr = np.zeros(nn + 1, dtype=np.int64)
    ring_ptr = np.zeros(nn + 1, dtype=np.int64)
    for j in range(nn):
        r0, r1, c0, c1 = box[j, 0], box[j, 1], box[j, 2], box[j, 3]
        k = 0
        if kind[j] == LEAF:
            for r in range(r0, r1):
                for c in range(c0, c1):
                    if free[r, c]:
                        k += 1
        elif kind[j] == ROW_SEP:
            s = line[j]
            for c in range(c0, c1):
                if free[s, c]:
                    k += 1
        else:
            s = line[j]
            for r in range(r0, r1):
                if free[r, s]:
                    k += 1
        b = 0
        for c in range(c0 - 1, c1 + 1):
            if 0 <= c < w:
                if r0 - 1 >= 0 and _touches(moves, r0 - 1, c, r0, r1, c0, c1):
                    b += 1
                if r1 < h and _touches(moves, r1, c, r0, r1, c0, c1):
                    b += 1
        for r in range(r0, r1):
            if c0 - 1 >= 0 and _touches(moves, r, c0 - 1, r0, r1, c0, c1):
                b += 1
            if c1 < w and _touches(moves, r, c1, r0, r1, c0, c1):
                b += 1
        node_ptr[j + 1] = node_ptr[j] + k
        ring_ptr[j + 1] = ring_ptr[j] + b
    n = node_ptr[nn]
    perm = np.empty(n, dtype=np.int64)
    ring = np.empty(ring_ptr[nn], dtype=np.int32)
    for j in range(nn):
        r0, r1, c0, c1 = box[j, 0], box[j, 1], box[j, 2], box[j, 3]
        p = node_ptr[j]
        if kind[j] == LEAF:
            for r in range(r0, r1):
                for c in range(c0, c1):
                    if free[r, c]:
                        perm[p] = r * w + c
                        p += 1
        elif kind[j] == ROW_SEP:
            s = line[j]
            for c in range(c0, c1):
                if free[s, c]:
                    perm[p] = s * w + c
                    p += 1
        else:
            s = line[j]
            for r in range(r0, r1):
                if free[r, s]:
                    perm[p] = r * w + s
                    p += 1
        q = ring_ptr[j]
        if r0 - 1 >= 0:
            for c in range(c0 - 1, c1 + 1):
                if 0 <= c < w and _touches(moves, r0 - 1, c, r0, r1, c0, c1):
                    ring[q] = (r0 - 1) * w + c
                    q += 1
        for r in range(r0, r1):
            if c0 - 1 >= 0 and _touches(moves, r, c0 - 1, r0, r1, c0, c1):
                ring[q] = r * w + c0 - 1
                q += 1
            if c1 < w and _touches(moves, r, c1, r0, r1, c0, c1):
                ring[q] = r * w + c1
                q += 1
        if r1 < h:
            for c in range(c0 - 1, c1 + 1):
                if 0 <= c < w and _touches(moves, r1, c, r0, r1, c0, c1):
                    ring[q] = r1 * w + c
                    q += 1
    # children (in postorder), subtree pivot counts, update-matrix existence
    nch = np.zeros(nn + 1, dtype=np.int64)
    for j in range(nn):
        if parent[j] >= 0:
            nch[parent[j] + 1] += 1
    child_ptr = np.cumsum(nch)
    child = np.empty(child_ptr[nn], dtype=np.int32)
    fill = child_ptr[:nn].copy()
    sub = np.zeros(nn, dtype=np.int64)
    for j in range(nn):
        sub[j] += node_ptr[j + 1] - node_ptr[j]
        pj = parent[j]
        if pj >= 0:
            child[fill[pj]] = j
            fill[pj] += 1
            sub[pj] += sub[j]
    L_off = np.zeros(nn + 1, dtype=np.int64)
    for j in range(nn):
        k = node_ptr[j + 1] - node_ptr[j]
        m = k + ring_ptr[j + 1] - ring_ptr[j]
        L_off[j + 1] = L_off[j] + m * k
    cpos = np.full(h * w, -1, dtype=np.int64)
    for i in range(n):
        cpos[perm[i]] = i
    # rings in elimination order: a front's variables are then in elimination
    # order too, and a child's ring maps monotonically into its parent's front
    for j in range(nn):
        q0 = ring_ptr[j]
        q1 = ring_ptr[j + 1]
        if q1 - q0 > 1:
            key = np.empty(q1 - q0, dtype=np.int64)
            for t in range(q1 - q0):
                key[t] = cpos[ring[q0 + t]]
            o = np.argsort(key)
            tmp = ring[q0:q1].copy()
            for t in range(q1 - q0):
                ring[q0 + t] = tmp[o[t]]
    return node_ptr, perm, ring_ptr, ring, child_ptr, child, sub, L_off, cpos



@njit(cache=True, nogil=True)
def _stack_need(order, ring_ptr, child_ptr, child, has_u, keep, compute):
    """Largest transient update-matrix stack for processing ``order``."""
    sp = 0
    top = 0
    for j in order:
        if not compute[j]:
            continue
        for ci in range(child_ptr[j], child_ptr[j + 1]):
            c = child[ci]
            if has_u[c] and not keep[c]:
                b = ring_ptr[c + 1] - ring_ptr[c]
                sp -= b * b
        if has_u[j] and not keep[j]:
            b = ring_ptr[j + 1] - ring_ptr[j]
            sp += b * b
            if sp > top:
                top = sp
    return top


@njit(cache=True, nogil=True)
def _max_ring(ring_ptr):
    m = 0
    for j in range(len(ring_ptr) - 1):
        if ring_ptr[j + 1] - ring_ptr[j] > m:
            m = ring_ptr[j + 1] - ring_ptr[j]
    return m


@njit(cache=True, nogil=True)
def _affected_nodes(box, parent, rows, cols):
    """Nodes whose box grown by one cell contains a changed cell (closed under ancestors)."""
    nn = len(parent)
    aff = np.zeros(nn, dtype=np.bool_)
    for j in range(nn):
        r0, r1, c0, c1 = box[j, 0] - 1, box[j, 1] + 1, box[j, 2] - 1, box[j, 3] + 1
        for i in range(len(rows)):
            if r0 <= rows[i] < r1 and c0 <= cols[i] < c1:
                aff[j] = True
                break
    return aff


@njit(cache=True, nogil=True)
def _compute_set(affected, keep, has_u, child_ptr, child):
    """Affected nodes plus whole subtrees of their unaffected children without a kept update."""
    nn = len(affected)
    comp = affected.copy()
    stack = np.empty(nn, dtype=np.int64)
    for j in range(nn):
        if not affected[j]:
            continue
        for ci in range(child_ptr[j], child_ptr[j + 1]):
            c = child[ci]
            if affected[c] or keep[c] or not has_u[c]:
                continue
            stack[0] = c
            sp = 1
            while sp > 0:
                sp -= 1
                x = stack[sp]
                comp[x] = True
                for cj in range(child_ptr[x], child_ptr[x + 1]):
                    y = child[cj]
                    if has_u[y] and not keep[y]:
                        stack[sp] = y
                        sp += 1
    return comp




@njit(cache=True, nogil=True)
def _tiles(node_ptr, cells, ring_ptr, ring, w, size, jump):
    """Tile partition of every front, for the extended-range fronts.

    A front's variables (pivots, then ring, in elimination order) are cut into
    tiles of at most ``size`` consecutive variables; a tile also ends at the
    pivot/ring boundary and where two consecutive variables are more than
    ``jump`` cells apart (Chebyshev), so that a tile covers one stretch of a
    grid line: the entries of a tile pair then span a bounded range (entries
    decay with the distance between their cells).  Returns ``tile_ptr`` (per
    node, into ``tb``), ``tb`` (each node's boundaries, front positions, 0 and
    ``m`` included) and ``ntk`` (pivot tiles per node).
    """
    nn = len(node_ptr) - 1
    cnt = np.zeros(nn + 1, dtype=np.int64)
    for stage in range(2):
        if stage == 1:
            tile_ptr = np.cumsum(cnt)
            tb = np.empty(tile_ptr[nn] + nn, dtype=np.int32)
            ntk = np.zeros(nn, dtype=np.int32)
        for j in range(nn):
            p0 = node_ptr[j]
            k = node_ptr[j + 1] - p0
            q0 = ring_ptr[j]
            m = k + ring_ptr[j + 1] - q0
            t = 0
            if stage == 1:
                o = tile_ptr[j] + j
                tb[o] = 0
            start = 0
            prev = -1
            for i in range(m):
                cell = cells[p0 + i] if i < k else ring[q0 + i - k]
                cut = i == k or i - start >= size
                if not cut and prev >= 0:
                    dr = abs(cell // w - prev // w)
                    dc = abs(cell % w - prev % w)
                    cut = max(dr, dc) > jump
                if cut and i > 0:
                    t += 1
                    if stage == 1:
                        tb[o + t] = i
                        if i == k:
                            ntk[j] = t
                    start = i
                prev = cell
            if m > 0:
                t += 1
                if stage == 1:
                    tb[o + t] = m
                    if k == m:
                        ntk[j] = t
            if stage == 0:
                cnt[j + 1] = t
    return tile_ptr, tb, ntk
