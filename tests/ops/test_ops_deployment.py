"""docker/: what can be checked without a Docker engine.

The compose file parses and wires router, service, state volume and the loadtest
profile; every Zenoh config loads in zenoh-python; the Dockerfile is multi-stage,
non-root and health-checked; its health check command works against a real service.
(The access-control and TLS configs are exercised for real in test_ops_security.py.)
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
import yaml
import zenoh

from mu_service.cli import parse_args

from ops_helpers import DOCKER, ROOT, ZCONF, Service, Tokens, derive_config, free_port

COMPOSE = DOCKER / "compose.yaml"
DOCKERFILE = DOCKER / "Dockerfile"


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load(COMPOSE.read_text())


def test_compose_services_and_profiles(compose):
    services = compose["services"]
    assert set(services) == {"router", "mu-service", "loadtest"}
    router = services["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert "7447:7447" in router["ports"]
    assert router["command"] == ["-c", "/etc/zenoh/router.json5"]
    assert "./zenoh/router-secure.json5:/etc/zenoh/router.json5:ro" in router["volumes"]  # the secure default
    svc = services["mu-service"]
    assert svc["build"] == {"context": "..", "dockerfile": "docker/Dockerfile"}
    assert "router" in svc["depends_on"]
    assert "profiles" not in svc and "profiles" not in router
    assert services["loadtest"]["profiles"] == ["loadtest"]
    assert services["loadtest"]["entrypoint"] == ["mu-loadtest"]
    assert services["loadtest"]["depends_on"]["mu-service"]["condition"] == "service_healthy"
    assert "mu-state" in compose["volumes"]


@pytest.mark.parametrize("name", ["compose.yaml", "compose.local-dev.yaml"])
def test_compose_service_command_mounts_and_client_mode(name):
    compose = yaml.safe_load((DOCKER / name).read_text())
    svc = compose["services"]["mu-service"]
    args = parse_args(svc["command"])  # the real CLI accepts it
    mounts = {v.split(":")[1]: v.split(":")[0] for v in svc["volumes"]}
    assert args.state_dir in mounts and mounts[args.state_dir].startswith("mu-state")  # the named state volume
    assert mounts["/srv/maps"] == "../maps"
    for m in args.map:
        assert m.startswith("/srv/maps/") and (ROOT / "maps" / m.removeprefix("/srv/maps/")).is_file()
    if name == "compose.yaml":  # the config, with the planner's password, is a secret
        targets = {s if isinstance(s, str) else s["target"] for s in svc["secrets"]}
        assert args.zenoh_config == "/run/secrets/mu-zenoh.json5" and "mu-zenoh.json5" in targets
        conf = zenoh.Config.from_file(str(ZCONF / "client-secure.json5"))  # the template of it
        assert json.loads(conf.get_json("connect/endpoints")) == ["tls/router:7447"]
    else:
        conf = zenoh.Config.from_file(str(DOCKER / mounts[args.zenoh_config]))
        assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/router:7447"]
    assert json.loads(conf.get_json("mode")) == "client"
    # every host path mounted by any service exists
    for s in compose["services"].values():
        for v in s.get("volumes", []):
            host = v.split(":")[0]
            if host.startswith("."):
                assert (DOCKER / host).exists(), host
    loadtest = compose["services"]["loadtest"]["command"]
    out = subprocess.run([sys.executable, "-m", "mu_client.loadtest", "--help"], capture_output=True, text=True)
    for flag in (a for a in loadtest if a.startswith("--")):
        assert flag in out.stdout, flag


@pytest.mark.parametrize("path", sorted(ZCONF.glob("*.json5")), ids=lambda p: p.name)
def test_every_zenoh_config_loads(path):
    conf = zenoh.Config.from_file(str(path))
    mode = json.loads(conf.get_json("mode"))
    assert mode == ("router" if path.name.startswith("router") else "client")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    if mode == "router":
        assert json.loads(conf.get_json("listen/endpoints"))
    else:
        assert json.loads(conf.get_json("connect/endpoints"))


def test_example_configs_cover_plain_tls_usrpwd_and_acl():
    acl = json.loads(zenoh.Config.from_file(str(ZCONF / "router-acl.json5")).get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["mapper"]["usernames"] == ["mapper"]
    rules = {r["id"]: r for r in acl["rules"]}
    # only the mapper's policy lets puts or queries onto mu/maps/*/update
    for pol in acl["policies"]:
        for rid in pol["rules"]:
            r = rules[rid]
            touches_update = any("update" in k or k.endswith("**") for k in r["key_exprs"])
            if touches_update and r["permission"] == "allow" and "ingress" in r["flows"] \
                    and {"put", "query"} & set(r["messages"]):
                assert pol["subjects"] in (["mapper"], ["planner"]), (pol, rid)
    robots = next(p for p in acl["policies"] if p["subjects"] == ["robots"])
    queries = [k for rid in robots["rules"] for k in rules[rid]["key_exprs"]
               if "query" in rules[rid]["messages"] and "ingress" in rules[rid]["flows"]]
    # robots query plans, info and path validity only: on the shared keys, or on one replica's keys
    assert sorted(queries) == ["mu/maps/*/info", "mu/maps/*/plan", "mu/maps/*/validate",
                               "mu/replicas/*/maps/*/info", "mu/replicas/*/maps/*/plan",
                               "mu/replicas/*/maps/*/validate"]
    tls = json.loads(zenoh.Config.from_file(str(ZCONF / "router-tls.json5")).get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] and tls["listen_certificate"]
    usr = json.loads(zenoh.Config.from_file(str(ZCONF / "router-usrpwd.json5")).get_json("transport/auth/usrpwd"))
    assert usr["dictionary_file"] == "/etc/zenoh/users.txt"
    plain = zenoh.Config.from_file(str(ZCONF / "router.json5"))
    assert json.loads(plain.get_json("listen/endpoints")) == ["tcp/[::]:7447"]


def dockerfile_stages() -> list[list[str]]:
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    stages: list[list[str]] = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.upper().startswith("FROM "):
            stages.append([])
        if stages:
            stages[-1].append(line)
    return stages


def test_dockerfile_is_multi_stage_non_root_and_health_checked():
    stages = dockerfile_stages()
    assert len(stages) >= 2 and all(" AS " in s[0].upper() for s in stages)
    final = stages[-1]
    users = [line.split()[1] for line in final if line.upper().startswith("USER ")]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    health = [line for line in final if line.upper().startswith("HEALTHCHECK ")]
    assert len(health) == 1 and "mu-plan --check" in health[0]
    entry = [line for line in final if line.upper().startswith("ENTRYPOINT ")]
    assert entry == ['ENTRYPOINT ["mu-service"]']
    cmd = json.loads(next(line for line in final if line.upper().startswith("CMD "))[4:])
    args = parse_args(cmd)
    assert args.state_dir == "/var/lib/mu/state" and args.zenoh_config == "/run/secrets/mu-zenoh.json5"
    # nothing from the build stage but wheels; every COPY source exists in the context
    for stage in stages:
        for line in stage:
            if line.upper().startswith("COPY ") and "--from" not in line:
                for src in line.split()[1:-1]:
                    assert (ROOT / src).exists(), src
    assert any("--mount=type=bind,from=build" in line for line in final)


def test_health_check_command_against_a_real_service(tmp_path):
    """The image's HEALTHCHECK command (mu-plan --check) with a client config."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    conf = derive_config(ZCONF / "robot.json5", tmp_path / "robot.json",
                         {"connect/endpoints": [ep], "connect/timeout_ms": 0, "connect/exit_on_failure": False})

    def check(map_name: str, wait: str = "5") -> int:
        return subprocess.run(["mu-plan", "--check", "--map", map_name, "--zenoh-config", str(conf),
                               "--timeout", "5", "--wait", wait], capture_output=True).returncode

    assert check("cave", wait="1") != 0  # no service yet
    hub_conf = zenoh.Config()
    hub_conf.insert_json5("mode", '"peer"')
    hub_conf.insert_json5("scouting/multicast/enabled", "false")
    hub_conf.insert_json5("connect/endpoints", json.dumps([ep]))
    hub = zenoh.open(hub_conf)
    tokens = Tokens(hub)
    svc = Service(["--map", str(ROOT / "maps" / "cave.png"), "--listen", ep, "--log-level", "WARNING"],
                  tmp_path / "service.log")
    try:
        svc.wait_ready(tokens, 0)
        assert check("cave") == 0
        assert check("atlantis") == 3
    finally:
        rc = svc.stop()
        tokens.close()
        hub.close()
    assert rc == 0, svc.output()
