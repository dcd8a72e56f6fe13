"""Acknowledged means plannable (issue 16, ``--ack-wait-ms``).

By default an update's version is installed (the version plans, map info and
validation see) together with its factorization, and only then acknowledged and
announced: no plan waits for a factorization.  The updates queued meanwhile are
coalesced into one refactorization and acknowledged together, in order.  Past the wait
the version is installed without its factor (plans that need it wait for it).

The refactorer is held back with ``MapSlot.refactor_lock`` (never with sleeps); the
staging of an update is awaited on the slot's own condition.
"""

from __future__ import annotations

import logging
import threading
import time

import pytest

import mu_schemas as s
from mu_service.engine import DEFAULT_ACK_WAIT_MS, Engine
from mu_service.planner import Planner

from svc_helpers import reachable_pairs


def ok(resp, model=s.PlanReply):
    assert resp is not None and resp.ok, s.unpackb(resp.payload) if resp is not None else None
    return s.decode(model, resp.payload)


def plan(engine, start, goal, **kw):
    return engine.handle("plan", "cave", s.packb({"start": list(start), "goal": list(goal), **kw}))


def map_status(engine):
    st = s.decode(s.Status, engine.handle("status", None, b"").payload)
    return next(m for m in st.maps if m.name == "cave"), st.freshness


class Acks:
    """Updates submitted without waiting; their acknowledgements and the events, in the
    order the service sent them."""

    def __init__(self, engine):
        self.engine = engine
        self.order: list[tuple[str, int]] = []
        self.acks: list[s.UpdateAck] = []
        self.done = threading.Condition()
        engine.on_event = self._event

    def _event(self, _name, payload):
        with self.done:
            self.order.append(("event", s.decode(s.MapEvent, payload).version))

    def submit(self, **upd):
        def respond(r):
            ack = ok(r, s.UpdateAck)
            with self.done:
                self.acks.append(ack)
                self.order.append(("ack", ack.version))
                self.done.notify_all()

        assert self.engine.submit_update("cave", s.packb(upd), respond)

    def wait(self, n, timeout=60.0):
        with self.done:
            assert self.done.wait_for(lambda: len(self.acks) >= n, timeout), self.acks
            return list(self.acks)


def wait_staged(slot, version, timeout=60.0):
    with slot.cond:
        assert slot.cond.wait_for(lambda: slot.staged_version >= version, timeout), slot.staged_version


@pytest.fixture
def engine(cave, cave_planner):
    e = Engine(cache_mb=16, refresh_cpu=0.0, slow_plan_ms=1e-3, ack_wait_ms=60_000.0)
    e.add_map("cave", cave, planner=cave_planner)
    yield e
    e.close()


def test_the_default_acknowledgement_waits_for_the_factorization():
    assert Engine.__init__.__kwdefaults__["ack_wait_ms"] == DEFAULT_ACK_WAIT_MS == 1000.0


def test_an_acknowledged_version_is_factorized_and_a_cut_plan_does_not_wait(engine, cave, cave_planner,
                                                                            caplog):
    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=9, min_steps=25)
    first = ok(plan(engine, a, g))
    cut = first.cells[len(first.cells) // 2]
    ack = ok(engine.handle("update", "cave", s.packb({"set_occupied": [list(cut)], "base_version": 0})),
             s.UpdateAck)
    slot = engine.maps["cave"]
    # when the acknowledgement is sent, the version is installed with its factor
    assert ack.version == slot.version == slot.ready_version == slot.staged_version == 1
    st, fr = map_status(engine)
    assert (st.version, st.ready_version, st.staged_version, st.installed_unfactorized) == (1, 1, 1, 0)
    assert fr.ack_wait_ms == 60_000.0
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mu_service"):
        rep = ok(plan(engine, a, g))
    assert (rep.version, rep.field_version) == (1, 1) and cut not in rep.cells
    assert rep.cells == Planner(cave.with_cells(occupied=[cut])).plan(a, g).cells
    (rec,) = [r.getMessage() for r in caplog.records if r.getMessage().startswith("slow plan on 'cave'")]
    assert "retried: the path of the field of version 0 is blocked in version 1" in rec
    assert "for factorizations" not in rec  # it never waited for one


def test_until_its_factor_is_ready_an_update_is_neither_acknowledged_nor_seen(engine, cave, cave_planner):
    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=9, min_steps=25)
    first = ok(plan(engine, a, g))
    cut = first.cells[len(first.cells) // 2]
    slot = engine.maps["cave"]
    acks = Acks(engine)
    with slot.refactor_lock:
        acks.submit(set_occupied=[list(cut)])
        wait_staged(slot, 1)  # validated and persisted, waiting for its factorization
        assert not acks.acks and not acks.order
        st, _fr = map_status(engine)
        assert (st.version, st.ready_version, st.staged_version) == (0, 0, 1)
        # plans, map info and validation still see version 0: the path through the
        # cell is valid in the version the reply states
        rep = ok(plan(engine, a, g))
        assert rep.version == 0 and rep.cells == first.cells
        assert ok(engine.handle("info", "cave", b""), s.MapInfo).version == 0
        # the next update queues behind it (it is staged once version 1 is installed)
        acks.submit(set_free=[list(cut)], base_version=1)
        assert not acks.acks and slot.staged_version == 1
    got = acks.wait(2)
    assert [x.version for x in got] == [1, 2] and slot.ready_version >= 2
    assert acks.order == [("event", 1), ("ack", 1), ("event", 2), ("ack", 2)]
    rep = ok(plan(engine, a, g))
    assert rep.version == 2 and rep.cells == first.cells


def test_updates_queued_during_a_factorization_are_one_refactorization_and_acknowledged_in_order(
        engine, cave, cave_planner):
    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=12, min_steps=20)
    path = ok(plan(engine, a, g)).cells
    slot = engine.maps["cave"]
    free = [tuple(int(v) for v in c) for c in zip(*(~cave.occupied).nonzero())]
    cells = [c for c in free if c not in path and min(abs(c[0] - r) + abs(c[1] - k) for r, k in path) > 3][:5]
    before = (slot.refactorizations, slot.versions_absorbed)
    acks = Acks(engine)
    with slot.refactor_lock:
        acks.submit(set_occupied=[list(cells[0])])
        wait_staged(slot, 1)  # the applier now waits for version 1's factor; the rest queue
        for c in cells[1:]:
            acks.submit(set_occupied=[list(c)])
        assert not acks.acks and slot.version == 0
    got = acks.wait(5)
    assert [x.version for x in got] == [1, 2, 3, 4, 5] and [x.previous_version for x in got] == [0, 1, 2, 3, 4]
    assert acks.order == [(kind, v) for v in range(1, 6) for kind in ("event", "ack")]
    # version 1, then the four queued behind it in one refactorization
    assert (slot.refactorizations - before[0], slot.versions_absorbed - before[1]) == (2, 5)
    assert slot.absorbed_max >= 4 and slot.version == slot.ready_version == 5
    rep = ok(plan(engine, a, g, fresh=True))
    assert (rep.version, rep.field_version) == (5, 5)
    assert rep.cells == Planner(cave.with_cells(occupied=cells)).plan(a, g).cells


def test_past_the_wait_a_version_is_installed_without_its_factor(cave, cave_planner):
    e = Engine(cache_mb=16, refresh_cpu=0.0, ack_wait_ms=20.0)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        (a, g), = reachable_pairs(cave, cave_planner, 1, seed=9, min_steps=25)
        first = ok(plan(e, a, g))
        cut = first.cells[len(first.cells) // 2]
        slot = e.maps["cave"]
        with slot.refactor_lock:
            ack = ok(e.handle("update", "cave", s.packb({"set_occupied": [list(cut)]})), s.UpdateAck)
            assert ack.version == slot.version == 1 and slot.ready_version == 0
            st, _fr = map_status(e)
            assert (st.version, st.ready_version, st.installed_unfactorized) == (1, 0, 1)
            box: list = []
            t = threading.Thread(target=lambda: box.append(plan(e, a, g)))
            t.start()
            t.join(0.3)
            assert t.is_alive() and not box  # the cut plan waits for version 1's factor
        t.join(60)
        rep = ok(box[0])
        assert (rep.version, rep.field_version) == (1, 1) and cut not in rep.cells
    finally:
        e.close()


def test_a_stopping_engine_still_acknowledges_what_it_persisted(cave, cave_planner, tmp_path):
    e = Engine(cache_mb=16, refresh_cpu=0.0, ack_wait_ms=60_000.0, state_dir=str(tmp_path))
    e.add_map("cave", cave, planner=cave_planner)
    slot = e.maps["cave"]
    acks = Acks(e)
    free = [tuple(int(v) for v in c) for c in zip(*(~cave.occupied).nonzero())]
    with slot.refactor_lock:
        acks.submit(set_occupied=[list(free[0])])
        wait_staged(slot, 1)
        stopper = threading.Thread(target=e.close)
        stopper.start()
        got = acks.wait(1)
    stopper.join(60)
    assert [x.version for x in got] == [1] and got[0].persisted
    again = Engine(cache_mb=16, refresh_cpu=0.0, state_dir=str(tmp_path))
    try:
        again.add_map("cave", cave, planner=None)
        assert again.maps["cave"].version == 1
    finally:
        again.close()


def test_engine_refuses_a_bad_ack_wait():
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="ack_wait_ms"):
            Engine(ack_wait_ms=bad)


@pytest.mark.parametrize("value", ["-1", "inf", "nan"])
def test_cli_refuses_a_bad_ack_wait_by_name(value, capsys):
    from mu_service.cli import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(["--map", "maps/cave.png", "--ack-wait-ms", value])
    assert exc.value.code == 2
    assert f"--ack-wait-ms must be a finite number >= 0, got {float(value)}" in capsys.readouterr().err


def test_cli_ack_wait_defaults_to_the_engine_default():
    from mu_service.cli import parse_args

    assert parse_args(["--map", "maps/cave.png"]).ack_wait_ms == DEFAULT_ACK_WAIT_MS
    assert parse_args(["--map", "maps/cave.png", "--ack-wait-ms", "0"]).ack_wait_ms == 0.0


def test_a_batch_is_capped_so_a_writer_that_never_pauses_still_gets_versions_installed(
        engine, cave, cave_planner):
    slot = engine.maps["cave"]
    slot.BATCH_MAX = 2  # this slot only
    free = [tuple(int(v) for v in c) for c in zip(*(~cave.occupied).nonzero())][::7][:5]
    before = (slot.refactorizations, slot.versions_absorbed)
    acks = Acks(engine)
    with slot.refactor_lock:
        acks.submit(set_occupied=[list(free[0])])
        wait_staged(slot, 1)
        for c in free[1:]:
            acks.submit(set_occupied=[list(c)])
    got = acks.wait(5)
    assert [x.version for x in got] == [1, 2, 3, 4, 5]
    # version 1, then [2, 3] and [4, 5]: two updates a batch, one refactorization each
    assert (slot.refactorizations - before[0], slot.versions_absorbed - before[1]) == (3, 5)


def test_a_replica_is_told_the_newest_persisted_version(engine, cave):
    """Replicas compare and adopt persisted versions (a signed info or grid query):
    one staged while its factorization is awaited counts, as it is never rolled back."""
    slot = engine.maps["cave"]
    free = [tuple(int(v) for v in c) for c in zip(*(~cave.occupied).nonzero())]
    acks = Acks(engine)
    with slot.refactor_lock:
        acks.submit(set_occupied=[list(free[0])])
        wait_staged(slot, 1)
        assert ok(engine.handle("info", "cave", b""), s.MapInfo).version == 0
        assert ok(engine.handle("info", "cave", b"", staged=True), s.MapInfo).version == 1
        mine = ok(engine.handle("grid", "cave", b""), s.MapGrid)
        theirs = ok(engine.handle("grid", "cave", b"", staged=True), s.MapGrid)
        assert (mine.version, theirs.version) == (0, 1)
        assert theirs.free_space_hash == cave.with_cells(occupied=[free[0]]).free_space_hash()
    acks.wait(1)


def test_the_metrics_never_use_the_distance_of_a_version_not_installed(engine, cave):
    slot = engine.maps["cave"]
    base = slot.distance(0, cave)
    free = [tuple(int(v) for v in c) for c in zip(*(~cave.occupied).nonzero())]
    newer = cave.with_cells(occupied=[free[len(free) // 2]])
    ahead = slot.distance(1, newer)  # as the refactorer does, just before installing version 1
    assert slot.version == 0 and not (ahead == base).all()
    assert slot.metric_distance() is base
    slot.install(newer, 1)
    assert slot.metric_distance() is ahead
