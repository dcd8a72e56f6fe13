"""Synthetic warehouse occupancy grids at 5 cm cells (deterministic by seed).

A building of ``height x width`` cells: outer walls, inner walls that split it into
halls with doors (some closed), and in each hall rows of racks with aisles of
1.5-3 m, cross aisles, pillars on a structural grid, pallets in staging areas and
aisles, and small clutter (bins, sensor specks).  Every map carries two prepared
20-cell updates for the scale benchmark:

* ``pinch``: an aisle that a stray pallet has narrowed to exactly 1 m (20 cells);
  blocking those 20 cells closes the aisle;
* ``door``: a closed 1 m door (20 wall cells); freeing them opens it.

    python bench/warehouse.py --size 6711x2394 --out /tmp/building   # writes building.yaml + .pgm
    python bench/warehouse.py --size 4096 --png /tmp/wh.png             # a picture

``write_ros`` writes the ROS ``map_server`` pair (YAML + 8-bit PGM: 254 free,
0 occupied, 205 unknown outside the building's outer walls when ``margin`` > 0), as
``map_saver`` does, for the loading benchmark.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Warehouse", "warehouse", "write_ros"]

RES = 0.05  #: metres per cell


def _m(metres: float) -> int:
    return max(1, int(round(metres / RES)))


@dataclass
class Warehouse:
    """A generated map: ``occupied`` (True = blocked) and its prepared updates."""

    occupied: np.ndarray
    #: cells outside the building (unknown in a ROS map), or None
    unknown: np.ndarray | None
    #: (rows, cols) of the 20 cells that close a pinched aisle (free in ``occupied``)
    pinch: tuple[np.ndarray, np.ndarray]
    #: (rows, cols) of the 20 cells of a closed door (blocked in ``occupied``)
    door: tuple[np.ndarray, np.ndarray]
    #: a free cell next to the pinch, on the side away from the door (a goal for the updates)
    goal: tuple[int, int]
    stats: dict[str, int] = field(default_factory=dict)
    resolution: float = RES


def _line(r0: int, c0: int, n: int, vertical: bool) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(n)
    if vertical:
        return r0 + k, np.full(n, c0)
    return np.full(n, r0), c0 + k


def _splits(lo: int, hi: int, rng: np.random.Generator, size: tuple[float, float]) -> list[int]:
    """Cut positions in (lo, hi) so that the pieces are ``size`` metres apart (about)."""
    cuts, x = [], lo
    while True:
        x += _m(rng.uniform(*size))
        if x > hi - _m(size[0] * 0.6):
            return cuts
        cuts.append(x)


def warehouse(height: int, width: int, *, seed: int = 0, margin: int = 0) -> Warehouse:
    """A warehouse of ``height x width`` cells (5 cm each); see the module docstring.

    ``margin`` cells of unknown space surround the outer walls (a SLAM map's edge).
    """
    rng = np.random.default_rng(seed)
    H, W = int(height), int(width)
    if min(H, W) < 1600:
        raise ValueError(f"a warehouse needs at least 1600x1600 cells (80 m: two halls), got {H}x{W}")
    occ = np.zeros((H, W), dtype=bool)
    wall = _m(0.3)
    t0, l0, b1, r1 = margin, margin, H - margin, W - margin  # building box [t0, b1) x [l0, r1)
    unknown = None
    if margin:
        unknown = np.ones((H, W), dtype=bool)
        unknown[t0:b1, l0:r1] = False
        occ |= unknown
    occ[t0:t0 + wall, l0:r1] = occ[b1 - wall:b1, l0:r1] = True
    occ[t0:b1, l0:l0 + wall] = occ[t0:b1, r1 - wall:r1] = True
    stats = dict(halls=0, racks=0, doors=0, closed_doors=0, pallets=0, pillars=0, clutter=0)

    # halls: inner walls every 40-80 m (vertical) and 40-70 m (horizontal)
    vcuts = _splits(l0, r1, rng, (40.0, 80.0))
    hcuts = _splits(t0, b1, rng, (40.0, 70.0))
    xs = [l0 + wall] + vcuts + [r1 - wall]
    ys = [t0 + wall] + hcuts + [b1 - wall]
    doors: list[tuple[np.ndarray, np.ndarray]] = []
    closed: list[tuple[np.ndarray, np.ndarray]] = []
    iw = _m(0.2)

    def wall_with_doors(a: int, b: int, at: int, vertical: bool) -> None:
        # a wall along [a, b) at ``at`` with a 4 m forklift door and 1 m doors, one maybe closed
        if vertical:
            occ[a:b, at:at + iw] = True
        else:
            occ[at:at + iw, a:b] = True
        span = b - a
        openings = [(_m(4.0), True)] + [(_m(1.0), True)] * int(rng.integers(1, 3)) + [(_m(1.0), False)]
        room = np.arange(_m(3.0), span - _m(5.0), _m(6.0))
        if len(room) < len(openings):  # a short wall: one open door
            openings = [(_m(1.0), True)]
            room = room if len(room) else np.array([max(0, span // 2 - _m(0.5))])
        slots = np.sort(rng.choice(room, size=len(openings), replace=False))
        for (n, is_open), s in zip(openings, slots):
            cells = []
            for k in range(iw):
                cells.append(_line(a + s, at + k, n, True) if vertical else _line(at + k, a + s, n, False))
            if is_open:
                for rr, cc in cells:
                    occ[rr, cc] = False
                stats["doors"] += 1
            else:
                # a closed door: 1 m of wall, one cell thick where it will open (the rest of the
                # wall's thickness is opened now, so freeing 20 cells opens the door)
                for rr, cc in cells[1:]:
                    occ[rr, cc] = False
                closed.append(cells[0])
                stats["closed_doors"] += 1

    for x in vcuts:
        for y0, y1 in zip(ys[:-1], ys[1:]):
            wall_with_doors(y0, y1, x, True)
    for y in hcuts:
        for x0, x1 in zip(xs[:-1], xs[1:]):
            wall_with_doors(x0, x1, y, False)

    pinches: list[tuple[np.ndarray, np.ndarray, tuple[int, int]]] = []
    for y0, y1 in zip(ys[:-1], ys[1:]):
        for x0, x1 in zip(xs[:-1], xs[1:]):
            stats["halls"] += 1
            _hall(occ, rng, y0 + iw, y1, x0 + iw, x1, stats, pinches)

    # pillars: 0.4 m squares on a 12 m structural grid (skipped inside racks and doors)
    p = _m(0.4)
    step = _m(12.0)
    for y in range(t0 + step, b1 - step, step):
        for x in range(l0 + step, r1 - step, step):
            occ[y:y + p, x:x + p] = True
            stats["pillars"] += 1
    # clutter: specks (1-3 cells) of sensor noise and small bins
    n_spk = int(H * W / 4000)
    rr = rng.integers(t0 + wall, b1 - wall, n_spk)
    cc = rng.integers(l0 + wall, r1 - wall, n_spk)
    sz = rng.integers(1, 4, n_spk)
    for r, c, s in zip(rr, cc, sz):
        occ[r:r + s, c:c + s] = True
    stats["clutter"] = n_spk
    # the prepared updates are re-imposed last (pillars/specks may have landed on them)
    if not pinches or not closed:
        raise ValueError("map too small for the prepared updates (no pinched aisle or closed door)")
    pr, pc, goal = pinches[int(rng.integers(len(pinches)))]
    occ[pr, pc] = False
    occ[goal] = False
    dr, dc = closed[int(rng.integers(len(closed)))]
    occ[dr, dc] = True
    return Warehouse(occupied=occ, unknown=unknown, pinch=(pr, pc), door=(dr, dc), goal=goal, stats=stats)


def _hall(occ: np.ndarray, rng: np.random.Generator, top: int, bottom: int, left: int, right: int,
          stats: dict[str, int], pinches: list) -> None:
    """Racks, aisles, cross aisles and pallets inside one hall [top, bottom) x [left, right)."""
    keep = _m(3.0)  # perimeter aisle along the hall's walls
    stage = _m(rng.uniform(6.0, 10.0))  # a staging area (pallets) on one side
    vertical = bool(rng.random() < 0.4)  # racks run along columns instead of rows
    if vertical:  # work in a transposed view: racks always run along axis 1
        sub = occ[top:bottom, left:right].T
    else:
        sub = occ[top:bottom, left:right]
    h, w = sub.shape
    if h < 3 * keep or w < 3 * keep + stage:
        return
    r = keep
    c_lo, c_hi = keep + stage, w - keep
    # cross aisles every 15-30 m along the racks, 3-4 m wide
    cross = []
    c = c_lo
    while True:
        c += _m(rng.uniform(15.0, 30.0))
        if c >= c_hi - _m(6.0):
            break
        cross.append((c, c + _m(rng.uniform(3.0, 4.0))))
        c = cross[-1][1]
    segments = []
    a = c_lo
    for x0, x1 in cross:
        segments.append((a, x0))
        a = x1
    segments.append((a, c_hi))
    pending = None  # a pinch waits for the rack row below it, which closes it
    while True:
        depth = _m(rng.choice([1.1, 2.2]))  # single or back-to-back racks
        if r + depth > h - keep:
            break
        for a, b in segments:
            if b - a > _m(2.0):
                sub[r:r + depth, a:b] = True
                stats["racks"] += 1
        if pending is not None:
            pinches.append(pending)
            pending = None
        r += depth
        aisle = _m(rng.uniform(1.5, 3.0))
        if r + aisle > h - keep:
            break
        # sometimes a stray pallet narrows this aisle to exactly 1 m: a pinch
        if aisle > _m(1.6) and (rng.random() < 0.25 or not pinches):
            a, b = segments[int(rng.integers(len(segments)))]
            if b - a > _m(4.0):
                pw = _m(1.2)
                pc = int(rng.integers(a + _m(1.0), b - pw - _m(1.0)))
                narrow = aisle - _m(1.0)
                sub[r:r + narrow, pc:pc + pw] = True  # the pallet, against the rack above
                cells_r = np.arange(r + narrow, r + aisle)
                cells_c = np.full(len(cells_r), pc + pw // 2)
                goal_local = (r + aisle // 2, min(pc + pw + _m(1.0), b - 1))
                pending = _to_global(cells_r, cells_c, goal_local, vertical, top, left)
                stats["pallets"] += 1
        r += aisle
    # staging area: pallets (0.8 x 1.2 m) in rows with gaps
    pr, ph, pw = keep, _m(1.2), _m(0.8)
    while pr + ph < h - keep:
        pc = keep
        while pc + pw < keep + stage - _m(1.0):
            if rng.random() < 0.6:
                sub[pr:pr + ph, pc:pc + pw] = True
                stats["pallets"] += 1
            pc += pw + _m(rng.uniform(0.3, 1.5))
        pr += ph + _m(rng.uniform(1.2, 2.5))


def _to_global(rows: np.ndarray, cols: np.ndarray, goal: tuple[int, int], vertical: bool, top: int,
               left: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    if vertical:
        return top + cols, left + rows, (top + goal[1], left + goal[0])
    return top + rows, left + cols, (top + goal[0], left + goal[1])


def write_ros(path_stem: str | Path, occupied: np.ndarray, *, unknown: np.ndarray | None = None,
              resolution: float = RES, origin: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Path:
    """Write ``{stem}.pgm`` and ``{stem}.yaml`` (ROS map_server, trinary); returns the YAML path."""
    from PIL import Image

    stem = Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    px = np.where(occupied, np.uint8(0), np.uint8(254))
    if unknown is not None:
        px[unknown] = 205
    Image.fromarray(px, mode="L").save(stem.with_suffix(".pgm"))
    yaml = stem.with_suffix(".yaml")
    yaml.write_text(f"image: {stem.name}.pgm\nmode: trinary\nresolution: {resolution}\n"
                    f"origin: [{origin[0]}, {origin[1]}, {origin[2]}]\nnegate: 0\n"
                    f"occupied_thresh: 0.65\nfree_thresh: 0.25\n")
    return yaml


def _size(text: str) -> tuple[int, int]:
    """``N`` (square) or ``WxH`` (width x height, as ROS users say 6711x2394) -> (height, width)."""
    if "x" in text:
        w, h = (int(v) for v in text.lower().split("x"))
        return h, w
    return int(text), int(text)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=_size, default=(4096, 4096), help="N or WIDTHxHEIGHT cells (default 4096)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--margin", type=int, default=0, help="cells of unknown space around the building")
    ap.add_argument("--out", type=Path, help="write OUT.yaml + OUT.pgm (ROS map_server)")
    ap.add_argument("--png", type=Path, help="write a PNG picture (black = occupied)")
    args = ap.parse_args()
    h, w = args.size
    wh = warehouse(h, w, seed=args.seed, margin=args.margin)
    free = int((~wh.occupied).sum())
    print(f"{w}x{h} cells ({w * RES:.0f} x {h * RES:.0f} m), {free} free ({100 * free / wh.occupied.size:.0f}%), "
          + ", ".join(f"{k} {v}" for k, v in wh.stats.items()))
    if args.out:
        print(f"wrote {write_ros(args.out, wh.occupied, unknown=wh.unknown)}")
    if args.png:
        from PIL import Image

        Image.fromarray(np.where(wh.occupied, 0, 255).astype(np.uint8)).save(args.png)
        print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
