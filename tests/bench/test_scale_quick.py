"""bench/scale.py runs on a small map inside the suite: the harness keeps working."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_scale_harness_on_a_small_map(tmp_path):
    out = tmp_path / "scale.md"
    out.write_text("# prose before\n\n<!-- scale.py: begin -->\nold\n<!-- scale.py: end -->\n\nprose after\n")
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "scale.py"), "--maps", "random512", "--repeat", "1",
                        "--starts", "20", "--no-load", "--out", str(out)], capture_output=True, text=True,
                       timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert text.startswith("# prose before") and text.rstrip().endswith("prose after") and "\nold\n" not in text
    row = next(ln for ln in text.splitlines() if ln.startswith("| 512² random 20%"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "209,600" and cells[3] == "double" and cells[11] == "20/20"  # ascent from every start
    assert float(cells[12]) < 1e-9  # the worst residual certificate
    ups = [ln for ln in text.splitlines() if ln.startswith("| 512² random 20% | ")]
    assert [u.split("|")[2].strip() for u in ups] == ["close 20 cells", "open 20 cells"]
    assert all(u.split("|")[3].strip() == "20" for u in ups)
