"""One update cuts many robots' paths at once: their next plans, this checkout against
another one, side by side in one run.

    python bench/burst.py [--against ROOT] [--seeds 1-8] [--rounds 2] [--out FILE]

On Berlin_0_512 (``../shared/benchmarks/movingai``), an engine (2 request workers, the
background refresh at its defaults and nice 10, as ``mu-service``) with 32 goal
stations cached and 100 robots, each with a start and a station.  The update blocks
the one cell (not a start or a station) on the paths of most goals; the robots whose
paths it cuts plan again, from a tenth of the way along their path, at random times
within 200 ms of the new version's factorization (the 5 Hz of ``mu-loadtest``).  Each
of those plans finds its path cut: it climbs the newest factor's field solved along its
path (a lazy field), while the refresh solves the goals' whole fields in batches.

The figures are those plans' latencies from submission to reply (p50, p90, max): the
tail of ``mu-loadtest``'s dynamic rows is such bursts (bench/results/loadtest.md).  The
seed picks the stations, the robots and so the cut; each seed runs in a process of its
own per checkout, the checkouts alternating.  A case ``without refresh`` stops the
refresh thread before the update (the plans then have the cores to themselves): what
the refresh running beside a burst costs its plans.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from pathlib import Path

from _checkouts import git_head, map_missing, run_child, side_by_side_parser

ROOT = Path(__file__).resolve().parents[1]
SHARED = next((d for d in (ROOT.parent / "shared", Path("/work/shared")) if d.exists()), ROOT.parent / "shared")
MAPS = SHARED / "benchmarks" / "movingai"

_CHILD = r"""
import json, os, random, sys, threading, time
import numpy as np
from mu_client._loadupdates import largest_region
import mu_schemas as s
from mu_service.cli import warm_update_kernels
from mu_service.dispatch import Dispatcher, Job
from mu_service.engine import Engine
from mu_service.planner.mapfiles import load_file

seed, path, refresh = int(sys.argv[1]), sys.argv[2], sys.argv[3] == "1"
warm_update_kernels()
grid = load_file(path)
e = Engine(cache_mb=256, ack_wait_ms=0.0, background_nice=10)
e.add_map("b", grid)
rng = random.Random(seed)
cells = [tuple(map(int, c)) for c in largest_region(np.asarray(grid.occupied))]
stations = rng.sample(cells, 32)
robots = [(rng.choice(cells), rng.choice(stations)) for _ in range(100)]
disp = Dispatcher(e, 2, 1024, name="burst")

def plan(start, goal):
    payload = s.packb({"start": list(start), "goal": list(goal)})
    return e.handle("plan", "b", payload, cached_only=True) or e.handle("plan", "b", payload)

for g in stations:
    plan(stations[0] if g != stations[0] else stations[1], g)
paths = [[tuple(c) for c in s.decode(s.PlanReply, plan(a, g).payload).cells] for a, g in robots]
on = {}
for i, p in enumerate(paths):
    for c in p[3:-3]:
        on.setdefault(c, set()).add(i)
protect = set(stations) | {a for a, _g in robots}
cut = max((c for c in on if c not in protect), key=lambda c: (len({robots[i][1] for i in on[c]}), len(on[c])))
hit = sorted(on[cut])
e.refresher.wait_idle(60)
if not refresh:
    e.refresher.stop()  # (its thread ends; lazy fields are still climbed)
ack = s.decode(s.UpdateAck, e.handle("update", "b", s.packb({"set_occupied": [list(cut)], "base_version": 0})).payload)
e.maps["b"].wait_ready(ack.version, time.monotonic() + 60)
lat, lock, done = [], threading.Lock(), threading.Semaphore(0)

def respond_for(t0):
    def respond(_resp):
        with lock:
            lat.append((time.monotonic() - t0) * 1e3)
        done.release()
    return respond

t_start = time.monotonic()
for at, i in sorted((rng.random() * 0.2, i) for i in hit):
    wait = at - (time.monotonic() - t_start)
    if wait > 0:
        time.sleep(wait)
    (a, g), p = robots[i], paths[i]
    payload = s.packb({"start": list(p[min(len(p) // 10, len(p) - 2)]), "goal": list(g)})
    t0 = time.monotonic()
    r = e.handle("plan", "b", payload, t0, cached_only=True)
    if r is not None:  # (not cut after all: answered on the spot)
        respond_for(t0)(r)
    else:
        disp.submit(Job("plan", "b", payload, respond_for(t0), t0))
for _ in hit:
    done.acquire()
lat.sort()
print(json.dumps({"plans": len(lat), "goals": len({robots[i][1] for i in hit}), "p50": lat[len(lat) // 2],
                  "p90": lat[int(len(lat) * 0.9)], "max": lat[-1], "lazy": e.lazy_fields.plans}))
os._exit(0)
"""


def measure(root: Path, seed: int, path: Path, refresh: bool) -> dict[str, float]:
    result: dict[str, float] = run_child(root, _CHILD, str(seed), str(path), "1" if refresh else "0", timeout=600)
    return result


def seeds_of(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main() -> int:
    ap = side_by_side_parser(__doc__, MAPS / "Berlin_0_512.map")
    ap.add_argument("--seeds", default="1-8", help="seeds, as A-B (default 1-8)")
    ap.add_argument("--rounds", type=int, default=2, help="runs of every seed and case (default 2)")
    ap.add_argument("--no-bound", action="store_true", help="leave out the case without refresh")
    args = ap.parse_args()
    if map_missing(args.map):
        return 2
    cases = [(f"this ({git_head(ROOT)})", ROOT, True)]
    if args.against:
        cases.append((f"against ({git_head(args.against.resolve())})", args.against.resolve(), True))
    if not args.no_bound:
        cases.append(("this, without refresh", ROOT, False))
    seeds = seeds_of(args.seeds)
    load0 = os.getloadavg()[0]
    got: dict[str, list[dict[str, float]]] = {label: [] for label, _r, _f in cases}
    for rnd in range(args.rounds):
        for seed in seeds:
            order = cases if (seed + rnd) % 2 == 0 else cases[::-1]
            for label, root, refresh in order:
                r = measure(root, seed, args.map, refresh)
                got[label].append(r)
                print(f"round {rnd + 1} seed {seed} {label}: {r['plans']} plans ({r['goals']} goals), "
                      f"p50 {r['p50']:.1f} p90 {r['p90']:.1f} max {r['max']:.1f} ms", flush=True)
    load1 = os.getloadavg()[0]

    def med(rs: list[dict[str, float]], k: str) -> str:
        vals = sorted(r[k] for r in rs)
        return f"{statistics.median(vals):.1f} ({vals[0]:.1f}-{vals[-1]:.1f})"

    rows = [f"| {label} | {len(rs)} | {sum(r['plans'] for r in rs) / len(rs):.1f} | {med(rs, 'p50')} | "
            f"{med(rs, 'p90')} | {med(rs, 'max')} |" for label, rs in got.items()]
    table = "\n".join([
        f"`python bench/burst.py{' --against ' + str(args.against) if args.against else ''} --seeds {args.seeds} "
        f"--rounds {args.rounds}`, {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load {load0:.2f} -> {load1:.2f}",
        "",
        "| case | runs | cut plans a run | p50 ms: median of runs (range) | p90 ms | max ms |",
        "|---|---:|---:|---|---|---|",
        *rows,
    ])
    print()
    print(table)
    if args.out:
        with open(args.out, "a", encoding="utf-8") as fh:
            fh.write("\n" + table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
