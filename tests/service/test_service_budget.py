"""The memory budget (``--memory-mb``): what the service keeps to fit it, and refusals.

Real maps (the Berlin street map of the Moving AI benchmark, 256², and the example
maps), real factorizations, budgets a few MiB wide.  ``baseline_bytes=0``: the budget
then covers what the engine allocates, not this test process.
"""

from __future__ import annotations

import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import mu_schemas as s
from mu_service.budget import KEEP_CHOICES, KEEP_NONE, estimate_map
from mu_service.engine import Engine
from mu_service.planner import GridMap, MemoryBudgetExceeded, Planner

from svc_helpers import CAVE

ROOT = Path(__file__).resolve().parents[2]
BERLIN = ROOT / "tests" / "data" / "movingai" / "Berlin_1_256.map"
MiB = 1 << 20


@pytest.fixture(scope="module")
def berlin():
    return GridMap.load(BERLIN)


@pytest.fixture(scope="module")
def est(berlin):
    return estimate_map(berlin)


def engine_for(limit_bytes, **kw):
    return Engine(memory_mb=limit_bytes / MiB, baseline_bytes=0, **kw)


def need(est, keep, workers=1, floor=False):
    """What the budget requires for one map (mu_service.budget's rule): resident,
    field solves, the transient, and with ``floor`` a default cache's least room."""
    return (est.resident(keep) + (workers + 1) * est.solve_bytes + est.transient(keep)
            + (4 * est.field_bytes if floor else 0))


def status(engine):
    return s.decode(s.Status, engine.handle("status", None, b"").payload)


def plan(engine, name, start, goal, **kw):
    """A plan; after an update it waits (``min_version``) for the refactorization, so the
    deadline is the longest a request may have (the machine may be loaded)."""
    return engine.handle("plan", name, s.packb({"start": list(start), "goal": list(goal), **kw}))


def free_cells(grid, k, seed=0):
    free = np.argwhere(~grid.occupied)
    rng = np.random.default_rng(seed)
    return [tuple(int(v) for v in free[i]) for i in rng.choice(len(free), k, replace=False)]


def test_estimate_is_cheap_and_covers_the_planner(berlin, est):
    # the kept-update choices are really different on this map, finest first
    kept = [est.kept_bytes[k] for k in KEEP_CHOICES]
    assert kept == sorted(kept, reverse=True) and kept[0] > 4 * kept[-1] > 0
    # estimating allocates a small fraction of what the factor will take
    tracemalloc.start()
    try:
        estimate_map(berlin)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 0.35 * est.base_bytes
    # and the factor it describes is what the planner builds: kept update matrices exactly
    from mu_service.budget import build_planner

    for keep in (1000, 30000, KEEP_NONE):
        p = build_planner(berlin, keep_cells=keep)
        assert 8 * p.factor.update_entries == est.kept_bytes[keep]
        assert p.nbytes <= est.resident(keep)


def test_refused_before_any_large_allocation(berlin, est):
    smallest = min(need(est, k, floor=True) for k in KEEP_CHOICES)
    engine = engine_for(smallest - 1)
    tracemalloc.start()
    try:
        with pytest.raises(MemoryBudgetExceeded) as info:
            engine.add_map("berlin", berlin)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    exc = info.value
    assert exc.code == "MEMORY_BUDGET_EXCEEDED" and exc.budget_bytes == smallest - 1
    assert exc.estimate_bytes == smallest
    text = str(exc)
    assert "'berlin'" in text and "256x256" in text and "--memory-mb" in text and "MiB" in text
    assert peak < 0.35 * est.base_bytes  # the symbolic analysis only, no factor
    assert engine.maps == {} and engine.budget.maps == {} and status(engine).memory.refused == 1
    # one byte more and it is served
    engine = engine_for(smallest)
    engine.add_map("berlin", berlin)
    engine.close()


@pytest.mark.parametrize("limit_keep", [1000, 6000, 30000])
def test_kept_update_matrices_follow_the_budget(berlin, est, limit_keep):
    """The finest kept-update threshold that fits is chosen; updates stay exact."""
    limit = need(est, limit_keep)
    keep = next(k for k in KEEP_CHOICES if need(est, k) <= limit)
    assert est.kept_bytes[keep] <= est.kept_bytes[limit_keep]
    engine = engine_for(limit, cache_mb=0)
    slot = engine.add_map("berlin", berlin)
    try:
        st = status(engine)
        mem = st.maps[0].memory
        assert mem.keep_cells == (None if keep >= KEEP_NONE else keep)
        assert mem.kept_update_bytes == est.kept_bytes[keep]
        assert 8 * slot.planner.factor.update_entries == est.kept_bytes[keep]
        assert st.memory.committed_bytes <= st.memory.limit_bytes
        info = s.decode(s.MapInfo, engine.handle("info", "berlin", b"").payload)
        assert info.memory == mem
        # an update on the chosen factor equals a fresh planner
        start, goal = free_cells(berlin, 2, seed=3)
        block = [c for c in free_cells(berlin, 40, seed=4) if c not in (start, goal)][:20]
        ack = engine.handle("update", "berlin", s.packb({"set_occupied": [list(c) for c in block]}))
        assert ack.ok
        # (fresh: the field of version 1 itself, not one of version 0 that avoids the block)
        rep = s.decode(s.PlanReply, plan(engine, "berlin", start, goal, min_version=1, fresh=True, deadline_ms=60_000).payload)
        assert rep.version == 1 and rep.field_version == 1
        assert rep.cells == Planner(berlin.with_cells(occupied=block)).plan(start, goal).cells
        assert slot.planner.factor.keep_cells == keep
    finally:
        engine.close()


def test_the_default_cache_holds_a_fleets_goal_fields_of_the_largest_map():
    """Without --cache-mb the cache has room for 64 fields of the largest map (32 goal
    stations in two versions), 256 MiB to 1 GiB: a flat 256 MiB held 28 fields of a
    1024² map, and 32 goals thrashed it (issue 16's load test)."""
    from mu_service.budget import Budget

    def default_cache(*shapes):
        b = Budget(None, baseline_bytes=0)
        b.admit_grids([(f"m{i}", np.zeros(sh, dtype=bool)) for i, sh in enumerate(shapes)])
        return b.cache_bytes

    assert default_cache() == default_cache((56, 64)) == 256 * MiB
    assert default_cache((56, 64), (1024, 1024)) == 64 * 9 * 1024 * 1024  # 576 MiB
    assert default_cache((4096, 4096)) == 1024 * MiB  # capped
    assert Budget(None, baseline_bytes=0, cache_bytes=8 * MiB).cache_bytes == 8 * MiB  # --cache-mb wins
    engine = Engine(baseline_bytes=0)
    try:  # the engine's cache follows the maps it serves: three quarters whole fields, a quarter lazy ones
        st = status(engine)
        assert (st.cache.capacity_bytes, st.cache.lazy_capacity_bytes) == (192 * MiB, 64 * MiB)
        engine.add_map("open", GridMap(np.zeros((700, 700), dtype=bool)))
        st = status(engine)
        assert st.cache.capacity_bytes + st.cache.lazy_capacity_bytes == st.memory.cache_bytes == 64 * 9 * 700 * 700
        assert st.cache.lazy_capacity_bytes == 16 * 9 * 700 * 700
    finally:
        engine.close()


def test_field_cache_lives_inside_the_budget(berlin, est):
    room = 8 * est.field_bytes  # above the floor of a default cache (4 fields)
    engine = engine_for(need(est, 1000) + room)
    try:
        engine.add_map("berlin", berlin)
        st = status(engine)
        # the default cache (256 MiB) shrank to what is left: 6 whole fields, and lazy ones in the rest
        assert st.memory.cache_bytes == room and st.cache.lazy_capacity_bytes == room // 4
        assert st.cache.capacity_bytes == 6 * est.field_bytes
        assert st.memory.committed_bytes == st.memory.limit_bytes
        for g in free_cells(berlin, 8, seed=5):
            assert engine.handle("field", "berlin", s.packb({"goal": list(g), "downsample": 8})).ok
        st = status(engine)
        assert st.cache.bytes <= room and st.cache.entries == 6 and st.cache.evictions == 2
    finally:
        engine.close()
    # and never below its floor: with less room the map does not fit
    with pytest.raises(MemoryBudgetExceeded, match="the least field cache"):
        engine_for(need(est, KEEP_NONE) + 3 * est.field_bytes).add_map("berlin", berlin)
    # an explicit --cache-mb is required, not shrunk: with it the map no longer fits
    engine = engine_for(min(need(est, k) for k in KEEP_CHOICES) + room, cache_mb=(room + MiB) / MiB)
    with pytest.raises(MemoryBudgetExceeded, match="--cache-mb"):
        engine.add_map("berlin", berlin)
    # and a cache larger than the budget is refused when the engine starts
    with pytest.raises(MemoryBudgetExceeded, match="does not hold"):
        engine_for(4 * MiB, cache_mb=8)


def test_footprint_variants_are_admitted_dropped_and_refused():
    from mu_service.planner.footprint import inflate, radius_to_cells

    grid = GridMap.load(CAVE.parent / "scattered.yaml")
    est = estimate_map(grid)
    # a variant costs its planner and each thread's solve scratch on it (2 threads)
    sizes = [estimate_map(inflate(grid.occupied, radius_to_cells(r, grid.resolution))).resident(1000)
             + 2 * est.scratch_bytes for r in (0.05, 0.1)]
    floor = 4 * est.field_bytes  # a default cache's floor
    engine = engine_for(need(est, 1000) + floor + max(sizes) + min(sizes) // 2)
    engine.add_map("field", grid)
    try:
        start, goal = (25, 4), (24, 55)
        assert plan(engine, "field", start, goal, robot_radius=0.05).ok
        assert status(engine).maps[0].memory.variants == 1
        # a second radius: the first variant is dropped to make room
        assert plan(engine, "field", start, goal, robot_radius=0.1).ok
        st = status(engine)
        assert st.maps[0].memory.variants == 1 and list(engine.maps["field"].variants) == [(0.1, "uniform")]
        assert st.memory.committed_bytes <= st.memory.limit_bytes
        # the default cache gave way to the variant, down to its floor at most
        fields = st.cache.capacity_bytes + st.cache.lazy_capacity_bytes
        assert fields == st.memory.cache_bytes and floor <= fields < st.memory.limit_bytes - need(est, 1000) - sizes[1] + 1
    finally:
        engine.close()
    # no room for any variant: a typed error naming the estimate and the budget
    engine = engine_for(need(est, 1000) + floor + est.field_bytes)
    engine.add_map("field", grid)
    try:
        resp = plan(engine, "field", start, goal, robot_radius=0.1)
        assert not resp.ok
        e = s.decode(s.ErrorReply, resp.payload)
        assert e.code is s.ErrorCode.MEMORY_BUDGET_EXCEEDED and "0.1 m robot" in e.message
        assert e.details["budget_bytes"] == engine.budget.limit and e.details["estimate_bytes"] > 0
        assert engine.maps["field"].variants == {} and status(engine).memory.refused == 1
        assert plan(engine, "field", start, goal).ok  # the map itself still serves
    finally:
        engine.close()


def test_budget_is_honoured_by_what_is_allocated(berlin):
    """Everything the engine allocates (tracemalloc sees numpy's buffers) stays within
    the budget while it factorizes, answers plans and fields, applies updates and
    builds a footprint variant."""
    limit = 96 * MiB
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        engine = engine_for(limit, workers=2)
        engine.add_map("berlin", berlin)
        cells = free_cells(berlin, 24, seed=7)
        for a, b in zip(cells[::2], cells[1::2]):
            plan(engine, "berlin", a, b)
        for i in range(3):
            assert engine.handle("update", "berlin", s.packb({"set_occupied": [list(cells[i])]})).ok
        plan(engine, "berlin", cells[4], cells[5], robot_radius=1.0, min_version=3, deadline_ms=60_000)
        st = status(engine)
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
        engine.close()
    assert st.memory.committed_bytes <= limit and st.maps[0].memory.variants == 1
    assert peak <= limit, f"allocated {peak / MiB:.1f} MiB under a {limit / MiB:.0f} MiB budget"


def run_cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "mu_service", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_cli_refuses_at_start_up_with_exit_2(tmp_path):
    # a budget that cannot hold the process itself
    r = run_cli("--map", str(CAVE), "--memory-mb", "1", "--listen", "tcp/127.0.0.1:0")
    assert r.returncode == 2, r.stderr
    assert "memory budget" in r.stderr and "--memory-mb" in r.stderr and "Traceback" not in r.stderr
    # a map that does not fit: refused before it is factorized, naming estimate and budget
    occ = np.random.default_rng(0).random((1024, 1024)) < 0.2
    GridMap.from_array(occ).save_png(tmp_path / "big.png")
    r = run_cli("--map", str(tmp_path / "big.png"), "--memory-mb", "400", "--listen", "tcp/127.0.0.1:0")
    assert r.returncode == 2, r.stderr
    assert "map 'big' (1024x1024 cells" in r.stderr and "needs an estimated" in r.stderr
    assert "400 MiB" in r.stderr and "Traceback" not in r.stderr and "factorizing" not in r.stdout


def test_without_a_budget_nothing_is_estimated_or_refused(berlin):
    engine = Engine(cache_mb=4)
    slot = engine.add_map("berlin", berlin)
    try:
        st = status(engine)
        mem = st.maps[0].memory
        assert st.memory.limit_bytes is None and st.memory.available_bytes is None and st.memory.refused == 0
        assert st.memory.cache_bytes == 4 * MiB and st.memory.rss_bytes > 0
        assert mem.estimate_bytes is None and mem.keep_cells == 6000
        assert mem.resident_bytes == slot.planner.nbytes
        assert mem.kept_update_bytes == 8 * slot.planner.factor.update_entries > 0
        start, goal = free_cells(berlin, 2, seed=9)
        plan(engine, "berlin", start, goal, robot_radius=1.0)  # builds the variant (the start may be inflated)
        assert status(engine).maps[0].memory.variants == 1
    finally:
        engine.close()


def test_an_update_that_would_not_fit_is_refused_unapplied(berlin, est):
    engine = engine_for(min(need(est, k) for k in KEEP_CHOICES), cache_mb=0)
    engine.add_map("berlin", berlin)
    try:
        # open every blocked cell of the left half: a much larger factor
        grid = berlin.occupied.copy()
        grid[:, :128] = False
        bits = np.packbits(grid, axis=None).tobytes()
        resp = engine.handle("update", "berlin", s.packb({"grid": {"height": 256, "width": 256, "data": bits,
                                                                   "encoding": "bits"}}))
        assert not resp.ok
        e = s.decode(s.ErrorReply, resp.payload)
        assert e.code is s.ErrorCode.MEMORY_BUDGET_EXCEEDED and "frees" in e.message and "'berlin'" in e.message
        assert e.details["budget_bytes"] == engine.budget.limit
        info = s.decode(s.MapInfo, engine.handle("info", "berlin", b"").payload)
        assert info.version == 0 and info.free_space_hash == berlin.free_space_hash()
        # small updates are not estimated again and apply
        cell = free_cells(berlin, 1, seed=11)[0]
        assert engine.handle("update", "berlin", s.packb({"set_occupied": [list(cell)]})).ok
    finally:
        engine.close()


def test_an_update_that_may_outgrow_the_tree_needs_room_for_a_fresh_factor(berlin, est):
    """Freeing more than OUTGROW_FREED cells at once may make the planner factorize the
    new version afresh beside the old one: admitted only if that fits."""
    from mu_service.budget import OUTGROW_FREED

    blocked = np.argwhere(berlin.occupied)
    centre = np.array([128, 128])
    pick = blocked[np.argsort(((blocked - centre) ** 2).sum(axis=1))[:OUTGROW_FREED + 50]]
    payload = s.packb({"set_free": pick.tolist()})
    tight = min(need(est, k) for k in KEEP_CHOICES)
    for limit, fits in ((tight, False), (tight + est.total(KEEP_NONE) + 4 * MiB, True)):
        engine = engine_for(limit, cache_mb=0)
        engine.add_map("berlin", berlin)
        try:
            resp = engine.handle("update", "berlin", payload)
            assert resp.ok is fits, s.unpackb(resp.payload)
            if fits:
                rep = plan(engine, "berlin", *free_cells(berlin, 2, seed=12), min_version=1, deadline_ms=60_000)
                assert rep.ok and s.decode(s.PlanReply, rep.payload).version == 1
                assert status(engine).memory.committed_bytes <= limit
            else:
                assert s.decode(s.ErrorReply, resp.payload).code is s.ErrorCode.MEMORY_BUDGET_EXCEEDED
        finally:
            engine.close()


def test_a_log_domain_factor_is_admitted_on_its_exact_size():
    """A 1-cell maze gets the scalar log-domain factor (the planner's choice on mazes):
    under a budget it is admitted first, on the size of its L (the planner's log_guard
    hook, before anything is allocated for it), or refused."""
    from mu_service.budget import _log_factor_bytes
    from mu_service.planner.generate import maze

    occ = maze(60, 1, seed=0)  # 121 x 121
    grid = GridMap.from_array(occ)
    est = estimate_map(grid)
    seen = []
    probe = Planner(occ, log_guard=lambda planner, perm: seen.append(_log_factor_bytes(planner, perm)))
    assert probe.factor_kind == "log" and len(seen) == 1
    log_bytes = seen[0]
    tight = min(need(est, k) for k in KEEP_CHOICES)
    engine = engine_for(tight, cache_mb=0)
    with pytest.raises(MemoryBudgetExceeded, match="log-domain factor") as info:
        engine.add_map("maze", grid)
    assert info.value.estimate_bytes in (log_bytes, 400 * est.n_free) and engine.maps == {}
    engine = engine_for(tight + log_bytes + 400 * est.n_free, cache_mb=0)
    slot = engine.add_map("maze", grid)
    try:
        assert slot.planner.factor_kind == "log"
        st = status(engine)
        assert st.maps[0].memory.resident_bytes >= slot.planner.nbytes
        assert st.memory.committed_bytes <= st.memory.limit_bytes
        rep = plan(engine, "maze", (1, 1), (119, 119))
        assert rep.ok and s.decode(s.PlanReply, rep.payload).cells == probe.plan((1, 1), (119, 119)).cells
    finally:
        engine.close()
