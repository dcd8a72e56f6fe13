"""``mu-loadtest``: a simulated fleet against a running mu-service.

    mu-loadtest --map cave --robots 100 --duration 30 [--rate HZ] [--goals K]
                [--update-rate HZ] [--processes P] [--json out.json]

**Robots.**  ``--robots`` robots are spread over ``--processes`` worker processes
(``spawn``; each with its own Zenoh session and an :class:`AsyncPlannerClient`, one
asyncio task per robot), so the client's GIL is not the bottleneck.  The default is
half the CPUs but at least two (one process's GIL caps the load at about 3,000
plans/s: the Zenoh calls, not the robots, take most of a worker's time), leaving the
rest to a service on the same host;
give more when the service runs elsewhere.  Each worker runs with a GIL switch interval
of ``--switch-interval-ms`` (0.5 ms; Python's is 5 ms), so that one robot's reply does
not wait for the others' path checks as no single robot process would.  A robot drives
from goal station to goal station: each request's goal is one of ``--goals`` K stations
(free cells drawn once), its start is the robot's previous goal or, half of the time, a
random free cell.  Stations and starts come from the largest 4-connected free region,
so every request has a path on the initial map.  With ``--rate`` each robot asks that
many times per second; without it, as fast as it can (one request in flight per robot).
Before the clock starts, one plan per station warms the field cache, so without
updates the test measures cached-goal plans.

**Concurrent updates.**  With ``--update-rate HZ``, the main process adds small
obstacles (rectangles up to ``--obstacle-size`` cells a side, on free cells, never on a
station) and removes them again, keeping at most ``--max-obstacles`` at a time.  They
appear where a robot's sensor would see them: each worker sends the path of a recent
plan twice a second, and each obstacle lands on one of those paths (a share
``--cut-fraction``, default a quarter: it cuts a path in use) or 1-3 cells beside it
(random free cells only until the first path comes).  With ``--obstacles routes`` they
land on and beside 64 fixed routes instead (plans to the stations on the initial map,
chosen by ``--seed``): the same obstacles in the same order in every run of a seed, as
two builds' comparison needs (the robots' paths, and so the default's obstacles, depend
on timing).  Each update is *acknowledged* and
sent with ``base_version`` = the version it was computed on, so the grid of every
version is known exactly; the free-space hash of each ack is checked against the
reconstruction.  Outstanding obstacles are removed at the end.

**Validation.**  Every returned path must run from the requested start to the goal by
8-neighbour moves, and is checked, cell by cell, against the grid of the version the
reply claims, rebuilt from the initial grid plus the acknowledged updates
(:class:`mu_client.grids.VersionHistory`), and each diagonal step against the map's
corner rule (``MapInfo.corners``: under "no-squeeze" no step between two cells blocked
in that version, under "forbid" none past a blocked cell); a reply whose version is
older than one acknowledged before the request was sent is invalid too.  The initial grid comes over the wire (a
grid query: the newest version's occupancy and its free-space hash), so the load test
runs from any directory and any host; with ``--grid-file`` it is read from that file
instead and must have the service's free-space hash (``--reset-grid`` then makes the
file's grid the current version with an acknowledged whole-grid update).

**Report.**  A live progress line, then a table: requests, plans, throughput (and,
with ``--rate``, the share of the offered robots x rate served), p50 / p95 / p99 / max
round-trip latency (as each robot's coroutine sees it: with its process's event-loop delays,
the replies and path checks of all the process's robots on one loop; beside it the same round
trip as the client's Zenoh reply callback saw it, and the service's own time), errors by code, invalid plans, how many versions each plan's field
was behind the version the plan is valid in (when the service reports ``field_version``)
and the fields the service computed meanwhile (from ``mu/status`` before and after).
``--json`` writes the same as JSON (``throughput``, ``latency_ms``, ``errors``,
``invalid_plans``, ``field_versions_behind``, ``service``, ...).

**Exit status.**  0 when every plan was valid, every plan could be checked, and no
unexpected error happened; 1 otherwise; 2 on bad usage or an unusable map.  Expected
errors: with updates, START_OCCUPIED, GOAL_OCCUPIED and NO_VALID_PATH (an obstacle may
land on a start or close a corridor); add more with ``--allow-errors``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import queue
import random
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ._base import Plan
from ._loadreport import format_table, map_status, percentiles, service_report
from ._loadupdates import Updater, fixed_routes, largest_region
from ._sync import PlannerClient
from .cli import add_connection_args, client_from_args, error_name
from .errors import MuError
from .grids import VersionHistory, free_space_hash, grid_array, load_grid

__all__ = ["main", "parse_args", "run", "LoadConfig"]

EXPECTED_WITH_UPDATES = frozenset({"START_OCCUPIED", "GOAL_OCCUPIED", "NO_VALID_PATH"})
_PROGRESS_S = 0.5
#: the workers' GIL switch interval (ms).  A worker is many robots on one event loop:
#: with Python's 5 ms, a reply's Zenoh callback waits for the GIL while the loop checks
#: other robots' paths, and the robots' requests leave in clumps.  One robot process
#: sees neither; at 0.5 ms the load test's 4 Hz p99 was 16.8-19.8 ms against 25.3-41.4
#: with 5 ms, the service's own p99 7.7-9.0 against 11.5-16.3 (3 alternating pairs,
#: bench/results/loadtest.md, stop 31)
DEFAULT_SWITCH_INTERVAL_MS = 0.5


# ------------------------------------------------------------------ config
@dataclass
class LoadConfig:
    """Everything a worker process needs (pickled to it)."""

    wid: int
    connect: list[str] | None
    zenoh_config: str | None
    map: str
    robots: list[int]
    duration: float
    rate: float
    timeout: float
    seed: int
    stations: list[tuple[int, int]]
    pool: np.ndarray
    base: np.ndarray
    base_version: int
    #: the map's corner rule (``MapInfo.corners``): a diagonal step it forbids is invalid
    corners: str = "no-squeeze"
    #: the worker's GIL switch interval (``sys.setswitchinterval``), seconds
    switch_interval: float = DEFAULT_SWITCH_INTERVAL_MS / 1e3


@dataclass
class WorkerResult:
    wid: int
    requests: int = 0
    plans: int = 0
    cache_hits: int = 0
    invalid: int = 0
    unverified: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    latency_ms: bytes = b""
    service_ms: bytes = b""
    wire_ms: bytes = b""
    invalid_examples: list[dict[str, Any]] = field(default_factory=list)
    #: per plan: its version minus the version of the field it climbed (uint16; empty
    #: when the service does not report ``field_version``)
    behind: bytes = b""
    #: plans whose version was older than one acknowledged before they were sent
    older_than_acked: int = 0
    versions: tuple[int, int] = (0, 0)
    #: the GIL switch interval in effect in the worker (ms)
    switch_interval_ms: float = 0.0
    fatal: str | None = None


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="mu-loadtest", description="Simulated robot fleet against mu-service.",
                                epilog="See the module documentation of mu_client.loadtest.")
    p.add_argument("--map", required=True, help="map name (e.g. cave)")
    p.add_argument("--robots", type=int, default=10, help="simulated robots (default 10)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of load (default 10)")
    p.add_argument("--rate", type=float, default=0.0, metavar="HZ",
                   help="requests per second per robot (default 0: as fast as possible)")
    p.add_argument("--goals", type=int, default=8, metavar="K", help="goal stations (default 8)")
    p.add_argument("--update-rate", type=float, default=0.0, metavar="HZ",
                   help="acknowledged map updates per second (default 0: none)")
    p.add_argument("--update-pipeline", type=int, default=1, metavar="N",
                   help="updates in flight at once (default 1: each waits for its acknowledgement before the "
                        "next). N > 1: a sensor that keeps its rate while acknowledgements wait for the "
                        "service's factorization; each is still compare-and-set, on the version the ones "
                        "before it make, sent in order")
    p.add_argument("--obstacle-size", type=int, default=3, help="largest obstacle side in cells (default 3)")
    p.add_argument("--max-obstacles", type=int, default=4, help="obstacles present at once at most (default 4)")
    p.add_argument("--cut-fraction", type=float, default=0.25, metavar="F",
                   help="share of obstacles placed on a robot's recent path (the others appear 1-3 cells "
                        "beside one; default 0.25)")
    p.add_argument("--obstacles", choices=("sensed", "routes"), default="sensed",
                   help="where obstacles appear: 'sensed' (default): on and beside the paths robots "
                        "received lately, as a robot's sensor would see them (which paths, so which "
                        "obstacles, depends on timing); 'routes': on and beside a fixed set of routes "
                        "robots drive (plans to the stations on the initial map, chosen by --seed), "
                        "so that two runs with one seed place the same obstacles")
    p.add_argument("--processes", type=int, default=0,
                   help="worker processes (default: half the CPU count, at least 2)")
    p.add_argument("--grid-file", help="start from this map file's grid instead of the service's (default: "
                                       "the service's grid, fetched with a grid query)")
    p.add_argument("--reset-grid", action="store_true",
                   help="with --grid-file: if the service's grid differs from the file's, replace it by the "
                        "file's (acknowledged)")
    p.add_argument("--allow-errors", default="", metavar="CODES",
                   help="comma-separated error names that count as expected (e.g. NO_SERVICE,QUERY_TIMEOUT)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument("--json", metavar="OUT", help="write the report as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--zenoh-threads", type=int, default=1, metavar="N",
                   help="Zenoh thread pools of this process and its workers on one runtime of N threads "
                        "(default 1; 0: Zenoh's defaults; ZENOH_RUNTIME in the environment wins); see "
                        "mu_schemas.runtime")
    p.add_argument("--switch-interval-ms", type=float, default=DEFAULT_SWITCH_INTERVAL_MS, metavar="MS",
                   help="the worker processes' GIL switch interval (default 0.5: a worker runs many robots on one "
                        "event loop, and at Python's 5 ms their replies wait for each other's path checks)")
    add_connection_args(p)
    args = p.parse_args(argv)
    if not 0.01 <= args.switch_interval_ms <= 100.0:
        p.error(f"--switch-interval-ms must be within 0.01..100, got {args.switch_interval_ms}")
    if args.zenoh_threads < 0:
        p.error("--zenoh-threads must be >= 0")
    if args.robots < 1 or args.duration <= 0 or args.goals < 1 or args.rate < 0 or args.update_rate < 0:
        p.error("--robots and --goals must be >= 1, --duration > 0, rates >= 0")
    if args.processes < 0 or args.obstacle_size < 1 or args.max_obstacles < 1 or args.update_pipeline < 1:
        p.error("--processes >= 0, --obstacle-size, --max-obstacles and --update-pipeline >= 1")
    if not 0.0 <= args.cut_fraction <= 1.0:
        p.error("--cut-fraction must be within [0, 1]")
    return args


# ------------------------------------------------------------------ checks
def _shape_error(cells: Sequence[tuple[int, int]], start: tuple[int, int], goal: tuple[int, int]) -> str | None:
    """Why the path is not a chain of 8-neighbour moves from start to goal, if it is not."""
    if not cells or cells[0] != start or cells[-1] != goal:
        return "does not run from the start to the goal"
    if len(cells) > 1:
        arr = np.asarray(cells, dtype=np.int64)
        steps = np.abs(np.diff(arr, axis=0)).max(axis=1)
        if not (steps == 1).all():
            return "has a move that is not to an 8-neighbour"
    return None


def _path_ok(cells: Sequence[tuple[int, int]], start: tuple[int, int], goal: tuple[int, int],
             blocked: frozenset[tuple[int, int]] | set[tuple[int, int]], h: int, w: int,
             corners: str = "no-squeeze") -> bool:
    """The per-plan check of the hot loop: True only when ``_shape_error`` finds
    nothing, no cell is blocked in (or outside) the ``h`` x ``w`` grid whose
    blocked cells are ``blocked``, and no diagonal step breaks the corner rule
    ``corners`` there; False means "look closer" (the full checks, :func:`_path_problem`,
    then decide and report)."""
    if not cells or cells[0] != start or cells[-1] != goal:
        return False
    squeeze, forbid = corners == "no-squeeze", corners == "forbid"
    pr, pc = start
    if start in blocked or not (0 <= pr < h and 0 <= pc < w):
        return False
    for rc in cells[1:]:
        r, c = rc
        dr, dc = r - pr, c - pc
        if not (-1 <= dr <= 1 and -1 <= dc <= 1) or (dr == 0 and dc == 0) or rc in blocked \
                or not (0 <= r < h and 0 <= c < w):
            return False
        if dr and dc and (squeeze or forbid):
            a, b = (r, pc) in blocked, (pr, c) in blocked
            if (a and b) or (forbid and (a or b)):
                return False
        pr, pc = r, c
    return True


def _path_problem(history: VersionHistory, cells: Sequence[tuple[int, int]], version: int,
                  corners: str) -> dict[str, Any] | None:
    """Why a path (already a chain of 8-neighbour moves) is invalid in ``version`` of
    ``history``: the cells blocked there, or the diagonal steps the map's corner rule
    ``corners`` forbids there (a step between two blocked cells under "no-squeeze",
    past any blocked cell under "forbid"); None when it is valid."""
    bad = history.blocked_cells(cells, version)
    if bad:
        return {"version": version, "blocked": bad[:10], "n_cells": len(cells)}
    steps = history.corner_violations(cells, version, corners)
    if steps:
        return {"version": version, "corner_rule": corners, "n_cells": len(cells),
                "steps": [[list(cells[k - 1]), list(cells[k])] for k in steps[:5]]}
    return None


# ------------------------------------------------------------------ worker
def _worker_entry(cfg: LoadConfig, inbox: Any, outbox: Any) -> None:
    sys.setswitchinterval(cfg.switch_interval)
    try:
        asyncio.run(_worker(cfg, inbox, outbox))
    except BaseException as exc:  # report, never hang the parent
        outbox.put(("result", WorkerResult(cfg.wid, fatal=f"{type(exc).__name__}: {exc}")))


async def _worker(cfg: LoadConfig, inbox: Any, outbox: Any) -> None:
    from ._async import AsyncPlannerClient

    loop = asyncio.get_running_loop()
    history = VersionHistory(cfg.base, cfg.base_version)
    start_fut: asyncio.Future[float] = loop.create_future()
    end_fut: asyncio.Future[int] = loop.create_future()
    res = WorkerResult(cfg.wid, switch_interval_ms=sys.getswitchinterval() * 1e3)
    latencies: list[float] = []
    service_ms: list[float] = []
    #: the round trip as the client's Zenoh reply callback saw it (Plan.latency_ms): the
    #: latencies above also hold this process's own event-loop delays (all its robots'
    #: replies and their path checks on one loop)
    wire_ms: list[float] = []
    pending: list[tuple[int, tuple[tuple[int, int], ...]]] = []
    behind: list[int] = []
    #: the cells of a recent plan, sent with the progress (the updater's sensor model)
    recent: list[Any] = [None]

    def check(version: int, cells: tuple[tuple[int, int], ...]) -> None:
        why = _path_problem(history, cells, version, cfg.corners)
        if why is not None:
            res.invalid += 1
            if len(res.invalid_examples) < 5:
                res.invalid_examples.append(why)

    def shape_error(plan: Plan, start: tuple[int, int], goal: tuple[int, int]) -> str | None:
        return _shape_error(plan.cells, start, goal)

    h, w = history.shape
    #: the blocked cells of the latest known version, kept up to date by each delta
    #: (rebuilding it per version cost ~50 ms of a 512² map's 100k cells, at every version)
    blocked_now: set[tuple[int, int]] = set(map(tuple, np.argwhere(history.current()).tolist()))

    def latest_blocked() -> set[tuple[int, int]]:
        return blocked_now

    def fast_valid(cells: tuple[tuple[int, int], ...], start: tuple[int, int], goal: tuple[int, int],
                   blocked: set[tuple[int, int]]) -> bool:
        return _path_ok(cells, start, goal, blocked, h, w, cfg.corners)

    def on_message(msg: tuple[Any, ...]) -> None:  # on the loop
        kind = msg[0]
        if kind == "start" and not start_fut.done():
            start_fut.set_result(float(msg[1]))
        elif kind == "delta":
            _, version, occ, freed = msg
            history.apply(version, occ, freed)
            blocked_now.update(map(tuple, occ))
            blocked_now.difference_update(map(tuple, freed))
            still = []
            for v, cells in pending:
                if history.known(v):
                    check(v, cells)
                else:
                    still.append((v, cells))
            pending[:] = still
        elif kind == "end" and not end_fut.done():
            end_fut.set_result(int(msg[1]))

    def reader() -> None:  # a thread: blocking reads of the parent's messages
        while True:
            msg = inbox.get()
            try:
                loop.call_soon_threadsafe(on_message, msg)
            except RuntimeError:
                return
            if msg[0] == "end":
                return

    threading.Thread(target=reader, name="mu-loadtest-inbox", daemon=True).start()
    # the start cells as tuples before "ready": at 1024² (786k free cells) this takes
    # ~0.7 s, which the robots lost at the start of every run when it came after it
    pool: list[tuple[int, int]] = list(map(tuple, cfg.pool.tolist()))
    client = AsyncPlannerClient(cfg.connect, config=cfg.zenoh_config, timeout=cfg.timeout)
    try:
        await client.wait_for_service(30.0, map=cfg.map)
        outbox.put(("ready", cfg.wid))
        t0 = await start_fut
        await asyncio.sleep(max(0.0, t0 - time.time()))
        stop_at = time.monotonic() + cfg.duration

        async def robot(rid: int) -> None:
            rng = random.Random(cfg.seed * 1_000_003 + rid)
            here: tuple[int, int] = rng.choice(cfg.stations)
            period = 1.0 / cfg.rate if cfg.rate > 0 else 0.0
            next_at = time.monotonic() + rng.random() * period
            while True:
                if period:
                    if next_at >= stop_at:
                        return  # its next request is after the end: done now, not a period later
                    now = time.monotonic()
                    if next_at > now:
                        await asyncio.sleep(next_at - now)
                    next_at = max(next_at + period, time.monotonic() - period)
                if time.monotonic() >= stop_at:
                    return
                goal = rng.choice(cfg.stations)
                start = here if rng.random() < 0.5 else rng.choice(pool)
                blocked = latest_blocked()
                for _ in range(8):
                    if start != goal and start not in blocked:
                        break
                    start = rng.choice(pool)
                res.requests += 1
                acked = history.latest  # every version this worker knows was acknowledged
                t = time.perf_counter()
                try:
                    plan: Plan = await client.plan(cfg.map, start, goal)
                except MuError as exc:
                    name = error_name(exc)
                    res.errors[name] = res.errors.get(name, 0) + 1
                    here = start if start not in blocked else rng.choice(pool)
                    continue
                latencies.append((time.perf_counter() - t) * 1e3)
                service_ms.append(plan.timings.total_ms)
                wire_ms.append(plan.latency_ms)
                res.plans += 1
                res.cache_hits += plan.cache_hit
                if plan.field_version is not None:
                    behind.append(plan.version - plan.field_version)
                if len(plan.cells) > 8:
                    recent[0] = plan.cells
                if plan.version < acked:
                    res.invalid += 1
                    res.older_than_acked += 1
                    if len(res.invalid_examples) < 5:
                        res.invalid_examples.append({"version": plan.version, "acknowledged": acked,
                                                     "reason": "older than a version acknowledged before "
                                                               "the request was sent"})
                if plan.version == history.latest and fast_valid(plan.cells, start, goal, latest_blocked()):
                    here = plan.goal
                    continue
                why = shape_error(plan, start, goal)
                if why is not None:
                    res.invalid += 1
                    if len(res.invalid_examples) < 5:
                        res.invalid_examples.append({"version": plan.version, "reason": why,
                                                     "start": list(start), "goal": list(goal)})
                elif history.known(plan.version):
                    check(plan.version, plan.cells)
                elif plan.version > history.latest:
                    pending.append((plan.version, plan.cells))
                else:
                    res.unverified += 1
                here = plan.goal

        async def progress() -> None:
            while True:
                await asyncio.sleep(_PROGRESS_S)
                outbox.put(("progress", cfg.wid, res.requests, res.plans, sum(res.errors.values()), res.invalid))
                if recent[0] is not None:
                    outbox.put(("path", cfg.wid, recent[0]))
                    recent[0] = None

        ticker = asyncio.ensure_future(progress())
        await asyncio.gather(*(robot(r) for r in cfg.robots))
        ticker.cancel()
        outbox.put(("done", cfg.wid))
        final = await end_fut
        # every delta up to `final` was queued before "end": they are all applied now
        for v, _cells in pending:
            if not history.known(v):
                res.unverified += 1
        del final
        res.versions = (history.base_version, history.latest)
    finally:
        client.close()
    res.latency_ms = np.asarray(latencies, dtype=np.float32).tobytes()
    res.service_ms = np.asarray(service_ms, dtype=np.float32).tobytes()
    res.wire_ms = np.asarray(wire_ms, dtype=np.float32).tobytes()
    res.behind = np.clip(np.asarray(behind, dtype=np.int64), 0, 65535).astype(np.uint16).tobytes()
    outbox.put(("result", res))


def _initial_grid(client: PlannerClient, args: argparse.Namespace, say: Any) -> tuple[np.ndarray, int]:
    if not args.grid_file:  # over the wire: the service's grid at its newest version
        reply = client.map_grid(args.map)
        try:
            return grid_array(reply), reply.version
        except ValueError as exc:
            raise SystemExit(f"mu-loadtest: the grid of {args.map!r} from the service is unusable: {exc}") from None
    info = client.map_info(args.map)
    path = args.grid_file
    if not Path(path).is_file():
        raise SystemExit(f"mu-loadtest: cannot read the map file {path!r} (--grid-file)")
    grid = load_grid(path)
    if grid.shape != (info.height, info.width):
        raise SystemExit(f"mu-loadtest: {path} is {grid.shape[0]}x{grid.shape[1]} but map {args.map!r} is "
                         f"{info.height}x{info.width}")
    if free_space_hash(grid) == info.free_space_hash:
        return grid, info.version
    if not args.reset_grid:
        raise SystemExit(f"mu-loadtest: the grid of {args.map!r} (version {info.version}) differs from {path}; "
                         "pass --reset-grid to replace it by the file's grid")
    ack = client.update_map(args.map, grid=grid, base_version=info.version)
    say(f"reset {args.map} to the grid of {path}: version {ack.version}")
    return grid, ack.version


def run(args: argparse.Namespace) -> tuple[dict[str, Any], int]:
    """Run the load test; returns (report, exit status)."""
    from mu_schemas.runtime import apply_runtime

    # before this process's first Zenoh session; the spawned workers inherit it
    apply_runtime(args.zenoh_threads)

    def say(message: str) -> None:
        if not args.quiet:
            print(message, file=sys.stderr, flush=True)

    allowed = {s.strip().upper() for s in args.allow_errors.split(",") if s.strip()}
    if args.update_rate > 0:
        allowed |= EXPECTED_WITH_UPDATES
    # default: half the CPUs (at least two: one worker's GIL caps it at ~3k plans/s),
    # leaving the rest to a service on the same host
    nproc = args.processes or max(2, (os.cpu_count() or 2) // 2)
    nproc = max(1, min(nproc, args.robots))
    with client_from_args(args) as client:
        grid, v0 = _initial_grid(client, args, say)
        corners = client.map_info(args.map).corners  # the map's rule for diagonal steps
        history = VersionHistory(grid, v0)
        region = largest_region(grid)
        if len(region) < 2:
            raise SystemExit(f"mu-loadtest: map {args.map!r} has fewer than two connected free cells")
        rng = np.random.default_rng(args.seed)
        k = min(args.goals, len(region))
        stations = [(int(r), int(c)) for r, c in region[rng.choice(len(region), size=k, replace=False)]]
        # warm the field cache: one plan to each station
        warm = client.plan_many([(args.map, stations[(i + 1) % k] if k > 1 else tuple(region[0]), s)
                                 for i, s in enumerate(stations)], return_exceptions=True)
        bad_warm = [w for w in warm if isinstance(w, MuError)]
        if bad_warm:
            say(f"warm-up: {len(bad_warm)} of {k} station plans failed: {bad_warm[0]}")

        ctx = mp.get_context("spawn")
        outbox = ctx.Queue()
        inboxes = [ctx.Queue() for _ in range(nproc)]
        robots = list(range(args.robots))
        procs = []
        for w in range(nproc):
            cfg = LoadConfig(w, args.connect, args.zenoh_config, args.map, robots[w::nproc], args.duration,
                             args.rate, args.timeout, args.seed, stations, region, grid, v0, corners,
                             args.switch_interval_ms / 1e3)
            pr = ctx.Process(target=_worker_entry, args=(cfg, inboxes[w], outbox), name=f"mu-loadtest-{w}",
                             daemon=True)
            pr.start()
            procs.append(pr)
        results: dict[int, WorkerResult] = {}
        ready: set[int] = set()
        deadline = time.monotonic() + 60.0
        while len(ready) < nproc:
            try:
                msg = outbox.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                raise SystemExit("mu-loadtest: worker processes did not get ready within 60 s") from None
            if msg[0] == "ready":
                ready.add(msg[1])
            elif msg[0] == "result":
                results[msg[1].wid] = msg[1]
                raise SystemExit(f"mu-loadtest: worker {msg[1].wid} failed: {msg[1].fatal}")
        updater = None
        if args.update_rate > 0:
            routes = fixed_routes(client, args.map, region, stations, args.seed) if args.obstacles == "routes" else None
            updater = Updater(client, args.map, history, args.update_rate, stations, args.obstacle_size,
                              args.max_obstacles, args.seed, inboxes, args.cut_fraction, args.update_pipeline,
                              routes)
        status0 = map_status(client, args.map)
        t0 = time.time() + 0.2
        for box in inboxes:
            box.put(("start", t0))
        time.sleep(max(0.0, t0 - time.time()))
        started = time.monotonic()
        if updater is not None:
            updater.start()
        progress: dict[int, tuple[int, int, int, int]] = {}
        done: set[int] = set()
        last_line = 0.0
        rate_mark = (started, 0)
        rate = 0.0
        while len(done) < nproc:
            try:
                msg = outbox.get(timeout=_PROGRESS_S)
            except queue.Empty:
                msg = ("tick",)
                if not any(p.is_alive() for p in procs):
                    break
            if msg[0] == "progress":
                progress[msg[1]] = msg[2:]
            elif msg[0] == "path":
                if updater is not None:
                    updater.paths.append(msg[2])
            elif msg[0] == "done":
                done.add(msg[1])
            elif msg[0] == "result":
                results[msg[1].wid] = msg[1]
                done.add(msg[1].wid)
            now = time.monotonic()
            if not args.quiet and now - last_line >= _PROGRESS_S:
                req = sum(p[0] for p in progress.values())
                ok = sum(p[1] for p in progress.values())
                errs = sum(p[2] for p in progress.values())
                inval = sum(p[3] for p in progress.values())
                if now - rate_mark[0] >= 1.0:
                    rate = (ok - rate_mark[1]) / (now - rate_mark[0])
                    rate_mark = (now, ok)
                ver = history.latest
                print(f"\r[{now - started:6.1f}s] {req:>9,} requests {ok:>9,} plans {rate:>8,.0f}/s "
                      f"errors {errs:<6,} invalid {inval:<4} v{ver}   ", end="", file=sys.stderr, flush=True)
                last_line = now
        elapsed = time.monotonic() - started
        status1 = map_status(client, args.map)
        if not args.quiet:
            print(file=sys.stderr)
        if updater is not None:
            updater.stop()
        for box in inboxes:
            box.put(("end", history.latest))
        end_deadline = time.monotonic() + 60.0
        while len(results) < nproc and time.monotonic() < end_deadline:
            try:
                msg = outbox.get(timeout=1.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    break
                continue
            if msg[0] == "result":
                results[msg[1].wid] = msg[1]
        for pr in procs:
            pr.join(timeout=10)
            if pr.is_alive():
                pr.terminate()
        if updater is not None:
            updater.cleanup()
        final_info = client.map_info(args.map)

    # ------------------------------------------------------------ report
    lat = np.concatenate([np.frombuffer(r.latency_ms, dtype=np.float32) for r in results.values()] or
                         [np.zeros(0, np.float32)])
    svc = np.concatenate([np.frombuffer(r.service_ms, dtype=np.float32) for r in results.values()] or
                         [np.zeros(0, np.float32)])
    wire = np.concatenate([np.frombuffer(r.wire_ms, dtype=np.float32) for r in results.values()] or
                          [np.zeros(0, np.float32)])
    errors: dict[str, int] = {}
    for r in results.values():
        for name, n in r.errors.items():
            errors[name] = errors.get(name, 0) + n
    requests = sum(r.requests for r in results.values())
    plans = sum(r.plans for r in results.values())
    invalid = sum(r.invalid for r in results.values())
    unverified = sum(r.unverified for r in results.values())
    behind = np.concatenate([np.frombuffer(r.behind, dtype=np.uint16) for r in results.values()] or
                            [np.zeros(0, np.uint16)]).astype(np.float64)
    offered = args.robots * args.rate * elapsed if args.rate > 0 else None
    unexpected = sum(n for name, n in errors.items() if name not in allowed)
    fatal = [f"worker {r.wid}: {r.fatal}" for r in results.values() if r.fatal]
    missing = nproc - len(results)
    report: dict[str, Any] = {
        "map": args.map, "map_shape": list(grid.shape), "corners": corners, "robots": args.robots, "processes": nproc,
        "switch_interval_ms": sorted({r.switch_interval_ms for r in results.values()}),
        "duration_s": elapsed, "rate_hz": args.rate or None, "goals": len(stations),
        "update_rate_hz": args.update_rate,
        "requests": requests, "plans": plans,
        "throughput": plans / elapsed if elapsed > 0 else 0.0,
        "offered_per_s": None if offered is None else args.robots * args.rate,
        "served_fraction": None if not offered else plans / offered,
        "latency_ms": percentiles(lat), "service_latency_ms": percentiles(svc),
        "wire_latency_ms": percentiles(wire),
        "cache_hit_rate": (sum(r.cache_hits for r in results.values()) / plans) if plans else 0.0,
        "errors": dict(sorted(errors.items())), "unexpected_errors": unexpected,
        "invalid_plans": invalid, "unverified_plans": unverified,
        "older_than_acknowledged": sum(r.older_than_acked for r in results.values()),
        # versions between each plan's field and the version it is valid in (None: the
        # service does not report field versions)
        "field_versions_behind": None if behind.size == 0 else {
            "p50": float(np.percentile(behind, 50)), "p99": float(np.percentile(behind, 99)),
            "max": float(behind.max()), "mean": float(behind.mean()),
            "stale_share": float(np.count_nonzero(behind) / behind.size)},
        "service": service_report(status0, status1, elapsed),
        "invalid_examples": [e for r in results.values() for e in r.invalid_examples][:5],
        "versions": {"first": v0, "last_checked": history.latest, "final": final_info.version},
        "updates": None if updater is None else {
            "applied": updater.applied, "failed": updater.failed, "hash_mismatches": updater.hash_mismatches,
            "tracking_lost": updater.lost, "placed": dict(updater.placed), "pipeline": updater.pipeline,
            "obstacles": "sensed" if updater.routes is None else "routes",
            "first_placed": [[list(rc) for rc in cells] for cells in updater.first_placed]},
        "worker_failures": fatal + ([f"{missing} worker(s) sent no result"] if missing else []),
    }
    failed = (invalid > 0 or unexpected > 0 or unverified > 0 or bool(report["worker_failures"])
              or (updater is not None and (updater.lost is not None or updater.hash_mismatches > 0)))
    report["ok"] = not failed
    return report, (1 if failed else 0)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        report, status = run(args)
    except MuError as exc:
        print(f"mu-loadtest: {error_name(exc)}: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            return 2
        raise
    print(format_table(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
