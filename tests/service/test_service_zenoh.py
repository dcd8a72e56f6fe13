"""The real service as a subprocess, over real Zenoh sessions on loopback."""

from __future__ import annotations

import signal
import threading

import msgpack
import numpy as np
import pytest
import zenoh
from PIL import Image

import mu_schemas as s
from mu_service.planner import Planner

from svc_helpers import CAVE, ROOT, free_cells, reachable_pairs


ENC = zenoh.Encoding(s.MSGPACK_ENCODING)


@pytest.fixture(scope="module")
def split_map(tmp_path_factory):
    """A 12x20 map cut in two by a wall at column 10: cells left and right never connect."""
    img = np.full((12, 20), 255, np.uint8)
    img[:, 10] = 0
    path = tmp_path_factory.mktemp("maps") / "split.png"
    Image.fromarray(img).save(path)
    return path


@pytest.fixture(scope="module")
def svc(zenoh_hub, split_map):
    # "cave" stays unchanged; "work" (the same file) takes the updates; "fresh" is for cache counting
    proc = zenoh_hub.service([str(ROOT / "maps" / "cave.png"), f"work={ROOT / 'maps' / 'cave.png'}",
                              f"fresh={CAVE}", f"split={split_map}"], "--workers", "2")
    yield proc
    assert proc.stop() == 0, proc.output()


def get(session, key, payload=None, timeout=10.0):
    """All replies of a query as ("ok"|"err", decoded dict, encoding)."""
    out = []
    for reply in session.get(key, payload=payload, encoding=ENC if payload is not None else None, timeout=timeout):
        if reply.ok is not None:
            out.append(("ok", s.unpackb(reply.ok.payload.to_bytes(), max_bytes=1 << 26), str(reply.ok.encoding)))
        else:
            out.append(("err", s.unpackb(reply.err.payload.to_bytes(), max_bytes=1 << 26), str(reply.err.encoding)))
    return out


def get_all(session, key):
    """Replies of every instance (no consolidation)."""
    out = []
    for reply in session.get(key, consolidation=zenoh.ConsolidationMode.NONE, target=zenoh.QueryTarget.ALL,
                             timeout=10.0):
        assert reply.ok is not None
        out.append(("ok", s.unpackb(reply.ok.payload.to_bytes()), str(reply.ok.encoding)))
    return out


def one(session, key, obj=None, raw=None, model=None):
    payload = raw if raw is not None else (s.packb(obj) if obj is not None else None)
    replies = get(session, key, payload)
    assert len(replies) == 1, replies
    kind, body, enc = replies[0]
    assert enc == s.MSGPACK_ENCODING
    if model is not None:
        assert kind == "ok", body
        return model.model_validate(body)
    return kind, body


def error(session, key, obj=None, raw=None):
    kind, body = one(session, key, obj, raw)
    assert kind == "err", body
    return s.ErrorReply.model_validate(body)


def test_plans_match_the_core_cell_for_cell(zenoh_hub, svc, cave, cave_planner):
    sess = zenoh_hub.session
    for i, (start, goal) in enumerate(reachable_pairs(cave, cave_planner, 15, seed=11)):
        rep = one(sess, s.plan_key("cave"), {"start": list(start), "goal": list(goal), "id": i}, model=s.PlanReply)
        ref = cave_planner.plan(start, goal)
        assert rep.cells == ref.cells
        assert (rep.n_steps, rep.length, rep.d_min, rep.d_avg) == (ref.n_steps, ref.length, ref.d_min, ref.d_avg)
        assert rep.world == [cave.cell_to_world(r, c) for r, c in ref.cells]
        assert rep.id == i and rep.version == 0 and rep.resolution == 0.05
    info = one(sess, s.info_key("cave"), model=s.MapInfo)
    assert info.free_space_hash == cave.free_space_hash() and info.source.endswith("cave.yaml")


def test_every_error_code_over_zenoh(zenoh_hub, svc, cave, cave_planner):
    sess = zenoh_hub.session
    (start, goal), = reachable_pairs(cave, cave_planner, 1, seed=12)
    blocked = [int(v) for v in np.argwhere(cave.occupied)[0]]
    h, w = cave.shape
    key = s.plan_key("cave")
    E = s.ErrorCode
    cases = [
        (E.INVALID_REQUEST, key, None, b"\xc1\xc1"),                                   # malformed msgpack
        (E.INVALID_REQUEST, key, {"start": "here", "goal": [1, 1]}, None),              # wrong types
        (E.INVALID_REQUEST, key, {"start": [1, 2], "goal": [1, 1], "id": "x" * 70000}, None),  # oversized
        (E.INVALID_REQUEST, key, {"start": [float("nan"), 0], "goal": [1, 1], "coords": "world"}, None),
        (E.INVALID_REQUEST, key, None, s.packb([1, 2, 3])),
        (E.INVALID_REQUEST, key, None, None),                                          # no payload
        (E.UNKNOWN_MAP, s.plan_key("atlantis"), {"start": [1, 1], "goal": [2, 2]}, None),
        (E.UNKNOWN_MAP, s.info_key("atlantis"), None, None),
        (E.START_OUTSIDE_MAP, key, {"start": [h, 0], "goal": list(goal)}, None),
        (E.START_OUTSIDE_MAP, key, {"start": [-1e9, 0.0], "goal": [0.1, 0.1], "coords": "world"}, None),
        (E.GOAL_OUTSIDE_MAP, key, {"start": list(start), "goal": [2**62, 0]}, None),
        (E.START_OCCUPIED, key, {"start": blocked, "goal": list(goal)}, None),
        (E.GOAL_OCCUPIED, key, {"start": list(start), "goal": blocked}, None),
        (E.NO_VALID_PATH, s.plan_key("split"), {"start": [5, 2], "goal": [5, 17], "id": "np"}, None),
        (E.TIMEOUT, key, {"start": list(start), "goal": list(goal), "deadline_ms": 1e-6}, None),
        (E.STALE_VERSION, key, {"start": list(start), "goal": list(goal), "min_version": 10**6}, None),
        (E.STALE_VERSION, s.update_key("cave"), {"set_occupied": [blocked], "base_version": 99}, None),
        (E.INVALID_REQUEST, s.update_key("cave"), {"set_occupied": [[0, 0]], "set_free": [[0, 0]]}, None),
        (E.INVALID_REQUEST, s.update_key("cave"), {"set_occupied": [[h, w]]}, None),
        (E.INVALID_REQUEST, s.update_key("cave"), {"set_occupied": [[0, 0]], "extra": 1}, None),
        (E.UNKNOWN_MAP, s.update_key("atlantis"), {"set_occupied": [[0, 0]]}, None),
    ]
    for code, k, obj, raw in cases:
        e = error(sess, k, obj, raw)
        assert e.code is code, (code, k, obj, e)
        assert e.name == code.name and e.message
    assert error(sess, s.plan_key("split"), {"start": [5, 2], "goal": [5, 17], "id": "np"}).id == "np"
    # none of the bad updates changed "cave"
    info = one(sess, s.info_key("cave"), model=s.MapInfo)
    assert info.version == 0 and info.free_space_hash == cave.free_space_hash()
    # the service is still healthy
    assert one(sess, s.plan_key("cave"), {"start": list(start), "goal": list(goal)}, model=s.PlanReply).cells


def test_overload_gives_overloaded_never_silence(fresh_hub, cave):
    svc = fresh_hub.service([f"ovl={CAVE}"], "--workers", "1", "--queue-size", "1")
    try:
        sess = fresh_hub.session
        cells = [list(map(int, c)) for c in free_cells(cave)]
        handlers = [sess.get(s.plan_key("ovl"), payload=s.packb({"start": cells[0], "goal": cells[-1 - i]}),
                             encoding=ENC, timeout=30) for i in range(300)]
        outcomes = []
        for hnd in handlers:
            replies = list(hnd)
            assert len(replies) == 1  # every query answered, exactly once
            r = replies[0]
            if r.ok is not None:
                outcomes.append("OK")
            else:
                outcomes.append(s.ErrorReply.model_validate(s.unpackb(r.err.payload.to_bytes())).name)
        assert set(outcomes) <= {"OK", "OVERLOADED", "NO_VALID_PATH"}
        assert "OVERLOADED" in outcomes and "OK" in outcomes
        statuses = [s.Status.model_validate(b) for k, b, _ in get_all(sess, s.STATUS_KEY)]
        (status,) = [st_ for st_ in statuses if st_.instance == svc.instance]
        assert status.requests["plan"]["OVERLOADED"] == outcomes.count("OVERLOADED")
        assert status.queue.capacity == 1 and status.queue.workers == 1
    finally:
        assert svc.stop() == 0


class Events:
    def __init__(self, session, name):
        self.cond = threading.Condition()
        self.items: list[s.MapEvent] = []
        self.sub = session.declare_subscriber(s.events_key(name), self._on)

    def _on(self, sample):
        ev = s.decode(s.MapEvent, sample.payload.to_bytes())
        with self.cond:
            self.items.append(ev)
            self.cond.notify_all()

    def wait_version(self, version, timeout=20.0):
        with self.cond:
            assert self.cond.wait_for(lambda: any(e.version == version for e in self.items), timeout), self.items
            return next(e for e in self.items if e.version == version)


def test_updates_acked_and_published_keep_plans_off_new_obstacles(zenoh_hub, svc, cave, cave_planner):
    sess = zenoh_hub.session
    events = Events(sess, "work")
    try:
        (start, goal), = reachable_pairs(cave, cave_planner, 1, seed=13, min_steps=25)
        rep = one(sess, s.plan_key("work"), {"start": list(start), "goal": list(goal)}, model=s.PlanReply)
        assert rep.version == 0
        grid = cave
        versions = [0]
        obstacles = []
        for step, how in enumerate(["ack", "put", "ack", "put"]):
            cell = rep.cells[len(rep.cells) // 2]
            obstacles.append(cell)
            upd = {"set_occupied": [list(cell)], "id": f"u{step}"}
            if how == "ack":
                ack = one(sess, s.update_key("work"), upd, model=s.UpdateAck)
                assert ack.version == versions[-1] + 1 and ack.previous_version == versions[-1] and ack.changed == 1
                version = ack.version
            else:
                sess.put(s.update_key("work"), s.packb(upd), encoding=ENC)
                version = versions[-1] + 1
            ev = events.wait_version(version)
            assert ev.occupied == [cell] and ev.update_id == f"u{step}"
            versions.append(version)
            grid = grid.with_cells(occupied=[cell])
            kind, body = one(sess, s.plan_key("work"), {"start": list(start), "goal": list(goal)})
            if kind == "err":
                assert body["name"] == "NO_VALID_PATH" and body["version"] == version
                break
            rep = s.PlanReply.model_validate(body)
            assert rep.version == version
            assert not any(grid.occupied[r, c] for r, c in rep.cells)
            assert not set(obstacles) & set(rep.cells)
            assert rep.cells == Planner(grid).plan(start, goal).cells
        assert versions == sorted(set(versions)) and len(versions) >= 3
        info = one(sess, s.info_key("work"), model=s.MapInfo)
        assert info.version == versions[-1] and info.free_space_hash == grid.free_space_hash()
        # the untouched map did not change
        assert one(sess, s.info_key("cave"), model=s.MapInfo).version == 0
    finally:
        events.sub.undeclare()


def test_50_parallel_queries_for_10_goals_compute_10_fields(zenoh_hub, svc, cave, cave_planner):
    sess = zenoh_hub.session
    before = one(sess, s.STATUS_KEY, model=s.Status).cache
    pairs = reachable_pairs(cave, cave_planner, 10, seed=14)
    goals = [g for _, g in pairs]
    cells = [tuple(int(v) for v in c) for c in free_cells(cave)]
    reqs = []
    for i in range(50):
        g = goals[i % 10]
        st_ = cells[(i * 37) % len(cells)]
        reqs.append((st_, g))
    handlers = [sess.get(s.plan_key("fresh"), payload=s.packb({"start": list(a), "goal": list(b)}),
                         encoding=ENC, timeout=30) for a, b in reqs]
    for (a, b), hnd in zip(reqs, handlers):
        (reply,) = list(hnd)
        if reply.ok is not None:
            rep = s.decode(s.PlanReply, reply.ok.payload.to_bytes())
            assert rep.cells == cave_planner.plan(a, b).cells
        else:
            e = s.decode(s.ErrorReply, reply.err.payload.to_bytes())
            assert e.code is s.ErrorCode.NO_VALID_PATH
            assert not np.isfinite(cave_planner.field(b).log_mu[a])
    after = one(sess, s.STATUS_KEY, model=s.Status).cache
    assert after.computed - before.computed == 10
    assert after.misses - before.misses == 10
    assert (after.hits + after.coalesced) - (before.hits + before.coalesced) == 40


def test_status_reports_everything(zenoh_hub, svc):
    st_ = one(zenoh_hub.session, s.STATUS_KEY, model=s.Status)
    assert st_.instance == svc.instance and st_.uptime_s > 0
    assert {m.name for m in st_.maps} == {"cave", "work", "fresh", "split"}
    assert all(m.ready_version == m.version and m.factor_bytes > 0 for m in st_.maps)
    assert st_.queue.workers == 2 and st_.queue.capacity == 1024
    assert st_.requests["plan"]["OK"] > 0 and st_.latency_ms.count > 0
    assert st_.latency_ms.p50 <= st_.latency_ms.p99 <= st_.latency_ms.max
    assert 0.0 <= st_.cache.hit_rate <= 1.0 and st_.cache.capacity_bytes + st_.cache.lazy_capacity_bytes == 256 * 1024 * 1024
    assert st_.cache.lazy_capacity_bytes == 64 * 1024 * 1024 and st_.cache.lazy_bytes >= 0


def test_info_glob_lists_every_map(zenoh_hub, svc):
    replies = get(zenoh_hub.session, "mu/maps/*/info")
    assert sorted(b["name"] for k, b, _ in replies if k == "ok") == ["cave", "fresh", "split", "work"]


def test_every_query_ends_with_exactly_its_answer(zenoh_hub, svc, cave, cave_planner):
    """Served maps' queries also reach the catch-all queryables (UNKNOWN_MAP); their copies
    must be dropped so that Zenoh ends each query with the one answer.  A copy left over
    would end the query by its timeout, with an extra "Timeout" error reply."""
    sess = zenoh_hub.session
    (start, goal), = reachable_pairs(cave, cave_planner, 1, seed=21)
    plan = s.packb({"start": list(start), "goal": list(goal)})
    expect = {  # key -> the one answer: ("ok", None) or ("err", code)
        s.plan_key("cave"): ("ok", None),
        s.info_key("fresh"): ("ok", None),
        s.plan_key("atlantis"): ("err", s.ErrorCode.UNKNOWN_MAP),
        s.field_key("atlantis"): ("err", s.ErrorCode.UNKNOWN_MAP),
        s.plan_key("split"): ("err", s.ErrorCode.START_OUTSIDE_MAP),
    }

    outside = s.packb({"start": [50, 50], "goal": [1, 1]})  # split is 12x20

    def payload(key):
        return None if key.endswith("/info") else outside if "/split/" in key else plan

    for i in range(60):  # one at a time: each query's copy is dropped before it ends
        key = list(expect)[i % len(expect)]
        replies = get(sess, key, payload(key), timeout=5.0)
        kind, code = expect[key]
        assert [k for k, _, _ in replies] == [kind], (key, replies)
        if code is not None:
            assert replies[0][1]["code"] == code, (key, replies)
    # a burst, all in flight together
    keys = [list(expect)[i % len(expect)] for i in range(300)]
    handlers = [sess.get(k, payload=payload(k), encoding=ENC, timeout=10.0) for k in keys]
    for key, hnd in zip(keys, handlers):
        replies = list(hnd)
        kind, code = expect[key]
        assert len(replies) == 1, (key, [str(r.err.payload.to_bytes()) for r in replies if r.err])
        assert (replies[0].ok is not None) == (kind == "ok"), key
        if code is not None:
            assert s.unpackb(replies[0].err.payload.to_bytes())["code"] == code


def test_raw_zenoh_client_with_only_msgpack(svc):
    """What a robot programmer writes from docs/protocol.md: zenoh + msgpack, no mu_* imports."""
    import json

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([svc.endpoint]))
    msgpack_enc = zenoh.Encoding("application/msgpack")
    with zenoh.open(conf) as session:
        tokens = list(session.liveliness().get("mu/service/*", timeout=5))
        assert [str(t.ok.key_expr) for t in tokens] == [f"mu/service/{svc.instance}"]

        def ask(key, req):
            (reply,) = list(session.get(key, payload=msgpack.packb(req), encoding=msgpack_enc, timeout=10))
            sample = reply.ok if reply.ok is not None else reply.err
            return reply.ok is not None, msgpack.unpackb(sample.payload.to_bytes())

        ok, info = ask("mu/maps/split/info", {"protocol": 1})
        assert ok and info["width"] == 20 and info["height"] == 12 and info["version"] >= 0
        ok, plan = ask("mu/maps/split/plan", {"protocol": 1, "start": [1, 1], "goal": [10 - 2, 8], "id": 5})
        assert ok and plan["cells"][0] == [1, 1] and plan["cells"][-1] == [8, 8] and plan["id"] == 5
        assert all(c != 10 for _, c in plan["cells"]) and len(plan["world"]) == len(plan["cells"])
        ok, err = ask("mu/maps/split/plan", {"start": [1, 1], "goal": [1, 15]})
        assert not ok and err["code"] == 7 and err["name"] == "NO_VALID_PATH"
        ok, ack = ask("mu/maps/split/update", {"set_free": [[5, 10]], "id": "door"})
        assert ok and ack["version"] == info["version"] + 1
        ok, plan = ask("mu/maps/split/plan", {"start": [1, 1], "goal": [1, 15]})
        assert ok and [5, 10] in plan["cells"] and plan["version"] == ack["version"]


def test_restart_with_state_dir_keeps_version_and_grid(fresh_hub, tmp_path, cave, cave_planner):
    zenoh_hub = fresh_hub
    sess = zenoh_hub.session
    state = tmp_path / "state"
    svc = zenoh_hub.service([f"cave={CAVE}"], "--state-dir", str(state))
    (start, goal), = reachable_pairs(cave, cave_planner, 1, seed=15, min_steps=20)
    try:
        rep = one(sess, s.plan_key("cave"), {"start": list(start), "goal": list(goal)}, model=s.PlanReply)
        cells = [rep.cells[len(rep.cells) // 2], rep.cells[len(rep.cells) // 3]]
        acks = [one(sess, s.update_key("cave"), {"set_occupied": [list(c)]}, model=s.UpdateAck) for c in cells]
        assert [a.version for a in acks] == [1, 2] and all(a.persisted for a in acks)
    finally:
        svc.kill()  # kill -9 right after the last acknowledgement
    svc2 = zenoh_hub.service([f"cave={CAVE}"], "--state-dir", str(state))
    try:
        info = one(sess, s.info_key("cave"), model=s.MapInfo)
        assert info.version == 2 and info.free_space_hash == acks[-1].free_space_hash
        kind, body = one(sess, s.plan_key("cave"), {"start": list(start), "goal": list(goal)})
        if kind == "ok":
            assert not set(cells) & {tuple(c) for c in body["cells"]} and body["version"] == 2
        ack = one(sess, s.update_key("cave"), {"set_free": [list(c) for c in cells]}, model=s.UpdateAck)
        assert ack.version == 3 and ack.free_space_hash == cave.free_space_hash()
    finally:
        assert svc2.stop() == 0


def test_sigterm_shuts_down_cleanly_and_withdraws_the_token(fresh_hub):
    zenoh_hub = fresh_hub
    svc = zenoh_hub.service([f"cave={CAVE}"])
    inst = svc.instance
    assert inst in zenoh_hub.alive()
    assert svc.stop(signal.SIGTERM) == 0
    assert inst not in zenoh_hub.alive()
    out = svc.output()
    assert "listening on" in out and "map cave" in out and "stopped" in out


def test_cli_rejects_a_missing_map(tmp_path):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "mu_service", "--map", str(tmp_path / "nope.png")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "nope.png" in out.stderr
