"""Cost layers (issue 14): Nav2 units, absorption, loading, inflation, updates."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mu_service.planner import GridMap, InvalidRequest, MapLoadError, NoValidPath, Planner
from mu_service.planner import _kernels as K
from mu_service.planner.costs import (
    DEFAULT_COST_WEIGHT,
    absorption,
    diagonal_table,
    inflation_costs,
)
from mu_service.planner.generate import random_obstacles
from mu_service.planner.operator import paper_system

RULES = ("allow", "no-squeeze", "forbid")


def band_map(h=40, w=60, depth=6, gap=4, value=200):
    """An open room with a band of cost ``value`` across it, ``depth`` columns
    deep, from the top wall to ``gap`` cells above the bottom wall."""
    cost = np.zeros((h, w), dtype=np.uint8)
    c0 = w // 2 - depth // 2
    cost[: h - gap, c0:c0 + depth] = value
    return GridMap(np.zeros((h, w), bool), cost=cost), (h // 3, 5), (h // 3, w - 6)


def dense_u(occ, cost, goal, corners, cost_weight=DEFAULT_COST_WEIGHT, stencil="uniform"):
    """u from the dense system with absorption k(cost) per cell (operator.paper_system)."""
    k = absorption(cost_weight, stencil)[cost]
    Pi, chi, _ = paper_system(~occ, goal, corners=corners, absorption=k, stencil=stencil)
    mu = np.linalg.solve(np.eye(len(chi)) - Pi, chi)
    out = np.zeros(occ.shape)
    out[~occ] = (mu + 1) / 2
    return out


# --------------------------------------------------------------- the map from cost to k

def test_cost_to_absorption_is_a_decay_rate():
    k = absorption()
    assert k[0] == 0.0 and np.all(np.diff(k[:253]) > 0) and k[252] < 1
    assert np.all(k[253:] == 0)  # blocked values are no states
    d = diagonal_table()
    np.testing.assert_allclose(d, 1 / (1 - k))
    # a plane wave exp(-lambda x) through a uniform region of cost c is harmonic
    # with absorption: the mean of its 8 neighbours times (1 - k) is itself
    for c in (1, 50, 200, 252):
        lam = DEFAULT_COST_WEIGHT * c / 252
        u = lambda x: np.exp(-lam * x)  # noqa: E731
        nb = [u(dx) for dx in (-1, 1, 0, 0, -1, -1, 1, 1)]  # W, E, N, S, NW, SW, NE, SE
        assert (1 - k[c]) * np.mean(nb) == pytest.approx(u(0), rel=1e-12)
    with pytest.raises(InvalidRequest, match="cost_weight"):
        Planner(np.zeros((3, 3), bool), cost_weight=-1)
    with pytest.raises(InvalidRequest, match="cost_weight"):
        Planner(np.zeros((3, 3), bool), cost_weight=float("nan"))


# ------------------------------------------------------------------ paths

def test_a_wide_costly_band_is_avoided_when_a_free_detour_exists():
    grid, start, goal = band_map()
    plan = Planner(grid).plan(start, goal)
    assert all(grid.cost[r, c] == 0 for r, c in plan.cells)
    assert plan.cells[-1] == goal
    # the same map without the costs (or a zero weight) goes straight through
    assert any(grid.cost[r, c] for r, c in Planner(grid, cost_weight=0).plan(start, goal).cells)
    assert any(grid.cost[r, c] for r, c in Planner(grid.occupied).plan(start, goal).cells)
    # a 3-cell gap along the border is a free detour too
    grid, start, goal = band_map(60, 60, 6, 3)
    assert all(grid.cost[r, c] == 0 for r, c in Planner(grid).plan(start, goal).cells)


def test_the_band_is_crossed_when_it_is_the_only_way():
    grid, start, goal = band_map(gap=0)
    plan = Planner(grid).plan(start, goal)
    assert plan.cells[-1] == goal
    # straight across it, the shortest way through the costly cells
    assert sum(grid.cost[r, c] > 0 for r, c in plan.cells) == 6


def test_lethal_inscribed_and_unknown_costs_block():
    cost = np.zeros((5, 7), dtype=np.uint8)
    cost[:, 3] = 254
    g = GridMap(np.zeros((5, 7), bool), cost=cost)
    assert g.occupied[:, 3].all()
    with pytest.raises(NoValidPath):
        Planner(g).plan((2, 0), (2, 6))
    for v in (253, 255):
        cost[:, 3] = v
        g = GridMap(np.zeros((5, 7), bool), cost=cost)
        assert g.occupied[:, 3].all()
        with pytest.raises(NoValidPath):
            Planner(g).plan((2, 0), (2, 6))
    # unknown as free: 255 plans as the highest graded cost
    g = GridMap(np.zeros((5, 7), bool), cost=cost, unknown_as_free=True)
    assert not g.occupied[:, 3].any() and (g.level[:, 3] == 252).all()
    plan = Planner(g).plan((2, 0), (2, 6))
    assert plan.cells[-1] == (2, 6)
    # 253 and 254 block even then
    cost[1, 3] = 254
    cost[3, 3] = 253
    g = GridMap(np.zeros((5, 7), bool), cost=cost, unknown_as_free=True)
    assert g.occupied[1, 3] and g.occupied[3, 3] and not g.occupied[2, 3]


def test_bad_cost_layers_are_rejected_with_the_value():
    with pytest.raises(ValueError, match=r"cell \(0, 1\) is 300"):
        GridMap(np.zeros((2, 2), bool), cost=np.array([[0, 300], [0, 0]]))
    with pytest.raises(ValueError, match="shape"):
        GridMap(np.zeros((2, 2), bool), cost=np.zeros((3, 2), np.uint8))
    with pytest.raises(InvalidRequest, match="shape"):
        Planner(np.zeros((2, 2), bool), cost=np.zeros((2, 3), np.uint8))


# ------------------------------------------------------- dense reference

@pytest.mark.parametrize("corners", RULES)
@pytest.mark.parametrize("seed", range(3))
def test_small_grids_with_costs_match_the_dense_reference(seed, corners):
    rng = np.random.default_rng(seed)
    h, w = (int(v) for v in rng.integers(6, 13, size=2))
    occ = random_obstacles(h, w, 0.2, seed=seed)
    cost = np.where(rng.random((h, w)) < 0.5, rng.integers(1, 253, size=(h, w)), 0).astype(np.uint8)
    grid = GridMap(occ, cost=cost)
    free = np.argwhere(~occ)
    goal = tuple(map(int, free[len(free) // 2]))
    for mode in ("auto", "log", "scalar"):
        p = Planner(grid, corners=corners, mode=mode)
        f = p.field(goal)
        u = dense_u(occ, cost, goal, corners)
        np.testing.assert_allclose(np.exp(f.log_mu)[~occ], u[~occ], rtol=1e-10, atol=1e-14)
        assert f.residual < 1e-11
        assert K.harmonic_residual(f.log_mu, p.moves, f.goal_mask, 0.125, 0.125, p.dlut[p.level]) < 1e-11
    # the ascent is the dense field's, under the rule and the tie order
    from test_core import dense_ascent

    mu = 2 * dense_u(occ, cost, goal, corners) - 1
    mu[occ] = np.nan
    for s in free[::4]:
        s = tuple(map(int, s))
        if np.isfinite(f.log_mu[s]):
            assert p.plan(s, goal, field=f).cells == dense_ascent(mu, occ, s, goal, corners=corners)


def test_isotropic_stencil_with_costs_matches_the_dense_reference():
    occ = random_obstacles(9, 11, 0.2, seed=7)
    cost = np.random.default_rng(1).integers(0, 253, size=occ.shape).astype(np.uint8)
    goal = tuple(map(int, np.argwhere(~occ)[10]))
    f = Planner(GridMap(occ, cost=cost), stencil="isotropic").field(goal)
    u = dense_u(occ, cost, goal, "no-squeeze", stencil="isotropic")
    np.testing.assert_allclose(np.exp(f.log_mu)[~occ], u[~occ], rtol=1e-10, atol=1e-14)


def test_certificate_sees_the_absorption():
    grid, start, goal = band_map(20, 30, 4, 4)
    p = Planner(grid)
    f = p.field(goal)
    assert f.residual < 1e-12
    # the field of the same map without costs fails this map's certificate
    g = Planner(grid.occupied).field(goal)
    h, w = grid.shape
    upad = np.zeros((h + 2, w + 2))
    upad[1:-1, 1:-1] = np.exp(g.log_mu)
    pos = np.flatnonzero(p.free.ravel())
    lv = g.log_mu.ravel()[pos]
    e = np.floor(lv / np.log(2.0))
    m = np.exp(lv - e * np.log(2.0))
    res = K.residual_padded(g.log_mu, upad, p.moves, p.level, p.dlut, g.goal_mask, pos + (pos // w) * 2 + w + 3,
                            m, e.astype(np.int64), p._free_rows, p._free_cols, *p.weights)
    assert res > 0.5


# ----------------------------------------------------------------- updates

@pytest.mark.parametrize("corners", RULES)
def test_cost_updates_equal_a_fresh_planner(corners):
    occ = random_obstacles(50, 60, 0.2, seed=3)
    rng = np.random.default_rng(5)
    cost = np.where(rng.random(occ.shape) < 0.3, rng.integers(1, 253, size=occ.shape), 0).astype(np.uint8)
    grid = GridMap(occ, cost=cost)
    p = Planner(grid, corners=corners)
    goal = tuple(map(int, np.argwhere(~grid.occupied)[-7]))
    for step in range(3):
        c2 = grid.cost.copy()
        r0, c0 = (int(v) for v in rng.integers(0, (40, 50)))
        c2[r0:r0 + 6, c0:c0 + 8] = rng.integers(0, 256, size=(6, 8))  # graded, lethal and unknown
        occ2 = grid.occupied.copy()
        occ2[tuple(rng.integers(0, (50, 60)))] ^= True
        occ2[goal] = False
        c2[goal] = 0
        new = GridMap(occ2, cost=c2)
        q = p.updated(new)
        fresh = Planner(new, corners=corners)
        assert np.array_equal(q.occupied, fresh.occupied) and np.array_equal(q.level, fresh.level)
        a, b = q.field(goal), fresh.field(goal)
        fin = np.isfinite(b.log_mu)
        assert np.array_equal(np.isfinite(a.log_mu), fin)
        np.testing.assert_allclose(a.log_mu[fin], b.log_mu[fin], rtol=1e-11, atol=1e-11)
        p, grid = q, new
    # a bare occupancy array keeps the cost layer; cost= replaces it
    q = p.updated(grid.occupied)
    assert np.array_equal(q.level, p.level)
    q = p.updated(grid.occupied, cost=np.zeros(grid.shape, np.uint8))
    assert not q.level.any()


def test_cost_update_on_a_log_factor():
    from mu_service.planner.generate import maze

    occ = maze(20, 1, seed=2)
    cost = np.zeros(occ.shape, np.uint8)
    p = Planner(GridMap(occ, cost=cost), mode="log")
    cost2 = cost.copy()
    cost2[5:15, 5:15] = 120
    new = GridMap(occ, cost=cost2)
    q = p.updated(new)
    ref = Planner(new, mode="log").field((1, 1))
    f = q.field((1, 1))
    fin = np.isfinite(ref.log_mu)
    np.testing.assert_allclose(f.log_mu[fin], ref.log_mu[fin], rtol=1e-11, atol=1e-9)


# ------------------------------------------------------------------- sources

def write_yaml(path, image, **keys):
    doc = {"image": image, "resolution": 0.05, "origin": [0.0, 0.0, 0.0], "negate": 0,
           "occupied_thresh": 0.65, "free_thresh": 0.25, **keys}
    import yaml

    path.write_text(yaml.safe_dump(doc))
    return path


def test_inflation_costs_follow_nav2s_formula():
    occ = np.zeros((1, 40), dtype=bool)
    occ[0, 0] = True
    # along the row: distance (m) = col * 0.05; border off to read the formula plainly
    c = inflation_costs(occ, 0.05, 0.25, 1.0, 3.0, border=False)
    assert c[0, 0] == 254
    assert (c[0, 1:6] == 253).all()  # d <= 0.25 m: inscribed
    # d = 0.30: floor(252 * exp(-3 * 0.05)) = floor(216.9) = 216
    assert c[0, 6] == 216
    # d = 0.50: floor(252 * exp(-0.75)) = floor(119.04) = 119
    assert c[0, 10] == 119
    # d = 1.00: floor(252 * exp(-2.25)) = 26; beyond the inflation radius: 0
    assert c[0, 20] == 26 and c[0, 21] == 0
    # with the border as an obstacle (the default), the last column is 1 cell from it
    assert inflation_costs(occ, 0.05, 0.25, 1.0)[0, 39] == 253
    with pytest.raises(InvalidRequest, match="inflation_radius"):
        inflation_costs(occ, 0.05, 0.5, 0.25)


def test_cost_sources_scale_yaml_costmap_image_and_inflation(tmp_path):
    img = np.full((4, 6), 255, dtype=np.uint8)
    img[0, 0] = 0
    Image.fromarray(img).save(tmp_path / "m.png")
    cm = np.zeros((4, 6), dtype=np.uint8)
    cm[2, 2] = 180
    cm[3, 5] = 254
    Image.fromarray(cm).save(tmp_path / "c.png")
    g = GridMap.load(write_yaml(tmp_path / "m.yaml", "m.png", costmap="c.png"))
    assert g.cost[2, 2] == 180 and g.occupied[3, 5] and g.occupied[0, 0] and g.cost[0, 0] == 0
    # the same through the load() argument, for a bare image
    g2 = GridMap.load(tmp_path / "m.png", costmap=tmp_path / "c.png")
    assert np.array_equal(g2.cost, cm) and np.array_equal(g2.occupied, g.occupied)
    # inflation from the YAML: max with the costmap
    g3 = GridMap.load(write_yaml(tmp_path / "i.yaml", "m.png", costmap="c.png",
                                 inflation={"inscribed_radius": 0.05, "inflation_radius": 0.2}))
    ref = np.maximum(cm, inflation_costs(g.occupied, 0.05, 0.05, 0.2))
    assert np.array_equal(g3.cost, ref)
    with pytest.raises(MapLoadError, match="inflation"):
        GridMap.load(write_yaml(tmp_path / "b.yaml", "m.png", inflation={"radius": 1}))
    Image.fromarray(np.zeros((3, 3), np.uint8)).save(tmp_path / "small.png")
    with pytest.raises(MapLoadError, match="3x3"):
        GridMap.load(tmp_path / "m.png", costmap=tmp_path / "small.png")
    Image.fromarray(np.zeros((4, 6, 3), np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(MapLoadError, match="greyscale"):
        GridMap.load(tmp_path / "m.png", costmap=tmp_path / "rgb.png")


def test_with_inflation_keeps_paths_in_the_middle_of_an_aisle():
    occ = np.zeros((21, 60), dtype=bool)
    occ[:3, :] = occ[-3:, :] = True
    occ[3:9, 20:40] = True  # a shelf narrowing one side
    grid = GridMap(occ, resolution=0.05).with_inflation(0.1, 0.5)
    start, goal = (10, 2), (10, 57)
    a = Planner(grid).plan(start, goal)
    b = Planner(grid.occupied).plan(start, goal)
    mean = lambda plan: np.mean([grid.cost[r, c] for r, c in plan.cells])  # noqa: E731
    assert mean(a) < mean(b)
    assert min(Planner(grid).distance[r, c] for r, c in a.cells) >= min(
        Planner(grid).distance[r, c] for r, c in b.cells)
