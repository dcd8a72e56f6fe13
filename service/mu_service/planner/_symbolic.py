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


@njit(cache=True, nogil=True, inline="always")
def _node_count(free, moves, box, kind, line, j):
    """Pivots and ring cells of node ``j`` (counts)."""
    h, w = free.shape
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
    return k, b


@njit(cache=True, nogil=True, inline="always")
def _node_fill(free, moves, box, kind, line, j, perm, p, ring, q):
    """Write node ``j``'s pivots (grid order) at ``perm[p:]`` and its ring (unsorted) at ``ring[q:]``."""
    h, w = free.shape
    r0, r1, c0, c1 = box[j, 0], box[j, 1], box[j, 2], box[j, 3]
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


@njit(cache=True, nogil=True, inline="always")
def _sort_ring(ring, q0, q1, cpos):
    """Sort ``ring[q0:q1]`` by elimination position."""
    if q1 - q0 > 1:
        key = np.empty(q1 - q0, dtype=np.int64)
        for t in range(q1 - q0):
            key[t] = cpos[ring[q0 + t]]
        o = np.argsort(key)
        tmp = ring[q0:q1].copy()
        for t in range(q1 - q0):
            ring[q0 + t] = tmp[o[t]]


@njit(cache=True, nogil=True, inline="always")
def _sub_and_offsets(node_ptr, ring_ptr, parent):
    """Subtree pivot counts and factor block offsets (``m * k`` per node)."""
    nn = len(parent)
    sub = np.zeros(nn, dtype=np.int64)
    L_off = np.zeros(nn + 1, dtype=np.int64)
    for j in range(nn):
        k = node_ptr[j + 1] - node_ptr[j]
        sub[j] += k
        if parent[j] >= 0:
            sub[parent[j]] += sub[j]
        L_off[j + 1] = L_off[j] + (k + ring_ptr[j + 1] - ring_ptr[j]) * k
    return sub, L_off


@njit(cache=True, nogil=True, inline="always")
def _positions(perm, size):
    """Elimination position of every grid cell (-1: not an unknown)."""
    cpos = np.full(size, -1, dtype=np.int64)
    for i in range(len(perm)):
        cpos[perm[i]] = i
    return cpos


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
        k, b = _node_count(free, moves, box, kind, line, j)
        node_ptr[j + 1] = node_ptr[j] + k
        ring_ptr[j + 1] = ring_ptr[j] + b
    n = node_ptr[nn]
    perm = np.empty(n, dtype=np.int64)
    ring = np.empty(ring_ptr[nn], dtype=np.int32)
    for j in range(nn):
        _node_fill(free, moves, box, kind, line, j, perm, node_ptr[j], ring, ring_ptr[j])
    # children (in postorder), subtree pivot counts, update-matrix existence
    nch = np.zeros(nn + 1, dtype=np.int64)
    for j in range(nn):
        if parent[j] >= 0:
            nch[parent[j] + 1] += 1
    child_ptr = np.cumsum(nch)
    child = np.empty(child_ptr[nn], dtype=np.int32)
    fill = child_ptr[:nn].copy()
    for j in range(nn):
        pj = parent[j]
        if pj >= 0:
            child[fill[pj]] = j
            fill[pj] += 1
    sub, L_off = _sub_and_offsets(node_ptr, ring_ptr, parent)
    cpos = _positions(perm, h * w)
    # rings in elimination order: a front's variables are then in elimination
    # order too, and a child's ring maps monotonically into its parent's front
    for j in range(nn):
        _sort_ring(ring, ring_ptr[j], ring_ptr[j + 1], cpos)
    return node_ptr, perm, ring_ptr, ring, child_ptr, child, sub, L_off, cpos


@njit(cache=True, nogil=True)
def _symbolic_update(free, moves, box, kind, line, parent, affected, old_node_ptr, old_perm, old_ring_ptr,
                     old_ring, child_ptr, child):
    """:func:`_symbolic` of a new version of the map on the same tree, redoing only ``affected`` nodes.

    A changed cell (state, cost or moves) only changes the pivots and ring of the
    nodes whose box grown by one cell contains it (:func:`_affected_nodes`): a
    move between two cells depends on those cells and the two orthogonal cells of
    a diagonal, all in one 2x2 block.  Every other node keeps its pivots and its
    ring (as grid cells, in the same elimination order: positions only shift by
    whole nodes), so they are copied; ``child_ptr``/``child`` (the tree's) are
    shared.  Returns what :func:`_symbolic` returns for the new map.
    """
    h, w = free.shape
    nn = len(kind)
    node_ptr = np.zeros(nn + 1, dtype=np.int64)
    ring_ptr = np.zeros(nn + 1, dtype=np.int64)
    for j in range(nn):
        if affected[j]:
            k, b = _node_count(free, moves, box, kind, line, j)
        else:
            k = old_node_ptr[j + 1] - old_node_ptr[j]
            b = old_ring_ptr[j + 1] - old_ring_ptr[j]
        node_ptr[j + 1] = node_ptr[j] + k
        ring_ptr[j + 1] = ring_ptr[j] + b
    perm = np.empty(node_ptr[nn], dtype=np.int64)
    ring = np.empty(ring_ptr[nn], dtype=np.int32)
    for j in range(nn):
        if affected[j]:
            _node_fill(free, moves, box, kind, line, j, perm, node_ptr[j], ring, ring_ptr[j])
        else:
            perm[node_ptr[j]:node_ptr[j + 1]] = old_perm[old_node_ptr[j]:old_node_ptr[j + 1]]
            ring[ring_ptr[j]:ring_ptr[j + 1]] = old_ring[old_ring_ptr[j]:old_ring_ptr[j + 1]]
    sub, L_off = _sub_and_offsets(node_ptr, ring_ptr, parent)
    cpos = _positions(perm, h * w)
    for j in range(nn):
        if affected[j]:
            _sort_ring(ring, ring_ptr[j], ring_ptr[j + 1], cpos)
    return node_ptr, perm, ring_ptr, ring, child_ptr, child, sub, L_off, cpos


@njit(cache=True, nogil=True)
def _free_order(free_flat, cpos, n):
    """``perm`` (the free-cell index, row-major, of each elimination position) and its
    inverse ``iperm``; every free cell is an unknown (``cpos`` >= 0)."""
    perm = np.empty(n, dtype=np.int64)
    iperm = np.empty(n, dtype=np.int64)
    rank = 0
    for cell in range(len(free_flat)):
        if free_flat[cell]:
            p = cpos[cell]
            perm[p] = rank
            iperm[rank] = p
            rank += 1
    return perm, iperm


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




@njit(cache=True, nogil=True, inline="always")
def _node_cuts(node_ptr, cells, ring_ptr, ring, w, size, jump, j, tb, o, write):
    """Tiles of node ``j`` (see :func:`_tiles`); with ``write``, its boundaries go to
    ``tb[o:]``.  Returns (tiles, pivot tiles)."""
    p0 = node_ptr[j]
    k = node_ptr[j + 1] - p0
    q0 = ring_ptr[j]
    m = k + ring_ptr[j + 1] - q0
    t = 0
    ntk = 0
    if write:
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
            if write:
                tb[o + t] = i
            if i == k:
                ntk = t
            start = i
        prev = cell
    if m > 0:
        t += 1
        if write:
            tb[o + t] = m
        if k == m:
            ntk = t
    return t, ntk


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
    return _tiles_update(node_ptr, cells, ring_ptr, ring, w, size, jump, np.ones(nn, dtype=np.bool_),
                         np.zeros(nn + 1, dtype=np.int64), np.zeros(1, dtype=np.int32), np.zeros(nn, dtype=np.int32))


@njit(cache=True, nogil=True)
def _tiles_update(node_ptr, cells, ring_ptr, ring, w, size, jump, affected, old_tile_ptr, old_tb, old_ntk):
    """:func:`_tiles` of a new version of the map: only ``affected`` nodes are cut again,
    the others (same pivots and ring, see :func:`_symbolic_update`) copy their tiles."""
    nn = len(node_ptr) - 1
    dummy = np.empty(0, dtype=np.int32)
    cnt = np.zeros(nn + 1, dtype=np.int64)
    for j in range(nn):
        if affected[j]:
            cnt[j + 1], _ = _node_cuts(node_ptr, cells, ring_ptr, ring, w, size, jump, j, dummy, 0, False)
        else:
            cnt[j + 1] = old_tile_ptr[j + 1] - old_tile_ptr[j]
    tile_ptr = np.cumsum(cnt)
    tb = np.empty(tile_ptr[nn] + nn, dtype=np.int32)
    ntk = np.zeros(nn, dtype=np.int32)
    for j in range(nn):
        o = tile_ptr[j] + j
        if affected[j]:
            _, ntk[j] = _node_cuts(node_ptr, cells, ring_ptr, ring, w, size, jump, j, tb, o, True)
        else:
            oo = old_tile_ptr[j] + j
            tb[o:o + cnt[j + 1] + 1] = old_tb[oo:oo + cnt[j + 1] + 1]
            ntk[j] = old_ntk[j]
    return tile_ptr, tb, ntk
