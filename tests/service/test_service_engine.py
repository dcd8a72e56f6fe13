"""The service logic without Zenoh: Engine.handle, updates, persistence, cache, dispatcher."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mu_schemas as s
from mu_service.cache import CacheTimeout, FieldCache
from mu_service.dispatch import Dispatcher, Job
from mu_service.engine import Engine
from mu_service.planner import GridMap, Planner
from mu_service.store import StateError, StateStore

from svc_helpers import free_cells, reachable_pairs


@pytest.fixture
def engine(cave, cave_planner):
    e = Engine(cache_mb=16)
    e.add_map("cave", cave, planner=cave_planner)
    yield e
    e.close()


def ok(resp, model):
    assert resp.ok, s.unpackb(resp.payload)
    return s.decode(model, resp.payload, max_bytes=1 << 26)


def err(resp):
    assert not resp.ok
    return s.decode(s.ErrorReply, resp.payload)


def plan(engine, **req):
    return engine.handle("plan", "cave", s.packb(req))


def test_plans_match_the_core_cell_for_cell(engine, cave, cave_planner):
    for start, goal in reachable_pairs(cave, cave_planner, 12, seed=1):
        rep = ok(plan(engine, start=list(start), goal=list(goal), id="x"), s.PlanReply)
        ref = cave_planner.plan(start, goal)
        assert rep.cells == ref.cells
        assert (rep.n_steps, rep.length, rep.d_min, rep.d_avg) == (ref.n_steps, ref.length, ref.d_min, ref.d_avg)
        assert rep.world == [cave.cell_to_world(r, c) for r, c in ref.cells]
        assert rep.version == 0 and rep.id == "x" and rep.start == start and rep.goal == goal
        assert rep.resolution == cave.resolution


def test_world_coordinates_and_goal_sets(engine, cave, cave_planner):
    (start, goal), (_, goal2) = reachable_pairs(cave, cave_planner, 2, seed=2)
    sx, sy = cave.cell_to_world(*start)
    gx, gy = cave.cell_to_world(*goal)
    rep = ok(plan(engine, start=[sx, sy], goal=[gx, gy], coords="world"), s.PlanReply)
    assert rep.cells == cave_planner.plan(start, goal).cells
    rep = ok(plan(engine, start=list(start), goals=[list(goal), list(goal2)]), s.PlanReply)
    assert rep.cells == cave_planner.plan(start, [goal, goal2]).cells
    assert rep.goal in (goal, goal2)


def test_second_request_hits_the_cache(engine, cave, cave_planner):
    (start, goal), = reachable_pairs(cave, cave_planner, 1, seed=3)
    first = ok(plan(engine, start=list(start), goal=list(goal)), s.PlanReply)
    second = ok(plan(engine, start=list(start), goal=list(goal)), s.PlanReply)
    assert (first.cache_hit, second.cache_hit) == (False, True)
    st_ = ok(engine.handle("status", None, b""), s.Status)
    assert st_.cache.computed == 1 and st_.cache.hits == 1
    assert st_.requests["plan"]["OK"] == 2 and st_.latency_ms.count == 2


def test_every_request_error_code(engine, cave, cave_planner):
    (start, goal), = reachable_pairs(cave, cave_planner, 1, seed=4)
    blocked = tuple(int(v) for v in np.argwhere(cave.occupied)[0])
    h, w = cave.shape
    cases = {
        s.ErrorCode.INVALID_REQUEST: plan(engine, start=list(start)),
        s.ErrorCode.UNKNOWN_MAP: engine.handle("plan", "nope", s.packb({"start": [1, 1], "goal": [2, 2]})),
        s.ErrorCode.START_OUTSIDE_MAP: plan(engine, start=[h, 0], goal=list(goal)),
        s.ErrorCode.GOAL_OUTSIDE_MAP: plan(engine, start=list(start), goal=[0, -1]),
        s.ErrorCode.START_OCCUPIED: plan(engine, start=list(blocked), goal=list(goal)),
        s.ErrorCode.GOAL_OCCUPIED: plan(engine, start=list(start), goal=list(blocked)),
        s.ErrorCode.STALE_VERSION: plan(engine, start=list(start), goal=list(goal), min_version=5),
    }
    for code, resp in cases.items():
        e = err(resp)
        assert e.code is code, (code, e)
        assert e.name == code.name and e.message
    # NO_VALID_PATH: wall the start in with an acknowledged update
    r, c = start
    ring = [[r + dr, c + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)
            if (dr or dc) and 0 <= r + dr < h and 0 <= c + dc < w]
    ok(engine.handle("update", "cave", s.packb({"set_occupied": ring})), s.UpdateAck)
    e = err(plan(engine, start=list(start), goal=list(goal), id=9))
    assert e.code is s.ErrorCode.NO_VALID_PATH and e.version == 1 and e.id == 9
    # TIMEOUT: a deadline that has already passed when the request is handled
    import time
    resp = engine.handle("plan", "cave", s.packb({"start": list(goal), "goal": list(goal), "deadline_ms": 1.0}),
                         arrived=time.monotonic() - 1.0)
    assert err(resp).code is s.ErrorCode.TIMEOUT


def test_error_reply_echoes_the_request_id_of_a_bad_request(engine):
    e = err(plan(engine, start=[1, 2], goal=[1, 1.5], id="abc"))
    assert e.code is s.ErrorCode.INVALID_REQUEST and e.id == "abc"


def test_glob_or_invalid_map_name_is_invalid_request(engine):
    for name in ("*", "**", "a/b", None):
        assert err(engine.handle("info", name, b"")).code is s.ErrorCode.INVALID_REQUEST


def test_info_and_field(engine, cave, cave_planner):
    info = ok(engine.handle("info", "cave", b""), s.MapInfo)
    assert (info.height, info.width, info.version, info.n_free) == (*cave.shape, 0, cave.n_free)
    assert info.free_space_hash == cave.free_space_hash() and info.resolution == cave.resolution
    (_, goal), = reachable_pairs(cave, cave_planner, 1, seed=5)
    f = ok(engine.handle("field", "cave", s.packb({"goal": list(goal), "downsample": 2})), s.FieldReply)
    arr = np.frombuffer(f.data, dtype="<f4").reshape(f.shape)
    ref = cave_planner.field(goal).log_mu[::2, ::2].astype(np.float32)
    np.testing.assert_array_equal(arr, ref)
    png = ok(engine.handle("field", "cave", s.packb({"goal": list(goal), "format": "png"})), s.FieldReply)
    assert png.data[:8] == b"\x89PNG\r\n\x1a\n" and png.shape == cave.shape


def _state(engine):
    info = s.decode(s.MapInfo, engine.handle("info", "cave", b"").payload)
    return info.version, info.free_space_hash


@pytest.mark.parametrize("update", [
    {"set_occupied": [[0, 0]], "set_free": [[0, 0]]},
    {"rects": [{"r0": 0, "c0": 0, "r1": 3, "c1": 3}], "set_free": [[2, 2]]},
    {"rects": [{"r0": 0, "c0": 0, "r1": 3, "c1": 3, "occupied": False}, {"r0": 3, "c0": 3, "r1": 4, "c1": 4}]},
    {"set_occupied": [[10, 10], [56, 0]]},
    {"set_occupied": [[-1, 0]]},
    {"set_occupied": [[2**63 - 1, 0]]},
    {"rects": [{"r0": 0, "c0": 0, "r1": 1000, "c1": 1000}]},
    {"grid": {"height": 2, "width": 2, "data": b"\x00\x00\x00\x01"}},
    {"set_occupied": [[1, 1]], "map": "other"},
    {"set_occupied": [[1, 1]], "base_version": 7},
    {},
    {"set_occupied": "nope"},
])
def test_bad_updates_change_nothing(engine, update):
    before = _state(engine)
    e = err(engine.handle("update", "cave", s.packb(update)))
    assert e.code in (s.ErrorCode.INVALID_REQUEST, s.ErrorCode.STALE_VERSION)
    if "base_version" in update:
        assert e.code is s.ErrorCode.STALE_VERSION
    assert _state(engine) == before


def test_updates_increment_versions_and_plans_avoid_new_obstacles(engine, cave, cave_planner):
    events = []
    engine.on_event = lambda name, data: events.append(s.decode(s.MapEvent, data))
    (start, goal), = reachable_pairs(cave, cave_planner, 1, seed=6, min_steps=10)
    path = ok(plan(engine, start=list(start), goal=list(goal)), s.PlanReply).cells
    mid = path[len(path) // 2]
    ack = ok(engine.handle("update", "cave", s.packb({"set_occupied": [list(mid)], "id": "u1",
                                                       "base_version": 0})), s.UpdateAck)
    assert (ack.version, ack.previous_version, ack.changed, ack.id) == (1, 0, 1, "u1")
    assert events[-1].version == 1 and events[-1].occupied == [mid] and events[-1].bbox == (*mid, *mid)
    rep = plan(engine, start=list(start), goal=list(goal))
    around = None
    if rep.ok:
        rep = s.decode(s.PlanReply, rep.payload)
        assert rep.version == 1 and mid not in rep.cells
        assert rep.cells == Planner(cave.with_cells(occupied=[mid])).plan(start, goal).cells
        around = rep.cells
    else:
        assert err(rep).code is s.ErrorCode.NO_VALID_PATH
    # whole-grid replacement back to the original
    grid = {"height": cave.height, "width": cave.width, "data": cave.occupied.astype(np.uint8).tobytes()}
    ack = ok(engine.handle("update", "cave", s.packb({"grid": grid})), s.UpdateAck)
    assert ack.version == 2 and ack.free_space_hash == cave.free_space_hash() and ack.changed == 1
    assert events[-1].freed == [mid]
    # valid now: the field of version 1 still gives a path free in version 2 ...
    rep = ok(plan(engine, start=list(start), goal=list(goal)), s.PlanReply)
    assert rep.version == 2 and rep.cells == (path if rep.field_version == 2 else around)
    # ... and fresh asks for version 2's field: the original path again
    rep = ok(plan(engine, start=list(start), goal=list(goal), fresh=True), s.PlanReply)
    assert rep.version == 2 and rep.field_version == 2 and rep.cells == path
    # the same replacement as bits (the form of grids beyond 16 MiB as bytes): blocks mid again
    bits = np.packbits(cave.with_cells(occupied=[mid]).occupied, axis=None).tobytes()
    ack = ok(engine.handle("update", "cave", s.packb({"grid": {"height": cave.height, "width": cave.width,
                                                                "data": bits, "encoding": "bits"}})), s.UpdateAck)
    assert ack.version == 3 and ack.changed == 1 and events[-1].occupied == [mid]


def test_state_store_roundtrip_and_crash_safety(tmp_path, cave):
    store = StateStore(tmp_path)
    assert store.load("cave") is None
    store.save("cave", 3, cave.occupied)
    # a crash after writing the temporary file, before the rename: garbage .tmp left behind
    (tmp_path / "cave.state.tmp").write_bytes(b"\x00garbage")
    store2 = StateStore(tmp_path)
    assert not (tmp_path / "cave.state.tmp").exists()
    saved = store2.load("cave")
    assert saved.version == 3 and np.array_equal(saved.occupied, cave.occupied)
    (tmp_path / "cave.state").write_bytes(b"\x81\xa6format\xa3bad")
    with pytest.raises(StateError):
        store2.load("cave")


def test_engine_resumes_persisted_version_and_grid(tmp_path, cave, cave_planner):
    e = Engine(state_dir=str(tmp_path))
    e.add_map("cave", cave, planner=cave_planner)
    cell = [int(v) for v in free_cells(cave)[5]]
    ack = ok(e.handle("update", "cave", s.packb({"set_occupied": [cell]})), s.UpdateAck)
    assert ack.persisted and ack.version == 1
    e.close()
    e2 = Engine(state_dir=str(tmp_path))
    e2.add_map("cave", cave)
    try:
        info = ok(e2.handle("info", "cave", b""), s.MapInfo)
        assert info.version == 1 and info.free_space_hash == ack.free_space_hash
        assert err(plan(e2, start=cell, goal=cell)).code is s.ErrorCode.START_OCCUPIED
    finally:
        e2.close()


def test_state_for_another_shape_is_refused(tmp_path, cave):
    StateStore(tmp_path).save("cave", 1, np.zeros((3, 3), bool))
    with pytest.raises(StateError, match="3x3 grid but the map is 56x64"):
        Engine(state_dir=str(tmp_path)).add_map("cave", cave)


def test_single_flight_computes_each_goal_once(cave, cave_planner):
    e = Engine()
    e.add_map("cave", cave, planner=cave_planner)
    pairs = reachable_pairs(cave, cave_planner, 10, seed=7)
    reqs = [s.packb({"start": list(pairs[i % 10][0]), "goal": list(pairs[i % 10][1])}) for i in range(50)]
    barrier = threading.Barrier(50)
    out = [None] * 50

    def run(i):
        barrier.wait()
        out[i] = e.handle("plan", "cave", reqs[i])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(50)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(r.ok for r in out)
    cs = ok(e.handle("status", None, b""), s.Status).cache
    assert cs.computed == 10 and cs.misses == 10 and cs.hits + cs.coalesced == 40
    e.close()


def test_field_cache_lru_by_bytes_and_errors_not_cached():
    class V:
        def __init__(self, n):
            self.nbytes = n

    c = FieldCache(100)
    for k in range(4):
        c.get_or_compute(k, lambda: V(30))
    assert len(c) == 3 and c.get(0) is None and c.stats().evictions == 1
    c.get(1)  # refresh 1, so 2 is the least recently used
    c.get_or_compute(9, lambda: V(30))
    assert c.get(2) is None and c.get(1) is not None
    big, hit = c.get_or_compute("big", lambda: V(1000))
    assert big.nbytes == 1000 and not hit and c.get("big") is None
    with pytest.raises(ZeroDivisionError):
        c.get_or_compute("e", lambda: 1 / 0)
    assert c.get("e") is None


def test_field_cache_waiter_times_out():
    c = FieldCache(100)
    gate, computing = threading.Event(), threading.Event()
    t = threading.Thread(target=lambda: c.get_or_compute("k", lambda: (computing.set(), gate.wait(10))))
    t.start()
    assert computing.wait(10)  # the owner's computation runs: its flight is registered
    import time
    with pytest.raises(CacheTimeout):
        c.get_or_compute("k", lambda: None, deadline=time.monotonic() + 0.01)
    gate.set()
    t.join()


class _Sized:
    def __init__(self, n):
        self.nbytes = n

    def __eq__(self, other):
        return isinstance(other, _Sized) and other.nbytes == self.nbytes


def test_field_cache_batch_wakes_each_waiter_when_its_key_is_ready():
    """compute_many takes its keys in flight: a waiter of a key gets the batch's value as
    soon as it is yielded (before the batch ends); a key the batch gives up is computed
    by its waiter; join_batch=False computes it at once instead of waiting."""
    V = _Sized
    c = FieldCache(1000)
    c.get_or_compute("cached", lambda: V(10))
    first_out, release = threading.Event(), threading.Event()
    got: dict = {}

    def compute(keys):
        assert keys == ["a", "b", "c"]  # "cached" is cached: not the batch's
        yield "a", V(11)
        first_out.set()
        assert release.wait(10)
        yield "b", V(12)
        # "c" is given up

    def run(name, fn):
        threads.append(threading.Thread(target=lambda: got.setdefault(name, fn())))
        threads[-1].start()

    threads: list = []
    run("n", lambda: c.compute_many(["a", "cached", "b", "c"], compute))
    assert first_out.wait(10)
    # "a" is ready while the batch still runs
    assert c.get_or_compute("a", lambda: V(99)) == (V(11), True)
    run("b", lambda: c.get_or_compute("b", lambda: V(98)))  # waits for the batch's value
    run("c", lambda: c.get_or_compute("c", lambda: V(13)))  # waits, then computes it itself
    while c.stats().coalesced < 2:  # both wait on the batch's flights
        threading.Event().wait(0.001)
    # a caller that does not join batches computes "b" itself at once
    assert c.get_or_compute("b", lambda: V(97), join_batch=False) == (V(97), False)
    release.set()
    for t in threads:
        t.join(10)
    assert got["n"] == 2
    assert got["b"] == (V(12), False)
    assert got["c"] == (V(13), False) and c.get("c") == V(13)


def test_dispatcher_overload_is_reported_not_dropped(engine):
    d = Dispatcher(engine, workers=1, capacity=1)
    gate, taken = threading.Event(), threading.Event()
    replies = []

    def blocking(resp):
        taken.set()
        gate.wait(10)
        replies.append(resp)

    assert d.submit(Job("info", "cave", b"", blocking))  # taken by the worker, which then blocks
    assert taken.wait(10) and d.info()[3] == 1  # the worker is busy with it, the queue is empty
    assert d.submit(Job("info", "cave", b"", replies.append))  # fills the queue
    assert not d.submit(Job("info", "cave", b"", replies.append))
    over = engine.error_response("info", s.ErrorCode.OVERLOADED, "queue full", "cave")
    assert err(over).code is s.ErrorCode.OVERLOADED
    gate.set()
    d.close()
    assert len(replies) == 2 and all(r.ok for r in replies)
    assert ok(engine.handle("status", None, b""), s.Status).requests["info"]["OVERLOADED"] == 1


PAYLOADS = st.one_of(
    st.binary(max_size=64),
    st.dictionaries(st.sampled_from(["start", "goal", "goals", "coords", "id", "set_occupied", "set_free",
                                     "rects", "grid", "base_version", "deadline_ms", "downsample", "x",
                                     "path", "max_cost", "set_cost", "version", "goal_yaw"]),
                    st.recursive(st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) |
                                 st.floats() | st.text(max_size=5) | st.binary(max_size=5),
                                 lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=3), ch, max_size=3),
                                 max_leaves=12),
                    max_size=4).map(s.packb),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["plan", "info", "field", "update", "status", "validate"]), payload=PAYLOADS)
def test_fuzzed_payloads_get_typed_answers_and_never_corrupt_the_map(engine, kind, payload):
    before = _state(engine)
    resp = engine.handle(kind, "cave", payload)
    if resp.ok:
        model = {"plan": s.PlanReply, "info": s.MapInfo, "field": s.FieldReply, "update": s.UpdateAck,
                 "status": s.Status, "validate": s.ValidateReply}[kind]
        s.decode(model, resp.payload, max_bytes=1 << 26)
    else:
        e = err(resp)
        assert e.code is not s.ErrorCode.UNKNOWN, e.message
    after = _state(engine)
    if kind != "update" or not resp.ok:
        assert after == before
    else:
        assert after[0] == before[0] + 1


def test_a_map_whose_double_factor_fails_is_settled_at_load_time():
    # 1-cell corridors: the double factor's fields fail their certificate; the
    # switch to the log-domain factor happens in add_map, before any query
    from mu_service.planner.generate import maze

    occ = maze(64, 1, seed=7)
    e = Engine(cache_mb=16)
    try:
        slot = e.add_map("maze", GridMap.from_array(occ))
        assert slot.planner.factor_kind == "log"
        free = [tuple(map(int, c)) for c in np.argwhere(~occ)]
        rep = ok(e.handle("plan", "maze", s.packb({"start": list(free[0]), "goal": list(free[-1])})), s.PlanReply)
        assert rep.cells[0] == free[0] and rep.cells[-1] == free[-1]
    finally:
        e.close()


def test_lazy_fields_are_shared_bounded_and_replaced_by_newer_versions():
    from mu_service.cache import LazyFields
    from mu_service.refresh import family_of

    made = []

    def make(tag):
        def f():
            made.append(tag)
            return object() if tag != "none" else None
        return f

    lz = LazyFields(capacity=3, family=family_of)
    key = lambda v, g: ("m", v, (g,), 0.0, "uniform")  # noqa: E731
    a = lz.get(key(1, (0, 0)), make("a"))
    b = lz.get(key(1, (0, 0)), make("b"))  # the same key: shared, not made again
    assert a is b and made == ["a"]
    assert lz.get(key(1, (5, 5)), make("none")) is None and len(lz) == 1
    # a newer version of the family replaces the older one; other goals stay
    lz.get(key(1, (1, 1)), make("c"))
    newer = lz.get(key(2, (0, 0)), make("d"))
    assert newer is not a and len(lz) == 2
    again = lz.get(key(1, (0, 0)), make("e"))  # the old version's is gone: made again
    assert again is not a and made[-1] == "e"
    # at most `capacity`, least recently used out first
    lz.get(key(3, (7, 7)), make("f"))
    lz.get(key(3, (8, 8)), make("g"))
    assert len(lz) == 3 and lz.get(key(1, (1, 1)), make("h")) is not None and made[-1] == "h"
    assert (lz.plans, lz.shared) == (8, 1)


def test_lazy_fields_keep_within_their_bytes_and_a_too_large_one_serves_its_plan_only(cave_planner):
    """The byte bound of LazyFields: real lazy fields (Berlin's would be 5 MB each, the
    cave's a few kB), least recently used out first once the bytes would pass it; one
    larger than the bound is handed to its plan and not kept; a smaller bound drops
    the oldest."""
    from mu_service.cache import LazyFields
    from mu_service.refresh import family_of

    free = [tuple(map(int, c)) for c in np.argwhere(~cave_planner.occupied)]
    size = cave_planner.lazy_field(free[0]).nbytes
    h, w = cave_planner.shape
    assert size >= 8 * h * w + 16 * int(cave_planner.factor.n)  # log μ grid, mantissas and exponents
    lz = LazyFields(capacity=8, family=family_of, capacity_bytes=2 * size + size // 2)
    key = lambda g: ("m", 1, (g,), 0.0, "uniform")  # noqa: E731
    fields = [lz.get(key(g), lambda g=g: cave_planner.lazy_field(g)) for g in free[:3]]
    assert lz.stats() == (2, 2 * size) and lz.evictions == 1  # the third pushed the first out
    assert lz.get(key(free[1]), lambda: None) is fields[1]  # still kept
    assert lz.get(key(free[0]), lambda: cave_planner.lazy_field(free[0])) is not fields[0]
    lz.resize(size)  # one fits: the least recently used (free[2]) and then free[1] go
    assert lz.stats() == (1, size) and lz.get(key(free[0]), lambda: None) is not None
    small = LazyFields(capacity=8, family=family_of, capacity_bytes=size - 1)
    one = small.get(key(free[0]), lambda: cave_planner.lazy_field(free[0]))
    assert one is not None and small.stats() == (0, 0) and small.plans == 1  # its plan's, not kept


def test_a_family_s_lazy_field_serves_newer_versions_while_new_enough():
    """LazyFields.newest: a family's lazy field of version v serves a plan that needs v
    or older (and passes ``ok``), not one that needs a newer version; a newer version's
    replaces it.  Each use counts as a shared plan."""
    from mu_service.cache import LazyFields
    from mu_service.refresh import family_of

    lz = LazyFields(capacity=4, family=family_of)
    fam = ("m", ((0, 0),), 0.0, "uniform")
    key = lambda v: ("m", v, ((0, 0),), 0.0, "uniform")  # noqa: E731
    assert lz.newest(fam, 0) is None  # none yet
    first = lz.get(key(3), lambda: "v3")
    assert lz.newest(fam, 3) == (key(3), first) and lz.newest(fam, 1) == (key(3), first)
    assert lz.newest(fam, 4) is None  # needs a newer version than it is
    assert lz.newest(fam, 2, ok=lambda v: v >= 5) is None  # e.g. beyond the staleness bounds
    assert lz.newest(("m", ((9, 9),), 0.0, "uniform"), 0) is None  # another goal's family
    assert (lz.plans, lz.shared) == (3, 2)
    lz.get(key(5), lambda: "v5")
    assert lz.newest(fam, 4) == (key(5), "v5") and len(lz) == 1
    # a lazy field of an older version made meanwhile serves its own plan only: the
    # family's newest stays the one handed out
    assert lz.get(key(4), lambda: "v4") == "v4" and len(lz) == 1
    assert lz.newest(fam, 0) == (key(5), "v5")
