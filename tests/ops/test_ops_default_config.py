"""The shipped default deployment (docker/compose.yaml) is the secure one, and its
router config denies a robot's update.

Docker cannot run here, so the compose file is read for what it mounts and the
default router config runs for real: docker/make-secrets.sh makes the secrets in a
temporary directory, the router (a zenoh-python router session, as in
test_ops_security.py) runs docker/zenoh/router-secure.json5 with the secret paths and
the endpoint replaced, mu-service logs in as "planner" with the generated config, and a
robot and the mapper log in with theirs."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import msgpack
import pytest
import yaml
import zenoh

from ops_helpers import DOCKER, ENC, ROOT, ZCONF, Router, Service, Tokens, ask, derive_config, free_port

COMPOSE = DOCKER / "compose.yaml"
SECRET_PATHS = {"/run/secrets/fleet-ca": "fleet-ca.pem", "/run/secrets/router-cert": "router.pem",
                "/run/secrets/router-key": "router-key.pem", "/run/secrets/zenoh-users": "users.txt"}


def test_the_default_compose_is_the_secure_one_with_secrets_from_files():
    compose = yaml.safe_load(COMPOSE.read_text())
    router, svc = compose["services"]["router"], compose["services"]["mu-service"]
    assert "./zenoh/router-secure.json5:/etc/zenoh/router.json5:ro" in router["volumes"]
    conf = zenoh.Config.from_file(str(ZCONF / "router-secure.json5"))
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/[::]:7447"]
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    # every path the router config names is a Docker secret that compose mounts
    named = {json.loads(conf.get_json(k)) for k in ("transport/link/tls/root_ca_certificate",
                                                    "transport/link/tls/listen_certificate",
                                                    "transport/link/tls/listen_private_key",
                                                    "transport/auth/usrpwd/dictionary_file")}
    assert named == set(SECRET_PATHS)
    assert {f"/run/secrets/{s}" for s in router["secrets"]} == named
    # secrets come from docker/secrets/, which make-secrets.sh writes and git ignores
    files = {name: spec["file"] for name, spec in compose["secrets"].items()}
    assert all(f.startswith("./secrets/") for f in files.values()), files
    assert "docker/secrets/" in (ROOT / ".gitignore").read_text().split()
    args = svc["command"]
    assert args[args.index("--zenoh-config") + 1] == "/run/secrets/mu-zenoh.json5"
    assert args[args.index("--replica-key") + 1] == "/run/secrets/replica-key"
    assert {s if isinstance(s, str) else s["target"] for s in svc["secrets"]} >= {"mu-zenoh.json5", "replica-key"}
    # nothing secret in the image: the Dockerfile copies no Zenoh config, key or password
    dockerfile = (DOCKER / "Dockerfile").read_text()
    assert "docker/zenoh" not in dockerfile and "secrets/" not in dockerfile.replace("/run/secrets/", "")
    local = yaml.safe_load((DOCKER / "compose.local-dev.yaml").read_text())
    assert local["name"].endswith("local-dev")
    assert local["services"]["router"]["ports"] == ["127.0.0.1:7447:7447"]  # never beyond the host
    assert "LOCAL DEVELOPMENT ONLY" in (DOCKER / "compose.local-dev.yaml").read_text()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.fail("openssl is needed by docker/make-secrets.sh")
    tmp = tmp_path_factory.mktemp("secure")
    secrets = tmp / "secrets"
    subprocess.run(["sh", str(DOCKER / "make-secrets.sh"), str(secrets)], check=True, capture_output=True)
    port = free_port()
    over = {"listen/endpoints": [f"tls/127.0.0.1:{port}"],
            "transport/link/tls/root_ca_certificate": str(secrets / "fleet-ca.pem"),
            "transport/link/tls/listen_certificate": str(secrets / "router.pem"),
            "transport/link/tls/listen_private_key": str(secrets / "router-key.pem"),
            "transport/auth/usrpwd/dictionary_file": str(secrets / "users.txt")}
    router = Router(derive_config(ZCONF / "router-secure.json5", tmp / "router.json", over), tmp / "router.log")

    def client_config(identity: str, **extra) -> Path:
        return derive_config(secrets / f"{identity}.json5", tmp / f"{identity}.json", {
            "connect/endpoints": [f"tls/localhost:{port}"], "connect/timeout_ms": 5000,
            "transport/link/tls/root_ca_certificate": str(secrets / "fleet-ca.pem"), **extra})

    sessions = {who: zenoh.open(zenoh.Config.from_file(str(client_config(who)))) for who in ("robot-1", "mapper")}
    tokens = Tokens(sessions["mapper"])
    svc = Service(["--map", f"work={ROOT / 'maps' / 'cave.png'}", "--zenoh-config", str(client_config("planner")),
                   "--replica-key", str(secrets / "replica.key"), "--workers", "1", "--log-level", "WARNING"],
                  tmp / "service.log")
    try:
        svc.wait_ready(tokens, 0)
        yield sessions, client_config, port
    finally:
        rc = svc.stop()
        tokens.close()
        for s in sessions.values():
            s.close()
        router.close()
        assert rc == 0, svc.output()


def test_the_default_router_denies_a_robots_update(fleet):
    sessions, _config, _port = fleet
    robot, mapper = sessions["robot-1"], sessions["mapper"]
    (ok, before), = ask(robot, "mu/maps/work/info")  # robots read map info and plan
    assert ok
    (ok, plan), = ask(robot, "mu/maps/work/plan", {"start": [45, 10], "goal": [10, 53]})
    assert ok and plan["version"] == before["version"]
    (ok, check), = ask(robot, "mu/maps/work/validate", {"path": plan["cells"]})  # and check paths (Fleet)
    assert ok and check["valid"], check
    upd = {"set_occupied": [[44, 8]]}
    assert ask(robot, "mu/maps/work/update", upd, timeout=3) == []  # dropped by the router
    robot.put("mu/maps/work/update", msgpack.packb(upd), encoding=ENC)
    assert ask(robot, "mu/maps/work/grid", timeout=3) == []
    # the mapper's no-op is applied after the robot's put, had it arrived: nothing changed
    (ok, ack), = ask(mapper, "mu/maps/work/update", {"set_free": [[45, 10]]})
    assert ok and (ack["version"], ack["changed"]) == (before["version"], 0), ack
    (ok, ack), = ask(mapper, "mu/maps/work/update", upd)
    assert ok and ack["version"] == before["version"] + 1 and ack["changed"] == 1
    (ok, grid), = ask(mapper, "mu/maps/work/grid")
    assert ok and grid["version"] == ack["version"]


def test_the_default_router_refuses_sessions_without_credentials_or_tls(fleet):
    _sessions, config, port = fleet
    with pytest.raises(zenoh.ZError):  # the right TLS, a wrong password
        zenoh.open(zenoh.Config.from_file(str(config("robot-2", **{"transport/auth/usrpwd/password": "guess"}))))
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("scouting/multicast/enabled", "false")
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    plain.insert_json5("connect/timeout_ms", "2000")
    with pytest.raises(zenoh.ZError):
        zenoh.open(plain)
