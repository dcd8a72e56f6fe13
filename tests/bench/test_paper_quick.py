"""bench/paper.py --quick runs inside the suite and writes every table."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "paper.py"
MAPS = ("local_minimum", "cave", "scattered")
PM = r"\d[\d.e+-]* ± \d[\d.e+-]*"  # "mean ± std"


def _table(text: str, heading: str) -> list[list[str]]:
    """Rows (cells stripped) of the first markdown table after a heading starting with `heading`."""
    lines = text.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith(heading)]
    assert starts, f"missing section {heading!r}"
    i = starts[0] + 1
    while i < len(lines) and not lines[i].startswith("|"):
        assert not lines[i].startswith("## "), f"no table under {heading!r}"
        i += 1
    rows = []
    while i < len(lines) and lines[i].startswith("|"):
        rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
        i += 1
    assert len(rows) >= 3, f"table under {heading!r} is empty"
    header, sep, body = rows[0], rows[1], rows[2:]
    assert all(set(c) <= set("-:") and c for c in sep), f"bad separator under {heading!r}"
    assert all(len(r) == len(header) for r in body), f"ragged table under {heading!r}"
    return [header, *body]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    if not all((ROOT / "maps" / f"{m}.yaml").exists() for m in MAPS):
        pytest.skip("maps/ not drawn yet")
    out = tmp_path_factory.mktemp("paper")
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, (out / "paper.md").read_text(encoding="utf-8")


def test_tables_1_to_3(quick_run):
    _, text = quick_run
    for k in (1, 2, 3):
        rows = _table(text, f"## Table {k}:")
        header, body = rows[0], rows[1:]
        assert header == ["measure", "μ-planner", "ν* θ*", "ν* θ=1e-3", "ν* θ=1e-2"]
        names = [r[0] for r in body]
        assert names[:5] == ["n_steps", "p_len", "d_min", "d_avg", "time (s)"]
        by = {r[0]: r[1:] for r in body}
        for cell in by["n_steps"]:
            assert cell.isdigit() and int(cell) > 0, cell
        for key in ("p_len", "d_min", "d_avg"):
            for cell in by[key]:
                assert float(cell) >= 0.0, cell
        for cell in by["time (s)"]:
            assert re.fullmatch(PM, cell), cell
        assert re.fullmatch(PM, by["μ field only (s)"][0])


def test_table_4(quick_run):
    _, text = quick_run
    assert "over the 2 random starts" in text
    rows = _table(text, "## Table 4:")
    header, body = rows[0], rows[1:]
    assert header[:7] == ["workspace", "ν* variant", "n", "Θ_steps", "Θ_len", "Θ_d (d_avg)", "Θ_dmin"]
    assert len(body) == 9  # 3 workspaces x 3 ν* variants
    for r in body:
        assert re.fullmatch(r"\d+/2", r[2]), r
        if r[2] != "0/2":
            for cell in r[3:8]:
                assert re.fullmatch(PM, cell), r


def test_time_ratios_and_verdict(quick_run):
    _, text = quick_run
    rows = _table(text, "## Time ratios")
    header, body = rows[0], rows[1:]
    assert "ratio ν*/μ" in header and "paper ratio" in header and "≥ paper" in header
    assert len(body) == 9
    i, p, v = header.index("ratio ν*/μ"), header.index("paper ratio"), header.index("ν* variant")
    for r in body:
        ratio, bar = float(r[i]), float(r[p].split("–")[0])  # the paper's lower ratio is the bar
        assert ratio > 0 and r[-1] in ("yes", "no")
        if abs(ratio - bar) > 0.1:  # the table rounds to 0.1: the verdict of each row follows its numbers
            assert r[-1] == ("yes" if ratio > bar else "no"), r
    star = [r for r in body if r[v] == "ν* θ*"]
    m = re.search(r"\*\*Verdict:\*\* μ-planner beats ν\* with θ\* by at least the paper's ratio on (\d) of (\d) "
                  r"workspaces", text)
    assert m and int(m.group(2)) == len(star) == 3, m
    assert int(m.group(1)) == sum(r[-1] == "yes" for r in star)  # the count the table gives
    for r in star:  # and each workspace's clause says what its row says (rounded once more)
        clause = re.search(re.escape(r[0]) + r": (\d+)× vs paper (\d+)× — (yes|NO)", text)
        assert clause, r[0]
        assert abs(int(clause.group(1)) - float(r[i])) <= 1 and abs(int(clause.group(2)) - float(r[p])) <= 1, \
            (clause.group(0), r)
        assert clause.group(3) == ("yes" if r[-1] == "yes" else "NO"), (clause.group(0), r)


def test_diagnostics_reference_and_differences(quick_run):
    _, text = quick_run
    rows = _table(text, "## ν* diagnostics")
    assert len(rows) - 1 == 9
    ref = _table(text, "## Paper reference")
    assert [r[0] for r in ref[1:]] == ["Local minimum", "Cave", "Scattered"]
    assert "## Differences from the paper" in text


def test_figures(quick_run):
    out, text = quick_run
    from PIL import Image

    for m in MAPS:
        png = out / f"paper_{m}.png"
        assert png.exists() and f"](paper_{m}.png)" in text
        with Image.open(png) as im:
            assert im.size[0] >= 400 and im.size[1] >= 400  # upscaled, readable
