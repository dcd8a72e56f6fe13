"""The replica protocol trusts nobody: each attack of issue #15, reproduced with real
Zenoh sessions on loopback (a router session, in-process servers, an attacker session
without the replica key).

Single instance (no key): forged events, a fake grid, a fake leader token and forward
attachments change nothing.  Replica set (with a key): the same, plus a spoofed
forward to a follower is never applied by the follower, and glob or malformed
queries on per-replica keys get an answer."""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest
import zenoh

from mu_schemas import MSGPACK_ENCODING, packb, unpackb
from mu_schemas.keys import events_key, replica_key, replica_token_key, update_key
from mu_service.auth import FORWARD_WINDOW_S, KeyError_, ReplicaKey
from mu_service.engine import Engine
from mu_service.planner import GridMap
from mu_service.server import Server

from cluster import ROOT

KEY = ReplicaKey(b"the deployment's replica secret, 32+ bytes")
ENC = zenoh.Encoding(MSGPACK_ENCODING)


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
    attacker = zenoh.open(_conf("client", connect=[ep]))
    grid = GridMap.load(ROOT / "maps" / "cave.yaml")
    servers: list[Server] = []

    def start(key: ReplicaKey | None) -> Server:
        engine = Engine()
        engine.add_map("cave", grid)
        srv = Server(engine, _conf("client", connect=[ep]), workers=1, replica_key=key).start()
        servers.append(srv)
        return srv

    yield attacker, grid, start
    for srv in servers:
        srv.close()
    attacker.close()
    router.close()


def ask(session, key, req=None, attachment=None, timeout=10):
    out = []
    for reply in session.get(key, payload=None if req is None else packb(req), attachment=attachment,
                             timeout=timeout):
        sample = reply.ok if reply.ok is not None else reply.err
        out.append((reply.ok is not None, unpackb(sample.payload.to_bytes())))
    return out


def state(srv: Server) -> tuple[int, str]:
    grid, version = srv.engine.maps["cave"].snapshot()
    return version, grid.free_space_hash()


def wait_for(cond, timeout=15.0, what="condition"):
    """Poll a condition on live state until it holds (no fixed sleep)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(what)
        time.sleep(0.02)


def forged_event(grid, version: int, cells) -> tuple[bytes, str]:
    occ = grid.occupied.copy()
    for r, c in cells:
        occ[r, c] = True
    fsh = grid.with_grid(occ).free_space_hash()
    return packb({"protocol": 1, "map": "cave", "version": version, "previous_version": version - 1,
                  "occupied": [list(c) for c in cells], "freed": [], "truncated": False, "bbox": None,
                  "n_free": int((~occ).sum()), "free_space_hash": fsh, "update_id": None}), fsh


def fake_grid_queryable(session, zid: str, grid, version: int):
    occ = np.zeros(grid.occupied.shape, bool)  # an empty map: every wall gone

    def on_query(q):
        with q:
            q.reply(replica_key(zid, "cave", "grid"), packb({
                "protocol": 1, "map": "cave", "version": version, "height": occ.shape[0], "width": occ.shape[1],
                "resolution": 0.05, "origin": [0.0, 0.0, 0.0], "occupied": np.packbits(occ).tobytes(),
                "free_space_hash": grid.with_grid(occ).free_space_hash()}), encoding=ENC)
    return session.declare_queryable(replica_key(zid, "cave", "grid"), on_query, complete=True)


def free_cells(grid, n):
    return [tuple(int(v) for v in c) for c in np.argwhere(~grid.occupied)[:n]]


def test_a_single_instance_ignores_forged_events_grids_tokens_and_forwards(hub):
    attacker, grid, start = hub
    srv = start(None)
    cells = free_cells(grid, 4)
    before = state(srv)
    # 1. a forged event (version + 1, the right hash) and a fake grid at 2^64 - 1
    fake = fake_grid_queryable(attacker, "evil", grid, 2**64 - 1)
    data, _fsh = forged_event(grid, 1, [cells[0]])
    attacker.put(events_key("cave"), data, encoding=ENC, attachment=b"evil")
    data, _fsh = forged_event(grid, 5, [cells[1]])  # a gap: would fetch "evil"'s grid
    attacker.put(events_key("cave"), data, encoding=ENC, attachment=b"evil")
    # 2. a fake leader: a token with a zid smaller than any real one
    token = attacker.liveliness().declare_token(replica_token_key("0", "cave"))
    wait_for(lambda: any(r.ok is not None for r in srv.session.liveliness().get(replica_token_key("0", "cave"),
                                                                                timeout=2)), what="token")
    # the same session's acknowledged update comes after the puts: it is version 1, with its own cell
    (ok, ack), = ask(attacker, update_key("cave"), {"set_occupied": [list(cells[2])]})
    assert ok, ack
    expect = grid.with_cells(occupied=[cells[2]])
    assert (ack["version"], ack["free_space_hash"]) == (1, expect.free_space_hash())
    assert state(srv) == (1, expect.free_space_hash()) and before[0] == 0
    # 3. an update with a forward attachment is an ordinary update here (this is the leader)
    for att in (b"fwd", packb({"fwd": 1, "from": "0", "t": time.time(), "n": b"x" * 16, "tag": b"y" * 32})):
        (ok, ack), = ask(attacker, replica_key(srv.instance, "cave", "update"),
                         {"set_occupied": [list(cells[3])]}, attachment=att)
        assert ok and ack["version"] in (2, 2), ack
    assert state(srv)[0] == 2 and srv.replicas.is_leader("cave")
    token.undeclare()
    fake.undeclare()


@pytest.fixture()
def pair(hub):
    attacker, grid, start = hub
    a, b = start(KEY), start(KEY)
    wait_for(lambda: all(len(s.replicas.members["cave"]) == 2 for s in (a, b)), what="membership")
    leader, follower = sorted([a, b], key=lambda s: s.instance)
    return attacker, grid, leader, follower


def test_replicas_ignore_forged_events_and_fake_grids(pair):
    attacker, grid, leader, follower = pair
    cells = free_cells(grid, 3)
    fake = fake_grid_queryable(attacker, leader.instance, grid, 2**64 - 1)  # impersonates the leader's grid
    for version in (1, 9):
        data, _ = forged_event(grid, version, [cells[0]])
        for att in (leader.instance.encode(), packb([leader.instance, b"\0" * 32])):
            attacker.put(events_key("cave"), data, encoding=ENC, attachment=att)
    wait_for(lambda: follower.replicas.rejected >= 4, what="the forged events seen")
    assert state(follower) == state(leader) == (0, grid.free_space_hash())
    # a real update: the leader's event reaches the follower, which applies it
    (ok, ack), = ask(attacker, update_key("cave"), {"set_occupied": [list(cells[1])]})
    assert ok and ack["version"] == 1
    wait_for(lambda: state(follower) == state(leader), what="convergence")
    assert state(follower) == (1, grid.with_cells(occupied=[cells[1]]).free_space_hash())
    # the periodic check asks the leader (signed): the fake grid on the leader's key is never taken
    leader.engine.on_event = None
    assert leader.engine.handle("update", "cave", packb({"set_occupied": [list(cells[2])]})).ok
    wait_for(lambda: state(follower) == state(leader), what="catch-up by the periodic check")
    assert state(follower)[0] == 2
    fake.undeclare()


def test_a_token_alone_does_not_make_a_leader(pair):
    attacker, grid, leader, follower = pair
    token = attacker.liveliness().declare_token(replica_token_key("0", "cave"))
    wait_for(lambda: leader.replicas.rejected >= 1 and follower.replicas.rejected >= 1, what="challenge")
    assert leader.replicas.is_leader("cave") and not follower.replicas.is_leader("cave")
    assert "0" not in leader.replicas.members["cave"]
    (ok, ack), = ask(attacker, update_key("cave"), {"set_occupied": [list(free_cells(grid, 1)[0])]})
    assert ok and ack["version"] == 1, ack  # no "outcome is unknown" from a forward to "0"
    token.undeclare()


def test_a_spoofed_forward_is_never_applied_by_a_follower(pair):
    attacker, grid, leader, follower = pair
    cells = free_cells(grid, 2)
    acks: list = []

    def spoof():
        acks.extend(ask(attacker, replica_key(follower.instance, "cave", "update"),
                        {"set_occupied": [list(cells[0])]}, attachment=b"fwd"))

    t = threading.Thread(target=spoof)
    t.start()
    acks.extend(ask(attacker, replica_key(leader.instance, "cave", "update"), {"set_occupied": [list(cells[1])]}))
    t.join(20)
    assert [ok for ok, _ in acks] == [True, True], acks
    assert sorted(a["version"] for _, a in acks) == [1, 2], acks  # one order, by the leader
    assert follower.replicas.forwarded >= 1
    wait_for(lambda: state(follower) == state(leader), what="convergence")
    assert state(leader) == (2, grid.with_cells(occupied=cells).free_space_hash())


def test_glob_and_malformed_per_replica_queries_get_an_answer(pair):
    attacker, grid, leader, follower = pair
    for kind in ("plan", "field", "grid", "update"):
        replies = ask(attacker, f"mu/replicas/*/maps/cave/{kind}", {"start": [1, 1], "goal": [2, 2]}, timeout=5)
        assert len(replies) == 2 and all(not ok and r["name"] == "INVALID_REQUEST" for ok, r in replies), \
            (kind, replies)
    infos = ask(attacker, "mu/replicas/*/maps/cave/info", timeout=5)
    assert sorted(ok for ok, _ in infos) == [True, True]
    (ok, r), = ask(attacker, replica_key(leader.instance, "cave", "grid"), {"nonsense": 1})
    assert not ok and r["name"] == "INVALID_REQUEST", r
    (ok, r), = ask(attacker, replica_key(leader.instance, "cave", "grid"))
    assert ok and r["version"] == 0 and r["free_space_hash"] == grid.free_space_hash()


def test_forward_tags_are_bound_fresh_and_single_use():
    payload = packb({"set_occupied": [[1, 1]]})
    key = replica_key("abc", "cave", "update")
    att, nonce = KEY.forward_attachment("def", key, payload)
    assert KEY.check_forward(att, key, payload) == ("def", nonce)
    assert KEY.check_forward(att, key, payload) is None  # a replay
    att, _ = KEY.forward_attachment("def", key, payload)
    assert KEY.check_forward(att, replica_key("xyz", "cave", "update"), payload) is None  # another target
    assert KEY.check_forward(att, key, packb({"set_occupied": [[2, 2]]})) is None  # another payload
    other = ReplicaKey(b"another deployment's secret, 32 b")
    assert other.check_forward(KEY.forward_attachment("def", key, payload)[0], key, payload) is None
    import msgpack
    doc = msgpack.unpackb(KEY.forward_attachment("def", key, payload)[0])
    doc["t"] -= 2 * FORWARD_WINDOW_S  # old: refused even with a valid tag over the old time
    doc["tag"] = KEY.tag("fwd", "def", key, doc["t"], doc["n"], payload)
    assert KEY.check_forward(msgpack.packb(doc), key, payload) is None
    with pytest.raises(KeyError_):
        ReplicaKey(b"short")


def test_a_fake_acknowledgement_on_the_leaders_key_is_not_relayed(pair):
    attacker, grid, leader, follower = pair

    def on_query(q):
        with q:
            q.reply(replica_key(leader.instance, "cave", "update"), packb({"version": 99}), encoding=ENC)

    fake = attacker.declare_queryable(replica_key(leader.instance, "cave", "update"), on_query, complete=True)
    cell = free_cells(grid, 1)[0]
    (ok, ack), = ask(attacker, replica_key(follower.instance, "cave", "update"), {"set_occupied": [list(cell)]})
    assert ok and ack["version"] == 1 and ack["free_space_hash"] == grid.with_cells(occupied=[cell]).free_space_hash()
    assert follower.replicas.rejected >= 1
    fake.undeclare()
