"""The fleet helper, restart recovery of the clients, and the load test."""

from __future__ import annotations

import asyncio
import collections
import json
import random
import subprocess
import sys
import threading

import pytest

import mu_client as mc
from mu_client import AsyncPlannerClient, Fleet

from client_helpers import CAVE_PNG, ROOT, Presence, Service, free_cells, ready


def test_fleet_replans_only_the_robots_whose_paths_were_touched(client, cave_grid):
    cells = free_cells(cave_grid)
    rng = random.Random(5)
    calls: list[object] = []
    lock = threading.Lock()

    def on_replan(rid, plan, err):
        with lock:
            calls.append(rid)

    versions: list[mc.VersionChange] = []
    with Fleet(client, "fleet", on_replan=on_replan, on_version=versions.append) as fleet:
        n = 12
        for i in range(n):
            start, goal = rng.sample(cells, 2)
            fleet.add(i, start, goal)
        plans = {i: fleet.plan(i) for i in range(n)}
        uses = collections.Counter(c for p in plans.values() for c in p.cells)
        victim, cell = next((i, c) for i, p in plans.items() for c in p.cells[1:-1] if uses[c] == 1)
        on_paths = set(uses)
        far = next(c for c in cells if c not in on_paths)

        ack = client.update_map("fleet", set_occupied=[cell])
        assert fleet.wait_version(ack.version, 30)
        st = fleet.robots()
        assert calls == [victim]
        assert st[victim].replans == 1 and st[victim].plan is not None
        assert cell not in st[victim].plan.cell_set and st[victim].plan.version >= ack.version
        for i in range(n):
            if i != victim:
                assert st[i].replans == 0 and st[i].plan is plans[i] and st[i].valid_version == ack.version

        # the version's count of affected robots: the victim only
        ch = fleet.changes()[-1]
        assert (ch.version, ch.affected, ch.affected_ids, ch.retried, ch.robots, ch.resync) == \
            (ack.version, 1, (victim,), 0, n, False)
        assert versions == [ch] and fleet.affected(ack.version) == 1

        # a change that touches no path: nobody re-plans
        ack2 = client.update_map("fleet", set_occupied=[far])
        assert fleet.wait_version(ack2.version, 30)
        assert calls == [victim]
        assert fleet.affected(ack2.version) == 0 and versions[-1].version == ack2.version

        # occupying a robot's goal: its re-plan fails and is kept as its error ...
        other = next(i for i in range(n) if i != victim)
        goal = plans[other].goal
        ack3 = client.update_map("fleet", set_occupied=[goal])
        assert fleet.wait_version(ack3.version, 30)
        s_other = fleet.state(other)
        assert s_other.plan is None and isinstance(s_other.error, mc.GoalOccupied)
        # ... and retried after the next change, which frees it
        ack4 = client.update_map("fleet", set_free=[goal, cell, far])
        assert fleet.wait_version(ack4.version, 30)
        s_other = fleet.state(other)
        assert s_other.plan is not None and s_other.plan.goal == goal and s_other.error is None
        assert set(calls) == {victim, other} and fleet.resyncs == 0
        current = {i: st[victim].plan if i == victim else plans[i] for i in range(n)}
        assert fleet.affected(ack3.version) == sum(goal in p.cell_set for p in current.values())
        assert (fleet.affected(ack4.version), versions[-1].retried) == (0, 1)
        assert [c.version for c in fleet.changes()] == [ack.version, ack2.version, ack3.version, ack4.version]
        # a new goal for a robot plans at once from its reported position
        fleet.move(victim, st[victim].plan.cells[1])
        p = fleet.set_goal(victim, cells[0])
        assert p.start == st[victim].plan.cells[1] and p.goal == cells[0]


def test_restart_recovery(tmp_path, cave_grid):
    """Kill -9 the service, start a new one on the same port and state dir: the same
    client objects (sync, async, fleet) continue."""
    cells = free_cells(cave_grid)
    svc = Service(tmp_path, [str(CAVE_PNG)], "--state-dir", str(tmp_path / "state"))
    client = ready(svc)
    loop = asyncio.new_event_loop()
    aclient = AsyncPlannerClient(svc.endpoint)
    try:
        presence = Presence(client)
        (first,) = client.services()
        fleet = Fleet(client, "cave")
        for i in range(6):
            fleet.add(i, cells[i * 11], cells[-1 - i * 11])
        base = client.plan("cave", cells[0], cells[-1])
        cell = base.cells[len(base.cells) // 2]
        ack = client.update_map("cave", set_occupied=[cell])
        assert fleet.wait_version(ack.version, 30)
        replans_before = fleet.replans

        assert svc.kill() == -9
        assert presence.wait(lambda ev: (first, False) in ev)
        with pytest.raises(mc.NoService):  # nobody there: waits its timeout, then gives up
            client.plan("cave", cells[0], cells[-1], timeout=0.3)
        svc.start()  # same port, same state dir
        # the same client continues: the call waits for the service (within its timeout)
        plan = client.plan("cave", cells[0], cells[-1], timeout=60)
        assert plan.version == ack.version and cell not in plan.cell_set
        info = client.map_info("cave")
        grid = cave_grid.copy()
        grid[cell] = True
        assert info.version == ack.version and info.free_space_hash == mc.free_space_hash(grid)
        (second,) = presence.alive()
        assert second != first
        aplan = loop.run_until_complete(aclient.plan("cave", cells[0], cells[-1], timeout=60))
        assert aplan.cells == plan.cells
        # the fleet saw the new instance, found the same version and grid: no re-plans
        assert fleet.wait_idle(30)
        assert fleet.resyncs == 0 and fleet.replans == replans_before
        # events still arrive through the same subscription after the restart
        ack2 = client.update_map("cave", set_free=[cell])
        assert ack2.version == ack.version + 1
        assert fleet.wait_version(ack2.version, 30)

        # a restart that loses the state (no --state-dir): the version goes back to 0,
        # the fleet notices, validates every robot's path and re-plans those that fail:
        # every plan of a later version (STALE_VERSION), and only those
        assert svc.kill() == -9
        assert presence.wait(lambda ev: (second, False) in ev)
        svc.extra = []
        svc.start()
        assert presence.wait(lambda ev: len({i for i, up in ev if up}) == 3)
        assert client.plan("cave", cells[0], cells[-1], timeout=60).version == 0
        assert fleet.wait_idle(30)
        deadline_ok = fleet.wait_version(0, 30)
        assert deadline_ok and fleet.resyncs == 1 and fleet.version == 0
        assert fleet.validations >= 6
        later = 0
        for st in fleet.robots().values():
            assert st.plan is not None and st.plan.version == 0
            assert client.validate(st.plan).valid
            later += st.replans >= 1
        assert later >= 1 and fleet.kept == 6 - later
        fleet.close()
    finally:
        aclient.close()
        loop.close()
        client.close()
        svc.stop()


def test_loadtest_10s_with_updates(service, tmp_path):
    out = tmp_path / "lt.json"
    r = subprocess.run(
        [sys.executable, "-m", "mu_client.loadtest", "--map", "lt", "--robots", "20", "--duration", "10",
         "--update-rate", "5", "--goals", "6", "--processes", "2", "--json", str(out),
         "--connect", service.endpoint],
        cwd=tmp_path, capture_output=True, text=True, timeout=180)  # not the service's directory
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(out.read_text())
    assert rep["invalid_plans"] == 0 and rep["unverified_plans"] == 0 and rep["unexpected_errors"] == 0
    assert rep["ok"] is True and rep["plans"] > 0 and rep["throughput"] > 0
    assert set(rep["latency_ms"]) >= {"p50", "p95", "p99", "max"}
    lat = rep["latency_ms"]
    assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
    # the round trip at the reply callback is inside each robot's own one, plan by plan
    wire = rep["wire_latency_ms"]
    assert 0 < wire["p50"] <= lat["p50"] and wire["p99"] <= lat["p99"] and wire["max"] <= lat["max"]
    assert isinstance(rep["errors"], dict) and set(rep["errors"]) <= set(mc.ErrorCode.__members__)
    assert rep["updates"]["applied"] > 0 and rep["updates"]["hash_mismatches"] == 0
    assert rep["versions"]["last_checked"] > rep["versions"]["first"]
    assert rep["requests"] == rep["plans"] + sum(rep["errors"].values())
    for label in ("throughput", "p50 / p95 / p99 / max", "at the reply callback", "errors", "invalid plans"):
        assert label in r.stdout
    assert "requests" in r.stderr  # the live progress line
    assert rep["switch_interval_ms"] == [0.5]  # what each worker process ran with (Python's is 5 ms)
    sv = rep["service"]  # the background refresh kept the goals' fields fresh, at a CPU cost per field
    assert sv["refreshed"] > 0 and sv["refresh_cpu_s"] > 0 and "ms of CPU each" in r.stdout
    # the obstacles were removed again: the map is back to its initial grid
    with service.client() as c:
        c.wait_for_service(30, map="lt")
        from mu_client.grids import load_grid

        assert c.map_info("lt").free_space_hash == mc.free_space_hash(load_grid(ROOT / "maps" / "cave.yaml"))
