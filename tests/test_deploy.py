"""deploy/: the compose files and the shared config describe processes that actually start.

There is no Docker engine here, so the compose files are checked the way compose would read them
(YAML, anchors and merge keys, ${VAR:-default} from deploy/.env) and every container's command is
run as ``t2h <command> --print-config`` with the container's environment and deploy/t2h.toml: a
typo in a key, an option or a service name fails here instead of on the lab machine.

The security rules are checked on the files too: no plain TCP published beyond the host's
loopback, every container logs in with its role's identity and mounts only its own secrets, and
the routers' access control (read by Zenoh itself) grants each key to exactly the identities
docs/deployment.md names. tests/test_sites.py checks the same rules in action, across namespaces.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest
import yaml
import zenoh

from t2h.services.cli import COMMANDS
from t2h.services.tools import certs

from .util import ROOT

DEPLOY = ROOT / "deploy"
#: What compose is run with: the robot site (alone or with an overlay) and the operator site.
STACKS = [["compose.yaml"], ["compose.yaml", "compose.sim.yaml"], ["compose.yaml", "compose.hardware.yaml"],
          ["compose.wan.yaml"]]


def dotenv() -> dict[str, str]:
    env = {}
    for line in (DEPLOY / ".env").read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            k, v = line.split("=", 1)
            env[k] = v
    return env


def substitute(text: str, env: dict[str, str]) -> str:
    def one(m: re.Match) -> str:
        name, default = m.group(1), m.group(3)
        if name not in env and default is None:
            raise AssertionError(f"${{{name}}} has no value in deploy/.env and no default")
        return env.get(name, default or "")
    return re.sub(r"\$\{([A-Z_][A-Z0-9_]*)(:-([^}]*))?\}", one, text.replace("$$", "\0")).replace("\0", "$")


def load(name: str) -> dict:
    return yaml.safe_load(substitute((DEPLOY / name).read_text(), dotenv()))


def merged(*names: str) -> dict:
    """Compose's merge of overlays, as far as these files use it (service keys replace)."""
    out: dict = {}
    for n in names:
        for svc, spec in (load(n).get("services") or {}).items():
            out.setdefault(svc, {}).update(spec)
    return out


def print_config(command: list[str], environment: dict) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("T2H_")}
    env.update({k: str(v) for k, v in environment.items()})
    env["T2H_CONFIG"] = str(DEPLOY / "t2h.toml")
    return subprocess.run([sys.executable, "-m", "t2h", *command, "--print-config"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("stack", STACKS, ids=lambda s: "+".join(s))
def test_every_container_command_is_valid(stack):
    services = merged(*stack)
    expected = {"router", "quest-bridge"} if stack == ["compose.wan.yaml"] else {
        "router", "sensor", "haptics", "autonomy", "commander", "quest-bridge"}
    assert expected <= set(services)
    for name, spec in services.items():
        if "profiles" in spec and "command" not in spec:
            continue  # switched off at this site
        command = spec["command"]
        assert command[0] in COMMANDS, f"{name}: unknown t2h command {command[0]}"
        if command[0] not in {"router", "sensor", "haptics", "autonomy", "commander", "quest-bridge", "world"}:
            continue
        if command[0] == "world" and "world" not in COMMANDS:
            pytest.fail("compose.sim.yaml starts `t2h world`, which does not exist")
        r = print_config(command, spec.get("environment") or {})
        assert r.returncode == 0, f"{name}: {' '.join(command)}\n{r.stderr}"
        cfg = json.loads(r.stdout)
        if name == "router":
            assert cfg["router"]["listen"] and cfg["router"]["listen"][0].endswith(":7447")
        elif spec.get("network_mode") == "host":  # outside compose's network: the host's published port
            assert cfg["zenoh"]["connect"] == [f"tcp/127.0.0.1:{dotenv()['ZENOH_PORT']}"], name
        else:
            assert cfg["zenoh"]["connect"] == ["tcp/router:7447"], f"{name} does not reach the router"


def test_healthchecks_use_existing_service_names():
    services = load("compose.yaml")["services"]
    for name, spec in services.items():
        test = spec["healthcheck"]["test"]
        assert test[0] in ("CMD", "CMD-SHELL")
        if name == "router":
            assert "--router" in test
        else:
            assert spec["environment"]["T2H_SERVICE"] == name.replace("-", "_")


def test_ports_come_from_dotenv():
    env = dotenv()
    services = load("compose.yaml")["services"]
    assert services["router"]["ports"] == [f"127.0.0.1:{env['ZENOH_PORT']}:7447", f"{env['ZENOH_TLS_PORT']}:7448"]
    assert services["quest-bridge"]["ports"] == [f"{env['QUEST_PORT']}:10000"]
    assert "ports" not in load("compose.wan.yaml")["services"]["router"]  # the operator site only dials out


def _router_listen(spec: dict) -> list[str]:
    cmd = spec["command"]
    for i, a in enumerate(cmd):
        if a == "--set" and cmd[i + 1].startswith("router.listen="):
            return json.loads(cmd[i + 1].split("=", 1)[1])
    return []


@pytest.mark.parametrize("stack", STACKS, ids=lambda s: "+".join(s))
def test_plain_tcp_is_never_published_beyond_loopback(stack):
    services = merged(*stack)
    router = services["router"]
    listen = _router_listen(router)
    plain_ports = {ep.rsplit(":", 1)[1] for ep in listen if ep.startswith("tcp/")}
    tls_ports = {ep.rsplit(":", 1)[1] for ep in listen if ep.startswith("tls/")}
    assert plain_ports, "the services' private plain-TCP port"
    for name, spec in services.items():
        for mapping in spec.get("ports") or []:
            parts = str(mapping).split(":")
            container = parts[-1].split("/")[0]
            if name == "router" and container in plain_ports:
                assert len(parts) == 3 and parts[0] == "127.0.0.1", f"{name} publishes plain TCP on {mapping}"
            elif name == "router":
                assert container in tls_ports, f"{name} publishes {mapping}, which is not a TLS endpoint"
    if tls_ports:  # a router reachable from outside authenticates with its file (mTLS, users, ACL)
        assert "router.config_file" in " ".join(router["command"])


@pytest.mark.parametrize("stack", STACKS, ids=lambda s: "+".join(s))
def test_every_container_logs_in_with_its_role_and_mounts_only_its_secrets(stack):
    services = merged(*stack)
    made = {f"{leaf.stem}{sfx}.pem" for leaf in certs.leaves(["localhost"]) for sfx in ("", "-key")}
    made |= {"ca.pem", "robot-site-users.txt", "operator-site-users.txt"} | {f"{u}.password" for u in certs.USERS}
    operator_site = stack == ["compose.wan.yaml"]
    for name, spec in services.items():
        env = spec.get("environment") or {}
        role = "operator" if operator_site or name == "quest-bridge" else "robot"
        assert env.get("T2H_ZENOH__USER") == role, name
        assert env.get("T2H_ZENOH__PASSWORD_FILE") == f"/etc/t2h/certs/{role}.password", name
        mounts = [v.split(":")[0] for v in spec.get("volumes") or []]
        assert f"./certs/{role}.password" in mounts, name
        for m in mounts:
            assert m != "./certs" and not m.endswith("ca-key.pem"), f"{name} mounts {m}"
            if m.startswith("./certs/"):
                assert m.removeprefix("./certs/") in made, f"{name} mounts {m}, which t2h certs does not make"
        others = [m for m in mounts if m.endswith(".password") and m != f"./certs/{role}.password"]
        assert others == [], f"{name} mounts another role's password: {others}"


# ---- the routers' access control, as Zenoh reads it -------------------------------------------------


def acl(site: str) -> dict:
    conf = zenoh.Config.from_file(str(DEPLOY / f"zenoh-{site}.json5"))  # Zenoh's own schema check
    return json.loads(conf.get_json("access_control"))


def who_may(a: dict, message: str, flow: str, key: str) -> set[str]:
    """The subjects some allow rule grants ``message`` on ``key`` in ``flow`` (there are no deny rules)."""
    rules = {r["id"]: r for r in a["rules"]}
    out = set()
    for pol in a["policies"]:
        for rid in pol["rules"]:
            r = rules[rid]
            if message in r["messages"] and flow in (r.get("flows") or ["ingress", "egress"]) and any(
                    zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"]):
                out |= set(pol["subjects"])
    return out


@pytest.mark.parametrize("site", ["robot", "operator"])
def test_access_control_is_on_default_deny_and_by_identity(site):
    a = acl(site)
    assert a["enabled"] is True and a["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in a["rules"])
    for subject in a["subjects"]:
        # an identity proven by a password or a certificate, never an address or an interface alone
        assert subject.get("usernames") or subject.get("cert_common_names"), subject
        assert not subject.get("interfaces") and not subject.get("zids"), subject
    conf = zenoh.Config.from_file(str(DEPLOY / f"zenoh-{site}.json5"))
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"].endswith("/ca.pem")
    assert json.loads(conf.get_json("transport/auth/usrpwd"))["dictionary_file"]


def test_robot_router_grants_each_key_to_exactly_its_identities():
    a = acl("robot")
    subjects = {s["id"]: s for s in a["subjects"]}
    assert subjects["robot_site"]["link_protocols"] == ["tcp"]  # the robot's password is no use over TLS
    assert subjects["operator_remote"]["cert_common_names"] == [certs.OPERATOR_CN]
    assert subjects["operator_remote"]["usernames"] == ["operator"]
    operator, robot = {"operator_local", "operator_remote"}, {"robot_site"}
    p = "t2h/panda/"
    expect = {
        # who may publish
        ("put", "ingress", p + "operator/right/controller"): operator,
        ("put", "ingress", p + "ctl/robot/estop"): operator | robot,       # the E-stop of a person at the robot
        ("query", "ingress", p + "ctl/robot/estop"): operator | robot,
        ("put", "ingress", p + "ctl/haptics/calibrate"): operator | robot,  # the commander relays the B button
        ("put", "ingress", p + "ctl/autonomy/enable"): operator | robot,
        ("put", "ingress", p + "ctl/robot/tighten"): operator | robot,      # the autonomy's request
        ("put", "ingress", p + "haptics/feedback"): robot,
        ("put", "ingress", p + "tactile/left/frame"): robot,
        ("put", "ingress", p + "robot/state"): robot,
        ("put", "ingress", p + "autonomy/state"): robot,
        ("put", "ingress", p + "sim/contact/left"): robot,
        ("put", "ingress", p + "health/quest_bridge/quest_bridge"): operator | robot,
        ("put", "ingress", p + "health/commander/commander"): robot,
        ("liveliness_token", "ingress", p + "alive/haptics/haptics"): robot,
        ("liveliness_token", "ingress", p + "alive/quest_bridge/quest_bridge"): operator | robot,
        # who may read
        ("declare_subscriber", "ingress", p + "haptics/feedback"): operator | robot | {"viewer"},
        ("declare_subscriber", "ingress", p + "robot/state"): operator | robot | {"viewer"},
        ("declare_subscriber", "ingress", p + "tactile/left/frame"): robot,  # raw frames stay at the robot site
        ("declare_subscriber", "ingress", p + "operator/right/controller"): robot,
        ("put", "egress", p + "tactile/left/frame"): robot,
        ("put", "egress", p + "haptics/feedback"): operator | robot | {"viewer"},
        ("put", "egress", p + "ctl/robot/estop"): robot,
        ("declare_liveliness_subscriber", "ingress", p + "alive/haptics/haptics"): operator | robot | {"viewer"},
    }
    got = {k: who_may(a, *k) for k in expect}
    assert got == expect


def test_operator_router_takes_commands_only_from_its_own_site():
    a = acl("operator")
    subjects = {s["id"]: s for s in a["subjects"]}
    assert subjects["robot_site"]["cert_common_names"] == [certs.ROBOT_SITE_CN]
    local, robot = {"operator_local"}, {"robot_site"}
    p = "t2h/panda/"
    expect = {
        ("put", "ingress", p + "operator/right/controller"): local,
        ("put", "ingress", p + "ctl/robot/estop"): local,
        ("put", "egress", p + "operator/right/controller"): local | robot,
        ("put", "ingress", p + "haptics/feedback"): robot,
        ("put", "ingress", p + "robot/state"): robot,
        ("put", "ingress", p + "tactile/left/frame"): set(),
        ("put", "egress", p + "haptics/feedback"): local,
        ("declare_subscriber", "ingress", p + "tactile/left/frame"): set(),
        ("liveliness_token", "ingress", p + "alive/haptics/haptics"): robot,
        ("liveliness_token", "ingress", p + "alive/quest_bridge/quest_bridge"): local | robot,
    }
    got = {k: who_may(a, *k) for k in expect}
    assert got == expect


def test_shared_config_is_valid_for_every_service():
    for command in ("router", "sensor", "haptics", "autonomy", "commander", "quest-bridge"):
        r = print_config([command], {})
        assert r.returncode == 0, f"{command}: {r.stderr}"
