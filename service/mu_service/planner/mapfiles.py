"""Map files: the formats :meth:`GridMap.load <mu_service.planner.grid.GridMap.load>` reads.

File formats accepted by :meth:`GridMap.load` (suffix, case-insensitive)
------------------------------------------------------------------------
``.png``, ``.pgm``, ``.jpg``/``.jpeg`` (also ``.ppm``, ``.pnm``, ``.bmp``)
    A bare image read with Pillow, interpreted like a ROS map YAML with the
    defaults ``mode: trinary, negate: 0, occupied_thresh: 0.65,
    free_thresh: 0.25``: black = occupied, white = free, grey = unknown.
    ``resolution = 1.0`` and ``origin = (0, 0, 0)``.
``.yaml``/``.yml``
    A ROS / Nav2 ``map_server`` map description (read with PyYAML).
``.map``
    A Moving AI benchmark map (Sturtevant 2012).

Image interpretation (follows Nav2 ``nav2_map_server/src/map_io.cpp``)
----------------------------------------------------------------------
For every pixel, ``shade`` in [0, 1] is the mean of the colour channels R, G,
B divided by the channel maximum (255, or 65535 for 16-bit greyscale).  A
greyscale pixel has R = G = B = its value; palette images are expanded to
RGB(A) first.  Then ``occ = shade`` if ``negate`` else ``occ = 1 - shade``
(that is ``p = (255 - v) / 255``, or ``v / 255`` with ``negate``).

* ``trinary`` (default): ``occ > occupied_thresh`` -> occupied;
  ``occ < free_thresh`` -> free; anything else -> unknown.  **Both
  comparisons are strict**, so a pixel exactly at a threshold is unknown.
  *Alpha*: if the image has an alpha channel, Nav2 averages the alpha value
  (255 = opaque) in as a fourth channel, ``shade = (R + G + B + A) / 4 / 255``.
  So an opaque black pixel of an RGBA image has ``occ = 0.75`` (occupied with
  the defaults), a fully transparent white pixel ``occ = 0.25`` (unknown with
  the defaults) and a fully transparent black one ``occ = 1`` (occupied).
* ``scale``: any pixel whose alpha is below 255 (not fully opaque) is
  unknown.  Otherwise (alpha is **not** averaged in) the same strict
  thresholds give occupied / free, and the values in between become **graded
  cost**, as Nav2 does: map_server's occupancy
  ``rint((occ - free_thresh) / (occupied_thresh - free_thresh) * 100)`` read by
  the static layer (``trinary_costmap: false``) as the cost
  ``floor(value / 100 * 254)``, 254 at 100, 255 for unknown
  (:attr:`GridMap.cost`; see :mod:`~mu_service.planner.costs`).
* ``raw``: the pixel is the occupancy value itself, ``v = round(shade * 255)``
  (alpha and ``negate`` are ignored, as in Nav2).  Nav2 keeps ``0 <= v <= 100``
  as the occupancy probability in percent and makes every other value (e.g.
  255, the ``-1`` of a saved map) unknown.  For a binary grid we threshold the
  percentage with the same strict rule: ``v > 100 * occupied_thresh`` ->
  occupied, ``v < 100 * free_thresh`` -> free, other ``0..100`` -> unknown,
  ``v > 100`` -> unknown.  With the default thresholds 0 is free, 100 is
  occupied.

Unknown cells are obstacles unless ``unknown_as_free=True``; either way the
mask of unknown cells is kept in :attr:`GridMap.unknown`.

ROS YAML keys
-------------
Required (as in Nav2): ``image`` (path, relative to the YAML file's directory
unless absolute), ``resolution`` (> 0), ``origin`` ``[x, y, yaw]``,
``occupied_thresh``, ``free_thresh``, ``negate`` (0/1 or a boolean).
Optional: ``mode`` (``trinary`` | ``scale`` | ``raw``, default ``trinary``).
Cost layer keys (ours; Nav2 ignores them): ``costmap`` (an 8-bit greyscale
image of the map's size whose pixel values are Nav2 costs 0-255, path relative
to the YAML file) and ``inflation`` (``{inscribed_radius, inflation_radius,
cost_scaling_factor}`` in metres: Nav2's inflation-layer formula, see
:func:`~mu_service.planner.costs.inflation_costs`); layers combine by maximum.
Other keys are ignored.  Both thresholds must lie in [0, 1] and
``free_thresh < occupied_thresh`` (Nav2 itself checks the order only when
saving; we refuse such a file on load).

Moving AI ``.map``
------------------
Header lines ``type octile``, ``height H``, ``width W``, ``map``, then H rows
of W characters.  ``.``, ``G``, ``S`` are free; ``@``, ``O``, ``T``, ``W`` are
blocked.  ``\\r`` is stripped (the street maps use CRLF line endings).  Any
other character, a different header, or a row count / row length that does
not match the header is an error.  ``resolution = 1.0``, origin ``(0, 0, 0)``,
``unknown = None``.

Every failure raises :class:`~mu_service.planner.errors.MapLoadError` naming
the file and the problem.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable, TypeAlias

import numpy as np

from .errors import MapLoadError
from .grid import GridMap

__all__ = ["load_file"]

_PathArg: TypeAlias = "str | os.PathLike[str]"

_IMAGE_SUFFIXES = frozenset({".png", ".pgm", ".ppm", ".pnm", ".jpg", ".jpeg", ".bmp"})
_YAML_SUFFIXES = frozenset({".yaml", ".yml"})
_MOVINGAI_SUFFIXES = frozenset({".map"})

_MODES = ("trinary", "scale", "raw")
_DEFAULT_OCCUPIED_THRESH = 0.65
_DEFAULT_FREE_THRESH = 0.25

_MOVINGAI_FREE = ".GS"
_MOVINGAI_BLOCKED = "@OTW"
_MOVINGAI_LUT_FREE = np.zeros(256, dtype=np.bool_)
_MOVINGAI_LUT_FREE[[ord(ch) for ch in _MOVINGAI_FREE]] = True
_MOVINGAI_LUT_BLOCKED = np.zeros(256, dtype=np.bool_)
_MOVINGAI_LUT_BLOCKED[[ord(ch) for ch in _MOVINGAI_BLOCKED]] = True


def load_file(path: _PathArg, *, unknown_as_free: bool = False,
              costmap: _PathArg | None = None) -> GridMap:
    """:meth:`GridMap.load`: the loader follows the suffix; raises :class:`MapLoadError`."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in _YAML_SUFFIXES:
        loader = _load_ros_yaml
    elif suffix in _IMAGE_SUFFIXES:
        loader = _load_bare_image
    elif suffix in _MOVINGAI_SUFFIXES:
        loader = _load_movingai
    else:
        known = sorted(_IMAGE_SUFFIXES | _YAML_SUFFIXES | _MOVINGAI_SUFFIXES)
        raise MapLoadError(
            path, f"unknown map file suffix {p.suffix!r} (expected one of {', '.join(known)})"
        )
    _check_readable(p, path)
    grid = loader(p, path, unknown_as_free=unknown_as_free)
    if costmap is not None:
        extra = _load_costmap_image(Path(costmap), costmap, grid.shape)
        grid = grid.with_grid(grid.occupied, extra if grid.cost is None else np.maximum(grid.cost, extra))
    return grid




def _check_readable(p: Path, path: _PathArg) -> None:
    if not p.exists():
        raise MapLoadError(path, "file not found")
    if not p.is_file():
        raise MapLoadError(path, "not a regular file")


def _read_pixels(image_path: Path) -> tuple[np.ndarray, np.ndarray | None, float]:
    """``(rgb_sum, alpha, maxval)`` of an image, in raw integer channel units.

    ``rgb_sum`` is R + G + B (a greyscale pixel has R = G = B; for greyscale
    images it is returned as the single channel ``v`` and ``maxval`` marks it,
    see :func:`_by_table`), ``alpha`` the alpha channel (``None`` when
    the image has none), ``maxval`` the channel maximum (255, or 65535 for
    16-bit greyscale).  Integer arrays throughout (a 6711x2394 map is 16 MB per
    array, not 128 MB of float64).  Pillow errors propagate; the caller wraps
    them.
    """
    from PIL import Image

    with Image.open(image_path) as opened:
        opened.load()
        img: Image.Image = opened
        mode = img.mode
        if mode in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
            vals = np.asarray(img)
            if vals.size and (int(vals.min()) < 0 or int(vals.max()) > 65535):
                raise ValueError(f"{mode} pixel values outside 0..65535")
            return vals, None, 65535.0
        if mode == "1":
            img = img.convert("L")
            mode = "L"
        if mode == "L" and "transparency" not in img.info:
            return np.asarray(img), None, 255.0
        bands = img.getbands()
        has_alpha = "A" in bands or "a" in bands or "transparency" in img.info
        img = img.convert("RGBA" if has_alpha else "RGB")
        arr = np.asarray(img)
    rgb_sum = arr[..., :3].sum(axis=2, dtype=np.uint16)
    alpha = np.ascontiguousarray(arr[..., 3]) if has_alpha else None
    return rgb_sum, alpha, -255.0  # negative: ``rgb_sum`` holds R + G + B, not one grey channel


def _by_table(
    fn: Callable[..., "np.ndarray | tuple[np.ndarray, ...]"],
    values: np.ndarray,
    alpha: np.ndarray | None,
    maxval: float,
    **rules: object,
) -> tuple[np.ndarray, ...]:
    """``fn(rgb_sum, alpha, maxval, **rules)`` of integer pixels, through a table.

    ``fn`` (:func:`_classify`, :func:`_scale_costs`) is elementwise in
    (R + G + B, alpha), so it runs once on every possible pixel value (a lookup
    table of at most 766 x 256 entries) and the image is mapped by indexing: a few
    ms and no float copies of the image.  ``maxval`` > 0: ``values`` is one grey
    channel of that range; ``maxval`` < 0: ``values`` is R + G + B of 8-bit
    channels.  Returns ``fn``'s arrays as a tuple.
    """
    if maxval > 0:  # grey: the table is indexed by the channel value
        top = int(maxval)
        out = fn(3.0 * np.arange(top + 1, dtype=np.float64), None, float(top), **rules)
        key = values
    elif alpha is None:
        out = fn(np.arange(3 * 255 + 1, dtype=np.float64), None, 255.0, **rules)
        key = values
    else:
        dom = np.arange(3 * 255 + 1, dtype=np.float64)
        a = np.arange(256, dtype=np.float64)
        out = fn(dom[:, None] + 0 * a[None, :], 0 * dom[:, None] + a[None, :], 255.0, **rules)
        key = values.astype(np.uint32) * 256
        key += alpha
    tables = out if isinstance(out, tuple) else (out,)
    return tuple(t.ravel()[key] for t in tables)


def _classify(
    rgb_sum: np.ndarray,
    alpha: np.ndarray | None,
    maxval: float,
    *,
    mode: str,
    negate: bool,
    occupied_thresh: float,
    free_thresh: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``(occupied, unknown)`` masks by Nav2's rules (see the module docstring)."""
    if mode == "trinary" and alpha is not None:
        # Nav2: average alpha (max = opaque) in as a fourth channel.
        shade = ((rgb_sum + alpha) / 4.0) / maxval
    else:
        shade = (rgb_sum / 3.0) / maxval

    if mode == "raw":
        value = np.floor(shade * 255.0 + 0.5)  # std::round; values are >= 0
        in_range = value <= 100.0
        occ = in_range & (value > 100.0 * occupied_thresh)
        free = in_range & (value < 100.0 * free_thresh)
        return occ, ~(occ | free)

    p = shade if negate else 1.0 - shade
    occ = occupied_thresh < p
    free = (p < free_thresh) & ~occ
    if mode == "scale" and alpha is not None:
        opaque = alpha >= maxval
        occ &= opaque
        free &= opaque
    return occ, ~(occ | free)


def _image_map(
    image_path: Path,
    path: _PathArg,
    *,
    mode: str,
    negate: bool,
    occupied_thresh: float,
    free_thresh: float,
    resolution: float,
    origin: tuple[float, float, float],
    unknown_as_free: bool,
    what: str = "image",
) -> GridMap:
    try:
        rgb_sum, alpha, maxval = _read_pixels(image_path)
    except MemoryError:
        raise
    except Exception as exc:  # Pillow raises many types (OSError, SyntaxError, ...)
        raise MapLoadError(path, f"cannot read {what}: {exc}") from exc
    if rgb_sum.ndim != 2 or rgb_sum.shape[0] < 1 or rgb_sum.shape[1] < 1:
        raise MapLoadError(path, f"{what} has no pixels (shape {rgb_sum.shape})")
    occ, unknown = _by_table(
        _classify,
        rgb_sum,
        alpha,
        maxval,
        mode=mode,
        negate=negate,
        occupied_thresh=occupied_thresh,
        free_thresh=free_thresh,
    )
    cost = None
    if mode == "scale":
        # the in-between values are graded occupancy: Nav2 costs (see _scale_costs)
        (cost,) = _by_table(_scale_costs, rgb_sum, alpha, maxval, negate=negate,
                            occupied_thresh=occupied_thresh, free_thresh=free_thresh)
        unknown = cost == 255
        occ = cost == 254
    blocked = occ if unknown_as_free else (occ | unknown)
    del occ
    return GridMap(
        occupied=blocked,
        resolution=resolution,
        origin=origin,
        source=os.fspath(path),
        unknown=unknown,
        cost=cost,
        unknown_as_free=unknown_as_free,
    )


def _load_bare_image(p: Path, path: _PathArg, *, unknown_as_free: bool) -> GridMap:
    return _image_map(
        p,
        path,
        mode="trinary",
        negate=False,
        occupied_thresh=_DEFAULT_OCCUPIED_THRESH,
        free_thresh=_DEFAULT_FREE_THRESH,
        resolution=1.0,
        origin=(0.0, 0.0, 0.0),
        unknown_as_free=unknown_as_free,
    )


def _yaml_number(doc: dict, key: str, path: _PathArg) -> float:
    value = doc[key]
    if isinstance(value, bool):
        raise MapLoadError(path, f"'{key}' must be a number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise MapLoadError(path, f"'{key}' must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise MapLoadError(path, f"'{key}' must be finite, got {value!r}")
    return out


def _load_ros_yaml(p: Path, path: _PathArg, *, unknown_as_free: bool) -> GridMap:
    import yaml

    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapLoadError(path, f"cannot read YAML file: {exc}") from exc
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise MapLoadError(path, f"bad YAML: {exc}") from exc
    if not isinstance(doc, dict):
        raise MapLoadError(path, f"bad YAML: expected a mapping of map keys, got {type(doc).__name__}")

    required = ("image", "resolution", "origin", "occupied_thresh", "free_thresh", "negate")
    missing = [k for k in required if k not in doc or doc[k] is None]
    if missing:
        raise MapLoadError(path, f"missing required key(s): {', '.join(missing)}")

    image = doc["image"]
    if not isinstance(image, str) or not image.strip():
        raise MapLoadError(path, f"'image' must be a non-empty path string, got {image!r}")
    image_path = Path(os.path.expanduser(image))
    if not image_path.is_absolute():
        image_path = p.parent / image_path

    resolution = _yaml_number(doc, "resolution", path)
    if resolution <= 0.0:
        raise MapLoadError(path, f"'resolution' must be > 0, got {doc['resolution']!r}")

    origin_raw = doc["origin"]
    if not isinstance(origin_raw, (list, tuple)) or len(origin_raw) != 3:
        raise MapLoadError(path, f"'origin' must be a list [x, y, yaw], got {origin_raw!r}")
    origin_vals = []
    for v in origin_raw:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MapLoadError(path, f"'origin' must hold 3 finite numbers, got {origin_raw!r}")
        origin_vals.append(float(v))
    origin = (origin_vals[0], origin_vals[1], origin_vals[2])

    occ_t = _yaml_number(doc, "occupied_thresh", path)
    free_t = _yaml_number(doc, "free_thresh", path)
    if not (0.0 <= occ_t <= 1.0 and 0.0 <= free_t <= 1.0):
        raise MapLoadError(
            path,
            f"thresholds out of range [0, 1]: free_thresh={free_t}, occupied_thresh={occ_t}",
        )
    if free_t >= occ_t:
        raise MapLoadError(
            path,
            f"thresholds in the wrong order: free_thresh={free_t} must be < "
            f"occupied_thresh={occ_t}",
        )

    negate_raw = doc["negate"]
    if isinstance(negate_raw, bool):
        negate = negate_raw
    elif isinstance(negate_raw, int):
        negate = negate_raw != 0
    else:
        raise MapLoadError(path, f"'negate' must be 0/1 or a boolean, got {negate_raw!r}")

    mode = doc.get("mode", "trinary")
    if mode is None:
        mode = "trinary"
    if mode not in _MODES:
        raise MapLoadError(path, f"'mode' must be one of {', '.join(_MODES)}, got {mode!r}")

    if not image_path.exists():
        raise MapLoadError(path, f"image file {os.fspath(image_path)!r} not found")
    if not image_path.is_file():
        raise MapLoadError(path, f"image {os.fspath(image_path)!r} is not a regular file")

    grid = _image_map(
        image_path,
        path,
        mode=mode,
        negate=negate,
        occupied_thresh=occ_t,
        free_thresh=free_t,
        resolution=resolution,
        origin=origin,
        unknown_as_free=unknown_as_free,
        what=f"image {os.fspath(image_path)!r}",
    )
    costmap = doc.get("costmap")
    if costmap is not None:
        if not isinstance(costmap, str) or not costmap.strip():
            raise MapLoadError(path, f"'costmap' must be a non-empty path string, got {costmap!r}")
        cpath = Path(os.path.expanduser(costmap))
        if not cpath.is_absolute():
            cpath = p.parent / cpath
        extra = _load_costmap_image(cpath, path, grid.shape)
        grid = grid.with_grid(grid.occupied, extra if grid.cost is None else np.maximum(grid.cost, extra))
    infl = doc.get("inflation")
    if infl is not None:
        grid = _yaml_inflation(grid, infl, path)
    return grid


def _yaml_inflation(grid: GridMap, infl: object, path: _PathArg) -> GridMap:
    """The ``inflation`` key: ``{inscribed_radius, inflation_radius[, cost_scaling_factor]}`` (metres)."""
    from .errors import InvalidRequest

    if not isinstance(infl, dict):
        raise MapLoadError(path, f"'inflation' must be a mapping of inscribed_radius, inflation_radius and "
                                 f"cost_scaling_factor, got {infl!r}")
    allowed = {"inscribed_radius", "inflation_radius", "cost_scaling_factor"}
    unknown_keys = sorted(set(map(str, infl)) - allowed)
    if unknown_keys:
        raise MapLoadError(path, f"'inflation' has unknown key(s) {', '.join(unknown_keys)}; "
                                 f"expected {', '.join(sorted(allowed))}")
    missing = [k for k in ("inscribed_radius", "inflation_radius") if k not in infl]
    if missing:
        raise MapLoadError(path, f"'inflation' needs {', '.join(missing)}")
    try:
        return grid.with_inflation(infl["inscribed_radius"], infl["inflation_radius"],
                                   infl.get("cost_scaling_factor", 3.0))
    except InvalidRequest as exc:
        raise MapLoadError(path, f"'inflation': {exc}") from None


def _scale_costs(rgb_sum: np.ndarray, alpha: np.ndarray | None, maxval: float, *, negate: bool,
                 occupied_thresh: float, free_thresh: float) -> np.ndarray:
    """Nav2 costs of a ``mode: scale`` image: map_server's occupancy then the
    static layer's ``interpretValue`` (``trinary_costmap: false``).

    map_server: not fully opaque -> unknown; ``occ > occupied_thresh`` -> 100;
    ``occ < free_thresh`` -> 0; else ``rint((occ - free) / (occupied - free) * 100)``.
    Static layer (lethal_threshold 100): unknown -> 255, ``>= 100`` -> 254, else
    ``floor(value / 100 * 254)``.
    """
    shade = (rgb_sum / 3.0) / maxval
    p = shade if negate else 1.0 - shade
    with np.errstate(invalid="ignore", divide="ignore"):
        value = np.rint((p - free_thresh) / (occupied_thresh - free_thresh) * 100.0)
    value = np.where(occupied_thresh < p, 100.0, np.where(p < free_thresh, 0.0, value))
    cost = np.where(value >= 100.0, 254, np.floor(value / 100.0 * 254.0)).astype(np.uint8)
    if alpha is not None:
        cost[alpha < maxval] = 255
    return cost


def _load_costmap_image(cpath: Path, path: _PathArg, shape: tuple[int, int]) -> np.ndarray:
    """An 8-bit greyscale image whose pixel values are Nav2 costs 0-255."""
    from PIL import Image

    if not cpath.is_file():
        raise MapLoadError(path, f"costmap image {os.fspath(cpath)!r} not found")
    try:
        with Image.open(cpath) as img:
            img.load()
            if img.mode not in ("L", "P") or (img.mode == "P" and img.getpalette() is not None
                                               and not _grey_palette(img)):
                raise MapLoadError(path, f"costmap image {os.fspath(cpath)!r} must be 8-bit greyscale "
                                         f"(pixel value = cost 0-255), got mode {img.mode}")
            arr = np.asarray(img.convert("L") if img.mode == "P" else img, dtype=np.uint8)
    except MapLoadError:
        raise
    except Exception as exc:
        raise MapLoadError(path, f"cannot read costmap image {os.fspath(cpath)!r}: {exc}") from exc
    if arr.shape != tuple(shape):
        raise MapLoadError(path, f"costmap image {os.fspath(cpath)!r} is {arr.shape[0]}x{arr.shape[1]}, "
                                 f"the map is {shape[0]}x{shape[1]}")
    return np.ascontiguousarray(arr)


def _grey_palette(img: object) -> bool:
    pal = img.getpalette()  # type: ignore[attr-defined]
    rgb = np.asarray(pal[: 3 * 256]).reshape(-1, 3)
    return bool(np.all(rgb[:, 0] == rgb[:, 1]) and np.all(rgb[:, 1] == rgb[:, 2]))


def _load_movingai(p: Path, path: _PathArg, *, unknown_as_free: bool) -> GridMap:
    del unknown_as_free  # the format has no unknown cells
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise MapLoadError(path, f"cannot read file: {exc}") from exc
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as exc:
        raise MapLoadError(path, f"not an ASCII Moving AI map: {exc}") from exc
    lines = [ln.rstrip("\r") for ln in text.split("\n")]

    def header(i: int, key: str) -> str:
        if i >= len(lines):
            raise MapLoadError(path, f"wrong header: file ends before the '{key}' line")
        parts = lines[i].split()
        if not parts or parts[0] != key:
            raise MapLoadError(
                path, f"wrong header: line {i + 1} should start with '{key}', got {lines[i]!r}"
            )
        return " ".join(parts[1:])

    kind = header(0, "type")
    if kind != "octile":
        raise MapLoadError(path, f"wrong header: type must be 'octile', got {kind!r}")
    dims: dict[str, int] = {}
    for i, key in ((1, "height"), (2, "width")):
        value = header(i, key)
        try:
            n = int(value)
        except ValueError:
            raise MapLoadError(path, f"wrong header: {key} must be an integer, got {value!r}") from None
        if n < 1:
            raise MapLoadError(path, f"wrong header: {key} must be >= 1, got {n}")
        dims[key] = n
    if header(3, "map") != "":
        raise MapLoadError(path, f"wrong header: line 4 should be 'map', got {lines[3]!r}")

    h, w = dims["height"], dims["width"]
    rows = lines[4:]
    while rows and rows[-1].strip() == "":
        rows.pop()
    if len(rows) != h:
        raise MapLoadError(path, f"size mismatch: header says height {h}, found {len(rows)} rows")
    for r, row in enumerate(rows):
        if len(row) != w:
            raise MapLoadError(
                path, f"size mismatch: header says width {w}, row {r} has {len(row)} characters"
            )
    chars = np.frombuffer("".join(rows).encode("ascii"), dtype=np.uint8).reshape(h, w)
    grid = _MOVINGAI_LUT_BLOCKED[chars]
    bad = ~(grid | _MOVINGAI_LUT_FREE[chars])
    if bad.any():
        r, c = (int(i) for i in np.argwhere(bad)[0])
        raise MapLoadError(path, f"unknown map character {chr(chars[r, c])!r} at row {r}, col {c}")
    return GridMap(occupied=grid, source=os.fspath(path))
