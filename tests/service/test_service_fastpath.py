"""The engine's fast path for cached plans answers exactly as the model path does.

``Engine.handle(kind="plan", cached_only=True)`` tries ``Engine._plan_fast`` first.
With the shortcut on and off, every payload (valid, invalid, unusual, uncached)
gets the same outcome: the same reply fields, values, types and key order (timings
apart, which are measurements), the same error bytes, the same "not cached"
(None), and the same counters.  The numba kernel is checked against the reference
metrics and world points.
"""

from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mu_schemas as s
from mu_service import _hot
from mu_service.engine import Engine, _world_points
from mu_service.planner import GridMap
from mu_service.planner.metrics import obstacle_distance, path_metrics

from svc_helpers import free_cells


@pytest.fixture(scope="module")
def goals(cave):
    cells = [tuple(int(v) for v in c) for c in free_cells(cave)]
    return random.Random(3).sample(cells, 3)


@pytest.fixture(scope="module")
def engine(cave, cave_planner, goals):
    e = Engine(cache_mb=16)
    e.add_map("cave", cave, planner=cave_planner)
    for g in goals:  # cache the goals' fields through the model path
        e.handle("plan", "cave", s.packb({"start": list(g), "goal": list(g)}))
    yield e
    e.close()


def same(a, b):
    if isinstance(a, dict):
        return type(b) is dict and list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def counters(e):
    cs = e.cache.stats()
    return e.stats.counts().get("plan", {}), (cs.hits, cs.misses, cs.coalesced, cs.computed)


def both(e, payload, name="cave"):
    """(fast-path response, model-path response, whether the fast path answered)."""
    before = counters(e)
    e.fast_path = True
    answered = e._plan_fast(name, payload, __import__("time").monotonic()) is not None
    mid = counters(e)
    fast = e.handle("plan", name, payload, cached_only=True)
    after_fast = counters(e)
    e.fast_path = False
    try:
        slow = e.handle("plan", name, payload, cached_only=True)
    finally:
        e.fast_path = True
    after_slow = counters(e)

    def delta(a, b):
        return ({k: b[0].get(k, 0) - a[0].get(k, 0) for k in set(a[0]) | set(b[0])},
                tuple(y - x for x, y in zip(a[1], b[1])))
    assert delta(mid, after_fast) == delta(after_fast, after_slow), "counters differ"
    del before
    return fast, slow, answered


def assert_same(fast, slow):
    assert (fast is None) == (slow is None)
    if fast is None:
        return
    assert fast.ok == slow.ok and fast.outcome == slow.outcome
    if not fast.ok:
        assert fast.payload == slow.payload
        return
    a, b = s.unpackb(fast.payload), s.unpackb(slow.payload)
    # canonical msgpack: the fast bytes are what packb() of the decoded reply writes, so
    # with equal fields, types and key order they are the model path's bytes
    assert s.packb(a) == fast.payload
    ta, tb = a.pop("timings"), b.pop("timings")
    assert list(ta) == list(tb) == ["queued_ms", "solve_ms", "total_ms"]
    assert all(type(v) is float for v in list(ta.values()) + list(tb.values()))
    assert same(a, b), (a, b)
    s.decode(s.PlanReply, fast.payload)


def test_every_start_to_cached_goals_matches_the_model_path(engine, cave, goals):
    answered = 0
    cells = [tuple(int(v) for v in c) for c in free_cells(cave)]
    for g in goals:
        for st_ in cells[::3]:
            extra = {"goal_yaw": 0.5} if st_[0] % 2 else {}  # a goal yaw stays on the fast path
            if st_[1] % 3 == 0:
                extra["packed"] = True  # so does the packed path (PlanRequest.packed)
            fast, slow, took = both(engine, s.packb({"start": list(st_), "goal": list(g), "id": 7,
                                                     "deadline_ms": 4000, **extra}))
            assert_same(fast, slow)
            answered += took
    assert answered > len(goals) * len(cells[::3]) // 2  # most of them on the fast path


def test_plans_equal_the_core(engine, cave_planner, goals):
    for g in goals:
        f = cave_planner.field(g)
        for st_ in [tuple(int(v) for v in c) for c in free_cells(cave_planner)[::17]]:
            if not np.isfinite(f.log_mu[st_]):
                continue
            rep = s.decode(s.PlanReply, engine.handle("plan", "cave", s.packb({"start": list(st_), "goal": list(g)}),
                                                      cached_only=True).payload)
            ref = cave_planner.plan(st_, g, field=f)
            assert rep.cells == ref.cells
            assert (rep.n_steps, rep.length, rep.d_min, rep.d_avg) == (ref.n_steps, ref.length, ref.d_min, ref.d_avg)


def test_packed_plans_carry_the_array_replys_path(engine, cave, goals):
    """A packed reply (PlanRequest.packed) is the array reply with its path fields as
    little-endian binaries, on the fast path and on the model path (smooth too)."""
    for st_ in [tuple(int(v) for v in c) for c in free_cells(cave)[::29]]:
        for extra in ({}, {"smooth": True}, {"goal_yaw": 1.0}):
            req = {"start": list(st_), "goal": list(goals[0]), **extra}
            arrays = engine.handle("plan", "cave", s.packb(req))
            packed = engine.handle("plan", "cave", s.packb({**req, "packed": True}))
            assert arrays.ok and packed.ok
            a, p = s.unpackb(arrays.payload), s.unpackb(packed.payload)
            assert type(p["cells"]) is bytes and type(p["world"]) is bytes and type(p["yaw"]) is bytes
            assert (type(p["smooth_world"]) is bytes) == bool(extra.get("smooth"))
            assert np.array_equal(np.frombuffer(p["cells"], "<i4").reshape(-1, 2), np.asarray(a["cells"]))
            assert np.array_equal(np.frombuffer(p["world"], "<f8").reshape(-1, 2), np.asarray(a["world"]))
            assert np.array_equal(np.frombuffer(p["yaw"], "<f8"), np.asarray(a["yaw"]))
            if extra.get("smooth"):
                assert np.array_equal(np.frombuffer(p["smooth_world"], "<f8").reshape(-1, 2),
                                      np.asarray(a["smooth_world"]))
                assert np.array_equal(np.frombuffer(p["smooth_yaw"], "<f8"), np.asarray(a["smooth_yaw"]))
            ra, rp = s.decode(s.PlanReply, arrays.payload), s.decode(s.PlanReply, packed.payload)
            assert rp.is_packed and rp.unpacked().model_dump(exclude={"timings", "cache_hit"}) == \
                ra.model_dump(exclude={"timings", "cache_hit"})


coords = st.one_of(st.lists(st.integers(-3, 70), min_size=2, max_size=2),
                   st.lists(st.one_of(st.integers(), st.floats(), st.booleans(), st.text(max_size=2)), max_size=3),
                   st.none(), st.integers(), st.text(max_size=3))
scalar = st.one_of(st.none(), st.integers(-2, 2**64 - 1), st.floats(), st.booleans(), st.text(max_size=4))


@st.composite
def payloads(draw, goals):
    g = draw(st.sampled_from(goals))
    obj = {"start": draw(st.one_of(coords, st.lists(st.integers(0, 63), min_size=2, max_size=2))),
           "goal": draw(st.one_of(st.just(list(g)), coords))}
    extra = {"protocol": st.one_of(st.just(1), scalar), "map": st.one_of(st.sampled_from(["cave", "x"]), scalar),
             "id": scalar, "deadline_ms": st.one_of(st.floats(-1, 70_000), scalar),
             "min_version": st.one_of(st.integers(-1, 3), scalar), "coords": st.sampled_from(["cell", "world", 1]),
             "stencil": st.sampled_from(["uniform", "isotropic", None]), "smooth": st.one_of(st.booleans(), scalar),
             "goals": st.one_of(st.none(), st.just([list(g)])), "robot_radius": st.one_of(st.none(), st.floats(0, 1)),
             "tolerance": st.one_of(st.none(), st.just(0.0)), "robot": st.none(), "bogus": scalar,
             "goal_yaw": st.one_of(st.none(), st.floats(-4, 4), st.integers(-3, 3), scalar),
             "packed": st.one_of(st.booleans(), scalar)}
    for k in draw(st.sets(st.sampled_from(sorted(extra)), max_size=4)):
        obj[k] = draw(extra[k])
    for k in draw(st.sets(st.sampled_from(sorted(obj)), max_size=1)):
        if draw(st.integers(0, 3)) == 0:
            del obj[k]
    return obj


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_payloads_get_the_same_answer(engine, goals, data):
    obj = data.draw(payloads(goals))
    try:
        payload = s.packb(obj)
    except (OverflowError, TypeError, ValueError):
        return
    fast, slow, _ = both(engine, payload)
    assert_same(fast, slow)


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x93\x01\x02\x03", s.packb([1, 2]), b"\x81\xa5start" + b"\xff",
                                     s.packb({"start": [1, 2]}), b"x" * (s.limits.MAX_PAYLOAD_BYTES + 1)])
def test_malformed_payloads_keep_their_error(engine, payload):
    fast, slow, took = both(engine, payload)
    assert not took
    assert_same(fast, slow)
    assert fast is not None and not fast.ok


def test_unknown_map_and_uncached_goal_take_the_model_path(engine, cave, goals):
    fast, slow, took = both(engine, s.packb({"start": list(goals[0]), "goal": list(goals[1])}), name="nope")
    assert not took
    assert_same(fast, slow)
    cells = [tuple(int(v) for v in c) for c in free_cells(cave)]
    uncached = next(c for c in cells[::-1] if c not in goals)
    fast, slow, took = both(engine, s.packb({"start": list(goals[0]), "goal": list(uncached)}))
    assert not took and fast is None and slow is None  # a worker computes it


def test_rotated_map_takes_the_model_path():
    occ = np.zeros((6, 7), dtype=bool)
    occ[2, 1:5] = True
    grid = GridMap.from_array(occ, resolution=0.1, origin=(1.0, -2.0, 0.3))
    e = Engine(cache_mb=4)
    try:
        e.add_map("rot", grid)
        e.handle("plan", "rot", s.packb({"start": [0, 0], "goal": [5, 6]}))
        fast, slow, took = both(e, s.packb({"start": [0, 1], "goal": [5, 6]}), name="rot")
        assert not took
        assert_same(fast, slow)
        assert fast is not None and fast.ok
    finally:
        e.close()


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32), st.integers(1, 60))
def test_kernel_matches_reference_metrics_and_world_points(seed, m):
    rng = np.random.default_rng(seed)
    h, w = 12, 15
    occ = rng.random((h, w)) < 0.25
    # a random 8-connected walk (may revisit cells, may cross obstacles)
    path = [(int(rng.integers(h)), int(rng.integers(w)))]
    for _ in range(m - 1):
        r, c = path[-1]
        path.append((min(h - 1, max(0, r + int(rng.integers(-1, 2)))), min(w - 1, max(0, c + int(rng.integers(-1, 2))))))
    cells = np.asarray(path, dtype=np.int64)
    distance = obstacle_distance(occ)
    newest = rng.random((h, w)) < 0.1
    res = float(rng.choice([0.05, 0.1, 1.0, 0.037]))
    ox, oy = float(rng.normal() * 10), float(rng.normal() * 10)
    grid = GridMap.from_array(occ, resolution=res, origin=(ox, oy, 0.0))
    world = np.empty((m, 2))
    n_steps, n_diag, d_min, d_sum, connected, clear = _hot.path_reply_arrays(
        cells, m, distance, newest, ox, oy, res, h, world)
    ref = path_metrics(cells, distance)
    assert connected
    assert n_steps == ref.n_steps
    assert float((n_steps - n_diag) + float(np.sqrt(2.0)) * n_diag) == ref.length
    assert float(d_min) == ref.d_min and float(d_sum / m) == ref.d_avg
    assert clear == (not bool(newest[cells[:, 0], cells[:, 1]].any()))
    assert world.tolist() == [list(p) for p in _world_points(grid, cells)]
    assert [tuple(p) for p in world.tolist()] == [grid.cell_to_world(r, c) for r, c in path]


def test_kernel_flags_a_jump():
    cells = np.asarray([[0, 0], [0, 2]], dtype=np.int64)
    world = np.empty((2, 2))
    out = _hot.path_reply_arrays(cells, 2, np.ones((3, 3)), np.zeros((3, 3), dtype=bool), 0.0, 0.0, 1.0, 3, world)
    assert out[4] is False or not out[4]


def test_stale_fields_answer_alike_on_both_paths(cave, cave_planner, goals):
    """After an update, cached fields of version 0 serve plans valid in version 1: the
    shortcut and the model path give the same replies (field_version 0, version 1),
    and both decline the starts whose path the update blocked."""
    e = Engine(cache_mb=16, refresh_cpu=0.0)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        for g in goals:
            e.handle("plan", "cave", s.packb({"start": list(g), "goal": list(g)}))
        cells = [tuple(int(v) for v in c) for c in free_cells(cave)]
        block = cells[len(cells) // 2]
        ack = s.decode(s.UpdateAck, e.handle("update", "cave", s.packb({"set_occupied": [list(block)]})).payload)
        slot = e.maps["cave"]
        slot.wait_ready(ack.version, __import__("time").monotonic() + 60)
        stale = declined = 0
        for g in goals:
            for st_ in cells[::5]:
                if st_ == block:
                    continue
                fast, slow, took = both(e, s.packb({"start": list(st_), "goal": list(g), "id": 3}))
                assert_same(fast, slow)
                if took:
                    rep = s.decode(s.PlanReply, fast.payload)
                    assert (rep.version, rep.field_version) == (1, 0) and tuple(block) not in rep.cells
                    stale += 1
                elif fast is None:
                    declined += 1
        assert stale > 0 and declined > 0
    finally:
        e.close()


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32), st.integers(2, 40), st.sampled_from([0, 1, 2]))
def test_diagonal_check_matches_the_move_mask(seed, m, rule):
    """``_hot.diagonals_clear`` says what ``operator.move_mask`` of the same grid says
    about each diagonal step of a walk on free cells."""
    from mu_service.planner.operator import CORNER_RULES, NEIGHBOURS, move_mask

    rng = np.random.default_rng(seed)
    occ = rng.random((9, 11)) < 0.35
    free = np.argwhere(~occ)
    if len(free) == 0:
        return
    path = [tuple(int(v) for v in free[rng.integers(len(free))])]
    for _ in range(m - 1):
        r, c = path[-1]
        nxt = [(r + dr, c + dc) for dr, dc in NEIGHBOURS if 0 <= r + dr < 9 and 0 <= c + dc < 11
               and not occ[r + dr, c + dc]]
        if not nxt:
            break
        path.append(nxt[rng.integers(len(nxt))])
    cells = np.asarray(path, dtype=np.int64)
    moves = move_mask(~occ, CORNER_RULES[rule])
    want = all(moves[a[0], a[1]] >> NEIGHBOURS.index((b[0] - a[0], b[1] - a[1])) & 1
               for a, b in zip(path, path[1:]))
    assert bool(_hot.diagonals_clear(cells, len(cells), occ, rule)) == want
