"""BLAS thread count while the supernodal factor runs: single-threaded process-wide until
the last factorizing thread leaves (scipy's OpenBLAS keeps one count for the process)."""

from __future__ import annotations

import threading

import pytest

from mu_service.planner._blas import _blas_threads, _SingleThreadedBlas


def test_blas_stays_single_threaded_until_the_last_factorizing_thread_leaves():
    before = _blas_threads(3)
    if before == 0:
        pytest.skip("no settable OpenBLAS thread count here")
    seen: list[int] = []
    t = threading.Thread(target=lambda: seen.append(_blas_threads(3)))
    t.start()
    t.join()
    if seen != [3]:
        _blas_threads(before)
        pytest.skip("this OpenBLAS keeps a thread count per thread: nothing shared to guard")
    # one process-wide count: a factorizing thread that leaves first must not hand the
    # other one's fronts to OpenBLAS's own threads (no flush-to-zero, flags unseen there)
    inside, leave = threading.Event(), threading.Event()

    def other() -> None:
        with _SingleThreadedBlas():
            inside.set()
            leave.wait(30)

    t = threading.Thread(target=other)
    with _SingleThreadedBlas():
        assert _blas_threads(1) == 1
        t.start()
        assert inside.wait(30)
    try:
        assert _blas_threads(1) == 1  # the other thread is still factorizing
    finally:
        leave.set()
        t.join()
    assert _blas_threads(before) == 3  # restored by the last one out
