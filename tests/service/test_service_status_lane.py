"""Status queries on a lane of their own (mu_service.server): a health check answers
while plans fill the request queue, and a flood of status queries fills only its lane."""

from __future__ import annotations

import json
import socket
import threading

import pytest
import zenoh

import mu_schemas as s
from mu_service.dispatch import Job
from mu_service.engine import Engine
from mu_service.server import STATUS_QUEUE, Server

from svc_helpers import reachable_pairs


def _conf(listen=(), connect=()) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("peer"))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return c


@pytest.fixture
def served(cave, cave_planner):
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{sk.getsockname()[1]}"
    engine = Engine(cache_mb=16)
    engine.add_map("cave", cave, planner=cave_planner)
    srv = Server(engine, _conf(listen=[ep]), workers=1, queue_size=1, replicas=False).start()
    client = zenoh.open(_conf(connect=[ep]))
    try:
        for _ in range(100):  # until the service's queryables reach the client
            if _ask(client, s.STATUS_KEY, timeout=1.0) is not None:
                break
        yield srv, client
    finally:
        client.close()
        srv.close()


def _ask(session, key, req=None, timeout=10.0):
    for reply in session.get(key, payload=None if req is None else s.packb(req), timeout=timeout):
        sample = reply.ok if reply.ok is not None else reply.err
        return reply.ok is not None, s.unpackb(sample.payload.to_bytes())
    return None


def _occupy(lane, fill: int) -> threading.Event:
    """Keep ``lane``'s one worker busy (until the returned gate is set) and queue ``fill`` jobs."""
    gate, taken = threading.Event(), threading.Event()

    def blocking(_resp):
        taken.set()
        gate.wait(30)

    assert lane.submit(Job("info", "cave", b"", blocking))
    assert taken.wait(10)
    for _ in range(fill):
        assert lane.submit(Job("info", "cave", b"", lambda _r: None))
    return gate


def test_status_answers_while_plans_fill_the_request_queue(served, cave, cave_planner):
    srv, client = served
    gate = _occupy(srv.dispatcher, fill=1)  # the worker busy, the queue (of 1) full
    try:
        (start, goal), = reachable_pairs(cave, cave_planner, 1, seed=41)
        ok, body = _ask(client, s.plan_key("cave"), {"start": list(start), "goal": list(goal)})
        assert not ok and body["name"] == "OVERLOADED" and "request queue is full" in body["message"]
        ok, body = _ask(client, s.STATUS_KEY)
        assert ok, body
        status = s.Status.model_validate(body)
        assert (status.queue.depth, status.queue.busy, status.queue.workers) == (1, 1, 1)
        assert status.requests["plan"]["OVERLOADED"] == 1
    finally:
        gate.set()


def test_a_full_status_lane_overloads_status_queries_only(served, cave, cave_planner):
    srv, client = served
    gate = _occupy(srv.status_lane, fill=STATUS_QUEUE)
    try:
        ok, body = _ask(client, s.STATUS_KEY)
        assert not ok and body["name"] == "OVERLOADED"
        assert f"status queue is full ({STATUS_QUEUE} queued)" in body["message"]
        (start, goal), = reachable_pairs(cave, cave_planner, 1, seed=42)
        ok, body = _ask(client, s.plan_key("cave"), {"start": list(start), "goal": list(goal)})
        assert ok and body["cells"][0] == list(start) and body["cells"][-1] == list(goal)
    finally:
        gate.set()
