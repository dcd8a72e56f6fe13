"""Crash-safe persistence of map versions (``--state-dir``).

One file per map, ``{state_dir}/{map}.state``: a msgpack map with the version, the
shape, the packed occupancy bits and their SHA-256, and the cost layer (Nav2 units, one
byte per cell) with its SHA-256, or None for a map without one (format
``mu-state/2``).  Files of format ``mu-state/1`` (no cost layer) still load: the map
then keeps the cost layer of its map file, and the next version is written as
``mu-state/2``.  Each write goes to
``{map}.state.tmp``, is flushed and fsynced, then ``os.replace``-d over the state
file, and the directory is fsynced.  A crash at any point leaves either the old or
the new complete file; a leftover ``.tmp`` is ignored (and removed at start-up).

Test hook (off by default): with the environment variable
``MU_STATE_CRASH_BEFORE_RENAME=V``, the process kills itself with SIGKILL right after
the temporary file of version ``V`` is written and fsynced, before the rename: a crash
between write and rename, as used by ``tests/ops/test_ops_faults.py``.
"""

from __future__ import annotations

import hashlib
import os
import signal
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

__all__ = ["StateStore", "SavedState", "StateError"]

FORMAT = "mu-state/2"
#: formats :meth:`StateStore.load` reads (mu-state/1: occupancy only)
FORMATS = ("mu-state/1", FORMAT)

_crash_env = os.environ.get("MU_STATE_CRASH_BEFORE_RENAME")
_CRASH_BEFORE_RENAME = int(_crash_env) if _crash_env else None


class StateError(RuntimeError):
    """A state file exists but cannot be used (corrupt, or for another map shape)."""


@dataclass(frozen=True)
class SavedState:
    map: str
    version: int
    occupied: np.ndarray
    #: the cost layer (uint8 (H, W)) or None ...
    cost: np.ndarray | None = None
    #: ... and whether the file says so (False for a mu-state/1 file: keep the map's)
    has_cost_field: bool = False


class StateStore:
    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        for tmp in self.dir.glob("*.state.tmp"):
            try:
                tmp.unlink()
            except OSError:
                pass

    def path(self, name: str) -> Path:
        return self.dir / f"{name}.state"

    def save(self, name: str, version: int, occupied: np.ndarray, cost: np.ndarray | None = None) -> None:
        """Atomically persist ``version`` of map ``name`` (and its cost layer, if any);
        returns once it is durable."""
        occ = np.ascontiguousarray(occupied, dtype=bool)
        bits = np.packbits(occ, axis=None).tobytes()
        cbytes = None if cost is None else np.ascontiguousarray(cost, dtype=np.uint8).tobytes()
        if cbytes is not None and len(cbytes) != occ.size:
            raise ValueError(f"cost layer of {len(cbytes)} cells for a {occ.shape} grid")
        doc = {
            "format": FORMAT,
            "map": name,
            "version": int(version),
            "height": int(occ.shape[0]),
            "width": int(occ.shape[1]),
            "occupied": bits,
            "sha256": hashlib.sha256(bits).hexdigest(),
            "cost": cbytes,
            "cost_sha256": None if cbytes is None else hashlib.sha256(cbytes).hexdigest(),
        }
        data = msgpack.packb(doc, use_bin_type=True)
        final = self.path(name)
        tmp = final.with_name(final.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
        if _CRASH_BEFORE_RENAME is not None and int(version) == _CRASH_BEFORE_RENAME:
            os.kill(os.getpid(), signal.SIGKILL)  # test hook, see the module docstring
        os.replace(tmp, final)
        dfd = os.open(self.dir, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    def load(self, name: str) -> SavedState | None:
        """The saved state of ``name``, None if there is none; raises StateError if unusable."""
        path = self.path(name)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            doc = msgpack.unpackb(data, raw=False)
            if doc.get("format") not in FORMATS or doc.get("map") != name:
                raise ValueError("not a state file of this map")
            h, w = int(doc["height"]), int(doc["width"])
            bits = doc["occupied"]
            if hashlib.sha256(bits).hexdigest() != doc["sha256"]:
                raise ValueError("checksum mismatch")
            occ = np.unpackbits(np.frombuffer(bits, dtype=np.uint8), count=h * w).astype(bool)
            version = int(doc["version"])
            if version < 0:
                raise ValueError("negative version")
            v2 = doc["format"] != "mu-state/1"
            cost = None
            if v2 and doc["cost"] is not None:
                cb = doc["cost"]
                if len(cb) != h * w or hashlib.sha256(cb).hexdigest() != doc["cost_sha256"]:
                    raise ValueError("cost layer checksum or size mismatch")
                cost = np.frombuffer(cb, dtype=np.uint8).reshape(h, w).copy()
        except Exception as exc:
            raise StateError(f"{path}: unusable state file: {exc}") from None
        return SavedState(map=name, version=version, occupied=occ.reshape(h, w), cost=cost, has_cost_field=v2)
