"""Security configs of docker/zenoh/ in real Zenoh sessions on loopback.

A router subprocess runs the docker/zenoh router config (endpoints and file paths
replaced for the test); mu-service runs as a subprocess in client mode with a config
derived from the matching client example; the test's robot and mapper sessions are
clients of the router too.
"""

from __future__ import annotations

import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from mu_service.planner import GridMap

from ops_helpers import (
    ENC,
    PASSWORDS,
    ROOT,
    ZCONF,
    Router,
    Service,
    Tokens,
    ask,
    client_overrides,
    derive_config,
    free_port,
    make_ca,
    make_leaf,
    write_pem,
)

CAVE = ROOT / "maps" / "cave.yaml"
START, GOAL = [10, 12], [40, 50]


@pytest.fixture(scope="module")
def cave():
    return GridMap.load(CAVE)


@pytest.fixture(scope="module")
def spot(cave):
    """Two free cells side by side (the one on the right free too), away from START and GOAL."""
    occ = np.asarray(cave.occupied)
    for r, c in np.argwhere(~occ):
        if 15 <= r and c + 2 < occ.shape[1] and not occ[r, c + 1] and not occ[r, c + 2]:
            return [int(r), int(c)], [int(r), int(c) + 1]
    raise AssertionError("no free spot")


def open_client(path: Path) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_file(str(path)))


# ====================================================================== ACL
class AclFleet:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        router_conf = derive_config(ZCONF / "router-acl.json5", tmp / "router.json", {
            "listen/endpoints": [self.endpoint],
            "transport/auth/usrpwd/dictionary_file": str(ZCONF / "users.txt"),
        })
        self.router = Router(router_conf, tmp / "router.log")
        self.sessions: list[zenoh.Session] = []
        self.robot = self.session("robot-1")
        self.robot2 = self.session("robot-2")
        self.mapper = self.session("mapper")
        self.tokens = Tokens(self.robot)
        self.service = Service(["--map", str(ROOT / "maps" / "cave.png"), "--map",
                                f"work={ROOT / 'maps' / 'cave.png'}", "--zenoh-config",
                                str(self.config("planner")), "--workers", "2", "--log-level", "WARNING"],
                               tmp / "service.log")
        self.service.wait_ready(self.tokens, 0)

    def config(self, user: str | None, password: str | None = None) -> Path:
        over = client_overrides(self.endpoint, user=user)
        over["connect/timeout_ms"] = 1500
        if user is None:  # the example file carries robot-1's credentials: drop them
            over["transport/auth/usrpwd/user"] = None
            over["transport/auth/usrpwd/password"] = None
        if password is not None:
            over["transport/auth/usrpwd/password"] = password
        return derive_config(ZCONF / "client-usrpwd.json5", self.tmp / f"client-{user}-{password}.json", over)

    def session(self, user: str) -> zenoh.Session:
        s = open_client(self.config(user))
        self.sessions.append(s)
        return s

    def close(self) -> None:
        rc = self.service.stop()
        self.tokens.close()
        for s in self.sessions:
            s.close()
        self.router.close()
        assert rc == 0, self.service.output()


@pytest.fixture(scope="module")
def acl(tmp_path_factory):
    fleet = AclFleet(tmp_path_factory.mktemp("acl"))
    yield fleet
    fleet.close()


def info(session, name="work"):
    (ok, body), = ask(session, f"mu/maps/{name}/info")
    assert ok, body
    return body


def test_unauthenticated_sessions_cannot_open(acl):
    with pytest.raises(zenoh.ZError):
        open_client(acl.config(None))  # no credentials
    with pytest.raises(zenoh.ZError):
        open_client(acl.config("robot-1", "not-the-password"))
    with pytest.raises(zenoh.ZError):
        open_client(acl.config("mapper", PASSWORDS["robot-1"]))  # another identity's password


def test_robot_may_plan_and_read_info(acl, cave):
    body = info(acl.robot, "cave")
    assert body["free_space_hash"] == cave.free_space_hash()
    (ok, plan), = ask(acl.robot, "mu/maps/cave/plan", {"start": START, "goal": GOAL, "id": "r1"})
    assert ok and plan["cells"][0] == START and plan["cells"][-1] == GOAL and plan["id"] == "r1"
    # the glob form of info lists every map (one reply each)
    assert sorted(b["name"] for ok, b in ask(acl.robot, "mu/maps/*/info") if ok) == ["cave", "work"]


def test_robot_may_not_query_field_or_status(acl):
    assert ask(acl.robot, "mu/maps/cave/field", {"goal": GOAL}, timeout=3) == []
    assert ask(acl.robot, "mu/status", timeout=3) == []
    # ... while the service itself answers them (to its own identity)
    planner = open_client(acl.config("planner"))
    try:
        assert [ok for ok, _ in ask(planner, "mu/status")] == [True]
    finally:
        planner.close()


def planner_status(acl):
    planner = open_client(acl.config("planner"))
    try:
        (ok, status), = ask(planner, "mu/status")
    finally:
        planner.close()
    assert ok
    return status


def test_robot_cannot_change_a_map_by_query_or_publication(acl, cave, spot):
    before = info(acl.mapper)
    updates_before = planner_status(acl)["requests"].get("update", {})
    blocked = list(spot)
    upd = {"set_occupied": blocked, "id": "robot-attack"}
    for robot in (acl.robot, acl.robot2):
        # acknowledged query: the router drops it, so it gets no answer at all
        assert ask(robot, "mu/maps/work/update", upd, timeout=3) == []
        assert ask(robot, "mu/maps/*/update", upd, timeout=3) == []
        assert ask(robot, "mu/maps/**", upd, timeout=3) == []
        # publication (fire-and-forget), also through a glob key
        for _ in range(20):
            robot.put("mu/maps/work/update", msgpack.packb(upd), encoding=ENC)
        robot.put("mu/maps/*/update", msgpack.packb({"grid": {"height": 56, "width": 64, "data": bytes(56 * 64)}}),
                  encoding=ENC)
    # The robot's puts left before this query; had any of them passed the router, the
    # map's ordered update queue would have applied it first.  A mapper's update that
    # changes nothing (a no-op: acknowledged with the current version) proves the map is
    # still at the same version with the same grid.
    (ok, ack), = ask(acl.mapper, "mu/maps/work/update", {"set_free": [START], "id": "probe"})
    assert ok, ack
    assert (ack["previous_version"], ack["version"], ack["changed"]) == (before["version"], before["version"], 0)
    assert ack["free_space_hash"] == before["free_space_hash"]
    after = info(acl.robot)
    assert (after["version"], after["free_space_hash"]) == (before["version"], before["free_space_hash"])
    # the service never even saw the robots' updates: it counts only the mapper's probe
    updates_after = planner_status(acl)["requests"]["update"]
    assert updates_after == {**updates_before, "OK": updates_before.get("OK", 0) + 1}


def test_robot_cannot_impersonate_the_service(acl):
    fake = acl.robot2.declare_queryable("mu/maps/cave/plan", lambda q: (q.reply(q.key_expr, b"evil"), q.drop()))
    try:
        replies = [ask(acl.mapper, "mu/maps/cave/plan", {"start": START, "goal": GOAL}) for _ in range(3)]
    finally:
        fake.undeclare()
    for rs in replies:
        assert len(rs) == 1 and rs[0][0] and rs[0][1]["map"] == "cave"


def test_mapper_changes_the_map_by_query_and_by_publication(acl, cave, spot):
    got: list[dict] = []
    cond = threading.Condition()

    def on_event(sample):
        with cond:
            got.append(msgpack.unpackb(sample.payload.to_bytes()))
            cond.notify_all()

    sub = acl.robot.declare_subscriber("mu/maps/work/events", on_event)  # robots may watch events
    try:
        # the subscription takes a moment to reach the service through the router:
        # updates (a spare cell occupied, then freed) until their event arrives
        spare = [int(v) for v in np.argwhere(~np.asarray(cave.occupied))[-1]]
        for i in range(50):
            change = {"set_occupied": [spare]} if i % 2 == 0 else {"set_free": [spare]}
            (ok, _ack), = ask(acl.mapper, "mu/maps/work/update", {**change, "id": "warm-up"})
            assert ok
            with cond:
                if cond.wait_for(lambda: bool(got), timeout=0.2):
                    break
        if i % 2 == 0:  # leave the spare cell free again
            (ok, _ack), = ask(acl.mapper, "mu/maps/work/update", {"set_free": [spare], "id": "warm-up"})
            assert ok
            with cond:
                cond.wait_for(lambda: len(got) >= 2, timeout=10)
        assert got, "the robot never received an event"
        before = info(acl.mapper)
        with cond:
            got.clear()
        (ok, ack), = ask(acl.mapper, "mu/maps/work/update", {"set_occupied": list(spot), "id": "m1"})
        assert ok, ack
        assert (ack["previous_version"], ack["version"], ack["changed"]) == (before["version"],
                                                                             before["version"] + 1, 2)
        acl.mapper.put("mu/maps/work/update", msgpack.packb({"set_free": [spot[1]], "id": "m2"}), encoding=ENC)
        with cond:
            assert cond.wait_for(lambda: len(got) >= 2, timeout=20), got
    finally:
        sub.undeclare()
    assert [(e["version"], e["update_id"]) for e in got[:2]] == [(before["version"] + 1, "m1"),
                                                                 (before["version"] + 2, "m2")]
    after = info(acl.robot)
    expected = np.array(cave.occupied)  # "work" is cave.png; no earlier test left a change on it
    expected[tuple(spot[0])] = True
    assert after["version"] == before["version"] + 2
    assert after["free_space_hash"] == cave.with_grid(expected).free_space_hash() != before["free_space_hash"]
    # the robot plans on the new version, around the new obstacle
    (ok, plan), = ask(acl.robot, "mu/maps/work/plan", {"start": START, "goal": GOAL, "min_version": after["version"]})
    assert ok and plan["version"] == after["version"] and spot[0] not in plan["cells"]
    assert not np.asarray(expected)[tuple(np.asarray(plan["cells"]).T)].any()


# ====================================================================== mTLS
class TlsFleet:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        certs = tmp / "certs"
        certs.mkdir()
        ca = make_ca("mu fleet CA")
        rogue_ca = make_ca("rogue CA")
        self.ca_pem, _ = write_pem(certs, "ca", ca)
        self.rogue_ca_pem, _ = write_pem(certs, "rogue-ca", rogue_ca)
        router_pair = write_pem(certs, "router", make_leaf(ca, "router", server=True))
        self.planner_pair = write_pem(certs, "planner", make_leaf(ca, "planner", server=False))
        self.robot_pair = write_pem(certs, "robot-1", make_leaf(ca, "robot-1", server=False))
        self.rogue_pair = write_pem(certs, "rogue", make_leaf(rogue_ca, "robot-1", server=False))
        port = free_port()
        self.endpoint = f"tls/localhost:{port}"
        router_conf = derive_config(ZCONF / "router-tls.json5", tmp / "router.json", {
            "listen/endpoints": [f"tls/localhost:{port}"],
            "transport/link/tls/root_ca_certificate": str(self.ca_pem),
            "transport/link/tls/listen_certificate": str(router_pair[0]),
            "transport/link/tls/listen_private_key": str(router_pair[1]),
        })
        self.router = Router(router_conf, tmp / "router.log")
        self.sessions: list[zenoh.Session] = []
        self.robot = open_client(self.config("robot", self.robot_pair))
        self.sessions.append(self.robot)
        self.tokens = Tokens(self.robot)
        self.service = Service(["--map", str(ROOT / "maps" / "cave.png"), "--zenoh-config",
                                str(self.config("planner", self.planner_pair)), "--workers", "2",
                                "--log-level", "WARNING"], tmp / "service.log")
        self.service.wait_ready(self.tokens, 0)

    def config(self, name: str, pair: tuple[Path, Path] | None, *, ca: Path | None = None,
               mtls: bool = True, mode: str = "client", endpoint: str | None = None) -> Path:
        over = client_overrides(endpoint or self.endpoint)
        over.update({
            "mode": mode,
            "connect/timeout_ms": 1500,
            "transport/link/tls/root_ca_certificate": str(ca or self.ca_pem),
            "transport/link/tls/connect_certificate": str(pair[0]) if pair else None,
            "transport/link/tls/connect_private_key": str(pair[1]) if pair else None,
            "transport/link/tls/enable_mtls": mtls,
        })
        if mode == "peer":
            over["listen/endpoints"] = []
        if endpoint is not None and endpoint.startswith("tcp/"):
            over["transport/link/protocols"] = ["tcp"]
        return derive_config(ZCONF / "client-tls.json5", self.tmp / f"client-{name}.json", over)

    def close(self) -> None:
        rc = self.service.stop()
        self.tokens.close()
        for s in self.sessions:
            s.close()
        self.router.close()
        assert rc == 0, self.service.output()


@pytest.fixture(scope="module")
def tls(tmp_path_factory):
    fleet = TlsFleet(tmp_path_factory.mktemp("tls"))
    yield fleet
    fleet.close()


def test_mtls_client_with_a_valid_certificate_plans(tls, cave):
    (ok, plan), = ask(tls.robot, "mu/maps/cave/plan", {"start": START, "goal": GOAL})
    assert ok and plan["cells"][0] == START and plan["cells"][-1] == GOAL
    (ok, body), = ask(tls.robot, "mu/maps/cave/info")
    assert ok and body["free_space_hash"] == cave.free_space_hash()


@pytest.mark.parametrize("case", ["no-certificate", "no-mtls", "rogue-ca-certificate", "wrong-ca-trust",
                                  "plain-tcp"])
def test_mtls_client_without_a_valid_certificate_cannot_connect(tls, case):
    if case == "no-certificate":
        path = tls.config(case, None)
    elif case == "no-mtls":  # TLS that verifies the router, but presents no certificate
        path = tls.config(case, None, mtls=False)
    elif case == "rogue-ca-certificate":  # a certificate, from another CA
        path = tls.config(case, tls.rogue_pair)
    elif case == "wrong-ca-trust":  # a valid certificate, but the client does not trust the router
        path = tls.config(case, tls.robot_pair, ca=tls.rogue_ca_pem)
    else:  # plain tcp to the TLS port
        path = tls.config(case, None, mtls=False, endpoint=tls.endpoint.replace("tls/", "tcp/"))
    with pytest.raises(zenoh.ZError):
        open_client(path)


def test_mtls_peer_without_a_certificate_opens_but_cannot_plan(tls):
    # A peer-mode session opens without any connection; it then never reaches the
    # router, so its plan query finds nobody to answer.
    peer = open_client(tls.config("peer-no-cert", tls.rogue_pair, mode="peer"))
    try:
        assert ask(peer, "mu/maps/cave/plan", {"start": START, "goal": GOAL}, timeout=2) == []
        assert list(peer.liveliness().get("mu/service/*", timeout=2)) == []
    finally:
        peer.close()
