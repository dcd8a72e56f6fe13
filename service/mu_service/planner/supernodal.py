"""Grid-specific multifrontal Cholesky of the μ-planner operator, with BLAS-3 fronts.

The nested-dissection tree of :func:`.ordering.nd_tree` is the assembly tree:
node ``j`` is a box of the grid; its *pivots* are the free cells of its
separator line (or, at a leaf, of the whole box) and its *ring* is the free
cells just outside the box with a move into it, all of which belong to
ancestors' separators.  The front of ``j`` is the dense (pivots + ring)²
matrix assembled from the operator's rows of the pivots and the children's update matrices; a dense partial
Cholesky (LAPACK ``dpotrf``, BLAS ``dtrsm`` and ``dsyrk``) turns it into the
factor's columns ``[L11; L21]`` for the pivots and the update matrix
``F22 - L21 L21^T`` on the ring, which goes to the parent.  The operator is
never built: its entries (1 on the diagonal, -1/8 between free 8-neighbours)
are read straight off the grid.

``A = L L^T`` is an M-matrix factorization: every off-diagonal of ``A``, of
``L`` and of every update matrix is <= 0, so the off-diagonal recurrences
(triangular solves, Schur updates) only *add* terms of one sign, whatever
blocking order BLAS uses.  The off-diagonals therefore keep full componentwise
relative accuracy unless they leave double range.  Every front is first
factorized in plain double with flush-to-zero on; when that raised the
thread's underflow flag (or a child is extended) it is done again by tiles with
binary exponents (:mod:`._extended`), where every loss is detected and the
entries it could affect are recomputed exactly: the factor is exact entry by
entry (:attr:`exact`, ``tiny == 0``).  Without the status flags (an unknown
platform) nothing is proven: entries below :data:`TINY` are counted in
:attr:`tiny` and the planner checks the certificates as before.
``max_suspicious`` makes the factorization give up
(:class:`ExtendedBudgetExceeded`) on maps where the dense fronts are mostly
exact zeros (1-2 cell mazes), for which the scalar factor is faster.

Solves are exact at any magnitude: vectors are kept as mantissa and binary
exponent per unknown, indexed by elimination position (a front's pivots are
contiguous; its ring is read through ``rpos``).  Both substitutions run front
by front in plain double, scaled by the front's largest input exponent, with
the dense column loops vectorized (every term has one sign, so any summation
order keeps full relative accuracy).  A front is accepted when every output is
at least 2^-900 of that scale (anything lost to underflow is then below 2^-140
relative) or an exact zero, i.e. every one of its terms has a zero factor (the
cells cut off from the goal); a front that fails the test is redone term by
term with per-entry exponents, and so is every extended front (its entries
carry tile exponents and exceptions).  The forward substitution only visits
the goal's node and its ancestors.

Partial refactorization (:meth:`SupernodalFactor.updated`): the tree geometry
(boxes, separator lines) is kept across map versions and every cell of the grid
belongs to exactly one node, so a changed cell only affects the nodes whose box
grown by one cell contains it, and their ancestors.  Only those fronts are
recomputed; the others' factor columns are copied.  Recomputing a front needs
its unaffected children's update matrices: they are kept for large subtrees
(see ``keep_cells``) and recomputed from scratch for small ones.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import numpy as np

from numba import njit
from numba.typed import List

from ._blas import (_DGEMM, _DPOTRF, _DSYRK, _DTRSM, _FE_CLEAR, _FE_TEST, FE_UNDERFLOW, _FlushSubnormals,
                    _SingleThreadedBlas)
from ._fronts import _block_list, _copy_list, _count_tiny, _ext_step, _flatten, _numeric, _views
from ._solves import (_ZE, _backward_pos, _forward_pos, _log_to_pos, _output_pos, _path_cells, _plain_blocks,
                      _solve_plain, _solve_split)
from ._memory import FactorEstimate, empty_small_pages, index_bytes, plan, transient_bytes, _update_path_entries
from ._memory import Progress as _Progress
from ._memory import chunks as _chunks
from ._parallel import Helper as _Helper
from ._parallel import tiled_front as _tiled_front
from ._symbolic import (_affected_nodes, _compute_set, _free_order, _stack_need, _symbolic, _symbolic_update,
                        _tiles, _tiles_update)
from .ordering import LEAF, NDTree, nd_tree

TINY = 1e-280
#: bytes per grid cell of the constructor's temporaries (symbolic scratch) counted in the peaks
_CTOR_TEMP = 16

Progress = Callable[[float], None]


# ---------------------------------------------------------------------- class
class TreeOutgrown(ValueError):
    """A map update made a leaf of the kept tree too large; build a new tree."""


class ExtendedBudgetExceeded(RuntimeError):
    """More factor entries needed an exact recomputation than ``max_suspicious`` allows.

    On mazes with 1-2 cell corridors most entries of the dense fronts are exact
    zeros between cells that the box does not connect; the scalar log-domain
    LDL^T (:mod:`.factor`) exploits that sparsity and is faster there
    (bench/results/scale.md)."""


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
    #: tile size of the extended-range fronts (variables), and the jump that ends a tile (cells)
    TILE = 128
    JUMP = 16
    #: top fronts (after the threads' subtrees) of at least this many variables are tiled
    TILED_MIN = 768
    #: tiled fronts of at least this many variables share their tiles between two threads
    PARALLEL_MIN = 768
    #: a reported factorization runs its fronts in pieces of at least this many expected seconds
    PIECE_MIN_S = 0.02
    #: factors of at least this many unknowns split their back substitution between two threads
    PARALLEL_SOLVE = 1_500_000

    def __init__(self, free: np.ndarray, *, tree: NDTree | None = None, keep_cells: int = 6000,
                 threads: int = 2, progress: Progress | None = None, stencil: str = "uniform",
                 moves: np.ndarray | None = None, level: np.ndarray | None = None,
                 dlut: np.ndarray | None = None, tile: int | None = None, max_suspicious: float | None = None,
                 _force_ext: int | None = None,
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
        if _reuse is None:
            sym = _symbolic(self.free, self.moves, tree.box, tree.kind, tree.line, tree.parent)
        else:  # only the affected nodes' pivots and rings can differ
            o = _reuse[0]
            sym = _symbolic_update(self.free, self.moves, tree.box, tree.kind, tree.line, tree.parent, _reuse[1],
                                   o.node_ptr, o.cells, o.ring_ptr, o.ring, o.child_ptr, o.child)
        (self.node_ptr, self.cells, self.ring_ptr, self.ring, self.child_ptr, self.child, self.sub,
         self.L_off, self.cpos) = sym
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
        self.perm, self.iperm = _free_order(self.free.ravel(), self.cpos, n)
        self.node_of = np.repeat(np.arange(nn, dtype=np.int32), np.diff(self.node_ptr))
        # elimination position of every ring cell (the solves' vectors are position-indexed)
        self.rpos = self.cpos[self.ring]
        self.tiny_node = np.zeros(nn, dtype=np.int64)
        #: fronts whose plain double factorization raised the underflow flag
        self.uflow = np.zeros(nn, dtype=np.bool_)
        # tiles of the extended-range fronts (every node's partition; used where needed)
        self._stats_lock = threading.Lock()
        #: give up (ExtendedBudgetExceeded) when more than this fraction of the entries
        #: needs an exact recomputation (None: never)
        self.max_suspicious = max_suspicious
        self._budget = (1 << 62) if max_suspicious is None else int(max_suspicious * int(self.L_off[-1]))
        self._abort = np.zeros(1, dtype=np.uint8)
        self.tile = int(tile or (_reuse[0].tile if _reuse is not None else self.TILE))
        self._force_ext = int(_force_ext if _force_ext is not None else
                              (_reuse[0]._force_ext if _reuse is not None else 1 << 62))
        self.threads = int(threads)
        if _reuse is None:
            self.tile_ptr, self.tbs, self.ntk = _tiles(self.node_ptr, self.cells, self.ring_ptr, self.ring, w,
                                                       self.tile, self.JUMP)
        else:
            self.tile_ptr, self.tbs, self.ntk = _tiles_update(self.node_ptr, self.cells, self.ring_ptr, self.ring, w,
                                                              self.tile, self.JUMP, _reuse[1], _reuse[0].tile_ptr,
                                                              _reuse[0].tbs, _reuse[0].ntk)
        nt = np.diff(self.tile_ptr)
        nr = nt - self.ntk
        self.EL_off = _offsets(nt * self.ntk)
        self.EU_off = _offsets(nr * nr)
        #: [lossy tiles, suspicious entries recomputed, exceptions, exact terms, updates below range]
        self.ext_stats = np.zeros(8, dtype=np.int64)
        #: wall seconds of the factorization's phases ("subtrees": the threads' subtrees,
        #: "top": the top fronts after them; a partial refactorization: "partial")
        self.phase_seconds: dict[str, float] = {}
        #: tiled fronts whose tiles were shared between two threads (:mod:`._parallel`)
        self.shared_fronts = 0
        if _reuse is None:
            # the factor's blocks: views into one flat array
            self.Lb = _block_list(np.empty(int(self.L_off[-1])), self.L_off)
            self.EL = np.zeros(int(self.EL_off[-1]), dtype=np.int32)
            self.EU = np.zeros(int(self.EU_off[-1]), dtype=np.int32)
            self.isext = np.zeros(nn, dtype=np.uint8)
            self.xbuf = np.zeros(nn, dtype=np.int32)
            self.xs = np.zeros(nn, dtype=np.int64)
            self.xn = np.zeros(nn, dtype=np.int64)
            self.xu = np.zeros(nn, dtype=np.int64)
            self.KB, self.MB, self.EB = List(), List(), List()
            self.xcount = np.zeros(0, dtype=np.int64)
            self._factor_full(threads, progress)
            computed = np.arange(nn)
        else:
            old, affected = _reuse
            # exponents per node (unaffected nodes keep their tiles; offsets may shift)
            self.EL = _remap(old.EL, old.EL_off, self.EL_off)
            self.EU = _remap(old.EU, old.EU_off, self.EU_off)
            self.isext = old.isext.copy()
            self.tiled = old.tiled.copy()
            self.xbuf, self.xs, self.xn, self.xu = old.xbuf.copy(), old.xs.copy(), old.xn.copy(), old.xu.copy()
            self.KB, self.MB, self.EB = _copy_list(old.KB), _copy_list(old.MB), _copy_list(old.EB)
            self.xcount = old.xcount.copy()
            computed = self._factor_partial(old, affected)
            self.tiny_node[:] = old.tiny_node
        if FE_UNDERFLOW == 0:  # pragma: no cover - no status flags here: nothing is proven
            _count_tiny(self.Lb, computed, TINY, self.tiny_node)
        else:
            self.tiny_node[computed] = 0
        #: factor entries not proven exact (0 with the underflow flag: every front is
        #: plain and flag-free, or extended; see :mod:`._extended`)
        self.tiny = int(self.tiny_node.sum())
        per = self._transients
        transient = per[0] if len(per) == 1 else max(sum(per[:-1]), per[-1])
        #: accounted high-water mark of the factorization that built this factor (bytes):
        #: its arrays at the end plus the transients that were alive at once (a factor
        #: made by :meth:`updated`: what it added beside the old factor)
        self.peak_bytes = int((self.nbytes if _reuse is None else self._index_nbytes() + self.update_bytes)
                              + transient + _CTOR_TEMP * self.free.size)
        self.seconds = time.perf_counter() - t0
        self._local = threading.local()
        self._split: tuple[int, int] | None = None  # see _backward
        if progress is not None:
            progress(1.0)

    # ---------------------------------------------------------------- numeric
    def _alloc_u(self, keep: np.ndarray) -> None:
        b2 = np.diff(self.ring_ptr) ** 2
        U_off = np.zeros(len(keep) + 1, dtype=np.int64)
        np.cumsum(np.where(keep, b2, 0), out=U_off[1:])
        self.Ub = _block_list(np.empty(int(U_off[-1])), U_off)

    def _new_buffers(self, n: int) -> int:
        """Append n exception buffers (one per thread of a run); returns the first id."""
        first = len(self.KB)
        for _ in range(n):
            self.KB.append(np.empty(64, dtype=np.int64))
            self.MB.append(np.empty(64))
            self.EB.append(np.empty(64, dtype=np.int64))
        self.xcount = np.concatenate([self.xcount, np.zeros(n, dtype=np.int64)])
        return first

    def _run(self, order: np.ndarray, compute: np.ndarray, keep: np.ndarray, Lb: object = None,
             bid: int = 0, report: "_Progress | None" = None, secs: np.ndarray | None = None,
             parallel: bool = False) -> int:
        """Factor ``order`` (postorder) in this thread; returns the bytes of its transient
        arrays (update-matrix stack, scratch front, scatter map).  With a ``report`` that
        reports somewhere, the order runs in pieces of about 1/200 of the expected time
        (at least :attr:`PIECE_MIN_S`), each reported; else in one call.  With
        ``parallel`` (and two threads), large tiled fronts share their tiles with a
        helper thread (:mod:`._parallel`)."""
        need = _stack_need(order, self.ring_ptr, self.child_ptr, self.child, self.has_u, keep, compute)
        # a partial refactorization's transients: first-touch memory (see empty_small_pages)
        empty = empty_small_pages if Lb is not None else np.empty
        stack = empty(max(int(need), 1))
        b = np.diff(self.ring_ptr)[order]
        nk = b[~keep[order]] if len(order) else b
        scratch = empty(max(int((nk ** 2).max(initial=1)), 1))
        where = empty(self.free.size, dtype=np.int64)
        stats = np.zeros(8, dtype=np.int64)
        sym = (self.node_ptr, self.cells, self.cpos, self.ring_ptr, self.ring, self.child_ptr, self.child,
               self.has_u, keep)
        op = (self.moves, self.level, self.dlut, float(self.weights[0]), float(self.weights[1]))
        tl = (self.tile_ptr, self.tbs, self.ntk, self.EL, self.EL_off, self.EU, self.EU_off, self.isext)
        xc = (self.xbuf, self.xs, self.xn, self.xu, self.KB, self.MB, self.EB)
        fe = (_FE_CLEAR, _FE_TEST, FE_UNDERFLOW, np.zeros(1))
        sp = np.zeros(1, dtype=np.int64)
        blas = (_DPOTRF, _DTRSM, _DSYRK, _DGEMM)
        lb = self.Lb if Lb is None else Lb
        m = np.diff(self.node_ptr) + np.diff(self.ring_ptr)
        par = parallel and self.threads > 1
        big = (self.tiled[order] != 0) & (m[order] >= self.PARALLEL_MIN) & compute[order] if par else None
        if big is not None and big.any():
            # one piece per large tiled front, the nodes between them in pieces of their own
            pieces = []
            lo = 0
            for i in np.flatnonzero(big):
                if i > lo:
                    pieces.append((order[lo:i], 0.0 if secs is None else float(secs[order[lo:i]].sum())))
                pieces.append((order[i:i + 1], -1.0 if secs is None else -float(secs[order[i]]) - 1e-300))
                lo = i + 1
            if lo < len(order):
                pieces.append((order[lo:], 0.0 if secs is None else float(secs[order[lo:]].sum())))
        elif report is None or secs is None or report.fn is None:
            pieces = [(order, 0.0)]  # nobody to report to: one call (each call re-types its arguments)
        else:
            # about 200 reports, in pieces of at least PIECE_MIN_S expected seconds: a
            # call types its ~40 arguments first (~0.2 ms), which 200 pieces of a small
            # map's factorization turned into most of its time
            pieces = _chunks(order, secs, max(report.total / 200, self.PIECE_MIN_S))
        helper = _Helper() if big is not None and big.any() else None
        if helper is not None:
            with self._stats_lock:
                self.shared_fronts += int(big.sum())
        coff = np.empty(1 + int(np.diff(self.child_ptr).max(initial=0)), dtype=np.int64)
        bad = -1
        try:
            with _SingleThreadedBlas(), _FlushSubnormals():
                for piece, t in pieces:
                    if t < 0:  # a large tiled front on both threads
                        j = int(piece[0])
                        bad, sp[0] = _tiled_front(j, lb[j], sym, op, self.Ub, stack, scratch, where, coff, tl, xc,
                                                  bid, self.xcount, blas, fe, stats, int(sp[0]), helper,
                                                  bool(self.tiled[j] != 2))
                        if bad >= 0:
                            bad = j
                        elif stats[1] > self._budget:
                            bad = -2
                        t = -t
                    else:
                        while True:
                            bad = _numeric(piece, compute, sym, op, self.Ub, lb, stack, scratch, where, blas, fe, tl,
                                           xc, bid, self.xcount, self.tiled, stats, self.uflow, self._budget,
                                           self._abort, sp)
                            if bad > -3:
                                break
                            # front piece[pos] needs the extended range: that front, then the rest
                            pos = -3 - bad
                            bad = _ext_step(int(piece[pos]), sym, op, self.Ub, lb, stack, scratch, where, blas, fe,
                                            tl, xc, bid, self.xcount, self.tiled, stats, self._budget, self._abort, sp)
                            piece = piece[pos + 1:]
                            if bad != -1 or not len(piece):
                                break
                    if bad != -1:
                        break
                    if report is not None:
                        report.add(t)
        finally:
            if helper is not None:
                helper.close()
        with self._stats_lock:
            self.ext_stats += stats
        if bad == -2:
            raise ExtendedBudgetExceeded(
                f"{int(self.ext_stats[1])} factor entries needed an exact recomputation, more than "
                f"{self.max_suspicious:.1%} of {self.nnz}: a map with long 1-2 cell corridors, cheaper in the "
                "scalar log-domain factor")
        if bad >= 0:
            from .factor import FactorizationError

            raise FactorizationError(f"front {bad} is not positive definite: "
                                     "the operator is not a nonsingular M-matrix")
        return int(stack.nbytes + scratch.nbytes + where.nbytes)

    def _factor_full(self, threads: int, progress: Progress | None) -> None:
        p = plan(self.tree.parent, self.child_ptr, self.child, self.node_ptr, self.ring_ptr, self.has_u, self.keep,
                 threads)
        m = np.diff(self.node_ptr) + np.diff(self.ring_ptr)
        #: fronts factorized by tiles whatever their range: 1 for the large top fronts (the
        #: same set for any thread count, kept by updated(); two threads share them; plain
        #: again when every value fits double), 2 for fronts forced extended (tests)
        self.tiled = np.where(m >= self._force_ext, 2, p.top & (m >= self.TILED_MIN)).astype(np.uint8)
        self.keep = p.keep
        self._alloc_u(p.keep)
        compute = np.ones(len(self.tree.kind), dtype=bool)
        bid = self._new_buffers(len(p.orders))
        report = _Progress(progress, float(p.seconds.sum()))
        t0 = time.perf_counter()
        if len(p.orders) == 1:
            self._transients = [self._run(p.orders[0], compute, p.keep, bid=bid, report=report, secs=p.seconds)]
            self.phase_seconds = {"serial": time.perf_counter() - t0}
            return
        errors: list[BaseException] = []
        self._transients = [0] * len(p.orders)

        def work(tid: int) -> None:
            try:
                self._transients[tid] = self._run(p.orders[tid], compute, p.keep, bid=bid + 1 + tid, report=report,
                                                  secs=p.seconds)
            except BaseException as e:  # pragma: no cover - re-raised below
                self._abort[0] = 1
                # without its traceback: the thread's frames would otherwise keep this
                # factor's arrays alive (a cycle) until a garbage collection
                errors.append(e.with_traceback(None))

        ths = [threading.Thread(target=work, args=(i,), daemon=True) for i in range(len(p.orders) - 1)]
        for t in ths:
            t.start()
        for t in ths:
            t.join()
        if errors:
            # raised without a name: no cycle exception -> traceback -> this frame -> exception,
            # which would keep the failed factor's arrays until a garbage collection
            raise errors.pop()
        t1 = time.perf_counter()
        self._transients[-1] = self._run(p.orders[-1], compute, p.keep, bid=bid, report=report, secs=p.seconds,
                                         parallel=True)
        self.phase_seconds = {"subtrees": t1 - t0, "top": time.perf_counter() - t1}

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
        _views(empty_small_pages(int(offL[-1])), offL, aff_nodes, self.Lb)
        offU = offsets(np.where(affected & keep, b2, 0))
        self.Ub = _copy_list(old.Ub)
        _views(empty_small_pages(int(offU[-1])), offU, aff_nodes, self.Ub)
        if redo_nodes.size:
            work = _copy_list(self.Lb)
            offR = offsets(np.where(compute & ~affected, Lsz, 0))
            _views(empty_small_pages(int(offR[-1])), offR, redo_nodes, work)
        else:
            work = self.Lb
        order = np.flatnonzero(compute).astype(np.int64)
        t0 = time.perf_counter()
        self._transients = [self._run(order, compute, keep, work, bid=self._new_buffers(1), parallel=True)]
        self.phase_seconds = {"partial": time.perf_counter() - t0}
        # new blocks of this factor (the rest is shared with ``old``) and the work columns
        self.update_bytes = 8 * int(offL[-1] + offU[-1] + (offR[-1] if redo_nodes.size else 0))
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
        return SupernodalFactor(free, tree=self.tree, keep_cells=self.keep_cells, stencil=self.stencil, tile=self.tile,
                                moves=moves, level=self.level if level is None else level,
                                dlut=self.dlut if dlut is None else dlut, _reuse=(self, aff))

    # ------------------------------------------------------------------ info
    @property
    def exact(self) -> bool:
        """True when every factor entry is proven exact (see the module docstring)."""
        return self.tiny == 0

    @property
    def stats(self) -> dict[str, int | float]:
        """What the factorization did: extended-range work (lossy tiles, suspicious
        entries recomputed exactly, exceptions), the tiled fronts and how many of them
        shared their tiles between two threads, and the wall seconds of the threads'
        subtrees and of the top fronts after them (a full factorization)."""
        out: dict[str, int | float] = {
            "lossy_tiles": int(self.ext_stats[0]), "recomputed": int(self.ext_stats[1]),
            "exceptions": int(self.ext_stats[2]), "tiled_fronts": int(self.tiled.sum()),
            "shared_fronts": int(self.shared_fronts)}
        out.update({f"{k}_s": round(v, 3) for k, v in self.phase_seconds.items()})
        return out

    @property
    def nnz(self) -> int:
        """Stored factor entries (dense fronts: explicit zeros included)."""
        return int(self.L_off[-1])

    @property
    def update_entries(self) -> int:
        """Entries of the kept update matrices (for partial refactorization)."""
        return int((np.diff(self.ring_ptr) ** 2)[self.keep].sum())

    def _index_nbytes(self) -> int:
        arrays = (self.L_off, self.node_ptr, self.cells, self.ring_ptr, self.ring,
                  self.child_ptr, self.child, self.sub, self.cpos, self.rpos, self.perm, self.iperm, self.node_of,
                  self.has_u, self.keep, self.tiny_node, self.tree.box, self.tree.kind, self.tree.line,
                  self.tree.parent, self.moves, self.level, self.dlut, self.tile_ptr, self.tbs, self.ntk,
                  self.EL_off, self.EU_off, self.EL, self.EU, self.isext, self.xbuf, self.xs, self.xn, self.xu,
                  self.uflow, self.ext_stats, self.tiled)
        return int(sum(a.nbytes for a in arrays))

    @property
    def exception_bytes(self) -> int:
        """Memory of the exception buffers (extended fronts' values below their tiles' range)."""
        return int(sum(a.nbytes for a in self.KB) + sum(a.nbytes for a in self.MB) + sum(a.nbytes for a in self.EB))

    @property
    def kept_bytes(self) -> int:
        """Memory of the kept update matrices (partial refactorization)."""
        return 8 * self.update_entries

    @property
    def nbytes(self) -> int:
        """Memory of the factor, kept update matrices, exceptions and index arrays.

        A factor made by :meth:`updated` shares its unaffected blocks with the
        one it came from; they are counted in both.
        """
        return self._index_nbytes() + self.exception_bytes + 8 * self.nnz + self.kept_bytes

    @classmethod
    def estimate(cls, free: np.ndarray, *, moves: np.ndarray | None = None, keep_cells: "int | Sequence[int]" = 6000,
                 threads: int = 2, tile: int | None = None) -> "FactorEstimate | dict[int, FactorEstimate]":
        """The memory of ``SupernodalFactor(free, moves=moves, keep_cells=...)`` before
        anything large is allocated: the nested-dissection tree and the symbolic
        analysis only (about 100 bytes per cell, released on return).

        ``keep_cells`` may be a sequence: one estimate per threshold (a dict), from
        one symbolic pass.  The figures are the factor's own arrays, computed from
        the same plan the factorization follows (:mod:`._memory`); exceptions (a few
        kB) are not included.  A 1-2 cell maze in ``Planner(mode="auto")`` may end
        on the scalar log-domain factor instead, which is smaller there.
        """
        from .operator import move_mask

        free = np.ascontiguousarray(free, dtype=np.bool_)
        h, w = free.shape
        moves = move_mask(free) if moves is None else np.ascontiguousarray(moves, dtype=np.uint8)
        tree = nd_tree(free, cls.LEAF, keep_empty=True)
        node_ptr, cells, ring_ptr, ring, child_ptr, child, sub, L_off, cpos = _symbolic(
            free, moves, tree.box, tree.kind, tree.line, tree.parent)
        tile_ptr, tbs, ntk = _tiles(node_ptr, cells, ring_ptr, ring, w, int(tile or cls.TILE), cls.JUMP)
        nn = len(tree.kind)
        n = int(node_ptr[-1])
        b = np.diff(ring_ptr)
        b2 = b.astype(np.int64) ** 2
        nt = np.diff(tile_ptr)
        nr = nt - ntk
        has_u = (b > 0) & (sub > 0)
        index = index_bytes(h, w, n, nn, len(ring), len(child), int(tile_ptr[-1]), int((nt * ntk).sum()),
                            int((nr * nr).sum()))
        factor = 8 * int(L_off[-1]) + index + 64 * 24 * (threads + 2)
        Lsz = np.diff(L_off)
        k = np.diff(node_ptr)
        mx = int(max(k.max(initial=1), b.max(initial=1)))
        solve = 8 * (nn + 1) + 8 * 6 * mx + 32 * n
        single = int(_stack_need(np.arange(nn, dtype=np.int64), ring_ptr, child_ptr, child, has_u,
                                 has_u & (sub >= np.iinfo(np.int64).max), np.ones(nn, dtype=np.bool_)))
        out: dict[int, FactorEstimate] = {}
        choices = [int(keep_cells)] if isinstance(keep_cells, (int, np.integer)) else [int(x) for x in keep_cells]
        for kc in choices:
            p = plan(tree.parent, child_ptr, child, node_ptr, ring_ptr, has_u, has_u & (sub >= kc), threads)
            transient, one = transient_bytes(p, h * w)
            path = int(_update_path_entries(tree.parent, child_ptr, child, Lsz, b2, has_u, p.keep))
            upd = index + 8 * path + 8 * (min(single, int(sum(p.stacks))) + max(p.scratch) + h * w)
            out[kc] = FactorEstimate(keep_cells=kc, free_cells=n, factor=factor, kept_updates=8 * int(b2[p.keep].sum()),
                                     transient=transient + _CTOR_TEMP * h * w, update_peak=upd + _CTOR_TEMP * h * w,
                                     solve=solve, seconds=float(p.seconds.sum()))
        return out[choices[0]] if isinstance(keep_cells, (int, np.integer)) else out

    def entries(self) -> np.ndarray:
        """All factor blocks concatenated (node order; for tests and comparisons)."""
        return _flatten(self.Lb, self.L_off)

    def _tl(self) -> tuple[np.ndarray, ...]:
        return (self.tile_ptr, self.tbs, self.ntk, self.EL, self.EL_off, self.EU, self.EU_off, self.isext)

    def _xc(self) -> tuple[object, ...]:
        return (self.xbuf, self.xs, self.xn, self.xu, self.KB, self.MB, self.EB)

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
                                     self.tree.parent, self.Lb, Xm, Xe, path, yP, yR, self._tl(), self._xc())
        self.redone_forward = redone
        return path, npath

    def solve_into(self, sources: Sequence[int], pos: np.ndarray, logmu_flat: np.ndarray,
                   posu: np.ndarray, u_flat: np.ndarray,
                   out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[str, np.ndarray, np.ndarray]:
        """As :meth:`~.factor.Factorization.solve_into` (sources are free-cell indices).

        ``out``: float64 and int64 buffers of at least :attr:`n` entries for the
        returned mantissas and exponents (overwritten; one solve at a time each),
        instead of new arrays.
        """
        src = np.unique(np.asarray(sources, dtype=np.int64))
        if src.size == 0:
            raise ValueError("at least one source is required")
        if src.min() < 0 or src.max() >= self.n:
            raise ValueError(f"source index out of range 0..{self.n - 1}")
        ps = self.iperm[src]
        _, yP, yR, mR, eR, mP, eP, cells_buf, log_buf = self._work()
        # position-indexed vectors: mantissa and binary exponent
        if out is not None and len(out[0]) >= self.n and len(out[1]) >= self.n:
            Xm, Xe = out[0][:self.n], out[1][:self.n]
            Xm[:] = 0.0
            Xe[:] = _ZE
        else:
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
        self.redone = self._backward(Xm, Xe)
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

    def _backward(self, Xm: np.ndarray, Xe: np.ndarray) -> int:
        """The back substitution; on large maps the two halves of the tree below the top
        fronts run at once, the second on a pool thread with its own scratch."""
        nn = len(self.node_ptr) - 1
        args = (self.node_ptr, self.ring_ptr, self.rpos, self.Lb, Xm, Xe)

        def run(lo: int, hi: int) -> int:
            yP, yR, mR, eR, mP, eP = self._work()[1:7]
            return int(_backward_pos(*args, yP, yR, mR, eR, mP, eP, self._tl(), self._xc(), lo, hi))

        if self.n < self.PARALLEL_SOLVE or self.threads < 2:
            return run(0, nn)
        if self._split is None:
            self._split = tuple(int(v) for v in _solve_split(self.tree.parent, self.child_ptr, self.child,
                                                             self.L_off))
        top, mid = self._split
        redone = run(top, nn)
        if mid <= 0:
            return redone + run(0, top)
        fut = _solve_pool().submit(run, mid, top)
        try:
            redone += run(0, mid)
        finally:
            redone += fut.result()
        return redone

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
            Lb = _plain_blocks(self.Lb, self.node_ptr, self.ring_ptr, self._tl()) if self.isext.any() else self.Lb
            _solve_plain(self.node_ptr, self.ring_ptr, self.rpos, Lb, x, self._work()[2])
        out = np.empty(self.n)
        out[self.perm] = x
        return out


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _solve_pool() -> ThreadPoolExecutor:
    """The pool threads that take the second half of large back substitutions (one per
    concurrent solve of the process at most: a solve waits for its half)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=4, thread_name_prefix="mu-solve")
        return _POOL


@njit(cache=True, nogil=True)
def _remap(old, old_off, new_off):
    """Per-node arrays laid out by ``new_off``, copied from ``old`` where a node's size is unchanged."""
    out = np.zeros(new_off[-1], dtype=old.dtype)
    for j in range(len(new_off) - 1):
        n = new_off[j + 1] - new_off[j]
        if n == old_off[j + 1] - old_off[j]:
            out[new_off[j]:new_off[j + 1]] = old[old_off[j]:old_off[j + 1]]
    return out


def _offsets(sizes: np.ndarray) -> np.ndarray:
    off = np.zeros(len(sizes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=off[1:])
    return off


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


__all__ = ["SupernodalFactor", "TreeOutgrown", "ExtendedBudgetExceeded", "TINY"]

