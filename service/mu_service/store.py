"""Crash-safe persistence of map versions (``--state-dir``).

One file per map, ``{state_dir}/{map}.state``: one msgpack map (a *record*).  Each
write goes to ``{map}.state.tmp``, is written, fsynced, ``os.replace``-d over the
state file, and the directory is fsynced.  A crash at any point leaves either the old
or the new complete file; a leftover ``.tmp`` is ignored (and removed at start-up).

**Format** (``format`` names it; :data:`FORMAT` is written, every name in
``_LOADERS`` is read):

* ``mu-state/3`` (written): ``format``, ``map``, ``version``, ``height``, ``width``,
  ``occupied`` (the packed occupancy bits, row-major, ``numpy.packbits``), ``cost``
  (the cost layer, Nav2 units, one byte per cell row-major, or None for a map without
  one) and ``sha256``: the hex SHA-256 of the msgpack encoding of the record *without*
  ``sha256`` (every field is covered, the header included).
* ``mu-state/2`` (read): the same fields, with ``sha256`` over the occupancy bits only
  and ``cost_sha256`` over the cost layer.
* ``mu-state/1`` (read): no cost layer (the map then keeps its map file's), ``sha256``
  over the occupancy bits.  The next version is written as ``mu-state/3``.

**Adding a layer**: write a new format name whose loader checks the new field's size
against the header *before* decoding it (as ``_occupancy`` and ``_cost`` do), and add
the loader to ``_LOADERS``; keep the old loaders so that old files still load.
:class:`SavedState` grows a field for it.

**Loading never allocates what the header claims before checking it**: the file's
size is bounded, the record is decoded with msgpack limits, the shape must be the
served map's (:meth:`StateStore.load` takes it), and the occupancy bits must have
exactly the length the shape gives.  The version must be an integer in
``[0, MAX_VERSION]``.  Any failure raises :class:`StateError`, whose message names the
file and the problem; ``mu-service`` prints it and exits with status 2, and
``--set-aside-bad-state`` moves such a file aside (renamed, never deleted) and starts
that map from its map file at version 0.

Test hook (off by default): with the environment variable
``MU_STATE_CRASH_BEFORE_RENAME=V``, the process kills itself with SIGKILL right after
the temporary file of version ``V`` is written and fsynced, before the rename: a crash
between write and rename, as used by ``tests/ops/test_ops_faults.py``.
"""

from __future__ import annotations

import hashlib
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import msgpack
import numpy as np

from mu_schemas.limits import MAX_GRID_CELLS, MAX_VERSION

__all__ = ["StateStore", "SavedState", "StateError", "FORMAT", "set_aside"]

FORMAT = "mu-state/3"
#: Largest state file read: the occupancy bits and cost layer of the largest grid plus the header.
MAX_STATE_BYTES = MAX_GRID_CELLS // 8 + MAX_GRID_CELLS + 4096

_crash_env = os.environ.get("MU_STATE_CRASH_BEFORE_RENAME")
_CRASH_BEFORE_RENAME = int(_crash_env) if _crash_env else None


class StateError(RuntimeError):
    """A state file exists but cannot be used (corrupt, or for another map shape).

    ``path`` is the file, ``problem`` what is wrong with it (the message has both)."""

    def __init__(self, path: Path, problem: str) -> None:
        super().__init__(f"state file {path} is unusable: {problem}")
        self.path = path
        self.problem = problem


@dataclass(frozen=True)
class SavedState:
    map: str
    version: int
    occupied: np.ndarray
    #: the cost layer (uint8 (H, W)) or None ...
    cost: np.ndarray | None = None
    #: ... and whether the file says so (False for a mu-state/1 file: keep the map's)
    has_cost_field: bool = False


def _record_digest(doc: dict[str, Any]) -> str:
    body = {k: v for k, v in doc.items() if k != "sha256"}
    return hashlib.sha256(msgpack.packb(body, use_bin_type=True)).hexdigest()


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
        if not 0 <= int(version) <= MAX_VERSION:
            raise ValueError(f"version {version} is outside [0, {MAX_VERSION}]")
        occ = np.ascontiguousarray(occupied, dtype=bool)
        cbytes = None if cost is None else np.ascontiguousarray(cost, dtype=np.uint8).tobytes()
        if cbytes is not None and len(cbytes) != occ.size:
            raise ValueError(f"cost layer of {len(cbytes)} cells for a {occ.shape} grid")
        doc: dict[str, Any] = {
            "format": FORMAT,
            "map": name,
            "version": int(version),
            "height": int(occ.shape[0]),
            "width": int(occ.shape[1]),
            "occupied": np.packbits(occ, axis=None).tobytes(),
            "cost": cbytes,
        }
        doc["sha256"] = _record_digest(doc)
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

    def load(self, name: str, shape: tuple[int, int] | None = None) -> SavedState | None:
        """The saved state of ``name``, None if there is none; raises StateError if unusable.

        ``shape`` is the served map's (height, width); a file of another shape is unusable."""
        path = self.path(name)
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise StateError(path, f"cannot read it ({exc.strerror or exc})") from None
        limit = MAX_STATE_BYTES if shape is None else shape[0] * shape[1] * 9 // 8 + 4096
        if size == 0:
            raise StateError(path, "the file is empty")
        if size > limit:
            raise StateError(path, f"{size} bytes is more than a state file of this map can be ({limit})")
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise StateError(path, f"cannot read it ({exc.strerror or exc})") from None
        try:
            doc = msgpack.unpackb(data, raw=False, max_bin_len=limit, max_str_len=4096, max_array_len=16,
                                  max_map_len=32, max_ext_len=0)
        except msgpack.ExtraData:
            raise StateError(path, "trailing bytes after the state record") from None
        except (msgpack.UnpackException, ValueError) as exc:
            problem = "truncated" if "incomplete" in str(exc).lower() else f"not a msgpack record ({exc})"
            raise StateError(path, problem) from None
        except Exception as exc:  # msgpack raises a few more kinds on garbage
            raise StateError(path, f"not a msgpack record ({type(exc).__name__}: {exc})") from None
        if not isinstance(doc, dict):
            raise StateError(path, f"not a state record (a msgpack {type(doc).__name__})")
        fmt = doc.get("format")
        loader = _LOADERS.get(fmt) if isinstance(fmt, str) else None
        if loader is None:
            raise StateError(path, f"unknown format {fmt!r}; this version reads {sorted(_LOADERS)}")
        if doc.get("map") != name:
            raise StateError(path, f"it holds map {doc.get('map')!r}, not {name!r}")
        return loader(path, name, doc, shape)


def _int_field(path: Path, doc: dict[str, Any], key: str, lo: int, hi: int) -> int:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise StateError(path, f"field {key!r} is {value!r}, not an integer")
    if not lo <= value <= hi:
        raise StateError(path, f"field {key!r} = {value} is outside [{lo}, {hi}]")
    return value


def _occupancy(path: Path, doc: dict[str, Any], shape: tuple[int, int] | None) -> np.ndarray:
    """The header's shape, checked (against ``shape`` too), then the bits, checked."""
    h = _int_field(path, doc, "height", 1, MAX_GRID_CELLS)
    w = _int_field(path, doc, "width", 1, MAX_GRID_CELLS)
    if h * w > MAX_GRID_CELLS:
        raise StateError(path, f"a {h}x{w} grid is larger than the limit of {MAX_GRID_CELLS} cells")
    if shape is not None and (h, w) != tuple(shape):
        raise StateError(path, f"it holds a {h}x{w} grid but the map is {shape[0]}x{shape[1]}")
    bits = doc.get("occupied")
    if not isinstance(bits, bytes):
        raise StateError(path, "field 'occupied' is not a byte string")
    if len(bits) != (h * w + 7) // 8:
        raise StateError(path, f"{len(bits)} bytes of occupancy bits, but a {h}x{w} grid has {(h * w + 7) // 8}")
    return np.unpackbits(np.frombuffer(bits, dtype=np.uint8), count=h * w).astype(bool).reshape(h, w)


def _cost(path: Path, doc: dict[str, Any], shape: tuple[int, int]) -> np.ndarray | None:
    """The cost layer, its length checked against the (checked) shape first."""
    cb = doc.get("cost")
    if cb is None:
        return None
    if not isinstance(cb, bytes):
        raise StateError(path, "field 'cost' is not a byte string")
    if len(cb) != shape[0] * shape[1]:
        raise StateError(path, f"{len(cb)} bytes of cost layer, but a {shape[0]}x{shape[1]} grid has "
                               f"{shape[0] * shape[1]}")
    return np.frombuffer(cb, dtype=np.uint8).reshape(shape).copy()


def _load_v1(path: Path, name: str, doc: dict[str, Any], shape: tuple[int, int] | None) -> SavedState:
    version = _int_field(path, doc, "version", 0, MAX_VERSION)
    occ = _occupancy(path, doc, shape)
    if hashlib.sha256(doc["occupied"]).hexdigest() != doc.get("sha256"):
        raise StateError(path, "checksum mismatch (the occupancy bits are corrupt)")
    return SavedState(map=name, version=version, occupied=occ)


def _load_v2(path: Path, name: str, doc: dict[str, Any], shape: tuple[int, int] | None) -> SavedState:
    version = _int_field(path, doc, "version", 0, MAX_VERSION)
    occ = _occupancy(path, doc, shape)
    if hashlib.sha256(doc["occupied"]).hexdigest() != doc.get("sha256"):
        raise StateError(path, "checksum mismatch (the occupancy bits are corrupt)")
    cost = _cost(path, doc, occ.shape)
    if cost is not None and hashlib.sha256(doc["cost"]).hexdigest() != doc.get("cost_sha256"):
        raise StateError(path, "checksum mismatch (the cost layer is corrupt)")
    return SavedState(map=name, version=version, occupied=occ, cost=cost, has_cost_field=True)


def _load_v3(path: Path, name: str, doc: dict[str, Any], shape: tuple[int, int] | None) -> SavedState:
    if doc.get("sha256") != _record_digest(doc):
        raise StateError(path, "checksum mismatch (the record is corrupt)")
    version = _int_field(path, doc, "version", 0, MAX_VERSION)
    occ = _occupancy(path, doc, shape)
    return SavedState(map=name, version=version, occupied=occ, cost=_cost(path, doc, occ.shape),
                      has_cost_field=True)


_LOADERS: dict[str, Callable[[Path, str, dict[str, Any], tuple[int, int] | None], SavedState]] = {
    "mu-state/1": _load_v1,
    "mu-state/2": _load_v2,
    "mu-state/3": _load_v3,
}


def set_aside(path: Path) -> Path:
    """Rename an unusable state file to ``{name}.bad-{UTC time}`` (never deleted)."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target = path.with_name(f"{path.name}.bad-{stamp}")
    n = 1
    while target.exists():
        target = path.with_name(f"{path.name}.bad-{stamp}-{n}")
        n += 1
    os.replace(path, target)
    return target
