"""After the start's warm-ups, a map update and the background refresh compile nothing.

``mu_service.cli.warm_kernels`` loads (on a first start: compiles) the planner's numba
kernels before the service says it is ready, and ``warm_update_kernels`` (on a thread,
once it is ready) those of map updates and the background refresh.  A first start once
left the latter out: the first map update after it then waited 8.9 s for the compiler,
longer than a plan's default deadline.  The check runs in a fresh interpreter (kernels
are loaded per process) and compares every numba dispatcher's signatures before and
after a real update, its refactorization, a plan whose path it cut (a lazy field), a
batched refresh and a plan on cave."""

from __future__ import annotations

import json
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

_PROBE = r"""
import json, sys, time
import numba.core.registry
from mu_service.cli import warm_kernels, warm_update_kernels
warm_kernels(lambda *a: None)
warm_update_kernels()
import mu_schemas as s
from mu_service.engine import Engine
from mu_service.planner import GridMap, Planner

def signatures():
    out = {}
    for name, mod in list(sys.modules.items()):
        if not name.startswith("mu_service"):
            continue
        for attr, obj in list(vars(mod).items()):
            if isinstance(obj, numba.core.registry.CPUDispatcher):
                out[f"{name}.{attr}"] = len(obj.signatures)
    return out

grid = GridMap.load(sys.argv[1])
engine = Engine(cache_mb=8, refresh_cpu=1.0)
engine.add_map("cave", grid, planner=Planner(grid))
paths = []
for goal in ([10, 53], [3, 49], [42, 36]):  # fields for the refresh to re-solve as one batch
    rep = engine.handle("plan", "cave", s.packb({"start": [45, 10], "goal": goal}))
    assert rep.ok
    paths.append(s.unpackb(rep.payload)["cells"])
cut = paths[0][len(paths[0]) // 2]
before = signatures()
with engine.refresher._cond:  # the refresh waits: the cut plan below climbs a lazy field
    ack = engine.handle("update", "cave", s.packb({"set_occupied": [cut, [28, 21]]}))
    assert ack.ok and s.unpackb(ack.payload)["version"] == 1, s.unpackb(ack.payload)
    engine.maps["cave"].wait_ready(1, time.monotonic() + 120)
    assert engine.handle("plan", "cave", s.packb({"start": [45, 10], "goal": [10, 53]})).ok
    assert engine.lazy_fields.plans == 1
assert engine.refresher.wait_idle(120)
batches = engine.refresher.batches
assert engine.handle("plan", "cave", s.packb({"start": [14, 12], "goal": [10, 53]})).ok
after = signatures()
engine.close()
print(json.dumps({"batches": batches, "new": {k: (before.get(k, 0), v) for k, v in after.items()
                                              if v > before.get(k, 0)}}))
"""


def test_a_first_update_after_the_warm_up_compiles_nothing():
    out = subprocess.run([sys.executable, "-c", _PROBE, str(ROOT / "maps" / "cave.png")], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["batches"] >= 1  # the refresh did solve a batch (so its kernels were used)
    assert got["new"] == {}, f"kernels compiled or loaded after the warm-up: {got['new']}"


def test_the_service_warms_the_update_kernels_once_ready():
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    proc = subprocess.Popen([sys.executable, "-m", "mu_service", "--map", str(ROOT / "maps" / "cave.png"),
                             "--listen", endpoint], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env={**__import__("os").environ, "PYTHONUNBUFFERED": "1"})
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    threading.Thread(target=lambda: [lines.put(ln) for ln in proc.stdout], daemon=True).start()  # type: ignore[union-attr]
    seen: list[str] = []
    try:
        deadline = time.monotonic() + 300
        while not any("update and refresh kernels ready in" in ln for ln in seen):
            try:
                seen.append(lines.get(timeout=max(0.1, deadline - time.monotonic())))
            except queue.Empty:
                raise AssertionError(f"no warm-up line within 300 s: {seen}") from None
        ready = [i for i, ln in enumerate(seen) if ln.startswith("mu-service: ready")]
        assert ready and ready[0] < len(seen) - 1, seen  # after the ready line: it does not delay the start
        assert not any("'warm-up'" in ln for ln in seen), seen  # its tiny map's own lines stay out of the log
    finally:
        proc.terminate()
        proc.wait(timeout=30)
