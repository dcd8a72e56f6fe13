"""Planning-core benchmark: one table over the shared Moving AI maps.

For each map: factorization time and memory; per-goal field time of the exact
log-domain solve beside a plain double-precision solve with the same factor and
beside scipy.sparse.csgraph.dijkstra single-source on the same 8-connected
graph; greedy-ascent success from 200 random connected starts for the double
field and for the exact one; the worst residual certificate.

    python bench/core.py [--maps DIR] [--starts 200] [--out bench/results/core.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from mu_service.planner import GridMap, Planner
from mu_service.planner import _kernels as K
from mu_service.planner.operator import free_index, neighbour_pairs

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MAPS = ROOT.parent / "shared" / "benchmarks" / "movingai"

MAZES = [f"maze512-{w}-0.map" for w in (1, 2, 4, 8, 16)]
GAME = ["arena2.map", "den520d.map", "ost003d.map", "lak303d.map", "brc202d.map", "orz100d.map",
        "hrt201n.map", "AR0011SR.map", "AR0205SR.map", "AR0603SR.map", "AR0700SR.map",
        "CatwalkAlley.map", "Archipelago.map", "battleground.map", "w_woundedcoast.map", "orz900d.map"]
RANDOM = [f"random512-{p}-0.map" for p in (10, 15, 20, 25, 30, 35, 40)]
STREET = ["Berlin_0_512.map", "Boston_0_512.map", "Paris_0_512.map", "Moscow_0_512.map",
          "NewYork_0_512.map", "Sydney_0_512.map"]


#: timing repetitions per map (the best is kept)
REPEAT = 7


def best_of(fn, repeat: int = REPEAT) -> float:
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def graph(free: np.ndarray) -> sp.csr_matrix:
    idx = free_index(free)
    a, b = neighbour_pairs(free)
    w = free.shape[1]
    diag = (np.abs(a // w - b // w) + np.abs(a % w - b % w)) == 2
    wt = np.where(diag, np.sqrt(2.0), 1.0)
    ia, ib = idx.ravel()[a], idx.ravel()[b]
    n = int(free.sum())
    return sp.csr_matrix((wt, (ia, ib)), shape=(n, n))


def success(logu: np.ndarray, p: Planner, gmask: np.ndarray, starts: np.ndarray) -> float:
    out = np.empty((p.n_free + 1, 2), dtype=np.int64)
    ok = 0
    for r, c in starts:
        m = K.ascend(logu, p.moves, gmask, int(r), int(c), p.n_free + 1, out)
        ok += m > 0
    return ok / len(starts)


def run_map(path: Path, n_starts: int, rng: np.random.Generator) -> dict:
    grid = GridMap.load(path)
    t = time.perf_counter()
    p = Planner(grid)
    t_fact = time.perf_counter() - t
    free = np.argwhere(p.free)
    # goal: a free cell of the largest component, drawn at random
    goal = tuple(map(int, free[rng.integers(len(free))]))
    f = p.field(goal)
    fin = np.argwhere(np.isfinite(f.log_mu) & p.free)
    while len(fin) < 0.5 * len(free):  # goal fell in a small pocket: redraw
        goal = tuple(map(int, free[rng.integers(len(free))]))
        f = p.field(goal)
        fin = np.argwhere(np.isfinite(f.log_mu) & p.free)
    starts = fin[rng.choice(len(fin), n_starts, replace=len(fin) < n_starts)]
    b = np.zeros(p.n_free)
    b[p.index[goal]] = 1.0
    assert p.factor is not None
    G = graph(p.free)
    gi = int(p.index[goal])
    # interleaved, so that the three see the same machine conditions
    t_exact = t_double = t_dij = np.inf
    for _ in range(REPEAT):
        t_exact = min(t_exact, best_of(lambda: p.field(goal), 1))
        t_double = min(t_double, best_of(lambda: p.factor.solve_double(b), 1))
        t_dij = min(t_dij, best_of(lambda: dijkstra(G, directed=False, indices=gi), 1))
    with np.errstate(divide="ignore"):
        logu_d = np.log(p.field_double(goal))
    logu_d[~p.free] = -np.inf
    s_double = success(logu_d, p, f.goal_mask, starts)
    s_exact = success(np.asarray(f.log_mu), p, f.goal_mask, starts)
    return dict(
        map=path.name, shape=f"{grid.shape[0]}x{grid.shape[1]}", n=p.n_free, kind=p.factor_kind,
        # factorization time including a switch to the log-domain factor, which
        # happens at the first field of a map whose double factor fails the certificate
        t_fact=max(t_fact, p.factor_seconds), mem=p.factor.nbytes / p.n_free, t_exact=t_exact, t_double=t_double, t_dij=t_dij,
        s_double=s_double, s_exact=s_exact, residual=f.residual,
        min_log=float(np.min(f.log_mu[np.isfinite(f.log_mu)])),
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=Path, default=DEFAULT_MAPS)
    ap.add_argument("--starts", type=int, default=200)
    ap.add_argument("--only", nargs="*", help="map file names to run (default: all groups)")
    ap.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    args = ap.parse_args()
    names = args.only or (MAZES + GAME + RANDOM + STREET)
    if not any((args.maps / n).exists() for n in names):
        ap.error(f"none of the {len(names)} maps is in {args.maps} (the Moving AI maps of "
                 f"../shared/benchmarks/movingai beside the checkout): pass --maps DIR")
    rng = np.random.default_rng(2026)
    Planner(np.zeros((4, 4), bool)).field((1, 1))  # JIT warm-up outside the timings
    head = ("| map | size | free | factor | fact s | B/cell | exact field ms | double ms | dijkstra ms "
            "| exact/dijkstra | exact/double | success double | success exact | residual | min log μ |")
    sep = "|" + "---|" * 15
    lines = [head, sep]
    print(head)
    print(sep)
    worst = 0.0
    for name in names:
        path = args.maps / name
        if not path.exists():
            print(f"| {name} | absent, skipped |", file=sys.stderr)
            continue
        r = run_map(path, args.starts, rng)
        worst = max(worst, r["residual"])
        line = (f"| {r['map']} | {r['shape']} | {r['n']} | {r['kind']} | {r['t_fact']:.2f} | {r['mem']:.0f} "
                f"| {r['t_exact'] * 1e3:.1f} | {r['t_double'] * 1e3:.1f} | {r['t_dij'] * 1e3:.1f} "
                f"| {r['t_exact'] / r['t_dij']:.2f} | {r['t_exact'] / r['t_double']:.2f} "
                f"| {100 * r['s_double']:.0f}% | {100 * r['s_exact']:.0f}% | {r['residual']:.1e} | {r['min_log']:.0f} |")
        print(line, flush=True)
        lines.append(line)
    tail = f"\nworst residual: {worst:.2e}"
    print(tail)
    if args.out:
        args.out.write_text("\n".join(lines) + "\n" + tail + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
