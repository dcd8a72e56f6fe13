"""Zenoh plumbing shared by both clients: config, session, service presence."""

from __future__ import annotations

import json
import logging
import os
import threading
from typing import Any, Callable, Sequence

import zenoh

from mu_schemas import SERVICE_LIVELINESS_GLOB, SERVICE_LIVELINESS_PREFIX

from ._base import DEFAULT_ENDPOINT
from .errors import ZenohError

__all__ = ["build_config", "open_session", "close_quietly", "Presence", "reply_bytes"]

log = logging.getLogger("mu_client")


def build_config(connect: str | Sequence[str] | None = None, config_file: str | os.PathLike[str] | None = None,
                 *, mode: str | None = None) -> zenoh.Config:
    """A Zenoh config for a client session.

    With ``config_file``, that file (json5), with ``connect`` endpoints, if given,
    replacing its own.  Without one: a peer (or ``mode``) that connects to ``connect``
    (default :data:`DEFAULT_ENDPOINT`, the service's embedded peer), listens on
    nothing, has multicast scouting off, and retries a lost connection every 100 ms to
    1 s.  Peer mode opens even when the service is not up yet and reconnects when it
    restarts.
    """
    endpoints = [connect] if isinstance(connect, str) else list(connect or [])
    try:
        if config_file is not None:
            conf = zenoh.Config.from_file(os.fspath(config_file))
            if mode is not None:
                conf.insert_json5("mode", json.dumps(mode))
        else:
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(mode or "peer"))
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("listen/endpoints", "[]")
            conf.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
            if not endpoints:
                endpoints = [DEFAULT_ENDPOINT]
        if endpoints:
            conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    except zenoh.ZError as exc:
        raise ZenohError(f"bad Zenoh configuration: {exc}", sent=False) from None
    except OSError as exc:
        raise ZenohError(f"cannot read Zenoh config {config_file}: {exc}", sent=False) from None
    return conf


def open_session(connect: str | Sequence[str] | None, config: str | os.PathLike[str] | zenoh.Config | None,
                 session: zenoh.Session | None, mode: str | None) -> tuple[zenoh.Session, bool]:
    """``(session, owned)``: the given session (not owned) or a new one."""
    if session is not None:
        if connect is not None or config is not None:
            raise ValueError("give a session or connect/config, not both")
        return session, False
    conf = config if isinstance(config, zenoh.Config) else build_config(connect, config, mode=mode)
    if isinstance(config, zenoh.Config) and connect is not None:
        endpoints = [connect] if isinstance(connect, str) else list(connect)
        conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    try:
        return zenoh.open(conf), True
    except zenoh.ZError as exc:
        raise ZenohError(f"cannot open a Zenoh session: {exc}", sent=False) from None


def close_quietly(obj: Any) -> None:
    """``obj.close()`` (or ``undeclare()``), ignoring errors."""
    try:
        fn = getattr(obj, "undeclare", None) or obj.close
        fn()
    except Exception:
        pass


def reply_bytes(reply: zenoh.Reply) -> tuple[bool, bytes]:
    """``(ok, payload bytes)`` of a Zenoh reply."""
    ok = reply.ok
    if ok is not None:
        return True, ok.payload.to_bytes()
    err = reply.err
    return False, b"" if err is None else err.payload.to_bytes()


class Presence:
    """Which service instances are alive (liveliness) and which keys have a queryable.

    Waiters register a wake-up function; every change of either calls all of them, on a
    Zenoh thread, so a wake-up function must only set an event or schedule work.
    """

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._queriers: dict[str, Any] = {}
        self._listeners: dict[str, Any] = {}
        self._wakers: set[Callable[[], None]] = set()
        self._service_cbs: list[Callable[[str, bool], None]] = []
        self._closed = False
        self._sub = session.liveliness().declare_subscriber(
            SERVICE_LIVELINESS_GLOB, zenoh.handlers.Callback(self._on_token, indirect=False), history=True)

    # -------------------------------------------------------------- events
    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        instance = key[len(SERVICE_LIVELINESS_PREFIX) + 1:] if key.startswith(SERVICE_LIVELINESS_PREFIX + "/") else key
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            changed = (instance not in self._alive) if alive else (instance in self._alive)
            if alive:
                self._alive.add(instance)
            else:
                self._alive.discard(instance)
            cbs = list(self._service_cbs)
        self._wake()
        if changed:
            for cb in cbs:
                try:
                    cb(instance, alive)
                except Exception:
                    log.exception("service-presence callback failed")

    def _wake(self) -> None:
        with self._lock:
            wakers = list(self._wakers)
        for w in wakers:
            try:
                w()
            except Exception:
                log.exception("presence waker failed")

    # ------------------------------------------------------------- queries
    def instances(self) -> list[str]:
        with self._lock:
            return sorted(self._alive)

    def matching(self, key: str) -> bool:
        """True when some queryable matches ``key`` (a querier's matching status)."""
        with self._lock:
            if self._closed:
                return False
            q = self._queriers.get(key)
        if q is None:
            # declared outside the lock: Zenoh may run the listener while declaring it
            q = self._session.declare_querier(key)
            listener = q.declare_matching_listener(zenoh.handlers.Callback(self._on_match, indirect=False))
            with self._lock:
                if self._closed or key in self._queriers:
                    extra: tuple[Any, Any] | None = (listener, q)
                    q = self._queriers.get(key, q)
                else:
                    extra = None
                    self._queriers[key] = q
                    self._listeners[key] = listener
            if extra is not None:
                for e in extra:
                    e.undeclare()
                if self._closed:
                    return False
        status: Any = q.matching_status
        return bool(status.matching)

    def _on_match(self, _status: zenoh.MatchingStatus) -> None:
        self._wake()

    def ready(self, key: str | None) -> bool:
        """A service instance is alive and (if ``key``) a queryable matches ``key``."""
        if not self.instances():
            return False
        return True if key is None else self.matching(key)

    def add_waker(self, fn: Callable[[], None]) -> None:
        with self._lock:
            self._wakers.add(fn)

    def remove_waker(self, fn: Callable[[], None]) -> None:
        with self._lock:
            self._wakers.discard(fn)

    def on_service(self, cb: Callable[[str, bool], None]) -> Callable[[], None]:
        """Call ``cb(instance, alive)`` on each change; returns a function that removes it."""
        with self._lock:
            self._service_cbs.append(cb)

        def remove() -> None:
            with self._lock:
                if cb in self._service_cbs:
                    self._service_cbs.remove(cb)
        return remove

    def wait_sync(self, key: str | None, timeout: float) -> bool:
        """Block until :meth:`ready` (True) or ``timeout`` seconds pass (False)."""
        ev = threading.Event()
        self.add_waker(ev.set)
        try:
            import time

            deadline = time.monotonic() + timeout
            while True:
                ev.clear()
                if self.ready(key):
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                ev.wait(remaining)
        finally:
            self.remove_waker(ev.set)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            entities = [self._sub, *self._listeners.values(), *self._queriers.values()]
            self._listeners.clear()
            self._queriers.clear()
            self._wakers.clear()
            self._service_cbs.clear()
        for e in entities:
            try:
                e.undeclare()
            except Exception:
                pass
