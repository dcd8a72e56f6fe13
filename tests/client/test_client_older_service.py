"""A service that predates packed paths (``PlanRequest.packed``) refuses them with
INVALID_REQUEST naming the field; the client then asks for arrays, once per client,
and every call still gets its plan (plan, plan_many, both twins).

The older service is a real Zenoh queryable on loopback that answers as such a service
does: the error bytes the service builds for an unknown field, or the array reply."""

from __future__ import annotations

import asyncio
import threading

import pytest
import zenoh

import mu_schemas as s
from mu_client import AsyncPlannerClient, InvalidRequest, PlannerClient
from mu_schemas import ErrorCode
from mu_service.responses import error_bytes

from client_helpers import listening_peer

REFUSAL = "invalid PlanRequest: packed: Extra inputs are not permitted"


def _reply(start, goal):
    cells = [list(start), list(goal)]
    return s.packb({
        "protocol": 1, "map": "old", "id": None, "version": 0, "field_version": 0,
        "cells": cells, "world": [[0.5, 0.5], [1.5, 1.5]], "start": list(start), "goal": list(goal),
        "n_steps": 1, "length": 1.4142135623730951, "d_min": 1.0, "d_avg": 1.0, "resolution": 1.0,
        "cache_hit": True, "timings": {"queued_ms": 0.0, "solve_ms": 0.0, "total_ms": 0.0},
        "robot_radius": 0.0, "smooth_world": None, "stencil": "uniform", "yaw": [0.7853981633974483, 0.0],
        "smooth_yaw": None,
    })


class OlderService:
    """``mu/maps/old/plan`` as a service before ``packed``: refuses it, else answers arrays."""

    def __init__(self) -> None:
        self.session, self.endpoint = listening_peer()
        self.refused = 0
        self.answered = 0
        self.lock = threading.Lock()
        self.qabl = self.session.declare_queryable("mu/maps/old/plan", self.on_query)

    def on_query(self, query: zenoh.Query) -> None:
        with query:
            req = s.unpackb(query.payload.to_bytes())
            with self.lock:
                if "packed" in req:
                    self.refused += 1
                    query.reply_err(error_bytes(ErrorCode.INVALID_REQUEST, REFUSAL, map_name="old"))
                    return
                self.answered += 1
            query.reply(query.key_expr, _reply(req["start"], req["goal"]))

    def close(self) -> None:
        self.qabl.undeclare()
        self.session.close()


@pytest.fixture
def older():
    svc = OlderService()
    yield svc
    svc.close()


def test_the_sync_client_falls_back_to_arrays_once(older):
    with PlannerClient(older.endpoint) as c:
        assert c.packed_paths
        p = c.plan("old", (1, 2), (3, 4))
        assert p.cells == ((1, 2), (3, 4)) and p.world == ((0.5, 0.5), (1.5, 1.5))
        assert not c.packed_paths and older.refused == 1
        many = c.plan_many([("old", (1, 2), (3, 4)), ("old", (5, 6), (7, 8))])
        assert [m.goal for m in many] == [(3, 4), (7, 8)]
        assert older.refused == 1 and older.answered == 3  # arrays from then on


def test_plan_many_falls_back_per_request(older):
    with PlannerClient(older.endpoint) as c:
        many = c.plan_many([("old", (1, 2), (3, 4)), ("old", (5, 6), (7, 8))])
        assert [m.goal for m in many] == [(3, 4), (7, 8)]
        assert not c.packed_paths and older.refused == 2 and older.answered == 2


def test_the_async_client_falls_back_to_arrays_once(older):
    async def run():
        async with AsyncPlannerClient(older.endpoint) as c:
            p = await c.plan("old", (1, 2), (3, 4))
            q = await c.plan("old", (5, 6), (7, 8))
            many = await c.plan_many([("old", (1, 2), (3, 4))])
            return c.packed_paths, p, q, many

    packed, p, q, many = asyncio.run(run())
    assert not packed and p.goal == (3, 4) and q.goal == (7, 8) and many[0].goal == (3, 4)
    assert older.refused == 1 and older.answered == 3


def test_other_invalid_requests_are_not_retried(older):
    """Only the refusal that names ``packed`` is retried: any other INVALID_REQUEST is
    the caller's, raised as before, and the client keeps asking for packed paths."""
    def other(query: zenoh.Query) -> None:
        with query:
            query.reply_err(error_bytes(ErrorCode.INVALID_REQUEST, "invalid PlanRequest: start: bad", map_name="old"))

    older.qabl.undeclare()
    older.qabl = older.session.declare_queryable("mu/maps/old/plan", other)
    with PlannerClient(older.endpoint) as c:
        with pytest.raises(InvalidRequest, match="start: bad"):
            c.plan("old", (1, 2), (3, 4))
        assert c.packed_paths


@pytest.mark.parametrize("kw", [{}, {"smooth": True, "robot_radius": 0.1}, {"goal_yaw": 0.5, "min_version": 3, "id": "x"},
                                {"goals": [(3, 4), (5, 6)], "goal": None}])
def test_the_retried_request_is_the_array_request_byte_for_byte(kw):
    """The retry drops ``packed`` from the request's bytes: exactly what the client sends
    with ``packed_paths`` False (the simple form and the model's)."""
    from mu_client._base import BaseClient

    c = BaseClient()
    goal = kw.pop("goal", (3, 4))
    call = c._plan_call("old", (1, 2), goal, **kw)
    assert s.unpackb(call.payload)["packed"] is True
    retry = c._unpacked_retry(call, InvalidRequest(REFUSAL))
    assert retry is not None and not c.packed_paths
    assert retry.payload == c._plan_call("old", (1, 2), goal, **kw).payload and retry.key == call.key
    assert c._unpacked_retry(retry, InvalidRequest(REFUSAL)) is None  # nothing left to drop
