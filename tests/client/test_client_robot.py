"""Robot-true paths over real Zenoh sessions on loopback (issue 14): corner rules per
map, cost layers and cost updates, through a real ``mu-service`` and both clients."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
import yaml
from PIL import Image

from mu_client import AsyncPlannerClient, PlannerClient
from mu_service.planner import GridMap, Planner
from mu_service.planner.metrics import corner_moves

from client_helpers import CAVE_PNG, ROOT, Service, ready


@pytest.fixture(scope="module")
def robot_maps(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``band.yaml``: a 30x40 room (0.05 m cells) with a costmap image holding a band
    of cost 200 and the YAML keys ``corners: allow`` and ``cost_weight: 4``."""
    d = tmp_path_factory.mktemp("robotmaps")
    Image.fromarray(np.full((30, 40), 255, np.uint8)).save(d / "band.png")
    Image.fromarray(np.full((30, 40), 255, np.uint8)).save(d / "room.png")  # no YAML: resolution 1
    cost = np.zeros((30, 40), np.uint8)
    cost[:25, 17:23] = 200
    Image.fromarray(cost).save(d / "band_cost.png")
    (d / "band.yaml").write_text(yaml.safe_dump({
        "image": "band.png", "resolution": 0.05, "origin": [0.0, 0.0, 0.0], "negate": 0,
        "occupied_thresh": 0.65, "free_thresh": 0.25, "costmap": "band_cost.png", "corners": "allow",
        "cost_weight": 4}))
    return d


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory, robot_maps: Path) -> Iterator[Service]:
    tmp = tmp_path_factory.mktemp("robotsvc")
    svc = Service(tmp, [str(CAVE_PNG), f"strict={CAVE_PNG}", f"band={robot_maps / 'band.yaml'}",
                        f"room={robot_maps / 'room.png'}"],
                  "--workers", "2", "--map-option", "strict:corners=forbid", "--map-option", "strict:cost_weight=2",
                  "--map-option", "room:inflation=2,10", "--map-option", "strict:max_stale_ms=750",
                  "--state-dir", str(tmp / "state"))
    c = ready(svc)
    c.close()
    yield svc
    assert svc.stop() == 0, svc.output()


@pytest.fixture
def client(service: Service) -> Iterator[PlannerClient]:
    c = ready(service)
    yield c
    c.close()


def test_map_info_reports_each_maps_rule_and_costs(client: PlannerClient, robot_maps: Path) -> None:
    info = {m.name: m for m in client.maps()}
    assert (info["cave"].corners, info["cave"].cost_weight, info["cave"].cost_hash) == ("no-squeeze", 3.0, "")
    assert (info["strict"].corners, info["strict"].cost_weight) == ("forbid", 2.0)
    assert (info["band"].corners, info["band"].cost_weight) == ("allow", 4.0)
    band = GridMap.load(robot_maps / "band.yaml")
    assert info["band"].cost_hash == band.cost_hash() != ""
    room = GridMap.load(robot_maps / "room.png").with_inflation(2, 10)
    assert info["room"].cost_hash == room.cost_hash()
    bounds = {m.name: m.max_stale_ms for m in client.status().maps}  # strict's own, the others' by size
    assert bounds == {"cave": 5000.0, "strict": 750.0, "band": 5000.0, "room": 5000.0}


def test_plans_follow_each_maps_corner_rule(client: PlannerClient) -> None:
    grid = GridMap.load(ROOT / "maps" / "cave.yaml")
    free = np.argwhere(grid.free)
    rng = np.random.default_rng(3)
    goal = tuple(map(int, free[len(free) // 2]))
    strict, default = Planner(grid, corners="forbid", cost_weight=2), Planner(grid)
    fs, fd = strict.field(goal), default.field(goal)
    checked = 0
    for s in free[rng.choice(len(free), 12, replace=False)]:
        s = tuple(map(int, s))
        if np.isfinite(fs.log_mu[s]):
            p = client.plan("strict", s, goal)
            assert corner_moves(p.cells, grid.occupied) == (0, 0)
            assert list(p.cells) == strict.plan(s, goal, field=fs).cells
            checked += 1
        if np.isfinite(fd.log_mu[s]):
            p = client.plan("cave", s, goal)
            assert corner_moves(p.cells, grid.occupied)[0] == 0
            assert list(p.cells) == default.plan(s, goal, field=fd).cells
    assert checked > 5


def test_costmap_band_is_avoided_and_cost_updates_reach_the_plans(client: PlannerClient, robot_maps: Path) -> None:
    start, goal = (10, 3), (10, 36)
    band = GridMap.load(robot_maps / "band.yaml")
    p = client.plan("band", start, goal)
    assert all(band.cost[r, c] == 0 for r, c in p.cells)
    # the room (inflation costs from the border only) goes through where the band would be
    p = client.plan("room", start, goal)
    assert any(17 <= c <= 22 and r < 25 for r, c in p.cells)
    got: list = []
    seen = threading.Event()

    def on_event(ev) -> None:  # type: ignore[no-untyped-def]
        got.append(ev)
        seen.set()

    with client.watch("room", on_event):
        # rows 0-1 are inscribed (253, blocked) along the border: the rect starts below
        ack = client.update_map("room", rects=[{"r0": 2, "c0": 17, "r1": 24, "c1": 22, "cost": 200}],
                                set_cost=[(15, 30, 254)])
        assert ack.cost_changed > 0 and ack.changed == 1 and ack.version == 1
        assert seen.wait(20)
    ev = got[-1]
    assert ev.version == ack.version and ev.cost_hash == ack.cost_hash
    assert (24, 22, 200) in {tuple(c) for c in ev.costs} and [list(c) for c in ev.occupied] == [[15, 30]]
    p2 = client.plan("room", start, goal, min_version=ack.version)
    assert p2.version == ack.version
    assert not any(17 <= c <= 22 and r < 25 for r, c in p2.cells) and (15, 30) not in p2.cells
    assert client.map_info("room").cost_hash == ack.cost_hash


def test_async_client_cost_update_and_the_cli(service: Service) -> None:
    async def go() -> tuple:
        async with AsyncPlannerClient(service.endpoint) as ac:
            await ac.wait_for_service(10, map="strict")
            ack = await ac.update_map("strict", set_cost=[(1, 1, 80), (1, 2, 81)])
            info = await ac.map_info("strict")
            return ack, info

    ack, info = asyncio.run(go())
    assert ack.cost_changed == 2 and info.cost_hash == ack.cost_hash
    free = GridMap.load(ROOT / "maps" / "cave.yaml").free
    r, c = next((int(r), int(c)) for r, c in np.argwhere(free) if free[r:r + 2, c:c + 3].all() and free[r + 3, c])
    out = subprocess.run([sys.executable, "-c", "import sys; from mu_client.cli import update_main; "
                          "sys.exit(update_main(sys.argv[1:]))", "--map", "strict", "--connect", service.endpoint,
                          "--cost", f"{r},{c}:{r + 1},{c + 2}=90", "--cost", f"{r + 3},{c}=254", "--json"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["cost_changed"] == 7 and doc["changed"] == 1 and doc["version"] == ack.version + 1
    bad = subprocess.run([sys.executable, "-c", "import sys; from mu_client.cli import update_main; "
                          "sys.exit(update_main(sys.argv[1:]))", "--map", "strict", "--connect", service.endpoint,
                          "--cost", "2,2=300"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "0..255" in bad.stderr


# ------------------------------------------------------------------ validate

def test_validate_on_both_twins(client: PlannerClient, service: Service) -> None:
    grid = GridMap.load(ROOT / "maps" / "cave.yaml")
    plan = client.plan("cave", (45, 10), (10, 53))
    v = client.validate(plan)
    assert v.valid and v.version == plan.version and v.changed_since is False and v.n_poses == len(plan.cells)
    v = client.validate("cave", plan.world, coords="world", robot_radius=0.05)
    assert v.robot_radius == 0.05
    ref = __import__("mu_service.planner.validity", fromlist=["check_path"]).check_path(
        [grid.world_to_point(*p) for p in plan.world], grid.occupied, continuous=True, radius_cells=1.0)
    assert v.invalid_indices == ref.invalid and v.valid == ref.valid
    bad = list(plan.cells)
    bad[3] = (0, 0)  # a wall cell, and a jump
    v = client.validate("cave", bad)
    assert not v.valid and v.invalid_indices[:2] == [3, 4] and "pose 3" in v.reason
    with pytest.raises(mc_errors().StaleVersion):
        client.validate("cave", plan.cells, version=plan.version + 100)
    with pytest.raises(mc_errors().InvalidRequest):
        client.validate("cave", [])

    async def go() -> tuple:
        async with AsyncPlannerClient(service.endpoint) as ac:
            await ac.wait_for_service(10, map="cave")
            return await ac.validate(plan), await ac.validate("cave", bad, max_cost=10)

    a, b = asyncio.run(go())
    assert a.valid and not b.valid and b.invalid_indices[:2] == [3, 4]


def mc_errors():  # type: ignore[no-untyped-def]
    import mu_client

    return mu_client


def test_fleet_validates_before_replanning_on_cost_changes(client: PlannerClient) -> None:
    from mu_client import Fleet

    grid = GridMap.load(ROOT / "maps" / "cave.yaml")
    free = [tuple(map(int, c)) for c in np.argwhere(grid.free)]
    with Fleet(client, "strict", max_cost=200) as fleet:
        a = fleet.add("a", free[0], free[-1])
        b = fleet.add("b", free[40], free[-40])
        # a moderate cost on a's path: validated, still valid (150 < 200), kept
        ca = a.cells[len(a.cells) // 2]
        ack = client.update_map("strict", set_cost=[(ca[0], ca[1], 150)])
        assert fleet.wait_version(ack.version, 30)
        st = fleet.state("a")
        assert st.plan is a and st.replans == 0 and fleet.kept >= 1 and fleet.validations >= 1
        # a cost of 220 on b's path (not a blocking one): invalid under max_cost 200, re-planned
        cb = next(c for c in b.cells[len(b.cells) // 3:] if c not in a.cell_set)
        ack = client.update_map("strict", set_cost=[(cb[0], cb[1], 220)])
        assert fleet.wait_version(ack.version, 30)
        st = fleet.state("b")
        assert st.replans == 1 and st.plan is not None and st.plan.version == ack.version
        # (cost is a soft penalty for the planner: the new path may still cross that cell
        # when the way round is costlier; max_cost is the fleet's trigger to re-plan)
        assert fleet.state("a").plan is a


# --------------------------------------------------------------- yaw and the CLI

def cli(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", "import sys; from mu_client.cli import plan_main; "
                           "sys.exit(plan_main(sys.argv[1:]))", *args], capture_output=True, text=True,
                          timeout=120, input=stdin)


def test_yaws_in_the_clients_plan(client: PlannerClient, service: Service) -> None:
    p = client.plan("cave", (45, 10), (10, 53), goal_yaw=1.0, smooth=True)
    assert len(p.yaw) == len(p.world) == len(p.cells) and p.yaw[-1] == 1.0
    for (x0, y0), (x1, y1), t in zip(p.world, p.world[1:], p.yaw):
        assert t == pytest.approx(__import__("math").atan2(y1 - y0, x1 - x0))
    assert p.poses[-1] == (*p.world[-1], 1.0)
    assert p.smooth_world is not None and len(p.smooth_yaw) == len(p.smooth_world) and p.smooth_yaw[-1] == 1.0
    plain = client.plan("cave", (45, 10), (10, 53))
    assert plain.yaw[:-1] == p.yaw[:-1] and plain.yaw[-1] == plain.yaw[-2] and plain.smooth_world is None
    w = client.plan("cave", plain.world[0], plain.world[-1], coords="world", goal_yaw=-2.0, robot_radius=0.0)
    assert w.yaw[-1] == -2.0 and w.cells == plain.cells

    async def go():  # type: ignore[no-untyped-def]
        async with AsyncPlannerClient(service.endpoint) as ac:
            await ac.wait_for_service(10, map="cave")
            return await ac.plan("cave", (45, 10), (10, 53), goal_yaw=1.0, smooth=True)

    ap = asyncio.run(go())
    assert ap.yaw == p.yaw and ap.smooth_yaw == p.smooth_yaw


def test_mu_plan_has_every_plan_option_and_the_validity_check(service: Service, tmp_path: Path) -> None:
    ep = ["--connect", service.endpoint]
    out = cli("--map", "cave", "--start", "45,10", "--goal", "10,53", "--goal-yaw", "0.5", "--smooth",
              "--stencil", "isotropic", "--json", *ep)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["yaw"][-1] == 0.5 and doc["smooth_world"] and doc["stencil"] == "isotropic"
    from mu_service.planner.footprint import components, inflate

    infl = inflate(GridMap.load(ROOT / "maps" / "cave.yaml").occupied, 1.0)  # 0.05 m at 0.05 m cells
    lab = components(~infl)
    big = np.argwhere(lab == np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    (sr, sc), (gr, gc) = big[0], big[-1]
    out = cli("--map", "cave", "--start", f"{sr},{sc}", "--goal", f"{gr},{gc}", "--robot-radius", "0.05",
              "--tolerance", "0.3", "--json", *ep)
    assert out.returncode == 0, out.stderr
    plan = json.loads(out.stdout)
    assert plan["robot_radius"] == 0.05
    f = tmp_path / "plan.json"
    f.write_text(json.dumps(plan))
    out = cli("--validate", str(f), "--robot-radius", "0.05", *ep)
    assert out.returncode == 0 and "is valid" in out.stdout, out.stdout + out.stderr
    assert "did not change since version 0" in out.stdout
    bad = dict(plan, cells=plan["cells"][:3] + [[0, 0]] + plan["cells"][3:])
    f.write_text(json.dumps(bad))
    out = cli("--validate", str(f), "--json", *ep)
    assert out.returncode == 4, out.stdout + out.stderr
    rep = json.loads(out.stdout)
    assert rep["valid"] is False and rep["invalid_indices"][:2] == [3, 4]
    out = cli("--validate", "-", "--map", "cave", *ep, stdin=json.dumps(plan["world"][:5]))
    assert out.returncode == 1 and "INVALID_REQUEST" in out.stderr  # world points are no cells
    out = cli("--validate", "-", "--map", "cave", "--world", *ep, stdin=json.dumps(plan["world"][:5]))
    assert out.returncode == 0, out.stdout + out.stderr
    assert cli("--map", "cave", "--start", "45,10", "--goal", "10,53", "--robot", "x", "--robot-radius", "1",
               *ep).returncode == 2
