"""deploy/: the compose files and the shared config describe processes that actually start.

There is no Docker engine here, so the compose files are checked the way compose would read them
(YAML, anchors and merge keys, ${VAR:-default} from deploy/.env) and every container's command is
run as ``t2h <command> --print-config`` with the container's environment and deploy/t2h.toml: a
typo in a key, an option or a service name fails here instead of on the lab machine.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest
import yaml

from t2h.services.cli import COMMANDS

from .util import ROOT

DEPLOY = ROOT / "deploy"
OVERLAYS = ["compose.sim.yaml", "compose.hardware.yaml", "compose.wan.yaml"]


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


@pytest.mark.parametrize("overlays", [[], ["compose.sim.yaml"], ["compose.hardware.yaml"], ["compose.wan.yaml"]])
def test_every_container_command_is_valid(overlays):
    services = merged("compose.yaml", *overlays)
    assert {"router", "sensor", "haptics", "autonomy", "commander", "quest-bridge"} <= set(services)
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
    assert services["router"]["ports"] == [f"{env['ZENOH_PORT']}:7447"]
    assert services["quest-bridge"]["ports"] == [f"{env['QUEST_PORT']}:10000"]


def test_shared_config_is_valid_for_every_service():
    for command in ("router", "sensor", "haptics", "autonomy", "commander", "quest-bridge"):
        r = print_config([command], {})
        assert r.returncode == 0, f"{command}: {r.stderr}"
