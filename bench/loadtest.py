"""Load-test benchmark: ``mu-loadtest`` for 1, 10 and 100 robots, with and without
concurrent map updates, on ``maps/cave.png`` and on one 512x512 shared map.

    python bench/loadtest.py [--duration 15] [--robots 1,10,100] [--update-rate 2] [--big-update-rate 0.5] [--paced-rate 30]
                             [--big /work/shared/benchmarks/movingai/Berlin_0_512.map]
                             [--out bench/results/loadtest.md] [--json FILE]

For each map it starts ``mu-service`` (default options: one embedded peer on a free
loopback port, workers = CPU count) and runs ``mu-loadtest`` against it for every
robot count, first without updates (cached-goal plans: the K = 8 goal stations are
warmed first), then with ``--update-rate`` acknowledged updates per second (random
small obstacles added and removed; every new version invalidates the cached fields,
so plans include field solves and refactorizations).  Robots ask as fast as they can
(one request in flight each) from mu-loadtest's default number of processes (half the
CPUs, at least two: service and load share the machine); the largest
fleet also runs paced at ``--paced-rate`` requests per robot per second (the target's
setting: 100 robots x 30 Hz offer 3,000 plans/s; 100 closed-loop robots cannot have
p99 <= 5 ms at 3,000 plans/s, by Little's law).  The large map
is skipped when its file is absent.  Writes a markdown table to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BIG = Path("/work/shared/benchmarks/movingai/Berlin_0_512.map")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_service(name: str, path: Path, log: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    fh = open(log, "wb")
    proc = subprocess.Popen([sys.executable, "-m", "mu_service", "--map", f"{name}={path}", "--listen", ep,
                             "--log-level", "WARNING"], cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT)
    from mu_client import NoService, PlannerClient

    with PlannerClient(ep) as c:
        deadline = time.monotonic() + 600
        while True:
            try:
                c.wait_for_service(2.0, map=name)
                break
            except NoService:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(f"service for {path} did not start:\n{log.read_text()}") from None
    return proc, ep


def run_one(ep: str, name: str, robots: int, duration: float, update_rate: float, out: Path,
            rate: float = 0.0) -> dict[str, Any]:
    args = [sys.executable, "-m", "mu_client.loadtest", "--map", name, "--robots", str(robots),
            "--duration", str(duration), "--goals", "8", "--json", str(out), "--connect", ep, "--quiet",
            "--timeout", "10"]
    if rate > 0:
        args += ["--rate", str(rate)]
    if update_rate > 0:
        args += ["--update-rate", str(update_rate)]
    r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=duration + 300)
    if not out.exists():
        raise SystemExit(f"loadtest failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    rep: dict[str, Any] = json.loads(out.read_text())
    rep["exit_status"] = r.returncode
    print(r.stdout, flush=True)
    return rep


def table(rows: list[dict[str, Any]]) -> str:
    head = ("| map | robots | procs | rate/robot | updates | plans/s | p50 ms | p95 ms | p99 ms | max ms | "
            "service p50 / p99 ms | cache hits | errors | invalid | ok |\n"
            "|---|---:|---:|---|---|---:|---:|---:|---:|---:|---|---:|---|---:|---|")
    out = [head]
    for r in rows:
        lat = r["latency_ms"]
        errs = ", ".join(f"{k} {v}" for k, v in r["errors"].items()) or "0"
        upd = f"{r['update_rate_hz']:g} Hz ({r['updates']['applied']})" if r["updates"] else "none"
        rate = f"{r['rate_hz']:g} Hz" if r["rate_hz"] else "max"
        svc = r["service_latency_ms"]
        out.append(f"| {r['map']} {r['map_shape'][0]}x{r['map_shape'][1]} | {r['robots']} | {r['processes']} | "
                   f"{rate} | {upd} | "
                   f"{r['throughput']:,.0f} | {lat['p50']:.2f} | {lat['p95']:.2f} | {lat['p99']:.2f} | "
                   f"{lat['max']:.1f} | {svc['p50']:.2f} / {svc['p99']:.2f} | {r['cache_hit_rate']:.0%} | {errs} | "
                   f"{r['invalid_plans']} | "
                   f"{'yes' if r['exit_status'] == 0 else 'NO'} |")
    return "\n".join(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument("--robots", default="1,10,100")
    p.add_argument("--update-rate", type=float, default=2.0)
    p.add_argument("--paced-rate", type=float, default=30.0,
                   help="also run the largest fleet at this rate per robot (default 30 Hz: 3,000 plans/s offered)")
    p.add_argument("--big-update-rate", type=float, default=0.5,
                   help="update rate on the 512x512 map (default 0.5 Hz: each version refactors it and "
                        "re-solves the stations' fields)")
    p.add_argument("--big", type=Path, default=DEFAULT_BIG)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "loadtest.md")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    robots = [int(v) for v in args.robots.split(",")]
    maps = [("cave", ROOT / "maps" / "cave.png")]
    if args.big.is_file():
        maps.append((args.big.stem.replace("_", "-").lower(), args.big))
    else:
        print(f"skipping the 512x512 map: {args.big} not found", file=sys.stderr)
    rows: list[dict[str, Any]] = []
    tmp = Path(tempfile.mkdtemp(prefix="mu-loadtest-bench-"))
    for name, path in maps:
        t0 = time.perf_counter()
        proc, ep = start_service(name, path, tmp / f"{name}.log")
        print(f"== {name} ({path}) ready in {time.perf_counter() - t0:.1f} s on {ep}", flush=True)
        try:
            for upd in (0.0, args.update_rate if name == "cave" else args.big_update_rate):
                for n in robots:
                    rows.append(run_one(ep, name, n, args.duration, upd, tmp / f"{name}-{n}-{upd}.json"))
                if args.paced_rate > 0 and max(robots) > 1:
                    n = max(robots)
                    rows.append(run_one(ep, name, n, args.duration, upd, tmp / f"{name}-{n}-{upd}-paced.json",
                                        rate=args.paced_rate))
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    cpu = os.cpu_count()
    text = (
        "# Load test: mu-loadtest against mu-service on loopback\n\n"
        f"Generated by `python bench/loadtest.py --duration {args.duration:g} --robots {args.robots} "
        f"--update-rate {args.update_rate:g} --big-update-rate {args.big_update_rate:g} --paced-rate {args.paced_rate:g}` on {platform.node() or 'this machine'} ({cpu} CPUs, "
        f"Python {platform.python_version()}); service and load generator share the machine.\n\n"
        "*rate/robot* max: robots ask as fast as they can (one request in flight each; by Little's law "
        "latency = robots / throughput, so 100 closed-loop robots cannot see 5 ms at 3,000 plans/s); a rate: "
        "each robot asks that often (open loop), so the largest fleet offers robots x rate plans/s.  "
        "Load comes from mu-loadtest's default number of processes (*procs*: half the CPUs, at least two), "
        "goals from 8 stations (warmed before the clock starts), starts from the previous goal or a random "
        "free cell.  Latency is the client's round trip; *service* the service's own time (arrival to "
        "reply, from each reply's timings).  *updates*: acknowledged updates per second "
        "(count applied), random obstacles of up to 3x3 cells added and removed; each new version "
        "invalidates the cached fields.  Every returned path was checked against the grid of the version "
        "it claims (*invalid*); *ok* is mu-loadtest's exit status.  Expected errors with updates: "
        "START_OCCUPIED / GOAL_OCCUPIED / NO_VALID_PATH when an obstacle lands on a start or closes a "
        "passage.\n\n" + table(rows) + "\n"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text, encoding="utf-8")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    print(text)
    return 0 if all(r["exit_status"] == 0 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
