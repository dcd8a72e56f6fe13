"""Several goals' fields in one pass over the supernodal factor (Planner.fields,
planner._multisolve): each equals the single solve's field to rounding, certifies on
its own, on plain and extended fronts, with exact zeros (another component) and
exact redos."""

from __future__ import annotations

import numpy as np
import pytest

from mu_service.planner import Planner
from mu_service.planner.generate import maze, random_obstacles
from mu_service.planner.supernodal import SupernodalFactor


def assert_same_field(a, b, rtol=1e-11):
    fa, fb = np.isfinite(a.log_mu), np.isfinite(b.log_mu)
    assert np.array_equal(fa, fb)
    scale = max(1.0, float(np.abs(b.log_mu[fb]).max()))
    np.testing.assert_allclose(a.log_mu[fa], b.log_mu[fa], rtol=0, atol=rtol * scale)
    assert a.goals == b.goals and np.array_equal(a.goal_mask, b.goal_mask)


def two_rooms(n: int = 90) -> np.ndarray:
    """Random obstacles and a wall that cuts off a room: goals on both sides, so every
    field is exactly zero (log mu = -inf) on the other side."""
    occ = random_obstacles(n, n, 0.25, seed=11)
    occ[:, n // 3] = True
    return occ


def goals_of(occ: np.ndarray, k: int, seed: int) -> list[tuple[int, int]]:
    free = np.argwhere(~occ)
    rng = np.random.default_rng(seed)
    return [tuple(map(int, free[i])) for i in rng.choice(len(free), k, replace=False)]


def test_fields_equal_single_solves_and_certify():
    occ = two_rooms()
    p = Planner(occ)
    assert isinstance(p.factor, SupernodalFactor)
    goals = goals_of(occ, 9, seed=3)
    cols = occ.shape[1] // 3
    assert any(c < cols for _r, c in goals) and any(c > cols for _r, c in goals)
    batch = p.fields(goals)
    assert len(batch) == len(goals)
    for g, f in zip(goals, batch):
        single = p.field(g)
        assert f.residual < 1e-9
        assert_same_field(f, single)
        assert f.log_mu[g] == 0.0
        # the paths they give are the same, step by step
        start = goals_of(occ, 1, seed=g[0] * 1000 + g[1])[0]
        if np.isfinite(single.log_mu[start]):
            assert p.plan(start, g, field=f).cells == p.plan(start, g, field=single).cells
    # the batch's work arrays are reused: a second, smaller batch is still right
    for g, f in zip(goals[:3], p.fields(goals[:3])):
        assert_same_field(f, p.field(g))


def test_fields_on_extended_fronts_equal_the_log_domain_reference():
    occ = maze(60, 1, seed=3)  # 1-cell corridors: fronts in extended range, outputs far below double range
    p = Planner(occ, mode="double")
    assert p.factor.isext.any()
    ref = Planner(occ, mode="log")
    free = [tuple(map(int, x)) for x in np.argwhere(~occ)]
    goals = [free[0], free[len(free) // 2], free[-1], free[len(free) // 5]]
    batch = p.fields(goals)
    assert p.factor.redone > 0  # fronts solved term by term or redone exactly, column by column
    for g, f in zip(goals, batch):
        assert f.residual < 1e-9
        assert f.log_mu[np.isfinite(f.log_mu)].min() < -700  # far beyond double range
        assert_same_field(f, ref.field(g))
        assert_same_field(f, p.field(g))


def test_fields_check_every_goal_first():
    occ = two_rooms(40)
    p = Planner(occ)
    blocked = tuple(map(int, np.argwhere(occ)[0]))
    from mu_service.planner.errors import GoalOccupied

    with pytest.raises(GoalOccupied):
        p.fields(goals_of(occ, 2, seed=1) + [blocked])
    # a log-domain factor (no batch) gives the single solves
    q = Planner(occ, mode="log")
    for g, f in zip(goals_of(occ, 3, seed=2), q.fields(goals_of(occ, 3, seed=2))):
        assert_same_field(f, q.field(g), rtol=0)


def test_batches_of_other_sizes_and_after_updates_reuse_the_work_arrays_and_stay_exact():
    """The batch's work arrays are reused by batches of another size and by the same map
    after an update (a few unknowns fewer or more): new ones cost first-touch page
    faults (bench/refresh_batches.py).  The fields stay equal to their single solves."""
    from mu_service.planner import _multisolve

    occ = two_rooms()
    p = Planner(occ)
    goals = goals_of(occ, 12, seed=5)
    seen = []

    def check(planner, batch):
        for g, f in zip(batch, planner.fields(batch)):
            assert f.residual < 1e-9
            assert_same_field(f, planner.field(g))
        seen.append(tuple(id(a) for a in _multisolve._local.work[2:]))

    check(p, goals[:5])
    check(p, goals[5:8])  # a smaller batch
    check(p, goals[:5])
    changed = occ.copy()
    for r, c in [c for c in goals_of(occ, 40, seed=6) if c not in goals][:6]:
        changed[r, c] = True  # six unknowns fewer
    q = p.updated(changed)
    assert q.factor.n == p.factor.n - 6
    check(q, goals[:4])
    freed = changed.copy()
    wall = np.argwhere(occ[:, occ.shape[1] // 3])
    freed[int(wall[len(wall) // 2][0]), occ.shape[1] // 3] = False  # a door: one more than p
    r = q.updated(freed)
    assert r.factor.n == p.factor.n - 5
    check(r, goals[4:8])
    assert len(seen) == 5 and len(set(seen)) == 1, "a batch reallocated the work arrays"


@pytest.mark.parametrize("case", ["plain", "two_rooms", "maze"])
def test_certificates_of_a_batch_equal_the_single_kernel_on_the_same_outputs(case):
    """The batch's certificates (four right-hand sides per pass, planner._multisolve) are
    those :func:`_kernels.residual_padded` gives each column's own outputs, bit for bit:
    plain fields, exact zeros in another component in some lanes only (two_rooms: goals
    on both sides of a wall), and fields far below double range (a maze: cells near
    underflow, taken in extended range by the single kernel); batches of 1 to 9 (the
    last group of four part empty) and a goal twice."""
    from mu_service.planner import _kernels as K
    from mu_service.planner import _multisolve

    occ = {"plain": random_obstacles(50, 60, 0.2, seed=4), "two_rooms": two_rooms(60),
           "maze": maze(40, 1, seed=5)}[case]
    p = Planner(occ, mode="double") if case == "maze" else Planner(occ)
    h, w = p.shape
    free = p.free
    grid = (p.shape, np.flatnonzero(~free).astype(np.int64), np.flatnonzero(~np.pad(free, 1)).astype(np.int64),
            p.moves, p.level, p.dlut, p._free_rows, p._free_cols)
    goals = goals_of(occ, 9, seed=7)
    for batch in (goals[:1], goals[:3], goals[:4] + goals[1:2], goals):
        src = [p._free_index(*g) for g in batch]
        out = list(_multisolve.solve_many(p.factor, src, p._pos, p._pos_pad, grid, p.weights))
        n, R = p.factor.n, len(batch)
        wk = _multisolve._local.work
        RS = _multisolve.padded(R, n, h * w)  # zero columns up to a multiple of 8
        assert RS % 8 == 0
        XM, XE, UP = wk[3][:n * RS].reshape(n, RS), wk[4][:n * RS].reshape(n, RS), wk[8]
        for r, (g, (log_mu, residual)) in enumerate(zip(batch, out)):
            gmask = np.zeros(p.shape, dtype=bool)
            gmask[g] = True
            ref = K.residual_padded(log_mu, np.ascontiguousarray(UP[r // 4, :, r % 4]).reshape(h + 2, w + 2), p.moves,
                                    p.level, p.dlut, gmask, p._pos_pad, np.ascontiguousarray(XM[:, r]),
                                    np.ascontiguousarray(XE[:, r]), p._free_rows, p._free_cols, *p.weights)
            assert residual == ref, (case, R, r)
            assert residual < 1e-9
            assert_same_field(Field_of(log_mu, g), p.field(g))


def Field_of(log_mu, g):
    """The parts of a Field that assert_same_field compares."""
    from types import SimpleNamespace

    gmask = np.zeros(log_mu.shape, dtype=bool)
    gmask[g] = True
    return SimpleNamespace(log_mu=log_mu, goals=(g,), goal_mask=gmask)


def test_the_batch_certificate_fails_a_broken_field_as_the_single_kernel_does():
    """A certificate must be able to fail: in one column of a batch's outputs, a cell
    set to u = 0 (log μ -inf) beside cells above 0, or a cell's u scaled by 1.5, gives
    that column the certificate :func:`_kernels.residual_padded` gives the same broken
    outputs (inf; about log 1.5), and leaves the other columns' as they were."""
    from mu_service.planner import _kernels as K
    from mu_service.planner import _multisolve

    occ = random_obstacles(40, 50, 0.2, seed=8)
    p = Planner(occ)
    h, w = p.shape
    free = p.free
    grid = (p.shape, np.flatnonzero(~free).astype(np.int64), np.flatnonzero(~np.pad(free, 1)).astype(np.int64),
            p.moves, p.level, p.dlut, p._free_rows, p._free_cols)
    goals = goals_of(occ, 6, seed=9)
    src = [p._free_index(*g) for g in goals]
    clean = [res for _lm, res in _multisolve.solve_many(p.factor, src, p._pos, p._pos_pad, grid, p.weights)]
    n, R = p.factor.n, len(goals)
    wk = _multisolve._local.work
    XM, XE, LOGMU, UP = wk[3][:n * R].reshape(n, R), wk[4][:n * R].reshape(n, R), wk[7], wk[8]
    gpad = np.full(8, -1, dtype=np.int64)
    gpad[:R] = p._pos_pad[p.factor.iperm[src]]
    # a free cell with a free neighbour, not a goal, reached by the fields
    cell = next(tuple(map(int, c)) for c in np.argwhere(free) if tuple(c) not in goals and p.moves[tuple(c)]
                and all(np.isfinite(LOGMU[r][tuple(c)]) for r in range(R)))
    i = (cell[0] + 1) * (w + 2) + cell[1] + 1
    for r, (u_new, lm_new) in ((2, (0.0, -np.inf)), (4, (None, None))):
        saved = UP[r // 4, i, r % 4], LOGMU[r][cell]
        if u_new is None:
            u_new, lm_new = saved[0] * 1.5, saved[1] + np.log(1.5)
        UP[r // 4, i, r % 4], LOGMU[r][cell] = u_new, lm_new
        res, full = np.empty(R), np.zeros(R, dtype=bool)
        _multisolve._residual_many(UP, LOGMU, R, gpad, p.moves, p.level, p.dlut, p._free_rows, p._free_cols,
                                   *p.weights, res, full)
        gmask = np.zeros(p.shape, dtype=bool)
        gmask[goals[r]] = True
        ref = K.residual_padded(np.ascontiguousarray(LOGMU[r]),
                                np.ascontiguousarray(UP[r // 4, :, r % 4]).reshape(h + 2, w + 2), p.moves, p.level,
                                p.dlut, gmask, p._pos_pad, np.ascontiguousarray(XM[:, r]),
                                np.ascontiguousarray(XE[:, r]), p._free_rows, p._free_cols, *p.weights)
        assert not full.any()
        assert res[r] == ref and res[r] > 0.3, (r, res[r], ref)
        assert all(res[k] == clean[k] for k in range(R) if k != r)
        UP[r // 4, i, r % 4], LOGMU[r][cell] = saved


@pytest.mark.parametrize("size", [3, 7, 12])
def test_zero_columns_padding_a_batch_change_no_bit(size, monkeypatch):
    """A batch of another size than a multiple of 8 runs padded with zero columns (the
    vector kernels' eight lanes); unpadded (PAD_BYTES 0), its last columns run in the
    scalar loops.  Both give the same fields and certificates, bit for bit, on plain
    fronts and on extended ones (a maze of 1-cell corridors)."""
    from mu_service.planner import _multisolve

    for occ, mode in ((two_rooms(), "auto"), (maze(40, 1, seed=5), "double")):
        p = Planner(occ, mode=mode)
        goals = goals_of(occ, size, seed=size)
        assert _multisolve.padded(size, p.factor.n, occ.size) % 8 == 0
        padded = p.fields(goals)
        monkeypatch.setattr(_multisolve, "PAD_BYTES", 0)
        assert _multisolve.padded(size, p.factor.n, occ.size) == size
        plain = p.fields(goals)
        monkeypatch.undo()
        for a, b in zip(padded, plain):
            assert np.array_equal(a.log_mu.view(np.int64), b.log_mu.view(np.int64))
            assert a.residual == b.residual
