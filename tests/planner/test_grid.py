"""Tests of ``mu_service.planner.grid``: GridMap, its loaders and the example maps."""

from __future__ import annotations

import ast
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from mu_service.planner.errors import MapLoadError
from mu_service.planner.grid import GridMap

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data" / "movingai"
MAPS = REPO / "maps"
GRID_PY = REPO / "service" / "mu_service" / "planner" / "grid.py"
MAPFILES_PY = REPO / "service" / "mu_service" / "planner" / "mapfiles.py"


# ------------------------------------------------------------------ helpers
def save_image(path: Path, pixels, mode: str | None = None) -> Path:
    arr = np.asarray(pixels, dtype=np.uint8)
    img = Image.fromarray(arr) if mode is None else Image.fromarray(arr, mode=mode)
    img.save(path)
    return path


def write_yaml(path: Path, image: str | None, **overrides) -> Path:
    """A ROS map YAML; an override of ``None`` drops the key."""
    keys = {
        "image": image,
        "resolution": 0.05,
        "origin": "[0.0, 0.0, 0.0]",
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.25,
    }
    keys.update(overrides)
    lines = [f"{k}: {v}" for k, v in keys.items() if v is not None]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


# Tiny known image: row 0 = top.  0 -> p=1 occupied; 255 -> p=0 free;
# 128 -> p=0.498 unknown; 200 -> p=0.216 free.
TINY = [[0, 255, 128], [255, 0, 200]]
TINY_OCC = np.array([[1, 0, 0], [0, 1, 0]], dtype=bool)
TINY_UNK = np.array([[0, 0, 1], [0, 0, 0]], dtype=bool)


# ----------------------------------------------------------- bare images
def test_png_exact_occupancy_and_row_order(tmp_path):
    g = GridMap.load(save_image(tmp_path / "tiny.png", TINY))
    assert g.shape == (2, 3) and g.height == 2 and g.width == 3
    np.testing.assert_array_equal(g.unknown, TINY_UNK)
    np.testing.assert_array_equal(g.occupied, TINY_OCC | TINY_UNK)  # unknown blocks by default
    assert g.resolution == 1.0 and g.origin == (0.0, 0.0, 0.0)
    assert g.source == str(tmp_path / "tiny.png")
    assert g.n_free == 3
    np.testing.assert_array_equal(g.free, ~(TINY_OCC | TINY_UNK))


def test_unknown_as_free_keeps_mask(tmp_path):
    g = GridMap.load(save_image(tmp_path / "tiny.png", TINY), unknown_as_free=True)
    np.testing.assert_array_equal(g.occupied, TINY_OCC)
    np.testing.assert_array_equal(g.unknown, TINY_UNK)
    assert g.n_free == 4


def test_default_threshold_neighbourhood(tmp_path):
    # p = (255 - v) / 255: v=89 -> 0.651 (> 0.65, occupied); v=90 -> 0.647 (unknown);
    # v=191 -> 0.251 (unknown); v=192 -> 0.247 (< 0.25, free)
    g = GridMap.load(save_image(tmp_path / "t.png", [[89, 90, 191, 192]]))
    np.testing.assert_array_equal(g.occupied[0], [True, True, True, False])
    np.testing.assert_array_equal(g.unknown[0], [False, True, True, False])


def test_uppercase_suffix_and_pgm(tmp_path):
    a = GridMap.load(save_image(tmp_path / "tiny.PNG", TINY))
    b = GridMap.load(save_image(tmp_path / "tiny.pgm", TINY))
    assert (tmp_path / "tiny.pgm").read_bytes().startswith(b"P5")
    for g in (a, b):
        np.testing.assert_array_equal(g.unknown, TINY_UNK)
        np.testing.assert_array_equal(g.occupied, TINY_OCC | TINY_UNK)


def test_16bit_greyscale_uses_full_range(tmp_path):
    arr = np.array([[0, 65535, 32768, 60000]], dtype=np.uint16)
    path = tmp_path / "deep.png"
    Image.fromarray(arr).save(path)
    g = GridMap.load(path)
    # shade = v / 65535: 0 -> occupied, 65535 -> free, 0.5 -> unknown, 0.916 -> free
    np.testing.assert_array_equal(g.unknown[0], [False, False, True, False])
    np.testing.assert_array_equal(g.occupied[0], [True, False, True, False])


def test_jpeg_blocks(tmp_path):
    arr = np.full((32, 32), 255, dtype=np.uint8)
    arr[:16, :16] = 0  # top-left quadrant black
    arr[16:, 16:] = 0  # bottom-right quadrant black
    path = tmp_path / "quads.jpg"
    Image.fromarray(arr).save(path, quality=95)
    upper = tmp_path / "quads.JPEG"
    upper.write_bytes(path.read_bytes())
    for p in (path, upper):
        g = GridMap.load(p)
        assert g.shape == (32, 32)
        assert g.occupied[2:14, 2:14].all() and g.occupied[18:30, 18:30].all()
        assert not g.occupied[2:14, 18:30].any() and not g.occupied[18:30, 2:14].any()


def test_rgb_uses_mean_of_channels(tmp_path):
    px = [[(255, 0, 0), (255, 255, 0), (200, 220, 240), (0, 0, 0)]]
    g = GridMap.load(save_image(tmp_path / "rgb.png", px))
    # means 85 (p=.667 occ), 170 (p=.333 unknown), 220 (p=.137 free), 0 (occ)
    np.testing.assert_array_equal(g.unknown[0], [False, True, False, False])
    np.testing.assert_array_equal(g.occupied[0], [True, True, False, True])


def test_bilevel_and_palette_images(tmp_path):
    bits = Image.fromarray(np.array([[0, 255], [255, 0]], dtype=np.uint8)).convert("1")
    bits.save(tmp_path / "bits.png")
    g = GridMap.load(tmp_path / "bits.png")
    np.testing.assert_array_equal(g.occupied, [[True, False], [False, True]])

    pal = Image.fromarray(np.array([[0, 255, 128]], dtype=np.uint8)).convert("P")
    pal.save(tmp_path / "pal.png")
    g = GridMap.load(tmp_path / "pal.png")
    np.testing.assert_array_equal(g.occupied[0], [True, False, True])
    np.testing.assert_array_equal(g.unknown[0], [False, False, True])


# Alpha cases: (R, G, B, A)
ALPHA_PX = [
    [
        (0, 0, 0, 255),  # opaque black: trinary shade (0+255)/4/255 -> p=.75 occ; scale occ
        (255, 255, 255, 255),  # opaque white: free in both
        (255, 255, 255, 0),  # transparent white: trinary p=.25 unknown; scale unknown
        (0, 0, 0, 0),  # transparent black: trinary p=1 occ; scale unknown
        (255, 255, 255, 200),  # translucent white: trinary p=.054 free; scale unknown
        (128, 128, 128, 255),  # opaque grey: trinary p=.374 unknown; scale graded (in between)
    ]
]


def test_alpha_trinary_averages_alpha_in(tmp_path):
    path = save_image(tmp_path / "alpha.png", ALPHA_PX, mode="RGBA")
    bare = GridMap.load(path)  # bare images use trinary
    via_yaml = GridMap.load(write_yaml(tmp_path / "alpha.yaml", "alpha.png", mode="trinary"))
    for g in (bare, via_yaml):
        np.testing.assert_array_equal(
            g.unknown[0], [False, False, True, False, False, True]
        )
        np.testing.assert_array_equal(
            g.occupied[0], [True, False, True, True, False, True]
        )


def test_alpha_scale_mode_makes_translucent_unknown(tmp_path):
    save_image(tmp_path / "alpha.png", ALPHA_PX, mode="RGBA")
    g = GridMap.load(write_yaml(tmp_path / "alpha.yaml", "alpha.png", mode="scale"), unknown_as_free=True)
    np.testing.assert_array_equal(g.unknown[0], [False, False, True, True, True, False])
    np.testing.assert_array_equal(g.occupied[0], [True, False, False, False, False, False])
    # opaque grey 128: p = 1 - 128/255 = .498, rint((.498 - .25) / .4 * 100) = 62,
    # cost floor(62 / 100 * 254) = 157; translucent pixels are unknown (255)
    np.testing.assert_array_equal(g.cost[0], [254, 0, 255, 255, 255, 157])
    assert g.unknown_as_free and list(g.level[0]) == [0, 0, 252, 252, 252, 157]


# ----------------------------------------------------------------- YAML
def test_yaml_metadata_and_relative_image(tmp_path):
    sub = tmp_path / "imgs"
    sub.mkdir()
    save_image(sub / "tiny.png", TINY)
    path = write_yaml(
        tmp_path / "m.yaml", "imgs/tiny.png", resolution=0.1, origin="[-2.5, 1.0, 0.0]"
    )
    g = GridMap.load(path)
    assert g.resolution == 0.1
    assert g.origin == (-2.5, 1.0, 0.0)
    assert g.source == str(path)
    np.testing.assert_array_equal(g.occupied, TINY_OCC | TINY_UNK)
    np.testing.assert_array_equal(g.unknown, TINY_UNK)


def test_yaml_absolute_image_path_and_yml_suffix(tmp_path):
    img = save_image(tmp_path / "tiny.png", TINY)
    other = tmp_path / "elsewhere"
    other.mkdir()
    g = GridMap.load(write_yaml(other / "m.YML", str(img)))
    np.testing.assert_array_equal(g.occupied, TINY_OCC | TINY_UNK)


def test_yaml_threshold_comparisons_are_strict(tmp_path):
    # occupied_thresh 0.6, free_thresh 0.4: v=102 gives p == 0.6 exactly and v=153
    # gives p == 0.4 exactly (in floating point too); both must be unknown.
    assert 1.0 - 102 / 255 == 0.6 and 1.0 - 153 / 255 == 0.4
    save_image(tmp_path / "t.png", [[101, 102, 153, 154]])
    g = GridMap.load(
        write_yaml(tmp_path / "t.yaml", "t.png", occupied_thresh=0.6, free_thresh=0.4),
        unknown_as_free=True,
    )
    np.testing.assert_array_equal(g.occupied[0], [True, False, False, False])
    np.testing.assert_array_equal(g.unknown[0], [False, True, True, False])


def test_yaml_threshold_strict_with_negate(tmp_path):
    # negate: p = v / 255, so v=153 -> p == 0.6 and v=51 -> p == 0.2 exactly
    assert 153 / 255 == 0.6 and 51 / 255 == 0.2
    save_image(tmp_path / "t.png", [[154, 153, 51, 50]])
    g = GridMap.load(
        write_yaml(
            tmp_path / "t.yaml", "t.png", occupied_thresh=0.6, free_thresh=0.2, negate=1
        ),
        unknown_as_free=True,
    )
    np.testing.assert_array_equal(g.occupied[0], [True, False, False, False])
    np.testing.assert_array_equal(g.unknown[0], [False, True, True, False])


@pytest.mark.parametrize("negate", ["1", "true"])
def test_yaml_negate(tmp_path, negate):
    save_image(tmp_path / "tiny.png", TINY)
    g = GridMap.load(write_yaml(tmp_path / "n.yaml", "tiny.png", negate=negate))
    # p = v / 255: 0 free, 255 occupied, 128 unknown, 200 (p=.784) occupied
    np.testing.assert_array_equal(g.unknown, TINY_UNK)
    np.testing.assert_array_equal(g.occupied, [[False, True, True], [True, False, True]])


def test_yaml_mode_defaults_to_trinary(tmp_path):
    save_image(tmp_path / "tiny.png", TINY)
    g = GridMap.load(write_yaml(tmp_path / "d.yaml", "tiny.png"))  # no mode key
    np.testing.assert_array_equal(g.unknown, TINY_UNK)


def test_yaml_scale_mode_in_between_is_graded_cost(tmp_path):
    # p = 1 - v/255 against the default thresholds .25/.65 (map_server), then the
    # static layer's cost = floor(value / 100 * 254):
    #   0: p=1 -> 254; 89: p=.651 > .65 -> 254; 90: p=.647 -> rint(99.3)=99 -> 251;
    #   150: p=.412 -> rint(40.4)=40 -> 101; 191: p=.25098 -> rint(.25)=0 -> 0;
    #   192: p=.247 < .25 -> 0; 255 -> 0
    save_image(tmp_path / "s.png", [[0, 89, 90, 150, 191, 192, 255]])
    for unknown_as_free in (False, True):
        g = GridMap.load(write_yaml(tmp_path / "s.yaml", "s.png", mode="scale"), unknown_as_free=unknown_as_free)
        np.testing.assert_array_equal(g.cost[0], [254, 254, 251, 101, 0, 0, 0])
        np.testing.assert_array_equal(g.occupied[0], [True, True, False, False, False, False, False])
        np.testing.assert_array_equal(g.unknown[0], [False] * 7)


def test_yaml_raw_mode(tmp_path):
    values = [[0, 24, 25, 65, 66, 100, 101, 255]]
    save_image(tmp_path / "r.png", values)
    expect_occ = [False, False, False, False, True, True, False, False]
    expect_unk = [False, False, True, True, False, False, True, True]
    for negate in (0, 1):  # raw ignores negate, as in Nav2
        g = GridMap.load(
            write_yaml(tmp_path / f"r{negate}.yaml", "r.png", mode="raw", negate=negate),
            unknown_as_free=True,
        )
        np.testing.assert_array_equal(g.occupied[0], expect_occ)
        np.testing.assert_array_equal(g.unknown[0], expect_unk)


def test_yaml_raw_mode_custom_thresholds(tmp_path):
    save_image(tmp_path / "r.png", [[9, 10, 50, 51]])
    g = GridMap.load(
        write_yaml(tmp_path / "r.yaml", "r.png", mode="raw", occupied_thresh=0.5, free_thresh=0.1),
        unknown_as_free=True,
    )
    np.testing.assert_array_equal(g.occupied[0], [False, False, False, True])
    np.testing.assert_array_equal(g.unknown[0], [False, True, True, False])


# ------------------------------------------------------------- Moving AI
SMALL_MAP = "type octile\nheight 3\nwidth 4\nmap\n.GS@\nOTW.\n....\n"
SMALL_OCC = np.array(
    [[0, 0, 0, 1], [1, 1, 1, 0], [0, 0, 0, 0]], dtype=bool
)


def test_movingai_small_lf_and_crlf(tmp_path):
    lf = tmp_path / "small.map"
    lf.write_bytes(SMALL_MAP.encode())
    crlf = tmp_path / "small_crlf.MAP"
    crlf.write_bytes(SMALL_MAP.replace("\n", "\r\n").encode())
    for path in (lf, crlf):
        g = GridMap.load(path)
        np.testing.assert_array_equal(g.occupied, SMALL_OCC)
        assert g.unknown is None
        assert g.resolution == 1.0 and g.origin == (0.0, 0.0, 0.0)
        assert g.source == str(path)


def test_movingai_without_final_newline(tmp_path):
    p = tmp_path / "nonl.map"
    p.write_text(SMALL_MAP.rstrip("\n"))
    np.testing.assert_array_equal(GridMap.load(p).occupied, SMALL_OCC)


@pytest.mark.parametrize(
    "name, shape, blocked",
    [
        ("maze-32-32-2.map", (32, 32), 0.350),
        ("room-32-32-4.map", (32, 32), 0.334),
        ("random-32-32-20.map", (32, 32), 0.200),
        ("den312d.map", (81, 65), 0.536),
        ("Berlin_1_256.map", (256, 256), 0.275),
    ],
)
def test_movingai_benchmark_files(name, shape, blocked):
    g = GridMap.load(DATA / name)
    assert g.shape == shape
    assert abs(1.0 - g.n_free / g.occupied.size - blocked) < 0.0005
    # cross-check against a direct character count of the file
    rows = (DATA / name).read_bytes().decode().replace("\r", "").split("\n")[4 : 4 + shape[0]]
    direct = np.array([[ch in "@OTW" for ch in row] for row in rows])
    np.testing.assert_array_equal(g.occupied, direct)


def test_berlin_is_crlf_and_matches_lf_copy(tmp_path):
    raw = (DATA / "Berlin_1_256.map").read_bytes()
    assert b"\r\n" in raw  # the test data kept its CRLF line endings
    lf = tmp_path / "berlin_lf.map"
    lf.write_bytes(raw.replace(b"\r\n", b"\n"))
    assert GridMap.load(DATA / "Berlin_1_256.map").free_space_hash() == GridMap.load(lf).free_space_hash()


# ------------------------------------------------------ world <-> cell
def test_cell_to_world_row_convention():
    g = GridMap.from_ascii(
        """
        ....
        ....
        ....
        """
    )
    assert g.cell_to_world(2, 0) == (0.5, 0.5)  # bottom-left cell touches the origin
    assert g.cell_to_world(0, 0) == (0.5, 2.5)  # row 0 is the top of the map
    assert g.cell_to_world(0, 3) == (3.5, 2.5)
    assert g.world_to_cell(0.01, 0.01) == (2, 0)
    assert g.world_to_cell(3.99, 2.99) == (0, 3)
    # outside the grid: returned as is, the caller checks
    assert g.world_to_cell(-0.5, 1.0) == (1, -1)
    assert g.world_to_cell(1.0, 3.2) == (-1, 1)
    assert g.world_to_cell(4.0, -0.1) == (3, 4)
    assert not g.in_bounds(*g.world_to_cell(-0.5, 1.0))


def test_world_cell_round_trip_nonzero_origin():
    g = GridMap.from_array(np.zeros((5, 7), bool), resolution=0.05, origin=(-1.0, 2.0, 0.0))
    x, y = g.cell_to_world(0, 0)
    assert math.isclose(x, -1.0 + 0.025) and math.isclose(y, 2.0 + 4.5 * 0.05)
    for r in range(5):
        for c in range(7):
            x, y = g.cell_to_world(r, c)
            assert g.world_to_cell(x, y) == (r, c)
            # any point inside the cell maps back to it
            assert g.world_to_cell(x + 0.02, y - 0.02) == (r, c)


def test_world_cell_with_yaw():
    h = 4
    g = GridMap.from_array(np.zeros((h, 6), bool), resolution=0.5, origin=(1.0, -2.0, math.pi / 2))
    # bottom-left cell's centre is (0.25, 0.25) from the origin, rotated by +90 deg
    x, y = g.cell_to_world(h - 1, 0)
    assert math.isclose(x, 1.0 - 0.25) and math.isclose(y, -2.0 + 0.25)
    # moving along a row (+col) goes +y in the world after a 90 deg yaw
    x2, y2 = g.cell_to_world(h - 1, 1)
    assert math.isclose(x2, x, abs_tol=1e-12) and math.isclose(y2, y + 0.5)
    for r in range(h):
        for c in range(6):
            assert g.world_to_cell(*g.cell_to_world(r, c)) == (r, c)


def test_loaded_map_row_convention(tmp_path):
    arr = np.full((4, 5), 255, dtype=np.uint8)
    arr[0, 0] = 0  # top-left pixel black
    save_image(tmp_path / "corner.png", arr)
    g = GridMap.load(write_yaml(tmp_path / "corner.yaml", "corner.png", origin="[10.0, 20.0, 0.0]"))
    assert g.occupied[0, 0] and g.n_free == 19
    # the top-left pixel is the cell at the top of the world frame
    assert g.world_to_cell(10.0 + 0.01, 20.0 + 4 * 0.05 - 0.01) == (0, 0)
    assert g.world_to_cell(10.0 + 0.01, 20.0 + 0.01) == (3, 0)
    assert not g.is_free(*g.world_to_cell(10.02, 20.19))


# -------------------------------------------------------- array behaviour
def test_from_array_copies_and_freezes():
    src = np.zeros((3, 4), dtype=np.int64)
    src[1, 2] = 1
    g = GridMap.from_array(src.T.T[:, :])  # a view
    src[0, 0] = 1
    assert not g.occupied[0, 0] and g.occupied[1, 2]
    assert g.occupied.dtype == np.bool_ and g.occupied.flags.c_contiguous
    with pytest.raises(ValueError):
        g.occupied[0, 0] = True
    assert src.flags.writeable  # the caller's array is untouched


def test_from_array_makes_transposed_input_contiguous():
    base = np.zeros((4, 3), dtype=bool)
    base[0, 2] = True
    g = GridMap.from_array(base.T)
    assert g.shape == (3, 4) and g.occupied.flags.c_contiguous and g.occupied[2, 0]


def test_from_array_rejects_bad_input():
    with pytest.raises(ValueError, match="0/1"):
        GridMap.from_array(np.array([[0, 100]]))
    with pytest.raises(ValueError, match="2-D"):
        GridMap.from_array(np.zeros(5, bool))
    with pytest.raises(ValueError, match="resolution"):
        GridMap.from_array(np.zeros((2, 2), bool), resolution=0.0)
    with pytest.raises(ValueError, match="origin"):
        GridMap.from_array(np.zeros((2, 2), bool), origin=(0.0, 0.0))


def test_from_ascii_dedent_and_chars():
    g = GridMap.from_ascii(
        """

            .#.
            @..

        """,
        resolution=0.5,
    )
    np.testing.assert_array_equal(g.occupied, [[False, True, False], [True, False, False]])
    assert g.resolution == 0.5
    assert g.to_ascii() == ".#.\n#.."
    assert GridMap.from_ascii(g.to_ascii()).free_space_hash() == g.free_space_hash()
    with pytest.raises(ValueError, match="row 1"):
        GridMap.from_ascii("...\n..")
    with pytest.raises(ValueError, match="'x'"):
        GridMap.from_ascii("..x")


def test_in_bounds_and_is_free():
    g = GridMap.from_ascii(".#\n..")
    assert g.is_free(0, 0) and not g.is_free(0, 1) and g.is_free(1, 1)
    for r, c in [(-1, 0), (0, -1), (2, 0), (0, 2)]:
        assert not g.in_bounds(r, c)
        assert not g.is_free(r, c)  # outside the grid is boundary
    assert g.in_bounds(1, 1)


def test_free_space_hash():
    a = GridMap.from_ascii("..#\n#..")
    b = GridMap.from_array(a.occupied.copy(), resolution=0.05, origin=(1.0, 2.0, 0.0))
    assert a.free_space_hash() == b.free_space_hash()  # metadata not hashed
    assert len(a.free_space_hash()) == 64 and int(a.free_space_hash(), 16) >= 0
    assert a.with_cells(free=[(0, 2)]).free_space_hash() != a.free_space_hash()
    # same bits, different shape -> different hash
    assert (
        GridMap.from_array(np.zeros((2, 3), bool)).free_space_hash()
        != GridMap.from_array(np.zeros((3, 2), bool)).free_space_hash()
    )


def test_hash_equal_for_png_and_ascii(tmp_path):
    a = GridMap.from_ascii("#..\n.#.\n..#")
    a.save_png(tmp_path / "a.png")
    assert GridMap.load(tmp_path / "a.png").free_space_hash() == a.free_space_hash()


def test_with_cells():
    g = GridMap.from_array(np.zeros((3, 3), bool), resolution=0.2, origin=(1.0, 1.0, 0.0), source="x.map")
    h = g.with_cells(occupied=[(0, 0), (2, 1)], free=[(1, 1)])
    assert h.occupied[0, 0] and h.occupied[2, 1] and h.n_free == 7
    assert not g.occupied.any()  # original unchanged
    assert (h.resolution, h.origin, h.source) == (0.2, (1.0, 1.0, 0.0), "x.map")
    k = h.with_cells(free=[(0, 0)], occupied=np.array([[1, 1]]))
    assert not k.occupied[0, 0] and k.occupied[1, 1]
    with pytest.raises(ValueError, match=r"\(3, 0\)"):
        g.with_cells(occupied=[(3, 0)])
    with pytest.raises(ValueError, match=r"\(0, -1\)"):
        g.with_cells(free=[(0, -1)])
    with pytest.raises(ValueError, match=r"\(1, 1\)"):
        g.with_cells(occupied=[(1, 1)], free=[(1, 1)])


def test_with_grid():
    g = GridMap.from_array(np.zeros((2, 3), bool), resolution=0.1, origin=(0.0, 1.0, 0.5), source="s")
    new = np.ones((2, 3), bool)
    h = g.with_grid(new)
    assert h.occupied.all() and h.n_free == 0
    assert (h.resolution, h.origin, h.source) == (0.1, (0.0, 1.0, 0.5), "s")
    with pytest.raises(ValueError) as exc:
        g.with_grid(np.ones((3, 2), bool))
    assert "(3, 2)" in str(exc.value) and "(2, 3)" in str(exc.value)


def test_with_grid_keeps_unknown_mask(tmp_path):
    g = GridMap.load(save_image(tmp_path / "tiny.png", TINY))
    h = g.with_cells(free=[(0, 2)])
    np.testing.assert_array_equal(h.unknown, TINY_UNK)
    assert h.is_free(0, 2) and not g.is_free(0, 2)


def test_save_png(tmp_path):
    g = GridMap.from_ascii("#.\n..\n.#")
    g.save_png(tmp_path / "out.png")
    with Image.open(tmp_path / "out.png") as img:
        assert img.mode == "L" and img.size == (2, 3)
        np.testing.assert_array_equal(np.asarray(img), [[0, 255], [255, 255], [255, 0]])


# --------------------------------------------------------------- bad files
def _raises_naming(path, **kw) -> MapLoadError:
    with pytest.raises(MapLoadError) as exc:
        GridMap.load(path, **kw)
    assert Path(path).name in str(exc.value)
    return exc.value


@pytest.mark.parametrize("name", ["nope.png", "nope.yaml", "nope.map", "nope.pgm"])
def test_missing_file(tmp_path, name):
    err = _raises_naming(tmp_path / name)
    assert "not found" in err.problem


def test_directory_is_not_a_map(tmp_path):
    (tmp_path / "dir.png").mkdir()
    _raises_naming(tmp_path / "dir.png")


def test_corrupt_png(tmp_path):
    p = tmp_path / "broken.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    _raises_naming(p)
    q = tmp_path / "truncated.png"
    save_image(tmp_path / "full.png", np.random.default_rng(0).integers(0, 256, (64, 64)))
    q.write_bytes((tmp_path / "full.png").read_bytes()[:200])
    _raises_naming(q)
    r = tmp_path / "text.jpg"
    r.write_text("not a jpeg")
    _raises_naming(r)


def test_yaml_pointing_at_corrupt_or_missing_image(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"nonsense")
    err = _raises_naming(write_yaml(tmp_path / "m1.yaml", "bad.png"))
    assert "bad.png" in err.problem
    err = _raises_naming(write_yaml(tmp_path / "m2.yaml", "absent.png"))
    assert "absent.png" in err.problem and "not found" in err.problem


@pytest.mark.parametrize(
    "text, problem",
    [
        ("type octagon\nheight 1\nwidth 1\nmap\n.\n", "wrong header"),
        ("height 1\nwidth 1\nmap\n.\n", "wrong header"),
        ("type octile\nheight x\nwidth 1\nmap\n.\n", "wrong header"),
        ("type octile\nheight 1\nwidth 1\n.\n", "wrong header"),
        ("type octile\nheight 2\nwidth 2\nmap\n..\n", "size mismatch"),
        ("type octile\nheight 1\nwidth 2\nmap\n..\n..\n", "size mismatch"),
        ("type octile\nheight 2\nwidth 3\nmap\n...\n..\n", "size mismatch"),
        ("type octile\nheight 1\nwidth 3\nmap\n....\n", "size mismatch"),
        ("type octile\nheight 1\nwidth 3\nmap\n.x.\n", "unknown map character 'x'"),
        ("", "wrong header"),
    ],
)
def test_bad_movingai(tmp_path, text, problem):
    p = tmp_path / "bad.map"
    p.write_text(text)
    err = _raises_naming(p)
    assert problem in err.problem


@pytest.mark.parametrize(
    "occ, free, problem",
    [
        (0.25, 0.65, "wrong order"),
        (0.5, 0.5, "wrong order"),
        (1.5, 0.25, "[0, 1]"),
        (0.65, -0.1, "[0, 1]"),
    ],
)
def test_yaml_bad_thresholds(tmp_path, occ, free, problem):
    save_image(tmp_path / "tiny.png", TINY)
    err = _raises_naming(write_yaml(tmp_path / "th.yaml", "tiny.png", occupied_thresh=occ, free_thresh=free))
    assert problem in err.problem


@pytest.mark.parametrize(
    "key", ["image", "resolution", "origin", "occupied_thresh", "free_thresh", "negate"]
)
def test_yaml_missing_required_key(tmp_path, key):
    save_image(tmp_path / "tiny.png", TINY)
    keys = {"image": "tiny.png", key: None}
    err = _raises_naming(write_yaml(tmp_path / "k.yaml", **keys))
    assert key in err.problem and "missing" in err.problem


@pytest.mark.parametrize(
    "overrides, problem",
    [
        ({"mode": "fuzzy"}, "mode"),
        ({"origin": "[0.0, 0.0]"}, "origin"),
        ({"resolution": -1}, "resolution"),
        ({"resolution": "abc"}, "resolution"),
        ({"negate": "maybe"}, "negate"),
        ({"image": "''"}, "image"),
    ],
)
def test_yaml_bad_values(tmp_path, overrides, problem):
    save_image(tmp_path / "tiny.png", TINY)
    keys = {"image": "tiny.png", **overrides}
    err = _raises_naming(write_yaml(tmp_path / "v.yaml", **keys))
    assert problem in err.problem


def test_yaml_syntax_error_and_non_mapping(tmp_path):
    p = tmp_path / "syntax.yaml"
    p.write_text("image: [unclosed\nresolution: 0.05\n")
    assert "bad YAML" in _raises_naming(p).problem
    q = tmp_path / "list.yaml"
    q.write_text("- 1\n- 2\n")
    assert "bad YAML" in _raises_naming(q).problem


def test_unknown_suffix(tmp_path):
    p = tmp_path / "map.txt"
    p.write_text("....")
    err = _raises_naming(p)
    assert "suffix" in err.problem
    _raises_naming(tmp_path / "noext")


def test_map_load_error_is_value_error(tmp_path):
    with pytest.raises(ValueError):
        GridMap.load(tmp_path / "missing.png")


# ---------------------------------------------------------- example maps
def _draw_maps_module():
    spec = importlib.util.spec_from_file_location("draw_maps", REPO / "tools" / "draw_maps.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["draw_maps"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_example_maps_match_generator():
    dm = _draw_maps_module()
    assert dm.check(MAPS) == []


@pytest.mark.parametrize("name", ["local_minimum", "cave", "scattered"])
def test_example_maps_load_and_are_connected(name):
    dm = _draw_maps_module()
    spec = {s.name: s for s in dm.all_maps()}[name]
    g = GridMap.load(MAPS / f"{name}.yaml")
    assert g.resolution == 0.05 and g.origin == (0.0, 0.0, 0.0)
    assert not g.unknown.any()
    assert 40 <= g.height <= 64 and 40 <= g.width <= 64
    assert GridMap.load(MAPS / f"{name}.png").free_space_hash() == g.free_space_hash()
    _, n = ndimage.label(g.free, structure=np.ones((3, 3), bool))
    assert n == 1
    assert g.is_free(*spec.start) and g.is_free(*spec.goal)
    steps, _ = dm.shortest_path(g.occupied, spec.start, spec.goal)
    assert 40 <= steps <= 70
    readme = (MAPS / "README.md").read_text()
    assert f"`{name}.png` | {g.height}×{g.width} | {g.n_free} | {spec.start} | {spec.goal}" in readme


def test_local_minimum_cup_blocks_the_straight_line():
    dm = _draw_maps_module()
    spec = {s.name: s for s in dm.all_maps()}["local_minimum"]
    g = GridMap.load(MAPS / "local_minimum.png")
    (sr, sc), (gr, gc) = spec.start, spec.goal
    assert sr == gr and sc < gc
    row = g.occupied[sr, sc : gc + 1]
    assert row.any()  # the back of the cup lies between start and goal
    # the mouth: to the right of the goal the row is open to the map edge
    assert not g.occupied[gr, gc:].any()
    # above and below the goal the cup's arms close it in
    assert g.occupied[:gr, gc].any() and g.occupied[gr:, gc].any()


# --------------------------------------------------------------- hygiene
@pytest.mark.parametrize("module", [GRID_PY, MAPFILES_PY], ids=lambda p: p.name)
def test_grid_imports_only_allowed_modules(module):
    allowed = {"numpy", "PIL", "yaml", "scipy", "numba"}
    tree = ast.parse(module.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name.split(".")[0] for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import inside the planner package
                continue
            names = [node.module.split(".")[0]]
        else:
            continue
        for name in names:
            assert name in allowed or name in sys.stdlib_module_names, name


@pytest.mark.parametrize("mode", ["trinary", "scale", "raw"])
@pytest.mark.parametrize("kind", ["L", "RGB", "RGBA", "I;16"])
def test_table_classification_equals_the_pixel_rules(tmp_path, mode, kind):
    """The loader maps pixels through a table of every value; it equals the rules
    (_classify, _scale_costs) applied to every pixel of the image in float."""
    from mu_service.planner import mapfiles as G

    rng = np.random.default_rng(7)
    if kind == "I;16":
        px = rng.integers(0, 65536, (40, 50)).astype(np.uint16)
        Image.fromarray(px).save(tmp_path / "m.png")
        rgb_f, alpha_f, maxval = 3.0 * px.astype(np.float64), None, 65535.0
    else:
        ch = {"L": 1, "RGB": 3, "RGBA": 4}[kind]
        px = rng.integers(0, 256, (40, 50, ch)).astype(np.uint8)
        px[:5] = [255] * ch if ch > 1 else 255  # some fully opaque / saturated rows
        save_image(tmp_path / "m.png", px[..., 0] if ch == 1 else px, mode=kind)
        f = px.astype(np.float64)
        rgb_f = 3.0 * f[..., 0] if ch == 1 else f[..., :3].sum(axis=2)
        alpha_f, maxval = (f[..., 3] if ch == 4 else None), 255.0
    rules = dict(mode=mode, negate=bool(rng.integers(2)), occupied_thresh=0.65, free_thresh=0.2)
    values, alpha, mx = G._read_pixels(tmp_path / "m.png")
    occ, unk = G._by_table(G._classify, values, alpha, mx, **rules)
    occ_f, unk_f = G._classify(rgb_f, alpha_f, maxval, **rules)
    assert np.array_equal(occ, occ_f) and np.array_equal(unk, unk_f)
    rules.pop("mode")
    (cost,) = G._by_table(G._scale_costs, values, alpha, mx, **rules)
    assert np.array_equal(cost, G._scale_costs(rgb_f, alpha_f, maxval, **rules))
