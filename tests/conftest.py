"""Zenoh loopback fixtures shared by the service (and client) tests.

Everything runs on 127.0.0.1 with free ports, multicast scouting off and explicit
endpoints.  The test side opens its Zenoh session first, listening on a free port;
each service subprocess listens on its own free port and also connects to the test
session, so readiness is awaited on the service's liveliness token (a subscriber
with history), never with sleeps.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def zenoh_config(*, listen: list[str] | None = None, connect: list[str] | None = None,
                 mode: str = "peer") -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen or []))
    conf.insert_json5("connect/endpoints", json.dumps(connect or []))
    return conf


class ServiceProcess:
    """A ``python -m mu_service`` subprocess wired to a test session ``hub``."""

    def __init__(self, hub: "Hub", maps: list[str], *extra: str, cwd: Path = ROOT) -> None:
        self.hub = hub
        self.port = free_port()
        self.endpoint = endpoint(self.port)
        args = [sys.executable, "-m", "mu_service"]
        for m in maps:
            args += ["--map", m]
        args += ["--listen", self.endpoint, "--connect", hub.endpoint, "--log-level", "WARNING", *extra]
        self.args = args
        self.log_path = hub.tmp / f"service-{self.port}.log"
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(args, cwd=cwd, stdout=self._log, stderr=subprocess.STDOUT, env=env)
        self.instance: str | None = None

    def wait_ready(self, timeout: float = 60.0) -> str:
        """Block until this process's liveliness token appears; returns its instance id."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited with {self.proc.returncode}:\n{self.output()}")
            inst = self.hub.new_token(timeout=0.5)
            if inst is not None:
                self.instance = inst
                return inst
        raise TimeoutError(f"service not ready after {timeout}s:\n{self.output()}")

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self._log.close()
        if self.instance is not None:
            self.hub.wait_token_gone(self.instance, timeout=10.0)
        return rc

    def kill(self) -> int:
        return self.stop(signal.SIGKILL)


class Hub:
    """The test side's Zenoh session, listening on a free port; tracks service tokens."""

    def __init__(self, tmp: Path) -> None:
        import zenoh

        from mu_schemas import SERVICE_LIVELINESS_GLOB

        self.tmp = tmp
        self.port = free_port()
        self.endpoint = endpoint(self.port)
        self.session = zenoh.open(zenoh_config(listen=[self.endpoint]))
        self._cond = threading.Condition()
        self._alive: set[str] = set()
        self._new: list[str] = []
        self._sub = self.session.liveliness().declare_subscriber(
            SERVICE_LIVELINESS_GLOB, self._on_token, history=True)

    def _on_token(self, sample: Any) -> None:
        import zenoh

        inst = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(inst)
                self._new.append(inst)
            else:
                self._alive.discard(inst)
            self._cond.notify_all()

    def new_token(self, timeout: float) -> str | None:
        with self._cond:
            if not self._new:
                self._cond.wait(timeout)
            return self._new.pop(0) if self._new else None

    def wait_token_gone(self, inst: str, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: inst not in self._alive, timeout)

    def alive(self) -> set[str]:
        with self._cond:
            return set(self._alive)

    def service(self, maps: list[str], *extra: str) -> ServiceProcess:
        svc = ServiceProcess(self, maps, *extra)
        try:
            svc.wait_ready()
        except BaseException:
            svc.stop(signal.SIGKILL)
            raise
        return svc

    def close(self) -> None:
        try:
            self._sub.undeclare()
        finally:
            self.session.close()


@pytest.fixture(scope="session")
def zenoh_hub(tmp_path_factory: pytest.TempPathFactory) -> Any:
    hub = Hub(tmp_path_factory.mktemp("zenoh"))
    yield hub
    hub.close()


@pytest.fixture
def fresh_hub(tmp_path: Path) -> Any:
    """A test session of its own, for a service instance living beside the shared one.

    (With zenoh 1.10, when one of two sessions declaring the same queryable leaves,
    a querier attached to both can wait for the departed one until its timeout, cf.
    eclipse-zenoh/zenoh#2454; a separate hub keeps such instances apart.)
    """
    hub = Hub(tmp_path)
    yield hub
    hub.close()
