"""mu-loadtest's ``--obstacles routes``: obstacles on and beside fixed routes robots drive.

The default (``sensed``) places obstacles by the paths robots received lately, so which
obstacles a run gets depends on timing, and two runs of one checkout cut different
numbers of paths.  With ``routes`` the obstacles follow from the seed and the map alone:
two runs against two fresh services place the same ones, in the same order, and they
lie on or beside the routes (never the random fallback).
"""

from __future__ import annotations

import json
import subprocess
import sys

from client_helpers import CAVE_PNG, ROOT, Service, ready


def _run(tmp_path, name: str, obstacles: str) -> dict:
    svc = Service(tmp_path / name, [str(CAVE_PNG)])
    try:
        ready(svc).close()
        out = tmp_path / f"{name}.json"
        run = subprocess.run([sys.executable, "-m", "mu_client.loadtest", "--map", "cave", "--robots", "2",
                              "--processes", "1", "--duration", "1.5", "--rate", "5", "--update-rate", "8", "--seed", "3",
                              "--obstacles", obstacles, "--connect", svc.endpoint, "--json", str(out), "--quiet",
                              "--timeout", "10"], cwd=ROOT, capture_output=True, text=True, timeout=240)
        assert out.exists(), (run.stdout[-2000:], run.stderr[-2000:])
        rep = json.loads(out.read_text())
        assert run.returncode == 0, (rep.get("updates"), run.stderr[-2000:])
        return rep
    finally:
        svc.stop()


def test_routes_place_the_same_obstacles_in_every_run(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, b = _run(tmp_path, "a", "routes"), _run(tmp_path, "b", "routes")
    for rep in (a, b):
        upd = rep["updates"]
        assert upd["obstacles"] == "routes" and upd["placed"]["random"] == 0
        assert upd["placed"]["cut"] + upd["placed"]["near"] >= 3
        assert rep["invalid_plans"] == 0 and rep["unexpected_errors"] == 0
    pa, pb = a["updates"]["first_placed"], b["updates"]["first_placed"]
    n = min(len(pa), len(pb))
    assert n >= 3 and pa[:n] == pb[:n]


def test_the_obstacle_mode_is_validated():
    from mu_client.loadtest import parse_args

    assert parse_args(["--map", "cave"]).obstacles == "sensed"
    assert parse_args(["--map", "cave", "--obstacles", "routes"]).obstacles == "routes"
    try:
        parse_args(["--map", "cave", "--obstacles", "anywhere"])
    except SystemExit:
        pass
    else:
        raise AssertionError("an unknown --obstacles mode was accepted")
