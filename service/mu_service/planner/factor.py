"""One factorization of the μ-planner operator, serving every goal exactly.

``A = L D L^T`` (after a nested-dissection permutation) is computed once per map.
The factor is first computed in double precision.  On maps with long narrow
corridors the fill entries of ``L`` fall below the double range (transfer
probabilities through a corridor decay like exp(-2 * length)); when any entry
of the double factor is below :data:`TINY` the factor is recomputed in the log
domain, where every off-diagonal is accumulated with log-add-exp and no
relative accuracy is lost (see :mod:`._kernels`).  A double factor is kept
as double entries (its solves use an extended-exponent back substitution); a
log-domain factor is kept as ``log|L|``.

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

#: A plain double solve is accepted only if no value falls below this.
TINY_SOLVE = 1e-290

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
        if kind == "log":
            run(True, (0.5 if mode == "auto" else 0.0, 1.0))
        if progress is not None:
            progress(1.0)
        self.kind = kind
        self.nnz = nnz
        # subtree sizes of the elimination forest: one tree per connected
        # component, so the root's size is the component's size
        size = np.ones(n, dtype=np.int64)
        for k in range(n):
            if parent[k] >= 0:
                size[parent[k]] += size[k]
        self.subtree = size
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
        m = K.forward_log(self.Lp, self.Li, self.Lx, self.parent, g, y, touched, self.kind == "log")
        idx = touched[:m].copy()
        return idx, y[idx].copy()

    def _solve_double_fast(self, ps: np.ndarray, pos: np.ndarray, logmu_flat: np.ndarray,
                           u_flat: np.ndarray) -> bool:
        """Plain double solve, accepted only when provably exact.

        All terms are non-negative, so double arithmetic is relatively accurate
        as long as nothing approaches underflow: the solve is accepted when
        every unknown of the goals' components is positive and none is below
        :data:`TINY_SOLVE`.  Otherwise the caller runs the extended-exponent
        solve.  Returns True when accepted.
        """
        y, touched = self._work()
        n = self.n
        fw = []
        roots = set()
        for g in ps:
            yy = np.zeros(n)
            m = K.forward_double(self.Lp, self.Li, self.Lx, self.parent, int(g), yy, touched)
            idx = touched[:m].copy()
            vals = yy[idx]
            if np.any((vals > 0) & (vals < TINY_SOLVE)):
                return False
            fw.append((idx, vals))
            roots.add(int(idx[-1]))
        expected = int(sum(self.subtree[r] for r in roots))
        x = np.zeros(n)
        if len(ps) == 1:
            idx, vals = fw[0]
            x[idx] = vals / self.D[idx]
        else:
            mg = len(ps)
            X = np.zeros((mg, mg))
            dense = []
            for idx, vals in fw:
                v = np.zeros(n)
                v[idx] = vals / np.sqrt(self.D[idx])
                dense.append((idx, v))
            for a in range(mg):
                ia, va = dense[a]
                for b in range(a, mg):
                    ib, vb = dense[b]
                    common = ia if len(ia) <= len(ib) else ib
                    X[a, b] = X[b, a] = float(np.dot(va[common], vb[common]))
            c = np.maximum(np.linalg.solve(X, np.ones(mg)), 0.0)
            for a in range(mg):
                idx, vals = fw[a]
                x[idx] += c[a] * vals / self.D[idx]
        small = K.backward_double(self.Lp, self.Li, self.Lx, x, TINY_SOLVE)
        if small or K.count_positive(x) != expected:
            return False
        xg = float(x[ps[0]]) if len(ps) == 1 else 1.0
        K.output_double(x, xg, pos, logmu_flat, u_flat)
        if len(ps) > 1:
            logmu_flat[pos[ps]] = 0.0
            u_flat[pos[ps]] = 1.0
        return True

    def solve_log_sources(self, sources: Sequence[int]) -> np.ndarray:
        """``log u`` over the unknowns (original order) for a set of source rows.

        ``u`` is the solution of ``A u = f`` with ``f >= 0`` supported on
        ``sources`` and chosen so that ``u = 1`` at every source: the harmonic
        measure of the goal set.  Returns an (n,) array, -inf where u = 0.
        """
        logmu = np.empty(self.n)
        u = np.empty(self.n)
        self.solve_into(sources, self.iperm_pos_identity(), logmu, u)
        return logmu

    def iperm_pos_identity(self) -> np.ndarray:
        p = getattr(self, "_pos_id", None)
        if p is None:
            p = self.perm.copy()  # permuted unknown k -> original unknown perm[k]
            self._pos_id = p
        return p

    def solve_into(self, sources: Sequence[int], pos: np.ndarray, logmu_flat: np.ndarray,
                   u_flat: np.ndarray) -> None:
        """Solve for the harmonic measure of ``sources`` and scatter it.

        ``pos[k]`` is where the k-th *permuted* unknown goes in the flat output
        arrays ``logmu_flat`` (log u) and ``u_flat`` (u, underflowing to 0).
        Positions not in ``pos`` are left untouched.
        """
        src = np.unique(np.asarray(sources, dtype=np.int64))
        if src.size == 0:
            raise ValueError("at least one source is required")
        if src.min() < 0 or src.max() >= self.n:
            raise ValueError(f"source index out of range 0..{self.n - 1}")
        ps = self.iperm[src]
        if self.kind == "double" and self._solve_double_fast(ps, pos, logmu_flat, u_flat):
            return
        fw = [self._forward(int(g)) for g in ps]
        x = np.full(self.n, -np.inf)
        if len(ps) == 1:
            idx, vals = fw[0]
            x[idx] = vals - self.logD[idx]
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
                    sm = tmax + np.log(np.sum(np.exp(t - tmax))) if np.isfinite(tmax) else -np.inf
                    X[a, b] = X[b, a] = sm
            c = np.linalg.solve(np.exp(X), np.ones(m))
            c = np.maximum(c, 0.0)
            with np.errstate(divide="ignore"):
                logc = np.log(c)
            for a in range(m):
                idx, vals = fw[a]
                if logc[a] == -np.inf:
                    continue
                x[idx] = np.logaddexp(x[idx], vals - self.logD[idx] + logc[a])
        if self.kind == "log":
            K.backward_log(self.Lp, self.Li, self.Lx, x)
            lg = float(x[ps[0]]) if len(ps) == 1 else 0.0
            K.output_log(x, lg, pos, logmu_flat, u_flat)
        else:
            mant = np.zeros(self.n)
            expo = np.full(self.n, K._ZERO_EXP, dtype=np.int64)
            sup = np.flatnonzero(np.isfinite(x))
            sm_, se_ = np.empty(len(sup)), np.empty(len(sup), dtype=np.int64)
            K.log_to_ext(x[sup], sm_, se_)
            mant[sup] = sm_
            expo[sup] = se_
            K.backward_ext(self.Lp, self.Li, self.Lx, mant, expo, K.POW2NEG)
            if len(ps) == 1:
                mg, eg = float(mant[ps[0]]), int(expo[ps[0]])
            else:
                mg, eg = 1.0, 0
            K.output_ext(mant, expo, mg, eg, pos, logmu_flat, u_flat)
        if len(ps) > 1:
            logmu_flat[pos[ps]] = 0.0
            u_flat[pos[ps]] = 1.0

    def solve_double(self, b: np.ndarray) -> np.ndarray:
        """Plain double-precision ``A^-1 b`` with the same factor (comparison only)."""
        bp = np.asarray(b, dtype=np.float64)[self.perm].copy()
        Lx = -np.exp(self.Lx) if self.kind == "log" else self.Lx
        K.solve_double(self.Lp, self.Li, Lx, self.D, bp)
        return bp[self.iperm]


__all__ = ["Factorization", "FactorizationError", "TINY"]
