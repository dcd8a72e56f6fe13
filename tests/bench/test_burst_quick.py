"""bench/burst.py runs on a small map inside the suite: the harness keeps working."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_burst_harness_side_by_side_on_a_small_map(tmp_path):
    out = tmp_path / "burst.md"
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "burst.py"), "--map", str(ROOT / "maps" / "cave.png"),
                        "--seeds", "1-1", "--rounds", "1", "--against", str(ROOT), "--out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in out.read_text().splitlines() if ln.startswith("| this") or ln.startswith("| against")]
    assert [row.split("|")[1].split("(")[0].strip() for row in rows] == ["this", "against", "this, without refresh"]
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert len(cells) == 6 and int(cells[1]) == 1 and float(cells[2]) >= 1  # one run, at least one cut plan
        assert all(float(c.split()[0]) > 0 for c in cells[3:])  # p50, p90, max
