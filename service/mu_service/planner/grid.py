"""Occupancy grids: the :class:`GridMap` type and its file loaders.

A :class:`GridMap` is a boolean ``(H, W)`` array, ``True`` = blocked, plus the
map metadata of a ROS ``map_server`` map (resolution, origin) and the path it
was loaded from.

Row convention
--------------
Cells are ``(row, col)`` and row 0 is the **top** row of the image, exactly as
the pixels are stored in the file.  The grid is *not* flipped on load.  The
flip to ROS' "cell (0, 0) is the lower-left corner" happens only in the
world conversion (:meth:`GridMap.cell_to_world`,
:meth:`GridMap.world_to_cell`)::

    x = ox + (c + 0.5) * res
    y = oy + (H - 1 - r + 0.5) * res

so the origin ``(ox, oy)`` is the lower-left corner of the lower-left pixel
(image row ``H - 1``, column 0).  A non-zero origin yaw rotates the whole grid
counter-clockwise by ``yaw`` about the origin point ``(ox, oy)``: the offset
above is rotated by ``yaw`` before ``(ox, oy)`` is added.  (ROS documents that
many consumers ignore the yaw; yaw 0 is the common case.)

File formats (images, ROS YAML, Moving AI ``.map``, costmap images) and their
loaders are in :mod:`~mu_service.planner.mapfiles`; every failure raises
:class:`~mu_service.planner.errors.MapLoadError` naming the file and the problem.
"""

from __future__ import annotations

import hashlib
import math
import operator
import os
import struct
import textwrap
from dataclasses import dataclass
from typing import Iterable

import numpy as np

__all__ = ["GridMap"]


def _frozen_bool_grid(value: object, name: str) -> np.ndarray:
    """A read-only, C-contiguous, 2-D bool copy of ``value`` (0/1 numbers accepted)."""
    arr = np.asarray(value)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {arr.shape}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name} must have at least one cell, got shape {arr.shape}")
    if arr.dtype != np.bool_:
        if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
            raise ValueError(f"{name} must be a bool (or 0/1) array, got dtype {arr.dtype}")
        bad = (arr != 0) & (arr != 1)
        if bad.any():
            r, c = (int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{name} must hold only 0/1 (or bool) values; cell ({r}, {c}) is {arr[r, c]!r}"
            )
    if (
        arr.dtype == np.bool_
        and arr.flags.c_contiguous
        and not arr.flags.writeable
        and arr.flags.owndata
    ):
        return arr
    out = np.array(arr, dtype=np.bool_, order="C", copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class GridMap:
    """A binary occupancy grid with ROS ``map_server`` metadata.

    * ``occupied[r, c]`` is ``True`` for a blocked cell.  Cells are
      ``(row, col)`` with row 0 the top row of the image.  The array is a
      read-only, C-contiguous bool copy; build a new map with
      :meth:`with_cells` / :meth:`with_grid` to change it.
    * **Cells outside the grid are boundary** (treated as blocked):
      :meth:`is_free` is ``False`` for them, and planners must not leave the
      grid.  :meth:`world_to_cell` may return such a cell; the caller checks
      with :meth:`in_bounds`.
    * ``resolution`` is metres per cell, ``origin`` the ROS origin
      ``(x, y, yaw)``: the world pose of the lower-left corner of the
      lower-left pixel (see the module docstring for the conversion and the
      yaw rule).
    * ``unknown`` is the mask of cells that were "unknown" in the source file
      (``None`` for formats without unknown cells and for maps built from
      arrays).  It describes the *source*: whether those cells are blocked was
      decided at load time (``unknown_as_free``), and :meth:`with_cells` /
      :meth:`with_grid` carry it unchanged.
    * ``cost`` is an optional cost layer in Nav2 costmap units (uint8 (H, W),
      see :mod:`~mu_service.planner.costs`): 0 free, 1-252 graded, 253 and 254
      blocked, 255 unknown (blocked unless ``unknown_as_free``).  Cells the
      layer blocks are made ``occupied`` on construction, so ``occupied`` is
      always the whole blocked mask; a cell may also be occupied with a graded
      cost (the occupancy says so).  Built by ``GridMap(occupied, cost=...)``,
      loaded from a ROS YAML in ``mode: scale`` or with a ``costmap`` image,
      or computed by :meth:`with_inflation`.

    Equality is identity (``eq=False``); compare grids with
    :meth:`free_space_hash` or ``np.array_equal``.
    """

    occupied: np.ndarray
    resolution: float = 1.0
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    source: str | None = None
    unknown: np.ndarray | None = None
    #: Nav2 costmap values (uint8 (H, W)) or None; see mu_service.planner.costs
    cost: np.ndarray | None = None
    #: whether cells of cost 255 (unknown) are free (planned as cost 252) or blocked
    unknown_as_free: bool = False

    def __post_init__(self) -> None:
        occ = _frozen_bool_grid(self.occupied, "occupied")
        object.__setattr__(self, "unknown_as_free", bool(self.unknown_as_free))
        if self.cost is not None:
            from .costs import as_cost_array, blocked_by_cost

            cost = as_cost_array(self.cost, occ.shape)
            object.__setattr__(self, "cost", cost)
            blocked = blocked_by_cost(cost, self.unknown_as_free)
            if np.any(blocked & ~occ):  # the cost layer's blocked cells are blocked
                occ = _frozen_bool_grid(occ | blocked, "occupied")
        object.__setattr__(self, "occupied", occ)

        try:
            res = float(self.resolution)
        except (TypeError, ValueError):
            raise ValueError(f"resolution must be a number, got {self.resolution!r}") from None
        if isinstance(self.resolution, bool) or not math.isfinite(res) or res <= 0.0:
            raise ValueError(f"resolution must be a finite number > 0, got {self.resolution!r}")
        object.__setattr__(self, "resolution", res)

        try:
            origin = tuple(float(v) for v in self.origin)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise ValueError(f"origin must be (x, y, yaw) numbers, got {self.origin!r}") from None
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ValueError(f"origin must be 3 finite numbers (x, y, yaw), got {self.origin!r}")
        object.__setattr__(self, "origin", origin)

        if self.source is not None:
            object.__setattr__(self, "source", os.fspath(self.source))

        if self.unknown is not None:
            unk = _frozen_bool_grid(self.unknown, "unknown")
            if unk.shape != occ.shape:
                raise ValueError(
                    f"unknown mask shape {unk.shape} does not match grid shape {occ.shape}"
                )
            object.__setattr__(self, "unknown", unk)

    # ------------------------------------------------------------------ build
    @classmethod
    def load(cls, path: str | os.PathLike[str], *, unknown_as_free: bool = False,
             costmap: str | os.PathLike[str] | None = None) -> "GridMap":
        """Load a map file; the format follows the suffix (see the module docstring).

        ``costmap``: an 8-bit greyscale image of the same size whose pixel values
        are Nav2 costs (0-255), combined by maximum with the map's own cost
        layer (a YAML's ``mode: scale``, ``costmap`` or ``inflation`` keys).
        Raises :class:`MapLoadError` for every failure.
        """
        from .mapfiles import load_file  # the loaders build GridMaps

        return load_file(path, unknown_as_free=unknown_as_free, costmap=costmap)

    @classmethod
    def from_array(
        cls,
        occupied: object,
        *,
        resolution: float = 1.0,
        origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
        source: str | None = None,
    ) -> "GridMap":
        """A map from a 2-D array (bool, or numbers 0/1; ``True``/1 = blocked). Copies."""
        return cls(occupied=occupied, resolution=resolution, origin=origin, source=source)  # type: ignore[arg-type]

    @classmethod
    def from_ascii(cls, text: str, **kw: object) -> "GridMap":
        """A map from rows of ``.`` (free) and ``#`` or ``@`` (blocked).

        Blank leading/trailing lines and the common indentation are stripped, so
        a triple-quoted literal works.  Keyword arguments go to :meth:`from_array`.
        """
        lines = textwrap.dedent(text.expandtabs()).split("\n")
        lines = [ln.rstrip() for ln in lines]
        while lines and not lines[0]:
            lines.pop(0)
        while lines and not lines[-1]:
            lines.pop()
        if not lines:
            raise ValueError("from_ascii: no rows")
        width = len(lines[0])
        grid = np.zeros((len(lines), width), dtype=np.bool_)
        for r, line in enumerate(lines):
            if len(line) != width:
                raise ValueError(
                    f"from_ascii: row {r} has {len(line)} characters, row 0 has {width}"
                )
            for c, ch in enumerate(line):
                if ch in "#@":
                    grid[r, c] = True
                elif ch != ".":
                    raise ValueError(f"from_ascii: unknown character {ch!r} at row {r}, col {c}")
        return cls.from_array(grid, **kw)  # type: ignore[arg-type]

    # ------------------------------------------------------------- properties
    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.occupied.shape[0]), int(self.occupied.shape[1]))

    @property
    def height(self) -> int:
        return int(self.occupied.shape[0])

    @property
    def width(self) -> int:
        return int(self.occupied.shape[1])

    @property
    def free(self) -> np.ndarray:
        """``~occupied`` (a new writable array)."""
        return ~self.occupied

    @property
    def n_free(self) -> int:
        return int(self.occupied.size - np.count_nonzero(self.occupied))

    # ------------------------------------------------------------------ cells
    def in_bounds(self, r: int, c: int) -> bool:
        return 0 <= r < self.occupied.shape[0] and 0 <= c < self.occupied.shape[1]

    def is_free(self, r: int, c: int) -> bool:
        """``True`` for an in-bounds free cell; cells outside the grid are boundary."""
        return self.in_bounds(r, c) and not bool(self.occupied[r, c])

    def cell_to_world(self, r: float, c: float) -> tuple[float, float]:
        """World ``(x, y)`` of the centre of cell ``(r, c)`` (ROS map_server convention)."""
        res = self.resolution
        lx = (c + 0.5) * res
        ly = (self.occupied.shape[0] - 1 - r + 0.5) * res
        ox, oy, yaw = self.origin
        if yaw == 0.0:
            return (ox + lx, oy + ly)
        cy, sy = math.cos(yaw), math.sin(yaw)
        return (ox + cy * lx - sy * ly, oy + sy * lx + cy * ly)

    def world_to_cell(self, x: float, y: float) -> tuple[int, int]:
        """The cell ``(r, c)`` containing world point ``(x, y)``.

        The result may lie outside the grid; check it with :meth:`in_bounds`.
        A point on a cell edge belongs to the cell on its right / below in the
        world frame (``floor``).
        """
        ox, oy, yaw = self.origin
        dx, dy = x - ox, y - oy
        if yaw != 0.0:
            cy, sy = math.cos(yaw), math.sin(yaw)
            dx, dy = cy * dx + sy * dy, -sy * dx + cy * dy
        c = math.floor(dx / self.resolution)
        r = self.occupied.shape[0] - 1 - math.floor(dy / self.resolution)
        return (int(r), int(c))

    def world_to_point(self, x: float, y: float) -> tuple[float, float]:
        """The continuous cell coordinates ``(row, col)`` of world point ``(x, y)``, cell
        centres at integers: the inverse of :meth:`cell_to_world` (may lie outside the grid)."""
        ox, oy, yaw = self.origin
        dx, dy = x - ox, y - oy
        if yaw != 0.0:
            cy, sy = math.cos(yaw), math.sin(yaw)
            dx, dy = cy * dx + sy * dy, -sy * dx + cy * dy
        return (self.occupied.shape[0] - 1 - (dy / self.resolution - 0.5), dx / self.resolution - 0.5)

    # ---------------------------------------------------------------- derived
    def free_space_hash(self) -> str:
        """Hex SHA-256 over the shape and ``np.packbits(free)``.

        Identical grids give identical hashes; resolution, origin, source and
        the unknown mask are not part of it.
        """
        h = hashlib.sha256()
        h.update(struct.pack("<qq", *self.shape))
        h.update(np.packbits(self.free, axis=None).tobytes())
        return h.hexdigest()

    def with_cells(
        self,
        *,
        occupied: Iterable[tuple[int, int]] = (),
        free: Iterable[tuple[int, int]] = (),
    ) -> "GridMap":
        """A new map (same metadata) with the listed ``(r, c)`` cells blocked / freed.

        Raises ``ValueError`` naming the cell for a cell out of bounds, a
        malformed cell, or a cell listed both as occupied and as free.
        """
        occ_cells = self._check_cells(occupied, "occupied")
        free_cells = self._check_cells(free, "free")
        both = set(occ_cells) & set(free_cells)
        if both:
            cell = min(both)
            raise ValueError(f"with_cells: cell {cell} is listed both as occupied and as free")
        grid = np.array(self.occupied, copy=True)
        for r, c in occ_cells:
            grid[r, c] = True
        for r, c in free_cells:
            grid[r, c] = False
        return self.with_grid(grid)

    def with_grid(self, occupied: np.ndarray, cost: np.ndarray | None | bool = True) -> "GridMap":
        """A new map with the same metadata and grid ``occupied`` (same shape).

        ``cost``: the new cost layer (an array, or None for none); the default
        ``True`` keeps this map's.
        """
        arr = np.asarray(occupied)
        if arr.shape != self.occupied.shape:
            raise ValueError(
                f"with_grid: new grid shape {arr.shape} does not match the map shape "
                f"{self.occupied.shape}"
            )
        return GridMap(
            occupied=arr,
            resolution=self.resolution,
            origin=self.origin,
            source=self.source,
            unknown=self.unknown,
            cost=self.cost if cost is True else cost,  # type: ignore[arg-type]
            unknown_as_free=self.unknown_as_free,
        )

    # ------------------------------------------------------------------ costs
    @property
    def level(self) -> np.ndarray:
        """(H, W) uint8 cost level the planner uses per cell: the graded cost 1-252,
        252 for an unknown cell planned as free, 0 elsewhere (all 0 without costs)."""
        from .costs import cost_levels

        return cost_levels(self.cost, self.shape, self.unknown_as_free)

    def cost_or_zero(self) -> np.ndarray:
        """The cost layer, or zeros without one (uint8 (H, W))."""
        return self.cost if self.cost is not None else np.zeros(self.shape, dtype=np.uint8)

    def cost_hash(self) -> str:
        """Hex SHA-256 over the shape and the cost layer ("" without one)."""
        if self.cost is None:
            return ""
        h = hashlib.sha256()
        h.update(struct.pack("<qq", *self.shape))
        h.update(self.cost.tobytes())
        return h.hexdigest()

    def with_inflation(self, inscribed_radius: float, inflation_radius: float,
                       cost_scaling_factor: float = 3.0) -> "GridMap":
        """This map with a cost layer from Nav2's inflation-layer formula
        (:func:`~mu_service.planner.costs.inflation_costs`; radii in metres),
        combined by maximum with the current layer, as Nav2 combines layers."""
        from .costs import inflation_costs

        infl = inflation_costs(self.occupied, self.resolution, inscribed_radius, inflation_radius,
                               cost_scaling_factor)
        cost = infl if self.cost is None else np.maximum(self.cost, infl)
        return self.with_grid(self.occupied, cost)

    def _check_cells(self, cells: Iterable[tuple[int, int]], what: str) -> list[tuple[int, int]]:
        out: list[tuple[int, int]] = []
        for cell in cells:
            try:
                r, c = cell
                r, c = operator.index(r), operator.index(c)
            except (TypeError, ValueError):
                raise ValueError(
                    f"with_cells: {what} cell {cell!r} is not an (row, col) pair of integers"
                ) from None
            if not self.in_bounds(r, c):
                raise ValueError(
                    f"with_cells: {what} cell ({r}, {c}) is outside the {self.height}x{self.width} grid"
                )
            out.append((r, c))
        return out

    # ----------------------------------------------------------------- output
    def save_png(self, path: str | os.PathLike[str]) -> None:
        """Write an 8-bit greyscale PNG: black (0) = occupied, white (255) = free."""
        from PIL import Image

        pixels = np.where(self.occupied, np.uint8(0), np.uint8(255)).astype(np.uint8)
        Image.fromarray(pixels).save(os.fspath(path), format="PNG")

    def to_ascii(self) -> str:
        """Rows of ``.`` (free) and ``#`` (blocked), joined by newlines."""
        chars = np.where(self.occupied, "#", ".")
        return "\n".join("".join(row) for row in chars)

    def __repr__(self) -> str:
        return (
            f"GridMap({self.height}x{self.width}, n_free={self.n_free}, "
            f"resolution={self.resolution}, origin={self.origin}, source={self.source!r})"
        )
