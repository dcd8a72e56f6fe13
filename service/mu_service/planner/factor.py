"""One factorization of the μ-planner operator, serving every goal exactly.

``A = L D L^T`` (after a nested-dissection permutation) is computed once per map.
The factor is first computed in double precision.  On maps with long narrow
corridors the fill entries of ``L`` fall below the double range (transfer
probabilities through a corridor decay like exp(-2 * length)); when any entry
of the double factor is below :data:`TINY` the factor is recomputed in the log
domain, where every off-diagonal is accumulated with log-add-exp and no
relative accuracy is lost (see :mod:`._kernels`).  Either way the factor is
stored as ``log|L|`` plus ``D``.

Solves run entirely in the log domain: for a non-negative right-hand side,
forward and back substitution on an M-matrix factor only add non-negative
terms, so ``log x`` keeps full relative accuracy at any magnitude.
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from . import _kernels as K

#: Double-precision factor entries below this magnitude trigger the log-domain
#: factorization: anything smaller may have lost relative accuracy to underflow
#: somewhere in its accumulation.
TINY = 1e-280

Progress = Callable[[float], None]


class FactorizationError(RuntimeError):
    pass


class Factorization:
    """``P A P^T = L D L^T`` of a symmetric M-matrix, solved in the log domain.

    Parameters
    ----------
    A:
        Symmetric sparse matrix with positive diagonal and non-positive
        off-diagonals, nonsingular (an M-matrix).
    perm:
        Elimination order: ``perm[k]`` is the row of ``A`` eliminated k-th.
    mode:
        ``"auto"`` (double, falling back to log when entries underflow),
        ``"double"`` or ``"log"``.
    progress:
        Optional callable receiving the completed fraction in [0, 1].
    """

    def __init__(
        self,
        A: sp.spmatrix,
        perm: np.ndarray,
        *,
        mode: str = "auto",
        progress: Progress | None = None,
    ) -> None:
        if mode not in ("auto", "double", "log"):
            raise ValueError(f"mode must be 'auto', 'double' or 'log', got {mode!r}")
        t0 = time.perf_counter()
        A = sp.csc_matrix(A)
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"A must be square, got shape {A.shape}")
        perm = np.asarray(perm, dtype=np.int64)
        if perm.shape != (n,) or not np.array_equal(np.sort(perm), np.arange(n)):
            raise ValueError("perm must be a permutation of range(n)")
        self.n = n
        self.perm = perm
        self.iperm = np.empty(n, dtype=np.int64)
        self.iperm[perm] = np.arange(n)
        C = A[perm][:, perm].tocsc()
        C.sort_indices()
        Ap = C.indptr.astype(np.int64)
        Ai = C.indices.astype(np.int64)
        Ax = C.data.astype(np.float64)

        parent = np.empty(n, dtype=np.int64)
        lnz = np.empty(n, dtype=np.int64)
        flag = np.empty(n, dtype=np.int64)
        K.ldl_symbolic(n, Ap, Ai, parent, lnz, flag)
        Lp = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(lnz, out=Lp[1:])
        nnz = int(Lp[-1])
        self.parent = parent
        self.Lp = Lp
        self.Li = np.empty(nnz, dtype=np.int64)
        self.Lx = np.empty(nnz, dtype=np.float64)
        self.D = np.empty(n, dtype=np.float64)
        self.logD = np.empty(n, dtype=np.float64)
        Y = np.empty(n, dtype=np.float64)
        pattern = np.empty(n, dtype=np.int64)

        def run(kernel_log: bool, share: tuple[float, float]) -> None:
            flag[:] = -1
            lnz[:] = 0
            if kernel_log:
                Y[:] = -np.inf
            else:
                Y[:] = 0.0
            chunk = max(1, n // 50)
            for k0 in range(0, n, chunk):
                k1 = min(n, k0 + chunk)
                if kernel_log:
                    bad = K.ldl_numeric_log(k0, k1, Ap, Ai, Ax, Lp, parent, lnz,
                                            self.Li, self.Lx, self.D, self.logD, Y, pattern, flag)
                else:
                    bad = K.ldl_numeric_double(k0, k1, Ap, Ai, Ax, Lp, parent, lnz,
                                               self.Li, self.Lx, self.D, Y, pattern, flag)
                if bad >= 0:
                    raise FactorizationError(
                        f"non-positive pivot {self.D[bad]!r} at elimination step {bad}: "
                        "the operator is not a nonsingular M-matrix"
                    )
                if progress is not None:
                    progress(share[0] + (share[1] - share[0]) * k1 / n)

        kind = mode
        if mode in ("auto", "double"):
            run(False, (0.0, 0.5 if mode == "auto" else 1.0))
            absmin = float(np.min(-self.Lx)) if nnz else 1.0
            if mode == "auto" and not absmin >= TINY:
                kind = "log"
            else:
                kind = "double"
                np.log(self.D, out=self.logD)
                K.log_abs(self.Lx, self.Lx)
        if kind == "log":
            run(True, (0.5 if mode == "auto" else 0.0, 1.0))
        if progress is not None:
            progress(1.0)
        self.kind = kind
        self.nnz = nnz
        self.seconds = time.perf_counter() - t0
        self._local = threading.local()

    # ------------------------------------------------------------------ info
    @property
    def nbytes(self) -> int:
        return int(self.Lp.nbytes + self.Li.nbytes + self.Lx.nbytes + self.D.nbytes
                   + self.logD.nbytes + self.parent.nbytes + self.perm.nbytes + self.iperm.nbytes)

    def _work(self) -> tuple[np.ndarray, np.ndarray]:
        w = getattr(self._local, "work", None)
        if w is None:
            w = (np.empty(self.n, dtype=np.float64), np.empty(self.n, dtype=np.int64))
            self._local.work = w
        return w

    # ----------------------------------------------------------------- solves
    def _forward(self, g: int) -> tuple[np.ndarray, np.ndarray]:
        """log of ``L^-1 e_g`` on its support: (indices, values), permuted order."""
        y, touched = self._work()
        y[:] = -np.inf
        m = K.forward_log(self.Lp, self.Li, self.Lx, self.parent, g, y, touched)
        idx = touched[:m].copy()
        return idx, y[idx].copy()

    def solve_log_sources(self, sources: Sequence[int]) -> np.ndarray:
        """``log u`` over the unknowns (original order) for a set of source rows.

        ``u`` is the solution of ``A u = f`` with ``f >= 0`` supported on
        ``sources`` and chosen so that ``u = 1`` at every source: the harmonic
        measure of the goal set.  Returns an (n,) array, -inf where u = 0.
        """
        src = np.unique(np.asarray(sources, dtype=np.int64))
        if src.size == 0:
            raise ValueError("at least one source is required")
        if src.min() < 0 or src.max() >= self.n:
            raise ValueError(f"source index out of range 0..{self.n - 1}")
        ps = self.iperm[src]
        fw = [self._forward(int(g)) for g in ps]
        x = np.full(self.n, -np.inf)
        if len(ps) == 1:
            idx, vals = fw[0]
            x[idx] = vals - self.logD[idx]
            K.backward_log(self.Lp, self.Li, self.Lx, x)
            x -= x[ps[0]]
        else:
            m = len(ps)
            # X_GG = Y^T D^-1 Y on the sparse etree paths (log domain); entries are
            # bounded by the diagonal (Green's function), so exp() is safe.
            X = np.empty((m, m))
            dense = []
            for idx, vals in fw:
                v = np.full(self.n, -np.inf)
                v[idx] = vals - 0.5 * self.logD[idx]
                dense.append((idx, v))
            for a in range(m):
                ia, va = dense[a]
                for b in range(a, m):
                    ib, vb = dense[b]
                    common = ia if len(ia) <= len(ib) else ib
                    t = va[common] + vb[common]
                    tmax = np.max(t)
                    s = tmax + np.log(np.sum(np.exp(t - tmax))) if np.isfinite(tmax) else -np.inf
                    X[a, b] = X[b, a] = s
            Xd = np.exp(X)
            c = np.linalg.solve(Xd, np.ones(m))
            c = np.maximum(c, 0.0)
            with np.errstate(divide="ignore"):
                logc = np.log(c)
            for a in range(m):
                idx, vals = fw[a]
                if logc[a] == -np.inf:
                    continue
                t = vals - self.logD[idx] + logc[a]
                x[idx] = np.logaddexp(x[idx], t)
            K.backward_log(self.Lp, self.Li, self.Lx, x)
            x[ps] = 0.0
        return x[self.iperm]

    def solve_double(self, b: np.ndarray) -> np.ndarray:
        """Plain double-precision ``A^-1 b`` with the same factor (comparison only)."""
        bp = np.asarray(b, dtype=np.float64)[self.perm].copy()
        Lx = -np.exp(self.Lx)
        K.solve_double(self.Lp, self.Li, Lx, self.D, bp)
        return bp[self.iperm]


__all__ = ["Factorization", "FactorizationError", "TINY"]
