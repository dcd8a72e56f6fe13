"""mu-loadtest's pipelined updater (``--update-pipeline``), against a real service.

With the service's default, an update's acknowledgement waits for its factorization;
a pipelined writer keeps several compare-and-set updates in flight, each on the version
the ones before it make.  Every one must be applied in order (no STALE_VERSION, no
tracking lost), the versions' grids the load test rebuilds must be the service's (no
hash mismatch), and every plan valid in the version it states.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from client_helpers import CAVE_PNG, ROOT, Service, ready


@pytest.fixture
def service(tmp_path):
    svc = Service(tmp_path, [str(CAVE_PNG)])
    ready(svc).close()
    yield svc
    svc.stop()


def test_pipelined_updates_are_applied_in_order_and_every_plan_is_valid(service, tmp_path):
    out = tmp_path / "lt.json"
    run = subprocess.run([sys.executable, "-m", "mu_client.loadtest", "--map", "cave", "--robots", "8",
                          "--duration", "4", "--rate", "5", "--update-rate", "16", "--update-pipeline", "4",
                          "--connect", service.endpoint, "--json", str(out), "--quiet", "--timeout", "10"],
                         cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert out.exists(), (run.stdout[-2000:], run.stderr[-2000:])
    rep = json.loads(out.read_text())
    assert run.returncode == 0, (rep.get("updates"), run.stderr[-2000:])
    upd = rep["updates"]
    assert upd["pipeline"] == 4 and upd["tracking_lost"] is None and upd["failed"] == {}
    assert upd["applied"] > 0 and upd["hash_mismatches"] == 0
    assert rep["invalid_plans"] == 0 and rep["unverified_plans"] == 0 and rep["unexpected_errors"] == 0
    with service.client() as c:
        info = c.map_info("cave")
    # the load test frees what it placed at the end: every applied update is a version
    assert info.version >= upd["applied"]


def test_the_pipeline_depth_is_validated():
    from mu_client.loadtest import parse_args

    with pytest.raises(SystemExit):
        parse_args(["--map", "cave", "--update-pipeline", "0"])
    assert parse_args(["--map", "cave"]).update_pipeline == 1


def test_the_workers_switch_interval_is_validated_and_named(capsys):
    from mu_client.loadtest import parse_args

    assert parse_args(["--map", "cave"]).switch_interval_ms == 0.5
    assert parse_args(["--map", "cave", "--switch-interval-ms", "5"]).switch_interval_ms == 5.0
    for bad in ("0", "-1", "1000", "nan"):
        with pytest.raises(SystemExit):
            parse_args(["--map", "cave", "--switch-interval-ms", bad])
        assert "--switch-interval-ms must be within 0.01..100" in capsys.readouterr().err
