"""The clients against a real service subprocess: plans, every error, updates, watch."""

from __future__ import annotations

import time

import asyncio
import json
import threading

import numpy as np
import pytest

import mu_client as mc
from mu_client import AsyncPlannerClient, ClientState, PlannerClient, PlanSpec

from client_helpers import CAVE_PNG, ROOT, Service, assert_valid_path, free_cells, ready


def test_plan_sync(client, cave_grid):
    cells = free_cells(cave_grid)
    start, goal = cells[0], cells[-1]
    plan = client.plan("cave", start, goal, id="p1")
    assert_valid_path(plan, cave_grid, start, goal)
    assert plan.map == "cave" and plan.id == "p1" and plan.version >= 0 and plan.latency_ms > 0
    again = client.plan("cave", cells[5], goal)
    assert again.cache_hit  # same goal: cached field
    # world coordinates: plan between the world points of the cells
    w = client.plan("cave", plan.world[0], plan.world[-1], coords="world")
    assert w.cells[0] == start and w.cells[-1] == goal
    # a goal set reaches one of its goals
    multi = client.plan("cave", start, goals=[cells[-1], cells[len(cells) // 2]])
    assert multi.goal in (cells[-1], cells[len(cells) // 2])
    info = client.map_info("cave")
    assert (info.height, info.width) == cave_grid.shape and info.free_space_hash == mc.free_space_hash(cave_grid)
    st = client.status()
    assert "cave" in {m.name for m in st.maps} and st.requests["plan"]["OK"] >= 3
    assert {m.name for m in client.maps()} >= {"cave", "work", "split"}


def test_plan_many_sync_and_async(service, client, cave_grid):
    cells = free_cells(cave_grid)
    reqs = [PlanSpec("cave", cells[i], cells[-1 - i]) for i in range(0, 120, 6)]
    plans = client.plan_many(reqs)
    for spec, plan in zip(reqs, plans):
        assert_valid_path(plan, cave_grid, spec.start, spec.goal)
    mixed = client.plan_many([("cave", cells[0], cells[1]), ("cave", (0, 0), cells[1])], return_exceptions=True)
    assert isinstance(mixed[0], mc.Plan) and isinstance(mixed[1], mc.StartOccupied)
    with pytest.raises(mc.StartOccupied):
        client.plan_many([("cave", (0, 0), cells[1])])

    async def go():
        async with AsyncPlannerClient(service.endpoint) as ac:
            await ac.wait_for_service(30, map="cave")
            seen: list[tuple[str, bool]] = []
            async with ac.watch_services(lambda inst, alive: seen.append((inst, alive))):
                pass
            assert {m.name for m in await ac.maps()} >= {"cave", "work", "split"}
            assert ac.services() and ac.state is ClientState.OPEN
            out = await ac.plan_many(reqs)
            single = await ac.plan("cave", cells[3], cells[-1])
            info = await ac.map_info("cave")
            status = await ac.status()
            with pytest.raises(mc.GoalOccupied):
                await ac.plan("cave", cells[0], (0, 0))
            return out, single, info, status
    out, single, info, status = asyncio.run(go())
    assert [p.cells for p in out] == [p.cells for p in plans]
    assert_valid_path(single, cave_grid, cells[3], cells[-1])
    assert info.name == "cave" and status.instance


def test_every_error_type(service, client, cave_grid):
    cells = free_cells(cave_grid)
    blocked = tuple(int(v) for v in np.argwhere(cave_grid)[0])
    h, w = cave_grid.shape
    start, goal = cells[0], cells[-1]
    cases = [
        (mc.UnknownMap, lambda: client.plan("atlantis", start, goal)),
        (mc.StartOutsideMap, lambda: client.plan("cave", (h, 0), goal)),
        (mc.GoalOutsideMap, lambda: client.plan("cave", start, (0, w + 5))),
        (mc.StartOccupied, lambda: client.plan("cave", blocked, goal)),
        (mc.GoalOccupied, lambda: client.plan("cave", start, blocked)),
        (mc.NoValidPath, lambda: client.plan("split", (5, 2), (5, 17))),
        (mc.Timeout, lambda: client.plan("cave", start, goal, timeout=1e-9)),
        (mc.StaleVersion, lambda: client.plan("cave", start, goal, min_version=10**9)),
        (mc.StaleVersion, lambda: client.update_map("work", set_occupied=[start], base_version=10**9)),
        (mc.InvalidRequest, lambda: client.update_map("work", set_occupied=[start], set_free=[start])),
        (mc.InvalidRequest, lambda: client.update_map("work", set_occupied=[(h + 1, 0)])),
        (mc.InvalidRequest, lambda: client.query_raw("mu/maps/cave/plan", b"\xc1\xc1")),
        (mc.InvalidRequest, lambda: client.plan("cave", (1.5, 2), goal)),   # caught client-side
        (mc.UnknownMap, lambda: client.map_info("atlantis")),
    ]
    for cls, fn in cases:
        with pytest.raises(cls) as info:
            fn()
        err = info.value
        assert type(err) is cls and isinstance(err, mc.PlanError)
        assert err.code is cls.code and err.message
        if err.reply is not None:  # from the service, not the client-side check
            assert err.reply.code is cls.code
    assert client.map_info("work").version == 0  # no bad update changed the map
    # UNKNOWN is the service's internal-error code: no valid input produces it; its
    # decoding is covered by test_base.  OVERLOADED and the transport errors:
    assert mc.error_for_code(0) is mc.UnknownError


def test_overloaded_and_query_timeout(tmp_path, cave_grid):
    svc = Service(tmp_path, [f"ovl={CAVE_PNG}"], "--workers", "1", "--queue-size", "1")
    try:
        c = ready(svc, "ovl")
        cells = free_cells(cave_grid)
        res = c.plan_many([("ovl", cells[0], cells[-1 - i]) for i in range(200)], return_exceptions=True)
        kinds = {type(r) for r in res}
        assert mc.Overloaded in kinds and mc.Plan in kinds and kinds <= {mc.Overloaded, mc.Plan}
        # a service that does not answer: the client's own timeout
        svc.pause()
        try:
            with pytest.raises(mc.QueryTimeout) as info:
                c.plan("ovl", cells[0], cells[1], timeout=0.3)
            assert isinstance(info.value, mc.TransportError) and info.value.sent
        finally:
            svc.resume()
        # the paused request may still occupy the one-slot queue for a moment: a plan
        # after resume() is answered, OVERLOADED at worst, until the queue drains
        for _attempt in range(50):
            try:
                assert c.plan("ovl", cells[0], cells[1]).n_steps >= 1
                break
            except mc.Overloaded:
                time.sleep(0.05)  # back off while the stale request drains
        else:
            pytest.fail("the service stayed OVERLOADED after resuming")
        c.close()
    finally:
        svc.stop()


def test_no_service_zenoh_error_and_closed(tmp_path):
    from client_helpers import free_port

    port = free_port()
    with PlannerClient(f"tcp/127.0.0.1:{port}", wait=False) as c:
        with pytest.raises(mc.NoService) as info:
            c.plan("cave", (1, 1), (2, 2), timeout=1.0)
        assert info.value.sent is False
    with PlannerClient(f"tcp/127.0.0.1:{port}") as c:  # waits within its timeout, then gives up
        with pytest.raises(mc.NoService):
            c.plan("cave", (1, 1), (2, 2), timeout=0.3)
        with pytest.raises(mc.NoService):
            c.wait_for_service(0.3)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'nonsense-mode' }")
    with pytest.raises(mc.ZenohError):
        PlannerClient(config=str(bad))
    c = PlannerClient(f"tcp/127.0.0.1:{port}")
    c.close()
    c.close()  # idempotent
    assert c.state is ClientState.CLOSED
    with pytest.raises(mc.ClientClosed):
        c.plan("cave", (1, 1), (2, 2))
    with pytest.raises(mc.ClientClosed):
        c.watch("cave", print)


def test_update_and_watch(service, client, cave_grid):
    cells = free_cells(cave_grid)
    start, goal = cells[0], cells[-1]
    before = client.plan("work", start, goal)
    cell = before.cells[len(before.cells) // 2]
    events: list[mc.MapEvent] = []
    cond = threading.Condition()

    def on_event(ev):
        with cond:
            events.append(ev)
            cond.notify_all()

    with client.watch("work", on_event):
        ack = client.update_map("work", set_occupied=[cell], id="u1")
        assert ack.version == ack.previous_version + 1 and ack.changed == 1 and ack.id == "u1"
        after = client.plan("work", start, goal)
        assert after.version >= ack.version and cell not in after.cell_set
        grid = cave_grid.copy()
        grid[cell] = True
        assert_valid_path(after, grid, start, goal)
        assert ack.free_space_hash == mc.free_space_hash(grid)
        # fire-and-forget: seen through the events
        client.publish_update("work", rects=[(cell[0], cell[1], cell[0], cell[1], False)])
        with cond:
            assert cond.wait_for(lambda: len(events) >= 2, 20), events
        first, second = events[:2]
        assert first.version == ack.version and first.occupied == [cell] and first.update_id == "u1"
        assert second.version == ack.version + 1 and second.freed == [cell] and second.previous_version == ack.version
    assert client.map_info("work").free_space_hash == mc.free_space_hash(cave_grid)


def test_async_update_and_watch(service, cave_grid):
    cells = free_cells(cave_grid)

    async def go():
        async with AsyncPlannerClient(service.endpoint) as ac:
            await ac.wait_for_service(30, map="work")
            watch = ac.watch("work")
            got = []

            async def collect():
                async for ev in watch:
                    got.append(ev)
                    if len(got) == 2:
                        return
            task = asyncio.ensure_future(collect())
            a1 = await ac.update_map("work", set_occupied=[cells[10]])
            await ac.publish_update("work", set_free=[cells[10]])
            await asyncio.wait_for(task, 20)
            seen_cb = asyncio.Event()

            async def on_ev(ev):  # an async callback
                seen_cb.set()
            async with ac.watch("work", on_ev):
                await ac.update_map("work", rects=[(cells[10][0], cells[10][1], cells[10][0], cells[10][1])])
                await asyncio.wait_for(seen_cb.wait(), 20)
                await ac.update_map("work", set_free=[cells[10]])
            await watch.aclose()
            return a1, got
    a1, got = asyncio.run(go())
    assert [e.version for e in got] == [a1.version, a1.version + 1]
    assert got[0].occupied == [cells[10]] and got[1].freed == [cells[10]]


def test_clients_are_thread_safe(client, cave_grid):
    cells = free_cells(cave_grid)
    errors: list[BaseException] = []
    results: list[int] = []

    def worker(k: int) -> None:
        try:
            for i in range(20):
                p = client.plan("cave", cells[(k * 31 + i) % len(cells)], cells[-1 - k])
                results.append(p.n_steps)
        except BaseException as exc:
            errors.append(exc)
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(results) == 120


def test_shared_session_is_not_closed(service):
    import zenoh

    conf = mc.build_config(service.endpoint)
    session = zenoh.open(conf)
    try:
        with PlannerClient(session=session) as c:
            c.wait_for_service(30, map="cave")
            assert c.map_info("cave").name == "cave"
        # still usable by its owner
        assert list(session.get("mu/maps/cave/info", timeout=5))
    finally:
        session.close()


# ------------------------------------------------------------------ CLI tools
def _run(args, cwd=ROOT):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", "import sys; from mu_client.cli import plan_main, update_main; "
                           "sys.exit({'plan': plan_main, 'update': update_main}[sys.argv[1]](sys.argv[2:]))", *args],
                          cwd=cwd, capture_output=True, text=True, timeout=60)


def test_cli_plan_update_check(service, cave_grid, tmp_path):
    cells = free_cells(cave_grid)
    (r0, c0), (r1, c1) = cells[0], cells[-1]
    ep = ["--connect", service.endpoint]
    out = _run(["plan", "--map", "cave", "--start", f"{r0},{c0}", "--goal", f"{r1},{c1}", "--json",
                "--png", str(tmp_path / "p.png"), *ep])
    assert out.returncode == 0, out.stderr
    body = json.loads(out.stdout)
    assert body["cells"][0] == [r0, c0] and body["cells"][-1] == [r1, c1]
    assert isinstance(body["map_version"], int)
    assert {"n_steps", "length", "d_min", "d_avg"} <= set(body["metrics"])
    from PIL import Image

    with Image.open(tmp_path / "p.png") as img:
        assert img.size[0] >= 512
    bad = _run(["plan", "--map", "cave", "--start", "0,0", "--goal", f"{r1},{c1}", *ep])
    assert bad.returncode == 1 and "START_OCCUPIED" in bad.stderr, (bad.returncode, bad.stderr)
    human = _run(["plan", "--map", "cave", "--start", f"{r0},{c0}", "--goal", f"{r1},{c1}", *ep])
    assert human.returncode == 0 and f"{r0},{c0}" in human.stdout, (human.stdout, human.stderr)
    up = _run(["update", "--map", "work", "--occupy", f"{r0},{c0}", "--json", *ep])
    assert up.returncode == 0, up.stderr
    ack = json.loads(up.stdout)
    assert ack["changed"] == 1, ack
    up2 = _run(["update", "--map", "work", "--free", f"{r0},{c0}:{r0},{c0}", "--no-ack", *ep])
    assert up2.returncode == 0, up2.stderr
    whole = _run(["update", "--map", "work", "--grid", str(ROOT / "maps" / "cave.png"), *ep])
    assert whole.returncode == 0 and "version" in whole.stdout, (whole.stdout, whole.stderr)
    chk = _run(["plan", "--check", "--map", "cave", *ep])
    assert chk.returncode == 0 and chk.stdout.startswith("ok"), (chk.stdout, chk.stderr)
    none = _run(["plan", "--check", "--connect", "tcp/127.0.0.1:1", "--wait", "0.3"])
    assert none.returncode == 3 and "NO_SERVICE" in none.stderr, (none.returncode, none.stderr)


def test_cli_accepts_negative_world_coordinates_and_answers_in_metres(service):
    out = _run(["plan", "--map", "cave", "--start", "-4,3", "--goal", "-0.5,-1.25", "--world",
                "--connect", service.endpoint])
    assert out.returncode == 1, (out.returncode, out.stderr)  # parsed; the service answered
    assert "START_OUTSIDE_MAP" in out.stderr and "(-4, 3) m" in out.stderr, out.stderr
    up = _run(["update", "--map", "work", "--occupy", "-1,2", "--connect", service.endpoint])
    assert up.returncode == 1 and "outside" in up.stderr, (up.returncode, up.stderr)


def test_grid_query_gives_the_newest_grid(service, client, cave_grid):
    g = client.map_grid("cave")
    assert (g.map, g.height, g.width) == ("cave", *cave_grid.shape)
    assert np.array_equal(mc.grid_array(g), cave_grid)
    info = client.map_info("cave")
    assert (g.version, g.free_space_hash, g.resolution) == (info.version, info.free_space_hash, info.resolution)
    with pytest.raises(mc.UnknownMap):
        client.map_grid("nope")
    with pytest.raises(mc.InvalidRequest):
        client.query_raw("mu/maps/*/grid", b"")

    async def go():
        async with mc.AsyncPlannerClient(service.endpoint) as ac:
            return await ac.map_grid("cave")
    assert asyncio.run(go()).free_space_hash == g.free_space_hash
