"""Every field the service sends is one its reply model knows.

Replies ignore unknown fields (mu_schemas.Reply: a client keeps reading a newer
service), so a misspelt key in what the service builds would pass any decode: this test
is that check.  A real engine answers each kind of query (plans on the fast path and
the model path, an error, status after plans and an update, info, field, grid,
validate, the update's acknowledgement and its event); every key of every answer, nested
ones included, must be a field of its model."""

from __future__ import annotations

import typing

import numpy as np
from pydantic import BaseModel

import mu_schemas as s
from mu_service.engine import Engine


def _models(annotation: typing.Any) -> list[type[BaseModel]]:
    """The pydantic models inside an annotation (Optional, list, Union, Annotated...)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out += _models(arg)
    return out


def unknown_keys(model: type[BaseModel], obj: dict, where: str = "") -> list[str]:
    out = []
    for key, value in obj.items():
        field = model.model_fields.get(key)
        if field is None:
            out.append(where + key)
            continue
        for sub in _models(field.annotation):
            for item in value if isinstance(value, list) else [value]:
                if isinstance(item, dict):
                    out += unknown_keys(sub, item, f"{where}{key}.")
    return out


def test_unknown_keys_finds_a_misspelt_key_at_any_depth():
    assert unknown_keys(s.Status, {"uptime_s": 1.0, "cache": {"hits": 1, "hitz": 2}, "mapz": []}) == \
        ["cache.hitz", "mapz"]
    assert unknown_keys(s.Status, {"maps": [{"name": "a", "memory": {"bytez": 1}}]}) == ["maps.memory.bytez"]


def test_every_key_the_service_sends_is_a_field_of_its_model(cave, cave_planner):
    e = Engine(cache_mb=16, refresh_cpu=0.0, ack_wait_ms=0.0)
    e.add_map("cave", cave, planner=cave_planner)
    events: list[bytes] = []
    e.on_event = lambda _name, data: events.append(data)
    try:
        free = [tuple(int(v) for v in c) for c in np.argwhere(~np.asarray(cave.occupied))]
        blocked = [int(v) for v in np.argwhere(np.asarray(cave.occupied))[0]]
        start, goal = free[0], free[-1]
        plan = s.packb({"start": list(start), "goal": list(goal)})
        sent: list[tuple[type[BaseModel], bytes]] = []

        def answer(model, kind, payload=b"", **kw):
            resp = e.handle(kind, None if kind == "status" else "cave", payload, **kw)
            assert resp is not None and resp.ok, s.unpackb(resp.payload) if resp is not None else None
            sent.append((model, resp.payload))
            return resp

        answer(s.PlanReply, "plan", plan)  # the model path (solves the field)
        answer(s.PlanReply, "plan", plan, cached_only=True)  # the fast path, hand-packed
        answer(s.PlanReply, "plan", s.packb({"start": list(start), "goal": list(goal), "packed": True}),
               cached_only=True)
        answer(s.PlanReply, "plan", s.packb({"start": list(start), "goal": list(goal), "smooth": True}))
        err = e.handle("plan", "cave", s.packb({"start": blocked, "goal": list(goal)}))
        assert not err.ok
        sent.append((s.ErrorReply, err.payload))
        answer(s.ValidateReply, "validate", s.packb({"path": [list(start), list(free[1])]}))
        answer(s.MapInfo, "info")
        answer(s.FieldReply, "field", s.packb({"goal": list(goal), "downsample": 4}))
        answer(s.MapGrid, "grid")
        answer(s.UpdateAck, "update", s.packb({"set_occupied": [list(free[len(free) // 2])]}))
        e.maps["cave"].wait_ready(1, __import__("time").monotonic() + 60)
        answer(s.PlanReply, "plan", plan)
        answer(s.Status, "status")
        assert events
        sent += [(s.MapEvent, ev) for ev in events]
        for model, payload in sent:
            assert unknown_keys(model, s.unpackb(payload)) == [], model.__name__
            s.decode(model, payload, max_bytes=1 << 26)  # and it decodes
    finally:
        e.close()
