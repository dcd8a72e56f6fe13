"""The asyncio client, :class:`AsyncPlannerClient`.

zenoh-python has no asyncio API.  Each query is sent with a callback handler that runs
on a Zenoh thread; that callback only copies the reply's bytes and hands them to the
event loop with ``loop.call_soon_threadsafe``, which resolves the awaiting future.
Nothing blocks the loop and no executor thread is used per call.
"""

from __future__ import annotations

import asyncio
import collections
import inspect
import logging
import os
import threading
import time
import weakref
from typing import Any, AsyncIterator, Awaitable, Callable, Iterable, Literal, Mapping, Sequence, TypeVar

import zenoh

from mu_schemas import (
    MSGPACK_ENCODING,
    STATUS_KEY,
    FieldReply,
    MapEvent,
    MapGrid,
    MapInfo,
    PlanRequest,
    RequestId,
    Status,
    UpdateAck,
    ValidateReply,
    events_key,
    plan_key,
)

from mu_schemas.keys import map_glob

from ._base import DEFAULT_TIMEOUT, XY, BaseClient, Call, ClientState, Coords, Plan, PlanSpec, decode_event
from ._transport import Presence, close_quietly, open_session, reply_bytes
from .errors import ClientClosed, MuError, NoService, ZenohError
from .replicas import BALANCED_KINDS, ReplicaSet, newest_per_map, retryable, route

__all__ = ["AsyncPlannerClient", "AsyncWatch"]

log = logging.getLogger("mu_client")
T = TypeVar("T")

_Result = tuple[tuple[bool, bytes] | None, float]


class _Inbox:
    """Hands results from Zenoh threads to one event loop in batches.

    ``post`` appends to a deque and wakes the loop (``call_soon_threadsafe``, one
    write to its self-pipe) only when no drain is pending, so a burst of replies
    costs one wake-up instead of one per reply.
    """

    __slots__ = ("loop", "items", "lock", "scheduled", "__weakref__")

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        #: weak, so that the inbox (a value of ``_inboxes``) does not keep its loop alive
        self.loop = weakref.ref(loop)
        self.items: collections.deque[tuple[Callable[[Any], None], Any]] = collections.deque()
        self.lock = threading.Lock()
        self.scheduled = False

    def post(self, fn: Callable[[Any], None], value: Any) -> None:  # any thread
        with self.lock:
            self.items.append((fn, value))
            if self.scheduled:
                return
            self.scheduled = True
        loop = self.loop()
        try:
            if loop is None:
                raise RuntimeError("the event loop is gone")
            loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop is closed; nobody is waiting any more
            with self.lock:
                self.items.clear()
                self.scheduled = False

    def _drain(self) -> None:  # on the loop
        while True:
            with self.lock:
                if not self.items:
                    self.scheduled = False
                    return
                batch = list(self.items)
                self.items.clear()
            for fn, value in batch:
                try:
                    fn(value)
                except Exception:  # pragma: no cover - _Query._resolve does not raise
                    log.exception("delivering a reply failed")


_inboxes: "weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, _Inbox]" = weakref.WeakKeyDictionary()
_inboxes_lock = threading.Lock()


def _inbox(loop: asyncio.AbstractEventLoop) -> _Inbox:
    box = _inboxes.get(loop)
    if box is None:
        with _inboxes_lock:
            box = _inboxes.get(loop)
            if box is None:
                box = _inboxes[loop] = _Inbox(loop)
    return box


class _Query:
    """Bridges one Zenoh query's callbacks to an asyncio future.

    The first successful reply resolves it at once; an error reply resolves it only
    when Zenoh ends the query without a successful one (see :mod:`mu_client._base`)."""

    __slots__ = ("inbox", "future", "t0", "got", "error")

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.inbox = _inbox(loop)
        self.future: asyncio.Future[_Result] = loop.create_future()
        self.t0 = time.perf_counter()
        self.got = False
        self.error: _Result | None = None

    def _resolve(self, value: _Result) -> None:
        if not self.future.done():
            self.future.set_result(value)

    def _post(self, value: _Result) -> None:
        self.inbox.post(self._resolve, value)

    def on_reply(self, reply: zenoh.Reply) -> None:  # Zenoh thread
        if self.got:
            return
        got = reply_bytes(reply)
        if got[0]:
            self.got = True
            self._post((got, time.perf_counter() - self.t0))
        elif self.error is None:
            self.error = (got, time.perf_counter() - self.t0)

    def on_done(self) -> None:  # Zenoh thread
        if not self.got:
            self.got = True
            self._post(self.error if self.error is not None else (None, time.perf_counter() - self.t0))


class _QueryAll:
    """Collects every reply of one query; resolves when Zenoh finishes it."""

    __slots__ = ("loop", "future", "replies")

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.future: asyncio.Future[list[tuple[bool, bytes]]] = loop.create_future()
        self.replies: list[tuple[bool, bytes]] = []

    def _resolve(self) -> None:
        if not self.future.done():
            self.future.set_result(list(self.replies))

    def on_reply(self, reply: zenoh.Reply) -> None:  # Zenoh thread
        self.replies.append(reply_bytes(reply))

    def on_done(self) -> None:  # Zenoh thread
        try:
            self.loop.call_soon_threadsafe(self._resolve)
        except RuntimeError:
            pass


class AsyncWatch:
    """A subscription made by :meth:`AsyncPlannerClient.watch`.

    Events are delivered in order on the event loop: to the callback if one was given
    (a function or a coroutine function, awaited one event at a time), else by
    iterating ``async for event in watch``.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, callback: Callable[[Any], Any] | None) -> None:
        self._loop = loop
        self._queue: asyncio.Queue[Any] = asyncio.Queue()
        self._callback = callback
        self._undeclare: Callable[[], None] | None = None
        self._task: asyncio.Task[None] | None = None
        if callback is not None:
            self._task = loop.create_task(self._run(callback))
        self.closed = False

    def _push(self, event: Any) -> None:  # any thread
        try:
            self._loop.call_soon_threadsafe(self._queue.put_nowait, event)
        except RuntimeError:
            pass

    async def _run(self, callback: Callable[[Any], Any]) -> None:
        while True:
            event = await self._queue.get()
            if event is None:
                return
            try:
                out = callback(event)
                if inspect.isawaitable(out):
                    await out
            except Exception:
                log.exception("watch callback failed")

    def __aiter__(self) -> AsyncIterator[MapEvent]:
        return self._iter()

    async def _iter(self) -> AsyncIterator[MapEvent]:
        if self._callback is not None:
            raise TypeError("this watch delivers to its callback; create it without one to iterate")
        while True:
            event = await self._queue.get()
            if event is None:
                return
            yield event

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        fn, self._undeclare = self._undeclare, None
        if fn is not None:
            try:
                fn()
            except Exception:
                pass
        self._push(None)

    async def aclose(self) -> None:
        self.close()
        if self._task is not None:
            await asyncio.gather(self._task, return_exceptions=True)

    async def __aenter__(self) -> "AsyncWatch":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()


class AsyncPlannerClient(BaseClient):
    """asyncio twin of :class:`mu_client.PlannerClient`; same arguments and methods,
    awaitable.  Safe to share between tasks (and threads, each with its own loop).

    The constructor opens the Zenoh session synchronously (milliseconds on loopback;
    a peer session with an unreachable endpoint returns after about 0.5 s); use
    ``await AsyncPlannerClient.open(...)`` to do that in a worker thread instead.
    """

    def __init__(self, connect: str | Sequence[str] | None = None, *,
                 config: str | os.PathLike[str] | zenoh.Config | None = None,
                 session: zenoh.Session | None = None, timeout: float = DEFAULT_TIMEOUT,
                 wait: bool = True, mode: str | None = None, balance: bool = False) -> None:
        super().__init__(timeout=timeout, wait=wait)
        self._session, self._owned = open_session(connect, config, session, mode)
        #: the replicas of each map, with ``balance=True`` (see PlannerClient)
        self.replica_set: ReplicaSet | None = None
        try:
            self._presence = Presence(self._session)
            if balance:
                self.replica_set = ReplicaSet(self._session)
        except Exception:
            if self._owned:
                close_quietly(self._session)
            raise
        self._watches: set[AsyncWatch] = set()
        self._watch_lock = threading.Lock()

    @classmethod
    async def open(cls, connect: str | Sequence[str] | None = None, **kw: Any) -> "AsyncPlannerClient":
        """Construct in a worker thread, so that opening the session never blocks the loop."""
        return await asyncio.to_thread(lambda: cls(connect, **kw))

    # ------------------------------------------------------------ lifecycle
    @property
    def session(self) -> zenoh.Session:
        self._check_open()
        return self._session

    def close(self) -> None:
        """Close synchronously (undeclare everything, close an owned session)."""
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

    async def aclose(self) -> None:
        self.close()

    async def __aenter__(self) -> "AsyncPlannerClient":
        self._check_open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    # ------------------------------------------------------------ transport
    async def _get(self, call: Call[T]) -> _Result:
        q = _Query(asyncio.get_running_loop())
        try:
            self._session.get(call.key, zenoh.handlers.Callback(q.on_reply, q.on_done, indirect=False),
                              payload=call.payload, encoding=call.encoding, timeout=call.zenoh_timeout)
        except zenoh.ZError as exc:
            raise ZenohError(f"Zenoh failed on {call.key}: {exc}", key=call.key) from None
        return await q.future

    async def _wait_ready(self, key: str | None, timeout: float) -> bool:
        loop = asyncio.get_running_loop()
        ev = asyncio.Event()

        def wake() -> None:  # Zenoh thread
            try:
                loop.call_soon_threadsafe(ev.set)
            except RuntimeError:
                pass

        self._presence.add_waker(wake)
        try:
            deadline = time.monotonic() + timeout
            while True:
                ev.clear()
                if self._presence.ready(key):
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                try:
                    await asyncio.wait_for(ev.wait(), remaining)
                except asyncio.TimeoutError:
                    pass
        finally:
            self._presence.remove_waker(wake)

    async def _execute(self, call: Call[T]) -> T:
        try:
            return await self._execute_once(call)
        except MuError as exc:
            retry = self._unpacked_retry(call, exc)
            if retry is None:
                raise
            return await self._execute_once(retry)  # a service that predates packed paths

    async def _execute_once(self, call: Call[T]) -> T:
        self._check_open()
        if self.replica_set is not None and call.kind in BALANCED_KINDS:
            result = await self._execute_balanced(self.replica_set, call)
            if result:
                return result[0]
        deadline = time.monotonic() + call.budget
        while True:
            if not call.idempotent and not self._presence.matching(call.key):
                # not idempotent: send only once something can receive it, and only once
                if not self.wait or not await self._wait_ready(call.key, max(0.0, deadline - time.monotonic())):
                    raise NoService(f"no mu-service answers {call.key}", key=call.key, sent=False)
            first, elapsed = await self._get(call)
            if first is not None:
                return call.finish(first[0], first[1], elapsed * 1e3)
            if self.state is not ClientState.OPEN:
                raise ClientClosed("the client was closed during the call")
            # an empty answer: no queryable matched, or the service went away mid-query
            sent = (not call.idempotent) or self._presence.matching(call.key)
            err = call.no_reply(elapsed, matched=sent)
            if not (isinstance(err, NoService) and self.wait and call.idempotent):
                raise err
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not await self._wait_ready(call.key, remaining):
                raise err

    async def _execute_balanced(self, rs: ReplicaSet, call: Call[T]) -> list[T]:
        """See :meth:`mu_client.PlannerClient._execute_balanced`."""
        tried: list[str] = []
        for _attempt in range(2):
            rcall, zid = route(rs, call, tried)
            if zid is None:
                break
            tried.append(zid)
            failed = True
            try:
                first, elapsed = await self._get(rcall)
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
            if self.state is not ClientState.OPEN:
                raise ClientClosed("the client was closed during the call")
        return []

    def replicas(self, map: str) -> list[str]:
        """The zids of the live replicas of ``map`` (needs ``balance=True``)."""
        self._check_open()
        if self.replica_set is None:
            raise ValueError("replicas() needs AsyncPlannerClient(..., balance=True)")
        return self.replica_set.replicas(map)

    async def replica_status(self, instance: str, *, timeout: float | None = None) -> Status:
        """The Status of one service instance (``mu/replicas/{instance}/status``)."""
        from dataclasses import replace

        from mu_schemas.keys import replica_status_key

        call = self._status_call(timeout)
        return await self._execute(replace(call, key=replica_status_key(instance), kind="replica status"))

    # ------------------------------------------------------------ services
    async def wait_for_service(self, timeout: float = 10.0, *, map: str | None = None) -> list[str]:
        """See :meth:`mu_client.PlannerClient.wait_for_service`."""
        self._check_open()
        key = STATUS_KEY if map is None else plan_key(map)
        if not await self._wait_ready(key, timeout):
            raise NoService(f"no mu-service came up within {timeout:g} s", key=key, sent=False)
        return self._presence.instances()

    def services(self) -> list[str]:
        self._check_open()
        return self._presence.instances()

    def watch_services(self, callback: Callable[[str, bool], Any]) -> AsyncWatch:
        """``callback(instance, alive)`` on the running loop (a function or a coroutine
        function) whenever a service instance appears or goes away."""
        self._check_open()
        watch = AsyncWatch(asyncio.get_running_loop(), lambda item: callback(item[0], item[1]))
        remove = self._presence.on_service(lambda inst, alive: watch._push((inst, alive)))

        def undeclare() -> None:
            with self._watch_lock:
                self._watches.discard(watch)
            remove()

        watch._undeclare = undeclare
        with self._watch_lock:
            self._watches.add(watch)
        return watch

    # ------------------------------------------------------------ planning
    async def plan(self, map: str, start: XY, goal: XY | None = None, *, goals: Sequence[XY] | None = None,
                   coords: Coords = "cell", timeout: float | None = None, min_version: int | None = None,
                   id: RequestId | None = None, robot_radius: float | None = None, robot: str | None = None,
                   tolerance: float | None = None, smooth: bool = False, stencil: str = "uniform",
                   goal_yaw: float | None = None, fresh: bool = False) -> Plan:
        """See :meth:`mu_client.PlannerClient.plan`."""
        return await self._execute(self._plan_call(map, start, goal, goals=goals, coords=coords,
                                                   timeout=timeout, min_version=min_version, id=id,
                                                   robot_radius=robot_radius, robot=robot, tolerance=tolerance,
                                                   smooth=smooth, stencil=stencil, goal_yaw=goal_yaw,
                                                   fresh=fresh))

    async def plan_many(self, requests: Iterable[PlanSpec | PlanRequest | Mapping[str, Any] | Sequence[Any]], *,
                        timeout: float | None = None, return_exceptions: bool = False) -> list[Any]:
        """All requests concurrently over the one session; see
        :meth:`mu_client.PlannerClient.plan_many`."""
        calls = [self._spec_call(r, timeout) for r in requests]
        results = await asyncio.gather(*(self._execute(c) for c in calls), return_exceptions=True)
        out: list[Any] = []
        for r in results:
            if isinstance(r, BaseException):
                if not isinstance(r, MuError) or not return_exceptions:
                    raise r
            out.append(r)
        return out

    async def map_info(self, map: str, *, timeout: float | None = None) -> MapInfo:
        return await self._execute(self._info_call(map, timeout))

    async def map_grid(self, map: str, *, timeout: float | None = None) -> MapGrid:
        """The occupancy grid of ``map`` at its newest version (``mu_client.grid_array``)."""
        return await self._execute(self._grid_call(map, timeout))

    async def maps(self, *, timeout: float | None = None) -> list[MapInfo]:
        """MapInfo of every served map (an info query on ``mu/maps/*/info``)."""
        call = self._info_call("x", timeout)
        q = _QueryAll(asyncio.get_running_loop())
        try:
            self._session.get(map_glob("info"), zenoh.handlers.Callback(q.on_reply, q.on_done, indirect=False),
                              timeout=call.zenoh_timeout)
        except zenoh.ZError as exc:
            raise ZenohError(f"Zenoh failed: {exc}") from None
        out = [call.finish(True, data, 0.0) for ok, data in await q.future if ok]
        return newest_per_map(out)

    async def status(self, *, timeout: float | None = None) -> Status:
        return await self._execute(self._status_call(timeout))

    async def field(self, map: str, goal: XY | None = None, *, goals: Sequence[XY] | None = None,
                    coords: Coords = "cell", downsample: int = 1, format: Literal["f32", "png"] = "f32",
                    timeout: float | None = None) -> FieldReply:
        return await self._execute(self._field_call(map, goal, goals=goals, coords=coords,
                                                    downsample=downsample, format=format, timeout=timeout))

    async def validate(self, map: "str | Plan", path: Iterable[Sequence[Any]] | None = None, *,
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
        return await self._execute(self._validate_call(map, path, coords=coords, version=version, max_cost=max_cost,
                                                 consider_unknown_as_obstacle=consider_unknown_as_obstacle,
                                                 robot_radius=robot_radius, robot=robot, timeout=timeout, id=id))

    # ------------------------------------------------------------- updates
    async def update_map(self, map: str, *, set_occupied: Iterable[Sequence[int]] = (),
                         set_free: Iterable[Sequence[int]] = (), rects: Iterable[Any] = (), grid: Any = None,
                         base_version: int | None = None, id: RequestId | None = None,
                         set_cost: Iterable[Sequence[int]] = (), cost: Any = None,
                         timeout: float | None = None) -> UpdateAck:
        """See :meth:`mu_client.PlannerClient.update_map`."""
        return await self._execute(self._update_call(map, timeout=timeout, set_occupied=set_occupied,
                                                     set_free=set_free, rects=rects, grid=grid,
                                                     base_version=base_version, id=id, set_cost=set_cost,
                                                     cost=cost))

    async def publish_update(self, map: str, *, set_occupied: Iterable[Sequence[int]] = (),
                             set_free: Iterable[Sequence[int]] = (), rects: Iterable[Any] = (),
                             grid: Any = None, base_version: int | None = None,
                             id: RequestId | None = None, set_cost: Iterable[Sequence[int]] = (),
                             cost: Any = None) -> None:
        """Fire-and-forget update (a Zenoh put; returns once handed to Zenoh)."""
        key, payload = self._update_message(map, set_occupied=set_occupied, set_free=set_free, rects=rects,
                                            grid=grid, base_version=base_version, id=id, set_cost=set_cost,
                                            cost=cost)
        try:
            self._session.put(key, payload, encoding=MSGPACK_ENCODING)
        except zenoh.ZError as exc:
            raise ZenohError(f"Zenoh failed to publish on {key}: {exc}", key=key) from None

    def watch(self, map: str, callback: Callable[[MapEvent], Awaitable[Any] | Any] | None = None) -> AsyncWatch:
        """New versions of ``map`` as :class:`MapEvent` s, on the running loop: to
        ``callback`` (sync or async), or by ``async for event in client.watch(map)``."""
        self._check_open()
        key = events_key(map)
        watch = AsyncWatch(asyncio.get_running_loop(), callback)

        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread
            try:
                watch._push(decode_event(sample.payload.to_bytes()))
            except Exception as exc:
                log.warning("undecodable event on %s: %s", key, exc)

        try:
            sub = self._session.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=False))
        except zenoh.ZError as exc:
            raise ZenohError(f"cannot subscribe to {key}: {exc}", key=key) from None

        def undeclare() -> None:
            with self._watch_lock:
                self._watches.discard(watch)
            close_quietly(sub)

        watch._undeclare = undeclare
        with self._watch_lock:
            self._watches.add(watch)
        return watch

    async def query_raw(self, key: str, payload: bytes = b"", *, timeout: float | None = None) -> bytes:
        return await self._execute(self._raw_call(key, payload, timeout))
