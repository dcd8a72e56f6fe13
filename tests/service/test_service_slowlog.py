"""The slow-plan log (``mu-service --log-slow-ms``): where a slow plan's time went.

Thresholds of a microsecond make every plan "slow", so the records are deterministic;
the refactorer is held back with ``MapSlot.refactor_lock`` where a wait is needed."""

from __future__ import annotations

import logging
import subprocess
import sys

import pytest

import mu_schemas as s
from mu_service.engine import Engine

from svc_helpers import CAVE, reachable_pairs


def plan(engine, start, goal, cached_only=False, **kw):
    return engine.handle("plan", "cave", s.packb({"start": list(start), "goal": list(goal), **kw}),
                         cached_only=cached_only)


def slow_records(caplog):
    return [r.getMessage() for r in caplog.records if r.getMessage().startswith("slow plan on 'cave'")]


@pytest.fixture
def engine(cave, cave_planner):
    e = Engine(cache_mb=16, refresh_cpu=0.0, slow_plan_ms=1e-3, ack_wait_ms=0.0)
    e.add_map("cave", cave, planner=cave_planner)
    yield e
    e.close()


def test_a_plan_that_solves_its_field_is_logged_with_the_solve(engine, cave, cave_planner, caplog):
    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=5, min_steps=20)
    with caplog.at_level(logging.WARNING, logger="mu_service"):
        assert plan(engine, a, g).ok
    (rec,) = slow_records(caplog)
    assert "(1 solved, 0 awaited)" in rec and "version 0, field version 0" in rec and rec.endswith("OK")
    assert "retried:" not in rec and "for factorizations" not in rec
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mu_service"):
        assert plan(engine, a, g, cached_only=True).ok  # the callback thread's shortcut
    (rec,) = slow_records(caplog)
    assert "cached (fast path)" in rec and "solved" not in rec


def test_a_cut_path_is_logged_with_its_retry_and_an_unready_factor_with_its_wait(engine, cave, cave_planner,
                                                                                  caplog):
    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=9, min_steps=25)
    first = s.decode(s.PlanReply, plan(engine, a, g).payload)
    cut = first.cells[len(first.cells) // 2]
    slot = engine.maps["cave"]
    with slot.refactor_lock:  # version 1 stays unfactorized: the cut plan waits, then times out
        ack = engine.handle("update", "cave", s.packb({"set_occupied": [list(cut)]}))
        assert ack.ok
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="mu_service"):
            resp = plan(engine, a, g, deadline_ms=100)
        assert resp.outcome == "TIMEOUT"
    (rec,) = slow_records(caplog)
    assert "retried: the path of the field of version 0 is blocked in version 1" in rec, rec
    assert "for factorizations (1)" in rec and rec.endswith("TIMEOUT")
    slot.wait_ready(1, __import__("time").monotonic() + 60)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mu_service"):
        rep = plan(engine, a, g)
    assert rep.ok and cut not in s.decode(s.PlanReply, rep.payload).cells
    (rec,) = slow_records(caplog)
    assert "retried: the path of the field of version 0 is blocked in version 1" in rec
    assert "(1 solved, 0 awaited)" in rec and "version 1, field version 1" in rec and rec.endswith("OK")


def test_a_cut_plan_on_a_lazy_field_says_so(cave, cave_planner, caplog):
    e = Engine(cache_mb=16, refresh_cpu=1.0, slow_plan_ms=1e-3)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        (a, g), = reachable_pairs(cave, cave_planner, 1, seed=9, min_steps=25)
        first = s.decode(s.PlanReply, plan(e, a, g).payload)
        assert e.refresher.wait_idle()
        with e.refresher._cond:  # the refresh cannot solve the new field first
            assert e.handle("update", "cave", s.packb({"set_occupied": [list(first.cells[len(first.cells) // 2])]})).ok
            e.maps["cave"].wait_ready(1, __import__("time").monotonic() + 60)
            caplog.clear()
            with caplog.at_level(logging.WARNING, logger="mu_service"):
                assert plan(e, a, g).ok
        (rec,) = slow_records(caplog)
        assert "retried: the path of the field of version 0 is blocked in version 1" in rec
        assert "(1 solved, 1 of them lazily, 0 awaited)" in rec and "version 1, field version 1" in rec
    finally:
        e.close()


@pytest.mark.parametrize("threshold", [0.0, 1e9])
def test_off_or_above_the_threshold_nothing_is_logged(cave, cave_planner, caplog, threshold):
    e = Engine(cache_mb=16, refresh_cpu=0.0, slow_plan_ms=threshold)
    e.add_map("cave", cave, planner=cave_planner)
    try:
        (a, g), = reachable_pairs(cave, cave_planner, 1, seed=5, min_steps=20)
        with caplog.at_level(logging.WARNING, logger="mu_service"):
            assert plan(e, a, g).ok and plan(e, a, g, cached_only=True).ok
        assert slow_records(caplog) == []
    finally:
        e.close()


@pytest.mark.parametrize("value", ["-1", "nan", "inf"])
def test_a_bad_threshold_is_refused_by_name(value):
    out = subprocess.run([sys.executable, "-m", "mu_service", "--map", str(CAVE), "--log-slow-ms", value],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--log-slow-ms must be a finite number >= 0" in out.stderr, out.stderr


def test_the_log_is_rate_limited_and_says_how_many_it_left_out(caplog):
    """A flood of slow plans cannot flood the log: at most per_s lines a second, then
    the next line logged says how many were left out (a clock the test advances)."""
    from mu_service.plantrace import SlowLog

    now = [100.0]
    sl = SlowLog(per_s=3, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="mu_service"):
        logged = [sl.emit("cave", f"plan {i}") for i in range(10)]
        assert logged == [True] * 3 + [False] * 7
        now[0] += 0.999  # the same second
        assert not sl.emit("cave", "plan 10")
        now[0] += 0.002  # the next
        assert sl.emit("cave", "plan 11") and sl.emit("cave", "plan 12")
    lines = slow_records(caplog)
    assert lines[:3] == ["slow plan on 'cave': plan 0", "slow plan on 'cave': plan 1", "slow plan on 'cave': plan 2"]
    assert lines[3] == ("slow plan on 'cave': plan 11 (and 8 slow plans not logged before it: at most 3 lines "
                        "a second)")
    assert lines[4] == "slow plan on 'cave': plan 12" and len(lines) == 5 and sl.left_out == 8


def test_a_flood_of_slow_plans_logs_at_most_the_limit(engine, cave, cave_planner, caplog):
    from mu_service.plantrace import SlowLog

    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=5, min_steps=20)
    assert plan(engine, a, g).ok  # its field cached: the rest take the fast path
    engine.slow_log = SlowLog(1e-3, per_s=5, clock=lambda: 0.0)  # one second that never ends
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mu_service"):
        for _ in range(40):
            assert plan(engine, a, g, cached_only=True).ok
            assert plan(engine, a, g).ok
    assert len(slow_records(caplog)) == 5 and engine.slow_log.left_out == 75


def test_a_plan_that_fails_unexpectedly_is_logged_as_unknown(engine, cave, cave_planner, caplog, monkeypatch):
    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=5, min_steps=20)

    def broken(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(engine, "_solve", broken)  # as tests/service/test_service_rules.py does
    with caplog.at_level(logging.WARNING, logger="mu_service"):
        resp = plan(engine, a, g)
    assert resp.outcome == "UNKNOWN"
    (rec,) = slow_records(caplog)
    assert rec.endswith("UNKNOWN"), rec
