"""Hand-written fast paths for the most common messages, proven equal to the models.

The pydantic models in :mod:`mu_schemas.messages` stay the single source of truth.
These helpers only recognise the *simple, valid* form of a message and return
``None`` for anything else, so a caller falls back to the model for every unusual
or invalid payload (and gets the model's error, unchanged):

* :func:`simple_plan_request`: a decoded ``PlanRequest`` map of the common form
  (cell coordinates, one goal, no footprint, tolerance, smoothing or stencil
  options; a goal yaw is fine) -> :class:`SimplePlan`; whenever it returns a value,
  ``PlanRequest.model_validate(obj)`` accepts ``obj`` with exactly these values
  (tested with hypothesis on generated and mutated payloads).
* :func:`pack_plan_request`: the msgpack bytes of such a request, byte for byte
  what ``encode(PlanRequest(...))`` gives.
* :func:`plan_reply_fields`: a decoded ``PlanReply`` map of the form the service
  sends for a plan without options, checked field by field as the model would,
  or ``None`` (then validate with the model).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import msgpack  # type: ignore[import-untyped]

from .limits import MAX_DEADLINE_MS, MAX_ID_LENGTH
from .messages import PACKED_CELL, PACKED_POINT, PACKED_YAW, PROTOCOL_VERSION

__all__ = ["SimplePlan", "simple_plan_request", "pack_plan_request", "plan_reply_fields"]

_BIG = 2**63

#: keys a simple PlanRequest may carry (each optional key only with its default value)
_PLAN_KEYS = frozenset({
    "protocol", "map", "start", "goal", "goals", "coords", "robot_radius", "robot", "tolerance",
    "stencil", "id", "deadline_ms", "min_version", "smooth", "goal_yaw", "fresh", "packed",
})


class SimplePlan(NamedTuple):
    """The values of a simple PlanRequest, as the model would hold them."""

    map: str | None
    start: tuple[int, int]
    goal: tuple[int, int]
    id: int | str | None
    deadline_ms: float | None
    min_version: int | None
    goal_yaw: float | None = None
    packed: bool = False


def _cell(v: Any) -> tuple[int, int] | None:
    if type(v) is not list or len(v) != 2:
        return None
    a, b = v
    if type(a) is not int or type(b) is not int or not (-_BIG <= a <= _BIG) or not (-_BIG <= b <= _BIG):
        return None
    return (a, b)


def simple_plan_request(obj: Any) -> SimplePlan | None:
    """:class:`SimplePlan` of a decoded PlanRequest payload of the simple form, else None.

    The simple form: only PlanRequest keys; ``protocol`` (if present) is the int
    :data:`PROTOCOL_VERSION`; ``start`` and ``goal`` are lists of two ints of at most
    2**63 in magnitude; ``map`` None or a str; ``id`` None, an int msgpack can carry
    (-2**63 <= id < 2**64) or a str of at most MAX_ID_LENGTH characters; ``deadline_ms`` None or a finite int/float in
    (0, MAX_DEADLINE_MS]; ``min_version`` None or an int >= 0; ``goal_yaw`` None or a
    finite int/float (within 2**63 for an int); ``goals``, ``robot``,
    ``robot_radius`` and ``tolerance`` absent or None; ``coords`` absent or "cell";
    ``stencil`` absent or "uniform"; ``smooth`` and ``fresh`` absent or False.
    """
    if type(obj) is not dict or not _PLAN_KEYS.issuperset(obj):
        return None
    get = obj.get
    p = get("protocol", PROTOCOL_VERSION)
    if type(p) is not int or p != PROTOCOL_VERSION:
        return None
    start = _cell(get("start"))
    goal = _cell(get("goal"))
    if start is None or goal is None:
        return None
    if (get("goals") is not None or get("robot") is not None or get("robot_radius") is not None
            or get("tolerance") is not None):
        return None
    coords = get("coords", "cell")
    if type(coords) is not str or coords != "cell":
        return None
    stencil = get("stencil", "uniform")
    if type(stencil) is not str or stencil != "uniform":
        return None
    if get("smooth", False) is not False or get("fresh", False) is not False:
        return None
    packed = get("packed", False)
    if type(packed) is not bool:
        return None
    name = get("map")
    if name is not None and type(name) is not str:
        return None
    rid = get("id")
    if rid is not None:
        t = type(rid)
        # ints only within msgpack's range, so that a reply can carry the id back
        if not ((t is int and -_BIG <= rid < 2 * _BIG) or (t is str and len(rid) <= MAX_ID_LENGTH)):
            return None
    dl = get("deadline_ms")
    if dl is not None:
        t = type(dl)
        if t is int:
            if not (0 < dl <= MAX_DEADLINE_MS):
                return None
            dl = float(dl)
        elif t is float:
            if not (math.isfinite(dl) and 0.0 < dl <= MAX_DEADLINE_MS):
                return None
        else:
            return None
    mv = get("min_version")
    if mv is not None and (type(mv) is not int or mv < 0):
        return None
    gy = get("goal_yaw")
    if gy is not None:
        t = type(gy)
        if t is int:
            if not -_BIG <= gy <= _BIG:
                return None
            gy = float(gy)
        elif t is not float or not math.isfinite(gy):
            return None
    return SimplePlan(name, start, goal, rid, dl, mv, gy, packed)


def pack_plan_request(start: tuple[int, int], goal: tuple[int, int], *, id: int | str | None = None,
                      deadline_ms: float | None = None, min_version: int | None = None,
                      goal_yaw: float | None = None, packed: bool = False) -> bytes:
    """``encode(PlanRequest(start=start, goal=goal, id=id, deadline_ms=deadline_ms,
    min_version=min_version, goal_yaw=goal_yaw, packed=packed))`` for int cells, built
    without the model (same bytes).

    The caller guarantees the arguments are valid for the model (see
    :func:`simple_plan_request`); the field order is the model's (``fresh`` and
    ``packed``, when False, are left out, as the model's serializer leaves them out).
    """
    obj: dict[str, Any] = {
        "protocol": PROTOCOL_VERSION, "goal": goal, "goals": None, "coords": "cell",
        "robot_radius": None, "robot": None, "tolerance": None, "stencil": "uniform", "map": None,
        "start": start, "id": id, "deadline_ms": deadline_ms, "min_version": min_version,
        "smooth": False, "goal_yaw": goal_yaw,
    }
    if packed:
        obj["packed"] = True
    out = msgpack.packb(obj, use_bin_type=True)
    assert isinstance(out, bytes)
    return out


#: keys of a PlanReply as the service sends it, in its order
_REPLY_KEYS = ("protocol", "map", "id", "version", "field_version", "cells", "world", "start", "goal", "n_steps",
               "length", "d_min", "d_avg", "resolution", "cache_hit", "timings", "robot_radius", "smooth_world",
               "stencil", "yaw", "smooth_yaw")
_TIMING_KEYS = frozenset({"queued_ms", "solve_ms", "total_ms"})


def _num(v: Any) -> bool:
    """A value a pydantic ``float`` field accepts unchanged in value: int or float, not bool."""
    t = type(v)
    return t is float or (t is int and -_BIG <= v <= _BIG)


def plan_reply_fields(obj: Any) -> dict[str, Any] | None:
    """The fields of a decoded PlanReply map of the service's plain form, else None.

    The plain form has exactly the service's keys with ``smooth_world`` and
    ``smooth_yaw`` None, finite yaws and ``field_version`` an int; every
    field has the type the model requires (cells and world points as lists of pairs,
    or, packed, ``cells``, ``world`` and ``yaw`` binaries of matching sizes).
    Returned values are converted as the model converts them: cells to int tuples,
    world points to float tuples, numbers to float where the model has float fields.
    """
    if type(obj) is not dict or len(obj) != len(_REPLY_KEYS):
        return None
    try:
        vals = [obj[k] for k in _REPLY_KEYS]
    except KeyError:
        return None
    (protocol, name, rid, version, field_version, cells, world, start, goal, n_steps, length, d_min, d_avg,
     resolution, cache_hit, timings, robot_radius, smooth_world, stencil, yaw, smooth_yaw) = vals
    if type(protocol) is not int or protocol != PROTOCOL_VERSION or type(name) is not str:
        return None
    if rid is not None and not (type(rid) is int or (type(rid) is str and len(rid) <= MAX_ID_LENGTH)):
        return None
    # pydantic's lax int accepts int-valued floats too; only plain ints are taken here
    if type(version) is not int or type(n_steps) is not int or type(cache_hit) is not bool:
        return None
    if type(field_version) is not int:
        return None  # None (an older service) and anything unusual: the model decides
    if type(stencil) is not str or smooth_world is not None or smooth_yaw is not None:
        return None
    packed = type(cells) is bytes
    if packed:  # the request's packed: binaries of little-endian numbers, checked by their sizes
        if type(world) is not bytes or type(yaw) is not bytes:
            return None
        n, rest = divmod(len(cells), PACKED_CELL.size)
        if rest or len(world) != n * PACKED_POINT.size or len(yaw) != n * PACKED_YAW.size:
            return None
        tyaw = [v for (v,) in PACKED_YAW.iter_unpack(yaw)]
        if not all(map(math.isfinite, tyaw)):
            return None
    else:
        if type(yaw) is not list:
            return None
        tyaw = []
        for v in yaw:
            if not _num(v) or not math.isfinite(v):
                return None
            tyaw.append(float(v))
    if not (_num(length) and _num(d_min) and _num(d_avg) and _num(resolution) and _num(robot_radius)):
        return None
    if not all(map(math.isfinite, (length, d_min, d_avg, resolution, robot_radius))):
        return None  # the model accepts inf/nan floats; keep the rare case on the model path
    if type(timings) is not dict or len(timings) != 3 or not _TIMING_KEYS.issuperset(timings):
        return None
    if not all(_num(v) for v in timings.values()):
        return None
    s, g = _cell(start), _cell(goal)
    if s is None or g is None:
        return None
    if packed:
        tcells: list[tuple[int, int]] = list(PACKED_CELL.iter_unpack(cells))
        tworld: list[tuple[float, float]] = list(PACKED_POINT.iter_unpack(world))
    else:
        if type(cells) is not list or type(world) is not list:
            return None
        tcells = []
        for c in cells:
            t = _cell(c)
            if t is None:
                return None
            tcells.append(t)
        tworld = []
        for p in world:
            if type(p) is not list or len(p) != 2:
                return None
            x, y = p
            if not (_num(x) and _num(y)):
                return None
            tworld.append((float(x), float(y)))
    return {
        "protocol": protocol, "map": name, "id": rid, "version": version, "field_version": field_version,
        "cells": tcells, "world": tworld,
        "start": s, "goal": g, "n_steps": n_steps, "length": float(length), "d_min": float(d_min),
        "d_avg": float(d_avg), "resolution": float(resolution), "cache_hit": cache_hit,
        "timings": {k: float(timings[k]) for k in ("queued_ms", "solve_ms", "total_ms")},
        "robot_radius": float(robot_radius), "smooth_world": None, "stencil": stencil,
        "yaw": tyaw, "smooth_yaw": None,
    }
