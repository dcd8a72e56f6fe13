"""The offline tool: python -m mu_service.planner MAP --start --goal [--png] [--json]."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from mu_service.planner import GridMap, Planner

ROOT = Path(__file__).resolve().parents[2]
CAVE = ROOT / "maps" / "cave.png"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mu_service.planner", *args],
                          capture_output=True, text=True, timeout=120)


def test_json_plan_matches_core_and_png_is_drawn(tmp_path):
    grid = GridMap.load(CAVE)
    free = np.argwhere(grid.free)
    start, goal = tuple(map(int, free[0])), tuple(map(int, free[-1]))
    png = tmp_path / "plan.png"
    res = run(str(CAVE), "--start", f"{start[0]},{start[1]}", "--goal", f"{goal[0]},{goal[1]}",
              "--json", "--png", str(png))
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    plan = Planner(grid).plan(start, goal)
    assert [tuple(c) for c in out["cells"]] == plan.cells
    assert out["n_steps"] == plan.n_steps
    assert out["d_min"] == plan.d_min
    im = Image.open(png)
    h, w = grid.shape
    assert im.size[0] % w == 0 and im.size[0] // w == im.size[1] // h >= 2
    px = np.asarray(im.convert("RGB"))
    s = im.size[0] // w
    # start is drawn green, goal red, obstacles black
    r, c = start
    assert px[r * s + s // 2, c * s + s // 2][1] > 150
    r, c = goal
    assert px[r * s + s // 2, c * s + s // 2][0] > 200
    br, bc = map(int, np.argwhere(grid.occupied)[0])
    assert tuple(px[br * s + s // 2, bc * s + s // 2]) == (0, 0, 0)


def test_human_output_and_error_code():
    grid = GridMap.load(CAVE)
    br, bc = map(int, np.argwhere(grid.occupied)[0])
    fr, fc = map(int, np.argwhere(grid.free)[0])
    res = run(str(CAVE), "--start", f"{fr},{fc}", "--goal", f"{br},{bc}")
    assert res.returncode == 3
    assert "GOAL_OCCUPIED" in res.stderr
    res = run(str(CAVE))
    assert res.returncode == 0
    assert "steps" in res.stdout and "path:" in res.stdout


def test_bad_map_file(tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    res = run(str(bad))
    assert res.returncode == 2
    assert "broken.png" in res.stderr
