"""Scale benchmark (issue 6): factorization, per-goal field and update latency on
large maps, beside scipy SuperLU (MMD and our nested dissection) and the previous
core's scalar LDL^T; paths against the previous core.

Maps: ``random_obstacles(N, N, 0.2, seed=0)``.  SuperLU runs in symmetric
mode with diagonal pivots (see ``SUPERLU_SPD``).  Times are wall-clock, best of
``--repeat`` (the machine is shared: other processes' load inflates single
runs); ``cpu`` columns are the process CPU time of the best run.

    python bench/scale.py [--sizes 512 1024 2048] [--repeat 3] [--no-superlu]
                          [--out bench/results/scale.md]
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

from mu_service.planner import GridMap, Planner
from mu_service.planner.generate import random_obstacles
from mu_service.planner.operator import build_operator
from mu_service.planner.ordering import nested_dissection

ROOT = Path(__file__).resolve().parents[1]
MOVINGAI = ROOT.parent / "shared" / "benchmarks" / "movingai"
PATH_MAPS = ["random512-20-0.map", "Berlin_0_512.map", "den520d.map", "maze512-8-0.map", "warehouse-20-40-10-2-2.map",
             "AR0011SR.map"]


#: SuperLU on a symmetric positive definite matrix: diagonal pivots, symmetric
#: mode.  (With the default threshold pivoting, MMD_AT_PLUS_A takes 1.4 s at
#: 128² and 227 s at 256² on this machine, for the same fill.)
SUPERLU_SPD = dict(options=dict(SymmetricMode=True), diag_pivot_thresh=0.0)


def timed(fn, repeat):
    """(best wall seconds, CPU seconds of that run, last result)."""
    best, cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        gc.collect()
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        t, c = time.perf_counter() - t0, time.process_time() - c0
        if t < best:
            best, cpu = t, c
    return best, cpu, out


def peak_bytes(fn):
    gc.collect()
    tracemalloc.start()
    try:
        out = fn()
        return tracemalloc.get_traced_memory()[1], out
    finally:
        tracemalloc.stop()


def goal_cells(occ, k=3, seed=0):
    rng = np.random.default_rng(seed)
    free = np.argwhere(~occ)
    return [tuple(map(int, free[i])) for i in rng.choice(len(free), k, replace=False)]


# ------------------------------------------------------------------ sections
def factor_row(N, repeat, superlu, scalar):
    occ = random_obstacles(N, N, 0.2, seed=0)
    t, cpu, p = timed(lambda: Planner(occ), repeat)
    f = p.factor
    n = p.n_free
    peak, _ = peak_bytes(lambda: Planner(occ))
    solve_ws = 16 * occ.size  # the extended-exponent vector of a solve (mantissa, exponent per cell)
    row = dict(N=N, n=n, t=t, cpu=cpu, nnz=f.nnz / n, Lb=8 * f.nnz / n, Ub=8 * f.update_entries / n,
               total=(f.nbytes + solve_ws) / n, peak=peak / n, tiny=f.tiny)
    if scalar:
        A, _ = build_operator(~occ)
        from mu_service.planner.factor import Factorization

        t0 = time.perf_counter()
        perm = nested_dissection(~occ)
        F = Factorization(A, perm, mode="double")
        row["scalar"] = time.perf_counter() - t0
        row["scalar_nnz"] = F.nnz / n
        del F
    if superlu:
        A, _ = build_operator(~occ)
        A = A.tocsc()
        t0 = time.perf_counter()
        lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", **SUPERLU_SPD)
        row["mmd"] = time.perf_counter() - t0
        row["mmd_fill"] = (lu.L.nnz + lu.U.nnz) / 1e6
        del lu
        perm = nested_dissection(~occ)
        t0 = time.perf_counter()
        B = A[perm][:, perm].tocsc()
        lu = spla.splu(B, permc_spec="NATURAL", **SUPERLU_SPD)
        row["nd"] = time.perf_counter() - t0
        row["nd_fill"] = (lu.L.nnz + lu.U.nnz) / 1e6
        del lu, B
    return row, p, occ


def field_row(p, occ, repeat):
    worst, fields = 0.0, []
    for g in goal_cells(occ):
        t, cpu, f = timed(lambda g=g: p.field(g), repeat)
        worst = max(worst, t)
        fields.append((g, t, cpu, f, getattr(p.factor, "redone", "– (log factor)")))
    return worst, fields


def walled(N):
    """The random map with a wall across it (column 0.6 N) and a 20-cell door."""
    occ = random_obstacles(N, N, 0.2, seed=0)
    cw = int(0.6 * N)
    occ[:, cw] = True
    door = (int(0.3 * N), cw)
    occ[door[0]:door[0] + 20, cw] = False
    return occ, cw, door


def update_rows(N, repeat):
    """Update latency: ``updated()`` + the cached goal's new field + the plan."""
    occ, cw, (dr, _) = walled(N)
    goal = (int(0.3 * N) + 10, N - 5)
    start = (int(0.7 * N), 5)
    occ[goal] = occ[start] = False
    p = Planner(occ)
    p.field(goal)  # cached before the update
    rows = []
    cases = [("block the corridor (close the door)", lambda o: _set(o, slice(dr, dr + 20), cw, True))]
    for frac in (0.15, 0.5, 0.8):
        r0 = int(frac * N)
        cases.append((f"open a corridor (20-cell gap at row {r0})", lambda o, r0=r0: _set(o, slice(r0, r0 + 20), cw, False)))
    rng = np.random.default_rng(5)
    for _ in range(3):
        r, c = (int(x) for x in rng.integers(20, N - 20, 2))
        cases.append((f"close 4x5 free area at ({r},{c})", lambda o, r=r, c=c: _area(o, r, c, True)))
        cases.append((f"open 4x5 blocked area at ({r},{c})", lambda o, r=r, c=c: _area(o, r, c, False)))
    for name, make in cases:
        new = make(occ)
        new[goal] = new[start] = False
        changed = int(np.count_nonzero(new != occ))
        res = {}

        def once():
            t0 = time.perf_counter()
            q = p.updated(new)
            t1 = time.perf_counter()
            f = q.field(goal)
            t2 = time.perf_counter()
            try:
                plan = q.plan(start, goal, field=f)
            except Exception:  # noqa: BLE001 - start cut off: NoValidPath is the answer
                plan = None
            t3 = time.perf_counter()
            res.update(q=q, f=f, plan=plan, tu=t1 - t0, tf=t2 - t1, tp=t3 - t2)
            return q

        t, cpu, q = timed(once, repeat)
        fresh = Planner(new)
        ff = fresh.field(goal)
        fin = np.isfinite(ff.log_mu)
        same_fin = bool(np.array_equal(fin, np.isfinite(res["f"].log_mu)))
        dev = float(np.abs(res["f"].log_mu[fin] - ff.log_mu[fin]).max() / max(1.0, np.abs(ff.log_mu[fin]).max()))
        try:
            fplan = fresh.plan(start, goal, field=ff).cells
        except Exception:  # noqa: BLE001
            fplan = None
        same_path = (res["plan"].cells if res["plan"] is not None else None) == fplan
        rows.append(dict(name=name, changed=changed, t=t, cpu=cpu, tu=res["tu"], tf=res["tf"], tp=res["tp"],
                         rec=q.factor.recomputed, nodes=len(q.factor.tree.kind), same=same_fin, dev=dev,
                         same_path=same_path, reach=res["plan"] is not None))
    return rows


def _set(o, rs, c, v):
    o = o.copy()
    o[rs, c] = v
    return o


def _area(o, r, c, close):
    o = o.copy()
    rr, cc = np.mgrid[r - 15:r + 15, c - 15:c + 15]
    cand = [(a, b) for a, b in zip(rr.ravel(), cc.ravel()) if o[a, b] != close]
    # 20 cells nearest the centre that flip
    cand.sort(key=lambda x: (x[0] - r) ** 2 + (x[1] - c) ** 2)
    for a, b in cand[:20]:
        o[a, b] = close
    return o


def path_rows(n_starts):
    rows = []
    for name in PATH_MAPS:
        path = MOVINGAI / name
        if not path.exists():
            continue
        occ = GridMap.load(path).occupied
        new, old = Planner(occ), Planner(occ, mode="scalar")
        rng = np.random.default_rng(7)
        free = np.argwhere(~occ)
        same = total = 0
        for _ in range(3):
            goal = tuple(map(int, free[rng.integers(len(free))]))
            fn, fo = new.field(goal), old.field(goal)
            ok = np.isfinite(fo.log_mu) & ~occ
            cand = np.argwhere(ok)
            for i in rng.choice(len(cand), min(n_starts, len(cand)), replace=False):
                s = tuple(map(int, cand[i]))
                total += 1
                same += new.plan(s, goal, field=fn).cells == old.plan(s, goal, field=fo).cells
        rows.append((name, occ.shape, same, total, new.factor_kind, old.factor_kind))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[512, 1024, 2048])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-superlu", action="store_true", help="skip SuperLU and the previous scalar LDL^T")
    ap.add_argument("--no-updates", action="store_true")
    ap.add_argument("--no-paths", action="store_true")
    ap.add_argument("--starts", type=int, default=100)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    w = Planner(random_obstacles(64, 64, 0.2, seed=1))  # JIT warm-up
    g = goal_cells(w.occupied, 1)[0]
    w.field(g)
    w.updated(random_obstacles(64, 64, 0.21, seed=1)).field(g)
    out: list[str] = []

    def emit(s=""):
        print(s, flush=True)
        out.append(s)

    emit(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start; "
         f"repeat {args.repeat}, best wall time")
    emit()
    emit("### 1. Factorization (random 20% obstacles)")
    emit()
    emit("| map | free cells | ours s | ours cpu s | L entries/cell | L B/cell | kept updates B/cell "
         "| total B/cell (+solve) | peak B/cell | tiny | previous scalar LDLᵀ s | SuperLU MMD s (fill M) "
         "| SuperLU ND s (fill M) |")
    emit("|" + "---|" * 13)
    planners = {}
    for N in args.sizes:
        superlu = not args.no_superlu and N <= 1024
        row, p, occ = factor_row(N, args.repeat if N < 2048 else 1, superlu, scalar=superlu)
        planners[N] = (p, occ)
        sc = f"{row['scalar']:.2f}" if "scalar" in row else "–"
        mmd = f"{row['mmd']:.1f} ({row['mmd_fill']:.0f})" if "mmd" in row else "–"
        nd = f"{row['nd']:.1f} ({row['nd_fill']:.0f})" if "nd" in row else "–"
        emit(f"| {N}² | {row['n']} | **{row['t']:.2f}** | {row['cpu']:.2f} | {row['nnz']:.1f} | {row['Lb']:.0f} "
             f"| {row['Ub']:.0f} | **{row['total']:.0f}** | {row['peak']:.0f} | {row['tiny']} | {sc} | {mmd} | {nd} |")
    emit()
    emit("### 2. Per-goal exact field")
    emit()
    emit("| map | goal | field s | cpu s | fronts redone exactly | residual | min log u | method |")
    emit("|---|---|---|---|---|---|---|---|")
    for N, (p, occ) in planners.items():
        _, fields = field_row(p, occ, args.repeat)
        for g, t, cpu, f, red in fields:
            lm = f.log_mu[np.isfinite(f.log_mu)]
            emit(f"| {N}² | {g} | **{t:.3f}** | {cpu:.3f} | {red} | {f.residual:.1e} | {lm.min():.0f} | {f.method} |")
        if p.factor_kind == "log":
            emit(f"| {N}² | | | | | | | a field failed its certificate: switched to the log-domain factor "
                 f"(planner total factor time now {p.factor_seconds:.1f} s) |")
    emit()
    emit("### 3. Update latency: `updated()` + the cached goal's new field + plan")
    emit()
    emit("Map: the random map with a wall at column 0.6 N and a 20-cell door; goal on the door's side, start "
         "on the other.  Results are compared with a fresh `Planner(new_map)`.")
    emit()
    emit("| map | update | cells | total s | cpu s | updated s | field s | plan s | fronts recomputed "
         "| same support as fresh | max rel. Δ log u | same path | start reachable |")
    emit("|" + "---|" * 13)
    for N in args.sizes:
        if N > 1024 or args.no_updates:
            continue
        for r in update_rows(N, args.repeat):
            emit(f"| {N}² | {r['name']} | {r['changed']} | **{r['t']:.3f}** | {r['cpu']:.3f} | {r['tu']:.3f} "
                 f"| {r['tf']:.3f} | {r['tp']:.3f} | {r['rec']}/{r['nodes']} | {r['same']} | {r['dev']:.1e} "
                 f"| {r['same_path']} | {r['reach']} |")
    emit()
    emit(f"### 4. Paths against the previous core (scalar LDLᵀ), {args.starts} starts × 3 goals per map")
    emit()
    emit("| map | size | identical paths | factor (new / previous) |")
    emit("|---|---|---|---|")
    for name, shape, same, total, kn, ko in ([] if args.no_paths else path_rows(args.starts)):
        emit(f"| {name} | {shape[0]}x{shape[1]} | {same}/{total} | {kn} / {ko} |")
    emit()
    emit(f"load average at end: {os.getloadavg()[0]:.1f}")
    if args.out:
        args.out.write_text("\n".join(out) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
