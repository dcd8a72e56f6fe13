"""Turn a validated :class:`mu_schemas.MapUpdate` into a new occupancy grid.

Pure numpy, no I/O.  Every check happens before anything changes, so a rejected
update leaves the map untouched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mu_schemas import MapUpdate

__all__ = ["UpdateRejected", "AppliedUpdate", "apply_update"]


class UpdateRejected(ValueError):
    """The update is invalid for this map (out of range, contradictory, wrong shape)."""

    def __init__(self, message: str, details: dict[str, object] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.details = details or {}


@dataclass(frozen=True)
class AppliedUpdate:
    occupied: np.ndarray      # the new grid (True = blocked)
    newly_occupied: np.ndarray  # (k, 2) int64 cells
    newly_freed: np.ndarray     # (k, 2) int64 cells

    @property
    def changed(self) -> int:
        return int(len(self.newly_occupied) + len(self.newly_freed))


def _cells(cells: list[tuple[int, int]], shape: tuple[int, int], what: str) -> np.ndarray:
    if not cells:
        return np.zeros((0, 2), dtype=np.int64)
    try:
        arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    except (OverflowError, ValueError):
        raise UpdateRejected(f"{what}: cell index out of range") from None
    h, w = shape
    bad = (arr[:, 0] < 0) | (arr[:, 0] >= h) | (arr[:, 1] < 0) | (arr[:, 1] >= w)
    if bad.any():
        r, c = (int(v) for v in arr[int(np.argmax(bad))])
        raise UpdateRejected(f"{what}: cell ({r}, {c}) is outside the {h}x{w} map",
                             {"cell": [r, c], "shape": [h, w]})
    return arr


def apply_update(current: np.ndarray, update: MapUpdate) -> AppliedUpdate:
    """The grid after ``update``; raises :class:`UpdateRejected`."""
    cur = np.asarray(current, dtype=bool)
    shape = (int(cur.shape[0]), int(cur.shape[1]))
    h, w = shape
    if update.grid is not None:
        g = update.grid
        if (g.height, g.width) != shape:
            raise UpdateRejected(
                f"grid of {g.height}x{g.width} does not match the {h}x{w} map",
                {"shape": [h, w], "given": [g.height, g.width]})
        raw = np.frombuffer(g.data, dtype=np.uint8)
        if g.encoding == "bits":
            new = np.unpackbits(raw, count=h * w).reshape(shape).astype(bool)
        else:
            new = raw.reshape(shape) != 0
    else:
        occ = np.zeros(shape, dtype=bool)
        free = np.zeros(shape, dtype=bool)
        a = _cells(update.set_occupied, shape, "set_occupied")
        b = _cells(update.set_free, shape, "set_free")
        occ[a[:, 0], a[:, 1]] = True
        free[b[:, 0], b[:, 1]] = True
        for i, rect in enumerate(update.rects):
            if rect.r0 < 0 or rect.c0 < 0 or rect.r1 >= h or rect.c1 >= w:
                raise UpdateRejected(
                    f"rects[{i}] ({rect.r0},{rect.c0})-({rect.r1},{rect.c1}) is outside the {h}x{w} map",
                    {"rect": i, "shape": [h, w]})
            target = occ if rect.occupied else free
            target[rect.r0:rect.r1 + 1, rect.c0:rect.c1 + 1] = True
        both = occ & free
        if both.any():
            r, c = (int(v) for v in np.argwhere(both)[0])
            raise UpdateRejected(
                f"contradictory update: cell ({r}, {c}) is set both occupied and free",
                {"cell": [r, c], "count": int(both.sum())})
        new = cur.copy()
        new[occ] = True
        new[free] = False
    newly_occ = np.argwhere(new & ~cur).astype(np.int64)
    newly_free = np.argwhere(~new & cur).astype(np.int64)
    return AppliedUpdate(occupied=new, newly_occupied=newly_occ, newly_freed=newly_free)
