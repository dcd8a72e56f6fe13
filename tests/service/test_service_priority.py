"""The background work runs at a lower OS priority (``mu-service --background-nice``):
the refresh thread and each map's refactorer (and the helper threads they start) get
the engine's ``background_nice``; the request path keeps the process's own."""

from __future__ import annotations

import os
import threading
import time

import pytest

import mu_schemas as s
from mu_service.engine import Engine

from svc_helpers import free_cells

pytestmark = pytest.mark.skipif(not hasattr(os, "setpriority") or not os.path.isdir("/proc/self/task"),
                                reason="per-thread nice values are Linux's")


def _nice(tid: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, tid)


def _refactored(engine: Engine, cave) -> "object":
    """Plan (so the refresh has a field to keep), then update the map and wait for the
    new version's factorization; returns the map's slot."""
    cells = [tuple(int(v) for v in c) for c in free_cells(cave)]
    assert engine.handle("plan", "cave", s.packb({"start": list(cells[0]), "goal": list(cells[-1])})).ok
    r, c = cells[len(cells) // 2]
    ack = engine.handle("update", "cave", s.packb({"set_occupied": [[r, c]]}))
    assert ack.ok, ack.payload
    slot = engine.maps["cave"]
    deadline = time.monotonic() + 60
    while (slot.ready_version < 1 or slot.refactorer_id is None or engine.refresher.native_id is None) \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    assert slot.ready_version >= 1
    return slot


@pytest.mark.parametrize("nice", [7, 0])
def test_background_threads_take_the_background_priority(cave, cave_planner, nice):
    base = _nice(threading.get_native_id())
    engine = Engine(cache_mb=16, background_nice=nice)
    try:
        engine.add_map("cave", cave, planner=cave_planner)
        slot = _refactored(engine, cave)
        want = max(base, min(19, nice))
        assert _nice(slot.refactorer_id) == want
        assert _nice(engine.refresher.native_id) == want
        # the caller's thread (the request path here) keeps the process's priority
        assert _nice(threading.get_native_id()) == base
    finally:
        engine.close()


@pytest.mark.parametrize("value", ["-1", "20"])
def test_background_nice_out_of_range_is_refused_by_name(value, capsys):
    from mu_service.cli import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(["--map", "maps/cave.png", "--background-nice", value])
    assert exc.value.code == 2
    assert f"--background-nice must be within 0..19, got {value}" in capsys.readouterr().err


def test_background_nice_defaults_to_ten():
    from mu_service.cli import parse_args

    assert parse_args(["--map", "maps/cave.png"]).background_nice == 10
