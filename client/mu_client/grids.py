"""Occupancy grids on the client side: hashes, fields, and the history of versions.

:class:`VersionHistory` rebuilds the grid of every version of a map from a known grid
and the changes of each later version (as reported by acknowledged updates or map
events), so that a plan can be checked against the grid of the version it claims.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import struct
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from mu_schemas import FieldReply, MapGrid

#: the corner rules of ``MapInfo.corners`` (as ``mu_service.planner.operator.CORNER_RULES``)
CORNER_RULES: tuple[str, ...] = ("allow", "no-squeeze", "forbid")

__all__ = ["free_space_hash", "field_array", "grid_array", "load_grid", "VersionHistory"]


def free_space_hash(occupied: np.ndarray) -> str:
    """The service's ``free_space_hash``: hex SHA-256 over the shape (two little-endian
    int64) and ``np.packbits`` of the free mask."""
    occ = np.asarray(occupied, dtype=bool)
    h = hashlib.sha256()
    h.update(struct.pack("<qq", *occ.shape))
    h.update(np.packbits(~occ, axis=None).tobytes())
    return h.hexdigest()


def field_array(reply: FieldReply) -> np.ndarray:
    """The log-mu grid of an ``f32`` field reply as a float32 array of ``reply.shape``."""
    if reply.format != "f32":
        raise ValueError(f"field reply has format {reply.format!r}; decode PNG data with Pillow")
    return np.frombuffer(reply.data, dtype="<f4").reshape(tuple(reply.shape))


def grid_array(reply: MapGrid) -> np.ndarray:
    """The occupancy (True = blocked) of a grid reply as a bool array of its shape,
    checked against its free-space hash."""
    n = reply.height * reply.width
    if len(reply.occupied) != (n + 7) // 8:
        raise ValueError(f"grid reply of {reply.height}x{reply.width} carries {len(reply.occupied)} bytes, "
                         f"expected {(n + 7) // 8}")
    bits = np.unpackbits(np.frombuffer(reply.occupied, dtype=np.uint8), count=n).astype(bool)
    occ: np.ndarray = bits.reshape(reply.height, reply.width)
    if free_space_hash(occ) != reply.free_space_hash:
        raise ValueError("grid reply does not match its free_space_hash")
    return occ


def load_grid(path: str | os.PathLike[str]) -> np.ndarray:
    """Occupancy (True = blocked) of a map file, as the service loads it.

    Uses the service's own loader when ``mu_service`` is installed (images, ROS map
    YAML, Moving AI maps, exactly as ``mu-service`` reads them).  Without it, reads
    ``.npy`` arrays, Moving AI ``.map`` files ('.', 'G', 'S' passable) and greyscale
    images (darker than mid-grey is blocked); compare :func:`free_space_hash` with the
    service's ``MapInfo.free_space_hash`` to be sure it matches.
    """
    p = Path(path)
    try:  # optional: the client does not depend on the service package
        planner: Any = importlib.import_module("mu_service.planner")
    except ImportError:
        planner = None
    if planner is not None:
        return np.array(planner.GridMap.load(p).occupied, dtype=bool)
    if p.suffix == ".npy":
        return np.asarray(np.load(p), dtype=bool)
    if p.suffix == ".map":
        lines = p.read_text(encoding="ascii").splitlines()
        h, w = int(lines[1].split()[1]), int(lines[2].split()[1])
        rows = lines[4:4 + h]
        chars = np.frombuffer("".join(r[:w] for r in rows).encode("ascii"), dtype=np.uint8).reshape(h, w)
        passable = np.isin(chars, np.frombuffer(b".GS", dtype=np.uint8))
        return ~passable
    from PIL import Image

    with Image.open(p) as img:
        arr = np.asarray(img.convert("L"), dtype=np.float64) / 255.0
    return (1.0 - arr) > 0.25


class VersionHistory:
    """The occupancy of every version of one map from ``base_version`` on.

    ``apply(version, occupied, freed)`` records the cells that version changed; it must
    be called in version order without gaps.  Memory grows with the number of changed
    cells, not with the number of versions times the map size.
    """

    def __init__(self, occupied: np.ndarray, version: int) -> None:
        self.base = np.array(occupied, dtype=bool)
        self.base.setflags(write=False)
        self.base_version = int(version)
        self.latest = int(version)
        self._current = self.base.copy()
        self._ever = np.zeros_like(self.base)
        self._changes: dict[tuple[int, int], list[tuple[int, bool]]] = {}

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.base.shape[0]), int(self.base.shape[1]))

    def known(self, version: int) -> bool:
        return self.base_version <= version <= self.latest

    def current(self) -> np.ndarray:
        """The occupancy of the latest version (read-only view)."""
        view = self._current.view()
        view.setflags(write=False)
        return view

    def apply(self, version: int, occupied: Iterable[Sequence[int]] = (),
              freed: Iterable[Sequence[int]] = ()) -> None:
        """Record ``version`` (== latest + 1): ``occupied`` cells became blocked, ``freed`` free."""
        if version != self.latest + 1:
            raise ValueError(f"version {version} does not follow {self.latest}")
        for cells, state in ((occupied, True), (freed, False)):
            for cell in cells:
                rc = (int(cell[0]), int(cell[1]))
                self._changes.setdefault(rc, []).append((version, state))
                self._ever[rc] = True
                self._current[rc] = state
        self.latest = version

    def apply_grid(self, version: int, occupied: np.ndarray) -> None:
        """Record ``version`` as a whole new grid (diffed against the latest one)."""
        new = np.asarray(occupied, dtype=bool)
        if new.shape != self.base.shape:
            raise ValueError(f"grid of shape {new.shape} for a {self.base.shape} map")
        became = np.argwhere(new & ~self._current)
        freed = np.argwhere(~new & self._current)
        self.apply(version, became.tolist(), freed.tolist())

    def grid(self, version: int) -> np.ndarray:
        """The whole occupancy of ``version``."""
        if not self.known(version):
            raise KeyError(version)
        out = self.base.copy()
        for rc, changes in self._changes.items():
            state = None
            for v, s in changes:
                if v > version:
                    break
                state = s
            if state is not None:
                out[rc] = state
        return out

    def blocked_cells(self, cells: Sequence[Sequence[int]], version: int) -> list[tuple[int, int]]:
        """The cells of ``cells`` that are blocked (or outside the map) in ``version``."""
        arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        bad = self._blocked(arr, version)
        return [(int(a), int(b)) for a, b in arr[bad]]

    def _blocked(self, arr: np.ndarray, version: int) -> np.ndarray:
        """Per row of the (n, 2) int array ``arr``: blocked in ``version``, or outside the map."""
        if not self.known(version):
            raise KeyError(version)
        h, w = self.base.shape
        out = np.ones(len(arr), dtype=bool)
        if len(arr) == 0:
            return out
        r, c = arr[:, 0], arr[:, 1]
        inside = np.flatnonzero((r >= 0) & (r < h) & (c >= 0) & (c < w))
        ri, ci = r[inside], c[inside]
        out[inside] = self.base[ri, ci]
        for k in inside[self._ever[ri, ci]]:
            rc = (int(r[k]), int(c[k]))
            state = bool(self.base[rc])
            for v, s in self._changes[rc]:
                if v > version:
                    break
                state = s
            out[k] = state
        return out

    def corner_violations(self, cells: Sequence[Sequence[int]], version: int,
                          corners: str = "no-squeeze") -> list[int]:
        """The indices ``k`` of the diagonal steps ``cells[k-1] -> cells[k]`` that the corner
        rule ``corners`` forbids in ``version`` (the service's rule, see ``MapInfo.corners``):
        ``"no-squeeze"``, between two blocked cells; ``"forbid"``, past any blocked cell;
        ``"allow"``, none.  Steps that are not diagonal are not looked at."""
        if corners not in CORNER_RULES:
            raise ValueError(f"unknown corner rule {corners!r}; expected one of {list(CORNER_RULES)}")
        arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        if corners == "allow" or len(arr) < 2:
            return []
        d = np.diff(arr, axis=0)
        k = np.flatnonzero((d[:, 0] != 0) & (d[:, 1] != 0))  # step k -> cells[k], cells[k + 1]
        if k.size == 0:
            return []
        a = self._blocked(np.stack([arr[k + 1, 0], arr[k, 1]], axis=1), version)  # (r1, c0)
        b = self._blocked(np.stack([arr[k, 0], arr[k + 1, 1]], axis=1), version)  # (r0, c1)
        bad = (a & b) if corners == "no-squeeze" else (a | b)
        return [int(i) + 1 for i in k[bad]]

    def path_valid(self, cells: Sequence[Sequence[int]], version: int, corners: str = "allow") -> bool:
        """True when no cell of ``cells`` is blocked in ``version`` and, with ``corners``
        (a corner rule), no diagonal step breaks it there (KeyError if unknown)."""
        return not self.blocked_cells(cells, version) and not self.corner_violations(cells, version, corners)

    def stats(self) -> dict[str, Any]:
        return {"base_version": self.base_version, "latest": self.latest,
                "changed_cells": len(self._changes)}
