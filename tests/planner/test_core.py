"""The μ-planner core: exactness, paths, invariants and typed errors."""

from __future__ import annotations

import numpy as np
import pytest

from mu_service.planner import (
    GoalOccupied,
    GoalOutsideMap,
    InvalidRequest,
    NoValidPath,
    Planner,
    StartOccupied,
    StartOutsideMap,
)
from mu_service.planner.generate import maze, random_obstacles
from mu_service.planner.operator import NEIGHBOURS, paper_system


def grid(text: str) -> np.ndarray:
    rows = [r.strip() for r in text.strip().splitlines()]
    return np.array([[ch == "#" for ch in r] for r in rows], dtype=bool)


RULES = ("allow", "no-squeeze", "forbid")


def step_allowed(occ: np.ndarray, a, b, corners: str) -> bool:
    """The corner rule, written out: a diagonal step needs one ("no-squeeze") or
    both ("forbid") of its two orthogonal cells free; "allow" needs neither."""
    (r0, c0), (r1, c1) = a, b
    h, w = occ.shape
    if not (0 <= r1 < h and 0 <= c1 < w) or occ[r1, c1] or max(abs(r1 - r0), abs(c1 - c0)) != 1:
        return False
    if r0 == r1 or c0 == c1 or corners == "allow":
        return True
    sides = [not occ[r1, c0], not occ[r0, c1]]
    return any(sides) if corners == "no-squeeze" else all(sides)


def dense_mu(occ: np.ndarray, goal, k1=-1.0, k2=1.0, corners="no-squeeze") -> np.ndarray:
    """Independent dense solve of eq. 19, mu = (I - Pi)^-1 chi, as an (H, W) grid."""
    Pi, chi, idx = paper_system(~occ, goal, k1, k2, corners=corners)
    mu = np.linalg.solve(np.eye(len(chi)) - Pi, chi)
    out = np.full(occ.shape, np.nan)
    out[~occ] = mu
    return out


def dense_ascent(mu: np.ndarray, occ: np.ndarray, start, goal, k1=-1.0, k2=1.0, corners="no-squeeze"):
    """Greedy ascent on a dense mu grid with the documented tie rule: the best
    neighbour allowed by the corner rule by log u = log((mu - K1)/(K2 - K1));
    values within 1e-11 of it (relative) are ties, taken in the order N, E, S,
    W, NE, SE, SW, NW."""
    h, w = occ.shape
    with np.errstate(divide="ignore"):
        lu = np.log(np.maximum((mu - k1) / (k2 - k1), 0.0))
    path = [tuple(start)]
    r, c = start
    while (r, c) != tuple(goal):
        cur = lu[r, c]
        nbrs = [(r + dr, c + dc) for dr, dc in NEIGHBOURS if step_allowed(occ, (r, c), (r + dr, c + dc), corners)]
        best = max(lu[n] for n in nbrs)
        assert best > cur, "dense ascent stalled"
        tol = 1e-11 * max(1.0, abs(best))
        nxt = next(n for n in nbrs if lu[n] > cur and lu[n] >= best - tol)
        r, c = nxt
        path.append(nxt)
    return path


def check_invariants(p: Planner, plan, goal_cells) -> None:
    cells = plan.cells
    assert cells[-1] in set(map(tuple, goal_cells))
    for (r0, c0), (r1, c1) in zip(cells, cells[1:]):
        assert max(abs(r1 - r0), abs(c1 - c0)) == 1, "step is not 8-connected"
        assert step_allowed(p.occupied, (r0, c0), (r1, c1), p.corners), \
            f"step {(r0, c0)}->{(r1, c1)} breaks the corner rule {p.corners!r}"
    for r, c in cells:
        assert not p.occupied[r, c], f"path crosses occupied cell {(r, c)}"
    lm = np.array(plan.log_mu)
    assert np.all(np.diff(lm) > 0), "mu does not strictly increase along the path"
    assert plan.n_steps == len(cells) - 1


# ----------------------------------------------------------------- exact paths

def test_straight_corridor_path_is_exact():
    occ = grid("""
        #######
        #.....#
        #######
    """)
    p = Planner(occ)
    plan = p.plan((1, 1), (1, 5))
    assert plan.cells == [(1, 1), (1, 2), (1, 3), (1, 4), (1, 5)]
    assert plan.n_steps == 4 and plan.length == 4.0
    assert plan.d_min == 1.0 and plan.d_avg == 1.0


def test_open_room_goes_straight_along_symmetry_axis():
    occ = np.zeros((5, 9), dtype=bool)
    p = Planner(occ)
    plan = p.plan((2, 0), (2, 8))
    assert plan.cells == [(2, c) for c in range(9)]


def test_detour_around_wall_matches_dense_reference():
    occ = grid("""
        .........
        ....#....
        ....#....
        ....#....
        .........
    """)
    start, goal = (2, 1), (2, 7)
    p = Planner(occ)
    plan = p.plan(start, goal)
    expected = dense_ascent(dense_mu(occ, goal), occ, start, goal)
    assert plan.cells == expected
    # around the wall's end, never through it
    assert all(c != 4 or r in (0, 4) for r, c in plan.cells)
    check_invariants(p, plan, [goal])


def test_diagonal_move_lengths():
    occ = np.zeros((4, 4), dtype=bool)
    p = Planner(occ)
    plan = p.plan((0, 0), (3, 3))
    assert plan.cells == [(0, 0), (1, 1), (2, 2), (3, 3)]
    assert plan.length == pytest.approx(3 * np.sqrt(2))
    # border counts as boundary: corner cells are at distance 1
    assert plan.d_min == 1.0


# ------------------------------------------------------------ dense reference

@pytest.mark.parametrize("corners", RULES)
@pytest.mark.parametrize("seed", range(6))
def test_field_matches_dense_solve_of_eq19(seed, corners):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(5, 14, size=2)
    occ = random_obstacles(int(h), int(w), 0.25, seed=seed)
    free = np.argwhere(~occ)
    goal = tuple(free[rng.integers(len(free))])
    p = Planner(occ, corners=corners)
    f = p.field(goal)
    assert f.residual < 1e-12
    u_ref = (dense_mu(occ, goal, corners=corners) + 1.0) / 2.0  # K1=-1, K2=1
    u = np.exp(f.log_mu)
    np.testing.assert_allclose(u[~occ], u_ref[~occ], rtol=0, atol=1e-12)
    assert np.all(f.log_mu[occ] == -np.inf)
    assert f.log_mu[goal] == 0.0
    # and every connected start's path is the dense field's ascent under the rule
    for s in np.argwhere(np.isfinite(f.log_mu) & ~occ)[::3]:
        s = tuple(map(int, s))
        plan = p.plan(s, goal, field=f)
        assert plan.cells == dense_ascent(2 * u_ref - 1, occ, s, goal, corners=corners)
        check_invariants(p, plan, [goal])


@pytest.mark.parametrize("k1,k2", [(-1.0, 1.0), (0.0, 1.0), (-7.5, -2.0), (3.0, 100.0)])
def test_any_k2_above_k1_gives_the_same_path(k1, k2):
    occ = random_obstacles(12, 15, 0.2, seed=42)
    free = [tuple(x) for x in np.argwhere(~occ)]
    start, goal = free[0], free[-1]
    p = Planner(occ, k1=k1, k2=k2)
    mu = dense_mu(occ, goal, k1, k2)
    if not np.isfinite(p.field(goal).log_mu[start]):
        pytest.skip("start not connected")  # pragma: no cover - seed chosen connected
    assert p.plan(start, goal).cells == dense_ascent(mu, occ, start, goal, k1, k2)
    assert p.plan(start, goal).cells == Planner(occ).plan(start, goal).cells
    # the field's mu() recovers the paper's measure
    np.testing.assert_allclose(p.field(goal).mu(k1, k2)[~occ], mu[~occ], atol=1e-10 * (abs(k1) + abs(k2)))


def test_invalid_k_rejected():
    with pytest.raises(InvalidRequest, match="K1 < K2"):
        Planner(np.zeros((3, 3), bool), k1=1.0, k2=1.0)


def test_goal_set_matches_dense_solve():
    occ = random_obstacles(10, 12, 0.2, seed=3)
    free = [tuple(x) for x in np.argwhere(~occ)]
    goals = [free[5], free[6], free[-3]]
    p = Planner(occ)
    f = p.field(goals)
    # dense: all goal cells fixed at u=1
    n = occ.size
    Aeq = np.eye(n)
    b = np.zeros(n)
    h, w = occ.shape
    for r in range(h):
        for c in range(w):
            i = r * w + c
            if occ[r, c]:
                continue
            if (r, c) in goals:
                b[i] = 1.0
                continue
            for dr, dc in NEIGHBOURS:
                rr, cc = r + dr, c + dc
                if step_allowed(occ, (r, c), (rr, cc), p.corners):
                    Aeq[i, rr * w + cc] -= 1 / 8
    u_ref = np.linalg.solve(Aeq, b).reshape(h, w)
    np.testing.assert_allclose(np.exp(f.log_mu)[~occ], u_ref[~occ], atol=1e-12)
    plan = p.plan(free[0], goals, field=f)
    check_invariants(p, plan, goals)


def test_goal_region_interior_cells():
    occ = np.zeros((12, 12), dtype=bool)
    dock = [(r, c) for r in range(4, 8) for c in range(4, 8)]
    p = Planner(occ)
    f = p.field(dock)
    assert all(f.log_mu[g] == 0.0 for g in dock)
    assert f.residual < 1e-12
    plan = p.plan((0, 0), dock, field=f)
    assert plan.cells[-1] == (4, 4)


def test_log_and_double_factors_agree():
    occ = maze(12, (1, 3), seed=5)
    g = tuple(np.argwhere(~occ)[0])
    a = Planner(occ, mode="double").field(g).log_mu
    b = Planner(occ, mode="log").field(g).log_mu
    fin = np.isfinite(a)
    assert np.array_equal(fin, np.isfinite(b))
    np.testing.assert_allclose(a[fin], b[fin], rtol=1e-11, atol=1e-11)


# ------------------------------------------------------------- never underflow

@pytest.mark.parametrize("mode", ["auto", "double"])
def test_one_cell_maze_never_underflows(mode):
    occ = maze(160, 1, seed=0)  # 321 x 321, 1-cell corridors
    assert occ.shape == (321, 321)
    p = Planner(occ, mode=mode)
    f0 = p.factor
    if mode == "auto":
        # most entries of the dense fronts are exact zeros here: the scalar
        # log-domain factor is faster, and chosen up front
        assert p.factor_kind == "log" and "exact recomputation" in p.factor_choice
    else:
        # the supernodal fronts that leave double range are extended (tile exponents)
        assert p.factor_kind == "double" and f0.isext.any()
    assert f0.exact
    goal = (1, 1)
    f = p.field(goal)
    assert p.factor is f0 and f.method.startswith(f"{p.factor_kind}-factor")
    lm = f.log_mu
    assert np.all(np.isfinite(lm[~occ])), "a connected cell got log mu = -inf"
    assert lm[~occ].min() < -20000  # far beyond double range: mu ~ exp(-20000)
    assert f.residual < 1e-9
    # plain double precision loses most of the maze
    u = p.field_double(goal)
    assert np.count_nonzero(u[~occ] == 0) > 0.5 * np.count_nonzero(~occ)
    assert_no_local_maximum(p, f)


def assert_no_local_maximum(p: Planner, f) -> None:
    """Every connected free non-goal cell has a strictly higher neighbour among
    the moves its corner rule allows."""
    lm = f.log_mu
    h, w = lm.shape
    pad = np.full((h + 2, w + 2), -np.inf)
    pad[1:-1, 1:-1] = np.where(p.free, lm, -np.inf)
    best = np.full((h, w), -np.inf)
    for d, (dr, dc) in enumerate(NEIGHBOURS):
        allowed = (p.moves >> d) & 1 == 1
        best = np.maximum(best, np.where(allowed, pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w], -np.inf))
    cand = np.isfinite(lm) & p.free & ~f.goal_mask
    assert np.all(best[cand] > lm[cand]), f"{np.count_nonzero(best[cand] <= lm[cand])} local maxima"


def test_mixed_width_maze_ascent_reaches_goal_from_every_start():
    occ = maze(90, (1, 3), seed=11, loops=0.02)
    assert min(occ.shape) >= 257
    p = Planner(occ)
    free = np.argwhere(~occ)
    goal = tuple(free[len(free) // 2])
    f = p.field(goal)
    assert np.all(np.isfinite(f.log_mu[~occ]))
    assert f.residual < 1e-9
    assert_no_local_maximum(p, f)  # implies ascent succeeds from every start
    rng = np.random.default_rng(0)
    for i in rng.choice(len(free), 100, replace=False):
        plan = p.plan(tuple(free[i]), goal, field=f)
        assert plan.cells[-1] == goal
    plan = p.plan(tuple(free[0]), goal, field=f)
    check_invariants(p, plan, [goal])


def test_residual_certificate_detects_a_wrong_field():
    occ = random_obstacles(20, 20, 0.2, seed=1)
    p = Planner(occ)
    g = tuple(np.argwhere(~occ)[0])
    f = p.field(g)
    assert f.residual < 1e-12
    from mu_service.planner import _kernels as K

    bad = f.log_mu.copy()
    r, c = np.argwhere(~occ & ~f.goal_mask & np.isfinite(bad))[7]
    bad[r, c] += 1e-3
    assert K.harmonic_residual(bad, p.moves, f.goal_mask) == pytest.approx(1e-3, rel=0.2)


def _certificate(p, log_mu, gmask):
    """``K.residual_padded`` on inputs rebuilt from a log field alone: u on the
    padded grid, and u as mantissa/exponent in row-major free-cell order."""
    from mu_service.planner import _kernels as K

    h, w = log_mu.shape
    upad = np.zeros((h + 2, w + 2))
    with np.errstate(under="ignore"):
        upad[1:-1, 1:-1] = np.where(p.free, np.exp(log_mu), 0.0)
    pos = np.flatnonzero(p.free.ravel())
    lv = log_mu.ravel()[pos]
    fin = np.isfinite(lv)
    e = np.where(fin, np.floor(np.where(fin, lv, 0.0) / np.log(2.0)), 0.0)
    m = np.where(fin, np.exp(np.where(fin, lv, 0.0) - e * np.log(2.0)), 0.0)
    posu = pos + (pos // w) * 2 + w + 3
    return K.residual_padded(log_mu, upad, p.moves, p.level, p.dlut, gmask, posu, m, e.astype(np.int64),
                             p._free_rows, p._free_cols, *p.weights)


@pytest.mark.parametrize("cells, width, kind", [(64, 1, "log"), (64, 1, "double"), (30, 3, "double")])
def test_certificate_in_extended_range_matches_the_log_domain_reference(cells, width, kind):
    # narrow corridors: most cells underflow double, so most of the certificate
    # runs in extended exponent range (and so do the factor's top fronts)
    occ = maze(cells, width, seed=3)
    p = Planner(occ, mode="auto" if kind == "log" else kind)
    g = (1, 1)
    f = p.field(g)
    assert p.factor_kind == kind and p.factor.exact
    from mu_service.planner import _kernels as K

    deep = np.isfinite(f.log_mu) & (f.log_mu < -800)
    assert deep.sum() > (0.8 if width == 1 else 0.3) * (~occ).sum()
    assert width > 1 or deep.sum() > 4096
    ref = K.harmonic_residual(f.log_mu, p.moves, f.goal_mask)
    assert f.residual < 1e-9 and ref < 1e-9
    # extended range throughout (factor, both substitutions, certificate): a few ulps
    assert f.residual < 1e-13
    assert _certificate(p, f.log_mu, f.goal_mask) < 1e-9
    # an error of 1e-3 in one cell shows up as a residual of about 1e-3, deep
    # in the underflow range and near the goal alike
    for cell in (tuple(np.argwhere(deep)[len(np.argwhere(deep)) // 2]),
                 tuple(np.argwhere(np.isfinite(f.log_mu) & (f.log_mu > -50) & ~f.goal_mask)[0])):
        bad = f.log_mu.copy()
        bad[cell] += 1e-3
        assert _certificate(p, bad, f.goal_mask) == pytest.approx(1e-3, rel=0.2)
        assert K.harmonic_residual(bad, p.moves, f.goal_mask) == pytest.approx(1e-3, rel=0.2)


def test_certificate_flags_a_cell_cut_off_wrongly():
    occ = random_obstacles(30, 30, 0.2, seed=4)
    p = Planner(occ)
    g = tuple(np.argwhere(~occ)[0])
    f = p.field(g)
    assert _certificate(p, f.log_mu, f.goal_mask) < 1e-12
    bad = f.log_mu.copy()
    cell = tuple(np.argwhere(np.isfinite(bad) & ~f.goal_mask)[10])
    bad[cell] = -np.inf  # a reachable cell at u = 0
    assert _certificate(p, bad, f.goal_mask) == np.inf


# ------------------------------------------------------------------ components

def test_disconnected_start_is_no_valid_path():
    occ = grid("""
        ...#...
        ...#...
        ...#...
    """)
    p = Planner(occ)
    f = p.field((1, 5))
    assert np.all(f.log_mu[:, :3] == -np.inf)
    assert np.all(np.isfinite(f.log_mu[:, 4:]))
    with pytest.raises(NoValidPath, match=r"\(1, 0\)"):
        p.plan((1, 0), (1, 5))


# ---------------------------------------------------------------- typed errors

@pytest.mark.parametrize(
    "start,goal,exc,msg",
    [
        ((-1, 0), (1, 1), StartOutsideMap, r"\(-1, 0\)"),
        ((0, 9), (1, 1), StartOutsideMap, r"outside the 3x4 map"),
        ((0, 0), (3, 0), GoalOutsideMap, r"\(3, 0\)"),
        ((0, 3), (1, 1), StartOccupied, r"\(0, 3\)"),
        ((0, 0), (2, 3), GoalOccupied, r"\(2, 3\)"),
        ((0.5, 0), (1, 1), InvalidRequest, r"integer"),
        ((1, 2, 3), (1, 1), InvalidRequest, r"pair"),
    ],
)
def test_typed_errors(start, goal, exc, msg):
    occ = grid("""
        ...#
        ....
        ...#
    """)
    p = Planner(occ)
    with pytest.raises(exc, match=msg):
        p.plan(start, goal)


def test_error_codes_follow_nav2_names():
    assert StartOutsideMap.code == "START_OUTSIDE_MAP"
    assert GoalOccupied.code == "GOAL_OCCUPIED"
    assert NoValidPath.code == "NO_VALID_PATH"


def test_cached_field_for_other_goal_rejected():
    p = Planner(np.zeros((4, 4), bool))
    f = p.field((0, 0))
    with pytest.raises(InvalidRequest, match="field is for goals"):
        p.plan((3, 3), (1, 1), field=f)


def test_double_factor_with_field_beyond_double_range_uses_extended_solve():
    # 3-cell corridors: the factor stays in double range, the field does not
    occ = maze(30, 3, seed=2)
    p = Planner(occ)
    assert p.factor_kind == "double"
    f = p.field((1, 1))
    assert f.log_mu[~occ].min() < -1000
    ref = Planner(occ, mode="log").field((1, 1))
    np.testing.assert_allclose(f.log_mu[~occ], ref.log_mu[~occ], rtol=1e-12, atol=1e-9)
    assert f.residual < 1e-10
    assert_no_local_maximum(p, f)


def test_double_fast_path_matches_log_factor_on_open_map():
    occ = random_obstacles(60, 70, 0.2, seed=9)
    free = [tuple(x) for x in np.argwhere(~occ)]
    for goal in (free[10], [free[10], free[200], free[-5]]):
        a = Planner(occ).field(goal)
        b = Planner(occ, mode="log").field(goal)
        fin = np.isfinite(b.log_mu)
        assert np.array_equal(np.isfinite(a.log_mu), fin)
        np.testing.assert_allclose(a.log_mu[fin], b.log_mu[fin], rtol=1e-11, atol=1e-11)


def test_inexact_double_factor_kept_when_certificate_passes():
    # On large open maps (1024^2 with 20% random obstacles, see bench/scale.py)
    # a few fill entries between far-apart separator cells fall below 1e-280
    # without mattering.  Such a factor is flagged inexact; its fields are then
    # accepted on their certificate and no log factor is built.  Small maps do
    # not underflow, so the flag is set by hand here to exercise that logic.
    occ = random_obstacles(80, 90, 0.2, seed=4)
    p = Planner(occ)
    assert p.factor.exact
    p.factor.tiny = 3
    before = p.factor
    g = tuple(np.argwhere(~occ)[100])
    f = p.field(g)
    assert p.factor is before and p.factor_kind == "double"
    assert f.residual < 1e-12
    ref = Planner(occ, mode="log").field(g)
    fin = np.isfinite(ref.log_mu)
    np.testing.assert_allclose(f.log_mu[fin], ref.log_mu[fin], rtol=1e-11, atol=1e-11)


DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "movingai"


@pytest.mark.parametrize("name", ["maze-32-32-2.map", "room-32-32-4.map", "random-32-32-20.map",
                                  "den312d.map", "Berlin_1_256.map"])
def test_movingai_maps_every_connected_start_reaches_the_goal(name):
    from mu_service.planner import GridMap

    grid = GridMap.load(DATA / name)
    p = Planner(grid)
    free = np.argwhere(grid.free)
    goal = tuple(map(int, free[len(free) // 3]))
    f = p.field(goal)
    assert f.residual < 1e-10
    assert_no_local_maximum(p, f)
    starts = np.argwhere(np.isfinite(f.log_mu) & grid.free)
    rng = np.random.default_rng(7)
    for s in starts[rng.choice(len(starts), min(60, len(starts)), replace=False)]:
        plan = p.plan(tuple(map(int, s)), goal, field=f)
        check_invariants(p, plan, [goal])


# ------------------------------------------------------------------- stencils

@pytest.mark.parametrize("seed", range(3))
def test_isotropic_stencil_matches_dense_reference(seed):
    occ = random_obstacles(9, 13, 0.2, seed=seed)
    free = np.argwhere(~occ)
    goal = tuple(map(int, free[len(free) // 2]))
    p = Planner(occ, stencil="isotropic")
    f = p.field(goal)
    Pi, chi, _ = paper_system(~occ, goal, -1.0, 1.0, stencil="isotropic", corners=p.corners)
    mu = np.linalg.solve(np.eye(len(chi)) - Pi, chi)
    np.testing.assert_allclose(np.exp(f.log_mu)[~occ], (mu + 1) / 2, atol=1e-12)
    assert f.residual < 1e-12
    # and it is a different field from the uniform stencil's
    assert not np.allclose(f.log_mu[~occ], Planner(occ).field(goal).log_mu[~occ])


def test_isotropic_stencil_prefers_straight_moves():
    occ = np.zeros((15, 15), dtype=bool)
    start, goal = (7, 0), (7, 14)
    assert Planner(occ, stencil="isotropic").plan(start, goal).cells == [(7, c) for c in range(15)]


def test_isotropic_stencil_exact_on_one_cell_maze_and_kept_by_updates():
    occ = maze(40, 1, seed=3)
    p = Planner(occ, stencil="isotropic")
    f = p.field((1, 1))
    assert np.all(np.isfinite(f.log_mu[~occ])) and f.residual < 1e-9
    assert_no_local_maximum(p, f)
    ref = Planner(occ, stencil="isotropic", mode="log").field((1, 1))
    np.testing.assert_allclose(f.log_mu[~occ], ref.log_mu[~occ], rtol=1e-12, atol=1e-9)
    occ2 = random_obstacles(40, 40, 0.1, seed=1)
    q = Planner(occ2, stencil="isotropic")
    free = np.argwhere(~occ2)
    cell = tuple(map(int, free[100]))
    occ3 = occ2.copy()
    occ3[cell] = True
    g = tuple(map(int, free[-1]))
    up = q.updated(occ3)
    assert up.stencil == "isotropic"
    np.testing.assert_allclose(up.field(g).log_mu[~occ3],
                               Planner(occ3, stencil="isotropic").field(g).log_mu[~occ3], rtol=1e-11, atol=1e-11)


def test_unknown_stencil_rejected():
    with pytest.raises(InvalidRequest, match="stencil"):
        Planner(np.zeros((3, 3), bool), stencil="hexagonal")
