"""How a supernodal factorization runs and what it costs, from its symbolic analysis.

:func:`plan` decides what :meth:`.supernodal.SupernodalFactor._factor_full` does:
the subtrees the threads take (split until the work balances; their roots keep
their update matrices for the top fronts, whatever ``keep_cells``), the kept
update matrices, each thread's postorder and update-matrix stack.  The same plan
gives the factor's memory before anything large is allocated
(:func:`estimate`, :class:`FactorEstimate`) and the time model that makes the
progress reports proportional to the expected time (an ETA that means something).
"""

from __future__ import annotations

import mmap
import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numba import njit

from ._symbolic import _stack_need

#: bytes of the scratch arrays every solve thread keeps (see SupernodalFactor._work)
_SOLVE_VECTORS = 7


#: arrays from this size on get a mapping of their own in :func:`empty_small_pages`: the
#: size from which glibc's malloc maps every request afresh anyway (its largest dynamic
#: mmap threshold); smaller arrays may come warm from the heap
_OWN_MAPPING = 32 << 20


def empty_small_pages(n: int, dtype: type = np.float64) -> np.ndarray:
    """``np.empty(n, dtype)``, for memory a map update touches for the first time,
    in an anonymous private mapping of its own without transparent huge pages.

    numpy asks for huge pages (``madvise``) on large arrays.  On this VM the guest
    returns free 2 MiB blocks to the host (virtio-balloon free page reporting), so
    a huge-page fault usually lands on memory the host must fault in again: 0.1 to
    0.9 s per 280 MiB, erratically, against a steady 0.1 to 0.2 s with 4 kiB pages
    from the guest's free lists (bench/results/scale.md).  The blocks of an update
    are a small part of the factor, so the solves' TLB hardly notices.  The mapping
    is freed with the array (its buffer).  Arrays below 32 MiB (which malloc may
    serve from memory the process just freed) and platforms without anonymous
    mappings get ``np.empty``.
    """
    nbytes = int(n) * np.dtype(dtype).itemsize
    if nbytes < _OWN_MAPPING or not hasattr(mmap, "MAP_ANONYMOUS"):
        return np.empty(int(n), dtype=dtype)
    buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS,
                    prot=mmap.PROT_READ | mmap.PROT_WRITE)
    return np.frombuffer(buf, dtype=dtype, count=int(n))


def node_seconds(k: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Expected seconds per front on one core: dense flops at a rate that grows with
    the front's size (BLAS-3 reaches ~45 GFlop/s from a few hundred variables),
    the extend-add of the update matrix, writing new factor memory, and a fixed
    per-front overhead (measured on this machine, bench/results/scale.md)."""
    kf = k.astype(np.float64)
    bf = b.astype(np.float64)
    m = kf + bf
    flops = kf ** 3 / 3 + kf * kf * bf + kf * bf * bf
    rate = 45e9 * m / (m + 100.0)
    return flops / np.maximum(rate, 1e9) + 3e-9 * bf * bf + 1.6e-8 * m * kf + 1.5e-6


@dataclass
class Plan:
    """What the factorization will do (see the module docstring)."""

    keep: np.ndarray          #: kept update matrices (bool per node)
    top: np.ndarray           #: nodes run after the threads' subtrees (bool per node; for 2 threads at least)
    orders: list[np.ndarray]  #: each thread's nodes in postorder (one list when single-threaded)
    seconds: np.ndarray       #: expected seconds per node
    stacks: list[int]         #: each order's update-matrix stack (entries)
    scratch: list[int]        #: each order's largest non-kept front block (entries)


def plan(parent: np.ndarray, child_ptr: np.ndarray, child: np.ndarray, node_ptr: np.ndarray, ring_ptr: np.ndarray,
         has_u: np.ndarray, keep: np.ndarray, threads: int) -> Plan:
    nn = len(parent)
    b = np.diff(ring_ptr)
    secs = node_seconds(np.diff(node_ptr), b)
    sub_cost = secs.copy()
    first = np.arange(nn)  # first descendant in postorder
    for j in range(nn):
        p = parent[j]
        if p >= 0:
            sub_cost[p] += sub_cost[j]
            first[p] = min(first[p], first[j])
    keep = keep.copy()
    top = np.zeros(nn, dtype=bool)
    tasks = [int(j) for j in np.flatnonzero(parent < 0)]
    # split the most expensive subtrees until the work balances over the threads (as
    # for two at least: the top fronts, tiled, are the same whatever the thread count)
    split = max(threads, 2)
    if True:
        while True:
            tasks.sort(key=lambda j: -sub_cost[j])
            big = tasks[0]
            kids = child[child_ptr[big]:child_ptr[big + 1]]
            if len(kids) == 0 or (len(tasks) >= 4 * split and sub_cost[big] < 0.25 * sub_cost[tasks].sum()):
                break
            tasks.pop(0)
            top[big] = True
            tasks.extend(int(c) for c in kids)
            if len(tasks) > 64:
                break
    orders: list[np.ndarray]
    if len(tasks) < 2:
        top[:] = False
    if threads <= 1 or len(tasks) < 2:
        orders = [np.arange(nn, dtype=np.int64)]
    else:
        keep[tasks] = has_u[tasks]  # the top fronts read the tasks' updates from Ub
        bins: list[list[int]] = [[] for _ in range(threads)]
        load = [0.0] * threads
        for j in sorted(tasks, key=lambda j: -sub_cost[j]):
            i = int(np.argmin(load))
            bins[i].append(j)
            load[i] += sub_cost[j]
        orders = [np.concatenate([np.arange(first[j], j + 1) for j in sorted(mine)]).astype(np.int64)
                  if mine else np.zeros(0, dtype=np.int64) for mine in bins]
        orders.append(np.flatnonzero(top).astype(np.int64))
    compute = np.ones(nn, dtype=np.bool_)
    b2 = b.astype(np.int64) ** 2
    stacks = [int(_stack_need(o, ring_ptr, child_ptr, child, has_u, keep, compute)) for o in orders]
    scratch = [int(b2[o][~keep[o]].max(initial=1)) for o in orders]
    return Plan(keep, top, orders, secs, stacks, scratch)


@njit(cache=True, nogil=True)
def _update_path_entries(parent, child_ptr, child, Lsz, b2, has_u, keep):
    """Entries a partial refactorization allocates on its worst leaf-to-root path.

    Every front on the path gets new factor columns (and a new update matrix when it is
    kept); each child off the path whose update matrix is not kept is recomputed,
    recursively down to kept descendants, into work columns of its own size.
    """
    nn = len(parent)
    redo = np.zeros(nn, dtype=np.int64)   # entries recomputed to regenerate j's update
    best = np.zeros(nn, dtype=np.int64)   # worst path from j down to a leaf
    for j in range(nn):  # postorder: children first
        s = 0
        bm = 0
        for ci in range(child_ptr[j], child_ptr[j + 1]):
            c = child[ci]
            rc = redo[c] if (has_u[c] and not keep[c]) else 0
            s += rc
            d = best[c] - rc
            if d > bm:
                bm = d
        redo[j] = Lsz[j] + s
        best[j] = Lsz[j] + (b2[j] if keep[j] else 0) + s + bm
    top = 0
    for j in range(nn):
        if parent[j] < 0 and best[j] > top:
            top = best[j]
    return top


@dataclass(frozen=True)
class FactorEstimate:
    """Memory of a supernodal factor, from its symbolic analysis (bytes)."""

    keep_cells: int
    free_cells: int
    #: factor blocks (8 bytes per entry), tile exponents and index arrays
    factor: int
    #: kept update matrices (partial refactorization)
    kept_updates: int
    #: the factorization's transient beyond ``resident``: the threads' update-matrix
    #: stacks, scratch fronts and scatter maps (all at once), or the top fronts'
    transient: int
    #: a partial refactorization's new allocations (worst leaf-to-root path, its
    #: recomputed work columns, new index arrays, one thread's transient), while the
    #: old factor lives
    update_peak: int
    #: one field solve's scratch per solving thread
    solve: int
    #: expected seconds of the factorization on one core (the progress model)
    seconds: float

    @property
    def resident(self) -> int:
        return self.factor + self.kept_updates

    @property
    def peak(self) -> int:
        return self.resident + self.transient


@dataclass(frozen=True)
class PlannerEstimate:
    """Memory of a :class:`~.core.Planner` before it is built (bytes): its factor's
    :class:`FactorEstimate` plus the planner's own arrays (masks, positions, the
    certificate's row scan, one thread's padded field scratch)."""

    factor: FactorEstimate
    #: the planner's arrays besides the factor
    planner: int
    #: the masks built before the factorization (occupied, free, moves, level)
    grids: int

    @property
    def free_cells(self) -> int:
        return self.factor.free_cells

    @property
    def keep_cells(self) -> int:
        return self.factor.keep_cells

    @property
    def kept_updates(self) -> int:
        return self.factor.kept_updates

    @property
    def resident(self) -> int:
        return self.factor.resident + self.planner

    @property
    def peak(self) -> int:
        """High-water mark of ``Planner(grid)``: the factorization's peak beside the masks."""
        return max(self.factor.peak + self.grids, self.resident)

    @property
    def update_peak(self) -> int:
        """What ``planner.updated()`` allocates beside the old planner (worst case)."""
        return self.factor.update_peak + self.planner

    @property
    def solve(self) -> int:
        return self.factor.solve

    @property
    def seconds(self) -> float:
        return self.factor.seconds


def index_bytes(h: int, w: int, n: int, nn: int, nring: int, nchild: int, ntiles: int, el: int, eu: int) -> int:
    """Bytes of the factor's arrays besides its blocks (SupernodalFactor.nbytes lists them)."""
    cells = h * w
    per_node = 8 * 3 * (nn + 1) + 8 * (nn + 1) + 8 * nn + 2 * nn + 8 * nn + 16 * nn + nn + 4 * nn + 4 * nn
    per_cell = 8 * n + 8 * cells + 8 * n + 8 * n + 4 * n + 2 * cells + 2048
    rings = 4 * nring + 8 * nring + 4 * nchild
    tiles = 8 * (nn + 1) + 4 * (ntiles + nn) + 4 * nn + 16 * (nn + 1) + 4 * (el + eu)
    ext = nn + 4 * nn + 24 * nn + nn + 8 * 8 + nn  # (the last: which fronts are tiled)
    return per_node + per_cell + rings + tiles + ext


def transient_bytes(p: Plan, cells: int) -> tuple[int, int]:
    """(factorization transient, one thread's transient) in bytes for plan ``p``."""
    per = [8 * (s + c + cells) for s, c in zip(p.stacks, p.scratch)]
    if len(per) == 1:
        return per[0], per[0]
    return max(sum(per[:-1]), per[-1]), max(per)


class Progress:
    """Thread-safe progress reports in [0, 1], proportional to expected time: at most
    about ``calls`` calls, never decreasing."""

    def __init__(self, fn: Callable[[float], None] | None, total: float, calls: int = 200) -> None:
        self.fn = fn
        self.total = max(float(total), 1e-12)
        self.step = 1.0 / calls
        self.done = 0.0
        self.last = -1.0
        self.lock = threading.Lock()

    def add(self, seconds: float) -> None:
        if self.fn is None:
            return
        with self.lock:
            self.done += seconds
            f = min(1.0, self.done / self.total)
            if f - self.last < self.step and f < 1.0:
                return
            self.last = f
        self.fn(f)


def chunks(order: np.ndarray, secs: np.ndarray, size: float) -> list[tuple[np.ndarray, float]]:
    """``order`` cut into consecutive pieces of about ``size`` expected seconds."""
    if len(order) == 0:
        return []
    c = np.cumsum(secs[order])
    cuts = np.searchsorted(c, np.arange(size, c[-1], size))
    out: list[tuple[np.ndarray, float]] = []
    lo = 0
    for hi in list(np.unique(cuts + 1)) + [len(order)]:
        hi = int(min(hi, len(order)))
        if hi > lo:
            out.append((order[lo:hi], float(c[hi - 1] - (c[lo - 1] if lo else 0.0))))
            lo = hi
    return out


__all__ = ["FactorEstimate", "PlannerEstimate", "Plan", "plan", "node_seconds", "index_bytes", "transient_bytes", "Progress", "chunks"]
