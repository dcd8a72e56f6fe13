"""The service keeps Zenoh's shared memory off.

Zenoh 1.x enables shared memory by default: the first message over 3 KiB to a peer on
the same host makes the sender create a 16 MiB pool in /dev/shm (its RSS jumped by
16 MiB at a random moment of the soak test), and a receiver maps the segments local
peers hand it.  Neither is wanted from a service whose every peer is untrusted and
whose replies are small.  Here a local peer with Zenoh's defaults (shared memory on)
fetches a goal's field (a reply of tens of KiB) from ``mu-service`` and the service's
process must map nothing in /dev/shm."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import zenoh

from ops_helpers import ROOT, ZCONF, Service, Tokens, free_port
from mu_schemas import keys


def shm_mappings(pid: int) -> list[str]:
    with open(f"/proc/{pid}/maps", encoding="ascii", errors="replace") as fh:
        return [line.strip() for line in fh if "/dev/shm/" in line]


def test_a_large_reply_to_a_local_peer_maps_no_shared_memory(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    conf = zenoh.Config()  # Zenoh's defaults: shared memory enabled
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is True
    hub = zenoh.open(conf)
    tokens = Tokens(hub)
    svc = Service(["--map", str(ROOT / "maps" / "cave.png"), "--listen", ep, "--state-dir", str(tmp_path / "state"),
                   "--log-level", "WARNING"], tmp_path / "service.log")
    try:
        svc.wait_ready(tokens, 0)
        (reply,) = list(hub.get(keys.grid_key("cave"), timeout=10))
        grid = msgpack.unpackb(reply.ok.payload.to_bytes())
        bits = np.unpackbits(np.frombuffer(grid["occupied"], np.uint8))[: grid["height"] * grid["width"]]
        goal = [int(v) for v in np.argwhere(bits.reshape(grid["height"], grid["width"]) == 0)[0]]
        sizes = []
        for _ in range(3):
            (reply,) = list(hub.get(keys.field_key("cave"), payload=msgpack.packb({"goal": goal}), timeout=10))
            assert reply.ok is not None, msgpack.unpackb(reply.err.payload.to_bytes())
            sizes.append(len(reply.ok.payload.to_bytes()))
        assert min(sizes) > 3072, sizes  # over Zenoh's shared-memory threshold
        assert shm_mappings(svc.pid) == []
    finally:
        rc = svc.stop()
        tokens.close()
        hub.close()
    assert rc == 0, svc.output()


def test_the_shipped_service_config_keeps_shared_memory_off():
    conf = zenoh.Config.from_file(str(ZCONF / "service.json5"))
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
