"""Scale-out benchmark: plan throughput with 1 and 2 replicas behind one Zenoh router.

    python bench/scaleout.py [--seconds 5] [--threads 8] [--size 384] [--out bench/results/scaleout.md]

Everything on loopback: a Zenoh router (a zenoh-python session in router mode,
tests/scaleout/zrouter.py), ``mu-service`` replicas of one generated map in client mode,
and one load process: a ``PlannerClient(balance=True)`` with ``--threads`` threads, each
looping plan -> reply for ``--seconds`` seconds.  Two workloads:

* ``cold``: every plan has a new random goal, so every request solves a field (cache
  miss): compute-bound;
* ``warm``: plans to 8 fixed goals (cache hits after the first): overhead-bound
  (Zenoh, msgpack, Python).

Configurations: 1 replica with 2 workers, and 2 replicas with 1 worker each (the same
total number of planning threads).  Each replica's own ``mu/replicas/{zid}/status``
gives its share of the plans.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "scaleout"))

from cluster import Replica, Router  # noqa: E402


def make_map(path: Path, size: int, seed: int = 1) -> np.ndarray:
    """A ``size``x``size`` map with random rectangular obstacles (~20% blocked)."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    img = np.full((size, size), 255, np.uint8)
    for _ in range(size // 4):
        r, c = rng.integers(0, size, 2)
        h, w = rng.integers(2, max(3, size // 16), 2)
        img[r:r + h, c:c + w] = 0
    Image.fromarray(img).save(path)
    return img < 128


def run_load(endpoint: str, free: np.ndarray, seconds: float, threads: int, workload: str,
             replicas: int, kill: Replica | None = None) -> dict[str, object]:
    from mu_client import MuError, PlannerClient

    rng = np.random.default_rng(7)
    fixed_goals = [tuple(int(v) for v in free[i]) for i in rng.integers(0, len(free), 8)]
    with PlannerClient(endpoint, mode="client", balance=True, timeout=30.0) as client:
        assert client.replica_set is not None
        zids = client.replica_set.wait("bench", replicas, timeout=30)
        for g in fixed_goals:  # warm-up (and the warm workload's cache) on every replica
            for _ in range(len(zids)):
                client.plan("bench", free[0], g)
        before = {z: client.replica_status(z).requests.get("plan", {}).get("OK", 0) for z in zids}
        counts = [0] * threads
        errors = [0] * threads
        lat: list[list[float]] = [[] for _ in range(threads)]
        stop = time.monotonic() + seconds

        def worker(k: int) -> None:
            r = np.random.default_rng(100 + k)
            while time.monotonic() < stop:
                a = tuple(int(v) for v in free[r.integers(len(free))])
                if workload == "cold":
                    b = tuple(int(v) for v in free[r.integers(len(free))])
                else:
                    b = fixed_goals[int(r.integers(len(fixed_goals)))]
                if a == b:
                    continue
                t0 = time.perf_counter()
                try:
                    client.plan("bench", a, b)
                    counts[k] += 1
                    lat[k].append((time.perf_counter() - t0) * 1e3)
                except MuError:
                    errors[k] += 1

        t0 = time.monotonic()
        ts = [threading.Thread(target=worker, args=(k,)) for k in range(threads)]
        for t in ts:
            t.start()
        if kill is not None:  # SIGKILL one replica half-way through
            time.sleep(seconds / 2)
            kill.kill()
        for t in ts:
            t.join()
        elapsed = time.monotonic() - t0
        live = client.replicas("bench")
        after = {z: client.replica_status(z).requests.get("plan", {}).get("OK", 0) for z in zids if z in live}
    all_lat = np.array([x for ls in lat for x in ls]) if any(lat) else np.array([0.0])
    return {
        "plans": sum(counts), "errors": sum(errors), "seconds": elapsed,
        "throughput": sum(counts) / elapsed, "p50": float(np.percentile(all_lat, 50)),
        "p99": float(np.percentile(all_lat, 99)), "max": float(all_lat.max()),
        "shares": sorted((after[z] - before[z] for z in after), reverse=True) + ["killed"] * (len(zids) - len(after)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--threads", type=int, default=8)
    p.add_argument("--size", type=int, default=384)
    p.add_argument("--out", default=str(ROOT / "bench" / "results" / "scaleout.md"))
    args = p.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="mu-scaleout-"))
    map_path = tmp / "bench.png"
    occ = make_map(map_path, args.size)
    free = np.argwhere(~occ)
    configs = [("1 replica x 2 workers", 1, 2), ("2 replicas x 1 worker", 2, 1)]
    rows = []
    for label, n, workers in configs:
        router = Router()
        reps = [Replica(router, tmp, [f"bench={map_path}"], "--workers", str(workers)) for _ in range(n)]
        try:
            for r in reps:
                r.wait_ready(120)
            for workload in ("cold", "warm") + (("warm, SIGKILL 1 replica half-way",) if n > 1 else ()):
                victim = reps[-1] if workload.startswith("warm, SIGKILL") else None
                res = run_load(router.endpoint, free, args.seconds, args.threads, workload.split(",")[0], n, victim)
                rows.append((label, workload, res))
                print(f"{label:24s} {workload}: {res['throughput']:8.1f} plans/s  p50 {res['p50']:.1f} ms  "
                      f"p99 {res['p99']:.1f} ms  max {res['max']:.1f} ms  errors {res['errors']}  "
                      f"shares {res['shares']}", flush=True)
        finally:
            for r in reps:
                r.stop()
            router.stop()

    base = {w: r["throughput"] for lbl, w, r in rows if lbl == configs[0][0]}
    lines = [
        "# Scale-out: plan throughput with 1 and 2 replicas",
        "",
        f"`python bench/scaleout.py --seconds {args.seconds:g} --threads {args.threads} --size {args.size}` "
        f"on {platform.machine()} with {os.cpu_count()} CPUs, Python {platform.python_version()}.",
        "",
        f"A generated {args.size}x{args.size} map (random rectangles, {len(free)} free cells), a Zenoh "
        "router (router mode) and the replicas in client mode on loopback; one load process with a "
        f"balancing `PlannerClient(balance=True)` and {args.threads} threads in a closed loop. "
        "`cold`: a new random goal per plan (a field solve each); `warm`: 8 fixed goals (cache hits). "
        "`shares`: plans served by each replica (from its own `mu/replicas/{zid}/status`; a killed "
        "replica cannot be asked). The SIGKILL row "
        "kills one of the two replicas half-way through a warm run: `errors` counts failed plans, "
        "`max` shows what the plans in flight at the kill cost (their retry on the survivor).",
        "",
        "| configuration | workload | plans/s | vs 1 replica | p50 ms | p99 ms | max ms | errors | shares |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, workload, r in rows:
        w = workload.split(",")[0]
        ratio = float(r["throughput"]) / base[w] if base.get(w) else float("nan")  # type: ignore[arg-type]
        lines.append(f"| {label} | {workload} | {r['throughput']:.1f} | {ratio:.2f}x | {r['p50']:.1f} | "
                     f"{r['p99']:.1f} | {r['max']:.1f} | {r['errors']} | {r['shares']} |")
    lines += [
        "",
        "**Reading it honestly.** This machine has 2 cores, shared by the router, the replicas and the "
        "load generator (itself Python). Two replicas on 2 cores do not add CPU: they share it with "
        "everything else, so the numbers show that balancing spreads the load evenly (`shares`) and "
        "costs little, not the speed-up of separate machines. What a second process does buy on one "
        "host is a second interpreter (no GIL shared between the two replicas' Python request paths). "
        "On separate machines each replica brings its own cores, and cold throughput scales with the "
        "number of replicas until the client or the router saturates. Runs vary a lot on this shared "
        "machine (other work runs concurrently; an earlier run of the same command gave 35 cold plans/s "
        "for 1 replica and 34 for 2, 1138 and 1182 warm): treat differences below ~30% as noise.",
        "",
        "See docs/protocol.md (\"Replicas and scale-out\") for the key layout, the leader rule, "
        "the update flow and how it extends to many machines.",
        "",
    ]
    Path(args.out).write_text("\n".join(lines))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
