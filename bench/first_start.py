"""First start against second start: numba compiling the kernels, then loading them.

    python bench/first_start.py [--out bench/results/first_start.md]

Runs ``mu-service --map maps/cave.png`` twice with an empty numba cache of its own
(``NUMBA_CACHE_DIR`` in a temporary directory): the first start compiles every kernel
(and says so), the second loads them from the cache.  For each: seconds to the
"ready" line, the round trip of the first plan (a new goal: a field solve) and of
the second (cached), when the service said its update kernels were warm (a thread it
starts once ready), and then the first map update: from sending it to the reply of a
``fresh`` plan, which waits for that version's refactorization and field.
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def one_start(cache: str) -> dict[str, float | bool]:
    from mu_client import MuError, PlannerClient

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "mu_service", "--map", "maps/cave.png", "--listen", endpoint],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONUNBUFFERED="1"))
    said = False
    assert proc.stdout is not None
    for line in proc.stdout:
        said |= "compiling the planner's kernels" in line
        if line.startswith("mu-service: ready"):
            break
    ready = time.monotonic() - t0
    warmed = threading.Event()
    warm_at = [float("nan")]

    def follow() -> None:  # the log after the ready line: the update kernels' warm-up
        assert proc.stdout is not None
        for line in proc.stdout:
            if "update and refresh kernels ready" in line and not warmed.is_set():
                warm_at[0] = time.monotonic() - t0
                warmed.set()

    threading.Thread(target=follow, daemon=True).start()
    try:
        with PlannerClient(endpoint) as c:
            t1 = time.monotonic()
            c.plan("cave", (45, 10), (10, 53))
            first = time.monotonic() - t1
            t2 = time.monotonic()
            c.plan("cave", (44, 10), (10, 53))
            second = time.monotonic() - t2
            warmed.wait(300)  # the first update once the service has warmed its update kernels
            t3 = time.monotonic()
            c.update_map("cave", set_occupied=[(40, 15)])
            timeouts = 0
            while True:  # a fresh plan waits at most its deadline (5 s): ask again until answered
                try:
                    c.plan("cave", (45, 10), (10, 53), fresh=True, timeout=120.0)
                    break
                except MuError:
                    timeouts += 1
                    if time.monotonic() - t3 > 300:
                        raise
            update = time.monotonic() - t3
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return {"ready": ready, "first": first, "second": second, "update": update, "timeouts": timeouts, "warm": warm_at[0],
            "said": said}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "first_start.md"))
    p.add_argument("--label", default="")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as cache:
        runs = [one_start(cache), one_start(cache)]
    rows = ["| start | to \"ready\" (s) | update kernels warmed (s after start) | first plan, new goal (ms) | "
            "next plan, cached (ms) | first update, to a fresh plan (ms; plans that timed out meanwhile) | "
            "said it compiles |",
            "|---|---:|---:|---:|---:|---:|---|"]
    for label, r in zip(("first (empty numba cache)", "second (cache filled)"), runs):
        rows.append(f"| {label} | {r['ready']:.1f} | {r['warm']:.1f} | {r['first'] * 1e3:.1f} | {r['second'] * 1e3:.1f} | "
                    f"{r['update'] * 1e3:.1f} ({r['timeouts']}) | {'yes' if r['said'] else 'no'} |")
    text = "\n".join(rows)
    print(text)
    load = os.getloadavg()
    with open(args.out, "a", encoding="utf-8") as f:
        f.write(f"\n### {time.strftime('%Y-%m-%d %H:%M')} {args.label}\n\n{platform.platform()}, {os.cpu_count()} CPUs, "
                f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; `python bench/first_start.py`\n\n"
                f"{text}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
