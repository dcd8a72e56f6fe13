"""Cost layers in Nav2 costmap units, and graded cost as absorption.

Values (``nav2_costmap_2d``): 0 is free, 1-252 are graded, 253 (inscribed) and
254 (lethal) are blocked, 255 (unknown) is blocked unless unknown cells are free
(then it plans as the highest graded cost, 252, as NavFn does with
``allow_unknown``).

Graded cost is absorption
-------------------------
A free cell of cost c is absorbed with probability k(c): its walk ends at K1
with probability k and takes one of its events otherwise,
``mu_i = (1 - k_i) * mean(neighbours) + k_i * K1``.  In ``u = (mu - K1)/(K2 - K1)``
this is ``u_i = (1 - k_i) * sum_j P_ij u_j``; multiplying row i by
``1 / (1 - k_i)`` gives ``S = diag(1 / (1 - k)) - P``, symmetric and strictly
more diagonally dominant than ``I - P``: an M-matrix, factorized once like any
map, and every exactness argument (one-signed off-diagonals, the certificate)
holds as before.  The factor reads ``dlut[level]`` as the diagonal of each free
cell (:func:`diagonal_table`).

The map from cost to k
----------------------
``k(c)`` is chosen so that a cost reads as a *decay rate*: a region of cost c
multiplies the field by ``exp(-lambda(c))`` per cell crossed, with

    lambda(c) = cost_weight * c / 252,

exactly so for a plane wave ``u = exp(-lambda x)`` through a uniform region of
that cost (and the same along the diagonal to first order).  For the stencil's
straight and diagonal weights ``ws`` and ``wd`` that plane wave is a solution of
``u_i = (1 - k) sum_j P_ij u_j`` when

    1 / (1 - k) = 2 ws (cosh lambda + 1) + 4 wd cosh lambda

(``(6 cosh lambda + 2) / 8`` for the paper's uniform 1/8), so
``k = 1 - 1 / (2 ws (cosh lambda + 1) + 4 wd cosh lambda)``: ``k(0) = 0``, and k
grows like ``3 lambda^2 / 8`` for small costs.  Why a decay rate: where absorption
dominates, ``-log u`` is a cost-weighted distance (the WKB limit of the
absorbing walk: ``|grad log u| ~ lambda``), so a path through costly cells pays
``lambda`` per cell, as in a Nav2 planner's ``cost * weight`` per cell, while the
field stays the exact harmonic-with-absorption one (no local minima: every
free cell's u is below the mean of its neighbours').

Free space itself decays too: along a corridor of width W (cells), u falls like
``exp(-pi / W)`` per cell.  A band of cost c and depth b across the straight
line costs ``exp(-lambda(c) b)``; a detour of d extra cells in an open room of
width W costs about ``exp(-pi d / W)``, more where the way round is a narrow
gap beside a wall (u is small near walls).  :data:`DEFAULT_COST_WEIGHT` = 3
gives ``lambda(200) = 2.4`` per cell: a 6-cell band of cost 200 costs e^-14,
more than a detour of four room widths or a 3-cell gap along the map border,
so such a band is avoided whenever a free way round exists
(tests/planner/test_costs.py; with weight 2 the band was still crossed to avoid
a 3-cell gap along a wall, with 5 the planner took detours three times the
straight line's length round a 4-cell band), while a doorway of moderate cost
is still crossed when it is the way (k < 1: every connected cell is reached).
The inflation layer's 252 next to the inscribed radius is lambda = 3 per cell:
paths keep to the middle of aisles (bench/results/path_quality.md).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InvalidRequest
from .operator import stencil_weights

__all__ = [
    "FREE", "INSCRIBED", "LETHAL", "UNKNOWN", "MAX_GRADED", "DEFAULT_COST_WEIGHT", "MAX_COST_WEIGHT",
    "decay_rate", "absorption", "diagonal_table", "cost_levels", "blocked_by_cost", "inflation_costs",
    "check_cost_weight", "as_cost_array",
]

FREE = 0
MAX_GRADED = 252
INSCRIBED = 253
LETHAL = 254
UNKNOWN = 255

#: decay rate (per cell) of the field through a cell of the highest graded cost, 252
DEFAULT_COST_WEIGHT = 3.0
#: largest accepted cost_weight: lambda = 20 per cell is e^-20 per costly cell, far
#: beyond any detour; the diagonal 1 / (1 - k) stays below 1e9
MAX_COST_WEIGHT = 20.0


def check_cost_weight(cost_weight: float) -> float:
    """``cost_weight`` as a float in [0, MAX_COST_WEIGHT]; InvalidRequest naming it otherwise."""
    try:
        w = float(cost_weight)
    except (TypeError, ValueError):
        raise InvalidRequest(f"cost_weight must be a number, got {cost_weight!r}") from None
    if isinstance(cost_weight, bool) or not (math.isfinite(w) and 0.0 <= w <= MAX_COST_WEIGHT):
        raise InvalidRequest(f"cost_weight must be a finite number in [0, {MAX_COST_WEIGHT:g}], got {cost_weight!r}")
    return w


def decay_rate(cost_weight: float = DEFAULT_COST_WEIGHT) -> np.ndarray:
    """lambda(c) = cost_weight * c / 252 for c = 0..255 (0 for the blocked values
    253-255, whose cells are not states)."""
    w = check_cost_weight(cost_weight)
    lam = w * np.arange(256, dtype=np.float64) / MAX_GRADED
    lam[INSCRIBED:] = 0.0
    return lam


def absorption(cost_weight: float = DEFAULT_COST_WEIGHT, stencil: str = "uniform") -> np.ndarray:
    """k(c) for c = 0..255 (see the module docstring); 0 for blocked values."""
    return 1.0 - 1.0 / diagonal_table(cost_weight, stencil)


def diagonal_table(cost_weight: float = DEFAULT_COST_WEIGHT, stencil: str = "uniform") -> np.ndarray:
    """``dlut[c] = 1 / (1 - k(c))`` (>= 1; 1 for c = 0 and the blocked values):
    the operator's diagonal of a free cell at level c."""
    ws, wd = stencil_weights(stencil)
    lam = decay_rate(cost_weight)
    ch = np.cosh(lam)
    d = 2.0 * ws * (ch + 1.0) + 4.0 * wd * ch
    d[0] = 1.0
    d[INSCRIBED:] = 1.0
    return np.ascontiguousarray(d, dtype=np.float64)


def as_cost_array(cost: object, shape: tuple[int, int] | None = None, name: str = "cost") -> np.ndarray:
    """A read-only C-contiguous uint8 copy of ``cost`` (integers 0..255); ValueError naming the problem."""
    arr = np.asarray(cost)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {arr.shape}")
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name} layer shape {arr.shape} does not match grid shape {tuple(shape)}")
    if arr.dtype != np.uint8:
        if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.integer):
            if not (np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr))):
                raise ValueError(f"{name} must hold integer costs 0..255, got dtype {arr.dtype}")
        bad = (arr < 0) | (arr > 255)
        if np.any(bad):
            r, c = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name} values must be 0..255 (Nav2 costmap units); cell ({r}, {c}) is {arr[r, c].item()!r}")
    if arr.dtype == np.uint8 and arr.flags.c_contiguous and not arr.flags.writeable and arr.flags.owndata:
        return arr
    out = np.array(arr, dtype=np.uint8, order="C", copy=True)
    out.setflags(write=False)
    return out


def blocked_by_cost(cost: np.ndarray, unknown_as_free: bool = False) -> np.ndarray:
    """Cells the cost layer blocks: 253, 254, and 255 unless unknown cells are free."""
    c = np.asarray(cost)
    blocked = (c == INSCRIBED) | (c == LETHAL)
    if not unknown_as_free:
        blocked |= c == UNKNOWN
    return blocked


def cost_levels(cost: np.ndarray | None, shape: tuple[int, int], unknown_as_free: bool = False) -> np.ndarray:
    """(H, W) uint8 level of every cell for the operator's ``dlut``: the graded cost
    1-252, 252 for an unknown cell planned as free, 0 for free and blocked cells."""
    if cost is None:
        return np.zeros(shape, dtype=np.uint8)
    c = np.asarray(cost, dtype=np.uint8)
    lv = np.where(c <= MAX_GRADED, c, 0).astype(np.uint8)
    if unknown_as_free:
        lv[c == UNKNOWN] = MAX_GRADED
    return np.ascontiguousarray(lv)


def inflation_costs(occupied: np.ndarray, resolution: float, inscribed_radius: float, inflation_radius: float,
                    cost_scaling_factor: float = 3.0, *, border: bool = True) -> np.ndarray:
    """Nav2's inflation layer (``nav2_costmap_2d::InflationLayer::computeCost``) as a
    uint8 cost grid: 254 on blocked cells, 253 within ``inscribed_radius`` (metres)
    of one, ``floor(252 * exp(-cost_scaling_factor * (d - inscribed_radius)))``
    out to ``inflation_radius``, 0 beyond; ``d`` is the Euclidean distance (metres)
    between cell centres.  With ``border`` (default) the map border counts as an
    obstacle, as for footprints (:func:`.footprint.inflate`).
    """
    from .metrics import obstacle_distance

    for name, v in (("resolution", resolution), ("inscribed_radius", inscribed_radius),
                    ("inflation_radius", inflation_radius), ("cost_scaling_factor", cost_scaling_factor)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InvalidRequest(f"{name} must be a finite number >= 0, got {v!r}")
    if not resolution > 0:
        raise InvalidRequest(f"resolution must be > 0, got {resolution!r}")
    if inflation_radius < inscribed_radius:
        raise InvalidRequest(f"inflation_radius {inflation_radius!r} must be >= inscribed_radius {inscribed_radius!r}")
    occ = np.asarray(occupied, dtype=bool)
    if border:
        d = obstacle_distance(occ) * float(resolution)
    else:
        from scipy import ndimage

        d = ndimage.distance_transform_edt(~occ) * float(resolution) if occ.any() else np.full(occ.shape, np.inf)
    out = np.zeros(occ.shape, dtype=np.uint8)
    graded = (d > inscribed_radius) & (d <= inflation_radius)
    with np.errstate(over="ignore", under="ignore"):
        vals = np.floor((INSCRIBED - 1) * np.exp(-float(cost_scaling_factor) * (d[graded] - inscribed_radius)))
    out[graded] = vals.astype(np.uint8)
    out[(d <= inscribed_radius) & ~occ] = INSCRIBED
    out[occ] = LETHAL
    return out
