"""Scale work (issue 6): numba operator and ordering, the supernodal factor, and
``Planner.updated`` with partial refactorization.  Quick maps only; the 1024²
and 2048² measurements are in bench/scale.py."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from mu_service.planner import InvalidRequest, Planner
from mu_service.planner.generate import maze, random_obstacles
from mu_service.planner.operator import _build_operator_reference, build_operator
from mu_service.planner.ordering import _nested_dissection_reference, nested_dissection, nd_tree
from mu_service.planner.supernodal import SupernodalFactor

MAPS = {
    "random20": lambda: random_obstacles(61, 77, 0.2, seed=1),
    "random35": lambda: random_obstacles(50, 40, 0.35, seed=2),
    "maze3": lambda: maze(14, 3, seed=4),
    "maze_mixed": lambda: maze(12, (1, 3), seed=5, loops=0.05),
    "strip": lambda: random_obstacles(3, 200, 0.1, seed=6),
}


def assert_same_field(a, b, rtol=1e-11):
    fa, fb = np.isfinite(a.log_mu), np.isfinite(b.log_mu)
    assert np.array_equal(fa, fb)
    scale = max(1.0, float(np.abs(b.log_mu[fb]).max()))
    np.testing.assert_allclose(a.log_mu[fa], b.log_mu[fa], rtol=0, atol=rtol * scale)


# ------------------------------------------------------- operator and ordering

@pytest.mark.parametrize("name", sorted(MAPS))
def test_compiled_operator_and_ordering_equal_the_reference(name):
    free = ~MAPS[name]()
    A, idx = build_operator(free)
    B, jdx = _build_operator_reference(free)
    assert np.array_equal(idx, jdx)
    assert np.array_equal(A.indptr, B.indptr) and np.array_equal(A.indices, B.indices)
    assert np.array_equal(A.data, B.data)
    assert np.array_equal(nested_dissection(free), _nested_dissection_reference(free))


def test_tree_with_empty_boxes_covers_every_cell_once():
    occ = maze(8, 2, seed=3)
    t = nd_tree(~occ, 24, keep_empty=True)
    sf = SupernodalFactor(np.ones(occ.shape, bool), tree=t)  # all free: pivots = all cells
    assert np.array_equal(np.sort(sf.cells), np.arange(occ.size))
    # postorder: every parent after its children
    assert np.all((t.parent == -1) | (t.parent > np.arange(len(t.parent))))


# ----------------------------------------------------------- supernodal factor

@pytest.mark.parametrize("name", sorted(MAPS))
def test_supernodal_fields_equal_scalar_log_factor(name):
    occ = MAPS[name]()
    free = [tuple(x) for x in np.argwhere(~occ)]
    sup = Planner(occ)
    ref = Planner(occ, mode="log")
    assert isinstance(sup.factor, SupernodalFactor)
    for goal in (free[0], free[len(free) // 2], [free[3], free[len(free) // 3], free[-1]]):
        a, b = sup.field(goal), ref.field(goal)
        assert_same_field(a, b)
        assert a.residual < 1e-9


@pytest.mark.parametrize("name", ["random20", "maze3"])
def test_supernodal_plain_solve_and_factor(name):
    occ = MAPS[name]()
    f = SupernodalFactor(~occ)
    A, _ = build_operator(~occ)
    b = np.random.default_rng(0).random(A.shape[0])
    x = f.solve_double(b)
    np.testing.assert_allclose(x, spla.spsolve(A.tocsc(), b), rtol=1e-10)


def test_threaded_factor_is_bitwise_the_single_threaded_one():
    occ = random_obstacles(90, 110, 0.2, seed=8)
    a = SupernodalFactor(~occ, threads=1)
    b = SupernodalFactor(~occ, threads=2)
    assert np.array_equal(a.entries(), b.entries())


def test_factor_entries_keep_their_sign():
    # M-matrix factor: diagonal > 0, every off-diagonal <= 0
    occ = random_obstacles(40, 45, 0.2, seed=9)
    f = SupernodalFactor(~occ)
    for j in range(len(f.node_ptr) - 1):
        k = f.node_ptr[j + 1] - f.node_ptr[j]
        m = k + f.ring_ptr[j + 1] - f.ring_ptr[j]
        blk = np.asarray(f.Lb[j]).reshape(k, m)  # column-major m x k
        if k:
            assert np.all(np.diag(blk[:, :k]) > 0)
            off = blk.copy()
            off[np.arange(k), np.arange(k)] = 0.0
            assert np.all(off <= 0.0)


def test_scaled_back_substitution_redoes_wide_range_fronts_exactly():
    # 3-cell corridors: log u reaches about -1500, so the big fronts span more
    # than 2^900 and are redone with per-entry exponents
    occ = maze(30, 3, seed=2)
    p = Planner(occ)
    f = p.field((1, 1))
    assert p.factor.redone > 0
    assert p.factor.redone_forward > 0  # the goal's path to the root spans that range too
    assert f.log_mu[~occ].min() < -1000
    assert_same_field(f, Planner(occ, mode="log").field((1, 1)), rtol=1e-12)


def test_cells_cut_off_from_the_goal_are_exact_zeros_without_a_redo():
    # walled-off pockets put exact zeros into fronts on both sides of the solve;
    # they are accepted as exact (every term has a zero factor), not redone
    occ = random_obstacles(60, 70, 0.15, seed=12)
    occ[20:23, :] = True            # a full wall: two components
    occ[40:46, 30:36] = True
    occ[42:44, 32:34] = False       # and a 2x2 pocket inside a block
    p = Planner(occ)
    ref = Planner(occ, mode="log")
    for goal in [(5, 5), (50, 60), (42, 32)]:
        assert not occ[goal]
        f = p.field(goal)
        assert p.factor.redone == 0 and p.factor.redone_forward == 0
        assert_same_field(f, ref.field(goal), rtol=1e-12)
        other = np.isinf(f.log_mu) & ~occ
        assert other.any()
        if goal == (42, 32):
            assert np.isfinite(f.log_mu[~occ]).sum() == 4


# ------------------------------------------------------------------ updates

def _corridor_map():
    occ = random_obstacles(70, 90, 0.15, seed=11)
    occ[:, 44:47] = True          # a wall ...
    occ[30:36, 44:47] = False     # ... with a door
    return occ


UPDATES = {
    "close_door": lambda o: _set(o, (slice(30, 36), slice(44, 47)), True),
    "open_wall": lambda o: _set(o, (slice(10, 14), slice(44, 47)), False),
    "mixed_area": lambda o: _flip(o, (slice(50, 54), slice(20, 25))),
    "border": lambda o: _flip(o, (slice(0, 3), slice(85, 90))),
    "single": lambda o: _flip(o, (slice(40, 41), slice(60, 61))),
}


def _set(o, sl, v):
    o = o.copy()
    o[sl] = v
    return o


def _flip(o, sl):
    o = o.copy()
    o[sl] = ~o[sl]
    return o


@pytest.mark.parametrize("keep_cells", [200, 10**9])
@pytest.mark.parametrize("kind", sorted(UPDATES))
def test_updated_equals_fresh_planner(kind, keep_cells, monkeypatch):
    occ = _corridor_map()
    import mu_service.planner.core as core

    orig = core.SupernodalFactor

    def factory(free, **kw):
        kw.setdefault("keep_cells", keep_cells)
        return orig(free, **kw)

    monkeypatch.setattr(core, "SupernodalFactor", factory)
    p = Planner(occ)
    monkeypatch.setattr(core, "SupernodalFactor", orig)
    goal, goals, start = (33, 80), [(33, 80), (60, 85)], (33, 5)
    for g in (goal, goals):
        p._goals(g)  # the goals are free in every version
    before = p.field(goal).log_mu.copy()
    new = UPDATES[kind](occ)
    new[goal] = new[60, 85] = new[start] = False
    q = p.updated(new)
    assert q is not p and q.factor is not p.factor
    assert q.factor.recomputed < len(q.factor.tree.kind)  # a partial refactorization
    fresh = Planner(new)
    for g in (goal, goals):
        assert_same_field(q.field(g), fresh.field(g))
    if np.isfinite(fresh.field(goal).log_mu[start]):
        assert q.plan(start, goal).cells == fresh.plan(start, goal).cells
    assert q.n_free == fresh.n_free and np.array_equal(q.occupied, new)
    # the old planner is untouched and still answers for the old map
    assert np.array_equal(p.field(goal).log_mu, before)
    # changing back restores the original factor bit for bit
    r = q.updated(occ)
    assert np.array_equal(r.factor.entries(), p.factor.entries())


def test_closing_the_door_cuts_the_route_exactly():
    occ = _corridor_map()
    p = Planner(occ)
    goal, start = (33, 80), (33, 5)
    assert np.isfinite(p.field(goal).log_mu[start])
    closed = UPDATES["close_door"](occ)
    q = p.updated(closed, changed=[(r, c) for r in range(30, 36) for c in range(44, 47)])
    f = q.field(goal)
    assert np.all(f.log_mu[:, :44] == -np.inf)  # the left side is cut off, exactly
    assert f.residual < 1e-9
    reopened = q.updated(occ)
    assert_same_field(reopened.field(goal), p.field(goal))


def test_updated_checks_the_changed_list_and_handles_no_change():
    occ = _corridor_map()
    p = Planner(occ)
    new = UPDATES["single"](occ)
    with pytest.raises(InvalidRequest, match="omits"):
        p.updated(new, changed=[(0, 0)])
    same = p.updated(occ.copy())
    assert same is not p and same.factor is p.factor
    assert_same_field(same.field((33, 80)), p.field((33, 80)))


def test_updated_outgrown_leaf_and_new_shape_fall_back_to_a_fresh_factor():
    occ = np.zeros((60, 60), bool)
    occ[10:50, 10:50] = True  # one big blocked box: an empty leaf of the tree
    p = Planner(occ)
    opened = occ.copy()
    opened[12:48, 12:48] = False
    q = p.updated(opened)
    assert q.factor.tree is not p.factor.tree
    assert_same_field(q.field((0, 0)), Planner(opened).field((0, 0)))
    r = p.updated(np.zeros((30, 40), bool))
    assert r.shape == (30, 40)


def test_updated_on_a_log_factor_maze():
    occ = maze(160, 1, seed=1)  # 321 x 321
    p = Planner(occ, mode="log")
    p.field((1, 1))
    assert p.factor_kind == "log"
    new = occ.copy()
    walls = np.argwhere(occ[1:-1, 1:-1])[:5] + 1
    for r, c in walls:
        new[r, c] = False
    q = p.updated(new)
    assert q.factor_kind == "log"
    assert_same_field(q.field((1, 1)), Planner(new, mode="log").field((1, 1)))


# ------------------------------------------------------- obstacle distance

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from mu_service.planner.metrics import obstacle_distance, obstacle_distance_updated  # noqa: E402


@settings(max_examples=150, deadline=None)
@given(h=st.integers(3, 90), w=st.integers(3, 90), density=st.sampled_from([0.0, 0.05, 0.2, 0.4]),
       seed=st.integers(0, 2**31 - 1), r=st.floats(0, 1), c=st.floats(0, 1),
       size=st.tuples(st.integers(1, 25), st.integers(1, 25)), block=st.booleans(), flips=st.integers(0, 3))
def test_incremental_obstacle_distance_equals_the_full_transform(h, w, density, seed, r, c, size, block, flips):
    occ = random_obstacles(h, w, density, seed=seed) if density else np.zeros((h, w), bool)
    new = occ.copy()
    r0, c0 = int(r * (h - 1)), int(c * (w - 1))
    new[r0:r0 + size[0], c0:c0 + size[1]] = block
    rng = np.random.default_rng(seed)
    for _ in range(flips):  # a few far-apart single cells too
        i, j = rng.integers(h), rng.integers(w)
        new[i, j] = ~new[i, j]
    diff = np.argwhere(new != occ)
    got = obstacle_distance_updated(obstacle_distance(occ), new, diff[:, 0], diff[:, 1])
    assert np.array_equal(got, obstacle_distance(new))


def test_updated_planner_carries_the_obstacle_distance_forward():
    occ = random_obstacles(80, 90, 0.15, seed=13)
    p = Planner(occ)
    free = np.argwhere(~occ)
    p.plan(tuple(free[0]), tuple(free[-1]))  # computes the distance
    assert p._distance is not None
    new = occ.copy()
    new[30:34, 40:47] = True
    q = p.updated(new)
    assert q._distance is not None  # already there, not recomputed lazily
    assert np.array_equal(q.distance, obstacle_distance(new))
    assert np.array_equal(p.distance, obstacle_distance(occ))  # the old planner keeps its own


def test_verify_settles_the_factor_before_any_query(monkeypatch):
    # 1-cell corridors: without the floating-point status flags (a platform where
    # they cannot be read) nothing proves the double factor exact; its entries
    # underflow and fail the certificate
    import mu_service.planner.supernodal as S

    occ = maze(64, 1, seed=7)
    with monkeypatch.context() as m:
        m.setattr(S, "FE_UNDERFLOW", 0)
        p = Planner(occ)
    assert p.factor_kind == "double" and p.factor.tiny > 0 and not p.factor.isext.any()
    assert p.verify() == "log"
    assert p.factor_kind == "log"
    # with the flags, the extended fronts make it exact: nothing to settle
    q = Planner(occ, mode="double")
    assert q.factor.exact and q.factor.isext.any() and q.verify() == "double"
    # an open map's double factor has nothing to check
    q = Planner(random_obstacles(30, 30, 0.1, seed=1))
    assert q.factor.tiny == 0 and q.verify() == "double"
