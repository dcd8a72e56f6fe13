#!/usr/bin/env python
"""Reproduce the paper's comparison of μ-planner and ν* (§5.2, Tables 1-4, Figs 5-7).

For each workspace in ``maps/`` (local_minimum, cave, scattered):

* one goal and one "figure" start, both taken from the table in
  ``maps/README.md`` (if the README is missing a map, the goal is the free cell
  farthest from obstacles and the start the reachable free cell farthest from
  the goal);
* ``--starts`` (10) random start cells drawn from a fixed seed: uniformly,
  without replacement, among the free cells 8-connected to the goal and at
  least ``MIN_START_DIST`` cells (Euclidean) from it, so that no trial is
  trivially short.  The draw is a seeded permutation, so ``--starts 2`` takes
  the first two of the ten;
* planners: μ-planner (``Planner(grid, k1=-1, k2=1, corners="allow")``: the
  paper's automaton, any free 8-neighbour is an event, so the corner rule is
  ``"allow"`` here and not the service's default ``"no-squeeze"``), ν* with the θ*
  estimate, ν* with θ = 1e-3 and ν* with θ = 1e-2
  (``mu_service.planner.nustar``);
* measured: the time to compute the measure vector, mean ± std over
  ``--repeats`` runs (``--mu-repeats`` for μ, whose runs take milliseconds)
  after one untimed warm-up run (μ: operator build +
  factorization + one field solve, i.e. ``Planner(grid)`` + ``p.field(goal)``,
  with the field solve alone reported too; ν*: the whole supervisor loop, every
  sparse solve and θ* probe included), and n_steps, p_len, d_min, d_avg
  (eqs. 31-34, in cells) of each path.  Both measure vectors depend on the
  goal only, so one vector per workspace and planner serves every start.

Outputs ``paper.md`` (Tables 1-3: the figure start on each workspace; Table 4:
mean ± std over the random starts of the per-trial absolute differences
Θ = |μ − ν*|; the ν*/μ time ratios next to the paper's; ν* diagnostics) and
``paper_<map>.png`` (map, μ path, ν* θ* path) into ``--out``
(default ``bench/results``).

    python bench/paper.py                    # full run -> bench/results/
    python bench/paper.py --quick --out DIR  # 2 starts, 1 repeat (μ: 5) -> DIR
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import platform
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy
from PIL import Image, ImageDraw, ImageFont
from scipy import ndimage

from mu_service.planner import GridMap, Planner
from mu_service.planner.metrics import obstacle_distance
from mu_service.planner.nustar import NuStarResult, nustar, nustar_plan

ROOT = Path(__file__).resolve().parents[1]
#: the paper's model: every free 8-neighbour is an event (ν* below uses the same plant)
CORNERS = "allow"
MAPS = ("local_minimum", "cave", "scattered")
TITLES = {"local_minimum": "Local minimum", "cave": "Cave", "scattered": "Scattered"}
MIN_START_DIST = 15.0
DEFAULT_SEED = 20240531

#: (label, θ) — θ None means the θ* estimate.
VARIANTS: tuple[tuple[str, float | None], ...] = (
    ("ν* θ*", None),
    ("ν* θ=1e-3", 1e-3),
    ("ν* θ=1e-2", 1e-2),
)

#: The paper's measurements (Intel i3), seconds; fixed θ as (low, high).
PAPER_TIME: dict[str, dict[str, Any]] = {
    "local_minimum": {"mu": 0.084, "theta*": 1.59, "fixed": (0.96, 1.0)},
    "cave": {"mu": 1.10, "theta*": 609.0, "fixed": (26.0, 26.0)},
    "scattered": {"mu": 1.00, "theta*": 242.0, "fixed": (28.0, 28.0)},
}
PAPER_THETA_STEPS = {
    "local_minimum": "1.0 ± 1.05",
    "cave": "1.80 ± 1.32",
    "scattered": "3.3 ± 3.2",
}


# ---------------------------------------------------------------------------
# data


@dataclass
class Trial:
    start: tuple[int, int]
    mu: dict[str, float] | None  # n_steps, length, d_min, d_avg
    mu_cells: list[tuple[int, int]]
    nu: dict[str, dict[str, float] | None] = field(default_factory=dict)
    nu_cells: dict[str, list[tuple[int, int]]] = field(default_factory=dict)
    nu_reason: dict[str, str | None] = field(default_factory=dict)


@dataclass
class Workspace:
    name: str
    shape: tuple[int, int]
    n_free: int
    goal: tuple[int, int]
    fig_start: tuple[int, int]
    mu_times: list[float]
    mu_field_times: list[float]
    mu_factor_kind: str
    nu_times: dict[str, list[float]]
    nu_results: dict[str, NuStarResult]
    fig: Trial
    trials: list[Trial]


# ---------------------------------------------------------------------------
# inputs


_ROW = re.compile(
    r"^\|\s*`(?P<name>[a-z_]+)\.png`\s*\|[^|]*\|[^|]*\|\s*\((?P<sr>\d+),\s*(?P<sc>\d+)\)\s*\|"
    r"\s*\((?P<gr>\d+),\s*(?P<gc>\d+)\)\s*\|"
)


def readme_cells(maps_dir: Path) -> dict[str, tuple[tuple[int, int], tuple[int, int]]]:
    """{map: (start, goal)} from the table in maps/README.md (may be empty)."""
    out: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {}
    readme = maps_dir / "README.md"
    if not readme.exists():
        return out
    for line in readme.read_text(encoding="utf-8").splitlines():
        m = _ROW.match(line.strip())
        if m:
            out[m["name"]] = ((int(m["sr"]), int(m["sc"])), (int(m["gr"]), int(m["gc"])))
    return out


def _component(occ: np.ndarray, cell: tuple[int, int]) -> np.ndarray:
    labels, _ = ndimage.label(~occ, structure=np.ones((3, 3), dtype=bool))
    return labels == labels[cell]


def default_cells(occ: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    """Deterministic fallback: goal farthest from obstacles, start farthest from goal."""
    dist = obstacle_distance(occ)
    g = np.unravel_index(int(np.argmax(dist)), occ.shape)
    goal = (int(g[0]), int(g[1]))
    comp = _component(occ, goal)
    rr, cc = np.nonzero(comp)
    d = np.hypot(rr - goal[0], cc - goal[1])
    k = int(np.argmax(d))
    return (int(rr[k]), int(cc[k])), goal


def random_starts(
    occ: np.ndarray, goal: tuple[int, int], n: int, seed: int, map_index: int
) -> list[tuple[int, int]]:
    comp = _component(occ, goal)
    rr, cc = np.nonzero(comp)
    keep = np.hypot(rr - goal[0], cc - goal[1]) >= MIN_START_DIST
    cand = np.stack([rr[keep], cc[keep]], axis=1)
    rng = np.random.default_rng([seed, map_index])
    order = rng.permutation(len(cand))
    return [(int(cand[i, 0]), int(cand[i, 1])) for i in order[:n]]


# ---------------------------------------------------------------------------
# measurement


def _metrics(obj: Any) -> dict[str, float]:
    return {
        "n_steps": float(obj.n_steps),
        "length": float(obj.length),
        "d_min": float(obj.d_min),
        "d_avg": float(obj.d_avg),
    }


def time_mu(grid: GridMap, goal: tuple[int, int], repeats: int) -> tuple[list[float], list[float], Planner, Any]:
    p = Planner(grid, k1=-1.0, k2=1.0, corners=CORNERS)  # warm-up (numba JIT, caches), not timed
    p.field(goal)
    total, solve = [], []
    f = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        p = Planner(grid, k1=-1.0, k2=1.0, corners=CORNERS)
        t1 = time.perf_counter()
        f = p.field(goal)
        t2 = time.perf_counter()
        total.append(t2 - t0)
        solve.append(t2 - t1)
    return total, solve, p, f


def time_nustar(grid: GridMap, goal: tuple[int, int], theta: float | None, repeats: int) -> tuple[list[float], NuStarResult]:
    res = nustar(grid, goal, theta=theta)  # warm-up, not timed
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = nustar(grid, goal, theta=theta)
        times.append(time.perf_counter() - t0)
    return times, res


def run_trial(p: Planner, f: Any, grid: GridMap, goal, start, results: dict[str, NuStarResult]) -> Trial:
    plan = p.plan(start, goal, field=f)
    t = Trial(start=start, mu=_metrics(plan), mu_cells=list(plan.cells))
    for label, _theta in VARIANTS:
        nplan = nustar_plan(grid, start, goal, result=results[label])
        t.nu_cells[label] = nplan.cells
        t.nu_reason[label] = nplan.reason
        t.nu[label] = _metrics(nplan.metrics) if nplan.success and nplan.metrics else None
    return t


def run(maps_dir: Path, n_starts: int, repeats: int, mu_repeats: int, seed: int, log=print) -> list[Workspace]:
    cells = readme_cells(maps_dir)
    out = []
    for mi, name in enumerate(MAPS):
        grid = GridMap.load(maps_dir / f"{name}.yaml")
        occ = np.asarray(grid.occupied, dtype=bool)
        fig_start, goal = cells.get(name) or default_cells(occ)
        log(f"[{name}] {occ.shape[0]}x{occ.shape[1]}, goal {goal}, figure start {fig_start}")
        mu_t, mu_f, p, f = time_mu(grid, goal, mu_repeats)
        log(f"  μ: {np.mean(mu_t):.4f} s (field {np.mean(mu_f):.4f} s), factor {p.factor_kind}")
        nu_times: dict[str, list[float]] = {}
        nu_results: dict[str, NuStarResult] = {}
        for label, theta in VARIANTS:
            ts, res = time_nustar(grid, goal, theta, repeats)
            nu_times[label], nu_results[label] = ts, res
            log(
                f"  {label}: {np.mean(ts):.3f} s, {res.iterations} iterations, {res.n_solves} solves,"
                f" θ={res.theta:.3g}, converged={res.converged}"
            )
        starts = random_starts(occ, goal, n_starts, seed, mi)
        fig = run_trial(p, f, grid, goal, fig_start, nu_results)
        trials = [run_trial(p, f, grid, goal, s, nu_results) for s in starts]
        out.append(
            Workspace(
                name=name,
                shape=(int(occ.shape[0]), int(occ.shape[1])),
                n_free=int(np.count_nonzero(~occ)),
                goal=goal,
                fig_start=fig_start,
                mu_times=mu_t,
                mu_field_times=mu_f,
                mu_factor_kind=p.factor_kind,
                nu_times=nu_times,
                nu_results=nu_results,
                fig=fig,
                trials=trials,
            )
        )
    return out


# ---------------------------------------------------------------------------
# report


def _ms(values: list[float], fmt: str = "{:.3g}") -> str:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return "n/a"
    sd = float(a.std(ddof=1)) if a.size > 1 else 0.0
    return f"{fmt.format(float(a.mean()))} ± {fmt.format(sd)}"


def _t(values: list[float]) -> str:
    a = np.asarray(values, dtype=float)
    sd = float(a.std(ddof=1)) if a.size > 1 else 0.0
    return f"{float(a.mean()):.4g} ± {sd:.2g}"


def _fmt_metric(m: dict[str, float] | None, key: str) -> str:
    if m is None:
        return "fail"
    if key == "n_steps":
        return str(int(m[key]))
    return f"{m[key]:.2f}"


def hausdorff(a: list[tuple[int, int]], b: list[tuple[int, int]]) -> float:
    pa, pb = np.asarray(a, float), np.asarray(b, float)
    d = np.hypot(pa[:, None, 0] - pb[None, :, 0], pa[:, None, 1] - pb[None, :, 1])
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


def paper_ratio(name: str, label: str) -> tuple[float, str]:
    """The paper's ν*/μ time ratio for a variant: (bar to beat, text)."""
    pt = PAPER_TIME[name]
    if label == "ν* θ*":
        r = pt["theta*"] / pt["mu"]
        return r, f"{r:.1f}"
    lo, hi = pt["fixed"]
    rlo, rhi = lo / pt["mu"], hi / pt["mu"]
    text = f"{rlo:.1f}" if abs(rhi - rlo) < 0.05 else f"{rlo:.1f}–{rhi:.1f}"
    return rlo, text  # the paper does not say which fixed θ took which time


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} logical CPUs; Python {platform.python_version()},"
        f" NumPy {np.__version__}, SciPy {scipy.__version__}; {platform.system()} {platform.release()}"
    )


def write_markdown(ws: list[Workspace], out: Path, *, n_starts: int, repeats: int, mu_repeats: int, seed: int,
                   quick: bool, elapsed: float, figures: dict[str, str]) -> str:
    L: list[str] = []
    add = L.append
    add("# μ-planner vs ν*: the paper's experiment (§5.2), reproduced")
    add("")
    add(f"Generated by `python bench/paper.py{' --quick' if quick else ''}` on"
        f" {_dt.datetime.now().strftime('%Y-%m-%d %H:%M')} in {elapsed:.0f} s.")
    add("")
    add(f"- Machine: {machine()}.")
    add(f"- Seed {seed}; {n_starts} random starts per workspace (free cells 8-connected to the goal,"
        f" ≥ {MIN_START_DIST:g} cells from it); {repeats} timed repeat(s) per ν* variant and {mu_repeats} of the"
        " μ-planner (its times are milliseconds, so more repeats steady the mean), each after one untimed warm-up.")
    add("- μ-planner: K1 = −1, K2 = 1, corner rule \"allow\" (the paper's automaton: every free 8-neighbour is"
        " an event; the service's default is \"no-squeeze\"). Time = operator build + factorization + one field"
        f" solve (`Planner(grid, corners={CORNERS!r})` + `p.field(goal)`); the field solve alone is reported as"
        " “μ field only”.")
    add("- ν*: `mu_service.planner.nustar` (θ* = the empirical per-iteration estimate documented there;"
        " fixed θ = 1e-3 and 1e-2). Time = the whole supervisor loop, every sparse solve and θ* probe included.")
    add("- Distances (p_len, d_min, d_avg) are in cells; times in seconds, mean ± sample std over the repeats.")
    add("")
    add("Workspaces:")
    add("")
    add("| workspace | size H×W | free cells | states of ν* (H·W + Ob) | goal (r, c) | figure start (r, c) |")
    add("|---|---|---|---|---|---|")
    for w in ws:
        add(f"| {TITLES[w.name]} | {w.shape[0]}×{w.shape[1]} | {w.n_free} | {w.shape[0] * w.shape[1] + 1}"
            f" | {w.goal} | {w.fig_start} |")
    add("")

    labels = [lab for lab, _ in VARIANTS]
    for k, w in enumerate(ws, start=1):
        add(f"## Table {k}: {TITLES[w.name]} workspace, start {w.fig_start} → goal {w.goal}")
        add("")
        add("| measure | μ-planner | " + " | ".join(labels) + " |")
        add("|---|---|" + "---|" * len(labels))
        f = w.fig
        for key, title in (("n_steps", "n_steps"), ("length", "p_len"), ("d_min", "d_min"), ("d_avg", "d_avg")):
            row = [_fmt_metric(f.mu, key)] + [_fmt_metric(f.nu[lab], key) for lab in labels]
            add(f"| {title} | " + " | ".join(row) + " |")
        add("| time (s) | " + _t(w.mu_times) + " | " + " | ".join(_t(w.nu_times[lab]) for lab in labels) + " |")
        add("| μ field only (s) | " + _t(w.mu_field_times) + " |" + " — |" * len(labels))
        fails = [f"{lab}: {f.nu_reason[lab]}" for lab in labels if f.nu[lab] is None]
        if fails:
            add("")
            add("Failed: " + "; ".join(fails))
        add("")
        if w.name in figures:
            add(f"![{TITLES[w.name]}: μ path (red) and ν* θ* path (blue)]({figures[w.name]})")
            add("")

    add(f"## Table 4: per-trial differences over the {n_starts} random starts")
    add("")
    add("Θ_x = |x(μ-planner) − x(ν*)| for each start, then mean ± sample std over the starts where both"
        " planners reached the goal (n). Θ_d is the difference of d_avg; Θ_dmin that of d_min;"
        " H is the Hausdorff distance between the two paths (cells). The paper's Θ_steps is for ν* with θ*.")
    add("")
    add("| workspace | ν* variant | n | Θ_steps | Θ_len | Θ_d (d_avg) | Θ_dmin | H (cells) | paper Θ_steps |")
    add("|---|---|---|---|---|---|---|---|---|")
    for w in ws:
        for lab in labels:
            ok = [t for t in w.trials if t.mu is not None and t.nu[lab] is not None]
            diffs = {key: [abs(t.mu[key] - t.nu[lab][key]) for t in ok]  # type: ignore[index]
                     for key in ("n_steps", "length", "d_avg", "d_min")}
            hs = [hausdorff(t.mu_cells, t.nu_cells[lab]) for t in ok]
            paper = PAPER_THETA_STEPS[w.name] if lab == "ν* θ*" else "—"
            add(f"| {TITLES[w.name]} | {lab} | {len(ok)}/{len(w.trials)} | {_ms(diffs['n_steps'], '{:.2f}')}"
                f" | {_ms(diffs['length'], '{:.2f}')} | {_ms(diffs['d_avg'], '{:.2f}')}"
                f" | {_ms(diffs['d_min'], '{:.2f}')} | {_ms(hs, '{:.2f}')} | {paper} |")
    add("")

    add("## Time ratios ν*/μ (same run)")
    add("")
    add("Ratio = mean ν* time / mean μ time (build + factorization + solve); the ratio of the median times is"
        " given too. “≥ paper” (on the means) asks whether our"
        " μ beats that ν* variant by at least the paper's ratio (for fixed θ the paper gives one time range"
        " for both θ, so its lower ratio is the bar).")
    add("")
    add("| workspace | ν* variant | μ time (s) | ν* time (s) | ratio ν*/μ | ratio of medians | ratio vs μ field only"
        " | paper ratio | ≥ paper |")
    add("|---|---|---|---|---|---|---|---|---|")
    verdict = []
    verdict_med: list[bool] = []
    for w in ws:
        mu_mean = float(np.mean(w.mu_times))
        mu_field = float(np.mean(w.mu_field_times))
        for lab in labels:
            nu_mean = float(np.mean(w.nu_times[lab]))
            r = nu_mean / mu_mean
            bar, text = paper_ratio(w.name, lab)
            beats = r >= bar
            r_med = float(np.median(w.nu_times[lab]) / np.median(w.mu_times))
            if lab == "ν* θ*":
                verdict.append((w.name, r, bar, beats))
                verdict_med.append(r_med >= bar)
            add(f"| {TITLES[w.name]} | {lab} | {mu_mean:.4g} | {nu_mean:.4g} | {r:.1f} | {r_med:.1f}"
                f" | {nu_mean / mu_field:.1f} | {text} | {'yes' if beats else 'no'} |")
    add("")
    n_ok = sum(1 for v in verdict if v[3])
    add(f"**Verdict:** μ-planner beats ν* with θ* by at least the paper's ratio on {n_ok} of {len(verdict)}"
        " workspaces in this run (" + "; ".join(
            f"{TITLES[n]}: {r:.0f}× vs paper {b:.0f}× — {'yes' if ok else 'NO'}, margin {100 * (r / b - 1):+.0f}%"
            for n, r, b, ok in verdict) + f"). On the ratio of medians, which shrugs off the occasional slow"
        f" millisecond run of μ, it does on {sum(verdict_med)} of {len(verdict_med)}.")
    add("")

    add("## ν* diagnostics")
    add("")
    add("| workspace | ν* variant | iterations | sparse solves | converged | final θ | θ range over iterations"
        " | θ* at θ_min (no agreement) | disabled / moves | random starts reached |")
    add("|---|---|---|---|---|---|---|---|---|---|")
    for w in ws:
        for lab in labels:
            res = w.nu_results[lab]
            reached = sum(1 for t in w.trials if t.nu[lab] is not None)
            add(f"| {TITLES[w.name]} | {lab} | {res.iterations} | {res.n_solves} | {'yes' if res.converged else 'no: ' + str(res.reason)}"
                f" | {res.theta:.3g} | {min(res.thetas):.3g} – {max(res.thetas):.3g}"
                f" | {sum(1 for n in res.theta_notes if n and 'theta_min' in n) if res.theta_star else '—'}"
                f" | {res.n_disabled} / {res.n_moves}"
                f" | {reached}/{len(w.trials)} |")
    nu_fails = [(w.name, lab, t.start, t.nu_reason[lab]) for w in ws for t in w.trials for lab in labels
                if t.nu[lab] is None]
    add("")
    add("“θ* at θ_min”: iterations whose move decisions differed from those at θ/10 even at"
        " θ = 1e-6, so the estimate fell back to θ_min = 1e-6 (expected for the first, all-enabled"
        " iteration, whose far-field ordering rests on differences of ν too small to settle at any θ).")
    add("")
    if nu_fails:
        add("ν* failures on random starts:")
        add("")
        for name, lab, st, why in nu_fails:
            add(f"- {TITLES[name]}, {lab}, start {st}: {why}")
        add("")

    add("## Paper reference (Intel i3)")
    add("")
    add("| workspace | μ | ν* with θ* | ν* with fixed θ | Θ_steps |")
    add("|---|---|---|---|---|")
    for name in MAPS:
        pt = PAPER_TIME[name]
        lo, hi = pt["fixed"]
        fixed = f"{lo:g}–{hi:g} s" if lo != hi else f"~{lo:g} s"
        add(f"| {TITLES[name]} | {pt['mu']:g} s | {pt['theta*']:g} s | {fixed} | {PAPER_THETA_STEPS[name]} |")
    add("")
    L.extend(differences(ws))
    text = "\n".join(L) + "\n"
    (out / "paper.md").write_text(text, encoding="utf-8")
    return text


def differences(ws: list[Workspace]) -> list[str]:
    """The 'differences from the paper' section; numbers are from this run."""
    L: list[str] = []
    add = L.append
    th = {w.name: w.nu_results["ν* θ*"] for w in ws}
    mu = {w.name: float(np.mean(w.mu_times)) for w in ws}
    nus = {w.name: float(np.mean(w.nu_times["ν* θ*"])) for w in ws}
    fixed = {w.name: max(float(np.mean(w.nu_times[lab])) for lab, t in VARIANTS if t is not None) for w in ws}
    add("## Differences from the paper, and why")
    add("")
    add("- **Absolute times.** Ours are far smaller for both planners ("
        + ", ".join(f"{TITLES[n]}: μ {mu[n]:.3g} s, ν* θ* {nus[n]:.3g} s" for n in mu)
        + "). Different machine and implementation (SciPy SuperLU sparse solves for ν*, the project's"
        " nested-dissection factorization for μ), and small maps (the sizes above, drawn to resemble Figure 4"
        " at 2–4 thousand cells so that ν* with θ* finishes in seconds). Only ratios measured side by side in"
        " one run are comparable, which is what the ratio table reports.")
    per_it = [th[n].n_solves / max(1, th[n].iterations) for n in th]
    add("- **θ*.** The paper recomputes Chattopadhyay and Ray's closed-form critical bound at every"
        " supervisor iteration; we compute an empirical θ* instead (the largest θ in [1e-6, 0.5] that decides every"
        " controllable move the way θ/10 does wherever θ/10 decides it, bisection on log θ to 0.1 decade, see"
        " `service/mu_service/planner/nustar.py`). It costs "
        f"{min(per_it):.1f}–{max(per_it):.1f} sparse solves per iteration here ("
        + ", ".join(f"{TITLES[n]}: {th[n].n_solves} solves in {th[n].iterations} iterations" for n in th)
        + "), so ν* with θ* costs "
        + ", ".join(f"{nus[n] / fixed[n]:.1f}×" for n in th)
        + " the slower fixed-θ variant here, against 1.6×, 23× and 8.6× in the paper. How much the"
        " closed-form bound costs depends on how it is evaluated (it involves norms of matrix inverses),"
        " so the θ* column is the least comparable number in the tables: a slower θ* would raise our"
        " ν*/μ ratios in proportion.")
    def _cv(v: list[float]) -> float:
        return 100.0 * float(np.std(v, ddof=1) / np.mean(v)) if len(v) > 1 else 0.0

    cv_mu = max(_cv(w.mu_times) for w in ws)
    cv_nu = max(_cv(w.nu_times["ν* θ*"]) for w in ws)
    add("- **Ratios.** The ν*/μ ratio grows with the number of supervisor iterations (ν* needs one or more"
        " sparse factorizations per iteration, μ needs one in total) and with the θ* probes, i.e. with map"
        " size and path length. The paper's bars are 19× (local minimum), 554× (cave) and 242× (scattered);"
        " the cave bar is the hardest because the paper's cave run took 609 s. See the verdict above for"
        " this run and its margins. The θ* ratios scale with the cost of the θ* estimate: during development"
        " a cheaper variant of our estimate (which compared whole supervisors, ties included, and so fell"
        " back to θ_min after a few solves on most iterations: 7–11 solves per iteration) gave 405–519× on"
        " cave, below the paper's bar; the fixed-θ ratios, which involve no θ* at all, beat the paper's on"
        " every workspace by a wide margin. The cave margin is small next to the run-to-run variation on"
        " this shared machine: during development, with an earlier and slower operator build in μ, some"
        " full runs fell below the cave bar (about 500×) and others cleared it (up to about 650×); the"
        " cave verdict is the one to watch when rerunning."
        " Timing noise in this run (relative std over the repeats): up to"
        f" {cv_mu:.0f} % for μ and {cv_nu:.0f} % for ν* θ*; other jobs on the machine add run-to-run drift.")
    pair_h = [hausdorff(t.nu_cells["ν* θ=1e-3"], t.nu_cells["ν* θ=1e-2"]) for w in ws for t in [w.fig, *w.trials]
              if t.nu["ν* θ=1e-3"] is not None and t.nu["ν* θ=1e-2"] is not None]
    same = sum(1 for h in pair_h if h == 0.0)
    add("- **Fixed θ.** The ν* supervisor loop converges in "
        + ", ".join(f"{w.nu_results[lab].iterations}" for w in ws for lab, t in VARIANTS if t is not None)
        + " iterations (θ = 1e-3, 1e-2 per workspace). The two fixed θ give identical paths on"
        f" {same} of {len(pair_h)} starts (mean Hausdorff distance between them"
        f" {np.mean(pair_h) if pair_h else float('nan'):.2f} cells). Larger θ makes ν decay faster along the"
        " path (by a factor ≈ (1−θ)(k/8)/(θ + (1−θ)k/8) per step, k the number of improving moves), until it"
        " underflows: in the 3×120 corridor of `tests/planner/test_nustar.py`, θ = 0.5 still reaches the"
        " goal 119 steps away while θ ≥ 0.99 underflows and ν* reports a failed plan with the reason — the"
        " failure the paper warns about.")
    allt = [(t.mu, t.nu["ν* θ*"]) for w in ws for t in [w.fig, *w.trials] if t.mu and t.nu["ν* θ*"]]
    far = sum(1 for a, b in allt if a["d_avg"] > b["d_avg"])
    shorter = sum(1 for a, b in allt if a["length"] < b["length"])
    add(f"- **Paths.** On {far} of {len(allt)} starts μ's path has the larger mean obstacle distance d_avg"
        " (the harmonic field keeps away from obstacles, while ν*'s supervisor follows the fastest route to"
        f" the goal and grazes corners); μ's path is the shorter one on {shorter} of {len(allt)}. Θ_steps of"
        " a few steps and Hausdorff distances of a few cells mean the paths are similar in the paper's"
        " sense; the exact numbers depend on our maps and starts, not the paper's, so Table 4 need not"
        " match the paper's Θ_steps (1.0 ± 1.05, 1.80 ± 1.32, 3.3 ± 3.2) closely. The paper does not say"
        " whether its Θ_d is on d_min or d_avg; we give both.")
    add("- **Model details.** Both planners use the 8-connected automata of the papers, so a diagonal move"
        " between two blocked orthogonal neighbours is allowed (the shortest paths in `maps/README.md` forbid"
        " that corner cutting; ours do not). μ treats the border as an obstacle (K1); ν* has no border states,"
        " border cells just have fewer moves (eq. 16).")
    add("- **Figures.** `paper_<map>.png` show one start per workspace (the Tables 1–3 start) with the μ path"
        " (red) over the ν* θ* path (blue); the paper's figures also show its own maps, which we redrew.")
    add("")
    return L


# ---------------------------------------------------------------------------
# figures


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


def draw_figure(w: Workspace, grid: GridMap, path: Path) -> None:
    occ = np.asarray(grid.occupied, dtype=bool)
    h, wd = occ.shape
    s = max(4, 720 // max(h, wd))
    banner = 3 * 18 + 10
    img = np.full((h, wd, 3), 255, dtype=np.uint8)
    img[occ] = (40, 40, 40)
    base = Image.fromarray(img, "RGB").resize((wd * s, h * s), Image.Resampling.NEAREST)
    canvas = Image.new("RGB", (wd * s, h * s + banner), (255, 255, 255))
    canvas.paste(base, (0, banner))
    d = ImageDraw.Draw(canvas)
    # faint cell grid
    for x in range(0, wd * s + 1, s):
        d.line([(x, banner), (x, banner + h * s)], fill=(232, 232, 232), width=1)
    for y in range(banner, banner + h * s + 1, s):
        d.line([(0, y), (wd * s, y)], fill=(232, 232, 232), width=1)
    for (r, c) in zip(*np.nonzero(occ)):
        d.rectangle([c * s, banner + r * s, (c + 1) * s - 1, banner + (r + 1) * s - 1], fill=(40, 40, 40))

    def pts(cells):
        return [((c + 0.5) * s, banner + (r + 0.5) * s) for r, c in cells]

    lab = "ν* θ*"
    nu_cells = w.fig.nu_cells[lab]
    if len(nu_cells) > 1:
        d.line(pts(nu_cells), fill=(40, 90, 230), width=max(5, s // 2), joint="curve")
    if len(w.fig.mu_cells) > 1:
        d.line(pts(w.fig.mu_cells), fill=(220, 30, 30), width=max(2, s // 5), joint="curve")
    rad = max(4, int(0.7 * s))
    for cell, col in ((w.fig_start, (20, 170, 60)), (w.goal, (250, 190, 0))):
        x, y = pts([cell])[0]
        d.ellipse([x - rad, y - rad, x + rad, y + rad], fill=col, outline=(0, 0, 0), width=2)
    f = _font(16)
    mu_m, nu_m = w.fig.mu, w.fig.nu[lab]
    d.text((8, 4), f"{TITLES[w.name]} ({h}x{wd}): start {w.fig_start} (green) -> goal {w.goal} (yellow)",
           fill=(0, 0, 0), font=f)
    d.text((8, 22), f"mu-planner (red): {int(mu_m['n_steps'])} steps, length {mu_m['length']:.1f}, "
           f"{np.mean(w.mu_times):.4f} s" if mu_m else "mu-planner: failed", fill=(200, 20, 20), font=f)
    nu_r = w.nu_results[lab]
    d.text((8, 40), (f"nu* theta* (blue): {int(nu_m['n_steps'])} steps, length {nu_m['length']:.1f}, "
                     f"{np.mean(w.nu_times[lab]):.3f} s, {nu_r.iterations} iterations")
           if nu_m else f"nu* theta*: failed ({w.fig.nu_reason[lab]})", fill=(30, 70, 210), font=f)
    canvas.save(str(path))


# ---------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="2 starts, 1 repeat (for the test suite)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results", help="output directory")
    ap.add_argument("--maps", type=Path, default=ROOT / "maps", help="directory of the workspaces")
    ap.add_argument("--starts", type=int, default=None, help="random starts per workspace (10)")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats per ν* variant (10; quick: 1)")
    ap.add_argument("--mu-repeats", type=int, default=None,
                    help="timed repeats of the μ-planner, which takes milliseconds (100; quick: 5)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    args = ap.parse_args(argv)
    n_starts = args.starts if args.starts is not None else (2 if args.quick else 10)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 10)
    mu_repeats = args.mu_repeats if args.mu_repeats is not None else (5 if args.quick else 100)
    if n_starts < 1 or repeats < 1 or mu_repeats < 1:
        ap.error("--starts, --repeats and --mu-repeats must be >= 1")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ws = run(args.maps, n_starts, repeats, mu_repeats, args.seed)
    figures = {}
    for w in ws:
        png = out / f"paper_{w.name}.png"
        draw_figure(w, GridMap.load(args.maps / f"{w.name}.yaml"), png)
        figures[w.name] = png.name
    text = write_markdown(ws, out, n_starts=n_starts, repeats=repeats, mu_repeats=mu_repeats,
                          seed=args.seed, quick=args.quick,
                          elapsed=time.perf_counter() - t0, figures=figures)
    print(f"wrote {out / 'paper.md'} ({len(text.splitlines())} lines) and {len(figures)} figures")
    return 0


if __name__ == "__main__":
    sys.exit(main())
