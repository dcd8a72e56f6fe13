"""Slow client: does a client that does not read its replies delay anyone else?

    python bench/slow_client.py [--burst 3000] [--seconds 10] [--out bench/results/slow_client.md]

Starts ``mu-service --map maps/cave.png`` on a free loopback port, then:

* a **healthy** client (``mu_client.PlannerClient``, this process) sends one cached
  plan every 50 ms and records each round trip;
* a **slow** client (another process, a raw Zenoh session in client mode) sends bursts
  of ``--burst`` cached plan queries at once, every 2 s, and reads its replies slowly:
  its reply callback sleeps 50 ms on Zenoh's own thread (``indirect=False``), so its
  session stops reading its socket and the service's link to it fills up.

The healthy client runs alone first (baseline), then beside the slow client.  The
table gives the healthy p50 / p99 / max in both phases, the p99 ratio, and what the
slow client got (replies, error replies, queries that ended with no answer, sent).
The test suite runs a short trial and checks the ratio by order of magnitude
(tests/service/test_slow_client.py); speed is never asserted by wall-clock numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

SLOW = r"""
import json, sys, threading, time, zenoh
endpoint, burst, period, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
req, rate = bytes.fromhex(sys.argv[5]), float(sys.argv[6])
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
s = zenoh.open(conf)
lock = threading.Lock()
counts = {"sent": 0, "ok": 0, "err": 0, "ended": 0}
def on_reply(reply):
    time.sleep(0.05)  # a slow reader, on Zenoh's thread
    with lock:
        counts["ok" if reply.ok is not None else "err"] += 1
def on_done():
    with lock:
        counts["ended"] += 1
print("ready", flush=True)
sys.stdin.readline()
t0 = time.monotonic()
t_end = t0 + seconds
def ask():
    s.get("mu/maps/cave/plan", zenoh.handlers.Callback(on_reply, on_done, indirect=False), payload=req,
          timeout=30.0)
    counts["sent"] += 1
while time.monotonic() < t_end:
    if rate > 0:  # paced: `rate` queries a second, never reading faster than 20 replies a second
        while counts["sent"] < (time.monotonic() - t0) * rate and time.monotonic() < t_end:
            ask()
        time.sleep(0.005)
    else:  # bursts of `burst` queries at once
        for _ in range(burst):
            ask()
        time.sleep(period)
with lock:
    print(json.dumps(counts), flush=True)
import os
os._exit(0)  # do not wait for the slow callbacks of queries still in flight
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Trial:
    baseline_ms: list[float] = field(default_factory=list)
    loaded_ms: list[float] = field(default_factory=list)
    healthy_errors: int = 0
    slow: dict[str, int] = field(default_factory=dict)

    @staticmethod
    def stats(values: list[float]) -> dict[str, float]:
        a = np.asarray(values) if values else np.asarray([float("nan")])
        return {"n": len(values), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}

    @property
    def ratio(self) -> float:
        return self.stats(self.loaded_ms)["p99"] / self.stats(self.baseline_ms)["p99"]


def start_service(endpoint: str, *extra: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "mu_service", "--map", "maps/cave.png", "--listen", endpoint,
                             "--log-level", "WARNING", *extra], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def healthy_phase(client: Any, seconds: float, period: float, start: tuple[int, int], goal: tuple[int, int],
                  trial: Trial, out: list[float]) -> None:
    from mu_client import MuError

    t_end = time.monotonic() + seconds
    due = time.monotonic()
    while due < t_end:
        # latency from when the plan was due (every `period`), not from when it could be
        # sent: a stall of the service counts for every plan it held up
        try:
            client.plan("cave", start, goal, timeout=10.0)
        except MuError:
            trial.healthy_errors += 1
        done = time.monotonic()
        while due <= done and due < t_end:
            out.append((done - due) * 1e3)
            due += period
        time.sleep(max(0.0, due - time.monotonic()))


def run_trial(endpoint: str, *, burst: int = 3000, seconds: float = 10.0, baseline_s: float = 5.0,
              period_s: float = 0.05, burst_period_s: float = 2.0, rate: float = 0.0) -> Trial:
    """One baseline phase, then one phase beside the slow client, against ``endpoint``."""
    from mu_client import PlannerClient
    from mu_schemas import packb

    start, goal = (45, 10), (10, 53)
    trial = Trial()
    with PlannerClient(endpoint, timeout=10.0) as client:
        client.wait_for_service(120, map="cave")
        for _ in range(20):  # the goal's field is cached, the connection warm
            client.plan("cave", start, goal)
        healthy_phase(client, baseline_s, period_s, start, goal, trial, trial.baseline_ms)
        slow = subprocess.Popen([sys.executable, "-c", SLOW, endpoint, str(burst), str(burst_period_s),
                                 str(seconds), packb({"start": list(start), "goal": list(goal)}).hex(),
                                 str(rate)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            assert slow.stdout is not None and slow.stdin is not None
            assert slow.stdout.readline().startswith("ready")
            slow.stdin.write("go\n")
            slow.stdin.flush()
            healthy_phase(client, seconds, period_s, start, goal, trial, trial.loaded_ms)
            line = slow.stdout.readline()
            trial.slow = json.loads(line) if line.strip() else {}
            slow.wait(timeout=60)
        finally:
            if slow.poll() is None:
                slow.kill()
                slow.wait()
    return trial


def table(rows: list[tuple[str, Trial]]) -> str:
    out = ["| setup | healthy baseline p50 / p99 / max ms | beside the slow client p50 / p99 / max ms | "
           "p99 ratio | healthy errors | slow client: replies / errors / no answer / sent |",
           "|---|---|---|---:|---:|---|"]
    for label, t in rows:
        b, s = Trial.stats(t.baseline_ms), Trial.stats(t.loaded_ms)
        sl = t.slow
        sent = sl.get("sent", 0)
        ended = sl.get("ended", 0)
        answered = sl.get("ok", 0) + sl.get("err", 0)
        out.append(f"| {label} | {b['p50']:.2f} / {b['p99']:.2f} / {b['max']:.1f} | {s['p50']:.2f} / "
                   f"{s['p99']:.2f} / {s['max']:.1f} | {t.ratio:.2f} | {t.healthy_errors} | "
                   f"{sl.get('ok', 0):,} / {sl.get('err', 0):,} / {max(0, ended - answered):,} / {sent:,} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--burst", type=int, default=3000, help="queries per burst, every 2 s")
    p.add_argument("--rate", type=float, default=0.0,
                   help="instead of bursts: this many queries a second (in flight: thousands)")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--label", default="")
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "slow_client.md"))
    p.add_argument("--service-arg", action="append", default=[], help="extra mu-service argument (repeatable)")
    args = p.parse_args(argv)
    rows = []
    for i in range(args.runs):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        svc = start_service(endpoint, *args.service_arg)
        try:
            trial = run_trial(endpoint, burst=args.burst, seconds=args.seconds, rate=args.rate)
        finally:
            svc.terminate()
            try:
                svc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                svc.kill()
        what = f"{args.rate:g} queries/s" if args.rate > 0 else f"bursts of {args.burst:,}"
        rows.append((f"{args.label or 'mu-service'} run {i + 1}, {what}", trial))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = table(rows)
    print(text)
    load = os.getloadavg()
    with open(args.out, "a", encoding="utf-8") as f:
        f.write(f"\n### {time.strftime('%Y-%m-%d %H:%M')} {args.label}\n\n"
                f"{platform.platform()}, {os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} "
                f"{load[2]:.2f}; `python bench/slow_client.py --burst {args.burst} --rate {args.rate:g} "
                f"--seconds {args.seconds:g}`\n\n"
                f"{text}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
