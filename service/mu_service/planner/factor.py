"""One factorization of the μ-planner operator, serving every goal exactly.

This is the scalar (up-looking, Davis's LDL) factorization: the planner's
log-domain factor and the reference for :mod:`.supernodal`, whose dense-front
double factor the planner uses by default.

``A = L D L^T`` (after a nested-dissection permutation) is computed once per map.
The factor is first computed in double precision.  On maps with long narrow
corridors, and on very large maps, some fill entries of ``L`` fall below the
double range (transfer probabilities decay like exp(-c * distance)).  Such a
factor is flagged inexact; its fields are accepted only when their residual
certificate passes, and otherwise the factor is recomputed in extended
exponent range (the "log" factor): every value carries a mantissa and a binary
exponent, every off-diagonal recurrence adds terms of one sign, and no relative
accuracy is lost (:func:`._kernels.ldl_numeric_ext`; it replaced a log-add-exp
kernel that was 2-6x slower and rounded relative to |log|).  On open maps the
underflowed entries are negligible and the certificate passes; on mazes the
log factor is needed, and cheap, since mazes have little fill.  A double factor
is kept as double entries; a log-domain factor as mantissa and binary exponent
per entry.

Solves run in extended exponent range: for a non-negative right-hand side,
forward and back substitution on an M-matrix factor only add non-negative
terms, so ``x`` as mantissa and binary exponent keeps full relative accuracy at
any magnitude.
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

_NO_X = np.empty((0, 2))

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
        ``"double"`` (``"auto"`` is the same) or ``"log"``.  A double factor
        with entries below :data:`TINY` is not exact by construction
        (:attr:`exact` is False); its fields must be checked by their residual
        certificate, and the caller falls back to a log factor when one fails
        (see :class:`~mu_service.planner.core.Planner`).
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
        self.Li = np.empty(nnz, dtype=np.int32)  # n < 2**31 unknowns
        self.Lx = np.empty(nnz, dtype=np.float64)
        self.D = np.empty(n, dtype=np.float64)
        self.logD = np.empty(n, dtype=np.float64)
        Y = np.empty(n, dtype=np.float64)
        pattern = np.empty(n, dtype=np.int64)

        #: |L| of a log-domain (extended-range) factor is mantissa * 2**exponent
        self.Le = np.empty(nnz if mode == "log" else 0, dtype=np.int32)
        Ye = np.empty(n if mode == "log" else 0, dtype=np.int64)

        def run(kernel_ext: bool, share: tuple[float, float]) -> None:
            flag[:] = -1
            lnz[:] = 0
            Y[:] = 0.0
            chunk = max(1, n // 50)
            for k0 in range(0, n, chunk):
                k1 = min(n, k0 + chunk)
                if kernel_ext:
                    bad = K.ldl_numeric_ext(k0, k1, Ap, Ai, Ax, Lp, parent, lnz, self.Li, self.Lx, self.Le,
                                            self.D, self.logD, Y, Ye, pattern, flag)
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

        if mode in ("auto", "double"):
            kind = "double"
            run(False, (0.0, 1.0))
            np.log(self.D, out=self.logD)
            #: entries that may have lost relative accuracy to underflow
            self.tiny = int(np.count_nonzero(-self.Lx < TINY)) if nnz else 0
        else:
            kind = "log"
            run(True, (0.0, 1.0))
            self.tiny = 0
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
        self._attempts = self._fast_ok = self._fast_fail = 0
        self.seconds = time.perf_counter() - t0
        self._local = threading.local()

    # ------------------------------------------------------------------ info
    @property
    def exact(self) -> bool:
        """True when no factor entry came near underflow: every solve is exact."""
        return self.tiny == 0

    @property
    def nbytes(self) -> int:
        return int(self.Lp.nbytes + self.Li.nbytes + self.Lx.nbytes + self.Le.nbytes + self.D.nbytes
                   + self.logD.nbytes + self.parent.nbytes + self.perm.nbytes + self.iperm.nbytes
                   + self.subtree.nbytes)

    def _work(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        w = getattr(self._local, "work", None)
        if w is None:
            w = (np.empty(self.n, dtype=np.float64), np.empty(self.n, dtype=np.int64),
                 np.zeros(self.n), np.zeros(self.n, dtype=np.int64))
            self._local.work = w
        return w

    # ----------------------------------------------------------------- solves
    def _forward(self, g: int, X: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """log of ``L^-1 e_g`` on its support: (indices, values), permuted order;
        with ``X``, ``D^-1 L^-1 e_g`` goes into its mantissa/exponent rows instead
        (the values returned are then not computed)."""
        y, touched, ym, ye = self._work()
        m = K.forward_log(self.Lp, self.Li, self.Lx, self.Le, self.parent, g, y, touched,
                          self.kind == "log", ym, ye, self.D, _NO_X if X is None else X)
        idx = touched[:m].copy()
        return idx, y[idx].copy()

    def _combine(self, fw: list[tuple[np.ndarray, np.ndarray]], logD: np.ndarray) -> np.ndarray:
        """Weights ``log c`` of the goal sources so that u = 1 on every source.

        ``X_GG = Y^T D^-1 Y`` (the Green's function on the goals) is built on the
        sparse etree paths in the log domain; its entries are bounded by its
        diagonal, so the small dense system is solved in double.  ``c >= 0``
        (the flux out of each goal); round-off negatives are clipped.
        """
        m = len(fw)
        X = np.empty((m, m))
        half = [(idx, vals - 0.5 * logD[idx]) for idx, vals in fw]
        pos = [dict(zip(idx.tolist(), range(len(idx)))) for idx, _ in half]
        for a in range(m):
            ia, va = half[a]
            for b in range(a, m):
                ib, vb = half[b]
                common = np.intersect1d(ia, ib, assume_unique=True)
                if common.size == 0:
                    X[a, b] = X[b, a] = -np.inf
                    continue
                ta = va[[pos[a][k] for k in common.tolist()]]
                tb = vb[[pos[b][k] for k in common.tolist()]]
                t = ta + tb
                tmax = np.max(t)
                X[a, b] = X[b, a] = tmax + np.log(np.sum(np.exp(t - tmax)))
        c = np.maximum(np.linalg.solve(np.exp(X), np.ones(m)), 0.0)
        with np.errstate(divide="ignore"):
            return np.log(c)

    def solve_into(self, sources: Sequence[int], pos: np.ndarray, logmu_flat: np.ndarray,
                   posu: np.ndarray, u_flat: np.ndarray) -> tuple[str, np.ndarray, np.ndarray]:
        """Solve for the harmonic measure of ``sources`` and scatter it.

        ``u`` solves ``A u = f`` with ``f >= 0`` supported on the source rows and
        chosen so that ``u = 1`` at every source.  The k-th *permuted* unknown's
        ``log u`` goes to ``logmu_flat[pos[k]]`` and its ``u`` (underflowing to
        0) to ``u_flat[posu[k]]``.  Returns the method used and u in permuted
        order as mantissa and binary exponent (zero: mantissa 0), unnormalized
        by the goal (the residual certificate only needs ratios).
        """
        src = np.unique(np.asarray(sources, dtype=np.int64))
        if src.size == 0:
            raise ValueError("at least one source is required")
        if src.min() < 0 or src.max() >= self.n:
            raise ValueError(f"source index out of range 0..{self.n - 1}")
        ps = self.iperm[src]
        if self.kind == "double":
            # the plain double solve is tried while it usually succeeds on this
            # map (fields of far goals may leave double range), and now and
            # then otherwise; a failed attempt costs one extra back substitution
            self._attempts += 1
            if self._fast_ok >= self._fast_fail or self._attempts % 16 == 0:
                x = self._solve_double_fast(ps, pos, logmu_flat, posu, u_flat)
                if x is not None:
                    self._fast_ok += 1
                    return "double", x, np.zeros(self.n, dtype=np.int64)
                self._fast_fail += 1
        X = np.empty((self.n, 2))
        if len(ps) == 1:
            X[:, 0] = 0.0
            X[:, 1] = K.ZERO_EXPF
            self._forward(int(ps[0]), X)  # z = D^-1 L^-1 e_g, straight into X
        else:
            fw = [self._forward(int(g)) for g in ps]
            z = np.full(self.n, -np.inf)
            logc = self._combine(fw, self.logD)
            for a in range(len(ps)):
                idx, vals = fw[a]
                if logc[a] != -np.inf:
                    z[idx] = np.logaddexp(z[idx], vals - self.logD[idx] + logc[a])
            K.log_to_x(z, X)
        bx = K.backward_x_ext if self.kind == "log" else K.backward_x_double
        bx(self.Lp, self.Li, self.Lx, self.Le, X, K.POW2NEG)
        if len(ps) == 1:
            mg, eg = float(X[ps[0], 0]), float(X[ps[0], 1])
        else:
            mg, eg = 1.0, 0.0
        K.output_x(X, mg, eg, pos, logmu_flat, posu, u_flat)
        if len(ps) > 1:
            logmu_flat[pos[ps]] = 0.0
            u_flat[posu[ps]] = 1.0
        return "extended", X[:, 0], X[:, 1]

    def _solve_double_fast(self, ps: np.ndarray, pos: np.ndarray, logmu_flat: np.ndarray,
                           posu: np.ndarray, u_flat: np.ndarray) -> np.ndarray | None:
        """Plain double solve, accepted only when provably exact.

        All terms are non-negative, so double arithmetic is relatively accurate
        as long as nothing approaches underflow: the solve is accepted when
        every unknown of the goals' components is positive and none is below
        :data:`TINY_SOLVE`.  Otherwise the caller runs the extended-exponent
        solve.  Returns the solution (permuted order) when accepted, else None.
        """
        touched = self._work()[1]
        n = self.n
        fw = []
        roots = set()
        for g in ps:
            yy = np.zeros(n)
            m = K.forward_double(self.Lp, self.Li, self.Lx, self.parent, int(g), yy, touched)
            idx = touched[:m].copy()
            vals = yy[idx]
            if np.any((vals > 0) & (vals < TINY_SOLVE)):
                return None
            fw.append((idx, vals))
            roots.add(int(idx[-1]))
        expected = int(sum(self.subtree[r] for r in roots))
        x = np.zeros(n)
        if len(ps) == 1:
            idx, vals = fw[0]
            x[idx] = vals / self.D[idx]
        else:
            with np.errstate(divide="ignore"):
                logc = self._combine([(i, np.log(v)) for i, v in fw], self.logD)
            c = np.exp(logc)
            for a in range(len(ps)):
                idx, vals = fw[a]
                x[idx] += c[a] * vals / self.D[idx]
        small = K.backward_double(self.Lp, self.Li, self.Lx, x, TINY_SOLVE)
        if small or K.count_positive(x) != expected:
            return None
        xg = float(x[ps[0]]) if len(ps) == 1 else 1.0
        K.output_double(x, xg, pos, logmu_flat, posu, u_flat)
        if len(ps) > 1:
            logmu_flat[pos[ps]] = 0.0
            u_flat[posu[ps]] = 1.0
        return x

    def solve_log_sources(self, sources: Sequence[int]) -> np.ndarray:
        """``log u`` over the unknowns (original order) for a set of sources."""
        logmu = np.empty(self.n)
        u = np.empty(self.n)
        self.solve_into(sources, self.perm, logmu, self.perm, u)
        return logmu

    def solve_double(self, b: np.ndarray) -> np.ndarray:
        """Plain double-precision ``A^-1 b`` with the same factor (comparison only)."""
        bp = np.asarray(b, dtype=np.float64)[self.perm].copy()
        with np.errstate(under="ignore"):
            Lx = -np.ldexp(self.Lx, self.Le) if self.kind == "log" else self.Lx
        K.solve_double(self.Lp, self.Li, Lx, self.D, bp)
        return bp[self.iperm]


__all__ = ["Factorization", "FactorizationError", "TINY", "TINY_SOLVE"]
