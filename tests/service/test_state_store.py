"""The state store: corrupt files stop the start-up cleanly (file and problem named,
exit 2, a way out that keeps the file), sizes are checked before anything is
allocated, versions are bounded, and a save is durable in the right order."""

from __future__ import annotations

import hashlib
import os
import stat
import subprocess
import sys
import tracemalloc
from pathlib import Path

import msgpack
import numpy as np
import pytest

from mu_schemas.limits import MAX_VERSION
from mu_service.engine import Engine
from mu_service.store import FORMAT, StateError, StateStore

ROOT = Path(__file__).resolve().parents[2]


def _v1(name: str, version: int, occ: np.ndarray, **override: object) -> bytes:
    bits = np.packbits(occ, axis=None).tobytes()
    doc = {"format": "mu-state/1", "map": name, "version": version, "height": occ.shape[0],
           "width": occ.shape[1], "occupied": bits, "sha256": hashlib.sha256(bits).hexdigest()}
    doc.update(override)
    return msgpack.packb(doc, use_bin_type=True)


def _good(tmp_path: Path, occ: np.ndarray, version: int = 7) -> bytes:
    StateStore(tmp_path).save("cave", version, occ)
    return (tmp_path / "cave.state").read_bytes()


def _corruptions(good: bytes) -> dict[str, bytes]:
    flipped_header = bytearray(good)
    flipped_header[good.index(b"version") + len(b"version")] ^= 0x01  # 7 -> 6: the header, not the bits
    flipped_bits = bytearray(good)
    flipped_bits[len(good) // 2] ^= 0x10
    return {
        "empty": b"",
        "truncated": good[: len(good) // 2],
        "garbage": os.urandom(300),
        "bit-flipped header": bytes(flipped_header),
        "bit-flipped bits": bytes(flipped_bits),
        "trailing bytes": good + b"\x00\x01",
        "not a map": msgpack.packb([1, 2, 3]),
    }


def test_every_corruption_is_a_state_error_naming_file_and_problem(tmp_path, cave):
    occ = cave.occupied
    good = _good(tmp_path, occ)
    store = StateStore(tmp_path)
    assert store.load("cave", occ.shape).version == 7
    for what, data in _corruptions(good).items():
        (tmp_path / "cave.state").write_bytes(data)
        with pytest.raises(StateError) as err:
            store.load("cave", occ.shape)
        assert str(tmp_path / "cave.state") in str(err.value), what
        assert err.value.problem and err.value.problem in str(err.value), what
    # the problem is said in words a user can act on
    for what, words in (("empty", "empty"), ("truncated", "truncated"), ("trailing bytes", "trailing"),
                        ("bit-flipped header", "checksum"), ("bit-flipped bits", "checksum")):
        (tmp_path / "cave.state").write_bytes(_corruptions(good)[what])
        with pytest.raises(StateError, match=words):
            store.load("cave", occ.shape)


def test_a_huge_claimed_grid_is_refused_before_allocating(tmp_path):
    data = _v1("cave", 1, np.zeros((40, 40), bool), height=30000, width=30000)
    assert len(data) < 1000
    (tmp_path / "cave.state").write_bytes(data)
    store = StateStore(tmp_path)
    for shape in ((56, 64), None):  # the served map's shape, and none given
        tracemalloc.start()
        try:
            with pytest.raises(StateError, match="30000x30000"):
                store.load("cave", shape)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 1 << 20, peak  # it used to reach 1.9 GB
    # bits of the wrong length for the claimed shape, too
    (tmp_path / "cave.state").write_bytes(_v1("cave", 1, np.zeros((4, 4), bool), height=4, width=8))
    with pytest.raises(StateError, match="occupancy bits"):
        store.load("cave", (4, 8))


def test_versions_are_bounded(tmp_path):
    occ = np.zeros((4, 4), bool)
    store = StateStore(tmp_path)
    for bad in (2**64 - 1, 2**53, -1):
        (tmp_path / "cave.state").write_bytes(_v1("cave", bad, occ))
        with pytest.raises(StateError, match="version"):
            store.load("cave", (4, 4))
    (tmp_path / "cave.state").write_bytes(_v1("cave", MAX_VERSION, occ))  # the old format still loads
    assert store.load("cave", (4, 4)).version == MAX_VERSION
    with pytest.raises(ValueError):
        store.save("cave", MAX_VERSION + 1, occ)


def test_set_aside_keeps_the_bad_file_and_starts_at_version_zero(tmp_path, cave):
    good = _good(tmp_path, cave.occupied)
    bad = good[:-10]
    (tmp_path / "cave.state").write_bytes(bad)
    with pytest.raises(StateError):
        Engine(state_dir=str(tmp_path)).add_map("cave", cave)
    engine = Engine(state_dir=str(tmp_path), set_aside_bad_state=True)
    try:
        slot = engine.add_map("cave", cave)
        assert slot.version == 0
        kept = list(tmp_path.glob("cave.state.bad-*"))
        assert len(kept) == 1 and kept[0].read_bytes() == bad  # never lost
        assert StateStore(tmp_path).load("cave", cave.shape).version == 0
    finally:
        engine.close()


def test_mu_service_exits_2_with_a_clean_message(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    (state / "cave.state").write_bytes(b"\x93garbage")
    proc = subprocess.run([sys.executable, "-m", "mu_service", "--map", str(ROOT / "maps" / "cave.png"),
                           "--state-dir", str(state), "--listen", "tcp/127.0.0.1:0"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr
    assert "Traceback" not in err, err
    assert str(state / "cave.state") in err.replace("\n", "") and "--set-aside-bad-state" in err, err


def test_save_writes_fsyncs_renames_then_fsyncs_the_directory(tmp_path, monkeypatch):
    calls: list[str] = []
    real = {name: getattr(os, name) for name in ("write", "fsync", "replace")}

    def write(fd, data):
        calls.append("write")
        return real["write"](fd, data)

    def fsync(fd):
        calls.append("fsync dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync file")
        return real["fsync"](fd)

    def replace(a, b):
        calls.append("rename")
        return real["replace"](a, b)

    monkeypatch.setattr(os, "write", write)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    StateStore(tmp_path).save("cave", 1, np.ones((300, 300), bool))
    while calls.count("write") > 1:  # a large record may take several writes
        calls.remove("write")
    assert calls == ["write", "fsync file", "rename", "fsync dir"], calls
    monkeypatch.undo()
    doc = msgpack.unpackb((tmp_path / "cave.state").read_bytes())
    assert doc["format"] == FORMAT and doc["version"] == 1


def test_mu_state_2_files_with_a_cost_layer_still_load(tmp_path):
    occ = np.zeros((4, 6), bool)
    occ[1, 2] = True
    cost = np.arange(24, dtype=np.uint8).reshape(4, 6)
    bits = np.packbits(occ, axis=None).tobytes()
    doc = {"format": "mu-state/2", "map": "cave", "version": 3, "height": 4, "width": 6, "occupied": bits,
           "sha256": hashlib.sha256(bits).hexdigest(), "cost": cost.tobytes(),
           "cost_sha256": hashlib.sha256(cost.tobytes()).hexdigest()}
    (tmp_path / "cave.state").write_bytes(msgpack.packb(doc, use_bin_type=True))
    saved = StateStore(tmp_path).load("cave", (4, 6))
    assert saved.version == 3 and saved.occupied[1, 2] and np.array_equal(saved.cost, cost) and saved.has_cost_field
    doc["cost"] = cost.tobytes()[:-1]  # a cost layer of the wrong size: refused before use
    (tmp_path / "cave.state").write_bytes(msgpack.packb(doc, use_bin_type=True))
    with pytest.raises(StateError, match="cost layer"):
        StateStore(tmp_path).load("cave", (4, 6))
    StateStore(tmp_path).save("cave", 4, occ, cost)  # written as mu-state/3, cost covered by the checksum
    saved = StateStore(tmp_path).load("cave", (4, 6))
    assert saved.version == 4 and np.array_equal(saved.cost, cost)
