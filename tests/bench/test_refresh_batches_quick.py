"""bench/refresh_batches.py runs on a small map inside the suite: the harness keeps working."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_refresh_batches_harness_side_by_side_on_a_small_map(tmp_path):
    out = tmp_path / "refresh.md"
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "refresh_batches.py"), "--map",
                        str(ROOT / "maps" / "cave.png"), "--sizes", "56", "--against", str(ROOT), "--out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in out.read_text().splitlines() if ln.startswith("| 56x56")]
    assert [row.split("|")[2].split("(")[0].strip() for row in rows] == ["this", "against"]
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert len(cells) == 6 and all(float(v) > 0 for v in cells[2:])
