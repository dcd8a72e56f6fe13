"""Two service instances serving different maps, and a robot attached to the wrong one.

A robot in client mode connected to the instance that does not serve its map gets two
answers to a plan query: that instance's catch-all says UNKNOWN_MAP, and the instance
that serves the map sends the plan (the first instance routes the query to both).  Both
clients must hand back the plan, not whichever answer came first.
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

import mu_client as mc
from mu_schemas import ErrorCode
from mu_service.planner import GridMap, Planner

ROOT = Path(__file__).resolve().parents[2]
START, GOAL = (16, 38), (28, 32)


def _client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return conf


@pytest.fixture
def robot_on_b(fresh_hub):
    a = fresh_hub.service([str(ROOT / "maps" / "cave.png")])
    b = fresh_hub.service([str(ROOT / "maps" / "scattered.png")])
    session = zenoh.open(_client_config(b.endpoint))
    try:
        deadline = time.monotonic() + 30
        while len(list(session.liveliness().get("mu/service/*", timeout=2))) < 2:
            assert time.monotonic() < deadline, "the robot never saw both instances"
            time.sleep(0.1)
        yield session
    finally:
        session.close()
        b.stop()
        a.stop()


def _raw_answers(session, key):
    req = msgpack.packb({"start": list(START), "goal": list(GOAL)})
    deadline = time.monotonic() + 30
    while True:  # until the route to the map's instance is up
        out = []
        for r in session.get(key, payload=req, timeout=5):
            out.append("ok" if r.ok is not None else msgpack.unpackb(r.err.payload.to_bytes())["name"])
        if "ok" in out or time.monotonic() > deadline:
            return sorted(out)
        time.sleep(0.1)


def test_both_clients_take_the_plan_over_the_other_instances_unknown_map(robot_on_b):
    answers = _raw_answers(robot_on_b, "mu/maps/cave/plan")
    assert "ok" in answers and set(answers) <= {"ok", "UNKNOWN_MAP"}, answers
    ref = Planner(GridMap.load(ROOT / "maps" / "cave.yaml")).plan(START, GOAL).cells
    with mc.PlannerClient(session=robot_on_b) as client:
        for _ in range(20):  # whichever answer comes first, the plan wins
            assert list(client.plan("cave", START, GOAL).cells) == ref
        with pytest.raises(mc.UnknownMap) as exc:
            client.plan("atlantis", START, GOAL)
        assert exc.value.code is ErrorCode.UNKNOWN_MAP

    async def run() -> None:
        async with mc.AsyncPlannerClient(session=robot_on_b) as client:
            plans = await asyncio.gather(*(client.plan("cave", START, GOAL) for _ in range(20)))
            assert all(list(p.cells) == ref for p in plans)
            with pytest.raises(mc.UnknownMap):
                await client.plan("atlantis", START, GOAL)

    asyncio.run(run())
