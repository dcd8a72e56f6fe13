"""Scale benchmark (issue 13): warehouse-sized maps side by side, one fresh process per map.

Maps (``--maps``, default the four of the issue; the small ones prove the harness):

    random2048     2048² random 20% obstacles (generate.random_obstacles, seed 0)
    maze2048       2048² maze with 1-cell corridors (generate.maze(1023, 1), padded)
    warehouse4096  4096² warehouse, 5 cm cells (bench/warehouse.py, seed 0)
    building6711   6711x2394 warehouse-shaped building (bench/warehouse.py, seed 0)
    random512, random1024, warehouse2048   smaller, for trying the harness

Per map, in a fresh subprocess (so peak RSS is the map's own; VmHWM is reset after
the map is generated, the baseline is the RSS just before ``Planner()``):

* **ready**: ``Planner(grid)`` + ``verify()`` (the factor is settled: a switch to the
  log-domain factor happens here), wall and CPU seconds;
* **peak RSS** during ready, in GiB and bytes per free cell above the baseline, beside
  the planner's own ``nbytes``, its ``peak_bytes`` when it reports one, and the
  service's estimate (``mu_service.budget.estimate_map``, the one ``--memory-mb``
  uses);
* **field** of 3 goals (best of ``--repeat``), against ``scipy.sparse.csgraph.dijkstra``
  single-source on the same graph (the planner's moves, 1 and √2), interleaved;
* **20-cell updates**: closing an aisle (a pallet closes the 1 m left by another) and
  opening a door (a closed 1 m door) on warehouses; closing / opening the 20 cells
  nearest the map's centre on the random map and the maze; each from the ready
  planner: ``updated()`` plus the cached goal's new field;
* **ascent success** from ``--starts`` random starts connected to the goal (greedy
  ascent on the exact field, the planner's moves);
* **worst residual** over every field computed.

The load average is printed at the start and the end of every map.  A loading section
times ``GridMap.load`` of the building as a ROS YAML + PGM pair in a fresh process,
with its parts (Pillow decode, classification, the GridMap copy, ``free_space_hash``).

    python bench/scale.py [--maps random2048 maze2048 warehouse4096 building6711]
                          [--repeat 3] [--starts 200] [--check] [--no-load] [--mode auto|double|log]
                          [--out bench/results/scale.md]

``--out`` replaces the text between ``<!-- scale.py: begin -->`` and
``<!-- scale.py: end -->`` in that file (the prose around it stays), or writes the file.
Multi-GB maps: run under ``flock -x /tmp/quiet.lock`` when the figures are committed.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BEGIN, END = "<!-- scale.py: begin -->", "<!-- scale.py: end -->"


# ----------------------------------------------------------------------- maps
def _random(n: int) -> dict[str, Any]:
    from mu_service.planner.generate import random_obstacles

    occ = random_obstacles(n, n, 0.2, seed=0)
    return _centre_updates(occ, f"{n}² random 20%")


def _maze(n: int) -> dict[str, Any]:
    from mu_service.planner.generate import maze

    m = maze((n - 1) // 2, 1, seed=0)
    occ = np.ones((n, n), dtype=bool)
    occ[:m.shape[0], :m.shape[1]] = m
    return _centre_updates(occ, f"{n}² maze, 1-cell corridors")


def _warehouse(h: int, w: int, what: str) -> dict[str, Any]:
    sys.path.insert(0, str(HERE))
    from warehouse import warehouse

    wh = warehouse(h, w, seed=0)
    return dict(occ=wh.occupied, what=what, goal=wh.goal,
                updates=[("close an aisle", wh.pinch, True), ("open a door", wh.door, False)])


def _nearest(occ: np.ndarray, centre: tuple[int, int], blocked: bool, k: int = 20) -> tuple[np.ndarray, np.ndarray]:
    r0, c0 = centre
    win = 40
    sub = occ[r0 - win:r0 + win, c0 - win:c0 + win]
    cand = np.argwhere(sub == blocked)
    d = (cand[:, 0] - win) ** 2 + (cand[:, 1] - win) ** 2
    pick = cand[np.argsort(d, kind="stable")[:k]]
    return pick[:, 0] + r0 - win, pick[:, 1] + c0 - win


def _centre_updates(occ: np.ndarray, what: str) -> dict[str, Any]:
    h, w = occ.shape
    centre = (h // 2, w // 2)
    close = _nearest(occ, centre, False)
    opened = _nearest(occ, centre, True)
    # the goal: a free cell 30 cells from the centre, away from both
    free = np.argwhere(~occ[h // 2 - 60:h // 2 + 60, w // 2 - 60:w // 2 + 60]) + [h // 2 - 60, w // 2 - 60]
    d = np.abs(np.hypot(free[:, 0] - centre[0], free[:, 1] - centre[1]) - 30)
    goal = tuple(int(v) for v in free[int(np.argmin(d))])
    return dict(occ=occ, what=what, goal=goal,
                updates=[("close 20 cells", close, True), ("open 20 cells", opened, False)])


MAPS: dict[str, Callable[[], dict[str, Any]]] = {
    "random2048": lambda: _random(2048),
    "maze2048": lambda: _maze(2048),
    "warehouse4096": lambda: _warehouse(4096, 4096, "4096² warehouse"),
    "building6711": lambda: _warehouse(2394, 6711, "6711x2394 warehouse-shaped building"),
    "random512": lambda: _random(512),
    "random1024": lambda: _random(1024),
    "warehouse2048": lambda: _warehouse(2048, 2048, "2048² warehouse"),
}
DEFAULT_MAPS = ["random2048", "maze2048", "warehouse4096", "building6711"]


# ------------------------------------------------------------------- helpers
def rss() -> tuple[int, int]:
    """(VmRSS, VmHWM) bytes of this process."""
    out = [0, 0]
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                out[0] = int(line.split()[1]) * 1024
            elif line.startswith("VmHWM:"):
                out[1] = int(line.split()[1]) * 1024
    return out[0], out[1]


def reset_peak() -> bool:
    """Reset VmHWM to the current RSS (Linux clear_refs 5); False if not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def load() -> float:
    return os.getloadavg()[0]


def graph(free: np.ndarray, moves: np.ndarray) -> Any:
    """The planner's move graph (each undirected edge once: E, S, SE, SW), weights 1 and √2."""
    import scipy.sparse as sp

    from mu_service.planner.operator import NEIGHBOURS

    h, w = free.shape
    idx = np.full(free.shape, -1, dtype=np.int64)
    idx[free] = np.arange(int(free.sum()))
    rows, cols, wts = [], [], []
    for d in (1, 2, 5, 6):  # E, S, SE, SW
        dr, dc = NEIGHBOURS[d]
        has = ((moves >> d) & 1).astype(bool) & free
        r, c = np.nonzero(has)
        rows.append(idx[r, c].astype(np.int32))
        cols.append(idx[r + dr, c + dc].astype(np.int32))
        wts.append(np.full(len(r), np.sqrt(2.0) if dr and dc else 1.0))
        del has, r, c
    n = int(free.sum())
    g = sp.csr_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return g, idx


def best(fn: Callable[[], Any], repeat: int) -> tuple[float, float, Any]:
    b, cpu, out = np.inf, 0.0, None
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        t, c = time.perf_counter() - t0, time.process_time() - c0
        if t < b:
            b, cpu = t, c
    return b, cpu, out


# -------------------------------------------------------------------- worker
def run_map(name: str, repeat: int, n_starts: int, check: bool, mode: str = "auto") -> dict[str, Any]:
    from scipy.sparse.csgraph import dijkstra

    from mu_service.budget import KEEP_DEFAULT, estimate_map
    from mu_service.planner import Planner
    from mu_service.planner import _kernels as K

    res: dict[str, Any] = dict(map=name, load_start=load())
    w = np.zeros((40, 40), dtype=bool)
    w[::7, ::5] = True
    Planner(w).updated(w.T.copy() if w.shape[0] == w.shape[1] else w).field((1, 1))  # JIT warm-up
    t0 = time.perf_counter()
    spec = MAPS[name]()
    occ = spec.pop("occ")
    res.update(what=spec["what"], shape=list(occ.shape), gen_s=time.perf_counter() - t0)
    n = int((~occ).sum())
    res["n_free"] = n
    t0 = time.perf_counter()
    est = estimate_map(occ)
    res["estimate_s"] = time.perf_counter() - t0
    res["estimate_peak"] = est.total(KEEP_DEFAULT)
    res["estimate_resident"] = est.resident(KEEP_DEFAULT)
    del est
    gc.collect()
    base, _ = rss()
    res["hwm_reset"] = reset_peak()
    c0, t0 = time.process_time(), time.perf_counter()
    p = Planner(occ, mode=mode)
    res["factor_s"] = time.perf_counter() - t0
    kind = p.verify()
    res["ready_s"] = time.perf_counter() - t0
    res["ready_cpu"] = time.process_time() - c0
    now, hwm = rss()
    res.update(rss_base=base, hwm_ready=hwm, rss_ready=now, kind=kind, nbytes=int(p.nbytes),
               peak_bytes=int(getattr(p, "peak_bytes", 0) or 0), tiny=int(getattr(p.factor, "tiny", 0)),
               choice=str(getattr(p, "factor_choice", "") or ""),
               factor_info={k: v for k, v in (getattr(p.factor, "stats", None) or {}).items()
                            if isinstance(v, (int, float, str))})
    print(f"  {name}: ready in {res['ready_s']:.1f} s ({kind}), peak RSS {hwm / 2**30:.2f} GiB", file=sys.stderr,
          flush=True)
    # fields against Dijkstra on the same graph, interleaved
    rng = np.random.default_rng(1)
    free = np.argwhere(p.free)
    goals = [tuple(spec["goal"])] + [tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False)]
    G, idx = graph(p.free, p.moves)
    worst = 0.0
    rows = []
    for g in goals:
        tf = td = np.inf
        f = None
        for _ in range(repeat):
            t, _c, f = best(lambda g=g: p.field(g), 1)
            tf = min(tf, t)
            t, _c, _ = best(lambda g=g: dijkstra(G, directed=False, indices=int(idx[g])), 1)
            td = min(td, t)
        worst = max(worst, f.residual)
        fin = f.log_mu[np.isfinite(f.log_mu)]
        rows.append(dict(goal=list(g), field_s=tf, dijkstra_s=td, residual=f.residual, min_log=float(fin.min()),
                         method=f.method))
    res["fields"] = rows
    del G
    gc.collect()
    # ascent success from random starts connected to the goal
    f = p.field(goals[0])
    fin = np.argwhere(np.isfinite(f.log_mu) & p.free)
    starts = fin[rng.choice(len(fin), min(n_starts, len(fin)), replace=False)]
    out = np.empty((p.n_free + 1, 2), dtype=np.int64)
    ok = 0
    t0 = time.perf_counter()
    for r, c in starts:
        ok += K.ascend(f.log_mu, p.moves, f.goal_mask, int(r), int(c), p.n_free + 1, out) > 0
    res.update(ascent_ok=int(ok), ascent_n=len(starts), ascent_s=time.perf_counter() - t0)
    del out
    # 20-cell updates from the ready planner, the goal's field cached before
    ups = []
    for label, (rr, cc), close in spec["updates"]:
        new = occ.copy()
        new[rr, cc] = close
        new[goals[0]] = False
        changed = int((new != occ).sum())
        t0 = time.perf_counter()
        q = p.updated(new)
        t1 = time.perf_counter()
        fq = q.field(goals[0])
        t2 = time.perf_counter()
        worst = max(worst, fq.residual)
        row = dict(update=label, cells=changed, updated_s=t1 - t0, field_s=t2 - t1, total_s=t2 - t0,
                   kind=q.factor_kind, recomputed=int(getattr(q.factor, "recomputed", -1)),
                   nodes=int(len(getattr(getattr(q.factor, "tree", None), "kind", []))), residual=fq.residual)
        if check:
            fresh = Planner(new, mode=mode).field(goals[0])
            a, b = fq.log_mu, fresh.log_mu
            same = bool(np.array_equal(np.isfinite(a), np.isfinite(b)))
            m = np.isfinite(b)
            row["vs_fresh"] = float(np.abs(a[m] - b[m]).max() / max(1.0, np.abs(b[m]).max())) if same else None
        ups.append(row)
        del q, fq, new
        gc.collect()
    res["updates"] = ups
    res["worst_residual"] = worst
    res["hwm_end"] = rss()[1]
    res["load_end"] = load()
    return res


def run_load(repeat: int) -> dict[str, Any]:
    """GridMap.load of the 6711x2394 building as ROS YAML + PGM, with its parts."""
    sys.path.insert(0, str(HERE))
    from warehouse import warehouse, write_ros

    res: dict[str, Any] = dict(load_start=load())
    with tempfile.TemporaryDirectory() as tmp:
        wh = warehouse(2394, 6711, seed=0, margin=40)
        yaml = write_ros(Path(tmp) / "building", wh.occupied, unknown=wh.unknown)
        del wh
        gc.collect()
        code = f"""
import json, time, sys
t0 = time.perf_counter()
from mu_service.planner import GridMap
t1 = time.perf_counter()
g = GridMap.load({str(yaml)!r})
t2 = time.perf_counter()
h = g.free_space_hash()
t3 = time.perf_counter()
hwm = [int(l.split()[1]) * 1024 for l in open('/proc/self/status') if l.startswith('VmHWM')][0]
print(json.dumps(dict(import_s=t1 - t0, first_s=t2 - t1, hash_s=t3 - t2, hwm=hwm, n_free=g.n_free,
                      shape=list(g.shape))))
"""
        first = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                          check=True).stdout)
        res.update(first)
        from mu_service.planner import GridMap
        from mu_service.planner import mapfiles as G
        from PIL import Image

        png = Path(tmp) / "building.pgm"
        parts = dict(decode=np.inf, classify=np.inf, gridmap=np.inf, hash=np.inf, total=np.inf)
        for _ in range(repeat):
            t0 = time.perf_counter()
            with Image.open(png) as im:
                im.load()
                arr = np.asarray(im)
            t1 = time.perf_counter()
            occ, unk = G._by_table(G._classify, arr, None, 255.0, mode="trinary", negate=False,
                                   occupied_thresh=0.65, free_thresh=0.25)
            t2 = time.perf_counter()
            g = GridMap(occupied=occ | unk, resolution=0.05, unknown=unk)
            t3 = time.perf_counter()
            g.free_space_hash()
            t4 = time.perf_counter()
            GridMap.load(yaml)
            t5 = time.perf_counter()
            for k, v in (("decode", t1 - t0), ("classify", t2 - t1), ("gridmap", t3 - t2), ("hash", t4 - t3),
                         ("total", t5 - t4)):
                parts[k] = min(parts[k], v)
        res["parts"] = parts
    res["load_end"] = load()
    return res


# ---------------------------------------------------------------------- table
def fmt_bytes(b: float) -> str:
    return f"{b / 2**30:.2f} GiB" if b >= 2**30 else f"{b / 2**20:.0f} MiB"


def table(results: list[dict[str, Any]], loadres: dict[str, Any] | None, args: argparse.Namespace) -> list[str]:
    out = []
    out.append(f"`python bench/scale.py --maps {' '.join(args.maps)} --repeat {args.repeat} --starts {args.starts}"
               f"{' --check' if args.check else ''}{'' if args.mode == 'auto' else ' --mode ' + args.mode}`: {os.cpu_count()} cores; one fresh process per map; "
               f"load average (1, 5, 15 min) {args.uptime_start} at the start, "
               f"{' '.join(f'{v:.2f}' for v in os.getloadavg())} at the end, and the 1-minute one at each "
               f"map's start and end in the table.")
    out.append("")
    out.append("| map | free cells | ready s (cpu) | factor | peak RSS | peak B/free cell | resident B/cell "
               "(planner) | estimate B/cell (service) | field s | Dijkstra s | field / Dijkstra "
               "| ascent success | worst residual | load |")
    out.append("|" + "---|" * 14)
    for r in results:
        if "error" in r:
            out.append(f"| {r['map']} | failed: {r['error']} |" + " |" * 12)
            continue
        n = r["n_free"]
        peak = (r["hwm_ready"] - r["rss_base"]) / n
        tf = min(f["field_s"] for f in r["fields"])
        tfm = max(f["field_s"] for f in r["fields"])
        td = min(f["dijkstra_s"] for f in r["fields"])
        tdm = max(f["dijkstra_s"] for f in r["fields"])
        ratio = max(f["field_s"] / f["dijkstra_s"] for f in r["fields"])
        h, w = r["shape"]
        kind = r["kind"] + (f", tiny {r['tiny']}" if r["tiny"] else "")
        out.append(
            f"| {r['what']} ({w}x{h}) | {n:,} | **{r['ready_s']:.1f}** ({r['ready_cpu']:.1f}) | {kind} "
            f"| {fmt_bytes(r['hwm_ready'])} | **{peak:.0f}** | {r['nbytes'] / n:.0f} | {r['estimate_peak'] / n:.0f} "
            f"| {tf:.2f}–{tfm:.2f} | {td:.2f}–{tdm:.2f} | **{ratio:.2f}** "
            f"| {r['ascent_ok']}/{r['ascent_n']} | {r['worst_residual']:.1e} | {r['load_start']:.1f}–{r['load_end']:.1f} |")
    out.append("")
    out.append("Peak RSS: VmHWM of the map's process during `Planner()` + `verify()` (reset after the map was "
               "generated); B/free cell: above the RSS just before `Planner()`. Resident: `Planner.nbytes`. "
               "Estimate: `mu_service.budget.estimate_map` (resident + factorization transient, the figure "
               "`--memory-mb` admits a map on). Field: exact field of 3 goals, best of the repeats; Dijkstra: "
               "`scipy.sparse.csgraph.dijkstra` single source on the planner's move graph (1, √2), interleaved "
               "with the fields; the ratio is the worst goal's.")
    out.append("")
    out.append("**20-cell updates** (from the ready planner; `updated()` + the cached goal's new field):")
    out.append("")
    out.append("| map | update | cells | total s | updated s | field s | fronts recomputed | factor | residual "
               + ("| vs fresh |" if args.check else "|"))
    out.append("|" + "---|" * (10 if args.check else 9))
    for r in results:
        for u in r.get("updates", []):
            rec = f"{u['recomputed']}/{u['nodes']}" if u["recomputed"] >= 0 else "– (refactorized)"
            line = (f"| {r['what']} | {u['update']} | {u['cells']} | **{u['total_s']:.2f}** | {u['updated_s']:.2f} "
                    f"| {u['field_s']:.2f} | {rec} | {u['kind']} | {u['residual']:.1e} |")
            if args.check:
                line += f" {u['vs_fresh']:.1e} |" if u.get("vs_fresh") is not None else " support differs |"
            out.append(line)
    out.append("")
    out.append("Per goal: field s / Dijkstra s (residual, min log u, method):")
    out.append("")
    for r in results:
        if "fields" in r:
            out.append(f"* {r['what']}: " + "; ".join(
                f"{tuple(f['goal'])} {f['field_s']:.3f} / {f['dijkstra_s']:.3f} ({f['residual']:.1e}, "
                f"{f['min_log']:.0f}, {f['method']})" for f in r["fields"])
                + f"; map generated in {r['gen_s']:.0f} s, estimated in {r['estimate_s']:.1f} s"
                + (f"; factor: {r['factor_info']}" if r.get("factor_info") else "")
                + (f"; factor choice: {r['choice']}" if r.get("choice") else ""))
    if loadres is not None and "error" in loadres:
        out.append("")
        out.append(f"**Loading** the 6711x2394 building as a ROS YAML + PGM: failed ({loadres['error']}).")
    elif loadres is not None:
        p = loadres["parts"]
        out.append("")
        out.append("**Loading** the 6711x2394 building as a ROS YAML + 8-bit PGM (trinary, unknown outside the "
                   f"walls), {loadres['n_free']:,} free cells:")
        out.append("")
        out.append("| fresh process: import | first `GridMap.load` | `free_space_hash` | peak RSS | best of "
                   f"{args.repeat}: Pillow decode | classification | GridMap (copy) | hash | `GridMap.load` | load |")
        out.append("|" + "---|" * 10)
        out.append(f"| {loadres['import_s']:.2f} s | **{loadres['first_s']:.2f} s** | {loadres['hash_s']:.3f} s "
                   f"| {fmt_bytes(loadres['hwm'])} | {p['decode']:.3f} s | {p['classify']:.3f} s | {p['gridmap']:.3f} s "
                   f"| {p['hash']:.3f} s | **{p['total']:.3f} s** | {loadres['load_start']:.1f}–{loadres['load_end']:.1f} |")
    return out


def write_out(path: Path, lines: list[str]) -> None:
    block = "\n".join([BEGIN, *lines, END]) + "\n"
    if path.exists():
        text = path.read_text()
        if BEGIN in text and END in text:
            a, b = text.index(BEGIN), text.index(END) + len(END)
            path.write_text(text[:a] + block.rstrip("\n") + text[b:])
            return
    path.write_text("# Scale: warehouse-sized maps (issue 13)\n\n" + block)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", nargs="+", default=DEFAULT_MAPS, choices=sorted(MAPS), metavar="MAP",
                    help=f"maps to run (default: {' '.join(DEFAULT_MAPS)}; also {', '.join(sorted(set(MAPS) - set(DEFAULT_MAPS)))})")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--starts", type=int, default=200)
    ap.add_argument("--check", action="store_true", help="compare every updated field with a fresh planner's")
    ap.add_argument("--no-load", action="store_true", help="skip the loading benchmark")
    ap.add_argument("--mode", default="auto", choices=["auto", "double", "log"],
                    help="Planner(mode=...): auto (default) takes the scalar log factor on 1-2 cell mazes")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        res = run_load(args.repeat) if args.worker == "load" else run_map(args.worker, args.repeat, args.starts,
                                                                           args.check, args.mode)
        args.json.write_text(json.dumps(res))
        return 0
    args.uptime_start = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"{os.cpu_count()} cores, load average {args.uptime_start}", file=sys.stderr)
    results = []
    for name in args.maps:
        print(f"{name} ...", file=sys.stderr, flush=True)
        results.append(_subprocess(name, args))
    loadres = None if args.no_load else _subprocess("load", args)
    lines = table(results, loadres, args)
    print("\n".join(lines))
    if args.out:
        write_out(args.out, lines)
    return 0


def _subprocess(name: str, args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as fh:
        out = Path(fh.name)
    try:
        cmd = [sys.executable, __file__, "--worker", name, "--json", str(out), "--repeat", str(args.repeat),
               "--starts", str(args.starts), "--mode", args.mode] + (["--check"] if args.check else [])
        r = subprocess.run(cmd, text=True, stdout=subprocess.PIPE)
        if r.returncode != 0:
            return dict(map=name, error=f"exit status {r.returncode}")
        return json.loads(out.read_text())
    finally:
        out.unlink(missing_ok=True)


if __name__ == "__main__":
    sys.exit(main())
