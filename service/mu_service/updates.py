"""Turn a validated :class:`mu_schemas.MapUpdate` into a new occupancy grid and cost layer.

Pure numpy, no I/O.  Every check happens before anything changes, so a rejected
update leaves the map untouched.

Costs (Nav2 units) and occupancy stay consistent: a cost update blocks its cells
when the cost does (253, 254, and 255 unless unknown cells are free), but a cost
never frees a cell: painting graded costs over an area keeps its walls.  A cell is
freed only by ``set_free`` (or a rectangle with ``occupied: false``, or a whole-grid
replacement); one whose cost blocks it then gets cost 0, unless the same update gives
it a graded cost.  A cell set occupied keeps its cost (the occupancy blocks it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
    #: the new cost layer (uint8 (H, W)), or None when the map has none and gets none
    cost: np.ndarray | None = None
    #: (k, 3) int64 ``[row, col, new cost]`` of every cell whose cost changed
    cost_changes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))

    @property
    def changed(self) -> int:
        return int(len(self.newly_occupied) + len(self.newly_freed))

    @property
    def cost_changed(self) -> int:
        return int(len(self.cost_changes))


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


def _blocking(cost: np.ndarray, unknown_as_free: bool) -> np.ndarray:
    b = (cost == 253) | (cost == 254)
    if not unknown_as_free:
        b |= cost == 255
    return b


def apply_update(current: np.ndarray, update: MapUpdate, *, cost: np.ndarray | None = None,
                 unknown_as_free: bool = False) -> AppliedUpdate:
    """The grid (and cost layer ``cost``, if any) after ``update``; raises :class:`UpdateRejected`."""
    cur = np.asarray(current, dtype=bool)
    shape = (int(cur.shape[0]), int(cur.shape[1]))
    h, w = shape
    cost_set = np.full(shape, -1, dtype=np.int16)  # the cost each cell is given, -1: none
    occ = np.zeros(shape, dtype=bool)
    free = np.zeros(shape, dtype=bool)
    new_layer: np.ndarray | None = None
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
        if g.cost is not None:
            new_layer = np.frombuffer(g.cost, dtype=np.uint8).reshape(shape).copy()
            new |= _blocking(new_layer, unknown_as_free)
        free = ~new
    else:
        a = _cells(update.set_occupied, shape, "set_occupied")
        b = _cells(update.set_free, shape, "set_free")
        occ[a[:, 0], a[:, 1]] = True
        free[b[:, 0], b[:, 1]] = True
        for i, rect in enumerate(update.rects):
            if rect.r0 < 0 or rect.c0 < 0 or rect.r1 >= h or rect.c1 >= w:
                raise UpdateRejected(
                    f"rects[{i}] ({rect.r0},{rect.c0})-({rect.r1},{rect.c1}) is outside the {h}x{w} map",
                    {"rect": i, "shape": [h, w]})
            if rect.cost is not None:
                block = cost_set[rect.r0:rect.r1 + 1, rect.c0:rect.c1 + 1]
                clash = (block >= 0) & (block != rect.cost)
                if clash.any():
                    r, c = (int(v) for v in np.argwhere(clash)[0])
                    r, c = r + rect.r0, c + rect.c0
                    raise UpdateRejected(
                        f"contradictory update: cell ({r}, {c}) is given the costs {int(cost_set[r, c])} "
                        f"and {rect.cost}", {"cell": [r, c]})
                block[...] = rect.cost
                continue
            target = occ if rect.sets_occupied else free
            target[rect.r0:rect.r1 + 1, rect.c0:rect.c1 + 1] = True
        if update.set_cost:
            try:
                tri = np.asarray(update.set_cost, dtype=np.int64).reshape(-1, 3)
            except (OverflowError, ValueError):
                raise UpdateRejected("set_cost: cell index out of range") from None
            cells = _cells(tri[:, :2].tolist(), shape, "set_cost")
            vals = tri[:, 2].astype(np.int16)
            pre = cost_set[cells[:, 0], cells[:, 1]].copy()
            cost_set[cells[:, 0], cells[:, 1]] = vals
            post = cost_set[cells[:, 0], cells[:, 1]]
            clash = ((pre >= 0) & (pre != vals)) | (post != vals)  # vs a rect, or a duplicate cell
            if clash.any():
                i = int(np.argmax(clash))
                r, c = (int(v) for v in cells[i])
                first, second = ((int(pre[i]), int(vals[i])) if pre[i] >= 0 and pre[i] != vals[i]
                                 else (int(vals[i]), int(post[i])))
                raise UpdateRejected(f"contradictory update: cell ({r}, {c}) is given the costs "
                                     f"{first} and {second}", {"cell": [r, c]})
        both = occ & free
        if both.any():
            r, c = (int(v) for v in np.argwhere(both)[0])
            raise UpdateRejected(
                f"contradictory update: cell ({r}, {c}) is set both occupied and free",
                {"cell": [r, c], "count": int(both.sum())})
        given = cost_set >= 0
        if given.any():
            blocks = given & _blocking(np.where(given, cost_set, 0).astype(np.uint8), unknown_as_free)
            bad = blocks & free
            if bad.any():
                r, c = (int(v) for v in np.argwhere(bad)[0])
                raise UpdateRejected(
                    f"contradictory update: cell ({r}, {c}) is set free and given a cost that blocks it "
                    f"({int(cost_set[r, c])})", {"cell": [r, c]})
            occ |= blocks  # a blocking cost blocks; a graded one frees nothing (walls stay)
        new = cur.copy()
        new[occ] = True
        new[free] = False
    # the cost layer
    old_layer = None if cost is None else np.asarray(cost, dtype=np.uint8)
    if new_layer is None and (old_layer is not None or (cost_set >= 0).any()):
        new_layer = old_layer.copy() if old_layer is not None else np.zeros(shape, dtype=np.uint8)
        given = cost_set >= 0
        new_layer[given] = cost_set[given].astype(np.uint8)
    if new_layer is not None:
        # freed cells are not blocked by their cost
        reset = free & ~new & _blocking(new_layer, unknown_as_free)
        new_layer[reset] = 0
        before = old_layer if old_layer is not None else np.zeros(shape, dtype=np.uint8)
        diff = np.argwhere(new_layer != before)
        changes = np.concatenate([diff, new_layer[diff[:, 0], diff[:, 1]].astype(np.int64)[:, None]], axis=1)
    else:
        changes = np.zeros((0, 3), dtype=np.int64)
    newly_occ = np.argwhere(new & ~cur).astype(np.int64)
    newly_free = np.argwhere(~new & cur).astype(np.int64)
    return AppliedUpdate(occupied=new, newly_occupied=newly_occ, newly_freed=newly_free, cost=new_layer,
                         cost_changes=changes.astype(np.int64))
