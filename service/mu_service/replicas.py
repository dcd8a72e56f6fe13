"""Scale-out: per-replica keys, an authenticated replica set, a leader per map.

Several ``mu-service`` instances may serve the same map (replicas).  Besides the
shared keys ``mu/maps/{map}/...`` (unchanged), every instance serves its maps under
its own Zenoh id, ``mu/replicas/{zid}/maps/{map}/{plan|info|field|grid|update}``,
its status under ``mu/replicas/{zid}/status``, and declares a liveliness token
``mu/replicas/{zid}/maps/{map}`` per map once it is ready.  Clients discover the
replicas of a map from the tokens and balance over them (``mu_client``).

**Only who holds the replica key counts** (``--replica-key FILE``, the same secret
on every instance of the deployment; :mod:`mu_service.auth`).  Without a key an
instance is a *single instance*: it never defers to anyone, applies every update
itself, subscribes to no other instance's events and ignores forwarded-update
attachments, so no session can change its maps, versions or leader except by an
ordinary update (which the deployment's ACL governs).  With a key:

* **Members.** A liveliness token is only a claim.  An instance becomes a member of a
  map's replica set once it answers a *signed query* (a fresh nonce; the reply's tag
  covers the replier's zid, the key, the nonce and the payload) on its own
  ``.../info`` key.  Tokens are re-checked once a second against the live tokens;
  a member whose token is gone, or a leader that fails three checks in a row, is
  dropped (it joins again when it proves itself again).
* **Leader rule.** The leader of a map is the member with the smallest zid (string
  order), this instance included.  Only the leader applies updates:

  - a ``put`` on ``mu/maps/{map}/update`` reaches every replica's subscriber; the
    followers ignore it;
  - an update *query* that reaches a follower is forwarded to the leader's
    per-replica update key with a tagged attachment (sender, time, nonce, payload);
    the leader's answer is relayed.  The leader applies a forwarded update only when
    the tag is valid, the time within 30 s of its clock and the nonce new (no replay);
    an instance that receives an authentic forward but is not the leader (a moment of
    disagreement) answers ``OVERLOADED`` (not applied, retry) and never applies it.

* **Followers** apply only the leader's ``MapEvent`` s (the tag in the attachment
  names the publisher) in version order, on the map's applier thread: an event that
  continues their version and is not truncated is applied cell by cell and checked
  against its ``free_space_hash``; a gap, a truncated event or a hash mismatch
  fetches the grid from the leader by a signed grid query, checked against its hash.
  Once a second every follower also compares its version with the leader's (signed)
  and catches up when behind.  Versions never exceed ``limits.MAX_VERSION``.

**Joining** replicas adopt the current leader's grid and version before they declare
any queryable; a replica that **becomes leader** (the old one left) first adopts the
most advanced version among the members.  See docs/protocol.md ("Replicas") for the
guarantees and the failover edge cases.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import zenoh

from mu_schemas import DecodeError, ErrorCode, MapEvent, MapGrid, decode, events_key, unpackb
from mu_schemas import limits
from mu_schemas.keys import (
    REPLICA_TOKEN_GLOB,
    parse_replica_token,
    replica_key,
    replica_status_key,
    replica_token_glob,
    replica_token_key,
)
from mu_service.auth import ReplicaKey, new_nonce, pack_attachment, unpack_attachment

if TYPE_CHECKING:
    from mu_service.engine import MapSlot
    from mu_service.server import Server

__all__ = ["ReplicaManager"]

log = logging.getLogger("mu_service.replicas")

#: Seconds between a replica's membership and version checks.
CHECK_PERIOD_S = 1.0
#: Timeout of replica-to-replica queries (grid fetch, forwarded update).
PEER_TIMEOUT_S = 10.0
#: Timeout of a membership proof or a version check.
PROOF_TIMEOUT_S = 2.0
#: Failed version checks in a row after which the leader is dropped from the members.
LEADER_MISSES = 3
#: Unproven tokens challenged per map and check (a flood of fake tokens costs this much).
MAX_CHALLENGES = 32


class ReplicaManager:
    """The replica side of a :class:`~mu_service.server.Server` (one per server)."""

    def __init__(self, server: "Server", key: ReplicaKey | None) -> None:
        self.server = server
        assert server.session is not None
        self.session: zenoh.Session = server.session
        self.engine = server.engine
        self.me = server.instance
        self.key = key
        self.lock = threading.Lock()
        #: proven members (zids, this one included once its token is up) per served map
        self.members: dict[str, set[str]] = {name: set() for name in self.engine.maps}
        self._misses: dict[str, int] = {name: 0 for name in self.engine.maps}
        self._warned: set[tuple[str, str]] = set()
        self._entities: list[Any] = []
        self._tokens: list[Any] = []
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._checker: threading.Thread | None = None
        #: counters (for tests and logs)
        self.forwarded = 0
        self.events_applied = 0
        self.resyncs = 0
        self.rejected = 0  # events, forwards and replies whose tag did not check, ignored tokens

    # ------------------------------------------------------------ lifecycle
    def join(self) -> None:
        """Before serving: find and prove the replica set, adopt the leader's state."""
        s = self.session
        # the liveliness get first: right after a liveliness subscriber is declared, a get
        # may be answered from its still incomplete local view (zenoh 1.10)
        live = {name: self._live_tokens(name) for name in self.engine.maps}
        self._entities.append(s.liveliness().declare_subscriber(
            REPLICA_TOKEN_GLOB, zenoh.handlers.Callback(self._on_token, indirect=False), history=True))
        if self.key is None:
            for name, zids in live.items():
                for zid in zids - {self.me}:
                    self._warn_unkeyed(zid, name)
            return
        for name in self.engine.maps:
            self._entities.append(s.declare_subscriber(
                events_key(name), zenoh.handlers.Callback(self._event_handler(name), indirect=False)))
        for name in self.engine.maps:
            proven = self._prove(name, live[name] - {self.me})
            with self.lock:
                self.members[name] |= set(proven)
            if not proven:
                continue
            leader = min(proven)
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
            for kind in ("plan", "info", "field", "grid", "update", "validate"):
                key = replica_key(self.me, name, kind)
                self._entities.append(s.declare_queryable(key, self._query_handler(name, kind, key), complete=True))
        key = replica_status_key(self.me)
        self._entities.append(s.declare_queryable(key, self._status_handler(key), complete=True))
        for name in self.engine.maps:
            self._tokens.append(s.liveliness().declare_token(replica_token_key(self.me, name)))
            with self.lock:
                self.members[name].add(self.me)
        if self.key is not None:
            self._checker = threading.Thread(target=self._check_loop, name="mu-replica-check", daemon=True)
            self._checker.start()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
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
    def _live_tokens(self, name: str) -> set[str]:
        out: set[str] = set()
        try:
            for reply in self.session.liveliness().get(replica_token_glob(name), timeout=2.0):
                if reply.ok is not None:
                    parsed = parse_replica_token(str(reply.ok.key_expr))
                    if parsed is not None:
                        out.add(parsed[0])
        except zenoh.ZError:
            log.exception("liveliness get of the replicas of %r failed", name)
        return out

    def leader(self, name: str) -> str:
        with self.lock:
            return min(self.members.get(name, set()) | {self.me})

    def is_leader(self, name: str | None) -> bool:
        return (self.key is None or name is None or name not in self.engine.maps
                or self.leader(name) == self.me)

    def _warn_unkeyed(self, zid: str, name: str) -> None:
        if (zid, name) not in self._warned:
            self._warned.add((zid, name))
            log.warning("instance %s also serves map %r; without --replica-key this instance does not "
                        "synchronize with it (each applies the updates it receives)", zid, name)

    def _on_token(self, sample: zenoh.Sample) -> None:
        """A token appeared or left: look again now (the check loop does the work)."""
        parsed = parse_replica_token(str(sample.key_expr))
        if parsed is None or parsed[1] not in self.members or parsed[0] == self.me:
            return
        if self.key is None:
            if sample.kind == zenoh.SampleKind.PUT:
                self._warn_unkeyed(*parsed)
            return
        self._wake.set()

    def _signed_get(self, zid: str, name: str, kind: str, timeout: float) -> bytes | None:
        """The payload of ``zid``'s reply to a signed ``kind`` query, if it proves the key."""
        assert self.key is not None
        try:
            key = replica_key(zid, name, kind)
        except ValueError:
            return None
        nonce = new_nonce()
        try:
            # every matching queryable (another session may declare one on this key) and
            # no consolidation: the authentic reply is among those received
            for reply in self.session.get(key, attachment=pack_attachment({"n": nonce}), timeout=timeout,
                                          target=zenoh.QueryTarget.ALL,
                                          consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is None:
                    continue
                payload = reply.ok.payload.to_bytes()
                att = reply.ok.attachment
                if self.key.check_reply(att.to_bytes() if att is not None else None, zid, key, nonce, payload):
                    return payload
                self.rejected += 1
                log.warning("map %r: a reply on %s does not prove the replica key; ignored", name, key)
        except zenoh.ZError:
            log.debug("signed %s query to %s failed", kind, zid, exc_info=True)
        return None

    def _peer_version(self, zid: str, name: str) -> int | None:
        """``zid``'s version of ``name``, from a signed info reply (None: no proof)."""
        data = self._signed_get(zid, name, "info", PROOF_TIMEOUT_S)
        if data is None:
            return None
        try:
            version = unpackb(data)["version"]
        except (DecodeError, KeyError, TypeError):
            return None
        return version if isinstance(version, int) and 0 <= version <= limits.MAX_VERSION else None

    def _prove(self, name: str, zids: set[str]) -> dict[str, int]:
        """The versions of those of ``zids`` that prove the key (signed info, in parallel)."""
        out: dict[str, int] = {}
        lock = threading.Lock()

        def one(zid: str) -> None:
            version = self._peer_version(zid, name)
            if version is not None:
                with lock:
                    out[zid] = version
            elif (zid, name) not in self._warned:
                self._warned.add((zid, name))
                self.rejected += 1
                log.warning("map %r: the replica token of %s does not prove the replica key; ignored", name, zid)

        threads = [threading.Thread(target=one, args=(z,), daemon=True) for z in sorted(zids)[:MAX_CHALLENGES]]
        for t in threads:
            t.start()
        for t in threads:
            t.join(PROOF_TIMEOUT_S + 1.0)
        return out

    def _reconcile(self, name: str) -> None:
        """Members := proven instances whose token is live; a silent leader is dropped."""
        live = self._live_tokens(name)
        with self.lock:
            known = set(self.members[name])
            before = min(known | {self.me})
        gone = known - live - {self.me}
        fresh = self._prove(name, live - known - {self.me}) if live - known - {self.me} else {}
        leader = min((known - gone) | {self.me})
        if leader != self.me and leader not in fresh:
            if self._peer_version(leader, name) is None:
                self._misses[name] += 1
                if self._misses[name] >= LEADER_MISSES:
                    log.warning("map %r: leader %s failed %d checks in a row; dropping it", name, leader,
                                self._misses[name])
                    gone.add(leader)
                    self._misses[name] = 0
            else:
                self._misses[name] = 0
        with self.lock:
            self.members[name] -= gone
            self.members[name] |= set(fresh)
            after = min(self.members[name] | {self.me})
        if before != after:
            log.info("map %r: leader %s -> %s%s", name, before, after, " (this instance)" if after == self.me else "")
            if after == self.me and not self._stop.is_set():
                # taking over: first adopt the most advanced state among the members
                self.engine.maps[name].submit(lambda: self._take_over(name), None)

    # ------------------------------------------------------------ updates
    def route_update(self, query: zenoh.Query, name: str | None, reply_key: str, payload: bytes,
                     send_err: Callable[[ErrorCode, str], None]
                     ) -> tuple[bool, Callable[[bytes], bytes] | None]:
        """``(True, None)`` when the update query is answered here without applying it
        (forwarded to the leader, or refused); ``(False, signer)``: apply it here (this
        is the leader), and tag the acknowledgement with ``signer`` when it is not None
        (an authentic forward: the forwarding follower checks the tag)."""
        if self.key is None or name is None or name not in self.engine.maps:
            return False, None
        try:
            att = query.attachment
            raw = att.to_bytes() if att is not None else None
        except Exception:
            raw = None
        own_update = replica_key(self.me, name, "update")
        fwd = self.key.check_forward(raw, own_update, payload) if raw is not None else None
        if fwd is not None:
            if self.is_leader(name):
                key, me = self.key, self.me
                nonce = fwd[1]
                return False, lambda ack: key.reply_attachment(me, own_update, nonce, ack)
            send_err(ErrorCode.OVERLOADED, f"this instance is not the leader of map {name!r} (leadership is "
                                           f"changing): the update was not applied; retry")
            return True, None
        if raw is not None and isinstance(unpack_attachment(raw), dict):
            self.rejected += 1  # a forged or replayed forward: routed as an ordinary update
        if self.is_leader(name):
            return False, None
        leader = self.leader(name)
        target = replica_key(leader, name, "update")
        attachment, nonce = self.key.forward_attachment(self.me, target, payload)
        key = self.key
        relayed = [False]
        errors: list[bytes] = []
        lock = threading.Lock()

        def on_reply(reply: zenoh.Reply) -> None:
            # only the leader's tagged acknowledgement is relayed at once; an error reply
            # cannot carry a tag, so it is relayed only if no acknowledgement comes
            try:
                if reply.ok is not None:
                    data = reply.ok.payload.to_bytes()
                    att = reply.ok.attachment
                    if not key.check_reply(att.to_bytes() if att is not None else None, leader, target, nonce,
                                           data):
                        self.rejected += 1
                        log.warning("map %r: an untagged acknowledgement on %s; ignored", name, target)
                        return
                    with lock:
                        if relayed[0]:
                            return
                        relayed[0] = True
                    query.reply(reply_key, data, encoding=self.server.encoding)
                elif reply.err is not None:
                    with lock:
                        errors.append(reply.err.payload.to_bytes())
            except Exception:
                log.exception("failed to relay the leader's update answer")

        def on_done() -> None:
            with lock:
                done = relayed[0]
                relayed[0] = True
            if done:
                try:
                    query.drop()
                except Exception:
                    pass
            elif errors:
                try:
                    query.reply_err(errors[0], encoding=self.server.encoding)
                except Exception:
                    log.exception("failed to relay the leader's update error")
                finally:
                    try:
                        query.drop()
                    except Exception:
                        pass
            else:
                send_err(ErrorCode.UNKNOWN, f"the update was forwarded to the leader {leader} of map "
                                            f"{name!r}, which did not answer: its outcome is unknown")

        self.forwarded += 1
        try:
            # indirect: the relay replies to the follower's requester, which must not
            # run (and possibly wait on a congested link) on one of Zenoh's threads
            self.session.get(target, zenoh.handlers.Callback(on_reply, on_done),
                             payload=payload, encoding=self.server.encoding, attachment=attachment,
                             target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=PEER_TIMEOUT_S)
        except zenoh.ZError as exc:
            with lock:
                relayed[0] = True
            send_err(ErrorCode.UNKNOWN, f"cannot forward the update to the leader {leader}: {exc}")
        return True, None

    # ------------------------------------------------------------ events
    def _event_handler(self, name: str) -> Callable[[zenoh.Sample], None]:
        def on_event(sample: zenoh.Sample) -> None:
            if self._stop.is_set() or self.key is None:
                return
            try:
                att = sample.attachment
                payload = sample.payload.to_bytes()
                source = self.key.check_event(att.to_bytes() if att is not None else None, name, payload)
                if source is None:
                    self.rejected += 1
                    log.warning("map %r: an event without a valid replica tag; ignored", name)
                    return
                if source == self.me:
                    return
                if source != self.leader(name):
                    log.info("map %r: an event of %s, which is not the leader; ignored", name, source)
                    return
                event = decode(MapEvent, payload, max_bytes=limits.MAX_UPDATE_PAYLOAD_BYTES)
            except (DecodeError, UnicodeDecodeError) as exc:
                log.warning("undecodable event on %r: %s", name, exc)
                return
            if not 0 <= event.previous_version < event.version <= limits.MAX_VERSION:
                self.rejected += 1
                log.warning("map %r: an event with versions %d -> %d; ignored", name, event.previous_version,
                            event.version)
                return
            if not self.engine.maps[name].submit(lambda: self._apply_event(name, event), None):
                log.warning("update queue of %r full: event %d dropped (the periodic check catches up)",
                            name, event.version)
        return on_event

    def _apply_event(self, name: str, event: MapEvent) -> None:
        """Applier thread: apply one of the leader's versions, or catch up on a gap."""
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
        self._adopt(name, self.leader(name))

    # ------------------------------------------------------------ catch-up
    def _fetch_grid(self, zid: str, name: str) -> MapGrid | None:
        data = self._signed_get(zid, name, "grid", PEER_TIMEOUT_S)
        if data is None:
            return None
        try:
            grid = decode(MapGrid, data, max_bytes=limits.MAX_UPDATE_PAYLOAD_BYTES)
        except DecodeError as exc:
            log.error("map %r: the grid of %s is undecodable: %s", name, zid, exc.message)
            return None
        if grid.map != name or not 0 <= grid.version <= limits.MAX_VERSION:
            log.error("map %r: the grid of %s names map %r at version %d; not adopting it",
                      name, zid, grid.map, grid.version)
            return None
        return grid

    def _adopt(self, name: str, zid: str, *, join: bool = False) -> bool:
        """Applier thread: take ``zid``'s grid if it is newer (or, at join, different)."""
        if zid == self.me:
            return False
        got = self._fetch_grid(zid, name)
        if got is None:
            return False
        slot = self.engine.maps[name]
        grid, own = slot.snapshot()
        h, w = grid.occupied.shape
        if (got.height, got.width) != (h, w) or len(got.occupied) != (h * w + 7) // 8:
            log.error("map %r: replica %s serves a %dx%d grid, this one %dx%d: not adopting it",
                      name, zid, got.height, got.width, h, w)
            return False
        occ = np.unpackbits(np.frombuffer(got.occupied, dtype=np.uint8), count=h * w).astype(bool).reshape(h, w)
        if got.cost is not None and len(got.cost) != h * w:
            log.error("map %r: replica %s serves a cost layer of %d cells for %dx%d", name, zid, len(got.cost), h, w)
            return False
        cost = None if got.cost is None else np.frombuffer(got.cost, dtype=np.uint8).reshape(h, w).copy()
        new = grid.with_grid(occ, cost)
        if new.free_space_hash() != got.free_space_hash or new.cost_hash() != got.cost_hash:
            log.error("map %r: the grid of replica %s does not match its hash", name, zid)
            return False
        if got.version > own or (join and (got.version != own or got.free_space_hash != grid.free_space_hash()
                                           or got.cost_hash != grid.cost_hash())):
            self._install(slot, new, got.version, force=join)
            self.resyncs += 1
            log.info("map %r: adopted version %d from replica %s (was %d)", name, got.version, zid, own)
            return True
        return False

    def _take_over(self, name: str) -> None:
        """Applier thread: the new leader adopts the most advanced member's state."""
        _grid, own = self.engine.maps[name].snapshot()
        with self.lock:
            others = set(self.members[name]) - {self.me}
        versions = self._prove(name, others) if others else {}
        ahead = [(v, z) for z, v in versions.items() if v > own]
        if ahead:
            self._adopt(name, max(ahead)[1])

    def _check_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(CHECK_PERIOD_S)
            self._wake.clear()
            if self._stop.is_set():
                return
            for name, slot in self.engine.maps.items():
                try:
                    self._reconcile(name)
                    leader = self.leader(name)
                    if leader == self.me:
                        continue
                    theirs = self._peer_version(leader, name)
                    if theirs is not None and theirs > slot.snapshot()[1] and not self._stop.is_set():
                        slot.submit(lambda name=name, leader=leader: self._adopt(name, leader), None)  # type: ignore[misc]
                except Exception:
                    log.exception("replica check of %r failed", name)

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
            slot.grid = slot.staged_grid = grid
            slot.version = slot.staged_version = version
            slot.updates_applied += 1
            slot.cond.notify_all()
        self.engine.cache.purge(lambda k: isinstance(k, tuple) and k[0] == slot.name)

    # ------------------------------------------------------------ queryables
    def _query_handler(self, name: str, kind: str, own_key: str) -> Callable[[zenoh.Query], None]:
        engine, server = self.engine, self.server

        def on_query(query: zenoh.Query) -> None:
            arrived = time.monotonic()
            try:
                key = str(query.key_expr)
                payload = query.payload.to_bytes() if query.payload is not None else b""
                att = query.attachment
                raw = att.to_bytes() if att is not None else None
            except Exception as exc:
                server._send(query, None, engine.error_response(kind, ErrorCode.UNKNOWN, f"bad query: {exc}"))
                return
            if key != own_key and kind != "info":
                # a glob over the replicas: as on the shared keys, INVALID_REQUEST
                server._send(query, None, engine.handle(kind, key, payload))
                return
            doc = unpack_attachment(raw) if raw is not None and kind in ("info", "grid") else None
            nonce = doc.get("n") if isinstance(doc, dict) else None
            if isinstance(nonce, bytes) and self.key is not None:
                # a signed query (a replica's proof or catch-up): answered here, at once
                # (the newest persisted version: one staged while its factorization is
                # awaited is acknowledged soon, and never rolled back)
                resp = engine.handle(kind, name, payload, arrived, staged=True)
                attachment = self.key.reply_attachment(self.me, own_key, nonce, resp.payload) if resp.ok else None
                server._send(query, own_key, resp, attachment=attachment)
                return
            server._submit(query, kind, name, own_key, payload, arrived)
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
