#!/usr/bin/env python
"""Path quality (issue 14): corner rules on Moving AI, costs on a warehouse, smooth paths.

1. **Moving AI, per corner rule** ("allow", the paper's; "no-squeeze", the default;
   "forbid", Moving AI's own).  Every map of ``../shared/benchmarks/movingai`` with a
   ``.scen`` file; ``--per-scen`` scenarios of each scen file, evenly spread over it (so
   over its buckets).  For each rule: success (a plan that ends at the goal), paths with
   diagonal squeezes (between two blocked cells) and corner cuts (past one), paths
   shorter than the published optimum (computed without corner cutting; legacy scen
   files round it to about 6 digits, so "shorter" means by more than 0.005), the length
   ratio to the optimum by map family (median, p90, max), and the regions Moving AI's
   connectivity keeps apart (its moves are those of "forbid": the 4-connected
   components): for each scenario goal's field, whether the cells it reaches are
   exactly the goal's component ("components equal") or some cell of another component
   is reached (a plan between regions Moving AI keeps apart).
2. **A warehouse with inflation costs vs binary planning**: a crop of bigops'
   generated warehouse (``bench/warehouse.py``, 5 cm cells), Nav2 inflation costs from
   a robot profile (inscribed radius, inflation radius, cost_scaling_factor); the same
   start/goal pairs planned on the cost layer and on the binary map of the same
   footprint (the inscribed cells blocked, no graded costs): mean clearance (metres to
   the nearest obstacle over the path's cells), mean cost along the path (the layer's
   cost of its cells), length and the cost-aware path's overhead.
3. **Discrete vs smooth paths** on the paper's workspaces and a few Moving AI maps
   (length, turning, d_min, d_avg), per stencil.

    python bench/path_quality.py                         # -> bench/results/path_quality.md
    python bench/path_quality.py --per-scen 4 --out /tmp/pq.md --skip-smooth   # quick

The figures committed in bench/results/ were run under ``flock -x /tmp/quiet.lock``; the
load average before and after is printed in the file.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy import ndimage

from mu_service.planner import GridMap, NoValidPath, Planner, PlannerError
from mu_service.planner.metrics import corner_moves, obstacle_distance
from mu_service.planner.smooth import path_length, smooth_path, total_turning

ROOT = Path(__file__).resolve().parents[1]


def _shared() -> Path:
    """``../shared/benchmarks/movingai`` beside the checkout (or a worktree's main checkout);
    ``MU_MOVINGAI`` overrides."""
    env = os.environ.get("MU_MOVINGAI")
    if env:
        return Path(env)
    for base in (ROOT.parent, ROOT.parent.parent):
        cand = base / "shared" / "benchmarks" / "movingai"
        if cand.exists():
            return cand
    return ROOT.parent / "shared" / "benchmarks" / "movingai"


SHARED = _shared()
#: robot profiles of the warehouse section: (label, inscribed radius, inflation radius,
#: cost_scaling_factor), metres
PROFILES = (("Nav2's defaults (robot_radius 0.22, inflation_radius 0.55, cost_scaling_factor 3)", 0.22, 0.55, 3.0),
            ("a wide inflation (inscribed 0.3, inflation_radius 1.0, cost_scaling_factor 3)", 0.3, 1.0, 3.0))
RULES = ("allow", "no-squeeze", "forbid")
#: legacy scen files give the optimum to about 6 significant digits (errors up to 0.005)
SHORTER_TOL = 0.005
SMOOTH_MAPS = [ROOT / "maps" / n for n in ("local_minimum.png", "cave.png", "scattered.png")] + [
    SHARED / n for n in ("den312d.map", "room-64-64-8.map", "random-64-64-10.map", "warehouse-10-20-10-2-1.map")]


READING_MOVINGAI = [
    "Reading: Moving AI's optimal lengths assume its own rule, \"forbid\" (no corner cutting).  Under"
    " \"allow\" and \"no-squeeze\" a path can beat the published optimum only by cutting corners, which"
    " both allow (\"allow\" also squeezes between two blocked cells and reaches cells Moving AI keeps in"
    " other components, through diagonal gaps); under \"forbid\" no path cuts a corner, none is shorter"
    " than the optimum, and the cells each goal's field reaches are exactly its 4-connected component, as"
    " under \"no-squeeze\" (an allowed diagonal there always has a free orthogonal cell).  The"
    " μ-planner does not minimise length: its field is a harmonic function (the probability that a random"
    " walk reaches the goal), so its ascent prefers wide passages; the median ratio is about 1.05, with a"
    " long tail on the street maps, where a wide avenue beats a narrow shortcut.",
]
READING_WAREHOUSE = [
    "Reading: with Nav2's default profile the cost-aware paths meet less than half the binary paths' cost"
    " for a few per cent more length.  With a 1 m inflation radius every 1.5 m aisle costs at least 65 in"
    " its middle, a floor no path avoids, so the ratio stays above 0.5 there although the paths keep"
    " further from the racks.",
]


def uptime() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover
        return "?"


def family(name: str) -> str:
    n = name.lower()
    for key, fam in (("maze", "maze"), ("room", "rooms"), ("random", "random"), ("warehouse", "warehouse"),
                     ("empty", "empty")):
        if key in n:
            return fam
    if any(c in name for c in ("Berlin", "Boston", "Paris", "Moscow", "NewYork", "Sydney")):
        return "street"
    return "game"


def read_scen(path: Path, per_scen: int) -> tuple[str, list[tuple[tuple[int, int], tuple[int, int], float]]]:
    """(map file name, evenly spread scenarios ((row, col) start, goal, optimum))."""
    rows = []
    name = ""
    for line in path.read_text().splitlines()[1:]:
        parts = line.split("\t")
        if len(parts) < 9:
            continue
        name = os.path.basename(parts[1])
        sx, sy, gx, gy = (int(v) for v in parts[4:8])
        rows.append(((sy, sx), (gy, gx), float(parts[8])))
    if per_scen and len(rows) > per_scen:
        idx = np.linspace(0, len(rows) - 1, per_scen).round().astype(int)
        rows = [rows[i] for i in sorted(set(idx.tolist()))]
    return name, rows


def q(vals: list[float], p: float) -> float:
    return float(np.percentile(vals, p)) if vals else float("nan")


# ------------------------------------------------------------- 1. Moving AI
def movingai(per_scen: int, log) -> list[str]:  # type: ignore[no-untyped-def]
    scen_files = sorted(SHARED.glob("*.scen"))
    by_map: dict[str, list] = defaultdict(list)
    for sf in scen_files:
        name, rows = read_scen(sf, per_scen)
        if (SHARED / name).exists():
            by_map[name] += rows
        else:
            log(f"  (skipped {sf.name}: its map {name} is not here)")
    stats = {r: defaultdict(float) for r in RULES}
    ratios: dict[str, dict[str, list[float]]] = {r: defaultdict(list) for r in RULES}
    worst: dict[str, tuple[float, str]] = {r: (0.0, "") for r in RULES}
    maps_equal = {r: 0 for r in RULES}
    t_all = time.perf_counter()
    for i, (name, rows) in enumerate(sorted(by_map.items())):
        grid = GridMap.load(SHARED / name)
        occ = grid.occupied
        mai, _ = ndimage.label(~occ)  # Moving AI's connectivity: 4-connected
        fam = family(name)
        t0 = time.perf_counter()
        for rule in RULES:
            s = stats[rule]
            p = Planner(grid, corners=rule)
            p.verify()
            equal_here = True
            fields: dict[tuple[int, int], object] = {}
            for start, goal, opt in rows:
                s["scenarios"] += 1
                try:
                    f = fields.get(goal)
                    if f is None:
                        f = fields[goal] = p.field(goal)
                        reach = np.isfinite(f.log_mu)  # type: ignore[attr-defined]
                        comp = (mai == mai[goal]) & ~occ
                        s["fields"] += 1
                        if not np.array_equal(reach, comp):
                            equal_here = False
                            if np.any(reach & ~comp):
                                s["fields reaching other components"] += 1
                                s["cells reached in other components"] += int(np.count_nonzero(reach & ~comp))
                    plan = p.plan(start, goal, field=f)  # type: ignore[arg-type]
                except (NoValidPath, PlannerError):
                    s["failed"] += 1
                    continue
                if plan.cells[-1] != goal:  # pragma: no cover - the ascent ends at the goal
                    s["failed"] += 1
                    continue
                s["succeeded"] += 1
                sq, cut = corner_moves(plan.cells, occ)
                s["paths with squeezes"] += sq > 0
                s["squeeze moves"] += sq
                s["paths with corner cuts"] += cut > 0
                s["corner-cut moves"] += cut
                if opt > 0:
                    r = plan.length / opt
                    ratios[rule][fam].append(r)
                    ratios[rule]["all"].append(r)
                    if plan.length < opt - SHORTER_TOL:
                        s["shorter than the optimum"] += 1
                    if r > worst[rule][0]:
                        worst[rule] = (r, f"{name} {start}->{goal}")
            maps_equal[rule] += equal_here
        log(f"  [{i + 1}/{len(by_map)}] {name} {grid.shape[0]}x{grid.shape[1]} ({fam}), {len(rows)} scenarios, "
            f"3 rules in {time.perf_counter() - t0:.1f} s")
    out = [f"{len(by_map)} maps with scen files, {int(stats['forbid']['scenarios'])} scenarios per rule "
           f"({per_scen} per scen file, evenly spread), {time.perf_counter() - t_all:.0f} s.", ""]
    out.append("| | " + " | ".join(f"`{r}`" for r in RULES) + " |")
    out.append("|---|" + "---|" * len(RULES))

    def row(label: str, fn) -> None:  # type: ignore[no-untyped-def]
        out.append(f"| {label} | " + " | ".join(fn(r) for r in RULES) + " |")

    row("success", lambda r: f"{int(stats[r]['succeeded'])} / {int(stats[r]['scenarios'])} "
                             f"({100 * stats[r]['succeeded'] / max(1, stats[r]['scenarios']):.1f} %)")
    row("paths with diagonal squeezes (moves)",
        lambda r: f"{int(stats[r]['paths with squeezes'])} ({int(stats[r]['squeeze moves'])})")
    row("paths with corner cuts (moves)",
        lambda r: f"{int(stats[r]['paths with corner cuts'])} ({int(stats[r]['corner-cut moves'])})")
    row("paths shorter than the published optimum", lambda r: f"{int(stats[r]['shorter than the optimum'])}")
    row("maps whose components equal Moving AI's",
        lambda r: f"{maps_equal[r]} / {len(by_map)}")
    row("goal fields reaching another component (cells)",
        lambda r: f"{int(stats[r]['fields reaching other components'])} / {int(stats[r]['fields'])} "
                  f"({int(stats[r]['cells reached in other components'])})")
    out += ["", "Length / published optimum, by map family (median / p90 / max):", ""]
    fams = sorted({f for r in RULES for f in ratios[r] if f != "all"}) + ["all"]
    out.append("| family | scenarios | " + " | ".join(f"`{r}`" for r in RULES) + " |")
    out.append("|---|---|" + "---|" * len(RULES))
    for fam in fams:
        n = len(ratios["forbid"][fam])
        cells = [f"{q(ratios[r][fam], 50):.3f} / {q(ratios[r][fam], 90):.3f} / {max(ratios[r][fam], default=float('nan')):.3f}"
                 for r in RULES]
        out.append(f"| {fam} | {n} | " + " | ".join(cells) + " |")
    out += ["", "Longest path relative to its optimum: " + "; ".join(
        f"`{r}` {worst[r][0]:.3f} ({worst[r][1]})" for r in RULES) + ".", ""] + READING_MOVINGAI
    return out


# ------------------------------------------------------------ 2. warehouse
def warehouse_costs(pairs: int, log) -> list[str]:  # type: ignore[no-untyped-def]
    sys.path.insert(0, str(ROOT / "bench"))
    from warehouse import warehouse  # bigops' generator

    wh = warehouse(1600, 1600, seed=3)
    r0, c0, h, w = 300, 200, 800, 1000  # a 40 x 50 m crop: halls, racks, aisles, doors
    occ = np.ascontiguousarray(wh.occupied[r0:r0 + h, c0:c0 + w])
    res = wh.resolution
    dist_m = obstacle_distance(occ) * res
    out = [f"A {h}x{w} crop (40 x 50 m at {res} m) of `bench/warehouse.py`'s 1600x1600 warehouse (seed 3, "
           "aisles 1.5-3 m); Nav2's inflation-layer costs from a robot profile, the default cost_weight "
           "(3); binary planning = the same map with the inscribed cells blocked and no graded costs (the "
           f"same footprint).  {pairs} random start/goal pairs at least 15 m apart in the largest component, "
           "the same for both.", "",
           "| robot profile | planning | mean clearance (m) | min clearance (m) | mean cost along the path | "
           "path length (m) |", "|---|---|---|---|---|---|"]
    notes = []
    for label, inscribed, inflation, scaling in PROFILES:
        costed = GridMap(occ, resolution=res).with_inflation(inscribed, inflation, scaling)
        binary = GridMap(costed.occupied, resolution=res)
        cost = costed.cost.astype(np.float64)
        t0 = time.perf_counter()
        pc, pb = Planner(costed), Planner(binary)
        log(f"  warehouse {h}x{w}, {label}: factorized both in {time.perf_counter() - t0:.1f} s "
            f"({pc.n_free} free cells, factor {pc.factor_kind}/{pb.factor_kind})")
        lab, _ = ndimage.label(~costed.occupied)
        big = np.argmax(np.bincount(lab.ravel())[1:]) + 1
        cells = np.argwhere(lab == big)
        rng = np.random.default_rng(5)
        rows: dict[str, dict[str, list[float]]] = {"binary": defaultdict(list), "costs": defaultdict(list)}
        done = 0
        while done < pairs:
            a, b = cells[rng.integers(len(cells))], cells[rng.integers(len(cells))]
            if np.hypot(*(a - b)) * res < 15.0:
                continue
            start, goal = tuple(map(int, a)), tuple(map(int, b))
            for kind, p in (("binary", pb), ("costs", pc)):
                arr = p.plan(start, goal).array
                rows[kind]["clearance"].append(float(dist_m[arr[:, 0], arr[:, 1]].mean()))
                rows[kind]["min clearance"].append(float(dist_m[arr[:, 0], arr[:, 1]].min()))
                rows[kind]["cost"].append(float(cost[arr[:, 0], arr[:, 1]].mean()))
                rows[kind]["length"].append(float(p.plan(start, goal).length * res))
            done += 1
        for kind in ("binary", "costs"):
            r = rows[kind]
            out.append(f"| {label} | {kind} | {np.mean(r['clearance']):.3f} | {np.mean(r['min clearance']):.3f} | "
                       f"{np.mean(r['cost']):.1f} | {np.mean(r['length']):.2f} |")
        lb, lc = np.asarray(rows["binary"]["length"]), np.asarray(rows["costs"]["length"])
        overhead = lc / lb - 1.0
        ratio = np.mean(rows["costs"]["cost"]) / np.mean(rows["binary"]["cost"])
        floor = 252 * math.exp(-scaling * max(0.0, 0.75 - inscribed)) if 0.75 < inflation else 0.0
        notes.append(f"* {label}: mean cost along the path, costs / binary = **{ratio:.3f}** "
                     f"(target: at most 0.5); length overhead of the cost-aware paths: mean "
                     f"{100 * overhead.mean():.1f} %, median {100 * np.median(overhead):.1f} %, max "
                     f"{100 * overhead.max():.1f} %"
                     + (f"; the middle of a 1.5 m aisle already costs {floor:.0f} here, for any path" if floor else "")
                     + ".")
    return out + [""] + notes + [""] + READING_WAREHOUSE


# ------------------------------------------------------------- 3. smooth
def smooth_section(starts: int, log) -> list[str]:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(8)
    lines = ["| map | stencil | path | length | turning (rad) | d_min | d_avg |", "|---|---|---|---|---|---|---|"]
    for path in SMOOTH_MAPS:
        if not path.exists():
            continue
        grid = GridMap.load(path)
        free = np.argwhere(grid.free)
        goal = tuple(map(int, free[rng.integers(len(free))]))
        pick = None
        for st in ("uniform", "isotropic"):
            p = Planner(grid, stencil=st)
            f = p.field(goal)
            if pick is None:
                fin = np.argwhere(np.isfinite(f.log_mu) & grid.free)
                pick = fin[rng.choice(len(fin), starts)]
            vals: dict[str, list] = {"discrete": [], "smooth": []}
            for s in pick:
                plan = p.plan(tuple(map(int, s)), goal, field=f)
                vals["discrete"].append((plan.length, total_turning(plan.cells), plan.d_min, plan.d_avg))
                pts = smooth_path(f, p.free, plan.cells, moves=p.moves)
                d = [p.distance[int(round(y)), int(round(x))] for y, x in pts]
                vals["smooth"].append((path_length(pts), total_turning(pts), min(d), float(np.mean(d))))
            for kind, v in vals.items():
                a = np.mean(np.asarray(v), axis=0)
                lines.append(f"| {path.name} | {st} | {kind} | {a[0]:.2f} | {a[1]:.2f} | {a[2]:.2f} | {a[3]:.2f} |")
        log(f"  smooth: {path.name}")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-scen", type=int, default=36, help="scenarios per scen file (default 36)")
    ap.add_argument("--pairs", type=int, default=30, help="warehouse start/goal pairs (default 30)")
    ap.add_argument("--starts", type=int, default=20, help="starts per map of the smooth section")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "path_quality.md")
    ap.add_argument("--skip-movingai", action="store_true")
    ap.add_argument("--skip-warehouse", action="store_true")
    ap.add_argument("--skip-smooth", action="store_true")
    args = ap.parse_args()

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    load0, t0 = uptime(), time.perf_counter()
    Planner(np.zeros((4, 4), bool)).field((1, 1))  # JIT warm-up
    doc = ["# Path quality: corner rules, costs, smooth paths", "",
           f"Generated by `python bench/path_quality.py{' --per-scen ' + str(args.per_scen) if args.per_scen != 36 else ''}` "
           f"on {platform.machine()} / {os.cpu_count()} CPUs, Python {platform.python_version()}; "
           f"load average (1, 5, 15 min) before: {load0}.", ""]
    if not args.skip_movingai:
        if not SHARED.exists():
            log(f"no Moving AI data at {SHARED}: skipped")
        else:
            log("Moving AI, per corner rule:")
            doc += ["## 1. Moving AI, per corner rule", ""] + movingai(args.per_scen, log) + [""]
    if not args.skip_warehouse:
        log("warehouse with inflation costs:")
        doc += ["## 2. Warehouse: inflation costs vs binary planning", ""] + warehouse_costs(args.pairs, log) + [""]
    if not args.skip_smooth:
        log("discrete vs smooth:")
        doc += ["## 3. Discrete vs smooth paths", "",
                "Means over the same random connected starts, to one goal per map, per stencil (uniform: the "
                "paper's 1/8; isotropic: 4/20 straight, 1/20 diagonal), corner rule no-squeeze; lengths and "
                "obstacle distances in cells, turning = total absolute heading change.", ""]
        doc += smooth_section(args.starts, log) + [""]
    doc.append(f"Total {time.perf_counter() - t0:.0f} s; load average after: {uptime()}.")
    text = "\n".join(doc) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
