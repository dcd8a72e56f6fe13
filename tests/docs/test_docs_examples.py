"""Every ```python block of README.md and docs/*.md runs as written against
``mu-service --map maps/cave.png`` (one service, the blocks in document order, each in
its own interpreter from the repository root), and every file the docs name under
``docker/`` exists.

The one change: the service listens on a free port instead of 7447, so that the suite
can run beside another service; the blocks' ``tcp/127.0.0.1:7447`` and the client's
default endpoint are pointed at it."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mu_client import PlannerClient

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
DEFAULT = "tcp/127.0.0.1:7447"


def blocks() -> list[tuple[str, int, str]]:
    out = []
    for path in DOCS:
        text = path.read_text(encoding="utf-8")
        for m in re.finditer(r"^```python\n(.*?)^```", text, re.S | re.M):
            out.append((path.relative_to(ROOT).as_posix(), text[:m.start()].count("\n") + 1, m.group(1)))
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    log = tmp_path_factory.mktemp("docs") / "service.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "mu_service", "--map", "maps/cave.png", "--listen", endpoint,
                                 "--log-level", "WARNING"], cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    try:
        with PlannerClient(endpoint) as c:
            c.wait_for_service(120, map="cave")
        yield endpoint
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_the_docs_have_python_examples():
    found = {where for where, _line, _code in blocks()}
    assert {"README.md", "docs/client.md", "docs/protocol.md"} <= found, found


def test_every_python_block_runs_against_the_cave_service(service):
    preamble = f"import mu_client._transport as _t; _t.DEFAULT_ENDPOINT = {service!r}\n"
    failures = []
    for where, line, code in blocks():
        src = preamble + code.replace(DEFAULT, service)
        proc = subprocess.run([sys.executable, "-c", src], cwd=ROOT, capture_output=True, text=True, timeout=120,
                              env=dict(os.environ, PYTHONUNBUFFERED="1"))
        printed_error = any(ln.startswith("error") for ln in proc.stdout.splitlines())
        if proc.returncode != 0 or printed_error:
            failures.append(f"{where}:{line} exit {proc.returncode}\n{proc.stdout[-800:]}{proc.stderr[-2000:]}")
    assert not failures, "\n\n".join(failures)


def test_every_docker_file_the_docs_name_exists():
    named = set()
    for path in [*DOCS, ROOT / "docker" / "compose.yaml", *(ROOT / "docker" / "zenoh").glob("*.json5")]:
        named |= set(re.findall(r"docker/(?:zenoh/)?[\w.-]+\.(?:json5|yaml|txt)|\bzenoh/[\w.-]+\.json5",
                                path.read_text(encoding="utf-8")))
    missing = sorted(n for n in named if not (ROOT / (n if n.startswith("docker/") else f"docker/{n}")).exists())
    assert not missing, missing
