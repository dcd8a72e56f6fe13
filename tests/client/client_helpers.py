"""Helpers of the client tests: real ``mu-service`` subprocesses on loopback.

Each service listens on its own free port (multicast scouting off) and is reached by
clients connecting to exactly that endpoint, so services of different tests never
see each other.  Readiness is the service's liveliness token, observed through the
client under test (``wait_for_service`` / ``watch_services``), never a sleep.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest
from PIL import Image

from mu_client import PlannerClient

ROOT = Path(__file__).resolve().parents[2]
CAVE_PNG = ROOT / "maps" / "cave.png"
CAVE_YAML = ROOT / "maps" / "cave.yaml"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listening_peer() -> tuple[Any, str]:
    """A Zenoh peer session listening on a free loopback port (multicast scouting off),
    for a test's own queryables (a stand-in for an older or newer service), and its
    endpoint."""
    import json

    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("peer"))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([endpoint]))
    return zenoh.open(c), endpoint


class Service:
    """``python -m mu_service`` on ``tcp/127.0.0.1:{port}``; restartable on the same port."""

    def __init__(self, tmp: Path, maps: list[str], *extra: str, port: int | None = None) -> None:
        self.tmp = tmp
        self.maps = maps
        self.extra = list(extra)
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.runs = 0
        self.start()

    def start(self) -> None:
        args = [sys.executable, "-m", "mu_service"]
        for m in self.maps:
            args += ["--map", m]
        args += ["--listen", self.endpoint, "--log-level", "WARNING", *self.extra]
        self.runs += 1
        self.log_path = self.tmp / f"service-{self.port}-{self.runs}.log"
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(args, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT, env=env)

    def client(self, **kw: Any) -> PlannerClient:
        return PlannerClient(self.endpoint, **kw)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM) -> int:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self._log.close()
        return rc

    def kill(self) -> int:
        return self.stop(signal.SIGKILL)

    def pause(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGCONT)


class Presence:
    """Service instances as seen by a client: appearances and departures, in order."""

    def __init__(self, client: PlannerClient) -> None:
        self.cond = threading.Condition()
        self.events: list[tuple[str, bool]] = []
        self.watch = client.watch_services(self._on)
        for inst in client.services():
            self._on(inst, True)

    def _on(self, inst: str, alive: bool) -> None:
        with self.cond:
            if (inst, alive) not in self.events:
                self.events.append((inst, alive))
            self.cond.notify_all()

    def wait(self, pred: Any, timeout: float = 60.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: pred(self.events), timeout)

    def alive(self) -> set[str]:
        with self.cond:
            out: set[str] = set()
            for inst, up in self.events:
                (out.add if up else out.discard)(inst)
            return out


def ready(svc: Service, map: str = "cave", timeout: float = 60.0) -> PlannerClient:
    """A client of ``svc`` once the service is up (its liveliness token and queryables)."""
    import time

    from mu_client import NoService

    client = svc.client()
    deadline = time.monotonic() + timeout
    while True:
        try:
            # liveliness + matching, in slices so that a crashed service fails fast
            client.wait_for_service(1.0, map=map)
            return client
        except NoService:
            assert svc.proc is not None
            if svc.proc.poll() is not None or time.monotonic() > deadline:
                client.close()
                raise AssertionError(f"service did not come up:\n{svc.output()}") from None


def free_cells(grid: np.ndarray) -> list[tuple[int, int]]:
    """Free cells of the largest 4-connected region (all mutually reachable)."""
    from scipy import ndimage

    labels, _ = ndimage.label(~grid)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return [(int(r), int(c)) for r, c in np.argwhere(labels == int(np.argmax(sizes)))]


def assert_valid_path(plan: Any, grid: np.ndarray, start: Any = None, goal: Any = None) -> None:
    cells = np.asarray(plan.cells)
    assert len(cells) == plan.n_steps + 1
    assert not grid[cells[:, 0], cells[:, 1]].any(), "path crosses an occupied cell"
    steps = np.abs(np.diff(cells, axis=0))
    assert (steps.max(axis=1) == 1).all(), "path moves are not between 8-neighbours"
    if start is not None:
        assert tuple(cells[0]) == tuple(start)
    if goal is not None:
        assert tuple(cells[-1]) == tuple(goal)
