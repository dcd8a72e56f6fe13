"""A client decodes what a newer service sends: replies may gain fields within a protocol
version (mu_schemas.Reply), and the client ignores those it does not know instead of
failing the call (a fleet upgrades one process at a time).

The newer service is a real Zenoh queryable on loopback answering the bytes a real
engine builds, with fields added at the top and inside nested parts."""

from __future__ import annotations

import asyncio

import pytest
import zenoh

import mu_schemas as s
from mu_client import AsyncPlannerClient, PlannerClient, StartOccupied
from mu_service.engine import Engine

from client_helpers import listening_peer


def _with_new_fields(payload: bytes, nested: tuple[str, ...] = ()) -> bytes:
    obj = s.unpackb(payload)
    obj["added_later"] = {"anything": [1, 2, 3]}
    for name in nested:
        part = obj[name][0] if isinstance(obj[name], list) else obj[name]
        part["added_later_too"] = 7
    return s.packb(obj)


class NewerService:
    """``mu/status`` and ``mu/maps/cave/plan`` answering an engine's bytes plus new fields."""

    def __init__(self, cave, cave_planner) -> None:
        self.engine = Engine(cache_mb=16, refresh_cpu=0.0)
        self.engine.add_map("cave", cave, planner=cave_planner)
        self.session, self.endpoint = listening_peer()
        self.qabls = [self.session.declare_queryable(s.STATUS_KEY, self.on_status),
                      self.session.declare_queryable(s.plan_key("cave"), self.on_plan)]

    def on_status(self, query: zenoh.Query) -> None:
        with query:
            resp = self.engine.handle("status", None, b"")
            query.reply(query.key_expr, _with_new_fields(resp.payload, ("maps", "cache", "queue", "freshness")))

    def on_plan(self, query: zenoh.Query) -> None:
        with query:
            resp = self.engine.handle("plan", "cave", query.payload.to_bytes())
            if resp.ok:
                query.reply(query.key_expr, _with_new_fields(resp.payload, ("timings",)))
            else:
                query.reply_err(_with_new_fields(resp.payload))

    def close(self) -> None:
        for q in self.qabls:
            q.undeclare()
        self.session.close()
        self.engine.close()


@pytest.fixture(scope="module")
def cave():
    from mu_service.planner import GridMap

    from client_helpers import CAVE_YAML

    return GridMap.load(CAVE_YAML)


@pytest.fixture
def newer(cave):
    from mu_service.planner import Planner

    svc = NewerService(cave, Planner(cave))
    yield svc
    svc.close()


def _cells(cave):
    import numpy as np

    free = [tuple(int(v) for v in c) for c in np.argwhere(~np.asarray(cave.occupied))]
    blocked = tuple(int(v) for v in np.argwhere(np.asarray(cave.occupied))[0])
    return free[0], free[-1], blocked


def test_the_sync_client_reads_a_newer_service_s_status_plans_and_errors(newer, cave):
    start, goal, blocked = _cells(cave)
    with PlannerClient(newer.endpoint) as c:
        st = c.status()
        assert [m.name for m in st.maps] == ["cave"] and st.freshness is not None
        assert not hasattr(st, "added_later")
        p = c.plan("cave", start, goal, timeout=30)
        assert p.cells[0] == start and p.cells[-1] == goal
        with pytest.raises(StartOccupied):  # the typed error, its new field ignored too
            c.plan("cave", blocked, goal, timeout=30)


def test_the_async_client_reads_a_newer_service_s_status_and_plans(newer, cave):
    start, goal, _blocked = _cells(cave)

    async def run():
        async with AsyncPlannerClient(newer.endpoint) as c:
            return await c.status(), await c.plan("cave", start, goal, timeout=30)

    st, p = asyncio.run(run())
    assert st.maps[0].name == "cave" and p.cells[-1] == goal


def test_requests_stay_strict():
    """A request's unknown field is still an error (a typo is not a silently ignored option)."""
    with pytest.raises(s.DecodeError, match="added_later"):
        s.decode(s.PlanRequest, s.packb({"start": [1, 2], "goal": [3, 4], "added_later": 1}))
    with pytest.raises(s.DecodeError):
        s.decode(s.MapUpdate, s.packb({"set_occupied": [[1, 2]], "added_later": 1}))
