"""Memory accounting of the planner (issue 13): the estimate before anything large
is allocated, the resident and peak bytes a planner reports, the kept-update knob,
progress reports and the guard before a log-domain factor."""

from __future__ import annotations

import gc
import tracemalloc

import numpy as np
import pytest

from mu_service.planner import Planner
from mu_service.planner.generate import maze, random_obstacles

KEEP_NONE = 1 << 62


def test_estimate_equals_the_factor_s_own_accounting():
    occ = random_obstacles(150, 170, 0.2, seed=4)
    est = Planner.estimate_bytes(occ, keep_cells=(1000, 6000, KEEP_NONE))
    assert set(est) == {1000, 6000, KEEP_NONE}
    # more kept update matrices: more memory, never less
    assert est[1000].kept_updates >= est[6000].kept_updates >= est[KEEP_NONE].kept_updates
    for kc, e in est.items():
        p = Planner(occ, keep_cells=kc)
        f = p.factor
        assert e.free_cells == p.n_free
        assert e.kept_updates == f.kept_bytes
        assert abs(e.factor.resident - f.nbytes) <= 4096 + f.exception_bytes
        assert abs(e.resident - p.nbytes) <= 4096 + f.exception_bytes
        assert abs(e.factor.peak - f.peak_bytes) <= 4096 + f.exception_bytes
        assert e.peak >= p.peak_bytes - 4096
        assert e.update_peak > 0 and e.solve > 0 and e.seconds > 0
    single = Planner.estimate_bytes(occ, keep_cells=6000)
    assert single.resident == est[6000].resident


def test_reported_peak_bounds_the_allocations():
    occ = random_obstacles(260, 300, 0.2, seed=5)
    Planner(random_obstacles(40, 40, 0.2, seed=1))  # compiled kernels loaded outside the trace
    est = Planner.estimate_bytes(occ)
    gc.collect()
    tracemalloc.start()
    try:
        p = Planner(occ)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= p.peak_bytes <= est.peak + 4096
    assert p.nbytes <= p.peak_bytes


def test_update_peak_bounds_an_update():
    occ = random_obstacles(150, 170, 0.2, seed=4)
    est = Planner.estimate_bytes(occ)
    p = Planner(occ)
    new = occ.copy()
    new[70:74, 80:85] = ~new[70:74, 80:85]
    q = p.updated(new)
    assert 0 < q.factor.peak_bytes <= est.update_peak


def test_progress_is_monotone_and_ends_at_one(monkeypatch):
    from mu_service.planner.supernodal import SupernodalFactor

    occ = random_obstacles(300, 300, 0.2, seed=6)
    calls: list[float] = []
    # pieces of any size, as in a factorization long enough for ~200 reports
    monkeypatch.setattr(SupernodalFactor, "PIECE_MIN_S", 0.0)
    Planner(occ, progress=calls.append)
    assert 20 <= len(calls) <= 210
    assert all(a <= b for a, b in zip(calls, calls[1:]))
    assert calls[-1] == 1.0 and 0.0 < calls[0] < 0.2
    # by default this short factorization runs in few pieces (each call of the numeric
    # kernel types its arguments first), still monotone and ending at 1
    monkeypatch.undo()
    few: list[float] = []
    Planner(occ, progress=few.append)
    assert 1 <= len(few) < len(calls) // 2, (len(few), len(calls))
    assert all(a <= b for a, b in zip(few, few[1:])) and few[-1] == 1.0


def test_log_guard_runs_before_the_log_domain_factor_and_may_refuse():
    occ = maze(160, 1, seed=2)  # 321², 1-cell corridors: mode auto takes the log-domain factor
    seen: list[tuple[int, int]] = []

    def guard(planner: Planner, perm: np.ndarray) -> None:
        # the constructor asks before building anything large; updated() asks with the old
        # planner (the new log factor would be built beside it)
        assert planner.factor is None or planner.factor_kind == "log"
        seen.append((planner.n_free, len(perm)))

    p = Planner(occ, log_guard=guard)
    assert p.factor_kind == "log" and seen == [(p.n_free, p.n_free)]
    new = occ.copy()
    new[1, 2] = ~new[1, 2]
    q = p.updated(new)  # a maze update builds a new log-domain factor: asked first too
    assert q.factor_kind == "log" and len(seen) == 2 and seen[1][1] == q.n_free and q.log_guard is guard

    class Refused(MemoryError):
        pass

    def refuse(planner: Planner, perm: np.ndarray) -> None:
        raise Refused("no room")

    with pytest.raises(Refused):
        Planner(occ, log_guard=refuse)
