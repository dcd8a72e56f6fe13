"""Bad input: property tests of the decode-and-validate path, limits, and an
end-to-end sample over Zenoh.

``Engine.handle(kind, map, payload)`` is driven with at least 10,000 generated and
mutated payloads per message type (plan, info, field, status, update): well-formed
requests, dicts with wrong types / unknown fields / NaN and infinite coordinates /
negative and enormous cells / updates larger than the map, and byte-level garbage
(random bytes, truncated and bit-flipped msgpack, trailing data, huge arrays).
Every payload must get a typed ``ErrorReply`` (never ``UNKNOWN``, which would be an
internal error) or a valid answer.  For updates, an independent reference decides
whether the payload is a valid update and what it changes; the map must change
exactly as the reference says, and not at all otherwise.
"""

from __future__ import annotations

import io
import math
import os
import random
from typing import Any

import msgpack
import numpy as np
import pytest
from collections import Counter
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from PIL import Image

import mu_schemas as s
from mu_schemas import limits
from mu_service.engine import Engine
from mu_service.planner import GridMap, Planner

# three components: the left part, the top-right room and the bottom-right pocket
TINY_ASCII = """
....#...
.#..#...
.#..#...
....####
##..#...
....#.#.
"""
TINY = GridMap.from_ascii(TINY_ASCII, resolution=0.5, origin=(-1.0, 2.0, 0.0))
H, W = TINY.shape
KINDS = ("plan", "info", "field", "status", "update")
MODELS = {"plan": s.PlanReply, "info": s.MapInfo, "field": s.FieldReply, "status": s.Status,
          "update": s.UpdateAck}

#: Hypothesis examples per message type (MU_FUZZ_EXAMPLES overrides it); each example
#: drives its generated payload plus PER_EXAMPLE seeded mutations of it, so every
#: message type gets 21 * EXAMPLES = 10,500 payloads.
EXAMPLES = int(os.environ.get("MU_FUZZ_EXAMPLES", "500"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                suppress_health_check=list(HealthCheck))

ANY = s.ErrorCode


# ---------------------------------------------------------------- strategies
INT64 = st.integers(-(2**63), 2**64 - 1)
scalars = (st.none() | st.booleans() | INT64 | st.integers(-3, 12)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12) | st.binary(max_size=12))
any_value = st.recursive(scalars, lambda ch: st.lists(ch, max_size=4)
                         | st.dictionaries(st.text(max_size=6), ch, max_size=4)
                         | st.dictionaries(st.integers(-2, 2), ch, min_size=1, max_size=2), max_leaves=12)
big_int = st.sampled_from([2**31, 2**32, 2**53 + 1, 2**62, 2**63 - 1, 2**63, 2**64 - 1, -(2**31), -(2**63)])
cell_index = st.integers(-2, 9) | big_int | st.integers(-(2**63), 2**63 - 1)
bad_float = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0])
world_coord = st.floats(-3.0, 6.0, allow_nan=False) | bad_float
cell = st.tuples(st.integers(-1, H), st.integers(-1, W)).map(list) | st.tuples(cell_index, cell_index).map(list)
free_cells = [[int(r), int(c)] for r, c in np.argwhere(~TINY.occupied)]
free_cell = st.sampled_from(free_cells)
blocked_cell = st.sampled_from([[int(r), int(c)] for r, c in np.argwhere(TINY.occupied)])
good_cell = free_cell | st.tuples(st.integers(0, H - 1), st.integers(0, W - 1)).map(list)
world_pt = st.tuples(world_coord, world_coord).map(list)
request_id = st.none() | st.integers(-(2**63), 2**63 - 1) | st.text(max_size=8) | st.just("x" * 129)


@st.composite
def goals_part(draw: Any, coords: str) -> dict[str, Any]:
    pt = world_pt if coords == "world" else (good_cell | cell)
    if draw(st.booleans()):
        return {"goal": draw(pt)}
    return {"goals": draw(st.lists(pt, min_size=1, max_size=4) | st.lists(pt, min_size=0, max_size=70))}


free_world = st.sampled_from([list(TINY.cell_to_world(r, c)) for r, c in free_cells])


@st.composite
def clean_request(draw: Any, with_start: bool) -> dict[str, Any]:
    """A well-formed request on free cells (cell or world coordinates)."""
    world = draw(st.booleans())
    pt = free_world if world else st.one_of(*[free_cell] * 9, blocked_cell)
    d: dict[str, Any] = {"coords": "world"} if world else {}
    if with_start:
        d["start"] = draw(pt)
    if draw(st.booleans()):
        d["goal"] = draw(pt)
    else:
        d["goals"] = draw(st.lists(pt, min_size=1, max_size=5))
    if draw(st.booleans()):
        d["id"] = draw(st.integers(0, 10**6) | st.text(max_size=5))
    if not with_start and draw(st.booleans()):
        d["downsample"] = draw(st.integers(1, 9))
        d["format"] = draw(st.sampled_from(["f32", "png"]))
    return d


@st.composite
def plan_dict(draw: Any) -> dict[str, Any]:
    if draw(st.booleans()):
        return draw(clean_request(True))
    coords = draw(st.sampled_from(["cell", "world", None]))
    d: dict[str, Any] = {"start": draw(world_pt if coords == "world" else (good_cell | cell))}
    d.update(draw(goals_part("world" if coords == "world" else "cell")))
    if coords is not None:
        d["coords"] = coords
    for key, strat in (("id", request_id), ("deadline_ms", st.floats(-1, 70_000) | bad_float),
                       ("min_version", st.integers(-2, 3) | big_int), ("map", st.sampled_from(["tiny", "other"])),
                       ("protocol", st.sampled_from([1, 1, 2, 0]))):
        if draw(st.integers(0, 4)) == 0:
            d[key] = draw(strat)
    return d


@st.composite
def field_dict(draw: Any) -> dict[str, Any]:
    if draw(st.booleans()):
        return draw(clean_request(False))
    coords = draw(st.sampled_from(["cell", "world", None]))
    d: dict[str, Any] = dict(draw(goals_part("world" if coords == "world" else "cell")))
    if coords is not None:
        d["coords"] = coords
    for key, strat in (("id", request_id), ("deadline_ms", st.floats(-1, 70_000) | bad_float),
                       ("downsample", st.integers(-1, 70) | big_int), ("format", st.sampled_from(["f32", "png", "jpg"])),
                       ("map", st.sampled_from(["tiny", "other"])), ("protocol", st.sampled_from([1, 1, 2]))):
        if draw(st.integers(0, 3)) == 0:
            d[key] = draw(strat)
    return d


@st.composite
def empty_dict(draw: Any) -> dict[str, Any]:
    return draw(st.sampled_from([{}, {"protocol": 1}, {"protocol": 2}, {"protocol": True}, {"protocol": 1.0},
                                 {"id": 1}, {"goal": [1, 1]}]))


rect = st.fixed_dictionaries({"r0": st.integers(-1, H), "c0": st.integers(-1, W), "r1": st.integers(-1, H + 1),
                              "c1": st.integers(-1, W + 1)}, optional={"occupied": st.booleans()})
update_cells = st.lists(good_cell, max_size=6) | st.lists(cell, max_size=4)


@st.composite
def grid_part(draw: Any) -> dict[str, Any]:
    h = draw(st.sampled_from([H, H, H, H + 1, 1, 0, 4096, 4097]))
    w = draw(st.sampled_from([W, W, W, W - 1, 1, 0, 4096]))
    n = h * w if h * w <= 10_000 else draw(st.integers(0, 64))
    n += draw(st.sampled_from([0, 0, 0, 1, -1]))
    data = bytes(draw(st.lists(st.sampled_from([0, 0, 0, 1, 255]), min_size=max(n, 0), max_size=max(n, 0))))
    return {"height": h, "width": w, "data": data}


in_map = st.tuples(st.integers(0, H - 1), st.integers(0, W - 1)).map(list)


@st.composite
def clean_update(draw: Any) -> dict[str, Any]:
    """A valid update of the tiny map (cells, rectangles, or a whole grid)."""
    form = draw(st.integers(0, 3))
    if form == 0:
        return {"grid": {"height": H, "width": W,
                         "data": bytes(draw(st.lists(st.sampled_from([0, 0, 0, 1, 255]), min_size=H * W,
                                                     max_size=H * W)))}}
    occ = draw(st.lists(in_map, max_size=4, unique_by=tuple))
    free = [c for c in draw(st.lists(in_map, max_size=4, unique_by=tuple)) if c not in occ]
    d: dict[str, Any] = {}
    if occ or form == 1:
        d["set_occupied"] = occ
    if free:
        d["set_free"] = free
    if form == 2 or not (occ or free):
        r0, c0 = draw(st.integers(0, H - 1)), draw(st.integers(0, W - 1))
        r1, c1 = draw(st.integers(r0, H - 1)), draw(st.integers(c0, W - 1))
        d = {"rects": [{"r0": r0, "c0": c0, "r1": r1, "c1": c1, "occupied": draw(st.booleans())}]}
    if draw(st.booleans()):
        d["id"] = draw(st.integers(0, 99))
    return d


@st.composite
def update_dict(draw: Any) -> dict[str, Any]:
    if draw(st.booleans()):
        return draw(clean_update())
    d: dict[str, Any] = {}
    if draw(st.integers(0, 5)) == 0:
        d["grid"] = draw(grid_part())
    else:
        for key, strat in (("set_occupied", update_cells), ("set_free", update_cells),
                           ("rects", st.lists(rect, max_size=3))):
            if draw(st.booleans()):
                d[key] = draw(strat)
    for key, strat in (("id", request_id), ("base_version", st.integers(-1, 4) | big_int),
                       ("map", st.sampled_from(["tiny", "other"])), ("protocol", st.sampled_from([1, 1, 2]))):
        if draw(st.integers(0, 4)) == 0:
            d[key] = draw(strat)
    if draw(st.integers(0, 9)) == 0 and "grid" not in d:
        d["grid"] = draw(grid_part())  # both: a contradiction of forms
    return d


@st.composite
def mutate(draw: Any, base: dict[str, Any]) -> Any:
    """``base`` with a few structural mutations (wrong types, unknown or missing fields...)."""
    d: Any = dict(base)
    for _ in range(draw(st.integers(1, 3))):
        if not isinstance(d, dict):
            break
        op = draw(st.integers(0, 6))
        keys = sorted(d)
        if op == 0 and keys:
            del d[draw(st.sampled_from(keys))]
        elif op == 1:
            d[draw(st.sampled_from(["unknown", "Start", "goal ", "extra", "grid", "goals", "rects"]))] = draw(any_value)
        elif op == 2 and keys:
            d[draw(st.sampled_from(keys))] = draw(any_value)
        elif op == 3 and keys:  # mutate inside a nested list / dict
            k = draw(st.sampled_from(keys))
            v = d[k]
            if isinstance(v, list) and v:
                v = list(v)
                v[draw(st.integers(0, len(v) - 1))] = draw(any_value)
                d[k] = v
            elif isinstance(v, dict) and v:
                v = dict(v)
                v[draw(st.sampled_from(sorted(v)))] = draw(any_value)
                d[k] = v
        elif op == 4:
            d = draw(st.sampled_from([[d], list(d.values()), list(d), None, 7, "plan", b"\x00"]))
        elif op == 5 and keys:  # a huge array in place of a value
            d[draw(st.sampled_from(keys))] = [[1, 1]] * draw(st.sampled_from([65, 1000, 10_000]))
        else:
            d["protocol"] = draw(st.sampled_from([1, 2, -1, "1", None, 1.0, True]))
    return d


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


SPECIAL = [
    None, b"", b"\xc1", b"\x80", b"\x90", b"\xc0", b"\xc3", b"\xd4\x01\x00",  # reserved, {}, [], nil, true, ext
    b"\xd6\xff\x00\x00\x00\x00",  # timestamp ext
    b"\xdd\xff\xff\xff\xff",  # array32 claiming 4 billion items
    b"\xdf\xff\xff\xff\xff",  # map32 claiming 4 billion pairs
    b"\xdb\xff\xff\xff\xff",  # str32 claiming 4 GiB
    b"\xc6\x7f\xff\xff\xff",  # bin32 claiming 2 GiB
    b"\x91" * 5000 + b"\xc0",  # 5000 nested arrays
    b"\x81\xa1a" * 3000 + b"\xc0",  # 3000 nested maps
    packb({"start": [0, 0], "goal": [1, 1], "id": "x" * 70_000}),  # over the 64 KiB limit
    bytes(limits.MAX_PAYLOAD_BYTES + 1),
    packb({"goals": [[0, 0]] * 10_000, "start": [0, 0]}),  # under 64 KiB, 10,000 goals
    packb({"start": [0] * 10_000, "goal": [0, 0]}),
    packb({"set_occupied": [[0, 0]] * 10_000}),
    packb({"rects": [{"r0": 0, "c0": 0, "r1": 0, "c1": 0}] * (limits.MAX_UPDATE_RECTS + 1)}),
    packb({"grid": {"height": 4096, "width": 4096, "data": b"\x00"}}),
    packb({"grid": {"height": 2**31, "width": 2**31, "data": b""}}),
    packb({"grid": {"height": H * 2, "width": W * 2, "data": bytes(H * W * 4)}}),  # larger than the map
    packb({"rects": [{"r0": 0, "c0": 0, "r1": 2**62, "c1": 2**62}]}),
    packb({"set_occupied": [[2**63 - 1, 2**63 - 1]]}),
    packb({"set_free": [[-(2**63), 0]]}),
]


#: The payload actually sent with a generated request: usually the request itself
#: (None), else garbage unrelated to it; fast_mutations() then derives more from it.
RAW = st.one_of(st.none(), st.none(), st.none(), st.binary(max_size=64), any_value.map(lambda v: packb(v)),
                st.sampled_from(SPECIAL))


MAP_NAMES = st.sampled_from(["tiny"] * 40 + ["nope", "tiny*", "**", "", "a/b", "x" * 70, "$*", None])


# ------------------------------------------------------------------ oracle
def strict_unpack(data: bytes | None) -> tuple[bool, Any]:
    if not data:
        return True, None
    try:
        return True, msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_no_ext, timestamp=0)
    except Exception:
        return False, None


def _no_ext(code: int, data: bytes) -> Any:
    raise ValueError("ext")


def is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def ok_id(v: Any) -> bool:
    return v is None or is_int(v) or (isinstance(v, str) and len(v) <= limits.MAX_ID_LENGTH)


def ok_protocol(d: dict[str, Any]) -> bool:
    return "protocol" not in d or (is_int(d["protocol"]) and d["protocol"] == 1)


def ok_cells(v: Any) -> bool:
    return isinstance(v, list) and len(v) <= limits.MAX_UPDATE_CELLS and all(
        isinstance(c, list) and len(c) == 2 and all(is_int(x) for x in c) for c in v)


def reference_update(occ: np.ndarray, version: int, data: bytes | None) -> tuple[str, np.ndarray | None]:
    """("OK", new grid) for a valid update of the map (occ, version), else (code name, None).

    Written from docs/protocol.md independently of the service's code."""
    if data is not None and len(data) > limits.MAX_UPDATE_PAYLOAD_BYTES:
        return "INVALID_REQUEST", None
    good, d = strict_unpack(data)
    if not good or not isinstance(d, dict):
        return "INVALID_REQUEST", None
    allowed = {"protocol", "map", "id", "base_version", "set_occupied", "set_free", "rects", "grid"}
    if set(d) - allowed or not ok_protocol(d) or not ok_id(d.get("id")):
        return "INVALID_REQUEST", None
    if d.get("map") is not None and not isinstance(d["map"], str):
        return "INVALID_REQUEST", None
    bv = d.get("base_version")
    if bv is not None and not (is_int(bv) and bv >= 0):
        return "INVALID_REQUEST", None
    for key in ("set_occupied", "set_free"):
        if key in d and not ok_cells(d[key]):
            return "INVALID_REQUEST", None
    rects = d.get("rects", [])
    if not isinstance(rects, list) or len(rects) > limits.MAX_UPDATE_RECTS:
        return "INVALID_REQUEST", None
    for r in rects:
        if not (isinstance(r, dict) and {"r0", "c0", "r1", "c1"} <= set(r) <= {"r0", "c0", "r1", "c1", "occupied"}
                and all(is_int(r[k]) for k in ("r0", "c0", "r1", "c1"))
                and isinstance(r.get("occupied", True), bool) and r["r1"] >= r["r0"] and r["c1"] >= r["c0"]):
            return "INVALID_REQUEST", None
    g = d.get("grid")
    if g is not None:
        if not (isinstance(g, dict) and set(g) == {"height", "width", "data"} and is_int(g["height"])
                and is_int(g["width"]) and g["height"] >= 1 and g["width"] >= 1
                and isinstance(g["data"], bytes) and g["height"] * g["width"] <= limits.MAX_GRID_CELLS
                and len(g["data"]) == g["height"] * g["width"]):
            return "INVALID_REQUEST", None
    has_cells = bool(d.get("set_occupied") or d.get("set_free") or rects)
    if (g is not None) == has_cells:  # both forms, or neither
        return "INVALID_REQUEST", None
    if d.get("map") is not None and d["map"] != "tiny":
        return "INVALID_REQUEST", None
    if bv is not None and bv != version:
        return "STALE_VERSION", None
    h, w = occ.shape
    if g is not None:
        if (g["height"], g["width"]) != (h, w):
            return "INVALID_REQUEST", None
        return "OK", np.frombuffer(g["data"], dtype=np.uint8).reshape(h, w) != 0
    to_occ, to_free = set(), set()
    for key, target in (("set_occupied", to_occ), ("set_free", to_free)):
        for r, c in d.get(key, []):
            if not (0 <= r < h and 0 <= c < w):
                return "INVALID_REQUEST", None
            target.add((r, c))
    for rc in rects:
        if rc["r0"] < 0 or rc["c0"] < 0 or rc["r1"] >= h or rc["c1"] >= w:
            return "INVALID_REQUEST", None
        target = to_occ if rc.get("occupied", True) else to_free
        target.update((r, c) for r in range(rc["r0"], rc["r1"] + 1) for c in range(rc["c0"], rc["c1"] + 1))
    if to_occ & to_free:
        return "INVALID_REQUEST", None
    new = occ.copy()
    for rc in to_occ:
        new[rc] = True
    for rc in to_free:
        new[rc] = False
    return "OK", new


def decode_body(resp: Any) -> dict[str, Any]:
    assert isinstance(resp.payload, bytes)
    body = msgpack.unpackb(resp.payload, raw=False, strict_map_key=False)
    assert isinstance(body, dict)
    return body


def check_typed(kind: str, resp: Any) -> tuple[bool, Any]:
    """Every answer is a valid reply of its kind or a typed, non-internal ErrorReply."""
    OUTCOMES[kind][resp.outcome] += 1
    if resp.ok:
        return True, s.decode(MODELS[kind], resp.payload, max_bytes=1 << 26)
    err = s.decode(s.ErrorReply, resp.payload)
    assert err.code != ANY.UNKNOWN, f"internal error: {err.message}"
    assert err.name == err.code.name == resp.outcome
    return False, err


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def tiny_planner():
    return Planner(TINY)


@pytest.fixture(scope="module")
def reach(tiny_planner):
    """reach[goal] = boolean grid of starts from which a path to ``goal`` exists."""
    return {tuple(g): np.isfinite(tiny_planner.field(tuple(g)).log_mu) & ~TINY.occupied for g in free_cells}


@pytest.fixture(scope="module")
def engine(tiny_planner):
    e = Engine(cache_mb=1, default_deadline_ms=5000)
    e.add_map("tiny", TINY, planner=tiny_planner)
    yield e
    e.close()


@pytest.fixture
def fresh_engine():
    """An engine whose map the update test may change (reset per test)."""
    e = Engine(cache_mb=1, default_deadline_ms=5000)
    e.add_map("tiny", TINY)
    yield e
    e.close()


def to_cell(value: Any, coords: str | None) -> tuple[int, int] | None:
    if coords == "world":
        try:
            return TINY.world_to_cell(float(value[0]), float(value[1]))
        except (OverflowError, ValueError):
            return None
    return int(value[0]), int(value[1])


def expected_plan_like(d: dict[str, Any], reach: dict[Any, np.ndarray], with_start: bool) -> str | None:
    """The outcome of a request that is well-formed by construction; None when unsure."""
    allowed = {"protocol", "map", "id", "goal", "goals", "coords", "deadline_ms"} | (
        {"start", "min_version"} if with_start else {"downsample", "format"})
    if not isinstance(d, dict) or set(d) - allowed or not ok_protocol(d) or d.get("map", "tiny") != "tiny":
        return None
    if not ok_id(d.get("id")) or ("goal" in d) == ("goals" in d) or (with_start and "start" not in d):
        return None
    coords = d.get("coords", "cell")
    if coords not in ("cell", "world"):
        return None
    pts = [d["goal"]] if "goal" in d else d["goals"]
    if not isinstance(pts, list):
        return None
    num = is_int if coords == "cell" else (lambda v: is_int(v) or isinstance(v, float))
    if not all(isinstance(p, list) and len(p) == 2 and all(num(v) for v in p)
               for p in pts + ([d["start"]] if with_start else [])):
        return None
    if not 1 <= len(pts) <= limits.MAX_GOALS or ("min_version" in d and not (is_int(d["min_version"]) and d["min_version"] >= 0)):
        return None
    if "deadline_ms" in d and not (isinstance(d["deadline_ms"], float) and 1000 <= d["deadline_ms"] <= 60_000):
        return None
    if "downsample" in d and not (is_int(d["downsample"]) and 1 <= d["downsample"] <= 64):
        return None
    if d.get("format", "f32") not in ("f32", "png"):
        return None
    allp = ([d["start"]] if with_start else []) + pts
    if coords == "world" and not all(math.isfinite(v) for p in allp for v in p):
        return None
    if coords == "cell" and any(abs(v) > 2**63 for p in allp for v in p):
        return None
    if d.get("min_version", 0) > 0:
        return "STALE_VERSION"
    start = to_cell(d["start"], coords) if with_start else None
    goals = [to_cell(p, coords) for p in pts]

    def inside(rc: tuple[int, int] | None) -> bool:
        return rc is not None and 0 <= rc[0] < H and 0 <= rc[1] < W

    def extreme(rc: tuple[int, int] | None) -> bool:
        return rc is None or abs(rc[0]) >= 2**63 or abs(rc[1]) >= 2**63

    if with_start and not inside(start) and any(extreme(g) for g in goals):
        # a point beyond any integer cell is refused while it is converted, so either
        # point may be named first; docs/protocol.md does not order the two
        return "START_OUTSIDE_MAP|GOAL_OUTSIDE_MAP"
    if with_start and not inside(start):
        return "START_OUTSIDE_MAP"
    if not all(inside(g) for g in goals):
        return "GOAL_OUTSIDE_MAP"
    if with_start and TINY.occupied[start]:
        return "START_OCCUPIED"
    if any(TINY.occupied[g] for g in goals):
        return "GOAL_OCCUPIED"
    if with_start and not any(reach[g][start] for g in goals):
        return "NO_VALID_PATH"
    return "OK"


def check_path(body: Any, start: tuple[int, int], goals: set[tuple[int, int]], occ: np.ndarray) -> None:
    cells = np.asarray(body.cells, dtype=np.int64)
    assert tuple(cells[0]) == start and tuple(cells[-1]) in goals and body.goal in goals
    assert not occ[cells[:, 0], cells[:, 1]].any()
    if len(cells) > 1:
        assert (np.abs(np.diff(cells, axis=0)).max(axis=1) == 1).all()


# ------------------------------------------------------- fast mutations
NASTY: list[Any] = [
    None, True, False, 0, -1, 1, 7, 2**31, 2**53 + 1, 2**63 - 1, 2**63, 2**64 - 1, -(2**63), math.nan, math.inf,
    -math.inf, 1e308, -1e308, 5e-324, 0.5, -0.0, "", "cell", "world", "png", "x" * 200, b"", b"\x00" * 9, [], [1],
    [1, 2, 3], [[1, 2]], [[1, 2]] * 70, [[0, 0]] * 5000, {}, {"a": 1}, [math.nan, 0], [math.inf, math.inf],
    [2**63, 0], [-1, -1], [1.5, 2], [True, False], ["1", "2"], [None, None], [[1, 2], [3]], {"r0": 0},
    {"height": H, "width": W, "data": bytes(H * W + 1)}, {"height": H, "width": W, "data": "0" * (H * W)},
]
KEYS = ["start", "goal", "goals", "coords", "id", "deadline_ms", "min_version", "map", "protocol", "downsample",
        "format", "set_occupied", "set_free", "rects", "grid", "base_version", "unknown", "Goal", ""]


def fast_mutations(rng: random.Random, obj: Any, n: int) -> list[bytes]:
    """``n`` cheap structural or byte-level mutations of ``obj`` (seeded by hypothesis)."""
    base = packb(obj)
    out = []
    for _ in range(n):
        op = rng.randrange(13)
        if op >= 10 and isinstance(obj, dict):  # meaning-preserving: another id, key order, protocol
            d = dict(obj)
            if op == 10:
                d["id"] = rng.choice([rng.randrange(-(2**63), 2**63), "r" * rng.randrange(129), 0])
            elif op == 11:
                d = dict(reversed(list(d.items())))
            else:
                d["protocol"] = 1
            out.append(packb(d))
        elif op < 5 and isinstance(obj, dict):
            d = dict(obj)
            for _ in range(rng.randint(1, 3)):
                what = rng.randrange(4)
                keys = list(d)
                if what == 0 and keys:
                    del d[rng.choice(keys)]
                elif what == 1 and keys:  # a nested element
                    k = rng.choice(keys)
                    v = d[k]
                    if isinstance(v, list) and v:
                        v = list(v)
                        j = rng.randrange(len(v))
                        if isinstance(v[j], list) and v[j] and rng.random() < 0.5:
                            inner = list(v[j])
                            inner[rng.randrange(len(inner))] = rng.choice(NASTY)
                            v[j] = inner
                        else:
                            v[j] = rng.choice(NASTY)
                    elif isinstance(v, dict) and v:
                        v = dict(v)
                        v[rng.choice(list(v))] = rng.choice(NASTY)
                    else:
                        v = rng.choice(NASTY)
                    d[k] = v
                else:
                    d[rng.choice(KEYS + keys)] = rng.choice(NASTY)
            out.append(packb(d))
        elif op == 5 and base:
            out.append(base[:rng.randrange(len(base))])  # truncated
        elif op == 6 and base:
            b = bytearray(base)
            for _ in range(rng.randint(1, 3)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)  # flipped bits
            out.append(bytes(b))
        elif op == 7:
            i = rng.randrange(len(base) + 1)  # inserted bytes
            out.append(base[:i] + rng.randbytes(rng.randint(1, 6)) + base[i:])
        elif op == 8:
            out.append(base + rng.randbytes(rng.randint(1, 4)))  # trailing data
        else:
            out.append(rng.choice(SPECIAL) if rng.random() < 0.3 else rng.randbytes(rng.randint(0, 48)))
    return out


#: Payloads driven through each kind (checked at the end of the module).
COUNTS: dict[str, int] = {k: 0 for k in KINDS}
#: Outcomes by kind, to check that the generators reach both valid and invalid requests.
OUTCOMES: dict[str, Counter[str]] = {k: Counter() for k in KINDS}
PER_EXAMPLE = 20


def batch(kind: str, seed_payload: bytes | None, rng: random.Random, obj: Any) -> list[bytes | None]:
    out = [seed_payload, *fast_mutations(rng, obj, PER_EXAMPLE)]
    COUNTS[kind] += len(out)
    return out


# --------------------------------------------------------------- the tests
def grid_state(engine: Engine) -> tuple[int, str, np.ndarray]:
    slot = engine.maps["tiny"]
    grid, version = slot.snapshot()
    return version, grid.free_space_hash(), np.array(grid.occupied)


SEEDS = st.integers(0, 2**32 - 1)


@FUZZ
@given(name=MAP_NAMES, d=st.one_of(plan_dict(), plan_dict().flatmap(mutate)), raw=RAW,
       seed=SEEDS)
# explicit examples reaching every plan outcome that test_fuzz_counts requires, so its
# coverage check does not hinge on what the generators happen to draw in a given run
@example(name="nope", d={"start": [0, 0], "goal": [0, 1]}, raw=None, seed=0)
@example(name="tiny", d={"start": [-1, 0], "goal": [0, 1]}, raw=None, seed=1)
@example(name="tiny", d={"start": [0, 0], "goal": [0, 99]}, raw=None, seed=2)
@example(name="tiny", d={"start": [0, 4], "goal": [0, 0]}, raw=None, seed=3)
@example(name="tiny", d={"start": [0, 0], "goal": [0, 4]}, raw=None, seed=4)
@example(name="tiny", d={"start": [0, 0], "goal": [0, 6]}, raw=None, seed=5)
@example(name="tiny", d={"start": [0, 0], "goal": [0, 1], "min_version": 3}, raw=None, seed=6)
def test_fuzz_plan(engine, reach, name, d, raw, seed):
    before = grid_state(engine)
    exact = packb(d)
    for i, payload in enumerate(batch("plan", exact if raw is None else raw, random.Random(seed), d)):
        resp = engine.handle("plan", name, payload)
        ok, body = check_typed("plan", resp)
        if name != "tiny":
            assert not ok and body.code in (ANY.INVALID_REQUEST, ANY.UNKNOWN_MAP)
        elif payload == exact:
            exp = expected_plan_like(d, reach, with_start=True)
            if exp is not None:
                assert resp.outcome in exp.split("|"), (d, body)
            if ok:
                coords = d.get("coords", "cell")
                goals = {to_cell(p, coords) for p in ([d["goal"]] if "goal" in d else d["goals"])}
                check_path(body, to_cell(d["start"], coords), goals, TINY.occupied)
        if ok:
            assert body.map == "tiny" and body.version == 0
            check_path(body, tuple(body.start), {tuple(body.goal)}, TINY.occupied)
    assert grid_state(engine)[:2] == before[:2]


@FUZZ
@given(name=MAP_NAMES, d=st.one_of(field_dict(), field_dict().flatmap(mutate)),
       raw=RAW, seed=SEEDS)
def test_fuzz_field(engine, reach, name, d, raw, seed):
    exact = packb(d)
    for payload in batch("field", exact if raw is None else raw, random.Random(seed), d):
        resp = engine.handle("field", name, payload)
        ok, body = check_typed("field", resp)
        if name != "tiny":
            assert not ok
        elif payload == exact:
            exp = expected_plan_like(d, reach, with_start=False)
            if exp is not None:
                assert resp.outcome == exp, (d, body)
        if ok:
            k = body.downsample
            assert tuple(body.shape) == (-(-H // k), -(-W // k))
            if body.format == "f32":
                assert len(body.data) == 4 * body.shape[0] * body.shape[1]
            else:
                with Image.open(io.BytesIO(body.data)) as img:
                    assert img.size == (body.shape[1], body.shape[0])


def expected_empty(name: Any, kind: str, raw: bytes | None) -> str:
    if kind == "info" and (name is None or not s.is_valid_map_name(name)):
        return "INVALID_REQUEST"
    if kind == "info" and name != "tiny":
        return "UNKNOWN_MAP"
    if raw is not None and len(raw) > limits.MAX_PAYLOAD_BYTES:
        return "INVALID_REQUEST"
    if not raw:  # no payload: the defaults
        return "OK"
    good, d = strict_unpack(raw)
    if not good or not (isinstance(d, dict) and set(d) <= {"protocol"} and ok_protocol(d)):
        return "INVALID_REQUEST"
    return "OK"


@FUZZ
@given(name=MAP_NAMES, d=empty_dict(), raw=RAW, seed=SEEDS)
def test_fuzz_info(engine, name, d, raw, seed):
    for payload in batch("info", packb(d) if raw is None else raw, random.Random(seed), d):
        resp = engine.handle("info", name, payload)
        ok, body = check_typed("info", resp)
        assert resp.outcome == expected_empty(name, "info", payload), payload
        if ok:
            assert (body.name, body.width, body.height, body.version) == ("tiny", W, H, 0)
            assert body.free_space_hash == TINY.free_space_hash()


@FUZZ
@given(d=empty_dict(), raw=RAW, seed=SEEDS)
def test_fuzz_status(engine, d, raw, seed):
    for payload in batch("status", packb(d) if raw is None else raw, random.Random(seed), d):
        resp = engine.handle("status", None, payload)
        ok, body = check_typed("status", resp)
        assert resp.outcome == expected_empty(None, "status", payload), payload
        if ok:
            assert [m.name for m in body.maps] == ["tiny"]


@FUZZ
@given(name=MAP_NAMES, d=st.one_of(update_dict(), update_dict().flatmap(mutate)),
       raw=RAW, current_base=st.booleans(), seed=SEEDS)
def test_fuzz_update(fresh_engine, name, d, raw, current_base, seed):
    engine = fresh_engine
    if isinstance(d, dict) and current_base:
        d["base_version"] = grid_state(engine)[0]
    for payload in batch("update", packb(d) if raw is None else raw, random.Random(seed), d):
        version, fsh, occ = grid_state(engine)
        resp = engine.handle("update", name, payload)
        ok, body = check_typed("update", resp)
        after_version, after_fsh, after_occ = grid_state(engine)
        if name != "tiny":
            assert not ok and body.code in (ANY.INVALID_REQUEST, ANY.UNKNOWN_MAP)
            expect, new = resp.outcome, None
        else:
            expect, new = reference_update(occ, version, payload)
        assert resp.outcome == expect, (payload, body)
        if ok:
            assert new is not None
            step = 0 if np.array_equal(new, occ) else 1  # a no-op keeps the version (docs/protocol.md)
            assert (body.previous_version, body.version, after_version) == (version, version + step, version + step)
            assert np.array_equal(after_occ, new), "the update changed other cells than it says"
            assert body.changed == int((occ != new).sum())
            assert body.free_space_hash == after_fsh == TINY.with_grid(new).free_space_hash()
            assert body.n_free == int((~new).sum()) and body.persisted is False
        else:
            assert (after_version, after_fsh) == (version, fsh), "a rejected update changed the map"
            assert np.array_equal(after_occ, occ)


def test_fuzz_counts():
    """Each message type got at least 10,000 payloads (when the fuzz tests above ran)."""
    ran = {k: v for k, v in COUNTS.items() if v}
    if len(ran) < len(KINDS):
        pytest.skip(f"only some fuzz tests ran: {ran}")
    assert all(v >= (PER_EXAMPLE + 1) * EXAMPLES for v in ran.values()), ran
    if "MU_FUZZ_EXAMPLES" in os.environ:
        return  # a local exploration run: the distribution checks below need the full size
    assert min(ran.values()) >= 10_000, ran
    for kind, out in OUTCOMES.items():  # the generators reach both sides of validation
        total = sum(out.values())
        assert out["OK"] >= 0.01 * total and out["INVALID_REQUEST"] >= 0.2 * total, (kind, out)
    for code in ("START_OUTSIDE_MAP", "GOAL_OUTSIDE_MAP", "START_OCCUPIED", "GOAL_OCCUPIED", "NO_VALID_PATH",
                 "STALE_VERSION", "UNKNOWN_MAP"):
        assert OUTCOMES["plan"][code] > 0, (code, OUTCOMES["plan"])
    assert OUTCOMES["update"]["STALE_VERSION"] > 0


# ------------------------------------------------------- end to end over Zenoh
E2E_EXAMPLES = 40
E2E_PER_EXAMPLE = 6


@pytest.fixture(scope="module")
def e2e(tmp_path_factory):
    """The real service (subprocess) serving the tiny map, on a Zenoh hub of its own."""
    # the suite-wide helpers live in tests/conftest.py; import that file by path (a bare
    # "from conftest import" picks whichever conftest module pytest imported last)
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("_mu_root_conftest", Path(__file__).resolve().parents[1] / "conftest.py")
    assert spec is not None and spec.loader is not None
    root_conftest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(root_conftest)
    Hub = root_conftest.Hub

    tmp = tmp_path_factory.mktemp("e2e")
    Image.fromarray(np.where(TINY.occupied, 0, 255).astype(np.uint8)).save(tmp / "tiny.png")
    (tmp / "tiny.yaml").write_text("image: tiny.png\nmode: trinary\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\n"
                                   "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n")
    hub = Hub(tmp)
    svc = hub.service([f"tiny={tmp / 'tiny.yaml'}"], "--workers", "2")
    model = {"version": 0, "occ": np.array(TINY.occupied), "sent": Counter()}
    yield hub, svc, model
    rc = svc.stop()
    hub.close()
    assert rc == 0, svc.output()


def zget(session: Any, key: str, payload: bytes | None) -> list[tuple[bool, bytes]]:
    import zenoh

    enc = zenoh.Encoding(s.MSGPACK_ENCODING)
    out = []
    for rep in session.get(key, payload=payload, encoding=enc if payload is not None else None, timeout=10):
        sample = rep.ok if rep.ok is not None else rep.err
        assert str(sample.encoding) == s.MSGPACK_ENCODING
        out.append((rep.ok is not None, sample.payload.to_bytes()))
    return out


class _Resp:
    def __init__(self, ok: bool, payload: bytes) -> None:
        self.ok, self.payload = ok, payload
        self.outcome = "OK" if ok else msgpack.unpackb(payload)["name"]


STRATEGIES = {"plan": plan_dict(), "field": field_dict(), "info": empty_dict(), "status": empty_dict(),
              "update": update_dict()}


@settings(max_examples=E2E_EXAMPLES, deadline=None, database=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(kind=st.sampled_from(KINDS), name=st.sampled_from(["tiny"] * 8 + ["nope", "*"]), data=st.data(), seed=SEEDS)
def test_e2e_sample_over_zenoh(e2e, kind, name, data, seed):
    hub, svc, model = e2e
    session = hub.session
    d = data.draw(st.one_of(STRATEGIES[kind], STRATEGIES[kind].flatmap(mutate)), label="request")
    key = s.STATUS_KEY if kind == "status" else f"mu/maps/{name}/{kind}"
    rng = random.Random(seed)
    for payload in [packb(d), *fast_mutations(rng, d, E2E_PER_EXAMPLE)]:
        model["sent"][kind] += 1
        replies = zget(session, key, payload)
        if kind == "info" and name == "*":  # the glob lists every served map, one reply each
            assert len(replies) == 1
        assert len(replies) == 1, (key, payload, replies)  # exactly one answer, every time
        ok, body = check_typed(kind, _Resp(*replies[0]))
        if kind == "update" and name == "tiny":
            expect, new = reference_update(model["occ"], model["version"], payload)
            assert (ok and "OK" or body.name) == expect, (payload, body)
            if ok:
                assert body.previous_version == model["version"]
                assert body.free_space_hash == TINY.with_grid(new).free_space_hash()
                model["version"], model["occ"] = body.version, new
        elif kind == "update" and not ok:
            pass
        elif kind == "plan" and ok:
            check_path(body, tuple(body.start), {tuple(body.goal)}, model["occ"]) if body.version == \
                model["version"] else None
    if kind == "update" and name == "tiny":
        # publications of invalid updates never change the map: published, then probed
        # with an acknowledged compare-and-set update that changes nothing
        for payload in fast_mutations(rng, d, 3):
            if reference_update(model["occ"], model["version"], payload)[0] != "OK":
                session.put("mu/maps/tiny/update", payload, encoding=__import__("zenoh").Encoding(s.MSGPACK_ENCODING))
                model["sent"]["update-put"] += 1
        cell = free_cells[0] if not model["occ"][tuple(free_cells[0])] else None
        probe = {"base_version": model["version"], **({"set_free": [cell]} if cell else
                                                       {"grid": {"height": H, "width": W,
                                                                 "data": model["occ"].astype(np.uint8).tobytes()}})}
        (ok, raw), = zget(session, "mu/maps/tiny/update", packb(probe))
        assert ok, msgpack.unpackb(raw)
        ack = msgpack.unpackb(raw)
        assert ack["previous_version"] == model["version"] and ack["changed"] == 0
        model["version"] = ack["version"]
    (ok, raw), = zget(session, "mu/maps/tiny/info", None)
    info = msgpack.unpackb(raw)
    assert (info["version"], info["free_space_hash"]) == (model["version"],
                                                          TINY.with_grid(model["occ"]).free_space_hash())


def test_e2e_sample_size(e2e):
    """A few hundred payloads went over Zenoh (when the sample above ran)."""
    sent = e2e[2]["sent"]
    if not sent:
        pytest.skip("the end-to-end sample did not run")
    assert sum(sent.values()) >= 250, sent
