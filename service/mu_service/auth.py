"""Authentication of replica traffic: HMAC-SHA256 with a per-deployment key.

Every instance of a replica set reads the same secret (``mu-service --replica-key
FILE``: a Docker secret or a file mounted read-only; at least 16 bytes, surrounding
whitespace ignored).  Replica messages carry a tag in their Zenoh attachment:

==================  ===========================================================  =====================
message             tag over                                                     attachment
==================  ===========================================================  =====================
MapEvent (put)      ``event``, publisher zid, map, payload                       ``[zid, tag]``
signed reply        ``reply``, replier zid, key, nonce, payload                  ``[zid, tag]``
forwarded update    ``fwd``, sender zid, leader's update key, time, nonce,       ``{fwd, from, t, n,
                    payload                                                      tag}``
==================  ===========================================================  =====================

A *signed query* (per-replica ``info`` and ``grid``, from a replica) carries
``{"n": nonce}``; the replier signs its reply over that fresh nonce, so a recorded reply
cannot be replayed to another query and a session without the key cannot answer in a
replica's name.  Forwarded updates carry their own time and nonce; the leader accepts
each nonce once, within :data:`FORWARD_WINDOW_S` of its time (replica hosts keep their
clocks within that, e.g. with NTP).

Each part is length-prefixed before it is hashed, and each kind of tag has its own
purpose string, so no tag of one kind is valid as another.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import msgpack

__all__ = ["ReplicaKey", "KeyError_", "FORWARD_WINDOW_S", "new_nonce", "pack_attachment", "unpack_attachment"]

#: Shortest accepted secret (bytes).
MIN_SECRET_BYTES = 16
#: A forwarded update's time may differ from the leader's clock by at most this much.
FORWARD_WINDOW_S = 30.0
_NONCE_BYTES = 16


class KeyError_(ValueError):
    """The replica key file is missing, unreadable or too short (message says which)."""


def new_nonce() -> bytes:
    return secrets.token_bytes(_NONCE_BYTES)


def pack_attachment(obj: Any) -> bytes:
    return bytes(msgpack.packb(obj, use_bin_type=True))


def unpack_attachment(data: bytes | None) -> Any:
    """The decoded attachment, or None when it is absent or not small msgpack."""
    if not data or len(data) > 1024:
        return None
    try:
        return msgpack.unpackb(data, raw=False, max_bin_len=256, max_str_len=256, max_array_len=8,
                               max_map_len=8)
    except Exception:
        return None


class ReplicaKey:
    """The deployment's replica secret; signs and verifies tags."""

    def __init__(self, secret: bytes) -> None:
        secret = secret.strip()
        if len(secret) < MIN_SECRET_BYTES:
            raise KeyError_(f"the replica key has {len(secret)} bytes; at least {MIN_SECRET_BYTES} are needed "
                            f"(e.g. `head -c 32 /dev/urandom | base64 > replica.key`)")
        self._secret = secret
        #: forwarded-update nonces seen, with their time (replay protection)
        self._seen: OrderedDict[bytes, float] = OrderedDict()
        self._lock = threading.Lock()

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> "ReplicaKey":
        p = Path(path)
        try:
            data = p.read_bytes()
        except OSError as exc:
            raise KeyError_(f"cannot read the replica key file {p}: {exc.strerror or exc}") from None
        try:
            return cls(data)
        except KeyError_ as exc:
            raise KeyError_(f"{p}: {exc}") from None

    def fingerprint(self) -> str:
        """A short public id of the key (logs: do two instances share it?)."""
        return hashlib.sha256(b"mu-replica-key-id\0" + self._secret).hexdigest()[:12]

    def tag(self, purpose: str, *parts: bytes | str | int | float) -> bytes:
        mac = hmac.new(self._secret, digestmod=hashlib.sha256)
        mac.update(purpose.encode() + b"\0")
        for part in parts:
            if isinstance(part, str):
                part = part.encode()
            elif isinstance(part, (int, float)):
                part = repr(part).encode()
            mac.update(len(part).to_bytes(8, "big"))
            mac.update(part)
        return mac.digest()

    def check(self, tag: Any, purpose: str, *parts: bytes | str | int | float) -> bool:
        return isinstance(tag, bytes) and hmac.compare_digest(tag, self.tag(purpose, *parts))

    # ------------------------------------------------------------ forwarded updates
    def forward_attachment(self, sender: str, leader_key: str, payload: bytes) -> tuple[bytes, bytes]:
        """(attachment, nonce): the leader tags its acknowledgement over that nonce."""
        t, n = time.time(), new_nonce()
        return pack_attachment({"fwd": 1, "from": sender, "t": t, "n": n,
                                "tag": self.tag("fwd", sender, leader_key, t, n, payload)}), n

    def check_forward(self, attachment: bytes | None, key: str, payload: bytes) -> tuple[str, bytes] | None:
        """(sender zid, nonce) when ``attachment`` is an authentic, fresh, first-seen
        forwarded-update attachment for ``key`` and ``payload``; else None."""
        doc = unpack_attachment(attachment)
        if not isinstance(doc, dict) or doc.get("fwd") != 1:
            return None
        sender, t, n = doc.get("from"), doc.get("t"), doc.get("n")
        if not isinstance(sender, str) or not isinstance(t, float) or not isinstance(n, bytes):
            return None
        if not self.check(doc.get("tag"), "fwd", sender, key, t, n, payload):
            return None
        now = time.time()
        if abs(now - t) > FORWARD_WINDOW_S:
            return None
        with self._lock:
            while self._seen and next(iter(self._seen.values())) < now - 2 * FORWARD_WINDOW_S:
                self._seen.popitem(last=False)
            if n in self._seen:
                return None  # a replay
            self._seen[n] = now
        return sender, n

    # ------------------------------------------------------------ signed replies
    def reply_attachment(self, replier: str, key: str, nonce: bytes, payload: bytes) -> bytes:
        return pack_attachment([replier, self.tag("reply", replier, key, nonce, payload)])

    def check_reply(self, attachment: bytes | None, replier: str, key: str, nonce: bytes, payload: bytes) -> bool:
        doc = unpack_attachment(attachment)
        return (isinstance(doc, list) and len(doc) == 2 and doc[0] == replier
                and self.check(doc[1], "reply", replier, key, nonce, payload))

    # ------------------------------------------------------------ events
    def event_attachment(self, publisher: str, name: str, payload: bytes) -> bytes:
        return pack_attachment([publisher, self.tag("event", publisher, name, payload)])

    def check_event(self, attachment: bytes | None, name: str, payload: bytes) -> str | None:
        """The publisher's zid when the event's tag is valid; else None."""
        doc = unpack_attachment(attachment)
        if not (isinstance(doc, list) and len(doc) == 2 and isinstance(doc[0], str)):
            return None
        return doc[0] if self.check(doc[1], "event", doc[0], name, payload) else None
