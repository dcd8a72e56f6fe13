"""Staleness time bounds by map size (issue 16).

Without ``--max-stale-ms``, each map's time bound grows with its free cells: a field's
solve takes time in proportion to them, and so does the background refresh of a
fleet's fields.  With it, every map has the one bound given.  The tests take the
bounds' own clock argument (``now``) forward instead of sleeping.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import mu_schemas as s
from mu_service.engine import Engine
from mu_service.planner import GridMap, Planner
from mu_service.refresh import StalenessBounds, default_stale_ms

#: an open 700 x 700 map, its border blocked: 487,204 free cells
BIG = 700


def status(engine):
    return s.decode(s.Status, engine.handle("status", None, b"").payload)


def update(engine, name, **upd):
    resp = engine.handle("update", name, s.packb(upd))
    assert resp is not None and resp.ok, s.unpackb(resp.payload)
    return s.decode(s.UpdateAck, resp.payload)


@pytest.mark.parametrize("n_free, ms", [(0, 5000.0), (196_658, 5000.0), (200_000, 5000.0), (200_001, 5000.0),
                                        (400_000, 10000.0), (786_659, 19666.0), (2_400_000, 60000.0),
                                        (16_000_000, 60000.0)])
def test_the_default_time_bound_is_5_s_per_200000_free_cells_within_5_to_60_s(n_free, ms):
    assert default_stale_ms(n_free) == ms


def test_bounds_refuse_a_bad_time_bound_and_accept_none():
    assert StalenessBounds().max_ms is None and StalenessBounds(8, 250.0).max_ms == 250.0
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="max_ms"):
            StalenessBounds(64, bad)


@pytest.fixture(scope="module")
def big_planner():
    occ = np.zeros((BIG, BIG), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    grid = GridMap(occ, resolution=0.05)
    return grid, Planner(grid)


@pytest.mark.parametrize("max_stale_ms", [None, 2000.0])
def test_each_map_has_its_time_bound_by_size_unless_one_is_given(cave, cave_planner, big_planner, max_stale_ms):
    big, bp = big_planner
    e = Engine(cache_mb=16, refresh_cpu=0.0, ack_wait_ms=0.0, max_stale_ms=max_stale_ms)
    try:
        e.add_map("cave", cave, planner=cave_planner)
        e.add_map("big", big, planner=bp)
        for name, cell in (("cave", [int(v) for v in np.argwhere(~cave.occupied)[0]]), ("big", [300, 300])):
            assert update(e, name, set_occupied=[cell]).version == 1
        cave_ms = default_stale_ms(cave.n_free) if max_stale_ms is None else max_stale_ms
        big_ms = default_stale_ms(bp.n_free) if max_stale_ms is None else max_stale_ms
        if max_stale_ms is None:
            assert cave_ms == 5000.0 and big_ms == round(5000.0 * bp.n_free / 200_000) > 8000.0
        st = status(e)
        by_name = {m.name: m for m in st.maps}
        assert (by_name["cave"].max_stale_ms, by_name["big"].max_stale_ms) == (cave_ms, big_ms)
        assert st.freshness.max_stale_ms == max(cave_ms, big_ms)
        assert st.freshness.max_stale_ms_by_size is (max_stale_ms is None)
        # a field of version 0, superseded when version 1 was installed: within each
        # map's bound until that bound has passed, and never beyond it
        for name, ms in (("cave", cave_ms), ("big", big_ms)):
            slot = e.maps[name]
            t1 = slot.installed_at[1]
            assert e.bounds.ok(slot, 0, 1, t1 + ms / 1e3 - 0.05)
            assert not e.bounds.ok(slot, 0, 1, t1 + ms / 1e3 + 0.05)
            assert e.bounds.ok(slot, 1, 1, t1 + 3600.0)  # the newest version's field: always
        if max_stale_ms is None:  # 8 s after: too old on the cave map, not on the big one
            now = time.monotonic() + 8.0
            assert not e.bounds.ok(e.maps["cave"], 0, 1, now) and e.bounds.ok(e.maps["big"], 0, 1, now)
    finally:
        e.close()


def test_cli_time_bound_is_by_size_unless_given(capsys):
    from mu_service.cli import parse_args

    assert parse_args(["--map", "maps/cave.png"]).max_stale_ms is None
    assert parse_args(["--map", "maps/cave.png", "--max-stale-ms", "2500"]).max_stale_ms == 2500.0
    for bad in ("-1", "inf", "nan"):
        with pytest.raises(SystemExit) as exc:
            parse_args(["--map", "maps/cave.png", "--max-stale-ms", bad])
        assert exc.value.code == 2
        assert f"--max-stale-ms must be a finite number >= 0, got {float(bad)}" in capsys.readouterr().err


def test_a_map_s_own_time_bound_wins_over_the_global_one_and_the_bound_by_size(cave, cave_planner, big_planner):
    """``--map-option NAME:max_stale_ms=MS``: the cave map's own 800 ms bound, over
    ``--max-stale-ms 3000``, which the big map keeps; status reports each."""
    big, bp = big_planner
    e = Engine(cache_mb=16, refresh_cpu=0.0, ack_wait_ms=0.0, max_stale_ms=3000.0, map_stale_ms={"cave": 800.0})
    try:
        e.add_map("cave", cave, planner=cave_planner)
        e.add_map("big", big, planner=bp)
        for name, cell in (("cave", [int(v) for v in np.argwhere(~cave.occupied)[0]]), ("big", [300, 300])):
            assert update(e, name, set_occupied=[cell]).version == 1
        by_name = {m.name: m for m in status(e).maps}
        assert (by_name["cave"].max_stale_ms, by_name["big"].max_stale_ms) == (800.0, 3000.0)
        for name, ms in (("cave", 800.0), ("big", 3000.0)):
            slot = e.maps[name]
            t1 = slot.installed_at[1]
            assert e.bounds.ok(slot, 0, 1, t1 + ms / 1e3 - 0.05) and not e.bounds.ok(slot, 0, 1, t1 + ms / 1e3 + 0.05)
    finally:
        e.close()
    with pytest.raises(ValueError, match="'cave' must be a finite number >= 0, got -1"):
        StalenessBounds(64, None, {"cave": -1})


def test_cli_map_time_bound_is_checked_and_named():
    from mu_service.cli import map_settings, map_time_bounds

    opts = map_settings(["cave:max_stale_ms=750", "work:corners=forbid"], ["cave", "work"])
    assert map_time_bounds(opts) == {"cave": 750.0}
    for bad in ("-5", "inf", "nan", "soon"):
        with pytest.raises(ValueError, match=f"cave:max_stale_ms must be a finite number >= 0, got '{bad}'"):
            map_time_bounds(map_settings([f"cave:max_stale_ms={bad}"], ["cave"]))
