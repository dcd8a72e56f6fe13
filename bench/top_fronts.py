"""Both cores on the top fronts (issue 13, item 4): the supernodal factor of one map with
its large tiled top fronts shared between two threads, and without (one thread per top
front, as before), alternating in one process.

After the two threads' subtrees, the top fronts run one at a time; a tiled front of at
least ``SupernodalFactor.PARALLEL_MIN`` variables then shares its tile work with a helper
thread (:mod:`mu_service.planner._parallel`).  Reported per run: the factorization's wall
time, its two phases (``factor.phase_seconds``: the threads' subtrees, the top fronts),
how many fronts were shared, and whether the factor is bitwise the first run's (entries,
tile exponents, exceptions).

    python bench/top_fronts.py [--map random2048] [--runs 3]

The maps are scale.py's (``--map``: any of its names).  Figures that are committed: run
under ``flock -x /tmp/quiet.lock`` (a second core busy with someone else's job measures
nothing); the load average is printed.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scale import MAPS  # noqa: E402

from mu_service.planner.supernodal import SupernodalFactor  # noqa: E402


def snapshot(f: SupernodalFactor) -> tuple[np.ndarray, ...]:
    """Everything the factorization computed: entries, tile exponents, exceptions."""
    nodes = np.flatnonzero(f.xn)

    def exc(lists: object, dtype: type) -> np.ndarray:
        parts = [np.asarray(lists[int(f.xbuf[j])])[int(f.xs[j]):int(f.xs[j] + f.xn[j])]  # type: ignore[index]
                 for j in nodes]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)

    return (f.entries(), f.EL.copy(), f.EU.copy(), f.isext.copy(), exc(f.KB, np.int64), exc(f.MB, float),
            exc(f.EB, np.int64))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="random2048", choices=sorted(MAPS))
    ap.add_argument("--runs", type=int, default=3, help="runs of each variant (alternating)")
    args = ap.parse_args()
    spec = MAPS[args.map]()
    free = ~spec["occ"]
    print(f"# {spec['what']}: {int(free.sum()):,} free cells; load average {os.getloadavg()}")
    print("| run | top fronts | factor s | subtrees s | top s | shared fronts | bitwise = run 1 |")
    print("|---|---|---|---|---|---|---|")
    first = None
    tops: dict[str, list[float]] = {"one thread": [], "two threads": []}
    default = SupernodalFactor.PARALLEL_MIN
    for i in range(2 * args.runs):
        variant = "one thread" if i % 2 == 0 else "two threads"
        SupernodalFactor.PARALLEL_MIN = 1 << 62 if variant == "one thread" else default
        gc.collect()
        t0 = time.perf_counter()
        f = SupernodalFactor(free, threads=2)
        wall = time.perf_counter() - t0
        snap = snapshot(f)
        same = "-" if first is None else str(all(np.array_equal(a, b) for a, b in zip(first, snap)))
        first = first or snap
        ph = f.phase_seconds
        tops[variant].append(ph["top"])
        print(f"| {i + 1} | {variant} | {wall:.2f} | {ph['subtrees']:.2f} | {ph['top']:.2f} | {f.shared_fronts} | "
              f"{same} |", flush=True)
        del f, snap
    SupernodalFactor.PARALLEL_MIN = default
    a, b = min(tops["one thread"]), min(tops["two threads"])
    print(f"\nbest top-front phase: one thread {a:.2f} s, two threads {b:.2f} s ({a / b:.2f}x); "
          f"load average {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
