"""Tests of the ν* baseline (service/mu_service/planner/nustar.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from mu_service.planner.errors import (
    GoalOccupied,
    GoalOutsideMap,
    InvalidRequest,
    PlannerError,
    StartOccupied,
    StartOutsideMap,
)
from mu_service.planner.nustar import (
    NuStarModel,
    ascend,
    estimate_theta,
    nustar,
    nustar_plan,
)


def ascii_map(text: str) -> np.ndarray:
    """'.' free, '#' blocked -> bool occupancy (True = blocked)."""
    rows = [line.strip() for line in text.strip().splitlines()]
    return np.array([[ch == "#" for ch in row] for row in rows], dtype=bool)


U_TRAP = ascii_map(
    """
    ................
    ................
    ....########....
    ....#......#....
    ....#......#....
    ....#......#....
    ....#......#....
    ................
    ................
    """
)

ROOMS = ascii_map(
    """
    ..........#.........
    ..........#.........
    ..........#....#....
    ..........#....#....
    ...............#....
    ######.####....#....
    ..........#....#....
    ..........#.........
    ..........#.........
    """
)


def is_8_path(cells, occ):
    for (r0, c0), (r1, c1) in zip(cells, cells[1:]):
        if max(abs(r1 - r0), abs(c1 - c0)) != 1:
            return False
    return all(not occ[r, c] for r, c in cells)


# ---------------------------------------------------------------------------
# reaches the goal


@pytest.mark.parametrize("theta", [1e-2, 1e-3, None])
def test_reaches_goal_out_of_u_trap(theta):
    start, goal = (4, 7), (0, 8)  # inside the U, goal just beyond its closed top
    plan = nustar_plan(U_TRAP, start, goal, theta=theta)
    assert plan.success, plan.reason
    assert plan.reason is None
    assert plan.cells[0] == start and plan.cells[-1] == goal
    assert is_8_path(plan.cells, U_TRAP)
    assert plan.metrics is not None and plan.metrics.n_steps == len(plan.cells) - 1
    assert plan.result.converged
    # ν increases strictly along the path
    nu = plan.result.nu
    vals = [nu[c] for c in plan.cells]
    assert all(b > a for a, b in zip(vals, vals[1:]))


def test_reaches_goal_between_rooms_theta_star():
    plan = nustar_plan(ROOMS, (8, 0), (0, 19))
    assert plan.success, plan.reason
    assert is_8_path(plan.cells, ROOMS)
    res = plan.result
    assert res.theta_star
    assert len(res.thetas) == res.iterations
    assert all(1e-6 <= t <= 0.5 for t in res.thetas)
    assert res.n_solves > res.iterations  # θ* probes cost extra solves


def test_accepts_object_with_occupied():
    class Grid:
        occupied = ROOMS

    a = nustar_plan(Grid(), (8, 0), (0, 19), theta=1e-2)
    b = nustar_plan(ROOMS, (8, 0), (0, 19), theta=1e-2)
    assert a.success and a.cells == b.cells


def test_gridmap_if_available():
    grid_mod = pytest.importorskip("mu_service.planner.grid")
    if not hasattr(grid_mod, "GridMap") or not hasattr(grid_mod.GridMap, "from_ascii"):
        pytest.skip("GridMap.from_ascii not available yet")
    text = "\n".join("".join("#" if v else "." for v in row) for row in ROOMS)
    grid = grid_mod.GridMap.from_ascii(text)
    plan = nustar_plan(grid, (8, 0), (0, 19), theta=1e-2)
    assert plan.success and plan.cells == nustar_plan(ROOMS, (8, 0), (0, 19), theta=1e-2).cells


# ---------------------------------------------------------------------------
# model and supervisor loop


def test_pi_is_stochastic_and_obstacles_have_minus_theta():
    model = NuStarModel(U_TRAP, (0, 8))
    en = model.all_enabled()
    en[::3] = False  # some disabled moves go to the self-loop
    pi = model.pi_matrix(en)
    np.testing.assert_allclose(np.asarray(pi.sum(axis=1)).ravel(), 1.0)
    assert pi[model.ob, model.ob] == 1.0
    nu = model.solve(0.05, en)
    assert nu[model.ob] == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_allclose(nu[model.occ_idx], -0.05, rtol=1e-12)
    # border cells have fewer moves: corner 3, edge 5, inside 8
    counts = model.valid.reshape(-1, 8).sum(axis=1).reshape(U_TRAP.shape)
    assert counts[0, 0] == 3 and counts[0, 1] == 5 and counts[1, 1] == 8
    assert counts[2, 4] == 0  # occupied: no controllable moves


@pytest.mark.parametrize("theta", [1e-2, 1e-3, None])
def test_supervisor_loop_terminates_at_a_fixed_point(theta):
    res = nustar(ROOMS, (0, 19), theta=theta)
    assert res.converged and res.reason is None
    assert 1 <= res.iterations < 200
    model = NuStarModel(ROOMS, (0, 19))
    enabled = res.enabled.reshape(-1)[model.move_ids]
    nu = model.solve(res.theta, enabled)
    np.testing.assert_allclose(nu[: model.n_cells].reshape(ROOMS.shape), res.nu, rtol=0, atol=1e-14)
    assert np.array_equal(model.update(enabled, nu, 1e-9), enabled)  # fixed point
    # no enabled move into an obstacle
    assert not np.any(enabled & ROOMS.ravel()[model.dst])
    assert res.n_disabled == np.count_nonzero(~enabled)


def _agrees(model, en, theta):
    ref = model.decisions(model.solve(theta / 10, en), 1e-9)
    dec = model.decisions(model.solve(theta, en), 1e-9)
    return np.array_equal(dec[ref != 0], ref[ref != 0])


def test_estimate_theta_agrees_with_theta_over_ten():
    model = NuStarModel(ROOMS, (0, 19))
    en = model.update(model.all_enabled(), model.solve(1e-3, model.all_enabled()), 1e-9)
    est = estimate_theta(model, en)
    assert est.note is None
    assert 1e-6 < est.theta < 0.5
    assert _agrees(model, en, est.theta)
    # the bracket closes within 0.1 decade above, at a θ that disagrees
    assert est.theta < est.upper <= est.theta * 10**0.1 * (1 + 1e-12)
    assert not _agrees(model, en, est.upper)


def test_estimate_theta_bracket_ends():
    model = NuStarModel(ROOMS, (0, 19))
    en = model.update(model.all_enabled(), model.solve(1e-3, model.all_enabled()), 1e-9)
    top = estimate_theta(model, en, theta_min=1e-6, theta_max=1e-4)  # agreement at the top already
    assert top.theta == pytest.approx(1e-4) and "theta_max" in top.note
    res = nustar(ROOMS, (0, 19))
    assert len(res.theta_notes) == res.iterations
    # only the all-enabled first iteration may fall back to theta_min
    assert all(n is None or "theta_max" in n for n in res.theta_notes[1:])


# ---------------------------------------------------------------------------
# independent dense computation


def dense_nustar(occ, goal, start, theta, rtol=1e-9, max_iter=500):
    """ν* written out with loops and a dense numpy solve (independent code)."""
    h, w = occ.shape
    n = h * w
    ob = n
    idx = {(r, c): r * w + c for r in range(h) for c in range(w)}
    nbrs = {}
    for r in range(h):
        for c in range(w):
            if occ[r, c]:
                continue
            lst = []
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    if (dr, dc) != (0, 0) and 0 <= r + dr < h and 0 <= c + dc < w:
                        lst.append((r + dr, c + dc))
            nbrs[(r, c)] = lst
    enabled = {(a, b): True for a, lst in nbrs.items() for b in lst}
    chi = np.zeros(n + 1)
    for (r, c), i in idx.items():
        if occ[r, c]:
            chi[i] = -1.0
    chi[idx[goal]] = 1.0
    for _ in range(max_iter):
        pi = np.zeros((n + 1, n + 1))
        for a, lst in nbrs.items():
            p = 1.0 / len(lst)
            for b in lst:
                if enabled[(a, b)]:
                    pi[idx[a], idx[b]] += p
                else:
                    pi[idx[a], idx[a]] += p
        for (r, c), i in idx.items():
            if occ[r, c]:
                pi[i, ob] = 1.0
        pi[ob, ob] = 1.0
        nu = theta * np.linalg.solve(np.eye(n + 1) - (1.0 - theta) * pi, chi)
        tol = rtol * np.max(np.abs(nu))
        new = {}
        for (a, b), e in enabled.items():
            d = nu[idx[b]] - nu[idx[a]]
            new[(a, b)] = True if d > tol else (False if d < -tol else e)
        if new == enabled:
            break
        enabled = new
    else:
        raise AssertionError("dense loop did not converge")
    grid_nu = nu[:n].reshape(h, w)
    path = [start]
    while path[-1] != goal:
        cur = path[-1]
        order = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]
        cand = [(cur[0] + dr, cur[1] + dc) for dr, dc in order]
        cand = [b for b in cand if b in nbrs.get(cur, []) and enabled[(cur, b)]]
        top = max(grid_nu[b] for b in cand)
        # documented rule: near-ties (relative rtol) go to the first in move order
        best = next(b for b in cand if grid_nu[b] >= top - rtol * abs(top) and grid_nu[b] > grid_nu[cur])
        path.append(best)
    n_dis = sum(1 for e in enabled.values() if not e)
    return grid_nu, path, n_dis


SMALL = ascii_map(
    """
    .........#.
    ..###....#.
    ....#......
    .#..#..##..
    .#.....#...
    .#####.#.#.
    .......#...
    ..#........
    """
)


@pytest.mark.parametrize("theta", [1e-2, 1e-3, 0.2])
def test_fixed_theta_matches_dense_computation(theta):
    start, goal = (7, 0), (0, 10)
    nu_d, path_d, n_dis = dense_nustar(SMALL, goal, start, theta)
    plan = nustar_plan(SMALL, start, goal, theta=theta)
    assert plan.success, plan.reason
    np.testing.assert_allclose(plan.result.nu, nu_d, rtol=1e-9, atol=1e-15)
    assert plan.result.n_disabled == n_dis
    assert plan.cells == path_d


# ---------------------------------------------------------------------------
# failures are results, not hangs


def test_iteration_cap_is_reported():
    res = nustar(ROOMS, (0, 19), theta=1e-2, max_iter=1)
    assert res.iterations == 1 and not res.converged
    assert "iteration cap" in res.reason and "max_iter=1" in res.reason
    plan = nustar_plan(ROOMS, (8, 0), (0, 19), theta=1e-2, max_iter=1)
    assert not plan.success and plan.metrics is None
    assert "iteration cap" in plan.reason


def test_iteration_cap_with_theta_star_is_reported():
    plan = nustar_plan(ROOMS, (8, 0), (0, 19), max_iter=2)
    assert not plan.success and "iteration cap" in plan.reason


CORRIDOR = np.ones((3, 120), dtype=bool)
CORRIDOR[1, :] = False


@pytest.mark.parametrize("theta", [0.999, 1.0])
def test_theta_too_large_underflows_and_fails(theta):
    plan = nustar_plan(CORRIDOR, (1, 0), (1, 119), theta=theta)
    assert plan.result.converged
    assert not plan.success
    assert "underflow" in plan.reason and "too large" in plan.reason


def test_moderate_theta_still_works_on_the_corridor():
    plan = nustar_plan(CORRIDOR, (1, 0), (1, 119), theta=0.5)
    assert plan.success and plan.n_steps == 119


def test_unreachable_goal_is_a_failed_plan():
    occ = ascii_map(
        """
        .......
        .###...
        .#.#...
        .###...
        .......
        """
    )
    plan = nustar_plan(occ, (2, 2), (4, 6), theta=1e-2)
    assert not plan.success
    assert "unreachable" in plan.reason
    assert plan.cells == [(2, 2)]


# ---------------------------------------------------------------------------
# typed errors


@pytest.mark.parametrize(
    "start, goal, exc",
    [
        ((-1, 0), (0, 19), StartOutsideMap),
        ((9, 0), (0, 19), StartOutsideMap),
        ((8, 0), (0, 20), GoalOutsideMap),
        ((5, 0), (0, 19), StartOccupied),
        ((8, 0), (0, 10), GoalOccupied),
    ],
)
def test_typed_errors(start, goal, exc):
    with pytest.raises(exc):
        nustar_plan(ROOMS, start, goal, theta=1e-2)
    assert issubclass(exc, PlannerError)


def test_invalid_arguments():
    with pytest.raises(GoalOccupied):
        nustar(ROOMS, (0, 10), theta=1e-2)
    with pytest.raises(GoalOutsideMap):
        nustar(ROOMS, (0, 99), theta=1e-2)
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(InvalidRequest):
            nustar(ROOMS, (0, 19), theta=bad)
    with pytest.raises(InvalidRequest):
        nustar(ROOMS, (0, 19), theta=1e-2, max_iter=0)
    with pytest.raises(InvalidRequest):
        nustar(np.zeros(5, dtype=bool), (0, 1))
    with pytest.raises(InvalidRequest):
        nustar_plan(ROOMS, (0.5, 0), (0, 19), theta=1e-2)


# ---------------------------------------------------------------------------
# property: on random small maps the fixed-θ loop terminates and, when the goal
# is reachable, the path reaches it.


@st.composite
def small_maps(draw):
    h = draw(st.integers(3, 9))
    w = draw(st.integers(3, 9))
    bits = draw(st.lists(st.booleans(), min_size=h * w, max_size=h * w))
    occ = np.array(bits, dtype=bool).reshape(h, w) & (np.arange(h * w).reshape(h, w) % 3 == 0)
    free = np.argwhere(~occ)
    i = draw(st.integers(0, len(free) - 1))
    j = draw(st.integers(0, len(free) - 1))
    return occ, tuple(int(v) for v in free[i]), tuple(int(v) for v in free[j])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_maps(), st.sampled_from([1e-2, 1e-3]))
def test_random_small_maps(case, theta):
    occ, start, goal = case
    plan = nustar_plan(occ, start, goal, theta=theta)
    assert plan.result.converged
    labels, _ = ndimage.label(~occ, structure=np.ones((3, 3), dtype=bool))
    if labels[start] == labels[goal]:
        assert plan.success, plan.reason
        assert plan.cells[0] == start and plan.cells[-1] == goal
        assert is_8_path(plan.cells, occ)
    else:
        assert not plan.success and "unreachable" in plan.reason


ROW4 = ascii_map(
    """
    ..#.......
    ...#..#...
    ..#...##..
    ........#.
    ..........
    .#.....#.#
    ........#.
    ...#......
    ........#.
    ..........
    #.#.#.....
    ....#.#...
    ....#..#..
    """
)


def test_near_ties_do_not_make_the_path_wiggle():
    # row 4 is free from (4,4) to the goal (4,8); cells next to the goal tie in
    # exact arithmetic, and breaking the tie by round-off (rtol=0) detours
    plan = nustar_plan(ROW4, (4, 4), (4, 8), theta=1e-2)
    assert plan.success
    assert plan.cells == [(4, c) for c in range(4, 9)]
    cells, why = ascend(dataclasses.replace(plan.result, rtol=0.0), (4, 4))
    assert why is None and cells[-1] == (4, 8) and cells != plan.cells  # the rule matters here


@pytest.mark.parametrize("theta", [1e-2, 1e-3, None])
def test_open_map_path_is_straight(theta):
    occ = np.zeros((9, 13), dtype=bool)
    plan = nustar_plan(occ, (4, 0), (4, 12), theta=theta)
    assert plan.success, plan.reason
    assert plan.cells == [(4, c) for c in range(13)]
