"""The service's two layouts of queryables, with real services on loopback.

Alone on the network, an instance serves each kind with one queryable for every map.
Once another instance is up, it switches to one complete queryable per map beside the
catch-all (UNKNOWN_MAP), so that Zenoh's best-matching routing sends a map's queries to
the instance that serves it, and to it only.
"""

from __future__ import annotations

import time

import msgpack
import pytest

import mu_schemas as s

from svc_helpers import ROOT

PLAN = msgpack.packb({"start": [16, 38], "goal": [28, 32]})


def answers(session, key, payload=PLAN):
    out = []
    for r in session.get(key, payload=payload, timeout=5.0):
        out.append("ok" if r.ok is not None else msgpack.unpackb(r.err.payload.to_bytes())["name"])
    return sorted(out)


def settle(session, key, want, timeout=30.0):
    """The answers to ``key`` once they are ``want`` (or the last ones at the deadline)."""
    deadline = time.monotonic() + timeout
    while True:
        got = answers(session, key)
        if got == want or time.monotonic() > deadline:
            return got
        time.sleep(0.1)


@pytest.fixture
def two_instances(fresh_hub):
    a = fresh_hub.service([str(ROOT / "maps" / "cave.png")])
    # alone: one queryable per kind answers both the map and unknown names
    assert answers(fresh_hub.session, s.plan_key("cave")) == ["ok"]
    assert answers(fresh_hub.session, s.plan_key("atlantis")) == ["UNKNOWN_MAP"]
    b = fresh_hub.service([str(ROOT / "maps" / "scattered.png")])
    yield fresh_hub, a, b
    b.stop()
    a.stop()


def test_the_first_instance_switches_when_a_second_comes(two_instances):
    hub, a, b = two_instances
    # had the first instance kept its one queryable per kind (incomplete), the second
    # one's catch-all would answer UNKNOWN_MAP beside each of its plans
    assert settle(hub.session, s.plan_key("cave"), ["ok"]) == ["ok"]
    assert settle(hub.session, s.plan_key("scattered"), ["ok"]) == ["ok"]
    for _ in range(20):  # and it stays so
        assert answers(hub.session, s.plan_key("cave")) == ["ok"]
        assert answers(hub.session, s.plan_key("scattered")) == ["ok"]
    # a map nobody serves: each instance says so
    assert answers(hub.session, s.plan_key("atlantis")) == ["UNKNOWN_MAP", "UNKNOWN_MAP"]
    infos = [s.unpackb(r.ok.payload.to_bytes())["name"]
             for r in hub.session.get("mu/maps/*/info", timeout=5.0) if r.ok is not None]
    assert sorted(infos) == ["cave", "scattered"]


def test_alone_an_instance_answers_glob_info_once_per_map(fresh_hub):
    svc = fresh_hub.service([str(ROOT / "maps" / "cave.png"), f"other={ROOT / 'maps' / 'cave.png'}"])
    try:
        replies = list(fresh_hub.session.get("mu/maps/*/info", timeout=5.0))
        assert sorted(str(r.ok.key_expr) for r in replies) == [s.info_key("cave"), s.info_key("other")]
        assert sorted(s.unpackb(r.ok.payload.to_bytes())["name"] for r in replies) == ["cave", "other"]
        err = [r for r in fresh_hub.session.get("mu/maps/*/plan", payload=PLAN, timeout=5.0)]
        assert len(err) == 1 and s.unpackb(err[0].err.payload.to_bytes())["name"] == "INVALID_REQUEST"
        # the message names the map segment that is the glob, not the whole key
        assert "map name '*' in the key" in s.unpackb(err[0].err.payload.to_bytes())["message"]
    finally:
        svc.stop()
