"""Soak test: many robots planning for minutes while the map keeps changing.

    python bench/soak.py [--seconds 600] [--robots 200] [--procs 2] [--update-hz 2]
                         [--think-ms 100] [--out bench/results/soak.md] [--json FILE]

Starts ``mu-service --map maps/cave.png --state-dir TMP`` on a free loopback port, then

* ``--robots`` simulated robots split over ``--procs`` processes (one Zenoh client
  session each, one thread per robot).  A robot plans from where it stands to a random
  free cell, "drives" there (its next start is the goal it reached), waits
  ``--think-ms``, and repeats; when its start becomes occupied it is put down on a
  random free cell again.
* a mapper in this process that, ``--update-hz`` times a second, opens or closes one
  of a few doors (3x3 blocks) with an acknowledged update query (every fifth update is
  a fire-and-forget publication instead).
* every robot process subscribes to the map's events and rebuilds the grid of every
  version from them; each plan reply is checked against the grid of the version it
  names: it starts at the start, ends at the goal, moves between 8-neighbours only and
  crosses no occupied cell.  A plan failing any of these is an *invalid plan*.
* the RSS of the service process (``VmRSS`` of ``/proc/<pid>/status``) is sampled
  every 2 s.

It reports the requests served, the errors by code, the invalid plans, the updates
acknowledged, and the RSS at start (service ready), once warm, at the end, and its
maximum, as JSON (``--json``) and as a markdown table (``--out``).  The exit status is
1 if any plan was invalid or any query went unanswered.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MAP_NAME = "cave"
MAP_IMAGE = ROOT / "maps" / "cave.png"
MAP_META = ROOT / "maps" / "cave.yaml"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def client_session(endpoint: str) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


def rss_kib(pid: int) -> int | None:
    """VmRSS of a process in KiB (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def wait_ready(endpoint: str, proc: subprocess.Popen[bytes], timeout: float = 120.0) -> None:
    from mu_schemas import SERVICE_LIVELINESS_GLOB

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"mu-service exited with {proc.returncode}")
        try:
            with client_session(endpoint) as s:
                if list(s.liveliness().get(SERVICE_LIVELINESS_GLOB, timeout=1.0)):
                    return
        except Exception:
            time.sleep(0.1)  # not listening yet
    raise TimeoutError(f"mu-service not ready at {endpoint}")


# ----------------------------------------------------------------- robots
class History:
    """Occupancy of every version of the map, rebuilt from its events."""

    def __init__(self, occupied: np.ndarray, version: int) -> None:
        self.lock = threading.Condition()
        self.grids: dict[int, np.ndarray] = {version: occupied.copy()}
        self.latest = version
        self.early: dict[int, dict[str, Any]] = {}
        self.gaps = 0

    def on_event(self, ev: dict[str, Any]) -> None:
        with self.lock:
            v = int(ev["version"])
            if v <= self.latest:
                return
            self.early[v] = ev
            while self.latest + 1 in self.early:
                e = self.early.pop(self.latest + 1)
                g = self.grids[self.latest].copy()
                if e["truncated"]:  # not produced by this soak's small updates
                    self.gaps += 1
                for r, c in e["occupied"]:
                    g[r, c] = True
                for r, c in e["freed"]:
                    g[r, c] = False
                self.latest += 1
                self.grids[self.latest] = g
            self.lock.notify_all()

    def grid(self, version: int, timeout: float) -> np.ndarray | None:
        with self.lock:
            self.lock.wait_for(lambda: version <= self.latest, timeout)
            return self.grids.get(version)

    def current(self) -> np.ndarray:
        with self.lock:
            return self.grids[self.latest]


def check_plan(grid: np.ndarray, start: tuple[int, int], goal: tuple[int, int], cells: list[list[int]]) -> str | None:
    """Why a plan is invalid in ``grid``, or None when it is valid."""
    if not cells:
        return "empty path"
    arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    if tuple(arr[0]) != start:
        return f"starts at {tuple(arr[0])}, not {start}"
    if tuple(arr[-1]) != goal:
        return f"ends at {tuple(arr[-1])}, not {goal}"
    h, w = grid.shape
    if (arr[:, 0] < 0).any() or (arr[:, 0] >= h).any() or (arr[:, 1] < 0).any() or (arr[:, 1] >= w).any():
        return "leaves the map"
    if len(arr) > 1:
        step = np.abs(np.diff(arr, axis=0)).max(axis=1)
        if (step != 1).any():
            return "jumps between non-neighbour cells"
    if grid[arr[:, 0], arr[:, 1]].any():
        return "crosses an occupied cell"
    return None


def robot_process(endpoint: str, n_robots: int, seed: int, start_at: float, seconds: float, think_ms: float,
                  ready: Any, out: Any) -> None:
    import msgpack
    import zenoh

    from mu_schemas import MSGPACK_ENCODING, events_key, info_key, plan_key
    from mu_service.planner import GridMap

    enc = zenoh.Encoding(MSGPACK_ENCODING)
    base = GridMap.load(MAP_META)
    session = client_session(endpoint)
    (info_reply,) = list(session.get(info_key(MAP_NAME), timeout=10.0))
    info = msgpack.unpackb(info_reply.ok.payload.to_bytes())
    if info["free_space_hash"] != base.free_space_hash():
        raise RuntimeError("the service's map is not the map file's (a stale --state-dir?)")
    history = History(np.asarray(base.occupied, dtype=bool), int(info["version"]))
    sub = session.declare_subscriber(events_key(MAP_NAME),
                                     lambda s: history.on_event(msgpack.unpackb(s.payload.to_bytes())))
    querier = session.declare_querier(plan_key(MAP_NAME), timeout=10.0)
    lock = threading.Lock()
    codes: Counter[str] = Counter()
    invalid: list[str] = []
    stats = {"ok": 0, "unanswered": 0, "unverified": 0}
    lat: list[float] = []
    ready.put(os.getpid())

    def random_free(rng: random.Random) -> tuple[int, int]:
        cells = np.argwhere(~history.current())
        r, c = cells[rng.randrange(len(cells))]
        return int(r), int(c)

    def robot(i: int) -> None:
        rng = random.Random(seed * 100_003 + i)
        my_lat: list[float] = []
        start = random_free(rng)
        while time.time() < start_at:
            time.sleep(0.005)
        end = start_at + seconds
        n = 0
        while time.time() < end:
            goal = random_free(rng)
            if goal == start:
                continue
            payload = msgpack.packb({"start": list(start), "goal": list(goal), "id": f"{seed}-{i}-{n}"})
            n += 1
            t0 = time.perf_counter()
            replies = list(querier.get(payload=payload, encoding=enc))
            my_lat.append(time.perf_counter() - t0)
            if len(replies) != 1:
                with lock:
                    stats["unanswered"] += 1
                continue
            rep = replies[0]
            if rep.ok is not None:
                body = msgpack.unpackb(rep.ok.payload.to_bytes())
                grid = history.grid(int(body["version"]), timeout=5.0)
                why = "no grid for its version" if grid is None else check_plan(grid, start, goal, body["cells"])
                with lock:
                    codes["OK"] += 1
                    if grid is None:
                        stats["unverified"] += 1
                    elif why is not None:
                        invalid.append(f"{start}->{goal} v{body['version']}: {why}")
                start = goal
            else:
                body = msgpack.unpackb(rep.err.payload.to_bytes())
                with lock:
                    codes[str(body.get("name"))] += 1
                if body.get("name") == "START_OCCUPIED":
                    start = random_free(rng)
            if think_ms > 0:
                time.sleep(rng.uniform(0.5, 1.5) * think_ms / 1e3)
        with lock:
            lat.extend(my_lat)

    threads = [threading.Thread(target=robot, args=(i,), daemon=True) for i in range(n_robots)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    querier.undeclare()
    sub.undeclare()
    session.close()
    arr = np.asarray(lat) * 1e3 if lat else np.zeros(1)
    out.put({"codes": dict(codes), "invalid": invalid, "unanswered": stats["unanswered"],
             "unverified": stats["unverified"], "gaps": history.gaps, "latency_ms": sorted(arr.tolist()),
             "versions_seen": history.latest})


# ----------------------------------------------------------------- mapper
def mapper(endpoint: str, stop: threading.Event, hz: float, seed: int, out: dict[str, Any]) -> None:
    import msgpack
    import zenoh

    from mu_schemas import MSGPACK_ENCODING, update_key
    from mu_service.planner import GridMap

    enc = zenoh.Encoding(MSGPACK_ENCODING)
    occ = np.asarray(GridMap.load(MAP_META).occupied, dtype=bool)
    rng = random.Random(seed)
    h, w = occ.shape
    doors: list[tuple[int, int]] = []
    while len(doors) < 8:
        r, c = rng.randrange(1, h - 4), rng.randrange(1, w - 4)
        if not occ[r:r + 3, c:c + 3].any() and all(abs(r - a) > 3 or abs(c - b) > 3 for a, b in doors):
            doors.append((r, c))
    closed = [False] * len(doors)
    acks: list[int] = []
    errors: Counter[str] = Counter()
    published = 0
    with client_session(endpoint) as s:
        k = 0
        while not stop.wait(1.0 / hz):
            d = rng.randrange(len(doors))
            closed[d] = not closed[d]
            r, c = doors[d]
            upd = {"rects": [{"r0": r, "c0": c, "r1": r + 2, "c1": c + 2, "occupied": closed[d]}], "id": k}
            k += 1
            if k % 5 == 0:
                s.put(update_key(MAP_NAME), msgpack.packb(upd), encoding=enc)
                published += 1
                continue
            replies = list(s.get(update_key(MAP_NAME), payload=msgpack.packb(upd), encoding=enc, timeout=10.0))
            if len(replies) != 1:
                errors["UNANSWERED"] += 1
            elif replies[0].ok is not None:
                acks.append(int(msgpack.unpackb(replies[0].ok.payload.to_bytes())["version"]))
            else:
                errors[str(msgpack.unpackb(replies[0].err.payload.to_bytes()).get("name"))] += 1
    out.update({"acked": len(acks), "published": published, "last_acked_version": max(acks, default=0),
                "errors": dict(errors), "doors": doors})


# ------------------------------------------------------------------ main
def run(seconds: float, robots: int, procs: int, update_hz: float, think_ms: float, workers: int,
        cache_mb: float, seed: int = 1) -> dict[str, Any]:
    import msgpack

    from mu_schemas import STATUS_KEY

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state = tempfile.mkdtemp(prefix="mu-soak-")
    log_path = Path(state) / "service.log"
    log = open(log_path, "wb")
    svc = subprocess.Popen([sys.executable, "-m", "mu_service", "--map", str(MAP_IMAGE), "--listen", endpoint,
                            "--state-dir", state, "--workers", str(workers), "--cache-mb", str(cache_mb),
                            "--log-level", "WARNING"], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    rss: list[tuple[float, int]] = []
    result: dict[str, Any] = {}
    try:
        wait_ready(endpoint, svc)
        t_ready = time.monotonic()
        rss.append((0.0, rss_kib(svc.pid) or 0))
        ctx = mp.get_context("spawn")
        ready, out = ctx.Queue(), ctx.Queue()
        start_at = time.time() + 5.0 + 0.5 * procs
        per = [robots // procs + (1 if i < robots % procs else 0) for i in range(procs)]
        ps = [ctx.Process(target=robot_process, args=(endpoint, n, seed + i, start_at, seconds, think_ms,
                                                      ready, out), daemon=True)
              for i, n in enumerate(per)]
        for p in ps:
            p.start()
        for _ in ps:
            ready.get(timeout=60)
        while time.time() < start_at:
            time.sleep(0.01)
        t0 = time.monotonic()
        stop = threading.Event()
        mapper_out: dict[str, Any] = {}
        mt = threading.Thread(target=mapper, args=(endpoint, stop, update_hz, seed, mapper_out), daemon=True)
        mt.start()
        while time.monotonic() - t0 < seconds:
            time.sleep(2.0)
            v = rss_kib(svc.pid)
            if v is not None:
                rss.append((time.monotonic() - t_ready, v))
        stop.set()
        mt.join(timeout=30)
        parts = [out.get(timeout=120) for _ in ps]
        for p in ps:
            p.join(timeout=30)
        elapsed = time.monotonic() - t0
        with client_session(endpoint) as s:
            (r,) = list(s.get(STATUS_KEY, timeout=10.0))
            status = msgpack.unpackb(r.ok.payload.to_bytes())
        rss.append((time.monotonic() - t_ready, rss_kib(svc.pid) or 0))
        codes: Counter[str] = Counter()
        for part in parts:
            codes.update(part["codes"])
        lat = np.asarray(sorted(x for part in parts for x in part["latency_ms"])) if parts else np.zeros(1)
        warm_t = (t0 - t_ready) + max(10.0, 0.2 * seconds)
        warm = next((v for t, v in rss if t >= warm_t), rss[-1][1])
        result = {
            "seconds": seconds, "elapsed_s": elapsed, "robots": robots, "procs": procs, "update_hz": update_hz,
            "think_ms": think_ms, "workers": workers, "cache_mb": cache_mb,
            "requests": int(sum(codes.values())), "served_ok": int(codes.get("OK", 0)),
            "errors_by_code": {k: v for k, v in sorted(codes.items()) if k != "OK"},
            "invalid_plans": sum(len(p["invalid"]) for p in parts),
            "invalid_examples": [x for p in parts for x in p["invalid"]][:10],
            "unanswered": sum(p["unanswered"] for p in parts),
            "unverified": sum(p["unverified"] for p in parts),
            "event_gaps": sum(p["gaps"] for p in parts),
            "latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                           "max": float(lat.max())},
            "mapper": mapper_out, "final_version": status["maps"][0]["version"],
            "rss_kib": {"start": rss[0][1], "warm": warm, "warm_at_s": warm_t, "end": rss[-1][1],
                        "max": max(v for _, v in rss), "samples": rss},
            "service_status": {"requests": status["requests"], "cache": status["cache"],
                               "latency_ms": status["latency_ms"]},
        }
    finally:
        if svc.poll() is None:
            svc.send_signal(signal.SIGTERM)
        try:
            result["service_exit"] = svc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            svc.kill()
            result["service_exit"] = svc.wait()
        log.close()
        result["service_log_tail"] = log_path.read_text(errors="replace")[-2000:]
    return result


def markdown(res: dict[str, Any], cmd: str) -> str:
    rss = res["rss_kib"]
    mib = lambda k: f"{k / 1024:.1f}"  # noqa: E731
    lines = [
        f"# Soak: {res['robots']} robots and concurrent map updates",
        "",
        f"`{cmd}` on {platform.machine()} / {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"map `maps/cave.png` (56x64, 1206 free cells), `mu-service --workers {res['workers']} "
        f"--cache-mb {res['cache_mb']:g} --state-dir TMP`.",
        "",
        f"{res['robots']} robots in {res['procs']} client processes, think time {res['think_ms']:g} ms "
        f"(x0.5..1.5); a mapper toggling 3x3 doors at {res['update_hz']:g} Hz (4 of 5 acknowledged, "
        f"1 of 5 published).  Every plan reply is checked against the grid of its version, rebuilt "
        f"from the map events.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| duration | {res['elapsed_s']:.0f} s |",
        f"| plan requests | {res['requests']} ({res['requests'] / res['elapsed_s']:.0f}/s) |",
        f"| plans served (OK) | {res['served_ok']} |",
        f"| errors by code | {', '.join(f'{k}: {v}' for k, v in res['errors_by_code'].items()) or 'none'} |",
        f"| **invalid plans** | **{res['invalid_plans']}** |",
        f"| unanswered queries | {res['unanswered']} |",
        f"| plans not verifiable (no event for their version) | {res['unverified']} |",
        f"| updates acknowledged / published | {res['mapper'].get('acked')} / {res['mapper'].get('published')} "
        f"(update errors: {res['mapper'].get('errors') or 'none'}) |",
        f"| final map version | {res['final_version']} |",
        f"| client latency p50 / p99 / max | {res['latency_ms']['p50']:.1f} / {res['latency_ms']['p99']:.1f} / "
        f"{res['latency_ms']['max']:.0f} ms |",
        f"| service RSS: start / warm ({rss['warm_at_s']:.0f} s) / end / max | {mib(rss['start'])} / "
        f"{mib(rss['warm'])} / {mib(rss['end'])} / {mib(rss['max'])} MiB |",
        f"| RSS growth warm -> end | {(rss['end'] - rss['warm']) / 1024:+.1f} MiB |",
        f"| service cache | hit rate {res['service_status']['cache']['hit_rate']:.3f}, "
        f"{res['service_status']['cache']['computed']} fields computed, "
        f"{res['service_status']['cache']['evictions']} evictions |",
        f"| service exit status (SIGTERM) | {res['service_exit']} |",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--robots", type=int, default=200)
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--update-hz", type=float, default=2.0)
    ap.add_argument("--think-ms", type=float, default=100.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache-mb", type=float, default=64.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", help="write the markdown report here")
    ap.add_argument("--json", help="write the JSON result here")
    args = ap.parse_args(argv)
    res = run(args.seconds, args.robots, args.procs, args.update_hz, args.think_ms, args.workers, args.cache_mb,
              args.seed)
    cmd = "python bench/soak.py " + " ".join(sys.argv[1:] if argv is None else argv)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    if "rss_kib" in res:
        text = markdown(res, cmd.strip())
        print(text)
        if args.out:
            Path(args.out).write_text(text)
    else:
        print(json.dumps(res, indent=1))
    ok = res.get("invalid_plans", 1) == 0 and res.get("unanswered", 1) == 0
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
