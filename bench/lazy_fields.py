"""A plan on a goal's new field: the whole field and its ascent against the field
solved only along the path (``Planner.lazy_field``), side by side in one run.

    python bench/lazy_fields.py [--sizes 512,1024] [--pairs 12] [--out FILE]

On Berlin_0_512 (``../shared/benchmarks/movingai``; the larger sizes split every cell
into k x k), in one process per size, after a 3x3 obstacle (the factor of a partial
refactorization, as a plan whose path an update cut meets it): for random goal and
start pairs, milliseconds of ``Planner.field`` + ``ascend_array`` and of
``Planner.lazy_field`` + ``LazyField.ascend`` (each pair's first call of each is
measured too: nothing is cached between pairs), the fronts the lazy one solved, and
the check that both give the same cells.  Run it under ``flock -x /tmp/quiet.lock``
for figures that are committed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = next((d for d in (ROOT.parent / "shared", Path("/work/shared")) if d.exists()), ROOT.parent / "shared")
MAPS = SHARED / "benchmarks" / "movingai"

_CHILD = r"""
import json, sys, time
import numpy as np
from mu_client.grids import load_grid
from mu_service.planner import Planner
from mu_service.planner.path import ascend_array

n, path, pairs = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
occ = load_grid(path)
k = n // occ.shape[0]
if k > 1:
    occ = np.kron(occ, np.ones((k, k), dtype=bool))
p = Planner(occ)
free = np.argwhere(~occ)
rng = np.random.default_rng(4)
r, c = free[rng.integers(len(free))]
o = p.occupied.copy()
o[r:r + 3, c:c + 3] = True
p = p.updated(o)
free = np.argwhere(~p.occupied)
cells = [tuple(map(int, free[i])) for i in rng.choice(len(free), 2 * pairs + 2, replace=False)]
# the compile and the first allocations, not measured
p.lazy_field(cells[0]).ascend(p.moves, cells[1])
ascend_array(p.field(cells[0]), p.moves, cells[1])
rows = []
for i in range(1, pairs + 1):
    g, s = cells[2 * i], cells[2 * i + 1]
    t0 = time.perf_counter()
    whole = ascend_array(p.field(g), p.moves, s)
    t1 = time.perf_counter()
    lf = p.lazy_field(g)
    lazy = lf.ascend(p.moves, s)
    t2 = time.perf_counter()
    same = (whole is None and lazy is None) or (whole is not None and lazy is not None
                                                and bool(np.array_equal(whole, lazy)))
    rows.append({"whole_ms": (t1 - t0) * 1e3, "lazy_ms": (t2 - t1) * 1e3, "same": same,
                 "steps": 0 if whole is None else len(whole), "fronts": lf.fronts_solved, "of": lf.fronts})
print(json.dumps({"n_free": int(p.n_free), "kind": p.factor_kind, "ext": bool(p.factor.isext.any()),
                  "rows": rows}))
"""


def run(size: int, pairs: int) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(str(ROOT / d) for d in ("schemas", "service", "client")))
    out = subprocess.run([sys.executable, "-c", _CHILD, str(size), str(MAPS / "Berlin_0_512.map"), str(pairs)],
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="512,1024")
    ap.add_argument("--pairs", type=int, default=12)
    ap.add_argument("--out", type=Path, help="append the table (markdown) to this file")
    args = ap.parse_args(argv)
    if not (MAPS / "Berlin_0_512.map").exists():
        print(f"lazy_fields: {MAPS / 'Berlin_0_512.map'} not found (../shared/benchmarks/movingai)")
        return 2
    import numpy as np

    lines = [f"`python bench/lazy_fields.py --sizes {args.sizes} --pairs {args.pairs}` "
             f"({time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, {platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores)", "",
             "| map | free cells | factor | whole field + ascent ms: median / max | lazy + ascent ms: median / max "
             "| speed-up (median) | fronts solved: median % | same cells |",
             "|---|---:|---|---|---|---:|---:|---|"]
    for size in [int(x) for x in args.sizes.split(",")]:
        res = run(size, args.pairs)
        rows = res["rows"]
        wh = np.array([r["whole_ms"] for r in rows])
        lz = np.array([r["lazy_ms"] for r in rows])
        fr = np.array([100.0 * r["fronts"] / r["of"] for r in rows])
        same = sum(r["same"] for r in rows)
        kind = res["kind"] + (", extended fronts" if res["ext"] else "")
        lines.append(f"| {size}x{size} | {res['n_free']} | {kind} | {np.median(wh):.1f} / {wh.max():.1f} | "
                     f"{np.median(lz):.1f} / {lz.max():.1f} | {np.median(wh) / np.median(lz):.1f}x | "
                     f"{np.median(fr):.1f} | {same} of {len(rows)} |")
        print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "a") as fh:
            fh.write("\n" + text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
