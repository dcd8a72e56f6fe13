"""Zenoh's thread pools, sized for small machines.

Zenoh runs its network, transmit, receive, accept and application work on separate
tokio runtimes of two or more threads each.  On a 2-core host that also runs the
service's planners and the robots' processes, those threads preempt each other:
``bench/service.py`` and ``bench/loadtest.py`` measured 8.4k cached plans/s and a p99
of 7-14 ms at 3,000 plans/s with the default pools, and 11-12k plans/s and a p99 of
about 4-5 ms with every pool handed over to one single-threaded runtime.  The
service and the load test therefore default to that compact runtime
(``--zenoh-threads 1``; ``0`` keeps Zenoh's defaults), applied through Zenoh's
``ZENOH_RUNTIME`` environment variable, which must be set before the process opens
its first session.  An explicit ``ZENOH_RUNTIME`` in the environment always wins.
"""

from __future__ import annotations

import os

__all__ = ["ZENOH_RUNTIME_ENV", "compact_runtime", "apply_runtime"]

#: Zenoh's environment variable for its runtime pools (RON syntax)
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"


def compact_runtime(threads: int = 1) -> str:
    """The RON value of ``ZENOH_RUNTIME`` that runs every Zenoh pool on one runtime
    of ``threads`` worker threads."""
    if type(threads) is not int or threads < 1:
        raise ValueError(f"threads must be an int >= 1, got {threads!r}")
    return (f"(app: (worker_threads: {threads}), tx: (handover: app), rx: (handover: app), "
            "net: (handover: app), acc: (handover: app))")


def apply_runtime(threads: int) -> str | None:
    """Set ``ZENOH_RUNTIME`` for this process (and its children) to
    :func:`compact_runtime` unless it is already set; ``threads == 0`` leaves
    Zenoh's defaults.  Returns the value in effect (None: Zenoh's defaults)."""
    if type(threads) is not int or threads < 0:
        raise ValueError(f"threads must be an int >= 0, got {threads!r}")
    current = os.environ.get(ZENOH_RUNTIME_ENV)
    if current:
        return current
    if threads == 0:
        return None
    os.environ[ZENOH_RUNTIME_ENV] = compact_runtime(threads)
    return os.environ[ZENOH_RUNTIME_ENV]
