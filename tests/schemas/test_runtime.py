"""mu_schemas.runtime: the compact Zenoh runtime the service and the load test default to."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from mu_schemas.runtime import ZENOH_RUNTIME_ENV, apply_runtime, compact_runtime


def test_compact_runtime_hands_every_pool_to_one_runtime():
    r = compact_runtime(2)
    assert r.startswith("(app: (worker_threads: 2)")
    for pool in ("tx", "rx", "net", "acc"):
        assert f"{pool}: (handover: app)" in r
    for bad in (0, -1, 1.5, "2", True):
        with pytest.raises(ValueError):
            compact_runtime(bad)  # type: ignore[arg-type]


def test_apply_runtime_sets_it_unless_the_environment_already_does(monkeypatch):
    monkeypatch.delenv(ZENOH_RUNTIME_ENV, raising=False)
    assert apply_runtime(0) is None and ZENOH_RUNTIME_ENV not in os.environ
    assert apply_runtime(1) == compact_runtime(1) == os.environ[ZENOH_RUNTIME_ENV]
    monkeypatch.setenv(ZENOH_RUNTIME_ENV, "(app: (worker_threads: 3))")
    assert apply_runtime(1) == "(app: (worker_threads: 3))"  # the user's setting wins
    with pytest.raises(ValueError):
        apply_runtime(-1)


QUERY = r"""
import sys, zenoh
ep = sys.argv[1]
def cfg(**kv):
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    for k, v in kv.items():
        c.insert_json5(k, v)
    return c
a = zenoh.open(cfg(**{"listen/endpoints": f'["{ep}"]'}))
def on_q(q):
    with q:
        q.reply(q.key_expr, b"pong")
qa = a.declare_queryable("t/ping", on_q, complete=True)
b = zenoh.open(cfg(**{"connect/endpoints": f'["{ep}"]'}))
import time
for _ in range(100):
    got = [r.ok.payload.to_bytes() for r in b.get("t/ping", timeout=2.0) if r.ok is not None]
    if got:
        break
    time.sleep(0.05)
import os
print(got[0].decode(), len(os.listdir("/proc/self/task")))
b.close(); a.close()
"""


def test_zenoh_accepts_the_compact_runtime_and_uses_fewer_threads():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"

    def run(env_value: str | None) -> tuple[str, int]:
        env = dict(os.environ)
        env.pop(ZENOH_RUNTIME_ENV, None)
        if env_value is not None:
            env[ZENOH_RUNTIME_ENV] = env_value
        out = subprocess.run([sys.executable, "-c", QUERY, ep], env=env, capture_output=True, text=True,
                             timeout=60, check=True).stdout.split()
        return out[0], int(out[1])

    reply, compact = run(compact_runtime(1))
    assert reply == "pong"
    reply, default = run(None)
    assert reply == "pong"
    assert compact < default
