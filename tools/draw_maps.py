#!/usr/bin/env python3
"""Draw the example maps in ``maps/`` (deterministically).

    python tools/draw_maps.py            # (re)write maps/*.png, maps/*.yaml, maps/README.md
    python tools/draw_maps.py --check    # exit 1 if the files on disk differ from a fresh drawing
    python tools/draw_maps.py --out DIR  # write somewhere else

Three small workspaces in the spirit of Figure 4 of the mu-planner paper
(Carvalho Filho et al.): paths of roughly 20-80 steps, grids small enough
(<= 64x64) that a slow baseline that solves over every cell finishes quickly.

* ``local_minimum``: an open room with a U-shaped cup.  The goal sits inside
  the cup, the cup's closed back faces the start and its mouth opens away
  from it, so a plain attractive/repulsive potential field stalls against the
  back wall; the real path goes round an arm and enters through the mouth.
* ``cave``: irregular rounded chambers joined by narrow (2-3 cell) passages.
* ``scattered``: many small blobs and rectangles in an open field.

All randomness comes from ``random.Random(seed).random()`` (whose sequence
Python guarantees across versions), so the maps do not depend on the numpy
version.  The script asserts that the free space of every map is one
connected component (8- and 4-connectivity) and that start and goal are free,
and it computes the shortest 8-connected path between them (no corner
cutting) for ``maps/README.md``.
"""

from __future__ import annotations

import argparse
import heapq
import math
import random
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

REPO = Path(__file__).resolve().parent.parent
RESOLUTION = 0.05


@dataclass(frozen=True)
class MapSpec:
    name: str
    occupied: np.ndarray  # (H, W) bool, True = blocked
    start: tuple[int, int]  # (row, col)
    goal: tuple[int, int]
    description: str


# ----------------------------------------------------------------- drawing
def _disc_mask(shape: tuple[int, int], cy: float, cx: float, radius_fn) -> np.ndarray:
    """Cells whose centre lies within ``radius_fn(angle)`` of (cy, cx)."""
    rr, cc = np.mgrid[0 : shape[0], 0 : shape[1]]
    dy = rr - cy
    dx = cc - cx
    dist = np.hypot(dy, dx)
    ang = np.arctan2(dy, dx)
    return dist <= radius_fn(ang)


def _segment_mask(shape, p0, p1, half_width: float) -> np.ndarray:
    """Cells whose centre is within ``half_width`` of the segment p0-p1 ((row, col) points)."""
    rr, cc = np.mgrid[0 : shape[0], 0 : shape[1]]
    (r0, c0), (r1, c1) = p0, p1
    vr, vc = r1 - r0, c1 - c0
    L2 = vr * vr + vc * vc
    t = np.clip(((rr - r0) * vr + (cc - c0) * vc) / L2, 0.0, 1.0)
    d = np.hypot(rr - (r0 + t * vr), cc - (c0 + t * vc))
    return d <= half_width


def draw_local_minimum() -> MapSpec:
    h, w = 48, 48
    occ = np.zeros((h, w), dtype=bool)
    top, bottom = 13, 34  # rows of the outer faces of the two arms
    back, tip = 19, 36  # columns of the back wall's outer face and the arms' tips
    occ[top : bottom + 1, back : back + 2] = True  # back wall (2 thick), faces the start
    occ[top : top + 2, back : tip + 1] = True  # upper arm
    occ[bottom - 1 : bottom + 1, back : tip + 1] = True  # lower arm
    return MapSpec(
        name="local_minimum",
        occupied=occ,
        start=(24, 5),
        goal=(24, 27),
        description=(
            "Open room with a U-shaped cup (walls 2 cells thick).  The goal is inside "
            "the cup; the cup's closed back faces the start and its mouth opens to the "
            "right, away from the start, so the straight line from start to goal runs "
            "into the back wall - the classic local minimum of a potential field."
        ),
    )


def draw_cave() -> MapSpec:
    h, w = 56, 64
    rnd = random.Random(20240531)
    free = np.zeros((h, w), dtype=bool)
    # chamber centres (row, col) and mean radius; jittered a little
    chambers = [
        (11, 11, 7.0),
        (12, 33, 6.0),
        (10, 53, 6.5),
        (30, 22, 7.5),
        (29, 46, 6.5),
        (45, 10, 6.0),
        (45, 33, 6.5),
        (44, 54, 5.5),
    ]
    centres = []
    for cy, cx, r0 in chambers:
        cy += (rnd.random() - 0.5) * 2.0
        cx += (rnd.random() - 0.5) * 2.0
        phases = [rnd.random() * 2 * math.pi for _ in range(3)]
        amps = [0.10 + 0.08 * rnd.random(), 0.06 + 0.06 * rnd.random(), 0.04 * rnd.random()]

        def radius(a, r0=r0, phases=phases, amps=amps):
            return r0 * (
                1.0
                + amps[0] * np.sin(2 * a + phases[0])
                + amps[1] * np.sin(3 * a + phases[1])
                + amps[2] * np.sin(5 * a + phases[2])
            )

        free |= _disc_mask((h, w), cy, cx, radius)
        centres.append((cy, cx))
    # passages: a spanning tree plus one loop; each a slightly bent, 2-3 cell wide tunnel
    edges = [(0, 1), (1, 2), (0, 3), (3, 4), (2, 4), (3, 5), (3, 6), (6, 7), (4, 7)]
    for i, j in edges:
        (r0, c0), (r1, c1) = centres[i], centres[j]
        mr, mc = (r0 + r1) / 2.0, (c0 + c1) / 2.0
        # bend the tunnel sideways by up to 3 cells at its middle
        nr, nc = -(c1 - c0), (r1 - r0)
        n = math.hypot(nr, nc)
        off = (rnd.random() - 0.5) * 6.0
        mid = (mr + off * nr / n, mc + off * nc / n)
        free |= _segment_mask((h, w), (r0, c0), mid, 1.1)
        free |= _segment_mask((h, w), mid, (r1, c1), 1.1)
    # a couple of rock pillars inside the big chambers
    for cy, cx, rad in ((30.0, 21.0, 1.6), (11.0, 10.0, 1.5)):
        free &= ~_disc_mask((h, w), cy, cx, lambda a, rad=rad: rad + 0 * a)
    # keep a one-cell rock frame
    free[0, :] = free[-1, :] = False
    free[:, 0] = free[:, -1] = False
    return MapSpec(
        name="cave",
        occupied=~free,
        start=(45, 10),
        goal=(10, 53),
        description=(
            "Cave: eight irregular rounded chambers joined by bent tunnels 2-3 cells "
            "wide (a spanning tree plus two loops), two small rock pillars."
        ),
    )


def draw_scattered() -> MapSpec:
    h, w = 50, 60
    rnd = random.Random(1729)
    occ = np.zeros((h, w), dtype=bool)
    keep_clear = np.zeros((h, w), dtype=bool)  # obstacles plus a 2-cell margin
    start, goal = (25, 4), (24, 55)
    for r, c in (start, goal):
        keep_clear[max(r - 3, 0) : r + 4, max(c - 3, 0) : c + 4] = True
    placed = 0
    attempts = 0
    while placed < 42 and attempts < 5000:
        attempts += 1
        cy = 2 + rnd.random() * (h - 4)
        cx = 2 + rnd.random() * (w - 4)
        if rnd.random() < 0.5:  # rectangle 2-5 x 2-5
            hh = 2 + int(rnd.random() * 4)
            ww = 2 + int(rnd.random() * 4)
            r0, c0 = int(cy - hh / 2), int(cx - ww / 2)
            shape = np.zeros((h, w), dtype=bool)
            shape[max(r0, 0) : max(r0 + hh, 0), max(c0, 0) : max(c0 + ww, 0)] = True
        else:  # rounded blob, radius 1.3-2.8
            r0 = 1.3 + 1.5 * rnd.random()
            ph = rnd.random() * 2 * math.pi
            shape = _disc_mask(
                (h, w), cy, cx, lambda a, r0=r0, ph=ph: r0 * (1.0 + 0.2 * np.sin(3 * a + ph))
            )
        if not shape.any() or (shape & keep_clear).any():
            continue
        occ |= shape
        keep_clear |= ndimage.binary_dilation(shape, iterations=2)
        placed += 1
    return MapSpec(
        name="scattered",
        occupied=occ,
        start=start,
        goal=goal,
        description=(
            f"Open field with {placed} small scattered obstacles (rectangles 2-5 cells, "
            "rounded blobs of radius 1.3-2.8), at least 2 free cells apart."
        ),
    )


# ----------------------------------------------------------------- checks
def _check_connected(spec: MapSpec) -> None:
    free = ~spec.occupied
    for name, structure in (("8", np.ones((3, 3), bool)), ("4", None)):
        labels, n = ndimage.label(free, structure=structure)
        assert n == 1, f"{spec.name}: free space has {n} {name}-connected components"
    for what, (r, c) in (("start", spec.start), ("goal", spec.goal)):
        assert free[r, c], f"{spec.name}: {what} {(r, c)} is blocked"


def shortest_path(occupied: np.ndarray, start, goal) -> tuple[int, float]:
    """(steps, octile length) of the shortest 8-connected path, no corner cutting.

    Dijkstra on octile cost; steps = number of moves of that path.
    """
    h, w = occupied.shape
    free = ~occupied
    dist = {start: 0.0}
    steps = {start: 0}
    heap = [(0.0, 0, start)]
    moves = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if dr or dc]
    while heap:
        d, s, (r, c) = heapq.heappop(heap)
        if (r, c) == goal:
            return s, d
        if d > dist[(r, c)] + 1e-12:
            continue
        for dr, dc in moves:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < h and 0 <= nc < w) or not free[nr, nc]:
                continue
            if dr and dc and not (free[r + dr, c] and free[r, c + dc]):
                continue
            nd = d + (math.sqrt(2.0) if dr and dc else 1.0)
            if nd < dist.get((nr, nc), math.inf) - 1e-12:
                dist[(nr, nc)] = nd
                steps[(nr, nc)] = s + 1
                heapq.heappush(heap, (nd, s + 1, (nr, nc)))
    raise AssertionError("goal unreachable")


# ----------------------------------------------------------------- output
def all_maps() -> list[MapSpec]:
    specs = [draw_local_minimum(), draw_cave(), draw_scattered()]
    for spec in specs:
        _check_connected(spec)
    return specs


def yaml_text(spec: MapSpec) -> str:
    return (
        f"image: {spec.name}.png\n"
        "mode: trinary\n"
        f"resolution: {RESOLUTION}\n"
        "origin: [0.0, 0.0, 0.0]\n"
        "negate: 0\n"
        "occupied_thresh: 0.65\n"
        "free_thresh: 0.25\n"
    )


def readme_text(specs: list[MapSpec]) -> str:
    lines = [
        "# Example maps",
        "",
        "Small workspaces in the spirit of Figure 4 of the mu-planner paper (Carvalho",
        "Filho et al.).  Each map is an 8-bit greyscale PNG (black = occupied,",
        "white = free) with a ROS `map_server` YAML beside it (`mode: trinary`,",
        f"`resolution: {RESOLUTION}` m/cell, `origin: [0, 0, 0]`, `negate: 0`, thresholds",
        "0.65 / 0.25).  Load either file with `GridMap.load`.",
        "",
        "Cells are `(row, col)`, row 0 = top row of the image.  The map border counts",
        "as boundary, so free cells may touch it.  The free space of every map is one",
        "connected component (checked with `scipy.ndimage.label`, 8- and 4-connectivity).",
        "",
        "| map | size H×W | free cells | start (r, c) | goal (r, c) | shortest path: steps / octile length |",
        "|---|---|---|---|---|---|",
    ]
    for spec in specs:
        h, w = spec.occupied.shape
        steps, length = shortest_path(spec.occupied, spec.start, spec.goal)
        n_free = int((~spec.occupied).sum())
        lines.append(
            f"| `{spec.name}.png` | {h}×{w} | {n_free} | {spec.start} | {spec.goal} "
            f"| {steps} / {length:.2f} |"
        )
    lines += [
        "",
        "Shortest path: 8-connected moves without corner cutting (a diagonal move needs",
        "both orthogonal neighbours free), octile cost (1 straight, √2 diagonal); `steps`",
        "is the number of moves of that path.",
        "",
    ]
    for spec in specs:
        lines += [f"- **{spec.name}**: {spec.description}"]
    lines += [
        "",
        "## Regenerate",
        "",
        "```",
        "python tools/draw_maps.py           # rewrites maps/*.png, maps/*.yaml, maps/README.md",
        "python tools/draw_maps.py --check   # exit 1 if the committed files differ",
        "```",
        "",
        "The drawing is deterministic (seeded `random.Random`, no numpy RNG).",
        "",
    ]
    return "\n".join(lines)


def png_pixels(spec: MapSpec) -> np.ndarray:
    return np.where(spec.occupied, 0, 255).astype(np.uint8)


def write(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    specs = all_maps()
    for spec in specs:
        Image.fromarray(png_pixels(spec)).save(out / f"{spec.name}.png", format="PNG", optimize=True)
        (out / f"{spec.name}.yaml").write_text(yaml_text(spec), encoding="utf-8")
    (out / "README.md").write_text(readme_text(specs), encoding="utf-8")


def check(out: Path) -> list[str]:
    """Differences between a fresh drawing and the files in ``out`` (empty = same)."""
    problems = []
    specs = all_maps()
    for spec in specs:
        png = out / f"{spec.name}.png"
        if not png.exists():
            problems.append(f"{png}: missing")
        else:
            with Image.open(png) as img:
                on_disk = np.asarray(img.convert("L"))
            if on_disk.shape != spec.occupied.shape or not np.array_equal(on_disk, png_pixels(spec)):
                problems.append(f"{png}: pixels differ from a fresh drawing")
        yml = out / f"{spec.name}.yaml"
        if not yml.exists() or yml.read_text(encoding="utf-8") != yaml_text(spec):
            problems.append(f"{yml}: missing or different")
    readme = out / "README.md"
    if not readme.exists() or readme.read_text(encoding="utf-8") != readme_text(specs):
        problems.append(f"{readme}: missing or different")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "maps", help="output folder (default: maps/)")
    ap.add_argument("--check", action="store_true", help="compare instead of writing")
    args = ap.parse_args(argv)
    if args.check:
        problems = check(args.out)
        for p in problems:
            print(p, file=sys.stderr)
        return 1 if problems else 0
    write(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
