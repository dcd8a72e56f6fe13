"""Cost layers across replicas (issue 14): a cost update reaches the followers by its
event, a truncated one by the grid fetch, and a joining replica adopts the layer."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mu_schemas import limits, packb
from mu_schemas.keys import update_key

from test_replica_sync import ask, hub, wait_members  # noqa: F401  (the hub fixture)


def cost_state(srv):
    grid, version = srv.engine.maps["cave"].snapshot()
    return version, grid.free_space_hash(), grid.cost_hash()


def wait_same(servers, timeout=10.0):
    deadline = time.monotonic() + timeout
    while len({cost_state(s) for s in servers}) != 1 and time.monotonic() < deadline:
        time.sleep(0.02)
    return {cost_state(s) for s in servers}


def test_cost_updates_replicate_by_event_fetch_and_join(hub, monkeypatch):  # noqa: F811
    client, grid, start = hub
    a, b = start(), start()
    wait_members([a, b], 2)
    follower = max([a, b], key=lambda s: s.instance)
    free = [tuple(int(v) for v in c) for c in np.argwhere(~grid.occupied)][:20]
    ok, ack = ask(client, update_key("cave"), {"set_cost": [[*free[0], 120], [*free[1], 254]]})
    assert ok and ack["version"] == 1 and ack["cost_changed"] == 2 and ack["changed"] == 1
    assert wait_same([a, b]) == {(1, ack["free_space_hash"], ack["cost_hash"])}
    assert follower.replicas.events_applied == 1
    fg = follower.engine.maps["cave"].grid
    assert fg.cost[free[0]] == 120 and fg.occupied[free[1]]
    # a truncated event (costs capped): the follower fetches the grid with its layer
    monkeypatch.setattr(limits, "MAX_EVENT_CELLS", 2)
    ok, ack = ask(client, update_key("cave"), {"set_cost": [[*c, 50] for c in free[2:8]]})
    assert ok and ack["version"] == 2
    assert wait_same([a, b]) == {(2, ack["free_space_hash"], ack["cost_hash"])}
    assert follower.replicas.resyncs == 1
    monkeypatch.undo()
    # a replica joining adopts the layer before it serves
    c = start()
    assert cost_state(c) == cost_state(a)
    assert c.engine.maps["cave"].planner is not None


def test_validate_is_served_on_the_shared_and_the_replica_keys(hub):  # noqa: F811
    from mu_schemas.keys import replica_key, validate_key

    client, grid, start = hub
    a, b = start(), start()
    wait_members([a, b], 2)
    free = [list(map(int, c)) for c in np.argwhere(~grid.occupied)][:2]
    blocked = [list(map(int, c)) for c in np.argwhere(grid.occupied)][:1]
    ok, rep = ask(client, validate_key("cave"), {"path": free[:1] + blocked})
    assert ok and rep["invalid_indices"] == [1] and not rep["valid"]
    for srv in (a, b):
        ok, rep = ask(client, replica_key(srv.instance, "cave", "validate"), {"path": free[:1]})
        assert ok and rep["valid"] and rep["version"] == 0
