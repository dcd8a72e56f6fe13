"""Request counters by kind and outcome, and a latency window."""

from __future__ import annotations

import threading
from collections import defaultdict

import numpy as np

__all__ = ["Stats"]


class Stats:
    def __init__(self, window: int = 8192) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self._lat = np.zeros(window, dtype=np.float64)
        self._n = 0

    def record(self, kind: str, outcome: str, latency_ms: float | None = None) -> None:
        with self._lock:
            self._counts[kind][outcome] += 1
            if latency_ms is not None:
                self._lat[self._n % self._lat.size] = latency_ms
                self._n += 1

    def counts(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {k: dict(v) for k, v in self._counts.items()}

    def latency(self) -> dict[str, float | int]:
        with self._lock:
            n = min(self._n, self._lat.size)
            data = self._lat[:n].copy()
        if n == 0:
            return {"count": 0, "p50": 0.0, "p90": 0.0, "p99": 0.0, "max": 0.0}
        p50, p90, p99 = np.percentile(data, [50, 90, 99])
        return {"count": int(n), "p50": float(p50), "p90": float(p90), "p99": float(p99),
                "max": float(data.max())}
