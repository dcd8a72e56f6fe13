"""bench/path_quality.py runs inside the suite (a quick run, without ../shared)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "path_quality.py"


def test_quick_run_writes_the_warehouse_and_smooth_tables(tmp_path):
    out = tmp_path / "pq.md"
    r = subprocess.run([sys.executable, str(SCRIPT), "--skip-movingai", "--pairs", "3", "--starts", "2",
                        "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert "## 2. Warehouse" in text and "## 3. Discrete vs smooth" in text
    assert re.search(r"load average \(1, 5, 15 min\) before: [\d.]+ [\d.]+ [\d.]+", text)
    ratios = [float(x) for x in re.findall(r"costs / binary = \*\*([\d.]+)\*\*", text)]
    assert len(ratios) == 2 and all(0 < x < 1 for x in ratios)  # costs always lower the cost met
    assert text.count("| binary |") == 2 and text.count("| costs |") == 2


def test_scen_reading_and_families(tmp_path):
    import importlib.util

    # loaded from its file: bench/ is not put on sys.path (its modules' names, e.g.
    # service.py, would shadow others for the rest of the session)
    spec = importlib.util.spec_from_file_location("bench_path_quality", SCRIPT)
    assert spec is not None and spec.loader is not None
    pq = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pq)

    scen = tmp_path / "x.map.scen"
    scen.write_text("version 1\n" + "".join(
        f"{k}\tmaps/a/x.map\t10\t8\t{k}\t1\t2\t{k}\t{1.5 + k}\n" for k in range(10)))
    name, rows = pq.read_scen(scen, 4)
    assert name == "x.map" and len(rows) == 4
    assert rows[0] == ((1, 0), (0, 2), 1.5) and rows[-1] == ((1, 9), (9, 2), 10.5)  # (row, col): y then x
    assert [pq.family(n) for n in ("maze512-1-0.map", "16room_000.map", "Berlin_0_256.map", "den312d.map",
                                   "random-32-32-20.map", "warehouse-10-20-10-2-1.map")] == \
        ["maze", "rooms", "street", "game", "random", "warehouse"]
