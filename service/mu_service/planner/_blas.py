"""BLAS/LAPACK for the supernodal factor: scipy's function pointers, the calling
thread's BLAS thread count, flush-to-zero and the floating-point status flags.

The kernels call ``dpotrf``/``dtrsm``/``dsyrk``/``dgemm`` through the function
pointers of ``scipy.linalg.cython_lapack``/``cython_blas`` passed as arguments
(so they stay cacheable), single-threaded in the calling thread: the sticky
underflow flag (``fetestexcept(FE_UNDERFLOW)``) of that thread then covers every
operation of a front, which is what makes the extended-range factor's
no-loss proof possible (see :mod:`._fronts`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import glob
import os
import platform
import threading
from typing import Callable

from numba.extending import get_cython_function_address

_vp = ctypes.c_void_p


def _fn(module: str, name: str, nargs: int):  # type: ignore[no-untyped-def]
    return ctypes.CFUNCTYPE(None, *([_vp] * nargs))(get_cython_function_address(module, name))


_DPOTRF = _fn("scipy.linalg.cython_lapack", "dpotrf", 5)
_DTRSM = _fn("scipy.linalg.cython_blas", "dtrsm", 11)
_DSYRK = _fn("scipy.linalg.cython_blas", "dsyrk", 10)
_DGEMM = _fn("scipy.linalg.cython_blas", "dgemm", 13)


def _fe_functions() -> tuple[object, object, int]:
    """``feclearexcept``, ``fetestexcept`` (C99, the calling thread's sticky status
    flags) and this platform's ``FE_UNDERFLOW``; (None, None, 0) when unknown."""
    under = {"x86_64": 0x10, "AMD64": 0x10, "aarch64": 0x08, "arm64": 0x08}.get(platform.machine(), 0)
    try:
        libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
        proto = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int)
        clear = proto(ctypes.cast(libm.feclearexcept, _vp).value)
        test = proto(ctypes.cast(libm.fetestexcept, _vp).value)
    except (OSError, AttributeError):  # pragma: no cover
        return None, None, 0
    return clear, test, under


_FE_CLEAR, _FE_TEST, FE_UNDERFLOW = _fe_functions()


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
    """Set the BLAS thread count; returns the previous one (0: unknown).

    Despite its name, ``openblas_set_num_threads_local`` sets one process-wide count
    in scipy's OpenBLAS build (measured: a count set in one thread is what another
    thread reads back).  Use :class:`_SingleThreadedBlas` rather than a bare
    set/restore pair: two factorizing threads each restoring "their" previous count
    left the other one's remaining fronts on OpenBLAS's own threads.
    """
    if _SET_LOCAL_THREADS is not None:
        return int(_SET_LOCAL_THREADS(n))
    return 0  # pragma: no cover


class _SingleThreadedBlas:
    """BLAS single-threaded while any thread of the process is inside (re-entrant,
    counted): the count is set to 1 by the first to enter and restored by the last
    to leave.

    Fronts are small and many; OpenBLAS's own threads only add contention, so the
    factorization runs BLAS single-threaded and parallelizes over subtrees and
    tiles itself.  It is also what the extended-range factor's no-loss proof needs:
    an underflow inside one of OpenBLAS's own threads raises *that* thread's
    status flag, which the calling thread's ``fetestexcept`` never sees, and those
    threads do not flush subnormals to zero either (the same front then rounds
    differently from run to run).
    """

    _lock = threading.Lock()
    _users = 0
    _prev = 0

    def __enter__(self) -> "_SingleThreadedBlas":
        cls = type(self)
        with cls._lock:
            if cls._users == 0:
                cls._prev = _blas_threads(1)
            cls._users += 1
        return self

    def __exit__(self, *exc: object) -> None:
        cls = type(self)
        with cls._lock:
            cls._users -= 1
            if cls._users == 0 and cls._prev > 0:
                _blas_threads(cls._prev)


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


