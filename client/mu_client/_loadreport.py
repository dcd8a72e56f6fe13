"""The report of ``mu-loadtest`` (:mod:`mu_client.loadtest`): percentiles, the
service's figures from ``mu/status`` before and after a run, and the table."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._sync import PlannerClient
from .errors import MuError

__all__ = ["percentiles", "map_status", "service_report", "format_table"]


def percentiles(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50": 0.0, "p95": 0.0, "p99": 0.0, "max": 0.0, "mean": 0.0}
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(values.max()),
            "mean": float(values.mean())}


def map_status(client: PlannerClient, name: str) -> dict[str, Any] | None:
    """The service's status (as plain data) with ``map`` = the entry of map ``name``;
    None when the status cannot be read (e.g. forbidden by the deployment's ACL)."""
    try:
        st = client.status()
    except MuError:
        return None
    doc = st.model_dump(mode="python")
    doc["map"] = next((m for m in doc["maps"] if m["name"] == name), {})
    return doc


def service_report(s0: dict[str, Any] | None, s1: dict[str, Any] | None, elapsed: float) -> dict[str, Any] | None:
    """What the service did during the run, from its status before and after."""
    if s0 is None or s1 is None or elapsed <= 0:
        return None
    computed = s1["cache"]["computed"] - s0["cache"]["computed"]
    m0, m1 = s0["map"], s1["map"]
    out: dict[str, Any] = {
        "fields_computed": computed, "fields_per_s": computed / elapsed,
        "updates_applied": m1.get("updates_applied", 0) - m0.get("updates_applied", 0),
        "refactor": None, "staleness_ms": None, "refreshed": None,
    }
    f0, f1 = s0.get("freshness"), s1.get("freshness")
    # (a service without ``freshness`` predates these counts: its zeros are defaults)
    if f1 is not None and "refactorizations" in m1 and m0.get("refactorizations") is not None:
        n = m1["refactorizations"] - m0["refactorizations"]
        absorbed = m1["versions_absorbed"] - m0["versions_absorbed"]
        out["refactor"] = {"count": n, "versions": absorbed, "absorbed_mean": absorbed / n if n else 0.0,
                           "absorbed_max": m1["absorbed_max"]}
    if f0 is not None and f1 is not None:
        # the service's window of its most recent 8192 plans (most of a run at 500/s)
        out["staleness_ms"] = dict(f1["ms_behind"])
        out["refreshed"] = f1["refreshed"] - f0["refreshed"]
        out["stale_plans"] = f1["stale_plans"] - f0["stale_plans"]
        out["lazy_plans"] = f1.get("lazy_plans", 0) - f0.get("lazy_plans", 0)
        out["urgent_refreshed"] = f1["urgent_refreshed"] - f0["urgent_refreshed"]
        out["refresh_cpu_s"] = f1["cpu_seconds"] - f0["cpu_seconds"]
        # the same fields of the same code: a higher figure is a slower machine
        out["refresh_ms_per_field"] = out["refresh_cpu_s"] * 1e3 / out["refreshed"] if out["refreshed"] else None
    return out


def format_table(rep: dict[str, Any]) -> str:
    lat, svc = rep["latency_ms"], rep["service_latency_ms"]
    rows = [
        ("map", f"{rep['map']} ({rep['map_shape'][0]}x{rep['map_shape'][1]})"),
        ("robots / processes", f"{rep['robots']} / {rep['processes']} (GIL switch interval "
                               f"{', '.join(f'{v:g}' for v in rep.get('switch_interval_ms', []))} ms)"),
        ("rate per robot", f"{rep['rate_hz']:g} Hz" if rep["rate_hz"] else "as fast as possible"),
        ("goal stations", str(rep["goals"])),
        ("corner rule", str(rep["corners"])),
        ("updates", f"{rep['update_rate_hz']:g} Hz, {rep['updates']['applied']} applied"
         if rep["updates"] else "none"),
        ("duration", f"{rep['duration_s']:.1f} s"),
        ("requests", f"{rep['requests']:,}"),
        ("plans", f"{rep['plans']:,} ({rep['cache_hit_rate']:.1%} cache hits)"),
        ("throughput", f"{rep['throughput']:,.0f} plans/s" + (
            f" of {rep['offered_per_s']:,.0f} offered ({rep['served_fraction']:.1%})" if rep["offered_per_s"] else "")),
        ("latency p50 / p95 / p99 / max", f"{lat['p50']:.2f} / {lat['p95']:.2f} / {lat['p99']:.2f} / "
                                          f"{lat['max']:.2f} ms"),
        ("service time p50 / p99", f"{svc['p50']:.2f} / {svc['p99']:.2f} ms"),
        ("at the reply callback p50 / p99", f"{rep['wire_latency_ms']['p50']:.2f} / "
                                            f"{rep['wire_latency_ms']['p99']:.2f} ms"),
        ("errors", ", ".join(f"{k} {v}" for k, v in rep["errors"].items()) or "none"),
        ("unexpected errors", str(rep["unexpected_errors"])),
        ("invalid plans", str(rep["invalid_plans"]) + (
            f" ({rep['older_than_acknowledged']} older than an acknowledged version)"
            if rep["older_than_acknowledged"] else "")),
        ("unverified plans", str(rep["unverified_plans"])),
        ("versions", f"{rep['versions']['first']} .. {rep['versions']['last_checked']}"),
    ]
    if rep["updates"]:
        pl = rep["updates"]["placed"]
        rows.insert(5, ("obstacles placed", f"{pl['cut']} on a robot's path, {pl['near']} beside one, "
                                            f"{pl['random']} at random"))
    fb = rep["field_versions_behind"]
    if fb is not None:
        rows.append(("field versions behind p50 / p99 / max", f"{fb['p50']:g} / {fb['p99']:g} / {fb['max']:g} "
                                                              f"({fb['stale_share']:.1%} of plans on an older field)"))
    sv = rep["service"]
    if sv is not None:
        rows.append(("fields computed", f"{sv['fields_computed']:,} ({sv['fields_per_s']:.1f}/s)"
                     + (f", {sv['refreshed']:,} in the background" if sv.get("refreshed") is not None else "")
                     + (f" ({sv['refresh_ms_per_field']:.1f} ms of CPU each)"
                        if sv.get("refresh_ms_per_field") is not None else "")))
        if sv.get("refactor"):
            rf = sv["refactor"]
            rows.append(("refactorizations", f"{rf['count']} for {rf['versions']} versions "
                                             f"(mean {rf['absorbed_mean']:.1f}, max {rf['absorbed_max']} each)"))
        if sv.get("staleness_ms"):
            st = sv["staleness_ms"]
            rows.append(("field staleness p50 / p99 / max", f"{st['p50']:.0f} / {st['p99']:.0f} / {st['max']:.0f} ms"))
    if rep["updates"] and rep["updates"]["tracking_lost"]:
        rows.append(("tracking lost", rep["updates"]["tracking_lost"]))
    for f in rep["worker_failures"]:
        rows.append(("worker failure", f))
    width = max(len(k) for k, _ in rows)
    lines = [f"  {k:<{width}}  {v}" for k, v in rows]
    lines.append(f"  {'result':<{width}}  {'OK' if rep['ok'] else 'FAILED'}")
    return "\n".join(lines)
