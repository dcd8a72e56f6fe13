"""Numeric kernels of the supernodal factor: assembly and dense partial
Cholesky of the fronts, and the per-node block lists.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.typed import List

from ._symbolic import _max_ring
from .operator import NEIGHBOURS

_DR = np.array([d[0] for d in NEIGHBOURS], dtype=np.int64)
_DC = np.array([d[1] for d in NEIGHBOURS], dtype=np.int64)


@njit(cache=True, nogil=True)
def _numeric(order, compute, moves, level, dlut, node_ptr, perm, cpos, ring_ptr, ring, child_ptr, child,
             has_u, keep, Ub, Lb, stack, scratch, where, potrf, trsm, syrk, ws, wd, feclear, fetest, fe_under, uflow):
    """Factor the fronts ``order`` (postorder) where ``compute``; returns -1 or a failed node.

    The operator's entries are read off the grid: the diagonal of a free cell is
    ``dlut[level[r, c]]`` (1 without costs), and each move set in ``moves[r, c]`` (see
    :func:`.operator.move_mask`) is an off-diagonal ``-ws`` (straight) or ``-wd``
    (diagonal).

    A front is factorized in place: its pivot columns ``[F11; F21]`` (m x k,
    column-major) in the node's factor block ``Lb[j]``, its ring block ``F22``
    (b x b) in ``Ub[j]`` when the update matrix is kept, else
    in ``scratch`` and then on the ``stack`` of transient update matrices.
    Only lower triangles are used.  Children not in ``compute`` must be kept.
    """
    h, w = moves.shape
    chars = np.array([ord('L'), ord('R'), ord('T'), ord('N')], dtype=np.uint8)
    iv = np.zeros(4, dtype=np.int32)  # m, k, b, info
    dv = np.array([1.0, -1.0])
    # the BLAS/LAPACK character arguments are read through chars.ctypes.data at each
    # call: a pointer taken once up front would let numba free ``chars`` after its last
    # use, and LAPACK then read freed memory ("DPOTRF parameter number 1 had an
    # illegal value", seen intermittently on small maps)
    rel = np.empty(1 + _max_ring(ring_ptr), dtype=np.int64)
    sp = 0
    for j in order:
        if not compute[j]:
            continue
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        for t in range(k):
            where[perm[p0 + t]] = t
        for t in range(b):
            where[ring[q0 + t]] = k + t
        Ls = Lb[j]
        Ls[:] = 0.0
        if keep[j]:
            F22 = Ub[j]
        else:
            F22 = scratch[:b * b]
        for jj in range(b):
            F22[jj * b + jj:(jj + 1) * b] = 0.0
        # the operator's rows of the pivots
        for t in range(k):
            q = perm[p0 + t]
            r = q // w
            c = q - r * w
            Ls[t + t * m] += dlut[level[r, c]]
            mv = moves[r, c]
            for d in range(8):
                if not (mv >> d) & 1:
                    continue
                q2 = (r + _DR[d]) * w + c + _DC[d]
                if cpos[q2] < p0:
                    continue  # eliminated in a descendant: assembled there
                u = where[q2]
                if u > t:
                    Ls[u + t * m] -= wd if d >= 4 else ws
        # children's update matrices (extend-add); transient ones are on the stack
        for ci in range(child_ptr[j + 1] - 1, child_ptr[j] - 1, -1):
            ch = child[ci]
            if not has_u[ch]:
                continue
            cq = ring_ptr[ch]
            bc = ring_ptr[ch + 1] - cq
            if keep[ch]:
                U = Ub[ch]
            else:
                sp -= bc * bc
                U = stack[sp:sp + bc * bc]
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
        uflow[j] = fetest(fe_under) != 0
        if has_u[j] and not keep[j]:
            D = stack[sp:sp + b * b]
            for jj in range(b):
                D[jj * b + jj:(jj + 1) * b] = F22[jj * b + jj:(jj + 1) * b]
            sp += b * b
    return -1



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


