"""Real processes on loopback for the scale-out tests and bench: one Zenoh router, and
``mu-service`` replicas in client mode connected to it (multicast scouting off, free
ports).  Used by tests/scaleout and bench/scaleout.py."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Router:
    """``zrouter.py`` on a free loopback port."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.proc = subprocess.Popen([sys.executable, str(HERE / "zrouter.py"), self.endpoint],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line.startswith("ready"):
            raise RuntimeError(f"router did not start: {line!r}")
        self.zid = line.split()[1]

    def stop(self) -> None:
        if self.proc.poll() is None:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Replica:
    """One ``python -m mu_service`` in client mode connected to ``router``."""

    def __init__(self, router: Router, tmp: Path, maps: list[str], *extra: str) -> None:
        self.tmp = tmp
        cfg = tmp / f"replica-{free_port()}.json5"
        cfg.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [router.endpoint]}, "listen": {"endpoints": []},
                                   "scouting": {"multicast": {"enabled": False}}}))
        key = tmp / "replica.key"  # one deployment secret for every replica started in ``tmp``
        if not key.exists():
            key.write_bytes(os.urandom(32).hex().encode())
        args = [sys.executable, "-m", "mu_service", "--zenoh-config", str(cfg), "--log-level", "WARNING",
                "--replica-key", str(key)]
        for m in maps:
            args += ["--map", m]
        self.log_path = cfg.with_suffix(".log")
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([*args, *extra], cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=env)
        self.instance: str | None = None

    def wait_ready(self, timeout: float = 60.0) -> str:
        """The instance id, once the service printed that it is ready."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"replica exited with {self.proc.returncode}:\n{self.output()}")
            for line in self.output().splitlines():
                if line.startswith("mu-service: zenoh "):
                    self.instance = line.split()[3]
                if line.startswith("mu-service: ready") and self.instance:
                    return self.instance
            time.sleep(0.05)
        raise TimeoutError(f"replica not ready after {timeout}s:\n{self.output()}")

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
        if not self._log.closed:
            self._log.close()
        return rc

    def kill(self) -> int:
        return self.stop(signal.SIGKILL)
