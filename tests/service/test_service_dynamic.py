"""Dynamic maps (issue 16): valid-now consistency, staleness bounds, refresh, coalescing.

A plan may climb the field of an older map version, but its path must be free in the
version its reply states, and that version is the newest one when the reply is built.
The tests hold the refactorer back with ``MapSlot.refactor_lock`` (never with sleeps)
where they need a version whose factor is not ready yet; their engines then install and
acknowledge each version once it is persisted (``ack_wait_ms=0``), so that a plan can
meet a version whose factor is not ready.  ``test_service_ack`` covers the default, an
acknowledgement that waits for the factorization.
"""

from __future__ import annotations

import random
import threading
import time

import numpy as np
import pytest
import zenoh

import mu_schemas as s
from mu_client.grids import VersionHistory
from mu_service.engine import Engine
from mu_service.planner import Planner

from svc_helpers import CAVE, free_cells, reachable_pairs

ENC = zenoh.Encoding(s.MSGPACK_ENCODING)


def ok(resp, model=s.PlanReply):
    assert resp is not None and resp.ok, s.unpackb(resp.payload) if resp is not None else None
    return s.decode(model, resp.payload)


def plan(engine, start, goal, **kw):
    return engine.handle("plan", "cave", s.packb({"start": list(start), "goal": list(goal), **kw}))


def update(engine, **upd):
    return ok(engine.handle("update", "cave", s.packb(upd)), s.UpdateAck)


def status(engine):
    return s.decode(s.Status, engine.handle("status", None, b"").payload)


@pytest.fixture
def engine(cave, cave_planner):
    # no background refresh: which field a plan climbs is then up to the test
    e = Engine(cache_mb=16, refresh_cpu=0.0, ack_wait_ms=0.0)
    e.add_map("cave", cave, planner=cave_planner)
    yield e
    e.close()


def wait_factor(engine, version):
    slot = engine.maps["cave"]
    slot.wait_ready(version, time.monotonic() + 60)


def off_paths(cave, paths, rng):
    """A free cell at least 3 cells from every path."""
    near = np.zeros(cave.occupied.shape, dtype=bool)
    for p in paths:
        for r, c in p:
            near[max(0, r - 3):r + 4, max(0, c - 3):c + 4] = True
    cells = [tuple(int(v) for v in c) for c in np.argwhere(~cave.occupied & ~near)]
    return rng.choice(cells)


def test_stale_field_crossing_a_new_obstacle_is_answered_from_the_fresh_field(engine, cave, cave_planner):
    (a, g), (b, h) = reachable_pairs(cave, cave_planner, 2, seed=21, min_steps=25)
    first = ok(plan(engine, a, g))
    other = ok(plan(engine, b, h))
    cut = first.cells[len(first.cells) // 2]
    assert cut not in other.cells
    ack = update(engine, set_occupied=[list(cut)], base_version=0)
    wait_factor(engine, ack.version)
    new = cave.with_cells(occupied=[cut])
    # the cached field of version 0 would lead through the new obstacle: the shortcut
    # declines (a worker takes it), and the answer climbs version 1's field
    assert engine.handle("plan", "cave", s.packb({"start": list(a), "goal": list(g)}), cached_only=True) is None
    before = engine.cache.stats().computed
    rep = ok(plan(engine, a, g))
    assert (rep.version, rep.field_version) == (1, 1) and cut not in rep.cells
    assert rep.cells == Planner(new).plan(a, g).cells
    assert not rep.cache_hit and engine.cache.stats().computed == before + 1
    # the other goal's path does not cross it: answered at once from version 0's field,
    # valid in version 1, by the shortcut and the model path alike
    fast = engine.handle("plan", "cave", s.packb({"start": list(b), "goal": list(h)}), cached_only=True)
    stale = ok(fast)
    assert (stale.version, stale.field_version) == (1, 0) and stale.cells == other.cells and stale.cache_hit
    assert not any(new.occupied[r, c] for r, c in stale.cells)
    engine.fast_path = False
    try:
        model = ok(plan(engine, b, h))
    finally:
        engine.fast_path = True
    assert (model.version, model.field_version, model.cells) == (1, 0, stale.cells)
    fr = status(engine).freshness
    assert fr.stale_plans >= 2 and fr.versions_behind.max == 1


def squeezes(occ, cells):
    """Diagonal steps of ``cells`` between two blocked cells (the no-squeeze corner rule)."""
    return [(a, b) for a, b in zip(cells, cells[1:])
            if a[0] != b[0] and a[1] != b[1] and occ[b[0], a[1]] and occ[a[0], b[1]]]


def test_a_cut_path_climbs_the_new_field_lazily_and_the_refresher_caches_it(cave, cave_planner):
    """With background refresh on, a plan whose stale path an update cut climbs the new
    version's field solved only along its path (Planner.lazy_field): the same path as
    the whole field, no field computed for the cache by the plan; the refresher then
    re-solves the whole field at once (urgent) and the next plan hits it.  The test
    holds the refresher's condition (re-entrant: the plan's own calls pass) so that it
    cannot refresh before the plan."""
    e = Engine(cache_mb=16, refresh_cpu=1.0)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        (a, g), = reachable_pairs(cave, cave_planner, 1, seed=21, min_steps=25)
        first = ok(plan(e, a, g))
        cut = first.cells[len(first.cells) // 2]
        new = cave.with_cells(occupied=[cut])
        assert e.refresher.wait_idle()
        with e.refresher._cond:
            ack = update(e, set_occupied=[list(cut)], base_version=0)
            wait_factor(e, ack.version)
            before = e.cache.stats().computed
            rep = ok(plan(e, a, g))
            assert (rep.version, rep.field_version) == (1, 1) and cut not in rep.cells
            assert rep.cells == Planner(new).plan(a, g).cells and not rep.cache_hit
            assert e.cache.stats().computed == before  # nothing solved for the cache yet
            fr = status(e).freshness
            assert fr.lazy_plans == 1 and fr.urgent_pending == 1
            # another start on the same cut path shares that lazy field (its fronts solved
            # so far): the right path, still nothing computed for the cache
            b = first.cells[2]
            rep2 = ok(plan(e, b, g))
            assert rep2.field_version == 1 and rep2.cells == Planner(new).plan(b, g).cells
            assert status(e).freshness.lazy_plans == 2 and e.lazy_fields.shared == 1
            assert e.cache.stats().computed == before
        assert e.refresher.wait_idle()
        assert e.refresher.urgent_refreshed == 1 and e.cache.stats().computed == before + 1
        again = ok(plan(e, a, g))
        assert (again.field_version, again.cells) == (1, rep.cells) and again.cache_hit
        # a smoothed plan needs the whole field: a cut one solves and caches it as before
        cut2 = rep.cells[len(rep.cells) // 3]
        with e.refresher._cond:
            ack = update(e, set_occupied=[list(cut2)], base_version=1)
            wait_factor(e, ack.version)
            smooth = ok(plan(e, a, g, smooth=True))
            assert smooth.field_version == 2 and cut2 not in smooth.cells
            assert smooth.cells == Planner(new.with_cells(occupied=[cut2])).plan(a, g).cells
            assert e.cache.stats().computed == before + 2 and status(e).freshness.lazy_plans == 2
    finally:
        e.close()


def test_a_field_merely_beyond_the_bounds_is_solved_whole(cave, cave_planner):
    """Lazy fields are for plans whose path was cut: when the cached field is only too
    old (here: any version behind), every plan of the goal needs the newer field, and
    one whole solve serves them all."""
    e = Engine(cache_mb=16, refresh_cpu=1.0, max_stale_versions=0)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        (a, g), = reachable_pairs(cave, cave_planner, 1, seed=23, min_steps=25)
        first = ok(plan(e, a, g))
        far = off_paths(cave, [first.cells], random.Random(3))
        assert e.refresher.wait_idle()
        with e.refresher._cond:  # the refresher cannot solve it first
            ack = update(e, set_occupied=[list(far)], base_version=0)
            wait_factor(e, ack.version)
            before = e.cache.stats().computed
            rep = ok(plan(e, a, g))
            assert (rep.version, rep.field_version) == (1, 1)
            assert rep.cells == Planner(cave.with_cells(occupied=[far])).plan(a, g).cells
            assert e.cache.stats().computed == before + 1 and status(e).freshness.lazy_plans == 0
    finally:
        e.close()


def test_a_stale_path_squeezing_between_new_obstacles_is_not_handed_out(engine, cave, cave_planner):
    """The corner rule of the newest version holds too: blocking the two corner cells
    of a diagonal step (not the path's own cells) makes the stale path invalid."""
    assert engine.maps["cave"].planner.corners == "no-squeeze"
    for a, g in reachable_pairs(cave, cave_planner, 40, seed=61, min_steps=15):
        path = ok(plan(engine, a, g)).cells
        on = set(path)
        step = next(((p, q) for p, q in zip(path, path[1:]) if p[0] != q[0] and p[1] != q[1]
                     and not cave.occupied[q[0], p[1]] and not cave.occupied[p[0], q[1]]
                     and (q[0], p[1]) not in on and (p[0], q[1]) not in on), None)
        if step is not None:
            break
    else:
        pytest.skip("no diagonal step with two free corner cells off the path")
    (p, q) = step
    corners = [(q[0], p[1]), (p[0], q[1])]
    ack = update(engine, set_occupied=[list(c) for c in corners])
    wait_factor(engine, ack.version)
    new = cave.with_cells(occupied=corners)
    assert squeezes(new.occupied, path)  # the version-0 path would squeeze between them
    assert engine.handle("plan", "cave", s.packb({"start": list(a), "goal": list(g)}), cached_only=True) is None
    resp = plan(engine, a, g)
    if resp.ok:
        rep = ok(resp)
        assert (rep.version, rep.field_version) == (1, 1) and not squeezes(new.occupied, rep.cells)
        assert not any(new.occupied[r, c] for r, c in rep.cells)
        assert rep.cells == Planner(new).plan(a, g).cells
    else:
        assert s.decode(s.ErrorReply, resp.payload).name == "NO_VALID_PATH"


def test_a_stale_field_that_cannot_reach_the_start_is_not_the_last_word(engine, cave, cave_planner):
    """A start cut off from the goal in an older version but not in the newest one:
    the older field says 'unreachable', the newest field finds the path."""
    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=4, min_steps=20)
    path = ok(plan(engine, a, g)).cells
    ring = [(a[0] + dr, a[1] + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr or dc)]
    ring = [c for c in ring if 0 <= c[0] < cave.height and 0 <= c[1] < cave.width and not cave.occupied[c]]
    ack = update(engine, set_occupied=[list(c) for c in ring])  # wall the start in
    wait_factor(engine, ack.version)
    assert s.decode(s.ErrorReply, plan(engine, a, g).payload).name == "NO_VALID_PATH"  # field of version 1
    slot = engine.maps["cave"]
    with slot.refactor_lock:  # version 2 opens the wall again; its factor is held back
        ack = update(engine, set_free=[list(c) for c in ring])
        done: list = []
        t = threading.Thread(target=lambda: done.append(plan(engine, a, g)))
        t.start()
        t.join(0.5)
        assert t.is_alive()  # version 1's field does not reach the start: it waits for version 2's
    t.join(60)
    rep = ok(done[0])
    assert (rep.version, rep.field_version) == (2, 2) and rep.cells == path


@pytest.mark.parametrize("radius", [0.0, 0.15])
def test_a_goal_freed_in_a_version_not_factorized_yet_waits_for_it(radius):
    """A goal blocked in the newest factorized version but free in the newest version
    (its factor held back), with no cached field to it: the older factor has no field
    that reaches it, so the plan waits for the newest factor and answers from it, never
    GOAL_OCCUPIED (seen in the Fleet test: a robot retried after its goal was freed got
    GOAL_OCCUPIED from the older factor, the refresher having dropped the field it could
    not re-solve).  With a robot radius, the same for a goal that the older version's
    inflation blocks."""
    from mu_service.planner import GridMap
    from mu_service.planner.footprint import inflate, radius_to_cells

    occ = np.zeros((24, 30), dtype=bool)
    occ[:, 14] = True
    occ[10:13, 14] = False  # two rooms and a door
    room = GridMap(occ, resolution=0.1)
    e = Engine(cache_mb=16, refresh_cpu=0.0, ack_wait_ms=0.0)
    try:
        e.add_map("cave", room)
        a, g = (12, 3), (5, 24)
        kw = {"robot_radius": radius} if radius else {}
        inflated = inflate(occ, radius_to_cells(radius, 0.1)) if radius else occ
        expect = Planner(GridMap(inflated, resolution=0.1)).plan(a, g).cells
        # the goal itself, or a cell beside it (its inflation then covers the goal)
        block = [(5, 23)] if radius else [g]
        ack = update(e, set_occupied=[list(c) for c in block])
        wait_factor(e, ack.version)
        assert s.decode(s.ErrorReply, plan(e, a, g, **kw).payload).name == "GOAL_OCCUPIED"
        slot = e.maps["cave"]
        with slot.refactor_lock:  # version 2 frees it again; its factor is held back
            ack = update(e, set_free=[list(c) for c in block])
            box: list = []
            t = threading.Thread(target=lambda: box.append(plan(e, a, g, **kw)))
            t.start()
            t.join(0.5)
            assert t.is_alive() and not box  # version 1's factor has no field to the goal
        t.join(60)
        rep = ok(box[0])
        assert (rep.version, rep.field_version) == (2, 2)
        assert rep.cells == expect
    finally:
        e.close()


def test_fresh_waits_for_the_newest_field(engine, cave, cave_planner):
    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=8, min_steps=20)
    path = ok(plan(engine, a, g)).cells
    far = off_paths(cave, [path], random.Random(1))
    slot = engine.maps["cave"]
    with slot.refactor_lock:  # version 1 is installed, its factorization held back
        ack = update(engine, set_occupied=[list(far)])
        assert slot.ready_version == 0
        # by default: at once, from version 0's field, valid in version 1
        rep = ok(plan(engine, a, g))
        assert (rep.version, rep.field_version, rep.cells) == (1, 0, path)
        box: list = []
        t = threading.Thread(target=lambda: box.append(plan(engine, a, g, fresh=True)))
        t.start()
        t.join(0.5)
        assert t.is_alive() and not box  # fresh: waits for version 1's factor and field
    t.join(60)
    rep = ok(box[0])
    assert (rep.version, rep.field_version) == (ack.version, ack.version)
    assert rep.cells == Planner(cave.with_cells(occupied=[far])).plan(a, g).cells


def test_coalescing_queued_updates_into_one_refactorization(engine, cave, cave_planner):
    rng = random.Random(3)
    (a, g), = reachable_pairs(cave, cave_planner, 1, seed=12, min_steps=20)
    ok(plan(engine, a, g))
    slot = engine.maps["cave"]
    before = (slot.refactorizations, slot.versions_absorbed)
    grid = cave
    cells = [tuple(int(v) for v in c) for c in free_cells(cave)]
    with slot.refactor_lock:
        for _ in range(6):
            c = rng.choice([c for c in cells if not grid.occupied[c] and c not in (a, g)])
            update(engine, set_occupied=[list(c)])
            grid = grid.with_cells(occupied=[c])
        assert slot.ready_version == 0 and slot.version == 6
    wait_factor(engine, 6)
    assert (slot.refactorizations - before[0], slot.versions_absorbed - before[1]) == (1, 6)
    st = next(m for m in status(engine).maps if m.name == "cave")
    assert st.refactorizations == slot.refactorizations and st.absorbed_max >= 6
    # the coalesced factor is the final version's: same fields and plans as a fresh planner
    ref = Planner(grid)
    got, want = slot.planner.field(g).log_mu, ref.field(g).log_mu
    assert np.array_equal(np.isfinite(got), np.isfinite(want))
    assert np.allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-9, atol=1e-12)
    if np.isfinite(want[a]):
        rep = ok(plan(engine, a, g, fresh=True))
        assert (rep.version, rep.field_version) == (6, 6) and rep.cells == ref.plan(a, g).cells


@pytest.mark.parametrize("bounds", [{"max_stale_versions": 2}, {"max_stale_ms": 0.0}])
def test_staleness_bounds_hold_under_a_burst_of_updates(cave, cave_planner, bounds):
    e = Engine(cache_mb=16, refresh_cpu=0.0, ack_wait_ms=0.0, **bounds)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        pairs = reachable_pairs(cave, cave_planner, 6, seed=31, min_steps=10)
        paths = [ok(plan(e, a, g)).cells for a, g in pairs]
        rng = random.Random(7)
        replies: list = []
        stop = threading.Event()

        def planner_thread(seed):
            r = random.Random(seed)
            while not stop.is_set():
                a, g = r.choice(pairs)
                resp = plan(e, a, g)
                if resp.ok:
                    replies.append(s.decode(s.PlanReply, resp.payload))

        threads = [threading.Thread(target=planner_thread, args=(i,)) for i in range(3)]
        for t in threads:
            t.start()
        slot = e.maps["cave"]
        try:
            for i in range(12):  # a burst, partly while refactorization is held back
                far = off_paths(cave, paths, rng)
                if i % 4 == 0:
                    with slot.refactor_lock:
                        update(e, set_occupied=[list(far)])
                        update(e, set_free=[list(far)])
                else:
                    update(e, set_occupied=[list(far)])
        finally:
            stop.set()
            for t in threads:
                t.join(60)
        assert len(replies) > 12
        mv = bounds.get("max_stale_versions", 64)
        assert all(0 <= r.version - r.field_version <= mv for r in replies)
        fr = status(e).freshness
        assert fr.max_stale_versions == mv and fr.versions_behind.max <= mv
        if "max_stale_ms" in bounds:
            assert all(r.field_version == r.version for r in replies) and fr.ms_behind.max == 0.0
    finally:
        e.close()


def test_background_refresh_brings_requested_fields_to_the_newest_version(cave, cave_planner):
    e = Engine(cache_mb=16, refresh_cpu=1.0)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        pairs = reachable_pairs(cave, cave_planner, 3, seed=41, min_steps=10)
        paths = [ok(plan(e, a, g)).cells for a, g in pairs]
        far = off_paths(cave, paths, random.Random(2))
        ack = update(e, set_occupied=[list(far)])
        slot = e.maps["cave"]
        slot.wait_ready(ack.version, time.monotonic() + 60)
        # every requested field is re-solved on version 1 in the background: wait for
        # the refresher's count (event-driven: its counter, polled)
        deadline = time.monotonic() + 60
        while e.refresher.refreshed < len(pairs) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert e.refresher.refreshed >= len(pairs)
        for (a, g), p in zip(pairs, paths):
            rep = ok(plan(e, a, g))
            assert (rep.version, rep.field_version) == (1, 1) and rep.cache_hit
        assert status(e).freshness.refreshed >= len(pairs) and status(e).freshness.pending == 0
    finally:
        e.close()


def test_a_lazy_field_serves_the_newer_versions_its_path_is_free_in(cave, cave_planner):
    """A cut family's lazy field (version 1) serves its plans after a later update
    elsewhere (version 2): reply version 2, field version 1, the version-1 field's path,
    free in version 2, and its top fronts not solved again.  A cut of that path
    (version 3) makes a new one.  The refresh thread is stopped after the first plan
    (the engine still takes refresh as on, so cut plans climb lazy fields) so that no
    whole field of the cut family is solved meanwhile."""
    e = Engine(cache_mb=16, refresh_cpu=1.0, max_stale_ms=1e9)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        (a, g), = reachable_pairs(cave, cave_planner, 1, seed=21, min_steps=25)
        first = ok(plan(e, a, g))
        cut = first.cells[len(first.cells) // 2]
        v1 = cave.with_cells(occupied=[cut])
        b = first.cells[2]  # another start whose version-0 path crosses the cut
        lazy_path, b_path = Planner(v1).plan(a, g).cells, Planner(v1).plan(b, g).cells
        far = off_paths(cave, [first.cells, lazy_path, b_path], random.Random(3))
        v2 = v1.with_cells(occupied=[far])
        # a cell of a's version-1 path that is neither on its version-0 path nor a corner
        # cell of one of that path's diagonal steps (either would stop the reuse)
        corners = {(q[0], p[1]) for p, q in zip(first.cells, first.cells[1:])} | \
                  {(p[0], q[1]) for p, q in zip(first.cells, first.cells[1:])}
        cut3 = next((c for c in lazy_path[3:-3] if c not in first.cells and c not in corners), None)
        assert cut3 is not None
        v3 = v2.with_cells(occupied=[cut3])
        assert e.refresher.wait_idle()
        e.refresher.stop()
        assert e.refresher.running
        wait_factor(e, update(e, set_occupied=[list(cut)], base_version=0).version)
        rep1 = ok(plan(e, a, g))
        assert (rep1.version, rep1.field_version) == (1, 1) and status(e).freshness.lazy_plans == 1
        assert rep1.cells == lazy_path
        wait_factor(e, update(e, set_occupied=[list(far)], base_version=1).version)
        rep2 = ok(plan(e, b, g))
        assert (rep2.version, rep2.field_version) == (2, 1) and rep2.cells == b_path
        assert not any(v2.occupied[r, c] for r, c in rep2.cells) and not squeezes(v2.occupied, rep2.cells)
        assert status(e).freshness.lazy_plans == 2 and e.lazy_fields.shared == 1
        # a cut of the lazy field's own path: a new lazy field, of that version
        wait_factor(e, update(e, set_occupied=[list(cut3)], base_version=2).version)
        rep3 = ok(plan(e, a, g))
        assert (rep3.version, rep3.field_version) == (3, 3) and cut3 not in rep3.cells
        assert rep3.cells == Planner(v3).plan(a, g).cells
        # (its first attempt climbed the version-1 lazy field, whose path the cut crossed)
        assert status(e).freshness.lazy_plans == 4 and e.lazy_fields.shared == 2
        fam = ("cave", (tuple(g),), 0.0, "uniform")
        assert e.lazy_fields.newest(fam, 3)[0][1] == 3 and len(e.lazy_fields) == 1
    finally:
        e.close()


def _distinct_goal_pairs(cave, planner, seed: int) -> list:
    """(start, goal) pairs of :func:`reachable_pairs` (12 tried, 15 steps at least), no
    two with the same goal."""
    pairs: list = []
    for a, g in reachable_pairs(cave, planner, 12, seed=seed, min_steps=15):
        if all(g != h for _b, h in pairs):
            pairs.append((a, g))
    return pairs


def test_refresh_order_invalid_fields_at_once_then_the_most_requested(cave, cave_planner):
    """The refresher's choice (its thread off, so the test takes each step): a field whose
    path crossed a newly blocked cell first, then by requests, in one batch; each
    refresh solves the field on the newest factor."""
    e = Engine(cache_mb=16, refresh_cpu=0.0, max_stale_ms=1e9)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        pairs = _distinct_goal_pairs(cave, cave_planner, seed=71)
        (a1, g1), (a2, g2), (a3, g3) = pairs[:3]
        paths = [ok(plan(e, a, g)).cells for a, g in pairs[:3]]
        fam = {g: ("cave", (g,), 0.0, "uniform") for g in (g1, g2, g3)}
        ack = update(e, set_occupied=[list(off_paths(cave, paths, random.Random(5)))])
        wait_factor(e, ack.version)
        for _ in range(5):  # g1 the most requested, then g2; all climb version 0's field
            assert ok(plan(e, a1, g1)).field_version == 0
        assert ok(plan(e, a2, g2)).field_version == 0
        # close a cell of g3's path (off the others): its stale field is declined
        cut = next(c for c in paths[2][1:-1] if c not in paths[0] and c not in paths[1])
        ack = update(e, set_occupied=[list(cut)])
        wait_factor(e, ack.version)
        assert e.handle("plan", "cave", s.packb({"start": list(a3), "goal": list(g3)}), cached_only=True) is None
        r = e.refresher
        assert r.status()["urgent_pending"] == 1 and r.pending() == 3
        order = []
        while jobs := r._next():
            order.append([job[1] for job in jobs])
            r.refresh(jobs)
        # one batch: the invalid one first, then the other two, the most requested
        # first (one backward pass for all three)
        assert order == [[fam[g3], fam[g1], fam[g2]]]
        assert (r.refreshed, r.urgent_refreshed, r.pending()) == (3, 1, 0)
        new = cave.with_cells(occupied=[cut])
        rep = ok(plan(e, a3, g3))
        assert (rep.version, rep.field_version) == (2, 2) and rep.cache_hit
        assert rep.cells == Planner(new).plan(a3, g3).cells and cut not in rep.cells
    finally:
        e.close()


def test_often_requested_fields_are_refreshed_oldest_first(cave, cave_planner):
    """Among fields a fleet keeps asking for, the one behind for longer goes first, even
    when another is asked for a thousand times more (its weight saturates,
    ``demand_weight``): so each goal of a fleet is refreshed at about the same interval,
    which bounds the staleness of its plans."""
    from mu_service.refresh import DEMAND_HALF, demand_weight

    assert demand_weight(0.0) == 0.0 and demand_weight(DEMAND_HALF) == 0.5
    assert demand_weight(1.0) < demand_weight(30.0) < demand_weight(30_000.0) < 1.0
    assert demand_weight(30_000.0) / demand_weight(300.0) < 1.02
    e = Engine(cache_mb=16, refresh_cpu=0.0, max_stale_ms=1e9)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        pairs = _distinct_goal_pairs(cave, cave_planner, seed=72)
        (a1, g1), (a2, g2) = pairs[:2]
        paths = [ok(plan(e, a, g)).cells for a, g in pairs[:1]]
        fam = {g: ("cave", (g,), 0.0, "uniform") for g in (g1, g2)}
        ack = update(e, set_occupied=[list(off_paths(cave, paths, random.Random(6)))])
        wait_factor(e, ack.version)
        assert ok(plan(e, a2, g2)).field_version == 1  # g2's first field: version 1's
        paths.append(ok(plan(e, a1, g1)).cells)
        time.sleep(0.3)
        ack = update(e, set_occupied=[list(off_paths(cave, paths, random.Random(7)))])
        wait_factor(e, ack.version)
        time.sleep(0.05)
        r = e.refresher
        for _ in range(30_000):
            r.demand(fam[g2])
        for _ in range(30):
            r.demand(fam[g1])
        # g1's field (version 0) was superseded 0.3 s before g2's (version 1)
        assert [job[1] for job in r._next()] == [fam[g1], fam[g2]]
    finally:
        e.close()


# ------------------------------------------------------------- over Zenoh
@pytest.mark.parametrize("refresh", ["0.5", "0"])
def test_racing_plans_and_acknowledged_updates(fresh_hub, cave, cave_planner, refresh):
    """Plans race a stream of acknowledged updates (some cut the paths just handed out):
    every reply's path is free in the version it states (its cells, and its diagonal
    steps by the map's no-squeeze corner rule), and that version is at least
    the newest one acknowledged before the query was sent.  With and without background
    refresh (without it, most answers climb an older version's field)."""
    svc = fresh_hub.service([f"race={CAVE}"], "--workers", "2", "--refresh-cpu", refresh,
                            "--max-stale-ms", "60000")
    sess = fresh_hub.session
    try:
        history = VersionHistory(cave.occupied, 0)
        lock = threading.Lock()
        pairs = reachable_pairs(cave, cave_planner, 8, seed=51, min_steps=15)
        goals = {g for _a, g in pairs} | {a for a, _g in pairs}
        recent: list = [p.cells for p in (cave_planner.plan(a, g) for a, g in pairs)]
        done = threading.Event()
        results: list = []
        errors: list = []
        answered = threading.Condition()

        def query(key, obj):
            replies = list(sess.get(key, payload=s.packb(obj), encoding=ENC, timeout=30.0))
            assert len(replies) == 1
            r = replies[0]
            return ("ok", s.unpackb(r.ok.payload.to_bytes())) if r.ok is not None else \
                ("err", s.unpackb(r.err.payload.to_bytes()))

        def planner_thread(seed):
            rng = random.Random(seed)
            while not done.is_set():
                a, g = rng.choice(pairs)
                with lock:
                    acked = history.latest
                kind, body = query(s.plan_key("race"), {"start": list(a), "goal": list(g)})
                if kind == "ok":
                    rep = s.PlanReply.model_validate(body)
                    results.append((acked, a, g, rep))
                    with lock:
                        recent.append(rep.cells)
                else:
                    errors.append(body["name"])
                with answered:
                    answered.notify_all()

        threads = [threading.Thread(target=planner_thread, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        rng = random.Random(9)
        outstanding: list = []
        try:
            for _ in range(30):
                with lock:
                    base, cur = history.latest, history.current().copy()
                    path = rng.choice(recent[-16:])
                if outstanding and (len(outstanding) >= 3 or rng.random() < 0.3):
                    occ, free = [], outstanding.pop(0)
                else:
                    k = rng.randrange(1, len(path) - 1)
                    (r, c), (r1, c1) = path[k], path[k + 1]
                    if r != r1 and c != c1 and rng.random() < 0.5:
                        # close the two corners of a diagonal step just handed out (its
                        # own cells stay free: only the corner rule makes it invalid)
                        occ = [(r1, c), (r, c1)]
                    else:  # cut a path just handed out
                        occ = [(rr, cc) for rr in (r, r + 1) for cc in (c, c + 1)
                               if rr < cave.height and cc < cave.width]
                    occ = [x for x in occ if not cur[x] and x not in goals]
                    free = []
                    if not occ:
                        continue
                    outstanding.append(occ)
                kind, body = query(s.update_key("race"), {"set_occupied": [list(x) for x in occ],
                                                          "set_free": [list(x) for x in free], "base_version": base})
                assert kind == "ok", body
                ack = s.UpdateAck.model_validate(body)
                with lock:
                    history.apply(ack.version, occ, free)
                    assert ack.free_space_hash == _hash(history.current())
                # let a few plans race this version before the next update
                n = len(results) + len(errors)
                with answered:
                    assert answered.wait_for(lambda: len(results) + len(errors) >= n + 6, 60)
        finally:
            done.set()
            for t in threads:
                t.join(60)
        assert len(results) > 30 and set(errors) <= {"START_OCCUPIED", "GOAL_OCCUPIED", "NO_VALID_PATH"}
        bad = []
        for acked, a, g, rep in results:
            steps = np.abs(np.diff(np.asarray(rep.cells), axis=0)).max(axis=1) if len(rep.cells) > 1 else []
            if (rep.version < acked or not history.known(rep.version) or history.blocked_cells(rep.cells, rep.version)
                    or history.corner_violations(rep.cells, rep.version, "no-squeeze")
                    or rep.cells[0] != a or rep.cells[-1] != g or not all(x == 1 for x in steps)
                    or rep.field_version > rep.version):
                bad.append((acked, rep.version, rep.field_version))
        assert not bad, bad[:5]
        if refresh == "0":  # the rule was exercised: answers climbed an older version's field
            assert any(rep.field_version < rep.version for *_x, rep in results)
    finally:
        assert svc.stop() == 0, svc.output()


def _hash(occupied):
    from mu_client.grids import free_space_hash

    return free_space_hash(occupied)
