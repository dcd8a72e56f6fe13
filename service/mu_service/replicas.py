"""Scale-out: per-replica keys, a leader per map, and replica convergence.

Several ``mu-service`` instances may serve the same map (replicas).  Besides the
shared keys ``mu/maps/{map}/...`` (unchanged), every instance serves its maps under
its own Zenoh id, ``mu/replicas/{zid}/maps/{map}/{plan|info|field|update|grid}``,
its status under ``mu/replicas/{zid}/status``, and declares a liveliness token
``mu/replicas/{zid}/maps/{map}`` per map once it is ready.  Clients discover the
replicas of a map from the tokens and balance over them (``mu_client``).

**Leader rule.** The leader of a map is the live replica with the smallest zid
(string order) among the tokens this instance sees, itself included.  Only the
leader applies updates:

* a ``put`` on ``mu/maps/{map}/update`` reaches every replica's subscriber; the
  followers ignore it;
* an update *query* (shared or per-replica key) that reaches a follower is forwarded
  to the leader's per-replica update key (attachment ``fwd``) and the leader's answer
  is relayed; a forwarded query is applied where it lands (no second hop).

**Followers** apply the leader's ``MapEvent`` s (published on ``mu/maps/{map}/events``
with the publisher's zid as attachment) in version order, on the map's applier thread:
an event that continues their version (``previous_version`` = own version) and is not
truncated is applied cell by cell and checked against its ``free_space_hash``; a gap,
a truncated event or a hash mismatch fetches the whole grid from the event's
publisher (``.../grid``).  Once a second every follower also compares its version
with the leader's and catches up from it when behind.  A replica never goes back to
an older version while it serves.

**Joining** replicas adopt the current leader's grid and version before they declare
any queryable; a replica that **becomes leader** (the old one left) first adopts the
most advanced version among the live replicas.  See docs/protocol.md ("Replicas") for
the guarantees and the failover edge cases.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import zenoh

from mu_schemas import PROTOCOL_VERSION, DecodeError, ErrorCode, MapEvent, decode, events_key, packb, unpackb
from mu_schemas import limits
from mu_schemas.keys import (
    REPLICA_TOKEN_GLOB,
    parse_replica_token,
    replica_key,
    replica_status_key,
    replica_token_glob,
    replica_token_key,
)

if TYPE_CHECKING:
    from mu_service.engine import MapSlot
    from mu_service.server import Server

__all__ = ["ReplicaManager", "FORWARDED"]

log = logging.getLogger("mu_service.replicas")

#: Attachment of an update query forwarded by a follower to the leader.
FORWARDED = b"fwd"
#: Seconds between a follower's version checks against its leader.
CHECK_PERIOD_S = 1.0
#: Timeout of replica-to-replica queries (grid fetch, info, forwarded update).
PEER_TIMEOUT_S = 10.0


class ReplicaManager:
    """The replica side of a :class:`~mu_service.server.Server` (one per server)."""

    def __init__(self, server: "Server") -> None:
        self.server = server
        assert server.session is not None
        self.session: zenoh.Session = server.session
        self.engine = server.engine
        self.me = server.instance
        self.lock = threading.Lock()
        #: live replicas (zids, this one included once its token is up) per served map
        self.members: dict[str, set[str]] = {name: set() for name in self.engine.maps}
        self._entities: list[Any] = []
        self._tokens: list[Any] = []
        self._stop = threading.Event()
        self._checker: threading.Thread | None = None
        #: counters (for tests and logs)
        self.forwarded = 0
        self.events_applied = 0
        self.resyncs = 0

    # ------------------------------------------------------------ lifecycle
    def join(self) -> None:
        """Before serving: follow the replica set, adopt the leader's state."""
        s = self.session
        # the liveliness get first: right after a liveliness subscriber is declared, a get
        # may be answered from its still incomplete local view (zenoh 1.10)
        live = {name: self._live_replicas(name) for name in self.engine.maps}
        self._entities.append(s.liveliness().declare_subscriber(
            REPLICA_TOKEN_GLOB, zenoh.handlers.Callback(self._on_token, indirect=False), history=True))
        for name in self.engine.maps:
            self._entities.append(s.declare_subscriber(
                events_key(name), zenoh.handlers.Callback(self._event_handler(name), indirect=False)))
        for name in self.engine.maps:
            others = live[name] - {self.me}
            if not others:
                continue
            leader = min(others)
            done = threading.Event()

            def step(name: str = name, leader: str = leader, done: threading.Event = done) -> None:
                try:
                    self._adopt(name, leader, join=True)
                finally:
                    done.set()
            slot = self.engine.maps[name]
            if slot.submit(step, None):
                done.wait(2 * PEER_TIMEOUT_S)
                _grid, version = slot.snapshot()
                slot.wait_ready(version, time.monotonic() + 600.0)

    def serve(self) -> None:
        """Declare the per-replica queryables and tokens (after the shared ones)."""
        s = self.session
        for name in self.engine.maps:
            for kind in ("plan", "info", "field", "update", "validate"):
                key = replica_key(self.me, name, kind)
                self._entities.append(s.declare_queryable(key, self._query_handler(name, kind, key), complete=True))
            key = replica_key(self.me, name, "grid")
            self._entities.append(s.declare_queryable(key, self._grid_handler(name, key), complete=True))
        key = replica_status_key(self.me)
        self._entities.append(s.declare_queryable(key, self._status_handler(key), complete=True))
        for name in self.engine.maps:
            self._tokens.append(s.liveliness().declare_token(replica_token_key(self.me, name)))
            with self.lock:
                self.members[name].add(self.me)
        self._checker = threading.Thread(target=self._check_loop, name="mu-replica-check", daemon=True)
        self._checker.start()

    def close(self) -> None:
        self._stop.set()
        for obj in [*self._tokens, *self._entities]:
            try:
                obj.undeclare()
            except Exception:
                pass
        self._tokens.clear()
        self._entities.clear()
        if self._checker is not None and self._checker.is_alive():
            self._checker.join(timeout=2 * PEER_TIMEOUT_S)

    # ------------------------------------------------------------ membership
    def _live_replicas(self, name: str) -> set[str]:
        out: set[str] = set()
        try:
            for reply in self.session.liveliness().get(replica_token_glob(name), timeout=2.0):
                if reply.ok is not None:
                    parsed = parse_replica_token(str(reply.ok.key_expr))
                    if parsed is not None:
                        out.add(parsed[0])
        except zenoh.ZError:
            log.exception("liveliness get of the replicas of %r failed", name)
        with self.lock:
            self.members[name] |= out
        return out

    def leader(self, name: str) -> str:
        with self.lock:
            return min(self.members.get(name, set()) | {self.me})

    def is_leader(self, name: str | None) -> bool:
        return name is None or name not in self.engine.maps or self.leader(name) == self.me

    def _on_token(self, sample: zenoh.Sample) -> None:
        parsed = parse_replica_token(str(sample.key_expr))
        if parsed is None:
            return
        zid, name = parsed
        if name not in self.members:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            before = min(self.members[name] | {self.me})
            if alive:
                self.members[name].add(zid)
            elif zid != self.me:
                self.members[name].discard(zid)
            after = min(self.members[name] | {self.me})
        if before != after:
            log.info("map %r: leader %s -> %s%s", name, before, after, " (this instance)" if after == self.me else "")
            if after == self.me and not self._stop.is_set():
                # taking over: first adopt the most advanced state among the live replicas
                self.engine.maps[name].submit(lambda: self._take_over(name), None)

    # ------------------------------------------------------------ updates
    def route_update(self, query: zenoh.Query, name: str | None, reply_key: str, payload: bytes,
                     send_err: Callable[[ErrorCode, str], None]) -> bool:
        """True when the update query was forwarded to the leader (the caller is done)."""
        if name is None or self.is_leader(name):
            return False
        try:
            att = query.attachment
            if att is not None and att.to_bytes() == FORWARDED:
                return False  # the sender thinks this is the leader: apply here, no second hop
        except Exception:
            pass
        leader = self.leader(name)
        answered = [False]
        lock = threading.Lock()

        def on_reply(reply: zenoh.Reply) -> None:
            with lock:
                if answered[0]:
                    return
                answered[0] = True
            try:
                if reply.ok is not None:
                    query.reply(reply_key, reply.ok.payload.to_bytes(), encoding=self.server.encoding)
                elif reply.err is not None:
                    query.reply_err(reply.err.payload.to_bytes(), encoding=self.server.encoding)
            except Exception:
                log.exception("failed to relay the leader's update answer")

        def on_done() -> None:
            with lock:
                missing = not answered[0]
                answered[0] = True
            if missing:
                send_err(ErrorCode.UNKNOWN, f"the update was forwarded to the leader {leader} of map "
                                            f"{name!r}, which did not answer: its outcome is unknown")
            else:
                try:
                    query.drop()
                except Exception:
                    pass

        self.forwarded += 1
        try:
            # indirect: the relay replies to the follower's requester, which must not
            # run (and possibly wait on a congested link) on one of Zenoh's threads
            self.session.get(replica_key(leader, name, "update"),
                             zenoh.handlers.Callback(on_reply, on_done),
                             payload=payload, encoding=self.server.encoding, attachment=FORWARDED,
                             timeout=PEER_TIMEOUT_S)
        except zenoh.ZError as exc:
            with lock:
                answered[0] = True
            send_err(ErrorCode.UNKNOWN, f"cannot forward the update to the leader {leader}: {exc}")
        return True

    # ------------------------------------------------------------ events
    def _event_handler(self, name: str) -> Callable[[zenoh.Sample], None]:
        def on_event(sample: zenoh.Sample) -> None:
            try:
                att = sample.attachment
                source = att.to_bytes().decode() if att is not None else ""
                if source == self.me or self._stop.is_set():
                    return
                event = decode(MapEvent, sample.payload.to_bytes(), max_bytes=limits.MAX_UPDATE_PAYLOAD_BYTES)
            except (DecodeError, UnicodeDecodeError) as exc:
                log.warning("undecodable event on %r: %s", name, exc)
                return
            if not self.engine.maps[name].submit(lambda: self._apply_event(name, event, source), None):
                log.warning("update queue of %r full: event %d dropped (the periodic check catches up)",
                            name, event.version)
        return on_event

    def _apply_event(self, name: str, event: MapEvent, source: str) -> None:
        """Applier thread: apply one replicated version, or catch up on a gap."""
        slot = self.engine.maps[name]
        grid, version = slot.snapshot()
        if event.version <= version:
            return
        if event.version == version + 1 and event.previous_version == version and not event.truncated:
            occ = grid.occupied.copy()
            cost = None if grid.cost is None else grid.cost.copy()
            for cells, value in ((event.occupied, True), (event.freed, False), (event.costs, None)):
                if cells:
                    arr = np.asarray(cells, dtype=np.int64).reshape(len(cells), -1)
                    if (arr < 0).any() or (arr[:, 0] >= occ.shape[0]).any() or (arr[:, 1] >= occ.shape[1]).any():
                        break
                    if value is None:  # cost changes: [row, col, cost]
                        if cost is None:
                            cost = np.zeros(occ.shape, dtype=np.uint8)
                        cost[arr[:, 0], arr[:, 1]] = np.clip(arr[:, 2], 0, 255).astype(np.uint8)
                    else:
                        occ[arr[:, 0], arr[:, 1]] = value
            else:
                new = grid.with_grid(occ, cost)
                if new.free_space_hash() == event.free_space_hash and new.cost_hash() == event.cost_hash:
                    self._install(slot, new, event.version)
                    self.events_applied += 1
                    return
            log.warning("map %r: event %d does not reproduce its free-space hash; fetching the grid",
                        name, event.version)
        self._adopt(name, source or self.leader(name))

    # ------------------------------------------------------------ catch-up
    def _fetch_grid(self, zid: str, name: str) -> tuple[int, str, np.ndarray, np.ndarray | None, str] | None:
        try:
            for reply in self.session.get(replica_key(zid, name, "grid"), timeout=PEER_TIMEOUT_S):
                if reply.ok is None:
                    continue
                doc = unpackb(reply.ok.payload.to_bytes(), max_bytes=limits.MAX_UPDATE_PAYLOAD_BYTES * 2)
                h, w = (int(v) for v in doc["shape"])
                bits = np.frombuffer(doc["bits"], dtype=np.uint8)
                occ = np.unpackbits(bits, count=h * w).astype(bool).reshape(h, w)
                cb = doc.get("cost")
                cost = None if cb is None else np.frombuffer(cb, dtype=np.uint8).reshape(h, w).copy()
                return int(doc["version"]), str(doc["free_space_hash"]), occ, cost, str(doc.get("cost_hash", ""))
        except (zenoh.ZError, DecodeError, KeyError, TypeError, ValueError):
            log.exception("fetching the grid of %r from %s failed", name, zid)
        return None

    def _adopt(self, name: str, zid: str, *, join: bool = False) -> bool:
        """Applier thread: take ``zid``'s grid if it is newer (or, at join, different)."""
        if zid == self.me:
            return False
        got = self._fetch_grid(zid, name)
        if got is None:
            return False
        version, fsh, occ, cost, csh = got
        slot = self.engine.maps[name]
        grid, own = slot.snapshot()
        if occ.shape != grid.occupied.shape:
            log.error("map %r: replica %s serves a %s grid, this one %s: not adopting it",
                      name, zid, occ.shape, grid.occupied.shape)
            return False
        new = grid.with_grid(occ, cost)
        if new.free_space_hash() != fsh or new.cost_hash() != csh:
            log.error("map %r: the grid of replica %s does not match its hash", name, zid)
            return False
        if version > own or (join and (version != own or fsh != grid.free_space_hash()
                                       or csh != grid.cost_hash())):
            self._install(slot, new, version, force=join)
            self.resyncs += 1
            log.info("map %r: adopted version %d from replica %s (was %d)", name, version, zid, own)
            return True
        return False

    def _take_over(self, name: str) -> None:
        """Applier thread: the new leader adopts the most advanced live replica's state."""
        best: tuple[int, str] | None = None
        _grid, own = self.engine.maps[name].snapshot()
        with self.lock:
            others = sorted(self.members[name] - {self.me})
        for zid in others:
            info = self._peer_version(zid, name)
            if info is not None and info > own and (best is None or info > best[0]):
                best = (info, zid)
        if best is not None:
            self._adopt(name, best[1])

    def _peer_version(self, zid: str, name: str) -> int | None:
        try:
            for reply in self.session.get(replica_key(zid, name, "info"), timeout=2.0):
                if reply.ok is not None:
                    return int(unpackb(reply.ok.payload.to_bytes())["version"])
        except (zenoh.ZError, DecodeError, KeyError, TypeError, ValueError):
            pass
        return None

    def _check_loop(self) -> None:
        while not self._stop.wait(CHECK_PERIOD_S):
            for name, slot in self.engine.maps.items():
                leader = self.leader(name)
                if leader == self.me:
                    continue
                theirs = self._peer_version(leader, name)
                if theirs is not None and theirs > slot.snapshot()[1] and not self._stop.is_set():
                    slot.submit(lambda name=name, leader=leader: self._adopt(name, leader), None)  # type: ignore[misc]

    def _install(self, slot: "MapSlot", grid: Any, version: int, *, force: bool = False) -> None:
        """Persist and install ``grid`` as ``version`` (applier thread)."""
        if self.engine.store is not None:
            self.engine.store.save(slot.name, version, grid.occupied, grid.cost)
        if not force:
            slot.install(grid, version)
            return
        # joining: any version, even an older one; nothing has been served yet
        with slot.cond:
            if version <= slot.ready_version:
                slot.ready_version = version - 1
            slot.failed_version = -1
            slot.grid = grid
            slot.version = version
            slot.updates_applied += 1
            slot.cond.notify_all()
        self.engine.cache.purge(lambda k: isinstance(k, tuple) and k[0] == slot.name)

    # ------------------------------------------------------------ queryables
    def _query_handler(self, name: str, kind: str, own_key: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            arrived = time.monotonic()
            try:
                if str(query.key_expr) != own_key and kind != "info":
                    query.drop()
                    return
                payload = query.payload.to_bytes() if query.payload is not None else b""
            except Exception as exc:
                self.server._send(query, None, self.engine.error_response(kind, ErrorCode.UNKNOWN, f"bad query: {exc}"))
                return
            self.server._submit(query, kind, name, own_key, payload, arrived)
        return on_query

    def _status_handler(self, own_key: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            arrived = time.monotonic()
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
            except Exception as exc:
                self.server._send(query, None, self.engine.error_response("status", ErrorCode.UNKNOWN,
                                                                          f"bad query: {exc}"))
                return
            self.server._submit(query, "status", None, own_key, payload, arrived)
        return on_query

    def _grid_handler(self, name: str, own_key: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            try:
                grid, version = self.engine.maps[name].snapshot()
                occ = np.asarray(grid.occupied, dtype=bool)
                data = packb({
                    "protocol": PROTOCOL_VERSION, "map": name, "version": version,
                    "free_space_hash": grid.free_space_hash(), "shape": list(occ.shape),
                    "bits": np.packbits(occ.reshape(-1)).tobytes(),
                    "cost": None if grid.cost is None else grid.cost.tobytes(), "cost_hash": grid.cost_hash(),
                })
                query.reply(own_key, data, encoding=self.server.encoding)
            except Exception:
                log.exception("grid query of %r failed", name)
            finally:
                try:
                    query.drop()
                except Exception:
                    pass
        return on_query
