"""The I/O-free half of both clients: request building and reply decoding.

Nothing here touches Zenoh.  Each public operation of the clients is first turned into
a :class:`Call` (key expression, msgpack payload, timeouts, whether a retry is safe,
and how to decode the answer).  The sync and async clients only move the bytes of a
:class:`Call` over Zenoh and hand one reply back to :meth:`Call.finish` (or call
:meth:`Call.no_reply` when none came), which returns the typed result or raises the
typed exception.

Which reply: the first successful one, as soon as it arrives; an error reply only when
the query ends without a success.  Where several instances serve different maps, one
that does not serve the map may answer UNKNOWN_MAP beside the plan of the one that does.
"""

from __future__ import annotations

import enum
import logging
import math
import operator
import threading
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, Callable, Generic, Iterable, Literal, Mapping, Sequence, TypeVar, Union

from pydantic import ValidationError

from mu_schemas import (
    MSGPACK_ENCODING,
    STATUS_KEY,
    DecodeError,
    ErrorCode,
    ErrorReply,
    FieldReply,
    FieldRequest,
    GridData,
    MapEvent,
    MapGrid,
    MapInfo,
    MapUpdate,
    PlanReply,
    PlanRequest,
    Rect,
    RequestId,
    Status,
    Timings,
    UpdateAck,
    ValidateReply,
    ValidateRequest,
    decode,
    encode,
    field_key,
    grid_key,
    info_key,
    limits,
    packb,
    plan_key,
    unpackb,
    update_key,
    validate_key,
)

from mu_schemas.fastpath import SimplePlan, pack_plan_request, plan_reply_fields, simple_plan_request

from .errors import (
    ClientClosed,
    InvalidRequest,
    NoService,
    PlanError,
    QueryTimeout,
    ZenohError,
    error_from_reply,
    known_code,
)

__all__ = [
    "DEFAULT_ENDPOINT",
    "DEFAULT_TIMEOUT",
    "ClientState",
    "Coords",
    "Plan",
    "PlanSpec",
    "Call",
    "BaseClient",
    "as_rect",
    "as_grid",
    "path_touches",
]

#: Where ``mu-service`` listens by default (its embedded Zenoh peer).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Default per-call timeout (seconds).
DEFAULT_TIMEOUT = 5.0
#: Extra Zenoh-side time beyond a request's service deadline, so that a late request is
#: answered TIMEOUT by the service rather than cut off by Zenoh: ``max(MIN, FRAC * t)``.
_MARGIN_MIN = 0.25
_MARGIN_FRAC = 0.1

Coords = Literal["cell", "world"]
XY = Union[Sequence[float], Sequence[int]]
T = TypeVar("T")


log = logging.getLogger("mu_client")


class ClientState(enum.Enum):
    """Lifecycle of a client: usable while OPEN; every call after close raises ClientClosed."""

    OPEN = "open"
    CLOSED = "closed"


@dataclass(frozen=True)
class Plan:
    """A planned path, as returned by ``plan()``.

    ``cells`` are ``(row, col)`` from start to goal; ``world`` the matching cell centres
    in metres and ``yaw`` the heading of each (radians, world frame: towards the next
    pose; the last one the goal yaw asked for, else the approach direction); ``poses``
    gives ``(x, y, yaw)`` triples.  With ``smooth``: ``smooth_world`` and
    ``smooth_yaw``.  ``length``, ``d_min`` and ``d_avg`` are in cells (``*_m`` in
    metres).  ``latency_ms`` is the round trip measured by the client.  ``version`` is
    the map version the path is valid in (the newest when the service answered);
    ``field_version`` the version of the field it climbed (None from older services).
    """

    map: str
    version: int
    cells: tuple[tuple[int, int], ...]
    world: tuple[tuple[float, float], ...]
    start: tuple[int, int]
    goal: tuple[int, int]
    n_steps: int
    length: float
    d_min: float
    d_avg: float
    resolution: float
    cache_hit: bool
    timings: Timings
    id: RequestId | None = None
    latency_ms: float = 0.0
    yaw: tuple[float, ...] = ()
    smooth_world: tuple[tuple[float, float], ...] | None = None
    smooth_yaw: tuple[float, ...] | None = None
    robot_radius: float = 0.0
    stencil: str = "uniform"
    field_version: int | None = None

    @property
    def poses(self) -> tuple[tuple[float, float, float], ...]:
        """``(x, y, yaw)`` of every pose, start to goal."""
        return tuple((x, y, t) for (x, y), t in zip(self.world, self.yaw))

    @classmethod
    def from_reply(cls, reply: PlanReply, latency_ms: float = 0.0) -> "Plan":
        reply = reply.unpacked()  # a packed reply's path fields as arrays
        return cls(
            map=reply.map, version=reply.version,
            cells=tuple(reply.cells),  # validated: (int, int) tuples
            world=tuple(reply.world),
            start=(int(reply.start[0]), int(reply.start[1])),
            goal=(int(reply.goal[0]), int(reply.goal[1])),
            n_steps=reply.n_steps, length=reply.length, d_min=reply.d_min, d_avg=reply.d_avg,
            resolution=reply.resolution, cache_hit=reply.cache_hit, timings=reply.timings,
            id=reply.id, latency_ms=latency_ms, yaw=tuple(reply.yaw),
            smooth_world=None if reply.smooth_world is None else tuple(reply.smooth_world),
            smooth_yaw=None if reply.smooth_yaw is None else tuple(reply.smooth_yaw),
            robot_radius=reply.robot_radius, stencil=reply.stencil, field_version=reply.field_version,
        )

    @property
    def length_m(self) -> float:
        return self.length * self.resolution

    @property
    def d_min_m(self) -> float:
        return self.d_min * self.resolution

    @property
    def d_avg_m(self) -> float:
        return self.d_avg * self.resolution

    @cached_property
    def cell_set(self) -> frozenset[tuple[int, int]]:
        return frozenset(self.cells)

    def touches(self, cells: Iterable[Sequence[int]] = (),
                bbox: Sequence[int] | None = None) -> bool:
        """True when the path visits any of ``cells`` or lies partly in ``bbox``
        (``[r0, c0, r1, c1]`` inclusive)."""
        return path_touches(self.cells, self.cell_set, cells, bbox)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON-friendly), as ``mu-plan --json`` prints it."""
        return {
            "map": self.map, "map_version": self.version, "field_version": self.field_version, "id": self.id,
            "cells": [list(c) for c in self.cells], "world": [list(p) for p in self.world],
            "yaw": list(self.yaw),
            "smooth_world": None if self.smooth_world is None else [list(p) for p in self.smooth_world],
            "smooth_yaw": None if self.smooth_yaw is None else list(self.smooth_yaw),
            "robot_radius": self.robot_radius, "stencil": self.stencil,
            "start": list(self.start), "goal": list(self.goal),
            "metrics": {"n_steps": self.n_steps, "length": self.length, "length_m": self.length_m,
                        "d_min": self.d_min, "d_min_m": self.d_min_m, "d_avg": self.d_avg,
                        "d_avg_m": self.d_avg_m},
            "resolution": self.resolution, "cache_hit": self.cache_hit,
            "timings_ms": {"queued": self.timings.queued_ms, "solve": self.timings.solve_ms,
                           "total": self.timings.total_ms, "round_trip": self.latency_ms},
        }


def path_touches(path: Sequence[tuple[int, int]], path_set: frozenset[tuple[int, int]] | set[tuple[int, int]],
                 cells: Iterable[Sequence[int]] = (), bbox: Sequence[int] | None = None) -> bool:
    for cell in cells:
        if (int(cell[0]), int(cell[1])) in path_set:
            return True
    if bbox is not None:
        r0, c0, r1, c1 = (int(v) for v in bbox)
        for r, c in path:
            if r0 <= r <= r1 and c0 <= c <= c1:
                return True
    return False


@dataclass(frozen=True)
class PlanSpec:
    """One request of ``plan_many``: the arguments of ``plan()``."""

    map: str
    start: XY
    goal: XY | None = None
    goals: Sequence[XY] | None = None
    coords: Coords = "cell"
    min_version: int | None = None
    id: RequestId | None = None
    robot_radius: float | None = None
    robot: str | None = None
    tolerance: float | None = None
    smooth: bool = False
    stencil: str = "uniform"
    goal_yaw: float | None = None
    fresh: bool = False


def _int_like(v: Any) -> Any:
    try:
        return operator.index(v)  # int, numpy integers
    except TypeError:
        return v  # left for validation to reject


def _xy(value: Any, coords: str) -> tuple[Any, Any]:
    if len(value) != 2:
        raise ValueError(f"expected a pair, got {value!r}")
    if coords == "cell":
        return (_int_like(value[0]), _int_like(value[1]))
    return (float(value[0]), float(value[1]))


def as_rect(value: Rect | Mapping[str, Any] | Sequence[Any], occupied: bool | None = None) -> Rect:
    """A :class:`Rect` from a Rect, a dict (``cost`` makes a cost rectangle), or
    ``(r0, c0, r1, c1[, occupied])``."""
    if isinstance(value, Rect):
        rect = value
    elif isinstance(value, Mapping):
        rect = Rect.model_validate(dict(value))
    else:
        seq = list(value)
        if len(seq) not in (4, 5):
            raise ValueError(f"a rect is (r0, c0, r1, c1[, occupied]), got {value!r}")
        rect = Rect(r0=int(seq[0]), c0=int(seq[1]), r1=int(seq[2]), c1=int(seq[3]),
                    occupied=bool(seq[4]) if len(seq) == 5 else True)
    if occupied is not None and rect.sets_occupied != occupied:
        rect = rect.model_copy(update={"occupied": occupied, "cost": None})
    return rect


def as_grid(value: Any, cost: Any = None) -> GridData:
    """A :class:`GridData` from a GridData or a 2-D array-like (nonzero = occupied),
    with ``cost`` (a 2-D array of Nav2 costs 0-255 of the same shape) as its cost layer.

    Grids too large for the update payload limit as one byte per cell are sent as
    bits (``encoding="bits"``)."""
    import numpy as np

    if isinstance(value, GridData):
        grid = value
    else:
        arr = np.asarray(value)
        if arr.ndim != 2:
            raise ValueError(f"a grid must be 2-D, got shape {arr.shape}")
        h, w = int(arr.shape[0]), int(arr.shape[1])
        if h * w * (2 if cost is not None else 1) + 1024 > limits.MAX_UPDATE_PAYLOAD_BYTES:
            grid = GridData(height=h, width=w, data=np.packbits(arr != 0, axis=None).tobytes(), encoding="bits")
        else:
            grid = GridData(height=h, width=w, data=(arr != 0).astype(np.uint8).tobytes())
    if cost is not None:
        c = np.asarray(cost)
        if c.shape != (grid.height, grid.width):
            raise ValueError(f"cost layer of shape {c.shape} for a {grid.height}x{grid.width} grid")
        if not np.issubdtype(c.dtype, np.integer) or (c.size and (c.min() < 0 or c.max() > 255)):
            raise ValueError("cost layer values must be integers 0..255 (Nav2 costmap units)")
        grid = grid.model_copy(update={"cost": c.astype(np.uint8).tobytes()})
    return grid


def _simple_plan(start: Any, goal: Any, rid: Any, deadline_ms: float, min_version: Any,
                 goal_yaw: Any = None) -> SimplePlan | None:
    """The values of a cell request of the simple form (packed by pack_plan_request
    into the bytes of ``encode(PlanRequest(...))``), else None (then the model
    validates it and reports what is wrong)."""
    try:
        if len(start) != 2 or len(goal) != 2:
            return None
        obj = {"start": [_int_like(start[0]), _int_like(start[1])],
               "goal": [_int_like(goal[0]), _int_like(goal[1])],
               "id": rid, "deadline_ms": deadline_ms, "min_version": min_version}
        if goal_yaw is not None:
            obj["goal_yaw"] = goal_yaw
    except (TypeError, IndexError, KeyError):
        return None
    return simple_plan_request(obj)


def _invalid(exc: Exception, what: str) -> InvalidRequest:
    if isinstance(exc, ValidationError):
        parts = []
        for err in exc.errors(include_url=False, include_input=False)[:5]:
            loc = ".".join(str(p) for p in err.get("loc", ())) or "(message)"
            parts.append(f"{loc}: {err.get('msg', 'invalid')}")
        text = "; ".join(parts)
    else:
        text = str(exc)
    return InvalidRequest(f"invalid {what} (client-side check): {text}")


@dataclass
class Call(Generic[T]):
    """One query, ready to send: what, where, how long, how to decode the answer."""

    kind: str
    key: str
    payload: bytes
    #: Zenoh-side timeout (s): the service deadline plus a margin.
    zenoh_timeout: float
    #: Total time budget (s) including waiting for a service to appear.
    budget: float
    #: True when sending it twice is harmless (plans, info, status, fields).
    idempotent: bool
    decoder: Callable[[bytes, float], T]
    encoding: str = MSGPACK_ENCODING
    extra: dict[str, Any] = field(default_factory=dict)

    def finish(self, ok: bool, payload: bytes, latency_ms: float) -> T:
        """Decode the first reply; raises the typed error of an error reply."""
        if ok:
            try:
                return self.decoder(payload, latency_ms)
            except DecodeError as exc:
                raise ZenohError(f"undecodable {self.kind} reply on {self.key}: {exc}", key=self.key) from None
        raise decode_error_reply(payload, self.key)

    def no_reply(self, elapsed: float, *, matched: bool | None = None) -> Exception:
        """The exception for a query that ended with no reply after ``elapsed`` seconds."""
        if elapsed >= self.zenoh_timeout * 0.95:
            return QueryTimeout(f"no reply to the {self.kind} query on {self.key} within "
                                f"{self.zenoh_timeout:.3g} s", key=self.key)
        sent = bool(matched)
        return NoService(f"no mu-service answers {self.key} (none running or reachable"
                         f"{', or it went away mid-query' if sent else ''})", key=self.key, sent=sent)


def decode_error_reply(payload: bytes, key: str | None = None) -> Exception:
    """The exception of an error reply: typed PlanError, or a transport error."""
    if payload == b"Timeout":  # Zenoh's own error reply when a query times out
        return QueryTimeout(f"the query on {key} timed out in Zenoh", key=key)
    try:
        return error_from_reply(decode(ErrorReply, payload))
    except DecodeError:
        pass
    try:  # a code this client does not know yet: keep what we can
        obj = unpackb(payload)
        if isinstance(obj, dict) and isinstance(obj.get("code"), int):
            code = obj["code"]
            err = PlanError(str(obj.get("message", "")), details=obj.get("details") or {})
            member = known_code(code)
            err.code = ErrorCode.UNKNOWN if member is None else member
            if member is None:
                err.details.setdefault("wire_code", code)
            return err
    except DecodeError:
        pass
    return ZenohError(f"error reply on {key} that is not an ErrorReply: {payload[:200]!r}", key=key)


def _decode_plan(data: bytes, latency_ms: float) -> Plan:
    """The Plan of a PlanReply payload.

    A reply of the service's plain form (see :func:`mu_schemas.fastpath.plan_reply_fields`)
    is checked by hand; anything else goes through the PlanReply model.  Both give
    equal Plans (tests/client/test_client_fastpath.py).
    """
    try:
        obj = unpackb(data)  # the limits of decode(PlanReply, data)
    except DecodeError:
        obj = None  # the model path raises the same error
    if obj is not None:
        f = plan_reply_fields(obj)
        if f is not None:
            return Plan(
                map=f["map"], version=f["version"], cells=tuple(f["cells"]), world=tuple(f["world"]),
                start=f["start"], goal=f["goal"], n_steps=f["n_steps"], length=f["length"],
                d_min=f["d_min"], d_avg=f["d_avg"], resolution=f["resolution"], cache_hit=f["cache_hit"],
                timings=Timings.model_construct(**f["timings"]), id=f["id"], latency_ms=latency_ms,
                yaw=tuple(f["yaw"]), robot_radius=f["robot_radius"], stencil=f["stencil"],
                field_version=f["field_version"],
            )
    return Plan.from_reply(decode(PlanReply, data), latency_ms)


def _decoder(model: type[Any], max_bytes: int = limits.MAX_UPDATE_PAYLOAD_BYTES) -> Callable[[bytes, float], Any]:
    def dec(data: bytes, _latency_ms: float) -> Any:
        return decode(model, data, max_bytes=max_bytes)
    return dec


class BaseClient:
    """State, defaults and the builders of every :class:`Call`; shared by both clients."""

    def __init__(self, *, timeout: float = DEFAULT_TIMEOUT, wait: bool = True) -> None:
        if not (timeout > 0 and math.isfinite(timeout)):
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
        self.timeout = float(timeout)
        #: When True, a call made while no service is up waits for one (within its timeout).
        self.wait = bool(wait)
        #: When True (the default), plans ask for the packed path (``PlanRequest.packed``):
        #: the same :class:`Plan`, decoded about five times faster for a long path.  A
        #: service that predates ``packed`` refuses it: the plan is sent again without it,
        #: and this turns False (see :meth:`_unpacked_retry`).
        self.packed_paths = True
        self._state = ClientState.OPEN
        self._state_lock = threading.Lock()

    # ------------------------------------------------------------- state
    @property
    def state(self) -> ClientState:
        return self._state

    def _check_open(self) -> None:
        if self._state is not ClientState.OPEN:
            raise ClientClosed(f"{type(self).__name__} is closed")

    def _mark_closed(self) -> bool:
        """Switch to CLOSED; True the first time (the caller then releases resources)."""
        with self._state_lock:
            if self._state is ClientState.CLOSED:
                return False
            self._state = ClientState.CLOSED
            return True

    def _timeouts(self, timeout: float | None) -> tuple[float, float]:
        t = self.timeout if timeout is None else float(timeout)
        if not (t > 0 and math.isfinite(t)):
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
        return t, t + max(_MARGIN_MIN, _MARGIN_FRAC * t)

    # ------------------------------------------------------------ builders
    def _unpacked_retry(self, call: Call[T], exc: BaseException) -> Call[T] | None:
        """The same plan without ``packed`` when ``exc`` is a service's refusal of it (a
        service that predates the field answers INVALID_REQUEST naming it); the client
        then stops asking for packed paths.  None for every other error.

        The request's bytes are those of its model with ``packed`` last (the encoding
        of :func:`mu_schemas.encode` and :func:`mu_schemas.fastpath.pack_plan_request`),
        so dropping that entry gives the bytes of the same request without it."""
        if call.kind != "plan" or not isinstance(exc, InvalidRequest) or "packed" not in str(exc) \
                or "client-side" in str(exc):
            return None
        try:
            obj = unpackb(call.payload)
        except DecodeError:
            return None
        if type(obj) is not dict or obj.pop("packed", None) is not True:
            return None
        if self.packed_paths:
            self.packed_paths = False
            log.warning("the service at %s refuses packed paths (it predates them): asking for arrays from now on",
                        call.key)
        return replace(call, payload=packb(obj))

    def _plan_call(self, map: str, start: XY, goal: XY | None = None, *, goals: Sequence[XY] | None = None,
                   coords: Coords = "cell", timeout: float | None = None, min_version: int | None = None,
                   id: RequestId | None = None, robot_radius: float | None = None, robot: str | None = None,
                   tolerance: float | None = None, smooth: bool = False, stencil: str = "uniform",
                   goal_yaw: float | None = None, fresh: bool = False) -> Call[Plan]:
        packed = self.packed_paths
        self._check_open()
        t, zt = self._timeouts(timeout)
        deadline_ms = min(t * 1e3, limits.MAX_DEADLINE_MS)
        plain = (robot_radius is None and robot is None and tolerance is None and smooth is False
                 and stencil == "uniform" and fresh is False)
        if coords == "cell" and goals is None and goal is not None and plain:
            # the common request: packed without the model when it is valid as is
            simple = _simple_plan(start, goal, id, deadline_ms, min_version, goal_yaw)
            if simple is not None:
                try:
                    key = plan_key(map)
                except ValueError as exc:
                    raise _invalid(exc, "plan request") from None
                payload = pack_plan_request(simple.start, simple.goal, id=simple.id,
                                            deadline_ms=simple.deadline_ms, min_version=simple.min_version,
                                            goal_yaw=simple.goal_yaw, packed=packed)
                return Call("plan", key, payload, zt, t, True, _decode_plan)
        try:
            key = plan_key(map)
            req = PlanRequest(
                start=_xy(start, coords),
                goal=None if goal is None else _xy(goal, coords),
                goals=None if goals is None else [_xy(g, coords) for g in goals],
                coords=coords, id=id, min_version=min_version, deadline_ms=deadline_ms,
                robot_radius=robot_radius, robot=robot, tolerance=tolerance, smooth=smooth,
                stencil=stencil, goal_yaw=goal_yaw, fresh=fresh, packed=packed,  # type: ignore[arg-type]
            )
        except (ValidationError, ValueError, TypeError, IndexError) as exc:
            raise _invalid(exc, "plan request") from None
        return Call("plan", key, encode(req), zt, t, True, _decode_plan)

    def _spec_call(self, spec: PlanSpec | PlanRequest | Mapping[str, Any] | Sequence[Any],
                   timeout: float | None) -> Call[Plan]:
        if isinstance(spec, (PlanSpec, PlanRequest)):
            if spec.map is None:
                raise InvalidRequest("a PlanRequest given to plan_many must name its map")
            return self._plan_call(spec.map, spec.start, spec.goal, goals=spec.goals, coords=spec.coords,
                                   timeout=timeout, min_version=spec.min_version, id=spec.id,
                                   robot_radius=spec.robot_radius, robot=spec.robot, tolerance=spec.tolerance,
                                   smooth=spec.smooth, stencil=spec.stencil, goal_yaw=spec.goal_yaw,
                                   fresh=spec.fresh)
        if isinstance(spec, Mapping):
            kw = dict(spec)
            return self._plan_call(timeout=kw.pop("timeout", timeout), **kw)
        seq = list(spec)
        if len(seq) != 3:
            raise InvalidRequest(f"a plan_many request is a PlanSpec, a PlanRequest, a dict, or "
                                 f"(map, start, goal); got {spec!r}")
        return self._plan_call(seq[0], seq[1], seq[2], timeout=timeout)

    def _info_call(self, map: str, timeout: float | None) -> Call[MapInfo]:
        self._check_open()
        t, _ = self._timeouts(timeout)
        try:
            key = info_key(map)
        except ValueError as exc:
            raise _invalid(exc, "map name") from None
        return Call("info", key, b"", t, t, True, _decoder(MapInfo))

    def _grid_call(self, map: str, timeout: float | None) -> Call[MapGrid]:
        self._check_open()
        t, _ = self._timeouts(timeout)
        try:
            key = grid_key(map)
        except ValueError as exc:
            raise _invalid(exc, "map name") from None
        return Call("grid", key, b"", t, t, True, _decoder(MapGrid))

    def _status_call(self, timeout: float | None) -> Call[Status]:
        self._check_open()
        t, _ = self._timeouts(timeout)
        return Call("status", STATUS_KEY, b"", t, t, True, _decoder(Status))

    def _field_call(self, map: str, goal: XY | None, *, goals: Sequence[XY] | None, coords: Coords,
                    downsample: int, format: Literal["f32", "png"], timeout: float | None) -> Call[FieldReply]:
        self._check_open()
        t, zt = self._timeouts(timeout)
        try:
            key = field_key(map)
            req = FieldRequest(goal=None if goal is None else _xy(goal, coords),
                               goals=None if goals is None else [_xy(g, coords) for g in goals],
                               coords=coords, downsample=downsample, format=format,
                               deadline_ms=min(t * 1e3, limits.MAX_DEADLINE_MS))
        except (ValidationError, ValueError, TypeError, IndexError) as exc:
            raise _invalid(exc, "field request") from None
        return Call("field", key, encode(req), zt, t, True, _decoder(FieldReply))

    def _validate_call(self, map: "str | Plan", path: Iterable[Sequence[Any]] | None = None, *,
                       coords: Coords = "cell", version: int | None = None, max_cost: int = 254,
                       consider_unknown_as_obstacle: bool | None = None, robot_radius: float | None = None,
                       robot: str | None = None, timeout: float | None = None,
                       id: RequestId | None = None) -> Call[ValidateReply]:
        self._check_open()
        t, zt = self._timeouts(timeout)
        if isinstance(map, Plan):  # a plan: its map, cells (or world points) and version
            plan = map
            map = plan.map
            if path is None:
                path = plan.world if coords == "world" else plan.cells
            if version is None:
                version = plan.version
        if path is None:
            raise InvalidRequest("validate needs a path (or a Plan)")
        try:
            key = validate_key(map)
            req = ValidateRequest(path=[_xy(p, coords) for p in path], coords=coords, version=version,
                                  max_cost=max_cost, consider_unknown_as_obstacle=consider_unknown_as_obstacle,
                                  robot_radius=robot_radius, robot=robot, id=id,
                                  deadline_ms=min(t * 1e3, limits.MAX_DEADLINE_MS))
        except (ValidationError, ValueError, TypeError, IndexError) as exc:
            raise _invalid(exc, "validate request") from None
        payload = encode(req)
        if len(payload) > limits.MAX_VALIDATE_PAYLOAD_BYTES:
            raise InvalidRequest(f"validate payload of {len(payload)} bytes exceeds the limit of "
                                 f"{limits.MAX_VALIDATE_PAYLOAD_BYTES} bytes")
        return Call("validate", key, payload, zt, t, True,
                    _decoder(ValidateReply, limits.MAX_VALIDATE_PAYLOAD_BYTES))

    def _update_message(self, map: str, *, set_occupied: Iterable[Sequence[int]] = (),
                        set_free: Iterable[Sequence[int]] = (), rects: Iterable[Any] = (),
                        grid: Any = None, base_version: int | None = None,
                        id: RequestId | None = None, set_cost: Iterable[Sequence[int]] = (),
                        cost: Any = None) -> tuple[str, bytes]:
        self._check_open()
        try:
            key = update_key(map)
            if cost is not None and grid is None:
                raise ValueError("cost replaces the cost layer together with grid; give both")
            upd = MapUpdate(
                map=map, id=id, base_version=base_version,
                set_occupied=[(int(c[0]), int(c[1])) for c in set_occupied],
                set_free=[(int(c[0]), int(c[1])) for c in set_free],
                rects=[as_rect(r) for r in rects],
                grid=None if grid is None else as_grid(grid, cost),
                set_cost=[(_int_like(c[0]), _int_like(c[1]), _int_like(c[2])) for c in set_cost],
            )
        except (ValidationError, ValueError, TypeError, IndexError) as exc:
            raise _invalid(exc, "map update") from None
        payload = encode(upd)
        if len(payload) > limits.MAX_UPDATE_PAYLOAD_BYTES:
            raise InvalidRequest(f"update payload of {len(payload)} bytes exceeds the limit of "
                                 f"{limits.MAX_UPDATE_PAYLOAD_BYTES} bytes")
        return key, payload

    def _update_call(self, map: str, *, timeout: float | None, **kw: Any) -> Call[UpdateAck]:
        key, payload = self._update_message(map, **kw)
        t, _ = self._timeouts(timeout)
        return Call("update", key, payload, t, t, False, _decoder(UpdateAck))

    def _raw_call(self, key: str, payload: bytes, timeout: float | None) -> Call[bytes]:
        self._check_open()
        t, _ = self._timeouts(timeout)
        return Call("raw", key, bytes(payload), t, t, False, lambda data, _lat: data)


def decode_event(data: bytes) -> MapEvent:
    """Decode a MapEvent publication (raises mu_schemas.DecodeError)."""
    return decode(MapEvent, data, max_bytes=limits.MAX_UPDATE_PAYLOAD_BYTES)
