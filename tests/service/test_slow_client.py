"""A client that does not read its replies delays nobody else (issue #15).

Runs a short trial of bench/slow_client.py: a healthy client plans every 50 ms, alone
and then beside a slow client (a raw session whose reply callback sleeps 50 ms on
Zenoh's thread, sending 1,000 cached plans a second, thousands in flight).  Before the
fix, the healthy p99 went from milliseconds to about 5 s (Zenoh held every reply
towards the congested link); the check is a ratio, by order of magnitude, never a
wall-clock threshold (bench/results/slow_client.md has the measured figures)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location("slow_client_bench", ROOT / "bench" / "slow_client.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _trial(bench):
    endpoint = f"tcp/127.0.0.1:{bench.free_port()}"
    svc = bench.start_service(endpoint, "--workers", "1")
    try:
        return bench.run_trial(endpoint, rate=1000, seconds=6.0, baseline_s=4.0)
    finally:
        svc.terminate()
        try:
            svc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            svc.kill()


def test_a_slow_client_does_not_delay_a_healthy_one():
    bench = _bench()
    outcomes = []
    for _attempt in range(2):  # a second trial only when the first met other jobs' noise
        trial = _trial(bench)
        assert 3000 <= trial.slow.get("sent", 0) <= 6000, trial.slow  # thousands in flight, unread
        assert trial.healthy_errors == 0
        base, loaded = trial.stats(trial.baseline_ms), trial.stats(trial.loaded_ms)
        assert loaded["n"] >= 100 and base["n"] >= 70
        outcomes.append((base, loaded, trial.slow))
        # an order of magnitude above the baseline p99, the baseline counted as at least
        # 10 ms (on a shared 2-core machine another job's burst alone can reach that;
        # before the fix the loaded p99 was about 5,000 ms in every trial)
        if loaded["p99"] < 10 * max(base["p99"], 10.0):
            return
    raise AssertionError(f"the healthy client was delayed in both trials: {outcomes}")
