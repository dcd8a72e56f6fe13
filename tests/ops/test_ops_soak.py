"""A 60-second soak in the suite: mu-loadtest with 200 robots and concurrent updates.

The 10-minute version is ``python bench/soak.py`` (figures in bench/results/soak.md).
Here ``mu-loadtest`` drives the real service over Zenoh loopback for 60 s while the
service's RSS (``VmRSS`` of /proc/<pid>/status) is sampled: no plan may be invalid,
no error unexpected, and the RSS must stay flat once warm.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time

import msgpack

from ops_helpers import ROOT, Service, Tokens, free_port, rss_kib

SECONDS = 60


def test_soak_60s_200_robots_with_updates(tmp_path):
    import zenoh

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    hub = zenoh.open(conf)
    tokens = Tokens(hub)
    svc = Service(["--map", str(ROOT / "maps" / "cave.png"), "--listen", ep, "--state-dir", str(tmp_path / "state"),
                   "--workers", "2", "--cache-mb", "64", "--log-level", "WARNING"], tmp_path / "service.log")
    samples: list[tuple[float, int]] = []
    stop = threading.Event()

    def sample() -> None:
        t0 = time.monotonic()
        while not stop.wait(1.0):
            v = rss_kib(svc.pid)
            if v is not None:
                samples.append((time.monotonic() - t0, v))

    try:
        svc.wait_ready(tokens, 0)
        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        out = tmp_path / "loadtest.json"
        run = subprocess.run(["mu-loadtest", "--map", "cave", "--robots", "200", "--duration", str(SECONDS),
                              "--rate", "5", "--goals", "64", "--update-rate", "2", "--connect", ep,
                              "--json", str(out), "--quiet", "--wait", "30", "--timeout", "10"],
                             cwd=ROOT, capture_output=True, text=True, timeout=SECONDS + 120)
        stop.set()
        sampler.join()
        report = json.loads(out.read_text())
        assert run.returncode == 0, (run.stdout[-3000:], run.stderr[-3000:])
        assert report["invalid_plans"] == 0 and report["unverified_plans"] == 0, report["invalid_examples"]
        assert report["unexpected_errors"] == 0 and not report["worker_failures"], report["errors"]
        assert report["updates"]["hash_mismatches"] == 0 and report["updates"]["applied"] > 0
        # every request was answered, and (updates aside) answered with a plan: no host's
        # speed in it, the robots ask at their own pace
        errors = sum(report["errors"].values())
        assert report["requests"] == report["plans"] + errors and report["plans"] > 0
        assert errors <= 0.05 * report["requests"], report["errors"]
        # the service counted exactly those plans (plus the load test's warm-up, one per
        # station): no reply was lost or answered twice
        (reply,) = list(hub.get("mu/status", timeout=10))
        served = msgpack.unpackb(reply.ok.payload.to_bytes())["requests"]["plan"]
        assert report["plans"] <= served["OK"] <= report["plans"] + 64 + 8, (served, report["plans"])
        # RSS flat once warm: over the second half it grows by less than 5% of the first
        # half's peak (the process's own size, not a figure for this host)
        warm = [v for t, v in samples if t >= SECONDS / 2]
        early = [v for t, v in samples if t < SECONDS / 2]
        assert warm and early
        assert max(warm) - max(early) < 0.05 * max(early), samples
    finally:
        stop.set()
        rc = svc.stop()
        tokens.close()
        hub.close()
    assert rc == 0, svc.output()
