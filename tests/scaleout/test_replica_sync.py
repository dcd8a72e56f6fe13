"""Replica convergence paths, in one process: a router session and three in-process
servers of one map (real Zenoh sessions on loopback).  Covers the paths the
multi-process test does not force: a gap in the events (grid fetch from the
publisher), a truncated event, a lost last event (the periodic check), a replica
joining after updates (adopts the leader's state before serving), and the
leader's take-over adoption."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest
import zenoh

from mu_schemas import limits, packb, unpackb
from mu_schemas.keys import replica_key, update_key
from mu_service.engine import Engine
from mu_service.planner import GridMap
from mu_service.auth import ReplicaKey
from mu_service.server import Server

from cluster import ROOT


KEY = ReplicaKey(b"a test deployment's replica secret")


def _conf(mode: str, listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen or []))
    c.insert_json5("connect/endpoints", json.dumps(connect or []))
    return c


@pytest.fixture()
def hub():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    router = zenoh.open(_conf("router", listen=[ep]))
    client = zenoh.open(_conf("client", connect=[ep]))
    grid = GridMap.load(ROOT / "maps" / "cave.yaml")
    servers: list[Server] = []

    def start() -> Server:
        engine = Engine()
        engine.add_map("cave", grid)
        srv = Server(engine, _conf("client", connect=[ep]), workers=1, replica_key=KEY).start()
        servers.append(srv)
        return srv

    yield client, grid, start
    for srv in servers:
        srv.close()
    client.close()
    router.close()


def ask(session, key, req=None):
    for reply in session.get(key, payload=None if req is None else packb(req), timeout=10):
        sample = reply.ok if reply.ok is not None else reply.err
        return reply.ok is not None, unpackb(sample.payload.to_bytes())
    raise TimeoutError(key)


def state(srv: Server) -> tuple[int, str]:
    grid, version = srv.engine.maps["cave"].snapshot()
    return version, grid.free_space_hash()


def wait_same(servers, timeout=10.0):
    deadline = time.monotonic() + timeout
    while len({state(s) for s in servers}) != 1 and time.monotonic() < deadline:
        time.sleep(0.02)
    return {state(s) for s in servers}


def wait_members(servers, n, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(len(s.replicas.members["cave"]) == n for s in servers):
            return
        time.sleep(0.02)
    raise TimeoutError("membership")


def test_gap_truncation_lost_event_join_and_take_over(hub, monkeypatch):
    client, grid, start = hub
    a, b = start(), start()
    wait_members([a, b], 2)
    leader, follower = sorted([a, b], key=lambda s: s.instance)
    free = [tuple(int(v) for v in c) for c in np.argwhere(~grid.occupied)][:40]

    # a normal event: applied cell by cell
    ok, ack = ask(client, update_key("cave"), {"set_occupied": [list(free[0])]})
    assert ok and ack["version"] == 1
    assert wait_same([a, b]) == {(1, ack["free_space_hash"])}
    assert follower.replicas.events_applied == 1

    # a gap: version 2 is applied without an event, then 3 with one -> grid fetch
    leader.engine.on_event = None
    assert leader.engine.handle("update", "cave", packb({"set_occupied": [list(free[1])]})).ok
    leader.engine.on_event = leader._publish_event
    ok, ack = ask(client, update_key("cave"), {"set_occupied": [list(free[2])]})
    assert ok and ack["version"] == 3
    assert wait_same([a, b]) == {(3, ack["free_space_hash"])}
    assert follower.replicas.resyncs == 1

    # a truncated event (lists capped): grid fetch as well
    monkeypatch.setattr(limits, "MAX_EVENT_CELLS", 2)
    ok, ack = ask(client, update_key("cave"), {"set_occupied": [list(c) for c in free[3:8]]})
    assert ok and ack["version"] == 4
    assert wait_same([a, b]) == {(4, ack["free_space_hash"])}
    assert follower.replicas.resyncs == 2
    monkeypatch.undo()

    # the last event lost: the periodic check against the leader catches up
    leader.engine.on_event = None
    assert leader.engine.handle("update", "cave", packb({"set_occupied": [list(free[8])]})).ok
    leader.engine.on_event = leader._publish_event
    assert wait_same([a, b], timeout=5) == {state(leader)} and state(leader)[0] == 5

    # a replica joining now adopts the leader's state before it serves
    c = start()
    assert state(c) == state(leader)
    ok, info = ask(client, replica_key(c.instance, "cave", "info"))
    assert ok and (info["version"], info["free_space_hash"]) == state(leader)
    wait_members([a, b, c], 3)

    # the current leader (smallest zid) leaves; a follower that missed its last version
    # is brought forward by whoever holds it
    members = sorted([a, b, c], key=lambda s: s.instance)
    top = members[0]
    top.engine.on_event = None  # its next version reaches nobody by event ...
    assert top.engine.handle("update", "cave", packb({"set_occupied": [list(free[9])]})).ok
    survivors = members[1:]
    assert wait_same(members, timeout=5) == {state(top)}  # ... but the periodic check spreads it
    v6 = state(top)
    top.close()
    wait_members(survivors, 2)
    new_leader = survivors[0]
    assert new_leader.replicas.is_leader("cave") and not survivors[1].replicas.is_leader("cave")
    # the new leader takes the updates and the other follows
    ok, ack = ask(client, update_key("cave"), {"set_occupied": [list(free[10])]})
    assert ok and ack["version"] == v6[0] + 1, ack
    assert wait_same(survivors) == {(ack["version"], ack["free_space_hash"])}
