"""The blocking client, :class:`PlannerClient`."""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any, Callable, Iterable, Literal, Mapping, Sequence, TypeVar

import zenoh

from mu_schemas import FieldReply, MapEvent, MapGrid, MapInfo, PlanRequest, RequestId, Status, UpdateAck, ValidateReply
from mu_schemas.keys import map_glob

from ._base import (
    DEFAULT_TIMEOUT,
    XY,
    BaseClient,
    Call,
    ClientState,
    Coords,
    Plan,
    PlanSpec,
    decode_event,
)
from ._transport import Presence, close_quietly, open_session, reply_bytes
from .errors import MuError, NoService, ZenohError
from .replicas import BALANCED_KINDS, ReplicaSet, newest_per_map, retryable, route

__all__ = ["PlannerClient", "Watch"]


log = logging.getLogger("mu_client")
T = TypeVar("T")


class Watch:
    """A subscription made by ``watch()``; ``close()`` (or leaving ``with``) ends it."""

    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._undeclare: Callable[[], None] | None = undeclare

    def close(self) -> None:
        fn, self._undeclare = self._undeclare, None
        if fn is not None:
            try:
                fn()
            except Exception:
                pass

    @property
    def closed(self) -> bool:
        return self._undeclare is None

    def __enter__(self) -> "Watch":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Pending:
    """The first reply of one callback-handled query (for plan_many)."""

    __slots__ = ("result", "done", "t0", "t1")

    def __init__(self) -> None:
        self.result: tuple[bool, bytes] | None = None
        self.done = threading.Event()
        self.t0 = time.perf_counter()
        self.t1 = 0.0

    def on_reply(self, reply: zenoh.Reply) -> None:
        if self.result is None:
            self.t1 = time.perf_counter()
            self.result = reply_bytes(reply)

    def on_done(self) -> None:
        if self.result is None:
            self.t1 = time.perf_counter()
        self.done.set()


class PlannerClient(BaseClient):
    """Blocking client of mu-service; thread-safe; a context manager.

    ``PlannerClient()`` connects to the service's default endpoint
    (``tcp/127.0.0.1:7447``); ``PlannerClient("tcp/host:7447")`` or
    ``PlannerClient(["tcp/a:7447", "tcp/b:7447"])`` to others;
    ``PlannerClient(config="zenoh.json5")`` uses a Zenoh config file; and
    ``PlannerClient(session=s)`` shares an existing session (which it then does not
    close).  ``timeout`` is the default per-call timeout in seconds.  With ``wait``
    (default), a call made while no service is up waits for one within its timeout
    instead of failing at once with :class:`NoService`.

    With ``balance=True``, plan, info and field queries of a map go to one of its
    replicas (``mu/replicas/{zid}/maps/{map}/...``, discovered from liveliness tokens)
    with the fewest outstanding queries of this client; a replica that fails a query
    (no reply, a Zenoh error, OVERLOADED or UNKNOWN) is retried once on another
    replica.  Without any known replica, or when both attempts fail, the call goes to
    the shared key as without balancing.  Updates always use the shared keys.
    """

    def __init__(self, connect: str | Sequence[str] | None = None, *,
                 config: str | os.PathLike[str] | zenoh.Config | None = None,
                 session: zenoh.Session | None = None, timeout: float = DEFAULT_TIMEOUT,
                 wait: bool = True, mode: str | None = None, balance: bool = False) -> None:
        super().__init__(timeout=timeout, wait=wait)
        self._session, self._owned = open_session(connect, config, session, mode)
        try:
            self._presence = Presence(self._session)
        except Exception:
            if self._owned:
                close_quietly(self._session)
            raise
        self._watches: set[Watch] = set()
        self._watch_lock = threading.Lock()
        #: the replicas of each map, when balancing (None otherwise)
        self.replica_set: ReplicaSet | None = None
        if balance:
            try:
                self.replica_set = ReplicaSet(self._session)
            except Exception:
                self._presence.close()
                if self._owned:
                    close_quietly(self._session)
                raise

    # ------------------------------------------------------------ lifecycle
    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session (shared by every call of this client)."""
        self._check_open()
        return self._session

    def close(self) -> None:
        """Undeclare everything and close the session if this client opened it."""
        if not self._mark_closed():
            return
        with self._watch_lock:
            watches = list(self._watches)
            self._watches.clear()
        for w in watches:
            w.close()
        if self.replica_set is not None:
            self.replica_set.close()
        self._presence.close()
        if self._owned:
            close_quietly(self._session)

    def __enter__(self) -> "PlannerClient":
        self._check_open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ transport
    def _get(self, call: Call[T]) -> tuple[tuple[bool, bytes] | None, float]:
        t0 = time.perf_counter()
        first: tuple[bool, bytes] | None = None
        t1 = 0.0
        try:
            replies = self._session.get(call.key, payload=call.payload, encoding=call.encoding,
                                        timeout=call.zenoh_timeout)
            for reply in replies:  # the first success ends it, else the first error (see _base)
                got = reply_bytes(reply)
                if got[0] or first is None:
                    t1 = time.perf_counter()
                    first = got
                if got[0]:
                    break
        except zenoh.ZError as exc:
            raise ZenohError(f"Zenoh failed on {call.key}: {exc}", key=call.key) from None
        return first, ((t1 if first is not None else time.perf_counter()) - t0)

    def _execute(self, call: Call[T]) -> T:
        try:
            return self._execute_once(call)
        except MuError as exc:
            retry = self._unpacked_retry(call, exc)
            if retry is None:
                raise
            return self._execute_once(retry)  # a service that predates packed paths

    def _execute_once(self, call: Call[T]) -> T:
        self._check_open()
        if self.replica_set is not None and call.kind in BALANCED_KINDS:
            result = self._execute_balanced(self.replica_set, call)
            if result:
                return result[0]
        deadline = time.monotonic() + call.budget
        while True:
            if not call.idempotent and not self._presence.matching(call.key):
                # not idempotent: send only once something can receive it, and only once
                if not self.wait or not self._presence.wait_sync(call.key, max(0.0, deadline - time.monotonic())):
                    raise NoService(f"no mu-service answers {call.key}", key=call.key, sent=False)
            first, elapsed = self._get(call)
            if first is not None:
                return call.finish(first[0], first[1], elapsed * 1e3)
            # an empty answer: no queryable matched, or the service went away mid-query
            sent = (not call.idempotent) or self._presence.matching(call.key)
            err = call.no_reply(elapsed, matched=sent)
            if not (isinstance(err, NoService) and self.wait and call.idempotent
                    and self._state is ClientState.OPEN):
                raise err
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self._presence.wait_sync(call.key, remaining):
                raise err

    def _execute_balanced(self, rs: ReplicaSet, call: Call[T]) -> list[T]:
        """Send ``call`` to a replica, and once more to another on failure.

        ``[result]``, or raises the replica's (non-retryable) error; ``[]`` when no
        replica is known or both attempts failed."""
        tried: list[str] = []
        for _attempt in range(2):
            rcall, zid = route(rs, call, tried)
            if zid is None:
                break
            tried.append(zid)
            failed = True
            try:
                first, elapsed = self._get(rcall)
                if first is not None:
                    try:
                        out = rcall.finish(first[0], first[1], elapsed * 1e3)
                        failed = False
                        return [out]
                    except MuError as exc:
                        if not retryable(exc):
                            failed = False
                            raise
            except ZenohError:
                pass
            finally:
                rs.done(zid, failed=failed)
        return []

    def replicas(self, map: str) -> list[str]:
        """The zids of the live replicas of ``map`` (needs ``balance=True``)."""
        self._check_open()
        if self.replica_set is None:
            raise ValueError("replicas() needs PlannerClient(..., balance=True)")
        return self.replica_set.replicas(map)

    def replica_status(self, instance: str, *, timeout: float | None = None) -> Status:
        """The Status of one service instance (``mu/replicas/{instance}/status``)."""
        from dataclasses import replace

        from mu_schemas.keys import replica_status_key

        call = self._status_call(timeout)
        return self._execute(replace(call, key=replica_status_key(instance), kind="replica status"))

    # ------------------------------------------------------------ services
    def wait_for_service(self, timeout: float = 10.0, *, map: str | None = None) -> list[str]:
        """Block until a service instance is alive (liveliness token) and a queryable
        matches its status key (or ``map``'s plan key); returns the live instance ids.
        Raises :class:`NoService` after ``timeout`` seconds."""
        self._check_open()
        from mu_schemas import STATUS_KEY, plan_key

        key = STATUS_KEY if map is None else plan_key(map)
        if not self._presence.wait_sync(key, timeout):
            raise NoService(f"no mu-service came up within {timeout:g} s", key=key, sent=False)
        return self._presence.instances()

    def services(self) -> list[str]:
        """Ids of the service instances currently alive."""
        self._check_open()
        return self._presence.instances()

    def watch_services(self, callback: Callable[[str, bool], None]) -> Watch:
        """Call ``callback(instance, alive)`` when a service instance appears or goes away
        (on a Zenoh thread: keep it short)."""
        self._check_open()
        return self._track(Watch(self._presence.on_service(callback)))

    # ------------------------------------------------------------ planning
    def plan(self, map: str, start: XY, goal: XY | None = None, *, goals: Sequence[XY] | None = None,
             coords: Coords = "cell", timeout: float | None = None, min_version: int | None = None,
             id: RequestId | None = None, robot_radius: float | None = None, robot: str | None = None,
             tolerance: float | None = None, smooth: bool = False, stencil: str = "uniform",
             goal_yaw: float | None = None, fresh: bool = False) -> Plan:
        """Plan from ``start`` to ``goal`` (or the nearest of ``goals``) on ``map``.

        ``coords="world"`` takes ``[x, y]`` metres instead of ``[row, col]`` cells.
        ``min_version`` refuses (StaleVersion) a map older than that version.
        ``robot_radius`` (metres) or ``robot`` (a profile of the service) inflate the
        obstacles; ``tolerance`` (metres) replaces a blocked goal by the nearest free
        cell; ``smooth`` adds a smooth path; ``stencil`` picks the event weights;
        ``goal_yaw`` (radians) is the last pose's heading (see :class:`Plan`).  The path
        is free in the map's newest version (``plan.version``); it may climb the field
        of an older one (``plan.field_version``) unless ``fresh``, which waits for the
        newest version's field.
        """
        return self._execute(self._plan_call(map, start, goal, goals=goals, coords=coords, timeout=timeout,
                                             min_version=min_version, id=id, robot_radius=robot_radius,
                                             robot=robot, tolerance=tolerance, smooth=smooth, stencil=stencil,
                                             goal_yaw=goal_yaw, fresh=fresh))

    def plan_many(self, requests: Iterable[PlanSpec | PlanRequest | Mapping[str, Any] | Sequence[Any]], *,
                  timeout: float | None = None, return_exceptions: bool = False) -> list[Any]:
        """Send every request at once over the one session and wait for all of them.

        Items are :class:`PlanSpec`, ``PlanRequest`` (with ``map``), dicts of ``plan()``
        keyword arguments, or ``(map, start, goal)``.  Returns the plans in order; with
        ``return_exceptions`` a failed request gives its :class:`MuError` in its place,
        else the first failure is raised after all have finished.
        """
        calls = [self._spec_call(r, timeout) for r in requests]
        pendings: list[_Pending | None] = []
        rs = self.replica_set
        routed: list[str | None] = []
        for call in calls:
            pending = _Pending()
            zid: str | None = None
            rcall = call
            if rs is not None:
                rcall, zid = route(rs, call, ())
            routed.append(zid)
            try:
                self._session.get(rcall.key, zenoh.handlers.Callback(pending.on_reply, pending.on_done,
                                                                     indirect=False),
                                  payload=rcall.payload, encoding=rcall.encoding, timeout=rcall.zenoh_timeout)
                pendings.append(pending)
            except zenoh.ZError:
                pendings.append(None)
        out: list[Any] = []
        for call, p, zid in zip(calls, pendings, routed):
            try:
                if p is None or not p.done.wait(call.zenoh_timeout + 1.0) or p.result is None:
                    if rs is not None and zid is not None:
                        rs.done(zid, failed=True)
                        zid = None
                    # no reply (e.g. no service yet): fall back to the blocking path
                    out.append(self._execute(call))
                else:
                    try:
                        out.append(call.finish(p.result[0], p.result[1], (p.t1 - p.t0) * 1e3))
                    except MuError as exc:
                        retry = self._unpacked_retry(call, exc)
                        if retry is not None:  # a service that predates packed paths
                            out.append(self._execute(retry))
                            continue
                        if rs is None or zid is None or not retryable(exc):
                            raise
                        rs.done(zid, failed=True)
                        zid = None
                        out.append(self._execute(call))  # once more, on another replica
                    finally:
                        if rs is not None and zid is not None:
                            rs.done(zid)
            except MuError as exc:
                if not return_exceptions:
                    raise
                out.append(exc)
        return out

    def map_info(self, map: str, *, timeout: float | None = None) -> MapInfo:
        """Size, resolution, origin, version and free-space hash of ``map``."""
        return self._execute(self._info_call(map, timeout))

    def map_grid(self, map: str, *, timeout: float | None = None) -> MapGrid:
        """The occupancy grid of ``map`` at its newest version (``mu_client.grid_array``
        gives the numpy array)."""
        return self._execute(self._grid_call(map, timeout))

    def maps(self, *, timeout: float | None = None) -> list[MapInfo]:
        """MapInfo of every served map (an info query on ``mu/maps/*/info``)."""
        self._check_open()
        call = self._info_call("x", timeout)
        out: list[MapInfo] = []
        try:
            for reply in self._session.get(map_glob("info"), timeout=call.zenoh_timeout):
                ok, data = reply_bytes(reply)
                if ok:
                    out.append(call.finish(True, data, 0.0))
        except zenoh.ZError as exc:
            raise ZenohError(f"Zenoh failed: {exc}") from None
        return newest_per_map(out)

    def status(self, *, timeout: float | None = None) -> Status:
        """The service's status (uptime, maps, cache, queue, counters, latency)."""
        return self._execute(self._status_call(timeout))

    def field(self, map: str, goal: XY | None = None, *, goals: Sequence[XY] | None = None,
              coords: Coords = "cell", downsample: int = 1, format: Literal["f32", "png"] = "f32",
              timeout: float | None = None) -> FieldReply:
        """The log-mu field of a goal (f32 grid or PNG); see :func:`mu_client.field_array`."""
        return self._execute(self._field_call(map, goal, goals=goals, coords=coords, downsample=downsample,
                                              format=format, timeout=timeout))

    def validate(self, map: "str | Plan", path: Iterable[Sequence[Any]] | None = None, *,
                 coords: Coords = "cell", version: int | None = None, max_cost: int = 254,
                 consider_unknown_as_obstacle: bool | None = None, robot_radius: float | None = None,
                 robot: str | None = None, timeout: float | None = None,
                 id: RequestId | None = None) -> ValidateReply:
        """Is ``path`` still valid on the map's newest version (Nav2's ``IsPathValid``)?

        ``map`` is a map name with ``path`` (cells, or world points with
        ``coords="world"``), or a :class:`Plan` (its map, cells and version).  A pose is
        invalid when its cell is outside the map, blocked, within ``robot_radius`` (or
        the ``robot`` profile's) of an obstacle, of cost ``>= max_cost``, or unknown while
        unknown cells count as obstacles (``consider_unknown_as_obstacle``: True, False,
        or None: as the map plans them); or when the step to it breaks the map's corner
        rule.  Returns a :class:`mu_schemas.ValidateReply` (``valid``,
        ``invalid_indices``, ``max_cost`` met, ``reason``, ``changed_since``)."""
        return self._execute(self._validate_call(map, path, coords=coords, version=version, max_cost=max_cost,
                                                 consider_unknown_as_obstacle=consider_unknown_as_obstacle,
                                                 robot_radius=robot_radius, robot=robot, timeout=timeout, id=id))

    # ------------------------------------------------------------- updates
    def update_map(self, map: str, *, set_occupied: Iterable[Sequence[int]] = (),
                   set_free: Iterable[Sequence[int]] = (), rects: Iterable[Any] = (), grid: Any = None,
                   base_version: int | None = None, id: RequestId | None = None,
                   set_cost: Iterable[Sequence[int]] = (), cost: Any = None,
                   timeout: float | None = None) -> UpdateAck:
        """Apply an update and wait for its acknowledgement (the new ``version``; by
        default sent once the version is factorized, so plans climb it at once).

        ``rects`` are :class:`mu_schemas.Rect`, ``(r0, c0, r1, c1[, occupied])`` or
        ``{"r0": .., "c0": .., "r1": .., "c1": .., "cost": C}`` (a cost rectangle);
        ``set_cost`` are ``(row, col, cost)`` triples (Nav2 units: 253/254, and 255
        unless unknown cells are free, block the cell; no cost frees one: set_free does);
        ``grid`` replaces the whole grid (2-D array, nonzero = occupied), and with
        it ``cost`` the cost layer (2-D uint8 array).  With
        ``base_version`` it applies only if the map is at that version (else
        :class:`StaleVersion`).  An update is never re-sent once it may have arrived:
        a :class:`TransportError` with ``sent=True`` means its outcome is unknown.
        """
        return self._execute(self._update_call(map, timeout=timeout, set_occupied=set_occupied,
                                               set_free=set_free, rects=rects, grid=grid,
                                               base_version=base_version, id=id, set_cost=set_cost,
                                               cost=cost))

    def publish_update(self, map: str, *, set_occupied: Iterable[Sequence[int]] = (),
                       set_free: Iterable[Sequence[int]] = (), rects: Iterable[Any] = (), grid: Any = None,
                       base_version: int | None = None, id: RequestId | None = None,
                       set_cost: Iterable[Sequence[int]] = (), cost: Any = None) -> None:
        """Publish an update, fire-and-forget (no acknowledgement, no error report)."""
        key, payload = self._update_message(map, set_occupied=set_occupied, set_free=set_free, rects=rects,
                                            grid=grid, base_version=base_version, id=id, set_cost=set_cost,
                                            cost=cost)
        from mu_schemas import MSGPACK_ENCODING

        try:
            self._session.put(key, payload, encoding=MSGPACK_ENCODING)
        except zenoh.ZError as exc:
            raise ZenohError(f"Zenoh failed to publish on {key}: {exc}", key=key) from None

    def watch(self, map: str, callback: Callable[[MapEvent], None]) -> Watch:
        """Call ``callback(event)`` for each new version of ``map`` (a :class:`MapEvent`
        with the cells that became occupied/free).  Runs on a Zenoh callback thread,
        one event at a time, in order."""
        self._check_open()
        from mu_schemas import events_key

        key = events_key(map)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                event = decode_event(sample.payload.to_bytes())
            except Exception as exc:
                log.warning("undecodable event on %s: %s", key, exc)
                return
            try:
                callback(event)
            except Exception:
                log.exception("watch callback for %s failed", key)

        try:
            sub = self._session.declare_subscriber(key, zenoh.handlers.Callback(on_sample))
        except zenoh.ZError as exc:
            raise ZenohError(f"cannot subscribe to {key}: {exc}", key=key) from None
        return self._track(Watch(lambda: close_quietly(sub)))

    def query_raw(self, key: str, payload: bytes = b"", *, timeout: float | None = None) -> bytes:
        """Send raw payload bytes to any key; the first OK reply's bytes, or the typed
        error of an error reply.  (For protocol tests and tools.)"""
        return self._execute(self._raw_call(key, payload, timeout))

    # -------------------------------------------------------------- helpers
    def _track(self, watch: Watch) -> Watch:
        inner = watch._undeclare

        def undeclare() -> None:
            with self._watch_lock:
                self._watches.discard(watch)
            if inner is not None:
                inner()

        watch._undeclare = undeclare
        with self._watch_lock:
            self._watches.add(watch)
        return watch

