"""mu-service's start-up messages: a taken port before any map loads (with a hint),
the notice while numba compiles the kernels, and no progress bar into a log."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

from mu_service import cli

ROOT = Path(__file__).resolve().parents[2]


def test_a_taken_port_is_reported_before_the_maps_load_with_a_hint(tmp_path):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        endpoint = f"tcp/127.0.0.1:{port}"
        assert cli.port_in_use(endpoint)
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "mu_service", "--map", str(ROOT / "maps" / "cave.png"),
                               "--listen", endpoint], capture_output=True, text=True, timeout=120, cwd=tmp_path)
        elapsed = time.monotonic() - t0
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr
    assert f"{endpoint} is already in use" in err and "--listen tcp/127.0.0.1:7448" in err, err
    assert "Traceback" not in err and "map cave" not in proc.stdout + err, (proc.stdout, err)  # no map loaded
    assert elapsed < 60, elapsed  # a bound for a hung start, not a speed check
    assert not cli.port_in_use("tcp/127.0.0.1:0") and not cli.port_in_use("unixsock-stream//tmp/x")


def test_the_first_start_says_it_compiles(monkeypatch):
    said = []
    monkeypatch.setattr(cli, "_COMPILE_NOTICE_S", 0.0)
    seconds = cli.warm_kernels(said.append)
    deadline = time.monotonic() + 5
    while not said and time.monotonic() < deadline:  # the notice thread may print just after
        time.sleep(0.01)
    assert seconds >= 0 and said and "compiling the planner's kernels" in said[0], said
    assert cli.numba_cache_location() in said[0]


def test_a_start_into_a_log_prints_no_bar_and_no_blank_line(fresh_hub):
    # not a terminal (a log file, systemd, docker): no progress bar, whose end left a blank line
    svc = fresh_hub.service([str(ROOT / "maps" / "cave.png")])
    try:
        deadline = time.monotonic() + 30
        while "mu-service: ready;" not in svc.output() and time.monotonic() < deadline:
            time.sleep(0.05)
        lines = svc.output().splitlines()
        assert any(ln.startswith("mu-service: map cave from ") for ln in lines), lines
        ready = next(i for i, ln in enumerate(lines) if ln.startswith("mu-service: ready;"))
        assert "" not in lines[:ready + 1], lines
        assert not any("factorizing" in ln for ln in lines), lines
    finally:
        svc.stop()
