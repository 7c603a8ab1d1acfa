"""deploy/: the compose files, the image and the shared config, checked as files (fast, no engine).

The compose files are read the way compose reads them (YAML, anchors and merge keys,
${VAR:-default} from deploy/.env; podman-compose's own `config` and Docker Compose's loader,
compose-go through tests/composeconfig, must agree) and every container's
command is run as ``t2h <command> --print-config`` with the container's environment and
deploy/t2h.toml: a typo in a key, an option or a service name fails here instead of on the lab
machine. The files use only what Docker Compose and podman-compose both implement; every service
runs the one image, built (never pulled), with a restart policy and the cheap healthcheck; the
hardware overlay passes the DIGITs by their serial names (deploy/99-t2h-digit.rules); the
Dockerfile's runtime stage is non-root without test or plotting packages; .dockerignore sends only
what the Dockerfile copies. tests/test_compose.py builds and runs all of it under a real engine.

The security rules are checked on the files too: no plain TCP published beyond the host's
loopback, every container logs in with its role's identity and mounts only its own secrets, and
the routers' access control (read by Zenoh itself) grants each key to exactly the identities
docs/deployment.md names. tests/test_sites.py checks the same rules in action, across namespaces.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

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


def print_config(command: list[str], environment: dict, entrypoint: list[str] | None = None
                 ) -> subprocess.CompletedProcess:
    """``t2h <command> --print-config`` as the container would run it (``entrypoint``: a
    ``python3 -c CODE`` that execs ``t2h`` with its own arguments first, given the command's)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("T2H_")}
    env.update({k: str(v) for k, v in environment.items()})
    env["T2H_CONFIG"] = str(DEPLOY / "t2h.toml")
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])  # this venv's t2h
    if entrypoint is not None:
        assert entrypoint[:2] == ["python3", "-c"], entrypoint
        argv = [sys.executable, "-c", entrypoint[2], *command, "--print-config"]
    else:
        argv = [sys.executable, "-m", "t2h", *command, "--print-config"]
    return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("stack", STACKS, ids=lambda s: "+".join(s))
def test_every_container_command_is_valid(stack):
    services = merged(*stack)
    expected = {"router", "quest-bridge"} if stack == ["compose.wan.yaml"] else {
        "router", "sensor", "haptics", "autonomy", "commander", "console", "quest-bridge"}
    assert expected <= set(services)
    for name, spec in services.items():
        command = spec["command"]
        if "entrypoint" not in spec:
            assert command[0] in COMMANDS, f"{name}: unknown t2h command {command[0]}"
        r = print_config(command, spec.get("environment") or {}, spec.get("entrypoint"))
        assert r.returncode == 0, f"{name}: {' '.join(command)}\n{r.stderr}"
        cfg = json.loads(r.stdout)
        assert cfg["health_file"] == "/tmp/t2h-health", f"{name}: its healthcheck reads that file"
        if name == "router":
            assert cfg["router"]["listen"] and cfg["router"]["listen"][0].endswith(":7447")
        elif spec.get("network_mode") == "host":  # outside compose's network: the host's published port
            assert cfg["zenoh"]["connect"] == [f"tcp/127.0.0.1:{dotenv()['ZENOH_PORT']}"], name
        else:
            assert cfg["zenoh"]["connect"] == ["tcp/router:7447"], f"{name} does not reach the router"


def test_sim_commander_starts_open_around_the_sim_object():
    """What `t2h up --sim` does: the kinematic robot starts where the grasp scene puts the gripper."""
    from t2h.services.sim import objects
    from t2h.services.sim.scene import make_scene

    spec = merged("compose.yaml", "compose.sim.yaml")["commander"]
    for obj in ("plum", "grape"):  # .env's object, and another one: SIM_OBJECT is all it takes
        r = print_config([obj], spec["environment"], spec["entrypoint"])
        assert r.returncode == 0, r.stderr
        cfg = json.loads(r.stdout)["commander"]
        start = make_scene("grasp").gripper_start(objects.get(obj))
        assert cfg["backend"] == "kinematic"
        assert cfg["kinematic"]["start_position_m"] == pytest.approx(list(start.position_m))
        assert cfg["kinematic"]["gripper_start_width_m"] == pytest.approx(start.width_m, abs=1e-4)
    assert spec["command"] == [dotenv()["SIM_OBJECT"]]


@pytest.mark.parametrize("stack", STACKS, ids=lambda s: "+".join(s))
def test_every_service_runs_the_one_image_with_a_healthcheck_and_a_restart_policy(stack):
    for name, spec in merged(*stack).items():
        assert spec["image"] == "t2h:latest", name
        # an image with no build would be pulled from a registry (and none has it)
        assert spec["build"]["context"] == ".." and spec["build"]["dockerfile"] == "deploy/Dockerfile", name
        assert spec["build"]["args"] == {"BASE": dotenv()["T2H_BASE_IMAGE"]}, name
        assert spec["restart"] == "unless-stopped", name
        hc = spec["healthcheck"]
        assert hc["test"] == ["CMD", "t2h-healthcheck"], name
        # the file is rewritten at 1 Hz and is stale after 3 s: a check every 5 s, 3 misses = 15 s
        assert hc["interval"] == "5s" and hc["retries"] == 3, name
        assert spec["environment"]["T2H_HEALTH_FILE"] == "/tmp/t2h-health", name


def test_ports_come_from_dotenv():
    env = dotenv()
    services = merged("compose.yaml", "compose.sim.yaml")
    assert services["router"]["ports"] == [f"127.0.0.1:{env['ZENOH_PORT']}:7447",
                                           f"{env['ZENOH_TLS_HOST']}:{env['ZENOH_TLS_PORT']}:7448"]
    assert services["console"]["ports"] == [f"{env['CONSOLE_HOST']}:{env['CONSOLE_PORT']}:8090"]
    operator_site = load("compose.wan.yaml")["services"]
    # the operator site only dials out: its router's plain port is for the bridge on the host's loopback
    assert operator_site["router"]["ports"] == [f"127.0.0.1:{env['ZENOH_PORT']}:7447"]
    # The bridge on the host's network (it admits a headset by its address, which a published port
    # would hide), listening on QUEST_HOST:QUEST_PORT of the host itself
    for bridge in (services["quest-bridge"], operator_site["quest-bridge"]):
        assert bridge["network_mode"] == "host" and "ports" not in bridge
        r = print_config(bridge["command"], bridge["environment"])
        assert r.returncode == 0, r.stderr
        cfg = json.loads(r.stdout)
        assert cfg["quest_bridge"]["host"] == env["QUEST_HOST"] and cfg["quest_bridge"]["port"] == int(env["QUEST_PORT"])
        assert cfg["quest_bridge"]["allow_loopback"] and cfg["quest_bridge"]["pairing"] and not cfg["quest_bridge"]["allow"]
    # the headset's port and the page without login are on the host's loopback unless asked otherwise
    assert env["QUEST_HOST"] == "127.0.0.1" and env["CONSOLE_HOST"] == "127.0.0.1"


#: What the compose files may use: the keys Docker Compose and podman-compose both implement.
PORTABLE_SERVICE_KEYS = {"image", "build", "command", "entrypoint", "environment", "volumes", "ports", "healthcheck", "restart",
                         "stop_signal", "stop_grace_period", "depends_on", "profiles", "devices", "group_add",
                         "network_mode", "cap_add", "ulimits", "networks"}
PORTABLE_TOP_KEYS = {"name", "services", "volumes", "networks"}
PORTABLE_HEALTHCHECK_KEYS = {"test", "interval", "timeout", "retries", "start_period"}


@pytest.mark.parametrize("name", ["compose.yaml", "compose.sim.yaml", "compose.hardware.yaml", "compose.wan.yaml"])
def test_compose_files_use_only_what_both_engines_implement(name):
    doc = load(name)
    assert {k for k in doc if not k.startswith("x-")} <= PORTABLE_TOP_KEYS, name
    for svc, spec in doc["services"].items():
        assert set(spec) <= PORTABLE_SERVICE_KEYS, f"{name} {svc}: {set(spec) - PORTABLE_SERVICE_KEYS}"
        assert set(spec.get("healthcheck") or {}) <= PORTABLE_HEALTHCHECK_KEYS, f"{name} {svc}"
        for dep in (spec.get("depends_on") or {}).values():
            assert set(dep) == {"condition"}, f"{name} {svc}"
    # no container_name (PORTABLE_SERVICE_KEYS): names come from the project, so that two projects
    # (a test run, the WAN pair) can run side by side


def test_podman_compose_reads_every_stack_as_these_tests_do():
    """podman-compose's own parse and merge of each stack (interpolation from deploy/.env, anchors,
    overlays, profiles): the services and their commands and images are those the checks above read."""
    pc = shutil.which("podman-compose") or str(Path(sys.executable).parent / "podman-compose")
    assert Path(pc).exists(), "podman-compose is missing (the compose extra; make test installs it)"
    for stack in STACKS:
        args = [a for n in stack for a in ("-f", str(DEPLOY / n))]
        env = {k: v for k, v in os.environ.items() if k not in dotenv()}  # deploy/.env decides
        r = subprocess.run([pc, *args, "--profile", "operator", "config"], cwd=ROOT, capture_output=True,
                           text=True, timeout=60, env=env)
        assert r.returncode == 0, r.stderr
        got = yaml.safe_load(r.stdout)["services"]
        want = merged(*stack)
        assert set(got) == set(want), stack
        for svc, spec in want.items():
            assert got[svc]["command"] == spec["command"], (stack, svc)
            assert got[svc]["image"] == spec["image"], (stack, svc)
            assert got[svc]["healthcheck"]["test"] == spec["healthcheck"]["test"], (stack, svc)


def test_docker_compose_reads_every_stack_as_these_tests_do():
    """Docker Compose's own reading of each stack, with no Docker here: tests/composeconfig prints
    what `docker compose config` does, made by compose-go (the library Docker Compose loads files
    with; `make test` builds it): deploy/.env, the Compose Specification's schema (an unknown or
    misspelt key fails), the overlays merged, profiles, and the model's consistency."""
    tool = Path(sys.executable).parent / "compose-config"
    assert tool.exists(), "tests/composeconfig is not built (make compose-config)"
    env = {k: v for k, v in os.environ.items() if k not in dotenv() and not k.startswith(("T2H_", "COMPOSE_"))}
    for stack in STACKS:
        r = subprocess.run([str(tool), "-profile", "operator", *stack], cwd=DEPLOY, capture_output=True, text=True,
                           timeout=60, env=env)
        assert r.returncode == 0, f"{stack}: {r.stderr}"
        assert "level=warning" not in r.stderr, f"{stack}: {r.stderr}"  # e.g. a variable without a value
        got = json.loads(r.stdout)["services"]
        want = merged(*stack)
        assert set(got) == set(want), stack
        for svc, spec in want.items():
            for key in ("command", "entrypoint", "image", "restart", "devices"):
                g = got[svc].get(key)
                if key == "devices" and g:
                    g = [f"{d['source']}:{d['target']}" for d in g]
                assert g == spec.get(key), (stack, svc, key)
            assert got[svc]["healthcheck"]["test"] == spec["healthcheck"]["test"], (stack, svc)
            assert got[svc]["build"]["dockerfile"] == "deploy/Dockerfile", (stack, svc)
            assert got[svc]["build"]["context"] == str(ROOT), (stack, svc)
            # every published port as Docker reads it: on loopback, but for the router's TLS port
            for port in got[svc].get("ports") or []:
                assert port["host_ip"] == "127.0.0.1" or (svc, port["target"]) == ("router", 7448), (stack, svc, port)


def test_hardware_overlay_passes_each_digit_by_its_serial_name():
    env = dotenv()
    sensor = merged("compose.yaml", "compose.hardware.yaml")["sensor"]
    ids = tomllib.loads((DEPLOY / "t2h.toml").read_text())["sensor"]["ids"]
    serial = {"left": env["DIGIT_LEFT"], "right": env["DIGIT_RIGHT"]}
    assert sorted(ids) == sorted(serial)
    names = [f"/dev/digit-{serial[i]}" for i in ids]
    assert sorted(sensor["devices"]) == sorted(f"{n}:{n}" for n in names)  # nothing else of the host's /dev
    r = print_config(sensor["command"], sensor["environment"])
    assert r.returncode == 0, r.stderr
    cfg = json.loads(r.stdout)["sensor"]
    for i in ids:
        assert cfg["per_sensor"][i]["device"] == f"/dev/digit-{serial[i]}", i
        assert cfg["per_sensor"][i]["driver"] == "digit", i
    text = "\n".join((DEPLOY / n).read_text() for n in ("compose.yaml", "compose.sim.yaml", "compose.hardware.yaml"))
    assert "/dev/video" not in text  # the kernel's numbers change across reboots; serials do not


def test_udev_rule_names_each_digit_by_its_serial():
    rules = [line for line in (DEPLOY / "99-t2h-digit.rules").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    naming = [r for r in rules if "SYMLINK" in r]
    assert len(naming) == 1
    keys = dict(re.findall(r'([A-Z]+(?:\{[^}]*\})?)(?:==|\+=|=)"([^"]*)"', naming[0]))
    assert keys["SUBSYSTEM"] == "video4linux"
    assert keys["ATTRS{idVendor}"] == "2833" and keys["ATTRS{idProduct}"] == "0209"  # a DIGIT: USB 2833:0209
    assert keys["ATTR{index}"] == "0"  # the capture node, not the UVC metadata node
    assert keys["ENV{ID_SERIAL_SHORT}"] == "?*"
    assert keys["SYMLINK"] == "digit-$env{ID_SERIAL_SHORT}"
    assert keys["GROUP"] == "video" and keys["MODE"] == "0660"  # not world-readable


def _dockerfile() -> str:
    return (DEPLOY / "Dockerfile").read_text().replace("\\\n", " ")


def test_dockerfile_runtime_image_is_non_root_with_only_the_services_extras():
    text = _dockerfile()
    assert re.search(r"^ARG BASE=docker\.io/library/python:3\.12-slim$", text, re.M)
    assert dotenv()["T2H_BASE_IMAGE"] == "docker.io/library/python:3.12-slim"
    runtime = re.split(r"^FROM ", text, flags=re.M)[-1]
    assert runtime.startswith("python\n")  # the base again, with only the virtual environment copied in
    assert re.search(r"^USER t2h$", runtime, re.M) and "useradd --system --uid 10001" in runtime
    assert "--from=venv /opt/t2h /opt/t2h" in runtime and "--from=build /opt/t2h-app /opt/t2h-app" in runtime
    extras = re.search(r"^ARG EXTRAS=(.*)$", text, re.M).group(1).split(",")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    optional = project["optional-dependencies"]
    assert set(extras) <= set(optional) and not {"test", "plot", "sim-robot", "compose"} & set(extras)
    # and no plotting, test or simulator package comes in by way of the extras it does install
    reqs = " ".join(project["dependencies"] + [d for e in extras for d in optional[e]])
    for absent in ("matplotlib", "pytest", "ruff", "franky-sim", "mujoco", "playwright"):
        assert absent not in reqs, absent


def test_dockerignore_sends_only_what_the_dockerfile_copies():
    lines = [line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    assert lines[0] == "*"  # everything out, then only what the image needs back in
    included = {line[1:].rstrip("/") for line in lines if line.startswith("!")}
    for must_stay_out in (".venv", ".git", "deploy/certs", "out", "build", "tests", "docs"):
        assert not any(must_stay_out == i or must_stay_out.startswith(i + "/") for i in included), must_stay_out
    sources = []
    for m in re.finditer(r"^COPY (?!--from)(.+)$", _dockerfile(), re.M):
        sources += m.group(1).split()[:-1]
    assert sources
    for src in sources:
        src = src.rstrip("/")
        assert any(src == i or src.startswith(i + "/") for i in included), f"COPY {src} is not in the build context"


def test_podman_settings_are_the_ones_this_machine_needs():
    conf = tomllib.loads((DEPLOY / "containers.conf").read_text())
    assert conf["engine"]["runtime"] == "runc" and conf["engine"]["cgroup_manager"] == "cgroupfs"
    assert conf["containers"]["default_ulimits"] == ["nofile=1024:1024", "nproc=1024:1024"]
    assert conf["network"]["network_backend"] == "netavark"  # service names resolve (aardvark-dns)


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
        # a Quest bridge at this site serves its admin key (t2h quest-bridge pair); no other ctl key
        ("declare_queryable", "ingress", p + "ctl/quest_bridge/admin"): robot | {"operator_local"},
        ("declare_subscriber", "ingress", p + "ctl/quest_bridge/admin"): robot | {"operator_local"},
        ("reply", "ingress", p + "ctl/quest_bridge/admin"): robot | {"operator_local"},
        ("query", "egress", p + "ctl/quest_bridge/admin"): robot | {"operator_local"},
        ("query", "ingress", p + "ctl/quest_bridge/admin"): operator | robot,
        ("declare_queryable", "ingress", p + "ctl/robot/estop"): robot,
        ("reply", "ingress", p + "ctl/robot/estop"): robot,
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
        # the local bridge serves its admin key; local tools ask it
        ("declare_queryable", "ingress", p + "ctl/quest_bridge/admin"): local | robot,
        ("reply", "ingress", p + "ctl/quest_bridge/admin"): local | robot,
        ("query", "egress", p + "ctl/quest_bridge/admin"): local | robot,
        ("query", "ingress", p + "ctl/quest_bridge/admin"): local,
        ("declare_queryable", "ingress", p + "ctl/robot/estop"): robot,
    }
    got = {k: who_may(a, *k) for k in expect}
    assert got == expect


def test_shared_config_is_valid_for_every_service():
    for command in ("router", "sensor", "haptics", "autonomy", "commander", "quest-bridge"):
        r = print_config([command], {})
        assert r.returncode == 0, f"{command}: {r.stderr}"


# ---- the healthcheck: a file the service rewrites, read by deploy/healthcheck.sh (no engine) -------------


def healthcheck(path: Path, max_age_s: int = 3) -> subprocess.CompletedProcess:
    return subprocess.run(["sh", str(DEPLOY / "healthcheck.sh"), str(path), str(max_age_s)], capture_output=True,
                          text=True, timeout=30)


def test_healthcheck_accepts_a_fresh_file_of_this_start_only(tmp_path):
    from t2h.services.runtime.healthfile import HealthFile

    f = tmp_path / "health"
    assert healthcheck(f).returncode == 1  # none yet
    hf = HealthFile(str(f))
    hf.beat({"service": "haptics", "state": "ok"})
    ok = healthcheck(f)
    assert ok.returncode == 0, ok.stdout
    assert json.loads(ok.stdout)["service"] == "haptics"
    born, wrote = f.read_text().splitlines()[0].split()
    # written by an earlier start of the container (another PID 1): refused, however young
    f.write_text(f"{int(born) + 1} {wrote}\n{{}}\n")
    assert healthcheck(f).returncode == 1
    f.write_text(f"{born} {float(wrote) - 10:.3f}\n{{}}\n")  # too old
    stale = healthcheck(f)
    assert stale.returncode == 1 and "old" in stale.stdout
    hf.clear()
    assert not f.exists() and healthcheck(f).returncode == 1


@pytest.mark.integration
def test_a_service_writes_its_health_file_while_it_reaches_its_router(make_settings, tmp_path):
    """What the compose healthchecks read: rewritten at each health tick, gone when the service stops."""
    from t2h.services.haptics.config import HapticsSettings
    from t2h.services.haptics.service import HapticsService

    from .util import wait_until

    f = tmp_path / "health"
    f.write_text("0 0\n{}\n")  # a predecessor's file: removed at start
    svc = HapticsService(make_settings(HapticsSettings, f'health_file="{f}"', "health_rate_hz=5")).start()
    try:
        wait_until(lambda: healthcheck(f).returncode == 0, timeout=10, what="a fresh health file")
        record = json.loads(healthcheck(f).stdout)
        assert record["service"] == "haptics" and record["router"]
        first = f.read_text()
        wait_until(lambda: f.read_text() != first, timeout=5, what="the file rewritten at the next tick")
    finally:
        svc.stop()
    assert not f.exists()


def test_healthcheck_costs_a_few_ms_of_cpu(tmp_path):
    import resource

    from t2h.services.runtime.healthfile import HealthFile

    f = tmp_path / "health"
    HealthFile(str(f)).beat({"service": "x"})
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    for _ in range(20):
        assert healthcheck(f).returncode == 0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_ms = (r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime) / 20 * 1000
    assert cpu_ms < 50, f"{cpu_ms:.1f} ms of CPU per check"
