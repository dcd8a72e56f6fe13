"""Both cores on one front: the tiled factorization of a large top front with its
work shared between the calling thread and one helper thread.

After the subtrees (which the threads take one each), the top fronts of the tree run
one at a time (at 2048² random about a fifth of the factorization's wall time).  A
tiled front (:mod:`._extended`) is assembled and then factorized tile column by tile
column; these phases are bags of independent tiles, shared by tile index:

* assembly: the children's exponents and mantissas and the zeroing of the new blocks
  (their first touch: page faults are a large part of it), by parent tile column;
* per tile column K: the ``dtrsm`` of the tiles below the diagonal, their row and
  column information, and the trailing ``dsyrk``/``dgemm`` updates, by tile (pair).

Every destination tile is written by one thread only, with the same operations in the
same order as in one thread (each entry's terms are added in the same order), so the
factor is bitwise the same.  Each thread has flush-to-zero on and tests its own
underflow flag around each of its tile operations (the flags are per thread); BLAS is
single-threaded process-wide meanwhile (:class:`._blas._SingleThreadedBlas`).  The
helper's statistics go to its own counters, added at the end.  The diagonal tile, the
exact recomputation of suspicious entries and the exceptions' bookkeeping (their keys
must stay sorted) stay on the calling thread, between the shared phases.

On a 16-core server the same scheme takes 16 shares of each bag (a front of 40 tile
columns has ~800 tile updates in its first column, ~nt²/2 per column), the subtrees
below the top fronts being 16 independent tasks; see ``bench/results/scale.md``.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import numpy as np

from ._blas import _FlushSubnormals
from ._extended import (_asm_child_exponents, _asm_child_mantissas, _asm_operator, _asm_own_exponents, _asm_zero,
                        _ext_colinfo, _ext_context, _ext_diag, _ext_finish, _ext_resolve_col, _ext_trsm, _ext_update)
from ._fronts import _node_close_ext, _node_open, _node_push


#: shares of each bag: the calling thread's and the helper's
NPARTS = 2


def _init_helper() -> None:
    _FlushSubnormals().__enter__()  # for this helper thread's lifetime (BLAS: single-threaded in _run)


class Helper:
    """One helper thread: ``both(fn)`` runs ``fn(1)`` there and ``fn(0)`` here."""

    def __init__(self) -> None:
        self.pool = ThreadPoolExecutor(max_workers=1, initializer=_init_helper)

    def both(self, fn: Callable[[int], None]) -> None:
        fut = self.pool.submit(fn, 1)
        try:
            fn(0)
        finally:
            fut.result()

    def close(self) -> None:
        self.pool.shutdown(wait=True)


def tiled_front(j: int, Ls: np.ndarray, sym: tuple, op: tuple, Ub: Any, stack: np.ndarray, scratch: np.ndarray,
                where: np.ndarray, coff: np.ndarray, tl: tuple, xc: tuple, bid: int, xcount: np.ndarray,
                blas: tuple, fe: tuple, stats: np.ndarray, sp: int, helper: Helper, demote: bool) -> tuple[int, int]:
    """Front j by tiles on two threads; returns (-1 or a failed position, stack height)."""
    node_ptr, cells, cpos, ring_ptr = sym[:4]
    tile_ptr, tbs, ntks, EL, EL_off, EU, EU_off, isext = tl
    xbuf, xs, xn, xu = xc[:4]
    k = int(node_ptr[j + 1] - node_ptr[j])
    b = int(ring_ptr[j + 1] - ring_ptr[j])
    F22, _, sp = _node_open(j, sym, Ub, stack, scratch, where, coff, isext, sp)
    nt = int(tile_ptr[j + 1] - tile_ptr[j])
    o = int(tile_ptr[j] + j)
    ntk = int(ntks[j])
    F = _ext_context(j, k, b, k + b, Ls, F22, tbs[o:o + nt + 1], nt, ntk, coff, where)
    V = (sym, op, Ub, stack, tl, xc)
    _asm_own_exponents(F, V)
    helper.both(lambda part: _asm_child_exponents(F, V, part, NPARTS))
    helper.both(lambda part: _asm_zero(F, part, NPARTS))
    _asm_operator(F, V)
    helper.both(lambda part: _asm_child_mantissas(F, V, part, NPARTS))
    X = (np.empty(16, dtype=np.int64), np.empty(16), np.empty(16, dtype=np.int64), 0)
    other = np.zeros_like(stats)  # the helper's counters
    for K in range(ntk):
        X, bad = _ext_diag(K, F, V, X, blas, fe, stats)
        if bad >= 0:
            return int(bad), sp
        helper.both(lambda part, K=K: _ext_trsm(K, part, NPARTS, F, blas, fe))
        X = _ext_resolve_col(K, F, V, X, fe, stats)
        Xc = X
        helper.both(lambda part, K=K: _ext_colinfo(K, part, NPARTS, F, Xc))
        helper.both(lambda part, K=K: _ext_update(K, part, NPARTS, F, blas, fe, stats if part == 0 else other))
    X = _ext_finish(F, V, X, fe, stats)
    stats += other
    isext[j] = False
    xbuf[j] = bid
    xs[j] = xcount[bid]
    xn[j] = 0
    xu[j] = 0
    _node_close_ext(j, F, X[0], X[1], X[2], X[3], tl, xc, bid, xcount, demote)
    if not isext[j]:
        EL[EL_off[j]:EL_off[j + 1]] = 0
        EU[EU_off[j]:EU_off[j + 1]] = 0
    return -1, int(_node_push(j, F22, sym, stack, sp))


__all__ = ["Helper", "tiled_front"]
