"""Grid-specific multifrontal Cholesky of the μ-planner operator, with BLAS-3 fronts.

The nested-dissection tree of :func:`.ordering.nd_tree` is the assembly tree:
node ``j`` is a box of the grid; its *pivots* are the free cells of its
separator line (or, at a leaf, of the whole box) and its *ring* is the free
cells just outside the box, all of which belong to ancestors' separators.  The
front of ``j`` is the dense (pivots + ring)² matrix assembled from the operator's
rows of the pivots and the children's update matrices; a dense partial
Cholesky (LAPACK ``dpotrf``, BLAS ``dtrsm`` and ``dsyrk``) turns it into the
factor's columns ``[L11; L21]`` for the pivots and the update matrix
``F22 - L21 L21^T`` on the ring, which goes to the parent.  The operator is
never built: its entries (1 on the diagonal, -1/8 between free 8-neighbours)
are read straight off the grid.

``A = L L^T`` is an M-matrix factorization: every off-diagonal of ``A``, of
``L`` and of every update matrix is <= 0, so the off-diagonal recurrences
(triangular solves, Schur updates) only *add* terms of one sign, whatever
blocking order BLAS uses.  The off-diagonals therefore keep full componentwise
relative accuracy unless they leave double range; entries below
:data:`~.factor.TINY` are counted (:attr:`tiny`), and the planner then checks
every field's residual certificate (and falls back to the log-domain factor
when one fails, as before).

Solves are exact at any magnitude: vectors are kept as mantissa and binary
exponent per unknown, indexed by elimination position (a front's pivots are
contiguous; its ring is read through ``rpos``).  Both substitutions run front
by front in plain double, scaled by the front's largest input exponent, with
the dense column loops vectorized (every term has one sign, so any summation
order keeps full relative accuracy).  A front is accepted when every output is
at least 2^-900 of that scale (anything lost to underflow is then below 2^-140
relative) or an exact zero, i.e. every one of its terms has a zero factor (the
cells cut off from the goal); a front that fails the test is redone term by
term with per-entry exponents.  The forward substitution only visits the
goal's node and its ancestors.

Partial refactorization (:meth:`SupernodalFactor.updated`): the tree geometry
(boxes, separator lines) is kept across map versions and every cell of the grid
belongs to exactly one node, so a changed cell only affects the nodes whose box
grown by one cell contains it, and their ancestors.  Only those fronts are
recomputed; the others' factor columns are copied.  Recomputing a front needs
its unaffected children's update matrices: they are kept for large subtrees
(see ``keep_cells``) and recomputed from scratch for small ones.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import math
import os
import platform
import threading
import time
from typing import Callable, Sequence

import numpy as np
from numba import njit
from numba.typed import List
from numba.extending import get_cython_function_address

from . import _kernels as K
from .operator import NEIGHBOURS
from .ordering import COL_SEP, LEAF, ROW_SEP, NDTree, nd_tree

TINY = 1e-280
_DR = np.array([d[0] for d in NEIGHBOURS], dtype=np.int64)
_DC = np.array([d[1] for d in NEIGHBOURS], dtype=np.int64)
_LN2 = math.log(2.0)
#: a front solved in scaled double is accepted when every output is at least
#: this fraction of the front's scale (see the module docstring)
_SAFE = 2.0 ** -900

Progress = Callable[[float], None]

# ----------------------------------------------------------------- BLAS/LAPACK
_vp = ctypes.c_void_p


def _fn(module: str, name: str, nargs: int):  # type: ignore[no-untyped-def]
    return ctypes.CFUNCTYPE(None, *([_vp] * nargs))(get_cython_function_address(module, name))


_DPOTRF = _fn("scipy.linalg.cython_lapack", "dpotrf", 5)
_DTRSM = _fn("scipy.linalg.cython_blas", "dtrsm", 11)
_DSYRK = _fn("scipy.linalg.cython_blas", "dsyrk", 10)


def _openblas_local_threads() -> Callable[[int], int] | None:
    """``openblas_set_num_threads_local`` of the OpenBLAS behind scipy's BLAS."""
    try:
        import scipy

        libs = glob.glob(os.path.join(os.path.dirname(scipy.__file__) + ".libs", "libscipy_openblas*.so*"))
        libs += glob.glob(os.path.join(os.path.dirname(scipy.__file__), "..", "scipy_openblas32", "lib", "*.so*"))
        for path in libs:
            lib = ctypes.CDLL(path)
            fn = getattr(lib, "openblas_set_num_threads_local", None)
            if fn is not None:
                fn.argtypes = [ctypes.c_int]
                fn.restype = ctypes.c_int
                return fn  # type: ignore[no-any-return]
    except OSError:  # pragma: no cover - BLAS not found: run with its defaults
        pass
    return None  # pragma: no cover


_SET_LOCAL_THREADS = _openblas_local_threads()


def _blas_threads(n: int) -> int:
    """Set this thread's BLAS thread count; returns the previous one (0: unknown).

    Fronts are small and many; OpenBLAS's own threads only add contention, so
    the factorization runs them single-threaded and parallelizes over subtrees.
    """
    if _SET_LOCAL_THREADS is not None:
        return int(_SET_LOCAL_THREADS(n))
    return 0  # pragma: no cover


class _FlushSubnormals:
    """Flush-to-zero and denormals-are-zero (x86-64 MXCSR) in this thread, restored on exit.

    Factor entries below the double range's normal numbers (2.2e-308) are
    already far below :data:`TINY` and carry no relative accuracy; computing
    them as subnormals makes BLAS 10-100x slower (2048² maps have a million
    of them).  Flushed to zero instead, they leave the factor's fields to the
    residual certificate exactly as before.  No-op off x86-64 glibc.
    """

    _libm = None
    _ok = platform.machine() in ("x86_64", "AMD64") and platform.system() == "Linux"
    if _ok:
        try:
            _libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
        except OSError:  # pragma: no cover
            _ok = False

    def __enter__(self) -> "_FlushSubnormals":
        self.saved = None
        if self._ok and self._libm is not None:
            env = (ctypes.c_uint8 * 64)()
            if self._libm.fegetenv(env) == 0:
                self.saved = env
                new = (ctypes.c_uint8 * 64)(*env)
                mx = int.from_bytes(bytes(new[28:32]), "little") | 0x8040  # FTZ | DAZ
                new[28:32] = list(mx.to_bytes(4, "little"))
                self._libm.fesetenv(new)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.saved is not None:
            self._libm.fesetenv(self.saved)  # type: ignore[union-attr]


# ------------------------------------------------------------------- symbolic
@njit(cache=True, nogil=True)
def _symbolic(free, box, kind, line, parent):
    """Pivots, rings, children and factor offsets of every node for ``free``."""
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
                if r0 - 1 >= 0 and free[r0 - 1, c]:
                    b += 1
                if r1 < h and free[r1, c]:
                    b += 1
        for r in range(r0, r1):
            if c0 - 1 >= 0 and free[r, c0 - 1]:
                b += 1
            if c1 < w and free[r, c1]:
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
                if 0 <= c < w and free[r0 - 1, c]:
                    ring[q] = (r0 - 1) * w + c
                    q += 1
        for r in range(r0, r1):
            if c0 - 1 >= 0 and free[r, c0 - 1]:
                ring[q] = r * w + c0 - 1
                q += 1
            if c1 < w and free[r, c1]:
                ring[q] = r * w + c1
                q += 1
        if r1 < h:
            for c in range(c0 - 1, c1 + 1):
                if 0 <= c < w and free[r1, c]:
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


# -------------------------------------------------------------------- numeric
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
def _numeric(order, compute, moves, level, dlut, node_ptr, perm, cpos, ring_ptr, ring, child_ptr, child,
             has_u, keep, Ub, Lb, stack, scratch, where, potrf, trsm, syrk, ws, wd):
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
        if has_u[j] and not keep[j]:
            D = stack[sp:sp + b * b]
            for jj in range(b):
                D[jj * b + jj:(jj + 1) * b] = F22[jj * b + jj:(jj + 1) * b]
            sp += b * b
    return -1


@njit(cache=True, nogil=True)
def _max_ring(ring_ptr):
    m = 0
    for j in range(len(ring_ptr) - 1):
        if ring_ptr[j + 1] - ring_ptr[j] > m:
            m = ring_ptr[j + 1] - ring_ptr[j]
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


# --------------------------------------------------------------------- solves
#: zero's exponent in the (mantissa, exponent) vectors of the solves
_ZE = K.ZERO_YE
#: 2**-i for i = 0..1100 (0.0 past the subnormal range)
_P2N = np.array([math.ldexp(1.0, -i) for i in range(1101)])
_HI = 2.0 ** 64
_LO = 2.0 ** -64


@njit(cache=True, nogil=True)
def _put(Xm, Xe, q, v, E):
    """Store ``v * 2**E`` (v >= 0) at q, the mantissa kept within [2^-64, 2^64]."""
    if v == 0.0:
        Xm[q] = 0.0
        Xe[q] = _ZE
    elif v > _HI or v < _LO:
        mm, e2 = math.frexp(v)
        Xm[q] = mm
        Xe[q] = E + e2
    else:
        Xm[q] = v
        Xe[q] = E


@njit(cache=True, nogil=True, inline="always")
def _add_aligned(m, E, t, e):
    """``m * 2**E + t * 2**e`` (m, t >= 0) as (mantissa, exponent), at the larger
    exponent; a zero ``m`` carries exponent ``_ZE``."""
    if e > E:
        d = e - E
        return (m * _P2N[d] if d <= 1100 else 0.0) + t, e
    d = E - e
    return (m + t * _P2N[d] if d <= 1100 else m), E


@njit(cache=True, nogil=True)
def _acc(Xm, Xe, q, t, e):
    """``x[q] += t * 2**e`` (t > 0) with exponent alignment."""
    m, E = _add_aligned(Xm[q], Xe[q], t, e)
    _put(Xm, Xe, q, m, E)


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _dot(a, o, y, n):
    """``sum_r a[o + r] * y[r]`` for r < n, reassociated so that it vectorizes.

    Any order is exact to a few ulps: every term has the same sign (L's
    off-diagonals are <= 0 and y >= 0), so nothing cancels.
    """
    s = 0.0
    for r in range(n):
        s += a[o + r] * y[r]
    return s


@njit(cache=True, nogil=True, fastmath={"contract"})
def _axpy(a, o, v, y, n):
    """``y[r] -= a[o + r] * v`` for r < n."""
    for r in range(n):
        y[r] -= a[o + r] * v


@njit(cache=True, nogil=True)
def _forward_node_exact(j, c0, node_ptr, ring_ptr, rpos, Lb, Xm, Xe):
    """Node j of ``L w = e_g`` term by term, every entry with its own exponent."""
    p0 = node_ptr[j]
    k = node_ptr[j + 1] - p0
    q0 = ring_ptr[j]
    m = k + ring_ptr[j + 1] - q0
    Lx = Lb[j]
    for c in range(c0, k):
        q = p0 + c
        if Xm[q] == 0.0:
            continue
        base = c * m
        _put(Xm, Xe, q, Xm[q] / Lx[base + c], Xe[q])
        mq = Xm[q]
        eq = Xe[q]
        for r in range(c + 1, m):
            lv = Lx[base + r]
            if lv != 0.0:
                _acc(Xm, Xe, p0 + r if r < k else rpos[q0 + r - k], -lv * mq, eq)


@njit(cache=True, nogil=True)
def _forward_pos(gp, j0, node_ptr, ring_ptr, rpos, parent, Lb, Xm, Xe, path, yP, yR):
    """``L w = e_gp`` along gp's node and its ancestors (w zero on entry).

    Vectors are position-indexed mantissa ``Xm`` and binary exponent ``Xe``.
    Each front runs in double scaled by its largest input exponent and is
    accepted when every output is at least ``_SAFE`` of that scale, or is an
    exact zero (all its terms have a zero factor); otherwise it is redone term
    by term.  Writes the path's nodes to ``path``; returns (count, fronts redone).
    """
    Xm[gp] = 1.0
    Xe[gp] = 0
    j = j0
    npath = 0
    redone = 0
    c0 = gp - node_ptr[j0]
    while j != -1:
        path[npath] = j
        npath += 1
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        Lx = Lb[j]
        E = _ZE
        for t in range(c0, k):
            if Xm[p0 + t] != 0.0 and Xe[p0 + t] > E:
                E = Xe[p0 + t]
        if E != _ZE:
            for t in range(c0, k):
                d = E - Xe[p0 + t]
                yP[t] = Xm[p0 + t] * _P2N[d] if d <= 1100 else 0.0
            for t in range(b):
                yR[t] = 0.0
            ok = True
            for c in range(c0, k):
                base = c * m
                v = yP[c] / Lx[base + c]
                yP[c] = v
                if not v >= _SAFE:
                    if v != 0.0 or Xm[p0 + c] != 0.0:
                        ok = False
                        break
                    for r in range(c0, c):  # an exact zero only if every term has a zero factor
                        if Lx[r * m + c] != 0.0 and yP[r] != 0.0:
                            ok = False
                    if not ok:
                        break
                    continue
                _axpy(Lx, base + c + 1, v, yP[c + 1:], k - c - 1)
                _axpy(Lx, base + k, v, yR, b)
            if ok:
                for r in range(b):
                    v = yR[r]
                    if not v >= _SAFE:
                        if v != 0.0:
                            ok = False
                            break
                        for c in range(c0, k):
                            if Lx[c * m + k + r] != 0.0 and yP[c] != 0.0:
                                ok = False
                        if not ok:
                            break
            if ok:
                for t in range(c0, k):
                    _put(Xm, Xe, p0 + t, yP[t], E)
                for r in range(b):
                    if yR[r] > 0.0:
                        _acc(Xm, Xe, rpos[q0 + r], yR[r], E)
            else:
                redone += 1
                _forward_node_exact(j, c0, node_ptr, ring_ptr, rpos, Lb, Xm, Xe)
        c0 = 0
        j = parent[j]
    return npath, redone


@njit(cache=True, nogil=True)
def _backward_pos(node_ptr, ring_ptr, rpos, Lb, Xm, Xe, yP, yR, mR, eR, mP, eP):
    """In-place ``L^T x = z`` (x, z >= 0, position-indexed mantissa/exponent).

    Each front runs in double scaled by its largest input exponent; it is
    accepted when every output is at least ``_SAFE`` of that scale (anything
    lost to underflow is then below 2^-140 relative) or an exact zero (every
    term has a zero factor), and redone term by term with per-entry exponents
    otherwise.  Returns the number of fronts redone.
    """
    nn = len(node_ptr) - 1
    redone = 0
    for j in range(nn - 1, -1, -1):
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        if k == 0:
            continue
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        Lx = Lb[j]
        E = _ZE
        for t in range(b):
            q = rpos[q0 + t]
            mm = Xm[q]
            mR[t] = mm
            eR[t] = Xe[q]
            if mm != 0.0 and eR[t] > E:
                E = eR[t]
        for t in range(k):
            mm = Xm[p0 + t]
            mP[t] = mm
            eP[t] = Xe[p0 + t]
            if mm != 0.0 and eP[t] > E:
                E = eP[t]
        if E == _ZE:
            continue  # all inputs zero: the outputs are exactly zero
        for t in range(b):
            d = E - eR[t]
            yR[t] = mR[t] * _P2N[d] if d <= 1100 else 0.0
        for t in range(k):
            d = E - eP[t]
            yP[t] = mP[t] * _P2N[d] if d <= 1100 else 0.0
        ok = True
        for c in range(k - 1, -1, -1):
            base = c * m
            # two vectorized dot products (pivot rows, then ring rows)
            s = _dot(Lx, base + c + 1, yP[c + 1:], k - c - 1) + _dot(Lx, base + k, yR, b)
            v = (yP[c] - s) / Lx[base + c]
            yP[c] = v
            if not v >= _SAFE:
                if v != 0.0 or mP[c] != 0.0:
                    ok = False
                    break
                for r in range(c + 1, m):  # an exact zero only if every term has a zero factor
                    if Lx[base + r] != 0.0 and (yP[r] if r < k else mR[r - k]) != 0.0:
                        ok = False
                        break
                if not ok:
                    break
        if ok:
            for t in range(k):
                _put(Xm, Xe, p0 + t, yP[t], E)
            continue
        # exact redo with per-entry exponents (mP/eP hold z)
        redone += 1
        for c in range(k - 1, -1, -1):
            base = c * m
            s = mP[c]
            Ec = eP[c] if s != 0.0 else _ZE
            for r in range(c + 1, m):
                lv = Lx[base + r]
                if r < k:
                    mr = mP[r]
                    er = eP[r]
                else:
                    mr = mR[r - k]
                    er = eR[r - k]
                if lv == 0.0 or mr == 0.0:
                    continue
                s, Ec = _add_aligned(s, Ec, -lv * mr, er)
                if s > 1e200:
                    s, e2 = math.frexp(s)
                    Ec += e2
            if s == 0.0:
                mP[c] = 0.0
                eP[c] = _ZE
            else:
                mm, e2 = math.frexp(s / Lx[base + c])
                mP[c] = mm
                eP[c] = Ec + e2
        for t in range(k):
            Xm[p0 + t] = mP[t]
            Xe[p0 + t] = eP[t]
    return redone


@njit(cache=True, nogil=True)
def _path_cells(path, npath, node_ptr, Xm, Xe, cells, logv):
    """Positions and log w of the pivots of the path nodes; returns the count."""
    n = 0
    for i in range(npath):
        j = path[i]
        for p in range(node_ptr[j], node_ptr[j + 1]):
            cells[n] = p
            m = Xm[p]
            logv[n] = math.log(m) + Xe[p] * _LN2 if m > 0.0 else -np.inf
            n += 1
    return n


@njit(cache=True, nogil=True)
def _log_to_pos(logv, Xm, Xe):
    """log values -> mantissa in [0.5, 1) and binary exponent."""
    for i in range(len(logv)):
        v = logv[i]
        if v == -np.inf:
            Xm[i] = 0.0
            Xe[i] = _ZE
        else:
            e = math.floor(v / _LN2) + 1.0
            mm, e2 = math.frexp(math.exp(v - e * _LN2))
            Xm[i] = mm
            Xe[i] = int(e) + e2


@njit(cache=True, nogil=True)
def _output_pos(Xm, Xe, mg, eg, pos, logmu_flat, posu, u_flat):
    lmg = math.log(mg)
    for k in range(len(Xm)):
        m = Xm[k]
        if m == 0.0:
            logmu_flat[pos[k]] = -np.inf
            u_flat[posu[k]] = 0.0
            continue
        e = Xe[k] - eg
        logmu_flat[pos[k]] = math.log(m) - lmg + e * _LN2
        if e >= 0:
            u_flat[posu[k]] = math.ldexp(m / mg, e)
        elif e > -1100:
            u_flat[posu[k]] = (m / mg) * _P2N[-e]
        else:
            u_flat[posu[k]] = 0.0


@njit(cache=True, nogil=True)
def _solve_plain(node_ptr, ring_ptr, rpos, Lb, x, yR):
    """Plain double ``L L^T x = b`` in place (position-indexed), for comparison:
    the same front loops as the exact solves, without exponents or checks."""
    nn = len(node_ptr) - 1
    for j in range(nn):
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        Lx = Lb[j]
        yP = x[p0:p0 + k]
        for t in range(b):
            yR[t] = 0.0
        for c in range(k):
            base = c * m
            v = yP[c] / Lx[base + c]
            yP[c] = v
            _axpy(Lx, base + c + 1, v, yP[c + 1:], k - c - 1)
            _axpy(Lx, base + k, v, yR, b)
        for t in range(b):
            x[rpos[q0 + t]] += yR[t]
    for j in range(nn - 1, -1, -1):
        p0 = node_ptr[j]
        k = node_ptr[j + 1] - p0
        q0 = ring_ptr[j]
        b = ring_ptr[j + 1] - q0
        m = k + b
        Lx = Lb[j]
        yP = x[p0:p0 + k]
        for t in range(b):
            yR[t] = x[rpos[q0 + t]]
        for c in range(k - 1, -1, -1):
            base = c * m
            s = _dot(Lx, base + c + 1, yP[c + 1:], k - c - 1) + _dot(Lx, base + k, yR, b)
            yP[c] = (yP[c] - s) / Lx[base + c]


# ---------------------------------------------------------------------- class
class TreeOutgrown(ValueError):
    """A map update made a leaf of the kept tree too large; build a new tree."""


class SupernodalFactor:
    """``A = L L^T`` of the μ-planner operator of a grid, by dense fronts.

    Drop-in for :class:`~.factor.Factorization` (``kind == "double"``): same
    :meth:`solve_into`, :meth:`solve_log_sources`, :meth:`solve_double`,
    ``n``, ``perm`` (free-cell indices in elimination order), ``iperm``,
    ``exact``, ``tiny``, ``nbytes``, ``seconds``.

    ``free`` is the (H, W) boolean free mask.  ``tree`` (optional) is the
    :class:`~.ordering.NDTree` to use (built with ``keep_empty=True``);
    ``keep_cells``: update matrices of subtrees with at least this many free
    cells are kept for :meth:`updated`.

    The operator's entries: ``moves`` (uint8 (H, W), :func:`.operator.move_mask`;
    default: every free 8-neighbour, the corner rule ``"allow"``) gives the
    off-diagonals, ``dlut[level[r, c]]`` the diagonal of each free cell
    (``level`` uint8 (H, W), ``dlut`` 256 float64 values >= 1; default: all 1).
    """

    kind = "double"
    LEAF = 16

    def __init__(self, free: np.ndarray, *, tree: NDTree | None = None, keep_cells: int = 6000,
                 threads: int = 2, progress: Progress | None = None, stencil: str = "uniform",
                 moves: np.ndarray | None = None, level: np.ndarray | None = None,
                 dlut: np.ndarray | None = None,
                 _reuse: "tuple[SupernodalFactor, np.ndarray] | None" = None) -> None:
        from .operator import move_mask, stencil_weights

        t0 = time.perf_counter()
        self.stencil = stencil
        #: event weights (straight, diagonal) of the operator (see operator.STENCILS)
        self.weights = stencil_weights(stencil)
        self.free = np.ascontiguousarray(free, dtype=np.bool_)
        h, w = self.free.shape
        self.moves = move_mask(self.free) if moves is None else np.ascontiguousarray(moves, dtype=np.uint8)
        self.level = np.zeros((h, w), dtype=np.uint8) if level is None else np.ascontiguousarray(level, dtype=np.uint8)
        self.dlut = np.ones(256) if dlut is None else np.ascontiguousarray(dlut, dtype=np.float64)
        if self.moves.shape != (h, w) or self.level.shape != (h, w) or self.dlut.shape != (256,):
            raise ValueError(f"moves and level must be {h}x{w} and dlut 256 values, got "
                             f"{self.moves.shape}, {self.level.shape}, {self.dlut.shape}")
        if tree is None:
            tree = nd_tree(self.free, self.LEAF, keep_empty=True)
        self.tree = tree
        self.keep_cells = int(keep_cells)
        (self.node_ptr, self.cells, self.ring_ptr, self.ring, self.child_ptr, self.child, self.sub,
         self.L_off, self.cpos) = _symbolic(self.free, tree.box, tree.kind, tree.line, tree.parent)
        nn = len(tree.kind)
        self.n = n = int(self.node_ptr[-1])
        if _reuse is not None:
            kl = np.diff(self.node_ptr)[tree.kind == LEAF]
            if kl.size and int(kl.max()) > max(4 * tree.leaf, 128):
                raise TreeOutgrown(f"a leaf of the kept tree now has {int(kl.max())} free cells")
        b = np.diff(self.ring_ptr)
        self.has_u = (b > 0) & (self.sub > 0)
        self.keep = self.has_u & (self.sub >= self.keep_cells)
        # free-cell (row-major) index of every cell, and the elimination order in it
        cidx = np.cumsum(self.free.ravel(), dtype=np.int64) - 1
        self.perm = cidx[self.cells]
        self.iperm = np.empty(n, dtype=np.int64)
        self.iperm[self.perm] = np.arange(n)
        self.node_of = np.repeat(np.arange(nn, dtype=np.int32), np.diff(self.node_ptr))
        # elimination position of every ring cell (the solves' vectors are position-indexed)
        where = np.empty(self.free.size, dtype=np.int64)
        where[self.cells] = np.arange(n)
        self.rpos = where[self.ring]
        self.tiny_node = np.zeros(nn, dtype=np.int64)
        if _reuse is None:
            # the factor's blocks: views into one flat array
            self.Lb = _block_list(np.empty(int(self.L_off[-1])), self.L_off)
            self._factor_full(threads, progress)
            _count_tiny(self.Lb, np.arange(nn), TINY, self.tiny_node)
        else:
            old, affected = _reuse
            computed = self._factor_partial(old, affected)
            self.tiny_node[:] = old.tiny_node
            _count_tiny(self.Lb, computed, TINY, self.tiny_node)
        #: factor entries that may have lost relative accuracy to underflow
        self.tiny = int(self.tiny_node.sum())
        self.seconds = time.perf_counter() - t0
        self._local = threading.local()
        if progress is not None:
            progress(1.0)

    # ---------------------------------------------------------------- numeric
    def _alloc_u(self, keep: np.ndarray) -> None:
        b2 = np.diff(self.ring_ptr) ** 2
        U_off = np.zeros(len(keep) + 1, dtype=np.int64)
        np.cumsum(np.where(keep, b2, 0), out=U_off[1:])
        self.Ub = _block_list(np.empty(int(U_off[-1])), U_off)

    def _run(self, order: np.ndarray, compute: np.ndarray, keep: np.ndarray, Lb: object = None) -> None:
        need = _stack_need(order, self.ring_ptr, self.child_ptr, self.child, self.has_u, keep, compute)
        stack = np.empty(max(int(need), 1))
        b = np.diff(self.ring_ptr)[order]
        nk = b[~keep[order]] if len(order) else b
        scratch = np.empty(max(int((nk ** 2).max(initial=1)), 1))
        where = np.empty(self.free.size, dtype=np.int64)
        prev = _blas_threads(1)
        try:
            with _FlushSubnormals():
                bad = _numeric(order, compute, self.moves, self.level, self.dlut, self.node_ptr, self.cells, self.cpos, self.ring_ptr,
                               self.ring, self.child_ptr, self.child, self.has_u, keep, self.Ub,
                               self.Lb if Lb is None else Lb, stack, scratch, where, _DPOTRF, _DTRSM, _DSYRK,
                               self.weights[0], self.weights[1])
        finally:
            if prev > 0:
                _blas_threads(prev)
        if bad >= 0:
            from .factor import FactorizationError

            raise FactorizationError(f"front {bad} is not positive definite: "
                                     "the operator is not a nonsingular M-matrix")

    def _factor_full(self, threads: int, progress: Progress | None) -> None:
        nn = len(self.tree.kind)
        parent = self.tree.parent
        # cost estimate per node: dense flops of the front
        k = np.diff(self.node_ptr).astype(np.float64)
        b = np.diff(self.ring_ptr).astype(np.float64)
        cost = k ** 3 / 3 + k * k * b + k * b * b + b * b + 50.0
        sub_cost = cost.copy()
        first = np.arange(nn)  # first descendant in postorder
        for j in range(nn):
            p = parent[j]
            if p >= 0:
                sub_cost[p] += sub_cost[j]
                first[p] = min(first[p], first[j])
        keep = self.keep.copy()
        top = np.zeros(nn, dtype=bool)
        tasks = [int(j) for j in np.flatnonzero(parent < 0)]
        if threads > 1:
            # split the most expensive subtrees until the work balances over the threads
            while True:
                tasks.sort(key=lambda j: -sub_cost[j])
                big = tasks[0]
                kids = self.child[self.child_ptr[big]:self.child_ptr[big + 1]]
                if len(kids) == 0 or (len(tasks) >= 4 * threads and sub_cost[big] < 0.25 * sub_cost[tasks].sum()):
                    break
                tasks.pop(0)
                top[big] = True
                tasks.extend(int(c) for c in kids)
                if len(tasks) > 64:
                    break
        keep[tasks] = self.has_u[tasks]  # the top fronts read the tasks' updates from Ux
        self._alloc_u(keep)
        self.keep = keep
        compute = np.ones(nn, dtype=bool)
        if threads <= 1 or len(tasks) < 2:
            self._run(np.arange(nn, dtype=np.int64), compute, keep)
        else:
            bins: list[list[int]] = [[] for _ in range(threads)]
            load = [0.0] * threads
            for j in sorted(tasks, key=lambda j: -sub_cost[j]):
                i = int(np.argmin(load))
                bins[i].append(j)
                load[i] += sub_cost[j]
            errors: list[BaseException] = []

            def work(mine: list[int]) -> None:
                try:
                    order = np.concatenate([np.arange(first[j], j + 1) for j in sorted(mine)]) if mine else \
                        np.zeros(0, dtype=np.int64)
                    self._run(order.astype(np.int64), compute, keep)
                except BaseException as e:  # pragma: no cover - re-raised below
                    errors.append(e)

            ths = [threading.Thread(target=work, args=(bn,), daemon=True) for bn in bins]
            for t in ths:
                t.start()
            for t in ths:
                t.join()
            if errors:
                raise errors[0]
            if progress is not None:
                progress(0.8)
            self._run(np.flatnonzero(top).astype(np.int64), compute, keep)

    def _factor_partial(self, old: "SupernodalFactor", affected: np.ndarray) -> np.ndarray:
        """Recompute the affected fronts; share every other block with ``old``.

        The new factor's block lists start as copies of ``old``'s (references,
        no data is copied); affected nodes get new blocks.  Unaffected nodes
        recomputed only to regenerate an update matrix write their (identical)
        factor columns to a scratch array, so ``old``'s blocks are never
        written: ``old`` stays valid for concurrent solves.
        """
        keep = np.where(affected, self.keep | old.keep, old.keep) & self.has_u
        self.keep = keep
        compute = _compute_set(affected, keep, self.has_u, self.child_ptr, self.child)
        #: fronts recomputed by the last partial refactorization
        self.recomputed = int(compute.sum())
        aff_nodes = np.flatnonzero(affected)
        redo_nodes = np.flatnonzero(compute & ~affected)
        Lsz = np.diff(self.L_off)
        b2 = np.diff(self.ring_ptr) ** 2

        def offsets(sizes: np.ndarray) -> np.ndarray:
            off = np.zeros(len(sizes) + 1, dtype=np.int64)
            np.cumsum(sizes, out=off[1:])
            return off

        offL = offsets(np.where(affected, Lsz, 0))
        self.Lb = _copy_list(old.Lb)
        _views(np.empty(int(offL[-1])), offL, aff_nodes, self.Lb)
        offU = offsets(np.where(affected & keep, b2, 0))
        self.Ub = _copy_list(old.Ub)
        _views(np.empty(int(offU[-1])), offU, aff_nodes, self.Ub)
        if redo_nodes.size:
            work = _copy_list(self.Lb)
            offR = offsets(np.where(compute & ~affected, Lsz, 0))
            _views(np.empty(int(offR[-1])), offR, redo_nodes, work)
        else:
            work = self.Lb
        order = np.flatnonzero(compute).astype(np.int64)
        self._run(order, compute, keep, work)
        return aff_nodes

    def updated(self, free: np.ndarray, changed_rows: np.ndarray, changed_cols: np.ndarray, *,
                moves: np.ndarray | None = None, level: np.ndarray | None = None,
                dlut: np.ndarray | None = None) -> "SupernodalFactor":
        """The factor of the same grid with the cells ``(rows, cols)`` changed.

        ``free``, ``moves`` and ``level`` describe the new version (see the class;
        ``moves`` defaults to every free 8-neighbour, ``level`` and ``dlut`` to this
        factor's); the changed cells are those whose free state, level or moves
        differ.  Reuses the tree geometry, the factor columns of unaffected fronts
        and the kept update matrices; ``self`` is left untouched.
        """
        aff = _affected_nodes(self.tree.box, self.tree.parent, np.asarray(changed_rows, dtype=np.int64),
                              np.asarray(changed_cols, dtype=np.int64))
        return SupernodalFactor(free, tree=self.tree, keep_cells=self.keep_cells, stencil=self.stencil,
                                moves=moves, level=self.level if level is None else level,
                                dlut=self.dlut if dlut is None else dlut, _reuse=(self, aff))

    # ------------------------------------------------------------------ info
    @property
    def exact(self) -> bool:
        """True when no factor entry came near underflow."""
        return self.tiny == 0

    @property
    def nnz(self) -> int:
        """Stored factor entries (dense fronts: explicit zeros included)."""
        return int(self.L_off[-1])

    @property
    def update_entries(self) -> int:
        """Entries of the kept update matrices (for partial refactorization)."""
        return int((np.diff(self.ring_ptr) ** 2)[self.keep].sum())

    @property
    def nbytes(self) -> int:
        """Memory of the factor, kept update matrices and index arrays.

        A factor made by :meth:`updated` shares its unaffected blocks with the
        one it came from; they are counted in both.
        """
        arrays = (self.L_off, self.node_ptr, self.cells, self.ring_ptr, self.ring,
                  self.child_ptr, self.child, self.sub, self.cpos, self.rpos, self.perm, self.iperm, self.node_of,
                  self.has_u, self.keep, self.tiny_node, self.tree.box, self.tree.kind, self.tree.line,
                  self.tree.parent, self.moves, self.level, self.dlut)
        return int(sum(a.nbytes for a in arrays)) + 8 * (self.nnz + self.update_entries)

    def entries(self) -> np.ndarray:
        """All factor blocks concatenated (node order; for tests and comparisons)."""
        return _flatten(self.Lb, self.L_off)

    def _work(self) -> tuple[np.ndarray, ...]:
        w = getattr(self._local, "work", None)
        if w is None:
            mx = int(max(np.diff(self.node_ptr).max(initial=1), np.diff(self.ring_ptr).max(initial=1)))
            w = (np.empty(len(self.node_ptr), dtype=np.int64), np.empty(mx), np.empty(mx), np.empty(mx),
                 np.empty(mx, dtype=np.int64), np.empty(mx), np.empty(mx, dtype=np.int64),
                 np.empty(self.n, dtype=np.int64), np.empty(self.n))
            self._local.work = w
        return w

    # ----------------------------------------------------------------- solves
    def _forward(self, gp: int, Xm: np.ndarray, Xe: np.ndarray) -> tuple[np.ndarray, int]:
        path, yP, yR = self._work()[:3]
        npath, redone = _forward_pos(gp, int(self.node_of[gp]), self.node_ptr, self.ring_ptr, self.rpos,
                                     self.tree.parent, self.Lb, Xm, Xe, path, yP, yR)
        self.redone_forward = redone
        return path, npath

    def solve_into(self, sources: Sequence[int], pos: np.ndarray, logmu_flat: np.ndarray,
                   posu: np.ndarray, u_flat: np.ndarray) -> tuple[str, np.ndarray, np.ndarray]:
        """As :meth:`~.factor.Factorization.solve_into` (sources are free-cell indices)."""
        src = np.unique(np.asarray(sources, dtype=np.int64))
        if src.size == 0:
            raise ValueError("at least one source is required")
        if src.min() < 0 or src.max() >= self.n:
            raise ValueError(f"source index out of range 0..{self.n - 1}")
        ps = self.iperm[src]
        _, yP, yR, mR, eR, mP, eP, cells_buf, log_buf = self._work()
        # position-indexed vectors: mantissa and binary exponent
        Xm = np.zeros(self.n)
        Xe = np.full(self.n, _ZE, dtype=np.int64)
        if len(ps) == 1:
            self._forward(int(ps[0]), Xm, Xe)
        else:
            fw = []
            for g in ps:
                Xm[:] = 0.0
                Xe[:] = _ZE
                path, npath = self._forward(int(g), Xm, Xe)
                m = _path_cells(path, npath, self.node_ptr, Xm, Xe, cells_buf, log_buf)
                fw.append((cells_buf[:m].copy(), log_buf[:m].copy()))
            logc = _combine(fw)
            z = np.full(self.n, -np.inf)
            for a in range(len(ps)):
                idx, vals = fw[a]
                if logc[a] != -np.inf:
                    z[idx] = np.logaddexp(z[idx], vals + logc[a])
            _log_to_pos(z, Xm, Xe)
        self.redone = _backward_pos(self.node_ptr, self.ring_ptr, self.rpos, self.Lb, Xm, Xe,
                                    yP, yR, mR, eR, mP, eP)
        if len(ps) == 1:
            g = int(ps[0])
            mg, eg = float(Xm[g]), int(Xe[g])
        else:
            mg, eg = 1.0, 0
        _output_pos(Xm, Xe, mg, eg, pos, logmu_flat, posu, u_flat)
        if len(ps) > 1:
            logmu_flat[pos[ps]] = 0.0
            u_flat[posu[ps]] = 1.0
        return "extended", Xm, Xe

    def solve_log_sources(self, sources: Sequence[int]) -> np.ndarray:
        """``log u`` over the unknowns (original order) for a set of sources."""
        logmu = np.empty(self.n)
        u = np.empty(self.n)
        self.solve_into(sources, self.perm, logmu, self.perm, u)
        return logmu

    def solve_double(self, b: np.ndarray) -> np.ndarray:
        """Plain double-precision ``A^-1 b`` with the same factor (comparison only)."""
        x = np.asarray(b, dtype=np.float64)[self.perm].copy()  # position order
        with np.errstate(all="ignore"):
            _solve_plain(self.node_ptr, self.ring_ptr, self.rpos, self.Lb, x, self._work()[2])
        out = np.empty(self.n)
        out[self.perm] = x
        return out


def _combine(fw: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Weights ``log c`` so that u = 1 on every source (see Factorization._combine).

    With ``A = L L^T`` and ``w_a = L^-1 e_a``, the Green's function on the
    sources is ``X_ab = w_a . w_b`` (on the common part of their paths).
    """
    m = len(fw)
    X = np.empty((m, m))
    for a in range(m):
        ia, va = fw[a]
        for b in range(a, m):
            ib, vb = fw[b]
            common, pa, pb = np.intersect1d(ia, ib, assume_unique=True, return_indices=True)
            if common.size == 0:
                X[a, b] = X[b, a] = -np.inf
                continue
            t = va[pa] + vb[pb]
            tmax = np.max(t)
            X[a, b] = X[b, a] = tmax + np.log(np.sum(np.exp(t - tmax))) if tmax > -np.inf else -np.inf
    c = np.maximum(np.linalg.solve(np.exp(X), np.ones(m)), 0.0)
    with np.errstate(divide="ignore"):
        return np.log(c)


__all__ = ["SupernodalFactor", "TreeOutgrown", "TINY"]
