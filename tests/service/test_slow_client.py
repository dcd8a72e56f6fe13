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


def _verdict(trial) -> str | None:
    """None when the trial shows no delay, else what it showed."""
    base, loaded = trial.stats(trial.baseline_ms), trial.stats(trial.loaded_ms)
    if not 3000 <= trial.slow.get("sent", 0) <= 6000:  # thousands in flight, unread
        return f"the slow client sent {trial.slow}"
    if trial.healthy_errors != 0:
        return f"{trial.healthy_errors} healthy errors"
    if not (loaded["n"] >= 100 and base["n"] >= 70):
        return f"too few healthy plans: {base['n']} alone, {loaded['n']} beside the slow client"
    # the bug held every reply towards the congested link: about 5,000 ms p99 in every
    # trial.  What stays is the cost of a flood itself: a slow client that falls behind
    # its pace catches up in bursts, and a burst of N cached plans takes N x ~70 us of the
    # service's callback, which a healthy query behind it waits for (a burst of 3,000:
    # ~200 ms, bench/results/slow_client.md 'after, bursts'; in full suites the loaded
    # p99 was 122-215 ms, max 181-274 ms).  So: 50x the baseline p99, the baseline
    # counted as at least 10 ms, i.e. a 500 ms floor, 10x below the bug
    if loaded["p99"] >= 50 * max(base["p99"], 10.0):
        return f"delayed: baseline {base}, beside the slow client {loaded}, slow client {trial.slow}"
    return None


def test_a_slow_client_does_not_delay_a_healthy_one():
    bench = _bench()
    outcomes = []
    # another trial only when one met other jobs' noise (each trial is judged whole;
    # before the fix every trial showed the 5 s stall)
    for _attempt in range(3):
        verdict = _verdict(_trial(bench))
        if verdict is None:
            return
        outcomes.append(verdict)
    raise AssertionError(f"the healthy client was delayed in every trial: {outcomes}")
