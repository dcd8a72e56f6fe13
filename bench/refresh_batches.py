"""The background refresh's batched fields: milliseconds per field as the refresh meets
them, this checkout against another one, side by side in one run.

    python bench/refresh_batches.py [--against ROOT] [--sizes 512,1024] [--out FILE]

On Berlin_0_512 (``../shared/benchmarks/movingai``; the larger sizes split every cell
into k x k), ``Planner.fields`` in one process per checkout and size, each case after a
discarded batch of 8 (the compile and the first allocation):

* *same size*: three batches of 8 goals;
* *sizes alternate*: batches of 7, 8, 7, 8 (the refresh batches whatever is stale);
* *after updates*: a batch of 8 after each of five 3x3 obstacles (each version has a
  few unknowns fewer);
* *singles*: 8 fields one by one (``Planner.field``: two threads on large maps).

``--against ROOT`` runs the same cases with another checkout's packages first on
``PYTHONPATH`` (e.g. a worktree of main before a change), alternating checkouts per
size.  Run it under ``flock -x /tmp/quiet.lock`` for figures that are committed.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

from _checkouts import git_head, map_missing, run_child, side_by_side_parser

ROOT = Path(__file__).resolve().parents[1]
SHARED = next((d for d in (ROOT.parent / "shared", Path("/work/shared")) if d.exists()), ROOT.parent / "shared")
MAPS = SHARED / "benchmarks" / "movingai"

_CHILD = r"""
import json, sys, time
import numpy as np
from mu_client.grids import load_grid
from mu_service.planner import Planner

n, path = int(sys.argv[1]), sys.argv[2]
occ = load_grid(path)
k = n // occ.shape[0]
if k > 1:
    occ = np.kron(occ, np.ones((k, k), dtype=bool))
p = Planner(occ)
free = np.argwhere(~occ)
rng = np.random.default_rng(2)
goals = [tuple(map(int, free[i])) for i in rng.choice(len(free), 70, replace=False)]
p.fields(goals[:8])
out = {"n_free": int(p.n_free)}


def per_field(sizes, start):
    i, t = start, time.perf_counter()
    for b in sizes:
        p.fields(goals[i:i + b])
        i += b
    return (time.perf_counter() - t) / sum(sizes) * 1e3


out["same size"] = per_field([8, 8, 8], 8)
out["sizes alternate"] = per_field([7, 8, 7, 8], 32)
t = time.perf_counter()
for g in goals[62:70]:
    p.field(g)
out["singles"] = (time.perf_counter() - t) / 8 * 1e3
cur, spent, count = occ.copy(), 0.0, 0
for _ in range(5):
    r, c = free[rng.integers(len(free))]
    o = cur.copy()
    o[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = True
    for g in goals[:8]:
        o[g] = False
    p, cur = p.updated(o), o
    t = time.perf_counter()
    p.fields(goals[:8])
    spent, count = spent + time.perf_counter() - t, count + 8
out["after updates"] = spent / count * 1e3
print(json.dumps(out))
"""

CASES = ("same size", "sizes alternate", "after updates", "singles")


def measure(root: Path, n: int, path: Path) -> dict[str, float]:
    result: dict[str, float] = run_child(root, _CHILD, str(n), str(path))
    return result


def main() -> int:
    ap = side_by_side_parser(__doc__, MAPS / "Berlin_0_512.map")
    ap.add_argument("--sizes", default="512,1024")
    args = ap.parse_args()
    if map_missing(args.map):
        return 2
    roots = [("this", ROOT)] + ([("against", args.against.resolve())] if args.against else [])
    names = {label: f"{label} ({git_head(r)})" for label, r in roots}
    load0 = os.getloadavg()[0]
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        got = {}
        for label, root in (roots if n % 2 == 0 else roots[::-1]):
            got[label] = measure(root, n, args.map)
            print(f"{n}² {names[label]}: " + ", ".join(f"{c} {got[label][c]:.1f}" for c in CASES), flush=True)
        for label, _root in roots:
            r = got[label]
            rows.append(f"| {n}x{n} ({r['n_free']:,} free) | {names[label]} | "
                        + " | ".join(f"{r[c]:.1f}" for c in CASES) + " |")
    load1 = os.getloadavg()[0]
    table = "\n".join([
        f"`python bench/refresh_batches.py{' --against ' + str(args.against) if args.against else ''} "
        f"--sizes {args.sizes}`, {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load {load0:.2f} -> {load1:.2f}",
        "",
        "| map | checkout | ms/field: batches of 8 | batches of 7, 8, 7, 8 | batches of 8 after each update | one by one |",
        "|---|---|---:|---:|---:|---:|",
        *rows,
    ])
    print()
    print(table)
    if args.out:
        with args.out.open("a") as fh:
            fh.write("\n" + table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
