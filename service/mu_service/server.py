"""The Zenoh side of the service: queryables, the update subscriber, events, liveliness.

Zenoh runs each queryable's callbacks one at a time on its own thread, so callbacks
do no work beyond reading the key and payload: plan, info and field queries become
:class:`~mu_service.dispatch.Job` s on the bounded request queue (OVERLOADED at once
when it is full); updates go straight onto their map's ordered update queue.  Every
query is answered exactly once and dropped, on every path.

Two layouts of queryables.  **Alone** on the network (no other instance's liveliness
token), one queryable per kind (``mu/maps/*/{kind}``) answers every map, unknown names
included: one callback per query (plan, info and field; updates always take the shared
layout, which never applies one twice).  Once another instance is up, for good, the
**shared** layout: one complete queryable per served map and kind, so that Zenoh's
best-matching routing sends a map's queries to the instance that serves it only, and a
catch-all per kind for UNKNOWN_MAP.

The shared layout's catch-alls see every query of their kind, including each served
map's, because Zenoh hands a query to every matching queryable of a session.  So they
take no Python callback: their queries wait in a Zenoh ring channel.  A served map's
callback drains that ring before and after it answers, which drops its own query's copy
without waking another thread (Zenoh ends a query for the requester once every copy is
dropped).  A poller per ring
takes what no served map's callback does: unknown maps, glob keys, and the copies that
came after their map's callback had looked.  It waits on its ring while queries are
sparse (no CPU when idle) and drains it every ``CATCH_ALL_POLL_S`` while they are dense,
so under load a late copy ends its query at most that much later.

No queryable callback runs on Zenoh's own threads (``indirect=False``): a reply held
back by a congested link would stall Zenoh's runtime, and with it the transmission that
would release it.  Measured: a client that stops reading its socket while 1 MB fields
are sent to it froze such a service for every other client.

And no reply is ever held back: Zenoh sends replies with the congestion control the
*querier* chose (``Block`` by default), so the service's config gets a QoS rule that
makes every query on ``mu/**`` droppable at ingress (:func:`never_block_on_replies`).
Towards a client that does not read its replies, they are dropped instead of blocking
the thread that sends them, and every other client's replies behind it (issue #15;
``bench/slow_client.py``).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any, Callable

import zenoh

from mu_schemas import (
    MSGPACK_ENCODING,
    SERVICE_LIVELINESS_GLOB,
    STATUS_KEY,
    ErrorCode,
    events_key,
    is_valid_map_name,
    liveliness_key,
    map_key,
    parse_map_key,
)
from mu_schemas.keys import map_glob
from mu_service.dispatch import Dispatcher, Job
from mu_service.engine import Engine, Response

__all__ = ["Server", "build_config", "never_block_on_replies", "DEFAULT_ENDPOINT"]

log = logging.getLogger("mu_service")

#: The query kinds of a map's keys ...
KINDS = ("plan", "info", "field", "grid", "update", "validate")
#: ... and those an instance alone serves with one queryable for every map.  Not
#: updates: while a second instance comes up, a query may reach both layouts, and an
#: update must never be applied twice (reads may be answered twice, for a moment).
ALONE_KINDS = ("plan", "info", "field", "grid", "validate")
#: Where the embedded peer listens by default.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Seconds between two drains of a catch-all ring by its poller under dense traffic:
#: the longest an UNKNOWN_MAP answer, or the end of a query whose catch-all copy came
#: after its map's callback had looked, waits then ...
CATCH_ALL_POLL_S = 0.002
#: ... until served maps' queries pause for this long (the poller then waits on its ring).
CATCH_ALL_IDLE_S = 0.01
#: The map name of the queries that wake the pollers when the server closes (not a
#: valid map name, so never a served map's).
STOP_NAME = "_mu_stop_"
#: Queries a catch-all ring holds; beyond it the oldest is dropped unanswered (Zenoh
#: sends the query's final), which for a served map's copy is what draining does anyway.
CATCH_ALL_RING = 4096


def build_config(config_file: str | None = None, listen: list[str] | None = None,
                 connect: list[str] | None = None, *, multicast: bool | None = None) -> zenoh.Config:
    """A Zenoh config: ``config_file`` if given, else an embedded peer on DEFAULT_ENDPOINT
    with multicast scouting and shared memory off.  ``listen`` / ``connect`` endpoints
    override the file's."""
    if config_file:
        conf = zenoh.Config.from_file(config_file)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("peer"))
        # No shared memory: Zenoh 1.x would otherwise create a 16 MiB pool in
        # /dev/shm the first time a reply over 3 KiB goes to a peer on this host, and
        # map segments that local peers (untrusted, like every peer) hand it.
        conf.insert_json5("transport/shared_memory/enabled", "false")
        if multicast is None:
            multicast = False
        if not listen:
            listen = [DEFAULT_ENDPOINT]
    if multicast is not None:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    never_block_on_replies(conf)
    return conf


#: The id of the QoS rule :func:`never_block_on_replies` adds to the service's config.
NO_BLOCK_RULE = "mu-replies-never-block"
#: Status queries queued at most (their own lane, one thread): beyond, OVERLOADED.
STATUS_QUEUE = 64

#: Batches (64 KiB each) of every link's transmission queue for data (Zenoh's maximum).
TX_QUEUE_BATCHES = 16


def never_block_on_replies(conf: zenoh.Config) -> zenoh.Config:
    """Make every reply of this service droppable, whatever the querier asked for.

    Zenoh sends a query's replies, and the end of the query, with the congestion
    control the *querier* chose (``Block`` by default), and ``Query.reply`` ignores its
    own.  Towards a client that does not read its socket, a blocking reply holds the
    thread that sends it until Zenoh gives up on the link (``wait_before_close``, 5 s),
    and every other reply behind it: one slow client stalled every other (issue #15).
    This rule (Zenoh's ``qos/network`` overwrite, ingress, on every ``mu/**`` query)
    makes the service's replies and ends of queries droppable instead: towards a
    congested link they wait at most ``wait_before_drop`` (1 ms) once, and are dropped
    at once while it stays congested.  Rules already in the config are kept."""
    try:
        rules = json.loads(conf.get_json("qos/network") or "[]")
    except Exception:
        rules = []
    if not isinstance(rules, list):
        rules = []
    if not any(isinstance(r, dict) and r.get("id") == NO_BLOCK_RULE for r in rules):
        rules.append({"id": NO_BLOCK_RULE, "messages": ["query"], "flows": ["ingress"], "key_exprs": ["mu/**"],
                      "overwrite": {"congestion_control": "drop"}})
        conf.insert_json5("qos/network", json.dumps(rules))
    # Droppable replies must not be dropped towards a client that reads them: give each
    # link the largest transmission queue for data (16 batches, allocated lazily: memory
    # only while a burst is in flight), so that a burst of replies waits in it while the
    # link drains instead of overflowing Zenoh's default of 2 batches.
    try:
        size = int(json.loads(conf.get_json("transport/link/tx/queue/size/data")))
    except Exception:
        size = 2
    if size < TX_QUEUE_BATCHES:
        conf.insert_json5("transport/link/tx/queue/size/data", str(TX_QUEUE_BATCHES))
    return conf


class Server:
    """Serve an :class:`Engine` over a Zenoh session."""

    def __init__(self, engine: Engine, config: zenoh.Config, *, workers: int = 2,
                 queue_size: int = 1024, replicas: bool = True, replica_key: Any = None) -> None:
        self.engine = engine
        self.config = config
        self.workers = workers
        self.queue_size = queue_size
        self.encoding = zenoh.Encoding(MSGPACK_ENCODING)
        self.session: zenoh.Session | None = None
        self.dispatcher: Dispatcher | None = None
        self.status_lane: Dispatcher | None = None
        self._entities: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._token: Any = None
        self._closed = threading.Event()
        #: the catch-all queryable of each kind (a ring channel, see _drainer)
        self._catch_qabls: dict[str, Any] = {}
        #: the concrete keys of the served maps' queryables (their copies are dropped)
        self._served_keys: frozenset[str] = frozenset()
        self._pollers: list[threading.Thread] = []
        #: "alone" (one queryable per kind for every map) or "shared" (see _go_shared)
        self.mode = ""
        self._alone_qabls: list[Any] = []
        self._layout_lock = threading.Lock()
        #: when a served map's callback last took a query (monotonic seconds)
        self._last_query = 0.0
        self.instance = ""
        #: per-replica keys, leader election and convergence (mu_service.replicas)
        self.replication = replicas
        self.replicas: Any = None
        #: the deployment's replica secret (mu_service.auth.ReplicaKey); None: a single
        #: instance, which follows, defers to and accepts forwards from nobody
        self.replica_key = replica_key

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "Server":
        never_block_on_replies(self.config)  # before the session opens (see its docstring)
        self.session = zenoh.open(self.config)
        self.instance = str(self.session.zid())
        self.engine.instance = self.instance
        self.dispatcher = Dispatcher(self.engine, self.workers, self.queue_size)
        # status queries on a lane of their own: a health check answers while plans
        # fill the request queue (and a flood of status queries fills only this one)
        self.status_lane = Dispatcher(self.engine, 1, STATUS_QUEUE, name="mu-status", report=False)
        s = self.session
        for name in self.engine.maps:
            self._publishers[name] = s.declare_publisher(events_key(name), encoding=self.encoding)
        self.engine.on_event = self._publish_event
        if self.replication:
            from mu_service.replicas import ReplicaManager

            # another replica of a map may be up: adopt its state before serving
            self.replicas = ReplicaManager(self, self.replica_key)
            self.replicas.join()
        # Alone on the network, one queryable per kind serves every map's plan, info and
        # field queries (one callback per query); updates, and everything once another
        # instance is up, take the shared layout (see _go_shared and ALONE_KINDS).
        others = {str(r.ok.key_expr) for r in s.liveliness().get(SERVICE_LIVELINESS_GLOB, timeout=1.0)
                  if r.ok is not None} - {liveliness_key(self.instance)}
        self._served_keys = frozenset(map_key(name, kind) for name in self.engine.maps for kind in KINDS)
        self._declare_shared(("update",))
        if others:
            self._go_shared()
        else:
            for kind in ALONE_KINDS:
                self._alone_qabls.append(s.declare_queryable(map_glob(kind), self._alone_handler(kind)))
            self.mode = "alone"
        self._entities.append(s.liveliness().declare_subscriber(SERVICE_LIVELINESS_GLOB, self._on_instance,
                                                                history=True))
        self._entities.append(s.declare_queryable(STATUS_KEY, self._status_handler))  # every instance answers
        self._entities.append(s.declare_subscriber(map_glob("update"), self._on_update_put))
        if self.replicas is not None:
            self.replicas.serve()
        # readiness: the token appears only once every map is factorized and served
        self._token = s.liveliness().declare_token(liveliness_key(self.instance))
        return self

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        with self._layout_lock:  # a switch of layout under way ends first; none starts now
            kinds = list(self._catch_qabls)
            layout = [*self._alone_qabls, *self._catch_qabls.values()]
        if self.session is not None:  # wake the pollers waiting on their rings
            for kind in kinds:
                try:
                    self.session.get(map_glob(kind).replace("*", STOP_NAME),
                                     zenoh.handlers.Callback(lambda _reply: None))
                except Exception:
                    log.exception("could not wake the %s catch-all poller", kind)
        for t in self._pollers:
            t.join(timeout=2.0)
        if self.replicas is not None:
            self.replicas.close()
        for obj in [self._token, *self._entities, *layout]:
            try:
                if obj is not None:
                    obj.undeclare()
            except Exception:
                pass
        for lane in (self.dispatcher, self.status_lane):
            if lane is not None:
                lane.close()
        self.engine.close()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        if self.session is not None:
            self.session.close()

    def __enter__(self) -> "Server":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------- replies
    def _send(self, query: zenoh.Query, key: str | zenoh.KeyExpr | None, resp: Response, *,
              last: bool = True, attachment: bytes | None = None) -> None:
        """Reply (``resp``'s payload: ok on ``key``, else an error) and, if ``last``, drop."""
        try:
            if resp.ok and key is not None:
                if attachment is None:
                    query.reply(key, resp.payload, encoding=self.encoding)
                else:
                    query.reply(key, resp.payload, encoding=self.encoding, attachment=attachment)
            else:
                query.reply_err(resp.payload, encoding=self.encoding)
        except Exception:
            log.exception("failed to send a reply")
        finally:
            if last:
                try:
                    query.drop()
                except Exception:
                    pass

    def _publish_event(self, name: str, data: bytes) -> None:
        pub = self._publishers.get(name)
        if pub is not None:
            # the attachment names the publishing instance; with a replica key it is a tag
            # that followers check (mu_service.auth)
            key = self.replica_key
            att = key.event_attachment(self.instance, name, data) if key is not None else self.instance.encode()
            pub.put(data, encoding=self.encoding, attachment=att)

    # ---------------------------------------------------------------- layout
    def _on_instance(self, sample: zenoh.Sample) -> None:
        """Another instance's liveliness token: leave the alone layout for good."""
        try:
            if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr) != liveliness_key(self.instance):
                self._go_shared()
        except Exception:
            log.exception("could not switch to the shared layout")

    def _go_shared(self) -> None:
        """Declare the layout for several instances; then drop the alone one, if any.

        One complete queryable per served map and kind: Zenoh's default BEST_MATCHING
        target sends a concrete query to the nearest complete queryable only, so a map
        served by one of several instances gets exactly one answer.  A catch-all
        (incomplete) queryable per kind answers UNKNOWN_MAP for maps nobody here serves;
        its queries wait in a ring channel (see the module docstring).  While both
        layouts are up (a moment), a query may get two answers."""
        with self._layout_lock:
            if self.mode == "shared" or self._closed.is_set():
                return
            self._declare_shared(ALONE_KINDS)
            for q in self._alone_qabls:
                try:
                    q.undeclare()
                except Exception:
                    pass
            self._alone_qabls.clear()
            if self.mode == "alone":
                log.info("another instance is up: serving with one queryable per map")
            self.mode = "shared"

    def _declare_shared(self, kinds: tuple[str, ...]) -> None:
        s = self.session
        assert s is not None
        for name in self.engine.maps:
            for kind in kinds:
                self._entities.append(s.declare_queryable(
                    map_key(name, kind), self._map_handler(name, kind), complete=True))
        for kind in kinds:
            self._catch_qabls[kind] = s.declare_queryable(map_glob(kind), zenoh.handlers.RingChannel(CATCH_ALL_RING))
        for kind in kinds:
            t = threading.Thread(target=self._poll_catch_all, args=(kind,), name=f"mu-catch-all-{kind}",
                                 daemon=True)
            t.start()
            self._pollers.append(t)

    def _alone_handler(self, kind: str) -> Callable[[zenoh.Query], None]:
        """The one queryable of ``kind`` while this is the only instance: every map's."""
        answers = {map_key(name, kind): self._answerer(name, kind) for name in self.engine.maps}

        def on_query(query: zenoh.Query) -> None:
            arrived = time.monotonic()
            try:
                key = str(query.key_expr)
            except Exception as exc:
                self._send(query, None, self.engine.error_response(kind, ErrorCode.UNKNOWN, f"bad query: {exc}"))
                return
            answer = answers.get(key)
            if answer is not None:
                answer(query, arrived, key)
                return
            name = self._concrete_name(key, kind)
            if name is None and kind == "info":
                self._answer_info_glob(query, arrived)
            else:
                self._answer_unserved(kind, query, key, name)
        return on_query

    def _answer_info_glob(self, query: zenoh.Query, arrived: float) -> None:
        """A glob info query: one reply per served map (as their own queryables give)."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
        except Exception as exc:
            self._send(query, None, self.engine.error_response("info", ErrorCode.UNKNOWN, f"bad query: {exc}"))
            return
        names = list(self.engine.maps)
        if not names:
            query.drop()
        for i, name in enumerate(names):
            try:
                resp = self.engine.handle("info", name, payload, arrived)
            except Exception as exc:
                resp = self.engine.error_response("info", ErrorCode.UNKNOWN, f"info of {name!r} failed: {exc}")
            self._send(query, map_key(name, "info"), resp, last=i == len(names) - 1)

    @staticmethod
    def _concrete_name(key: str, kind: str) -> str | None:
        """The map name in ``key`` when it is a concrete key of ``kind`` (not a glob)."""
        parsed = parse_map_key(key)
        name = parsed[0] if parsed is not None and parsed[1] == kind else None
        return name if name is not None and is_valid_map_name(name) else None

    def _answer_unserved(self, kind: str, query: zenoh.Query, key: str, name: str | None) -> None:
        """A query for no map served here: an unknown ``name`` (UNKNOWN_MAP) or a glob key
        (``name`` None: INVALID_REQUEST); the engine says which."""
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
        except Exception as exc:
            self._send(query, None, self.engine.error_response(kind, ErrorCode.UNKNOWN, f"bad query: {exc}"))
            return
        if name is None:  # a glob key: the engine names its map segment when that is the glob
            parsed = parse_map_key(key)
            name = parsed[0] if parsed is not None and not is_valid_map_name(parsed[0]) else key
        self._send(query, None, self.engine.handle(kind, name, payload))

    # -------------------------------------------------------------- queries
    def _map_handler(self, name: str, kind: str) -> Callable[[zenoh.Query], None]:
        answer = self._answerer(name, kind)
        drain = self._drainer(kind)

        def on_query(query: zenoh.Query) -> None:
            # this query's catch-all copy: dropped here, before or after the answer, or
            # by the poller when it comes later (see the module docstring)
            self._last_query = arrived = time.monotonic()
            try:
                key = str(query.key_expr)
            except Exception:
                key = ""
            if drain():
                answer(query, arrived, key)
                return
            try:
                answer(query, arrived, key)
            finally:
                drain()
        return on_query

    def _answerer(self, name: str, kind: str) -> Callable[[zenoh.Query, float, str], None]:
        """Answer a query that reached map ``name``'s ``kind``, with the query's key."""
        own_key = map_key(name, kind)
        own_ke = zenoh.KeyExpr(own_key)  # replies reuse it (no key parsing per reply)
        handle = self.engine.handle
        send = self._send

        def answer(query: zenoh.Query, arrived: float, key: str) -> None:
            try:
                if key != own_key and kind != "info":
                    query.drop()  # a glob query: the catch-all answers it
                    return
                payload = query.payload.to_bytes() if query.payload is not None else b""
            except Exception as exc:
                send(query, None, self.engine.error_response(kind, ErrorCode.UNKNOWN, f"bad query: {exc}"))
                return
            if kind == "plan":
                # a plan whose goal field is cached takes tens of microseconds: answer it
                # here, on Zenoh's callback thread, rather than hand it to a worker
                resp = handle(kind, name, payload, arrived, cached_only=True)
                if resp is not None:
                    send(query, own_ke, resp)
                    return
            self._submit(query, kind, name, own_key, payload, arrived, try_cached=False)
        return answer

    def _status_handler(self, query: zenoh.Query) -> None:
        arrived = time.monotonic()
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
        except Exception as exc:
            self._send(query, None, self.engine.error_response("status", ErrorCode.UNKNOWN, f"bad query: {exc}"))
            return
        self._submit(query, "status", None, STATUS_KEY, payload, arrived)

    def _submit(self, query: zenoh.Query, kind: str, name: str | None, reply_key: str,
                payload: bytes, arrived: float, *, try_cached: bool = True) -> None:
        if kind == "update":
            signer = None
            if self.replicas is not None:
                handled, signer = self.replicas.route_update(
                    query, name, reply_key, payload, lambda code, msg: self._send(
                        query, reply_key, self.engine.error_response("update", code, msg, name, payload)))
                if handled:
                    return  # a follower: forwarded to the map's leader, whose answer is relayed

            def respond(resp: Response) -> None:
                att = signer(resp.payload) if signer is not None and resp.ok else None
                self._send(query, reply_key, resp, attachment=att)
            ok = self.engine.submit_update(name, payload, respond)
            if not ok:
                self._send(query, reply_key, self.engine.error_response(
                    "update", ErrorCode.OVERLOADED, f"the update queue of map {name!r} is full", name, payload))
            return
        assert self.dispatcher is not None
        if kind == "plan" and try_cached:
            # a plan whose goal field is cached takes tens of microseconds: answer it
            # here, on Zenoh's callback thread, rather than hand it to a worker
            resp = self.engine.handle(kind, name, payload, arrived, cached_only=True)
            if resp is not None:
                self._send(query, reply_key, resp)
                return
        job = Job(kind, name, payload, lambda resp: self._send(query, reply_key, resp), arrived)
        lane, size, what = ((self.status_lane, STATUS_QUEUE, "status queue") if kind == "status"
                            else (self.dispatcher, self.queue_size, "request queue"))
        assert lane is not None
        if not lane.submit(job):
            self._send(query, reply_key, self.engine.error_response(
                kind, ErrorCode.OVERLOADED, f"the {what} is full ({size} queued); retry later",
                name, payload))

    def _drainer(self, kind: str) -> Callable[[], int]:
        """Empty the catch-all ring of ``kind``: drop served maps' copies, answer the rest.

        Returns the number of served maps' copies dropped."""
        rings = self._catch_qabls  # filled once the catch-alls are declared
        catch_all = self._catch_all

        def drain() -> int:
            qabl = rings.get(kind)
            if qabl is None:
                return 0
            dropped = 0
            try:
                while (query := qabl.try_recv()) is not None:
                    dropped += catch_all(kind, query)
            except zenoh.ZError:
                pass  # undeclared while closing
            return dropped
        return drain

    def _poll_catch_all(self, kind: str) -> None:
        """Answer what no served map's callback takes from the ring of ``kind``.

        While queries are sparse it waits on the ring (no CPU when idle) and is woken by
        each arrival.  Once arrivals come closer than ``CATCH_ALL_POLL_S``, it drains on
        that period instead, until served maps' queries stop for a few periods: at high
        rates a wake-up per query would cost more than the callbacks save."""
        ring = self._catch_qabls[kind]
        drain = self._drainer(kind)
        last_wake = 0.0
        while not self._closed.is_set():
            try:
                query = ring.recv()
            except zenoh.ZError:
                return
            if self._closed.is_set():
                query.drop()  # close()'s wake-up call (or a query that came with it)
                return
            try:
                self._catch_all(kind, query)
                now = time.monotonic()
                if now - last_wake < CATCH_ALL_POLL_S:
                    while not self._closed.wait(CATCH_ALL_POLL_S):
                        drain()
                        if time.monotonic() - self._last_query > CATCH_ALL_IDLE_S:
                            break
                last_wake = now
            except Exception:
                log.exception("the catch-all poller failed")

    def _catch_all(self, kind: str, query: zenoh.Query) -> bool:
        """Answer one catch-all query; True when it was a served map's copy (dropped)."""
        try:
            key = str(query.key_expr)
        except Exception as exc:
            self._send(query, None, self.engine.error_response(kind, ErrorCode.UNKNOWN, f"bad query: {exc}"))
            return False
        if key in self._served_keys:
            query.drop()  # the served map's own queryable answers
            return True
        name = self._concrete_name(key, kind)
        if name is None and kind == "info":
            query.drop()  # a glob info query: each served map's info queryable answers
            return False
        self._answer_unserved(kind, query, key, name)
        return False

    # -------------------------------------------------------------- updates
    def _on_update_put(self, sample: zenoh.Sample) -> None:
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            parsed = parse_map_key(str(sample.key_expr))
            name = parsed[0] if parsed is not None else None
            if self.replicas is not None and not self.replicas.is_leader(name):
                return  # the map's leader applies it; this replica follows its events
            payload = sample.payload.to_bytes()
            if not self.engine.submit_update(name, payload, None):
                self.engine.error_response("update", ErrorCode.OVERLOADED, "update queue full", name)
                log.warning("dropped a published update of %r: its update queue is full", name)
        except Exception:
            log.exception("failed to take a published update")
