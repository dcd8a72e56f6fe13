"""Numeric kernels of the supernodal factor: assembly and dense partial
Cholesky of the fronts, and the per-node block lists.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.typed import List

from ._assemble import _assemble_operator
from ._extended import _demote, _ext_context, _front_ext
from ._symbolic import _max_ring


@njit(cache=True, nogil=True)
def _numeric(order, compute, sym, op, Ub, Lb, stack, scratch, where, blas, fe, tl, xc, bid, xcount, tiled,
             stats, uflow, budget, abort, sp_io):
    """Factor the fronts ``order`` (postorder) where ``compute``; returns -1 or a failed node.

    ``sym = (node_ptr, cells, cpos, ring_ptr, ring, child_ptr, child, has_u, keep)``;
    ``op = (moves, level, dlut, ws, wd)``: the operator's entries are read off the
    grid: the diagonal of a free cell is ``dlut[level[r, c]]`` (1 without costs), and
    each move set in ``moves[r, c]`` (see :func:`.operator.move_mask`) is an
    off-diagonal ``-ws`` (straight) or ``-wd`` (diagonal).

    A front is factorized in place: its pivot columns ``[F11; F21]`` (m x k,
    column-major) in the node's factor block ``Lb[j]``, its ring block ``F22``
    (b x b) in ``Ub[j]`` when the update matrix is kept, else
    in ``scratch`` and then on the ``stack`` of transient update matrices.
    Only lower triangles are used.  Children not in ``compute`` must be kept.

    A front is first factorized in plain double (one ``dpotrf``/``dtrsm``/``dsyrk``)
    when none of its children is extended and it is not ``tiled``; if that raised
    the underflow flag it is assembled again and factorized in extended range by
    tiles (:func:`._extended._front_ext`, by :func:`_ext_step`, which the caller runs
    when this returns ``-3 - pos`` for the front ``order[pos]``, then the rest of the
    order); ``tl``/``xc`` (see
    :class:`._extended.ExtState`) receive its tile exponents and exceptions, the
    exceptions going to buffer ``bid`` (count ``xcount[bid]``).  A tiled front
    whose values all fit plain double becomes plain again (:func:`._extended._demote`).  ``sp_io[0]``: the
    stack's height on entry and exit (an order may run in several calls).

    Returns -2 (and sets ``abort[0]``) once this run's suspicious entries
    (``stats[1]``) exceed ``budget``, or when another thread has set ``abort[0]``.
    """
    node_ptr, perm, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    moves, level, dlut, ws, wd = op
    potrf, trsm, syrk, gemm = blas
    feclear, fetest, fe_under, sink = fe
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    xbuf, xs, xn, xu, KB, MB, EB = xc
    h, w = moves.shape
    chars = np.array([ord('L'), ord('R'), ord('T'), ord('N')], dtype=np.uint8)
    iv = np.zeros(4, dtype=np.int32)  # m, k, b, info
    dv = np.array([1.0, -1.0])
    # the BLAS/LAPACK character arguments are read through chars.ctypes.data at each
    # call: a pointer taken once up front would let numba free ``chars`` after its last
    # use, and LAPACK then read freed memory ("DPOTRF parameter number 1 had an
    # illegal value", seen intermittently on small maps)
    rel = np.empty(1 + _max_ring(ring_ptr), dtype=np.int64)
    coff = np.empty(1 + _max_children(child_ptr), dtype=np.int64)
    E0 = np.zeros((1, 1), dtype=np.int64)  # a plain front: one tile, exponent 0
    tof0 = np.zeros(1 + _max_front(node_ptr, ring_ptr), dtype=np.int64)
    sp = sp_io[0]
    for pos in range(len(order)):
        j = order[pos]
        if not compute[j]:
            continue
        if abort[0]:
            sp_io[0] = sp
            return -2
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        b = ring_ptr[j + 1] - ring_ptr[j]
        m = k + b
        Ls = Lb[j]
        sp_open = sp
        F22, child_ext, sp = _node_open(j, sym, Ub, stack, scratch, where, coff, isext, sp)
        go_ext = child_ext or tiled[j] != 0
        if not go_ext:
            Ls[:] = 0.0
            for jj in range(b):
                F22[jj * b + jj:(jj + 1) * b] = 0.0
            _assemble_operator(Ls, E0, tof0, k, m, p0, perm, cpos, where, moves, level, dlut, ws, wd)
            # children's update matrices (extend-add)
            for ci in range(child_ptr[j + 1] - 1, child_ptr[j] - 1, -1):
                ch = child[ci]
                if not has_u[ch]:
                    continue
                cq = ring_ptr[ch]
                bc = ring_ptr[ch + 1] - cq
                o = coff[ci - child_ptr[j]]
                U = Ub[ch] if o < 0 else stack[o:o + bc * bc]
                # the child's ring is in elimination order, so are its front positions
                for t in range(bc):
                    rel[t] = where[ring[cq + t]]
                for jj in range(bc):
                    cj = rel[jj]
                    if cj < k:
                        base = cj * m
                        for ii in range(jj, bc):
                            Ls[base + rel[ii]] += U[ii + jj * bc]
                    else:
                        base = (cj - k) * b - k
                        for ii in range(jj, bc):
                            F22[base + rel[ii]] += U[ii + jj * bc]
            feclear(fe_under)
            if k > 0:
                iv[0] = m
                iv[1] = k
                iv[2] = b
                iv[3] = 0
                cp = chars.ctypes.data
                potrf(cp, iv[1:].ctypes.data, Ls.ctypes.data, iv.ctypes.data, iv[3:].ctypes.data)
                if iv[3] != 0:
                    return j
                if b > 0:
                    Lr = Ls[k:]
                    trsm(cp + 1, cp, cp + 2, cp + 3, iv[2:].ctypes.data, iv[1:].ctypes.data, dv.ctypes.data,
                         Ls.ctypes.data, iv.ctypes.data, Lr.ctypes.data, iv.ctypes.data)
                    syrk(cp, cp + 3, iv[2:].ctypes.data, iv[1:].ctypes.data, dv[1:].ctypes.data, Lr.ctypes.data,
                         iv.ctypes.data, dv.ctypes.data, F22.ctypes.data, iv[2:].ctypes.data)
                chars[0] = ord('L')  # keeps ``chars`` alive past the calls above
            if fetest(fe_under) != 0:
                uflow[j] = True
                go_ext = True  # something underflowed: redo this front by tiles
            else:
                uflow[j] = False
        isext[j] = False
        xbuf[j] = bid
        xs[j] = xcount[bid]
        xn[j] = 0
        xu[j] = 0
        if go_ext:
            # the caller runs this front in extended range (:func:`_ext_step`) and then
            # the rest of the order: the extended kernels are not in this kernel's call
            # graph, so numba compiles them only for a map that needs them
            sp_io[0] = sp_open
            return -3 - pos
        EL[EL_off[j]:EL_off[j + 1]] = 0  # a plain front: exponents 0 (a recomputed node may have been extended)
        EU[EU_off[j]:EU_off[j + 1]] = 0
        sp = _node_push(j, F22, sym, stack, sp)
    sp_io[0] = sp
    return -1


@njit(cache=True, nogil=True)
def _ext_step(j, sym, op, Ub, Lb, stack, scratch, where, blas, fe, tl, xc, bid, xcount, tiled, stats, budget, abort,
              sp_io):
    """Front ``j`` in extended range by tiles, where :func:`_numeric` returned
    ``-3 - pos`` (``sp_io[0]``: the stack's height before it opened the front; opening
    it again finds the same children's update matrices).  Returns -1, ``j`` (not
    positive definite) or -2 (the suspicious-entry budget is exceeded)."""
    node_ptr, perm, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    k = node_ptr[j + 1] - node_ptr[j]
    b = ring_ptr[j + 1] - ring_ptr[j]
    m = k + b
    Ls = Lb[j]
    coff = np.empty(1 + child_ptr[j + 1] - child_ptr[j], dtype=np.int64)
    F22, _, sp = _node_open(j, sym, Ub, stack, scratch, where, coff, isext, sp_io[0])
    nt = tile_ptr[j + 1] - tile_ptr[j]
    o = tile_ptr[j] + j
    F = _ext_context(j, k, b, m, Ls, F22, tbs[o:o + nt + 1], nt, ntks[j], coff, where)
    xk, xm, xe, x1, bad = _front_ext(F, (sym, op, Ub, stack, tl, xc), blas, fe, stats)
    if bad >= 0:
        return j
    if stats[1] > budget:
        abort[0] = 1
        return -2
    _node_close_ext(j, F, xk, xm, xe, x1, tl, xc, bid, xcount, tiled[j] != 2)
    if not isext[j]:  # plain again (demoted): exponents 0
        EL[EL_off[j]:EL_off[j + 1]] = 0
        EU[EU_off[j]:EU_off[j + 1]] = 0
    sp_io[0] = _node_push(j, F22, sym, stack, sp)
    return -1


@njit(cache=True, nogil=True)
def _node_open(j, sym, Ub, stack, scratch, where, coff, isext, sp):
    """Start front j: the scatter map of its variables, its update-matrix block, and its
    children's update matrices (kept ones in Ub, transient ones popped off the stack:
    they stay readable until this front's own is pushed).  Returns (F22, whether a
    child is extended, stack height)."""
    node_ptr, perm, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    p0 = node_ptr[j]
    k = node_ptr[j + 1] - p0
    q0 = ring_ptr[j]
    b = ring_ptr[j + 1] - q0
    for t in range(k):
        where[perm[p0 + t]] = t
    for t in range(b):
        where[ring[q0 + t]] = k + t
    F22 = Ub[j] if keep[j] else scratch[:b * b]
    child_ext = False
    for ci in range(child_ptr[j + 1] - 1, child_ptr[j] - 1, -1):
        ch = child[ci]
        coff[ci - child_ptr[j]] = -1
        if not has_u[ch]:
            continue
        if isext[ch]:
            child_ext = True
        if not keep[ch]:
            bc = ring_ptr[ch + 1] - ring_ptr[ch]
            sp -= bc * bc
            coff[ci - child_ptr[j]] = sp
    return F22, child_ext, sp


@njit(cache=True, nogil=True)
def _node_push(j, F22, sym, stack, sp):
    """End front j: a transient update matrix goes onto the stack; returns its height."""
    node_ptr, perm, cpos, ring_ptr, ring, child_ptr, child, has_u, keep = sym
    b = ring_ptr[j + 1] - ring_ptr[j]
    if has_u[j] and not keep[j]:
        D = stack[sp:sp + b * b]
        for jj in range(b):
            D[jj * b + jj:(jj + 1) * b] = F22[jj * b + jj:(jj + 1) * b]
        sp += b * b
    return sp


@njit(cache=True, nogil=True)
def _node_close_ext(j, F, xk, xm, xe, x1, tl, xc, bid, xcount, demote):
    """Store a tiled front's outcome: plain again when every value fits double (and
    ``demote``: not for fronts forced extended, ``tiled == 2``), else
    its tile exponents (EL, EU) and exceptions (buffer ``bid``: factor block first,
    then update matrix, keys sorted)."""
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    xbuf, xs, xn, xu, KB, MB, EB = xc
    E = F[9]
    nt = F[7]
    ntk = F[8]
    if demote and _demote(F, x1):
        isext[j] = False
        return
    isext[j] = True
    for K in range(ntk):
        for I in range(nt):
            EL[EL_off[j] + I + nt * K] = E[I, K]
    nr = nt - ntk
    for J in range(nr):
        for I in range(nr):
            EU[EU_off[j] + I + nr * J] = E[ntk + I, ntk + J]
    c = xcount[bid]
    if c + x1 > len(KB[bid]):
        cap = max(2 * len(KB[bid]), c + x1 + 64)
        nk = np.empty(cap, dtype=np.int64)
        nm = np.empty(cap)
        ne = np.empty(cap, dtype=np.int64)
        nk[:c] = KB[bid][:c]
        nm[:c] = MB[bid][:c]
        ne[:c] = EB[bid][:c]
        KB[bid] = nk
        MB[bid] = nm
        EB[bid] = ne
    kb = KB[bid]
    mb = MB[bid]
    eb = EB[bid]
    nl = 0
    for x in range(x1):
        kb[c + x] = xk[x]
        mb[c + x] = xm[x]
        eb[c + x] = xe[x]
        if (xk[x] >> 32) < ntk * nt:
            nl += 1
    xbuf[j] = bid
    xs[j] = c
    xn[j] = x1
    xu[j] = nl
    xcount[bid] = c + x1


@njit(cache=True, nogil=True)
def _max_front(node_ptr, ring_ptr):
    m = 0
    for j in range(len(node_ptr) - 1):
        m = max(m, node_ptr[j + 1] - node_ptr[j] + ring_ptr[j + 1] - ring_ptr[j])
    return m


@njit(cache=True, nogil=True)
def _max_children(child_ptr):
    m = 0
    for j in range(len(child_ptr) - 1):
        m = max(m, child_ptr[j + 1] - child_ptr[j])
    return m


@njit(cache=True, nogil=True)
def _count_tiny(Lb, nodes, tiny, out):
    """Per node: factor entries that are non-zero but below ``tiny`` in magnitude."""
    for j in nodes:
        c = 0
        for v in Lb[j]:
            if v != 0.0 and abs(v) < tiny:
                c += 1
        out[j] = c


@njit(cache=True, nogil=True)
def _views(flat, off, nodes, out):
    """``out[j] = flat[off[j]:off[j + 1]]`` for the listed nodes."""
    for j in nodes:
        out[j] = flat[off[j]:off[j + 1]]


@njit(cache=True, nogil=True)
def _block_list(flat, off):
    """Typed list of the per-node views ``flat[off[j]:off[j + 1]]``."""
    out = List()
    for j in range(len(off) - 1):
        out.append(flat[off[j]:off[j + 1]])
    return out


@njit(cache=True, nogil=True)
def _flatten(Lb, off):
    out = np.empty(off[-1])
    for j in range(len(off) - 1):
        out[off[j]:off[j + 1]] = Lb[j]
    return out


@njit(cache=True, nogil=True)
def _copy_list(src):
    out = List()
    for a in src:
        out.append(a)
    return out


