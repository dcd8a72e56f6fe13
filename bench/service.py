"""Service benchmark: cached-goal plan latency and throughput over Zenoh loopback.

    python bench/service.py [--seconds 5] [--procs 2] [--threads 8] [--out bench/results/service.md]

Starts ``mu-service --map maps/cave.png`` and, as the floor, a raw Zenoh echo queryable
(a separate Python process replying with the query payload from its callback), both
on free loopback ports.  For each it measures:

* latency: sequential queries from one requester (p50, p99 over ``--n`` queries);
* throughput: ``--procs`` requester processes x ``--threads`` threads, each looping
  query -> reply for ``--seconds`` seconds.

The plan query always uses the same goal (cached after the first query) and cycles
over several starts.

Each is measured twice: as the issue specifies it (the echo returns the request's own
small payload; requesters only count replies), and plan-sized and decoded (the echo
returns a recorded plan reply of the service, and requesters of both targets
msgpack-decode every reply).  The second comparison gives both sides the reply size
and the decode work a real client has; the results file reports both ratios.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

ECHO = r"""
import json, sys, threading, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
s = zenoh.open(conf)
def on_query(q):
    with q:
        q.reply(q.key_expr, q.payload.to_bytes() if q.payload is not None else b"")
qq = s.declare_queryable("bench/echo", on_query)
# the plan-sized floor: answers every query with one recorded plan reply (stdin's first line, hex)
reply = bytes.fromhex(sys.stdin.readline().strip())
def on_query_plan(q):
    with q:
        q.reply(q.key_expr, reply)
qp = s.declare_queryable("bench/echo-plan", on_query_plan)
tok = s.liveliness().declare_token("bench/echo/alive")
print("ready", flush=True)
sys.stdin.read()
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def client_session(endpoint: str):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


def wait_token(endpoint: str, glob: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with client_session(endpoint) as s:
                if list(s.liveliness().get(glob, timeout=1.0)):
                    return
        except Exception:
            time.sleep(0.05)  # not listening yet: the open failed
    raise TimeoutError(f"no {glob} token at {endpoint}")


def _requester(endpoint: str, key: str, payloads: list[bytes], seconds: float, threads: int,
               start_at: float, out: "mp.Queue[int]", decode: bool = False) -> None:
    import msgpack
    import zenoh

    enc = zenoh.Encoding("application/msgpack")
    with client_session(endpoint) as s:
        querier = s.declare_querier(key, timeout=10.0)
        counts = [0] * threads
        errors = [0] * threads

        def loop(i: int) -> None:
            while time.time() < start_at:
                time.sleep(0.001)
            end = start_at + seconds
            k = i
            while time.time() < end:
                for r in querier.get(payload=payloads[k % len(payloads)], encoding=enc):
                    if r.ok is not None:
                        if decode:  # what any client must do to use a reply
                            msgpack.unpackb(r.ok.payload.to_bytes())
                        counts[i] += 1
                    else:
                        errors[i] += 1
                k += 1

        ts = [threading.Thread(target=loop, args=(i,)) for i in range(threads)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        querier.undeclare()
    out.put(sum(counts) * 1_000_000 + sum(errors))


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(endpoint: str, key: str, payloads: list[bytes], n: int, seconds: float, procs: int,
            threads: int, decode: bool = False, server_pid: int | None = None) -> dict[str, float]:
    import msgpack
    import zenoh

    enc = zenoh.Encoding("application/msgpack")
    with client_session(endpoint) as s:
        querier = s.declare_querier(key, timeout=10.0)
        for p in payloads * 20:  # warm up (fills the cache, JITs, connections)
            list(querier.get(payload=p, encoding=enc))
        lat = np.empty(n)
        for i in range(n):
            t0 = time.perf_counter()
            (r,) = list(querier.get(payload=payloads[i % len(payloads)], encoding=enc))
            if decode and r.ok is not None:
                msgpack.unpackb(r.ok.payload.to_bytes())
            lat[i] = time.perf_counter() - t0
            assert r.ok is not None, r.err.payload.to_bytes()[:200]
        querier.undeclare()
    ctx = mp.get_context("spawn")
    q: "mp.Queue[int]" = ctx.Queue()
    start_at = time.time() + 3.0
    ps = [ctx.Process(target=_requester, args=(endpoint, key, payloads, seconds, threads, start_at, q, decode))
          for _ in range(procs)]
    for p in ps:
        p.start()
    while time.time() < start_at:
        time.sleep(0.005)
    cpu0 = cpu_seconds(server_pid) if server_pid else 0.0
    total = errors = 0
    for _ in ps:
        v = q.get()
        total += v // 1_000_000
        errors += v % 1_000_000
    cpu1 = cpu_seconds(server_pid) if server_pid else 0.0
    for p in ps:
        p.join()
    return {"p50_ms": float(np.percentile(lat, 50) * 1e3), "p99_ms": float(np.percentile(lat, 99) * 1e3),
            "mean_ms": float(lat.mean() * 1e3), "throughput": total / seconds, "errors": errors,
            "cpu_us": 1e6 * (cpu1 - cpu0) / max(total, 1)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "service.md"))
    ap.add_argument("--zenoh-threads", type=int, default=1,
                    help="Zenoh runtime of every process of the run (service, echo, requesters): one "
                         "runtime of N threads, the service's default (0: Zenoh's default pools)")
    args = ap.parse_args()

    sys.path.insert(0, str(ROOT / "schemas"))
    import mu_schemas as s
    from mu_schemas.runtime import apply_runtime

    # the same Zenoh runtime for every process of the run, set before any session
    # opens; the children (service, echo, requesters) inherit it
    runtime = apply_runtime(args.zenoh_threads)
    from mu_service.planner import GridMap, Planner

    grid = GridMap.load(ROOT / "maps" / "cave.yaml")
    planner = Planner(grid)
    free = [tuple(int(v) for v in c) for c in np.argwhere(~grid.occupied)]
    goal = free[len(free) // 2]
    f = planner.field(goal)
    starts = [c for c in free[:: max(1, len(free) // 64)] if np.isfinite(f.log_mu[c]) and c != goal][:16]
    plan_payloads = [s.packb({"start": list(st), "goal": list(goal)}) for st in starts]
    echo_payloads = plan_payloads

    svc_ep = f"tcp/127.0.0.1:{free_port()}"
    echo_ep = f"tcp/127.0.0.1:{free_port()}"
    svc = subprocess.Popen([sys.executable, "-m", "mu_service", "--map", str(ROOT / "maps" / "cave.png"),
                            "--listen", svc_ep, "--workers", str(args.workers), "--log-level", "WARNING",
                            "--zenoh-threads", str(args.zenoh_threads)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    echo = subprocess.Popen([sys.executable, "-c", ECHO, echo_ep], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL)
    try:
        wait_token(svc_ep, s.SERVICE_LIVELINESS_GLOB)
        # a real reply of median size, for the plan-sized echo floor
        with client_session(svc_ep) as sess:
            replies = []
            for p in plan_payloads:
                (r,) = list(sess.get(s.plan_key("cave"), payload=p, timeout=10.0))
                replies.append(r.ok.payload.to_bytes())
        replies.sort(key=len)
        recorded = replies[len(replies) // 2]
        assert echo.stdin is not None
        echo.stdin.write(recorded.hex().encode() + b"\n")
        echo.stdin.flush()
        wait_token(echo_ep, "bench/echo/alive")
        res_echo = measure(echo_ep, "bench/echo", echo_payloads, args.n, args.seconds, args.procs, args.threads,
                           server_pid=echo.pid)
        res_svc = measure(svc_ep, s.plan_key("cave"), plan_payloads, args.n, args.seconds, args.procs, args.threads,
                          server_pid=svc.pid)
        res_echo_d = measure(echo_ep, "bench/echo-plan", echo_payloads, args.n, args.seconds, args.procs,
                             args.threads, decode=True, server_pid=echo.pid)
        res_svc_d = measure(svc_ep, s.plan_key("cave"), plan_payloads, args.n, args.seconds, args.procs,
                            args.threads, decode=True, server_pid=svc.pid)
        with client_session(svc_ep) as sess:
            (r,) = list(sess.get(s.STATUS_KEY, timeout=5))
            status = s.decode(s.Status, r.ok.payload.to_bytes())
    finally:
        svc.terminate()
        echo.terminate()
        svc.wait(10)
        echo.wait(10)

    ratio = res_svc["throughput"] / res_echo["throughput"] if res_echo["throughput"] else 0.0
    ratio_d = res_svc_d["throughput"] / res_echo_d["throughput"] if res_echo_d["throughput"] else 0.0
    ok_thr_d = ratio_d >= 0.5
    ok_p50 = res_svc["p50_ms"] <= 1.0
    ok_p99 = res_svc["p99_ms"] <= 5.0
    ok_thr = ratio >= 0.5
    lines = [
        "# Service benchmark: cached-goal plans over Zenoh loopback",
        "",
        f"`python bench/service.py --seconds {args.seconds:g} --procs {args.procs} --threads {args.threads} "
        f"--workers {args.workers} --zenoh-threads {args.zenoh_threads}` on {platform.machine()} / "
        f"{os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, map `maps/cave.png` ({grid.height}x{grid.width}), "
        f"one cached goal, {len(starts)} starts (paths of "
        f"{min(len(planner.plan(st, goal, field=f).cells) for st in starts)}-"
        f"{max(len(planner.plan(st, goal, field=f).cells) for st in starts)} cells).",
        "",
        "Latency: one requester, sequential queries; throughput: "
        f"{args.procs} processes x {args.threads} threads, closed loop, {args.seconds:g} s; *server CPU*: the "
        "answering process's CPU time over the throughput phase per reply. "
        "The echo floor is a Python Zenoh queryable answering from its callback with the query's payload, "
        "measured in the same run with the same payloads.  Every process of the run (service, echo, "
        "requesters) uses the same Zenoh runtime: "
        + (f"`ZENOH_RUNTIME={runtime}`" if runtime else "Zenoh's default thread pools") + ".",
        "",
        "Two comparisons, both in this run.  *As specified*: the echo answers with the request's own "
        f"payload ({min(map(len, plan_payloads))}-{max(map(len, plan_payloads))} bytes) and the requesters "
        "only count replies.  *Plan-sized, decoded*: the echo answers every query with one recorded plan "
        f"reply of the service ({len(recorded)} bytes, the median of the starts) and the requesters of both "
        "targets msgpack-decode every reply, the least any client must do with an answer.",
        "",
        "| target | p50 (ms) | p99 (ms) | mean (ms) | throughput (replies/s) | server CPU (us/reply) | errors |",
        "|---|---|---|---|---|---|---|",
        f"| raw zenoh echo (floor) | {res_echo['p50_ms']:.3f} | {res_echo['p99_ms']:.3f} | {res_echo['mean_ms']:.3f} "
        f"| {res_echo['throughput']:.0f} | {res_echo['cpu_us']:.0f} | {res_echo['errors']} |",
        f"| mu-service plan, cached goal | {res_svc['p50_ms']:.3f} | {res_svc['p99_ms']:.3f} | "
        f"{res_svc['mean_ms']:.3f} | {res_svc['throughput']:.0f} | {res_svc['cpu_us']:.0f} | {res_svc['errors']} |",
        f"| plan-sized echo, replies decoded | {res_echo_d['p50_ms']:.3f} | {res_echo_d['p99_ms']:.3f} | "
        f"{res_echo_d['mean_ms']:.3f} | {res_echo_d['throughput']:.0f} | {res_echo_d['cpu_us']:.0f} | "
        f"{res_echo_d['errors']} |",
        f"| mu-service plan, replies decoded | {res_svc_d['p50_ms']:.3f} | {res_svc_d['p99_ms']:.3f} | "
        f"{res_svc_d['mean_ms']:.3f} | {res_svc_d['throughput']:.0f} | {res_svc_d['cpu_us']:.0f} | "
        f"{res_svc_d['errors']} |",
        "",
        f"Throughput ratio service/echo: **{ratio:.2f}** as specified; **{ratio_d:.2f}** plan-sized and decoded.",
        "",
        "| target | goal | result |",
        "|---|---|---|",
        f"| cached plan p50 | <= 1 ms | {res_svc['p50_ms']:.3f} ms {'PASS' if ok_p50 else 'FAIL'} |",
        f"| cached plan p99 | <= 5 ms | {res_svc['p99_ms']:.3f} ms {'PASS' if ok_p99 else 'FAIL'} |",
        f"| throughput (as specified) | >= 0.5 x echo | {ratio:.2f} x {'PASS' if ok_thr else 'FAIL'} |",
        f"| throughput (plan-sized echo, decoded) | >= 0.5 x echo | {ratio_d:.2f} x "
        f"{'PASS' if ok_thr_d else 'FAIL'} |",
        "",
        f"Service-side latency (arrival to reply, from `mu/status`): p50 {status.latency_ms.p50:.3f} ms, "
        f"p99 {status.latency_ms.p99:.3f} ms over the last {status.latency_ms.count} plans; "
        f"cache hit rate {status.cache.hit_rate:.4f}, fields computed {status.cache.computed}.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
