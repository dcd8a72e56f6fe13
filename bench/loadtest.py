"""Load-test benchmark: ``mu-loadtest`` for 1, 10 and 100 robots, with and without
concurrent map updates, on ``maps/cave.png`` and on one 512x512 shared map.

    python bench/loadtest.py [--duration 15] [--robots 1,10,100] [--update-rate 2] [--big-update-rate 0.5] [--paced-rate 30]
                             [--big /work/shared/benchmarks/movingai/Berlin_0_512.map]
                             [--out bench/results/loadtest.md] [--json FILE]

For each map it starts ``mu-service`` (default options: one embedded peer on a free
loopback port, workers = CPU count) and runs ``mu-loadtest`` against it for every
robot count, first without updates (cached-goal plans: the K = 8 goal stations are
warmed first), then with ``--update-rate`` acknowledged updates per second (random
small obstacles added and removed; every new version invalidates the cached fields,
so plans include field solves and refactorizations).  Robots ask as fast as they can
(one request in flight each) from mu-loadtest's default number of processes (half the
CPUs, at least two: service and load share the machine); the largest
fleet also runs paced at ``--paced-rate`` requests per robot per second (the target's
setting: 100 robots x 30 Hz offer 3,000 plans/s; 100 closed-loop robots cannot have
p99 <= 5 ms at 3,000 plans/s, by Little's law).  The large map
is skipped when its file is absent.  Writes a markdown table to ``--out``.

**Dynamic maps** (issue 16), the update-rate dimension:

    python bench/loadtest.py --dynamic [--rates 0,1,4,16] [--sizes 512,1024] [--duration 20]
                             [--label after] [--service-args "..."] [--loadtest-args "..."] [--update-pipeline N]

For each map size (``--big`` itself, and the same map with every cell split into k x k
for the larger sizes) and each update rate, a fresh ``mu-service`` and ``mu-loadtest
--robots 100 --rate 5 --goals 32 --update-rate R`` (obstacles where robots drive, some
cutting their paths: see mu_client.loadtest).  The rows are stored under ``--label`` in
``bench/results/loadtest_dynamic.json`` and every stored label is printed as its own
table in the dynamic-maps section of ``--out`` (between two HTML comments; the rest of
the file is kept), so that "before" and "after" sit side by side.  Run it under
``flock -x /tmp/quiet.lock`` for figures that are committed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BIG = Path("/work/shared/benchmarks/movingai/Berlin_0_512.map")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_service(name: str, path: Path, log: Path, extra: list[str] | None = None,
                  service_root: Path | None = None) -> tuple[subprocess.Popen[bytes], str]:
    """``mu-service`` for one map on a free port; with ``service_root``, the service of
    another checkout (its packages first on PYTHONPATH; the load test stays this one's)."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    fh = open(log, "wb")
    env = dict(os.environ)
    if service_root is not None:
        env["PYTHONPATH"] = os.pathsep.join(str(service_root / d) for d in ("service", "schemas", "client"))
    proc = subprocess.Popen([sys.executable, "-m", "mu_service", "--map", f"{name}={path}", "--listen", ep,
                             "--log-level", "WARNING", *(extra or [])], cwd=service_root or ROOT, stdout=fh,
                            stderr=subprocess.STDOUT, env=env)
    from mu_client import NoService, PlannerClient

    with PlannerClient(ep) as c:
        deadline = time.monotonic() + 600
        while True:
            try:
                c.wait_for_service(2.0, map=name)
                break
            except NoService:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit(f"service for {path} did not start:\n{log.read_text()}") from None
    return proc, ep


def run_one(ep: str, name: str, robots: int, duration: float, update_rate: float, out: Path,
            rate: float = 0.0, goals: int = 8, grid_file: Path | None = None, pipeline: int = 1,
            obstacles: str = "sensed", extra: Sequence[str] = ()) -> dict[str, Any]:
    args = [sys.executable, "-m", "mu_client.loadtest", "--map", name, "--robots", str(robots),
            "--duration", str(duration), "--goals", str(goals), "--json", str(out), "--connect", ep, "--quiet",
            "--timeout", "10"]
    if grid_file is not None:
        args += ["--grid-file", str(grid_file)]
    if rate > 0:
        args += ["--rate", str(rate)]
    if update_rate > 0:
        args += ["--update-rate", str(update_rate)]
        if pipeline > 1:
            args += ["--update-pipeline", str(pipeline)]
        if obstacles != "sensed":
            args += ["--obstacles", obstacles]
    args += list(extra)
    r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=duration + 300)
    if not out.exists():
        raise SystemExit(f"loadtest failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    rep: dict[str, Any] = json.loads(out.read_text())
    rep["exit_status"] = r.returncode
    print(r.stdout, flush=True)
    return rep


def table(rows: list[dict[str, Any]]) -> str:
    head = ("| map | robots | procs | rate/robot | updates | plans/s | p50 ms | p95 ms | p99 ms | max ms | "
            "service p50 / p99 ms | cache hits | errors | invalid | ok |\n"
            "|---|---:|---:|---|---|---:|---:|---:|---:|---:|---|---:|---|---:|---|")
    out = [head]
    for r in rows:
        lat = r["latency_ms"]
        errs = ", ".join(f"{k} {v}" for k, v in r["errors"].items()) or "0"
        upd = f"{r['update_rate_hz']:g} Hz ({r['updates']['applied']})" if r["updates"] else "none"
        rate = f"{r['rate_hz']:g} Hz" if r["rate_hz"] else "max"
        svc = r["service_latency_ms"]
        out.append(f"| {r['map']} {r['map_shape'][0]}x{r['map_shape'][1]} | {r['robots']} | {r['processes']} | "
                   f"{rate} | {upd} | "
                   f"{r['throughput']:,.0f} | {lat['p50']:.2f} | {lat['p95']:.2f} | {lat['p99']:.2f} | "
                   f"{lat['max']:.1f} | {svc['p50']:.2f} / {svc['p99']:.2f} | {r['cache_hit_rate']:.0%} | {errs} | "
                   f"{r['invalid_plans']} | "
                   f"{'yes' if r['exit_status'] == 0 else 'NO'} |")
    return "\n".join(out)


# ------------------------------------------------------------ dynamic maps
DYN_BEGIN, DYN_END = "<!-- dynamic-maps:begin -->", "<!-- dynamic-maps:end -->"
DYN_JSON = ROOT / "bench" / "results" / "loadtest_dynamic.json"


def write_movingai(occ: Any, path: Path) -> None:
    """``occ`` (True = blocked) as a Moving AI octile map."""
    import numpy as np

    rows = np.where(occ, ord("@"), ord(".")).astype(np.uint8)
    h, w = occ.shape
    body = "\n".join(r.tobytes().decode("ascii") for r in rows)
    path.write_text(f"type octile\nheight {h}\nwidth {w}\nmap\n{body}\n", encoding="ascii")


def dynamic_maps(big: Path, tmp: Path, sizes: list[int]) -> list[tuple[str, Path]]:
    """Berlin_0_512 itself (512²) and the same city at twice the resolution (1024²: every
    cell split into 2x2)."""
    import numpy as np

    from mu_client.grids import load_grid

    out = []
    occ = load_grid(big)
    for n in sizes:
        k = n // occ.shape[0]
        if k <= 1:
            out.append((f"berlin-{occ.shape[0]}", big))
            continue
        path = tmp / f"{big.stem}_x{k}.map"
        write_movingai(np.kron(occ, np.ones((k, k), dtype=bool)), path)
        out.append((f"berlin-{n}", path))
    return out


def _proc_cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) of process ``pid`` so far, from /proc (None elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _children_cpu_s() -> float:
    """CPU seconds of this process's waited-for descendants (the load generator's runs)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def dyn_row(rep: dict[str, Any], load: tuple[float, float],
            cores: tuple[float | None, float | None] = (None, None)) -> dict[str, Any]:
    """The figures of one dynamic run, as stored in DYN_JSON; ``cores``: the CPU the
    service and the load generator used, in cores over the load generator's run."""
    svc = rep.get("service") or {}
    return {
        "map": f"{rep['map_shape'][0]}x{rep['map_shape'][1]}", "update_hz": rep["update_rate_hz"],
        "offered": rep["offered_per_s"], "plans_per_s": rep["throughput"], "served": rep["served_fraction"],
        "p50": rep["latency_ms"]["p50"], "p99": rep["latency_ms"]["p99"], "max": rep["latency_ms"]["max"],
        "service_p50": rep["service_latency_ms"]["p50"], "service_p99": rep["service_latency_ms"]["p99"],
        "wire_p50": (rep.get("wire_latency_ms") or {}).get("p50"), "wire_p99": (rep.get("wire_latency_ms") or {}).get("p99"),
        "cache_hits": rep["cache_hit_rate"],
        "behind": rep.get("field_versions_behind"), "staleness_ms": svc.get("staleness_ms"),
        "fields_per_s": svc.get("fields_per_s"), "lazy_plans": svc.get("lazy_plans"), "refactor": svc.get("refactor"),
        "urgent": svc.get("urgent_refreshed"),
        # the machine's speed in this row: the same fields cost more CPU in its slower hours
        "refresh_ms": svc.get("refresh_ms_per_field"),
        "updates": rep["updates"]["applied"] if rep["updates"] else 0,
        "placed": rep["updates"]["placed"] if rep["updates"] else None,
        "obstacles": (rep["updates"] or {}).get("obstacles", "sensed"),
        "errors": rep["errors"], "invalid": rep["invalid_plans"], "ok": rep["exit_status"] == 0,
        "load": list(load), "cores": list(cores),
        # the load generator's GIL switch interval (ms; rows before stop 31: Python's 5 ms)
        "switch_ms": (rep.get("switch_interval_ms") or [None])[0],
    }


def _fmt(v: Any, spec: str = "g", none: str = "–") -> str:
    return none if v is None else format(v, spec)


def dyn_table(rows: list[dict[str, Any]]) -> str:
    head = ("| map | updates/s (applied) | plans/s of offered | p50 ms | p99 ms | max ms | at the reply callback p50 / p99 ms | service p50 / p99 ms | "
            "cache hits | field versions behind p50 / p99 / max | field staleness ms p50 / p99 / max | "
            "fields computed/s | refresh CPU ms a field | refactorizations (versions absorbed: mean / max) | errors | invalid | load avg | "
            "cores: service / load | load GIL switch ms |\n"
            "|---|---|---|---:|---:|---:|---|---|---:|---|---|---:|---:|---|---|---:|---|---|---:|")
    out = [head]
    for r in rows:
        b, st, rf = r["behind"], r["staleness_ms"], r["refactor"]
        behind = "0 (by rule)" if b is None else f"{b['p50']:g} / {b['p99']:g} / {b['max']:g}"
        stale = "0 (by rule)" if st is None else f"{st['p50']:.0f} / {st['p99']:.0f} / {st['max']:.0f}"
        refac = "–" if rf is None else f"{rf['count']} ({rf['absorbed_mean']:.1f} / {rf['absorbed_max']})"
        errs = ", ".join(f"{k} {v}" for k, v in r["errors"].items()) or "0"
        served = f"{r['plans_per_s']:,.0f} of {r['offered']:,.0f} ({r['served']:.1%})"
        svc = "–" if r.get("service_p50") is None else f"{r['service_p50']:.2f} / {r['service_p99']:.2f}"
        wire = "–" if r.get("wire_p50") is None else f"{r['wire_p50']:.2f} / {r['wire_p99']:.2f}"
        hits = "–" if r.get("cache_hits") is None else f"{r['cache_hits']:.0%}"
        out.append(f"| {r['map']} | {r['update_hz']:g} ({r['updates']}) | {served} | {r['p50']:.2f} | "
                   f"{r['p99']:.2f} | {r['max']:.0f} | {wire} | {svc} | {hits} | {behind} | {stale} | {_fmt(r['fields_per_s'], '.1f')}"
                   f"{_lazy(r.get('lazy_plans'), r.get('urgent'))} | {_fmt(r.get('refresh_ms'), '.1f')} | "
                   f"{refac} | {errs} | {r['invalid']}{'' if r['ok'] else ' (FAILED)'} | "
                   f"{r['load'][0]:.1f} → {r['load'][1]:.1f} | {_cores(r.get('cores'))} | "
                   f"{_fmt(r.get('switch_ms'), 'g', '5 (Python)')} |")
    return "\n".join(out)


def _lazy(n: int | None, urgent: int | None = None) -> str:
    """Plans that climbed a field solved only along their path, beside the fields
    computed (services before 2026-12-17 have none), and how many of the fields
    computed were urgent (a plan's path on them was cut; rows before 2026-12-25 have
    no count)."""
    parts = ([f"+{n:,} lazy plans"] if n else []) + ([f"{urgent:,} urgent"] if urgent else [])
    return f" ({'; '.join(parts)})" if parts else ""


def _cores(c: list[float | None] | None) -> str:
    if not c or c[0] is None or c[1] is None:
        return "–"
    return f"{c[0]:.2f} / {c[1]:.2f}"


def dynamic(args: argparse.Namespace) -> int:
    """The update-rate dimension (issue 16): Berlin 512² and 1024², 100 robots x 5 Hz,
    32 goal stations, updates at each of ``--rates``; figures stored under ``--label``."""
    if not args.big.is_file():
        print(f"the dynamic-maps bench needs {args.big}", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="mu-loadtest-dyn-"))
    rates = [float(v) for v in args.rates.split(",")]
    sizes = [int(v) for v in args.sizes.split(",")]
    extra = args.service_args.split() if args.service_args else []
    rows = []
    maps = dynamic_maps(args.big, tmp, sizes)
    root = args.service_root
    if args.warmup > 0:  # numba compiles the update kernels once (on disk): not in a measured row
        proc, ep = start_service(maps[0][0], maps[0][1], tmp / "warmup.log", extra, root)
        try:
            run_one(ep, maps[0][0], 20, args.warmup, 4.0, tmp / "warmup.json", rate=5.0, goals=4,
                    grid_file=maps[0][1])
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    for name, path in maps:
        for upd in rates:
            proc, ep = start_service(name, path, tmp / f"{name}-{upd:g}.log", extra, root)
            try:
                load0 = os.getloadavg()[0]
                print(f"== {name} at {upd:g} updates/s on {ep} (load average {load0:.2f})", flush=True)
                svc0, gen0, t0 = _proc_cpu_s(proc.pid), _children_cpu_s(), time.monotonic()
                rep = run_one(ep, name, args.dyn_robots, args.duration, upd, tmp / f"{name}-{upd:g}.json",
                              rate=args.dyn_rate, goals=args.dyn_goals, grid_file=path,
                              pipeline=args.update_pipeline, obstacles=args.obstacles,
                              extra=args.loadtest_args.split() if args.loadtest_args else ())
                wall, svc1 = time.monotonic() - t0, _proc_cpu_s(proc.pid)
                cores = (None if svc0 is None or svc1 is None else (svc1 - svc0) / wall,
                         (_children_cpu_s() - gen0) / wall)
                rows.append(dyn_row(rep, (load0, os.getloadavg()[0]), cores))
            finally:
                proc.terminate()
                proc.wait(timeout=30)
    store = json.loads(DYN_JSON.read_text()) if DYN_JSON.is_file() else {}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root or ROOT, capture_output=True,
                            text=True).stdout.strip()
    command = " ".join(["python", "bench/loadtest.py", *sys.argv[1:]])
    old = store.get(args.label)
    if old is not None and old.get("commit") == commit:
        # the same checkout measured in several shorter runs (say one per map size): a
        # row of this run replaces the stored one of the same map and update rate only
        new = {(r["map"], r["update_hz"]) for r in rows}
        rows = sorted([r for r in old["rows"] if (r["map"], r["update_hz"]) not in new] + rows,
                      key=lambda r: (int(r["map"].split("x")[0]), r["update_hz"]))
        command = old["command"] if old["command"] == command else f"{old['command']}; {command}"
    store[args.label] = {"command": command, "commit": commit, "when": time.strftime("%Y-%m-%d %H:%M"),
                         "rows": rows}
    DYN_JSON.write_text(json.dumps(store, indent=1) + "\n", encoding="utf-8")
    section = [DYN_BEGIN, "## Dynamic maps: the update-rate dimension (issue 16)", "",
               f"`mu-loadtest --robots {args.dyn_robots} --rate {args.dyn_rate:g} --goals {args.dyn_goals} "
               f"--duration {args.duration:g} --update-rate R` against a fresh `mu-service` per row, on "
               "`Berlin_0_512.map` (512²) and the same city at twice the resolution (1024²: each cell split "
               "into 2x2).  Obstacles (up to 3x3 cells, at most 4 at a time, added and removed) appear where "
               "robots drive: a quarter on a path a robot just received, the rest 1-3 cells beside one (with "
               "`--obstacles routes`, the tables that say so: on and beside 64 fixed routes instead, the same "
               "obstacles in every run).  "
               "*plans/s of offered*: successful plans per second against robots x rate; *p50, p99, max*: "
               "the client's round trip as the robot's coroutine sees it; *at the reply callback*: the same round trip "
               "as the client's Zenoh reply callback saw it (recorded since stop 31: the difference is the load "
               "generator's own event loop: a worker process's robots' replies and path checks on one loop); *service*: the service's own time, arrival to reply (the rest is "
               "Zenoh and the load generator, which shares the 2 cores); *field versions "
               "behind*: per plan, its version minus the version of the field it climbed; *field "
               "staleness*: the service's own measure of how long the climbed field had been superseded; "
               "*fields computed/s*: whole field solves of the service (on demand and in the background), "
               "and the plans that climbed a newer field solved only along their path instead (*lazy plans*); "
               "*refresh CPU ms a field*: the background refresh's CPU time over the fields it solved (the same "
               "fields of the same code: the machine's speed in that row; recorded since stop 31); "
               "*invalid*: paths blocked in the version they state (a cell, or a diagonal step the map's "
               "corner rule forbids there), or older than a version acknowledged before the request was sent.  *load avg*: the 1-minute load average before and after the "
               "run (2 cores; service and load generator share them).  *cores*: the CPU time the service "
               "and the load generator (all its processes, its start included) used during the row, divided "
               "by the row's wall time (recorded since the packed paths, 9ed9e6d).", ""]
    for label, run in store.items():
        section += [f"### {label}", "", f"`{run['command']}` at {run['commit']} ({run['when']})", "",
                    dyn_table(run["rows"]), ""]
    section.append(DYN_END)
    text = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
    if DYN_BEGIN in text and DYN_END in text:
        text = text[:text.index(DYN_BEGIN)] + "\n".join(section) + text[text.index(DYN_END) + len(DYN_END):]
    else:
        text = text.rstrip("\n") + "\n\n" + "\n".join(section) + "\n"
    args.out.write_text(text, encoding="utf-8")
    print(dyn_table(rows))
    return 0 if all(r["ok"] for r in rows) else 1


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dynamic", action="store_true",
                   help="run the update-rate dimension (issue 16) instead: see --rates, --sizes, --label")
    p.add_argument("--rates", default="0,1,4,16", help="--dynamic: update rates (Hz)")
    p.add_argument("--sizes", default="512,1024", help="--dynamic: map sizes (Berlin_0_512, scaled up)")
    p.add_argument("--label", default="after", help="--dynamic: the name of this set of rows")
    p.add_argument("--service-args", default="", help="--dynamic: extra mu-service options")
    p.add_argument("--loadtest-args", default="", help="--dynamic: extra mu-loadtest options "
                                                       "(e.g. \"--switch-interval-ms 5\", Python's default)")
    p.add_argument("--service-root", type=Path,
                   help="--dynamic: run the service of this checkout (e.g. a worktree of main before a "
                        "change); the load test is always this one's")
    p.add_argument("--dyn-robots", type=int, default=100)
    p.add_argument("--dyn-rate", type=float, default=5.0)
    p.add_argument("--dyn-goals", type=int, default=32)
    p.add_argument("--warmup", type=float, default=6.0,
                   help="--dynamic: seconds of a discarded run first (numba compiles the update kernels)")
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument("--robots", default="1,10,100")
    p.add_argument("--update-rate", type=float, default=2.0)
    p.add_argument("--update-pipeline", type=int, default=1, metavar="N",
                   help="--dynamic: mu-loadtest's updates in flight at once (default 1: each acknowledged "
                        "before the next; see mu-loadtest --update-pipeline)")
    p.add_argument("--obstacles", choices=("sensed", "routes"), default="sensed",
                   help="--dynamic: where mu-loadtest places obstacles (see mu-loadtest --obstacles; "
                        "'routes': the same obstacles in every run, for comparing two checkouts)")
    p.add_argument("--paced-rate", type=float, default=30.0,
                   help="also run the largest fleet at this rate per robot (default 30 Hz: 3,000 plans/s offered)")
    p.add_argument("--big-update-rate", type=float, default=0.5,
                   help="update rate on the 512x512 map (default 0.5 Hz: each version refactors it and "
                        "re-solves the stations' fields)")
    p.add_argument("--big", type=Path, default=DEFAULT_BIG)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "loadtest.md")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    if args.dynamic:
        return dynamic(args)
    robots = [int(v) for v in args.robots.split(",")]
    maps = [("cave", ROOT / "maps" / "cave.png")]
    if args.big.is_file():
        maps.append((args.big.stem.replace("_", "-").lower(), args.big))
    else:
        print(f"skipping the 512x512 map: {args.big} not found", file=sys.stderr)
    rows: list[dict[str, Any]] = []
    tmp = Path(tempfile.mkdtemp(prefix="mu-loadtest-bench-"))
    for name, path in maps:
        t0 = time.perf_counter()
        proc, ep = start_service(name, path, tmp / f"{name}.log")
        print(f"== {name} ({path}) ready in {time.perf_counter() - t0:.1f} s on {ep}", flush=True)
        try:
            for upd in (0.0, args.update_rate if name == "cave" else args.big_update_rate):
                for n in robots:
                    rows.append(run_one(ep, name, n, args.duration, upd, tmp / f"{name}-{n}-{upd}.json"))
                if args.paced_rate > 0 and max(robots) > 1:
                    n = max(robots)
                    rows.append(run_one(ep, name, n, args.duration, upd, tmp / f"{name}-{n}-{upd}-paced.json",
                                        rate=args.paced_rate))
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    cpu = os.cpu_count()
    text = (
        "# Load test: mu-loadtest against mu-service on loopback\n\n"
        f"Generated by `python bench/loadtest.py --duration {args.duration:g} --robots {args.robots} "
        f"--update-rate {args.update_rate:g} --big-update-rate {args.big_update_rate:g} --paced-rate {args.paced_rate:g}` on {platform.node() or 'this machine'} ({cpu} CPUs, "
        f"Python {platform.python_version()}); service and load generator share the machine.\n\n"
        "*rate/robot* max: robots ask as fast as they can (one request in flight each; by Little's law "
        "latency = robots / throughput, so 100 closed-loop robots cannot see 5 ms at 3,000 plans/s); a rate: "
        "each robot asks that often (open loop), so the largest fleet offers robots x rate plans/s.  "
        "Load comes from mu-loadtest's default number of processes (*procs*: half the CPUs, at least two), "
        "goals from 8 stations (warmed before the clock starts), starts from the previous goal or a random "
        "free cell.  Latency is the client's round trip; *service* the service's own time (arrival to "
        "reply, from each reply's timings).  *updates*: acknowledged updates per second "
        "(count applied), random obstacles of up to 3x3 cells added and removed; each new version "
        "invalidates the cached fields.  Every returned path was checked against the grid of the version "
        "it claims (*invalid*); *ok* is mu-loadtest's exit status.  Expected errors with updates: "
        "START_OCCUPIED / GOAL_OCCUPIED / NO_VALID_PATH when an obstacle lands on a start or closes a "
        "passage.\n\n" + table(rows) + "\n"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    old = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
    if DYN_BEGIN in old and DYN_END in old:  # keep the dynamic-maps section
        text += "\n" + old[old.index(DYN_BEGIN):old.index(DYN_END) + len(DYN_END)] + "\n"
    args.out.write_text(text, encoding="utf-8")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    print(text)
    return 0 if all(r["exit_status"] == 0 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
