"""Faults: kill -9 under load and restart, floods beyond capacity, a crash between
writing and renaming the state file.

The service runs as a subprocess listening on a fixed free port (so that a restarted
instance is reachable at the same endpoint) and connected to the test's own peer
session, which watches its liveliness token.  Robots are ``mu_client.PlannerClient``
s connected to the service's endpoint; they are never re-created.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from mu_client import MuError, PlannerClient
from mu_service.planner import GridMap

from ops_helpers import ENC, ROOT, Service, Tokens, free_port, rss_kib

CAVE_PNG = ROOT / "maps" / "cave.png"
CAVE = GridMap.load(ROOT / "maps" / "cave.yaml")


class Bench:
    """The test's peer session (listening), and services wired to it."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        self.session = zenoh.open(conf)
        self.tokens = Tokens(self.session)
        self.n = 0

    def service(self, port: int, *extra: str, env: dict[str, str] | None = None, wait: bool = True) -> Service:
        known = len(self.tokens.seen)
        self.n += 1
        svc = Service(["--map", str(CAVE_PNG), "--listen", f"tcp/127.0.0.1:{port}", "--connect", self.endpoint,
                       "--log-level", "WARNING", *extra], self.tmp / f"service-{self.n}.log", env=env)
        if wait:
            svc.wait_ready(self.tokens, known)
        return svc

    def close(self) -> None:
        self.tokens.close()
        self.session.close()


@pytest.fixture
def bench(tmp_path):
    b = Bench(tmp_path)
    yield b
    b.close()


def free_cells() -> list[tuple[int, int]]:
    return [(int(r), int(c)) for r, c in np.argwhere(~CAVE.occupied)]


# ------------------------------------------------------------ kill -9 / restart
def test_kill_9_under_load_keeps_every_acknowledged_update(bench, tmp_path):
    from mu_client import TransportError

    state = tmp_path / "state"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    svc = bench.service(port, "--state-dir", str(state), "--workers", "2")
    cells = free_cells()
    rng = np.random.default_rng(7)
    # the mapper toggles cells outside the robots' start/goal pool
    toggles = [cells[i] for i in rng.choice(len(cells), 40, replace=False)]
    pool = [c for c in cells if c not in toggles]
    robots = [PlannerClient(endpoint, timeout=3.0) for _ in range(4)]
    mapper = PlannerClient(endpoint, timeout=3.0)
    stop = threading.Event()
    restarted = threading.Event()
    lock = threading.Lock()
    ok_after_restart: Counter[int] = Counter()
    errors: Counter[str] = Counter()
    # every update attempt, in order: (cell, occupied, outcome, ack or None);
    # outcome "acked", "not-sent" (never reached the service) or "unknown"
    attempts: list[tuple[tuple[int, int], bool, str, object]] = []

    def robot(i: int) -> None:
        r = np.random.default_rng(i)
        while not stop.is_set():
            a, b = (pool[j] for j in r.choice(len(pool), 2, replace=False))
            try:
                plan = robots[i].plan("cave", a, b)
                if plan.cells[0] != a or plan.cells[-1] != b:
                    with lock:
                        errors["bad plan"] += 1
                elif restarted.is_set():
                    with lock:
                        ok_after_restart[i] += 1
            except MuError as exc:
                with lock:
                    errors[type(exc).__name__] += 1

    def updater() -> None:
        k = 0
        while not stop.is_set():
            cell = toggles[k % len(toggles)]
            occupied = (k // len(toggles)) % 2 == 0
            k += 1
            try:
                ack = mapper.update_map("cave", id=k, **({"set_occupied": [cell]} if occupied
                                                          else {"set_free": [cell]}))
                outcome = "acked"
            except TransportError as exc:
                ack, outcome = None, ("unknown" if exc.sent else "not-sent")
            except MuError as exc:
                ack, outcome = None, "error:" + type(exc).__name__
            with lock:
                attempts.append((cell, occupied, outcome, ack))
            time.sleep(0.005)

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(len(robots))]
    threads.append(threading.Thread(target=updater))
    for t in threads:
        t.start()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with lock:
                if sum(1 for a in attempts if a[2] == "acked") >= 15:
                    break
            time.sleep(0.01)
        assert svc.stop(signal.SIGKILL) == -signal.SIGKILL  # in the middle of the load
        with lock:
            n_before = len(attempts)
        svc = bench.service(port, "--state-dir", str(state), "--workers", "2")
        restarted.set()
        # the same robot and mapper clients recover on their own
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with lock:
                if (len(ok_after_restart) == len(robots) and min(ok_after_restart.values()) >= 3
                        and sum(1 for a in attempts[n_before:] if a[2] == "acked") >= 3):
                    break
            time.sleep(0.05)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
    try:
        assert len(ok_after_restart) == len(robots) and min(ok_after_restart.values()) >= 3, (
            ok_after_restart, errors)
        assert errors["bad plan"] == 0
        assert all(a[2] in ("acked", "not-sent", "unknown") for a in attempts), attempts
        # Replay the attempts: an acknowledged update's previous_version says how many
        # versions were applied before it (a no-op update makes none), which settles the (at most one) update whose
        # outcome was unknown at the kill.  Every acknowledged version must survive with
        # exactly its grid, and versions continue across the restart.
        grid = np.array(CAVE.occupied)
        applied = 0
        pending: list[tuple[tuple[int, int], bool]] = []
        acked_before_kill = [a[3] for a in attempts[:n_before] if a[2] == "acked"]
        assert len(acked_before_kill) >= 15
        for cell, occupied, outcome, ack in attempts:
            if outcome == "unknown":
                pending.append((cell, occupied))
            elif outcome == "acked":
                extra = ack.previous_version - applied  # type: ignore[attr-defined]
                assert 0 <= extra <= len(pending) <= 1, (extra, pending)
                for c, o in pending[:extra]:
                    grid[c] = o
                applied += extra
                pending = []
                if ack.version == ack.previous_version:  # type: ignore[attr-defined]
                    # a no-op (an update lost at the kill broke the alternation): the
                    # cell was already in that state, and no version was made
                    assert bool(grid[cell]) == occupied and ack.changed == 0, (cell, ack)  # type: ignore[attr-defined]
                else:
                    grid[cell] = occupied
                    applied += 1
                assert ack.version == applied  # type: ignore[attr-defined]
                assert ack.free_space_hash == CAVE.with_grid(grid).free_space_hash()  # type: ignore[attr-defined]
        last = [a[3] for a in attempts if a[2] == "acked"][-1]
        assert last.version > acked_before_kill[-1].version  # type: ignore[attr-defined]
        info = robots[0].map_info("cave")
        assert (info.version, info.free_space_hash) == (last.version, last.free_space_hash)  # type: ignore
    finally:
        for c in [*robots, mapper]:
            c.close()
        assert svc.stop() == 0, svc.output()


# --------------------------------------------------------------------- floods
def test_flood_beyond_capacity_gets_overloaded_or_timeout_and_every_query_an_answer(bench):
    port = free_port()
    svc = bench.service(port, "--workers", "1", "--queue-size", "16", "--deadline-ms", "1000",
                        "--cache-mb", "8")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    session = zenoh.open(conf)
    cells = free_cells()
    rng = np.random.default_rng(3)
    lock = threading.Condition()
    outcomes: Counter[str] = Counter()
    replies: Counter[int] = Counter()
    done: set[int] = set()
    late: list[float] = []
    rss = [rss_kib(svc.pid) or 0]
    n = 3000
    query_timeout = 30.0
    t_start = time.monotonic()

    def on_reply(i: int):
        def cb(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                name = "OK"
            else:
                try:
                    name = msgpack.unpackb(reply.err.payload.to_bytes())["name"]
                except Exception:
                    name = "zenoh:" + reply.err.payload.to_bytes()[:40].decode(errors="replace")
            with lock:
                outcomes[name] += 1
                replies[i] += 1

        def drop() -> None:
            with lock:
                done.add(i)
                if time.monotonic() - t_start > query_timeout:
                    late.append(time.monotonic() - t_start)
                lock.notify_all()
        return zenoh.handlers.Callback(cb, drop)

    try:
        for i in range(n):
            # distinct goals (field solves, cache misses); every fifth a field query
            a, b = (cells[j] for j in rng.choice(len(cells), 2, replace=False))
            kind = "plan" if i % 5 else "field"
            req = {"start": list(a), "goal": list(b)} if kind == "plan" else {"goal": list(b)}
            req.update({"id": "p" * 128 if i % 3 == 0 else i, "deadline_ms": 500})
            payload = msgpack.packb(req)
            session.get(f"mu/maps/cave/{kind}", payload=payload, encoding=ENC, timeout=query_timeout,
                        handler=on_reply(i))
            if i % 200 == 0:
                rss.append(rss_kib(svc.pid) or 0)
        with lock:
            while len(done) < n:
                if not lock.wait(timeout=query_timeout + 10):
                    break
                rss.append(rss_kib(svc.pid) or 0)
        rss.append(rss_kib(svc.pid) or 0)
        # every query got exactly one answer, before its timeout
        assert len(done) == n and not late
        assert sorted(replies.values()) == [1] * n and len(replies) == n
        assert set(outcomes) <= {"OK", "OVERLOADED", "TIMEOUT"}, outcomes
        assert outcomes["OVERLOADED"] > 0 and outcomes["OK"] > 0, outcomes
        # the service still answers afterwards, and its counters add up
        (r,) = list(session.get("mu/status", timeout=10))
        status = msgpack.unpackb(r.ok.payload.to_bytes())
        counted = Counter()
        for kind in ("plan", "field"):
            counted.update(status["requests"].get(kind, {}))
        assert dict(counted) == dict(outcomes), (status["requests"], outcomes)
        # memory stays bounded: the queue holds at most 16 small requests
        assert max(rss) - rss[0] < 150 * 1024, rss
    finally:
        session.close()
        assert svc.stop() == 0, svc.output()


def test_flood_of_updates_beyond_the_update_queue(bench):
    port = free_port()
    svc = bench.service(port, "--workers", "1")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    session = zenoh.open(conf)
    cells = free_cells()
    lock = threading.Condition()
    outcomes: Counter[str] = Counter()
    versions: list[int] = []
    done = [0]
    n = 600

    def handler():
        def cb(reply: zenoh.Reply) -> None:
            with lock:
                if reply.ok is not None:
                    outcomes["OK"] += 1
                    versions.append(msgpack.unpackb(reply.ok.payload.to_bytes())["version"])
                else:
                    outcomes[msgpack.unpackb(reply.err.payload.to_bytes())["name"]] += 1

        def drop() -> None:
            with lock:
                done[0] += 1
                lock.notify_all()
        return zenoh.handlers.Callback(cb, drop)

    try:
        assert len(cells) >= n
        for i in range(n):
            c = cells[i]  # a cell of its own: every applied update changes the map (no no-ops)
            session.get("mu/maps/cave/update", payload=msgpack.packb({"rects": [
                {"r0": c[0], "c0": c[1], "r1": c[0], "c1": c[1], "occupied": True}]}),
                encoding=ENC, timeout=60, handler=handler())
        with lock:
            assert lock.wait_for(lambda: done[0] == n, timeout=90)
        assert sum(outcomes.values()) == n and set(outcomes) <= {"OK", "OVERLOADED"}, outcomes
        # acknowledged versions are exactly 1..k, each once (ordered, none lost)
        assert sorted(versions) == list(range(1, outcomes["OK"] + 1))
        (r,) = list(session.get("mu/maps/cave/info", timeout=10))
        assert msgpack.unpackb(r.ok.payload.to_bytes())["version"] == outcomes["OK"]
    finally:
        session.close()
        assert svc.stop() == 0, svc.output()


# ------------------------------------------------------- interrupted persistence
def test_crash_between_write_and_rename_restarts_from_the_last_good_version(bench, tmp_path):
    state = tmp_path / "state"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    svc = bench.service(port, "--state-dir", str(state), env={"MU_STATE_CRASH_BEFORE_RENAME": "3"})
    a, b, c = free_cells()[100], free_cells()[200], free_cells()[300]
    grid = np.array(CAVE.occupied)
    with PlannerClient(endpoint, timeout=5.0) as client:
        assert client.update_map("cave", set_occupied=[a]).version == 1
        ack2 = client.update_map("cave", set_occupied=[b])
        assert ack2.version == 2 and ack2.persisted
        grid[a] = grid[b] = True
        assert ack2.free_space_hash == CAVE.with_grid(grid).free_space_hash()
        with pytest.raises(MuError):  # version 3: killed after writing the temporary file
            client.update_map("cave", set_occupied=[c])
        assert svc.proc.wait(timeout=30) == -signal.SIGKILL
        assert (state / "cave.state.tmp").exists() and (state / "cave.state").exists()
        svc.stop()
        svc = bench.service(port, "--state-dir", str(state))
        try:
            info = client.map_info("cave")
            assert (info.version, info.free_space_hash) == (2, ack2.free_space_hash)
            assert not (state / "cave.state.tmp").exists()
            ack3 = client.update_map("cave", set_free=[a])
            grid[a] = False
            assert (ack3.version, ack3.free_space_hash) == (3, CAVE.with_grid(grid).free_space_hash())
        finally:
            assert svc.stop() == 0, svc.output()
