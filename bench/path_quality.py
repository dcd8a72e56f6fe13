"""Path quality: discrete vs smooth paths (and per stencil, where supported).

For the paper's workspaces (maps/) and a few shared Moving AI maps, plans from
random connected starts to a fixed goal and reports mean path length, total
turning angle (radians), d_min and d_avg (cells), for the discrete greedy path
and for the smooth gradient-following path.

    python bench/path_quality.py [--starts 20] [--out bench/results/path_quality.md]
"""

from __future__ import annotations

import argparse
import inspect
import sys
from pathlib import Path

import numpy as np

from mu_service.planner import GridMap, Planner
from mu_service.planner.smooth import path_length, smooth_path, total_turning

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "benchmarks" / "movingai"
MAPS = [ROOT / "maps" / n for n in ("local_minimum.png", "cave.png", "scattered.png")] + [
    SHARED / n for n in ("den312d.map", "room-64-64-8.map", "random-64-64-10.map", "warehouse-10-20-10-2-1.map")]


def stencils() -> list[str]:
    params = inspect.signature(Planner).parameters
    return ["uniform", "isotropic"] if "stencil" in params else ["uniform"]


def d_along(dist: np.ndarray, pts) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """d_min/d_avg of a polyline, sampling the obstacle distance of the nearest cell."""
    v = [dist[int(round(y)), int(round(x))] for y, x in pts]
    return float(min(v)), float(np.mean(v))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    rng = np.random.default_rng(8)
    head = "| map | stencil | path | length | turning (rad) | d_min | d_avg |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    print("\n".join(lines))
    for path in MAPS:
        if not path.exists():
            continue
        grid = GridMap.load(path)
        free = np.argwhere(grid.free)
        goal = tuple(map(int, free[rng.integers(len(free))]))
        starts = None
        for st in stencils():
            p = Planner(grid, stencil=st) if st != "uniform" else Planner(grid)
            f = p.field(goal)
            if starts is None:  # the same starts for every stencil (same free graph)
                fin = np.argwhere(np.isfinite(f.log_mu) & grid.free)
                starts = fin[rng.choice(len(fin), args.starts)]
            rows = {"discrete": [], "smooth": []}
            for s in starts:
                plan = p.plan(tuple(map(int, s)), goal, field=f)
                rows["discrete"].append((plan.length, total_turning(plan.cells), plan.d_min, plan.d_avg))
                pts = smooth_path(f, p.free, plan.cells, moves=p.moves)
                dm, da = d_along(p.distance, pts)
                rows["smooth"].append((path_length(pts), total_turning(pts), dm, da))
            for kind, vals in rows.items():
                a = np.mean(np.asarray(vals), axis=0)
                line = f"| {path.name} | {st} | {kind} | {a[0]:.2f} | {a[1]:.2f} | {a[2]:.2f} | {a[3]:.2f} |"
                print(line, flush=True)
                lines.append(line)
    if args.out:
        args.out.write_text(
            "Means over the same random connected starts, to one goal per map, for each stencil "
            "(uniform: the paper's 1/8; isotropic: 4/20 straight, 1/20 diagonal) and each path kind "
            "(discrete greedy ascent; smooth gradient-following, see mu_service.planner.smooth). "
            "Lengths and obstacle distances in cells, turning = total absolute heading change.\n\n"
            + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
