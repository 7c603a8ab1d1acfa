"""The compose stack under a real container engine, as a lab runs it (`make compose-up`, deploy/compose.sh).

The engine is the one deploy/compose.sh picks: Docker Compose when a Docker daemon answers, else
podman + podman-compose with deploy/containers.conf (CI: podman, runc, netavark, debootstrap and
podman-compose, installed by `make test`). From a fresh clone of this repository:

- the image builds (its base built from Debian's packages when no registry has one and no base is
  here yet, reused when present), runs as a user of its own, and carries no test or plotting package;
- ``make compose-up``: the simulated stack (robot site + operator on one machine) comes up healthy,
  its healthcheck costs a few ms of CPU (``t2h health`` ~0.4 s), and only loopback ports are
  published. It is started once and shared by the tests below (each stack start costs ~20 s and
  both cores), the WAN pair's included;
- a Quest app speaking the real protocol (tests/quest_client.py) on the published port calibrates
  (B), squeezes the simulated plum (trigger) and feels it;
- the haptics container's process killed -> the restart policy brings it back, healthy, with the
  stored calibration (no new one), and the feel returns;
- the WAN pair: that stack as the robot site and an operator site as a second compose project on
  a network of its own, linked only by a gateway that forwards the robot router's TLS port; the
  app at the operator site feels the plum at the robot site, and a client on the operator network
  without credentials reaches nothing;
- last, ``make compose-down`` leaves no container, network, volume (or podman pod) behind.

Every container, network, volume and image is named after the run (tests/containers.py) and
removed at the end, also when a test fails; what a killed run left (no finalizer ran) is removed
at the start. The base image and the layer cache stay (warm runs).
Figures (build, up, restart times, image size, healthcheck CPU) go to out/test_compose.json.
"""
from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import re
import signal
import time
import urllib.request
from pathlib import Path

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import CalibrationStatus, RobotState
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.service import open_session

from .containers import LOCAL_BASE, Checkout, Engine, clean_env, remove_dead_runs, run_id
from .quest_client import QuestClient
from .util import ROOT, Collector, commander_has_stream, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(1800)]  # a cold first build: the base and the image

ROBOT = "panda"
SITE_SERVICES = {"router", "sensor", "haptics", "autonomy", "commander", "console", "world"}
#: What the host trusts, for pip inside the build (TLS-intercepting proxies: deploy/build-ca/README.md).
HOST_CA = "/etc/ssl/certs/ca-certificates.crt"
FIGURES: dict[str, object] = {}


def _save_figures() -> None:
    out = ROOT / "out"
    out.mkdir(exist_ok=True)
    (out / "test_compose.json").write_text(json.dumps(FIGURES, indent=1, sort_keys=True) + "\n")


# ---- the run: engine, clone, image --------------------------------------------------------------------


@pytest.fixture(scope="module")
def engine() -> Engine:
    e = Engine.detect()
    # what a killed run (no finalizer) left behind is removed first: its containers would still run
    FIGURES["dead_runs_removed"] = len(remove_dead_runs(e))
    return e


@pytest.fixture(scope="module")
def run() -> str:
    return run_id()


@pytest.fixture(scope="module")
def checkout(tmp_path_factory) -> Checkout:
    # robot-site: the name the operator site dials in the WAN pair (checked against the certificate)
    return Checkout.clone(tmp_path_factory.mktemp("clone") / "t2h", robot_hosts=["localhost", "robot-site"])


@pytest.fixture(scope="module")
def image(engine, run, checkout):
    name = f"localhost/{run}:latest"
    base_was_here = engine.exists("image", LOCAL_BASE) or engine.exists("image", "docker.io/library/python:3.12-slim")
    env = clean_env(T2H_IMAGE=name, **({"BUILD_CA": HOST_CA} if os.path.exists(HOST_CA) else {}))
    try:
        r = checkout.compose_sh("build", env=env, timeout=1500)
        FIGURES["build_s"] = round(r.elapsed_s, 1)
        FIGURES["build_base_was_here"] = base_was_here
        FIGURES["image_mb"] = round(int(engine.cli("image", "inspect", "--format", "{{.Size}}", name).stdout) / 1e6)
        yield name
    finally:
        if engine.exists("image", name):
            engine.cli("rmi", "-f", name, check=False)
        _save_figures()


def site_env(run: str, image: str, project: str, **extra: str) -> dict[str, str]:
    """deploy/compose.sh's environment for one project: its name, the run's image, free ports, the
    TLS port on loopback too (nothing of a test run listens beyond the host)."""
    ports = {k: str(free_port()) for k in ("QUEST_PORT", "CONSOLE_PORT", "ZENOH_PORT", "ZENOH_TLS_PORT")}
    return clean_env(T2H_IMAGE=image, T2H_PROJECT=project, ZENOH_TLS_HOST="127.0.0.1", T2H_UP_TIMEOUT_S="240",
                     **ports, **extra)


def observer(checkout: Checkout, env: dict[str, str]):
    """A Zenoh session of the test at the robot site, through the router's port on the host's
    loopback, as the operator (who may read the robot state and the calibration)."""
    return open_session(ZenohConfig(mode="client", connect=[f"tcp/127.0.0.1:{env['ZENOH_PORT']}"], user="operator",
                                    password_file=str(checkout.certs / "operator.password")))


@contextlib.contextmanager
def logs_kept_on_failure(engine: Engine, test: str, *projects: str):
    """A failing block leaves every container's log of ``projects`` in out/compose-logs/<test>/ (the
    containers are gone after compose-down; the log says what the services saw)."""
    try:
        yield
    except BaseException:
        dest = ROOT / "out" / "compose-logs" / test
        for project in projects:
            try:
                engine.save_logs(project, dest)
            except Exception as exc:  # the failure itself matters more than its logs
                print(f"could not save the logs of {project}: {exc}")
        print(f"container logs: {dest}")
        raise


def leftovers(engine: Engine, project: str) -> dict[str, list[str]]:
    return {k: v for k, v in engine.project(project).items() if v}


def down(engine: Engine, checkout: Checkout, stack: str, env: dict[str, str]) -> None:
    """compose-down, then anything of the project still there removed by name (a failed run)."""
    project = env["T2H_PROJECT"]
    try:
        checkout.compose_sh("down", stack, env=env, timeout=180)
    finally:
        left = engine.project(project)
        for c in left["containers"]:
            engine.cli("rm", "-f", c, check=False)
        for p in left.get("pods", []):
            engine.cli("pod", "rm", "-f", p, check=False)
        for v in left["volumes"]:
            engine.cli("volume", "rm", "-f", v, check=False)
        for n in left["networks"]:
            engine.cli("network", "rm", n, check=False)


# ---- the app's side ---------------------------------------------------------------------------------


class Loop:
    """The test's view of one running loop: the Quest app on the bridge's published port and a Zenoh
    observer at the robot site (robot state, calibration status)."""

    def __init__(self, session, quest_port: int):
        self.session = session
        self.robot = Collector(session, keys.robot_state(ROBOT), RobotState)
        self.calib = Collector(session, keys.calibration_status(ROBOT), CalibrationStatus)
        self.app = QuestClient("127.0.0.1", quest_port).connect()
        self.app.start_stream(72.0)
        self.open_width_m: float | None = None

    def close(self) -> None:
        self.app.close()
        for c in (self.robot, self.calib):
            c.close()

    def calibrated_since(self, t_ns: int) -> CalibrationStatus | None:
        return next((m for m in reversed(self.calib.msgs())
                     if m.state == "calibrated" and m.header.stamp_ns >= t_ns), None)

    def calibrate(self, timeout: float = 60) -> CalibrationStatus:
        """B pressed until the haptics service starts a calibration (the commander relays it), then
        released; the new calibration's result. The haptics service repeats its status (the last
        calibration's, freshly stamped) once a second: a new one is told by its state "calibrating"
        or by a calibration id other than the last one's."""
        commander_has_stream(self.robot, timeout=timeout)
        self.open_width_m = self.open_width_m or self.robot.last().gripper_width_m
        before = wait_until(self.calib.last, timeout=timeout, what="the haptics service's calibration status")
        t0 = time.time_ns()
        old_id = before.calibration_id if before is not None else None

        def new(m: CalibrationStatus) -> bool:
            return m.header.stamp_ns >= t0 and (m.state == "calibrating" or
                                                (m.state == "calibrated" and m.calibration_id != old_id))

        self.app.set_inputs("right", upper=True)
        wait_until(lambda: any(new(m) for m in self.calib.msgs()), timeout=timeout, what="the calibration to start")
        self.app.set_inputs("right", upper=False)
        return wait_until(lambda: next((m for m in reversed(self.calib.msgs())
                                        if new(m) and m.state == "calibrated"), None),
                          timeout=timeout, what="the calibration's result")

    def _hold(self, trigger: str, done, timeout: float, what: str):
        """Hold a trigger until ``done()``. A loaded machine can trip the commander's watchdog
        (100 ms without controller state); a held control then counts only after a release, so
        a gripper that stopped moving for a second (half a second after a watchdog stop) is let go
        and pressed again, as a person would. After a press the commander is given that long to
        answer: judged sooner, a stream with gaps would be re-pressed for ever and never move."""
        self.app.set_inputs("right", **{trigger: 1.0})
        seen = {"width": None, "since": time.monotonic()}

        def check():
            if v := done():
                return v
            r = self.robot.last()
            if r is None:
                return None
            idle_s = time.monotonic() - seen["since"]
            if seen["width"] is None or abs(r.gripper_width_m - seen["width"]) > 1e-4:
                seen["width"], seen["since"] = r.gripper_width_m, time.monotonic()
            elif idle_s > 1.0 or (r.mode == "watchdog" and idle_s > 0.5):
                self.app.set_inputs("right", **{trigger: 0.0})
                time.sleep(0.2)
                self.app.set_inputs("right", **{trigger: 1.0})
                seen["since"] = time.monotonic()
            return None

        t0 = time.monotonic()
        try:
            return wait_until(check, timeout=timeout, interval=0.05, what=what)
        except AssertionError as exc:  # what the app and the robot site saw meanwhile, to tell a stall from a fault
            r = self.robot.last()
            felt = [h.amplitude for h in self.app.haptics("right") if h.t >= t0]
            raise AssertionError(f"{exc}; robot: mode {r and r.mode}, gripper {r and r.gripper_width_m:.4f} m; "
                                 f"{len(felt)} haptic frames, max amplitude {max(felt, default=0):.2f}; "
                                 f"load average {os.getloadavg()[0]:.1f}") from None
        finally:
            self.app.set_inputs("right", **{trigger: 0.0})

    def squeeze_and_feel(self, timeout: float = 60) -> float:
        """Index trigger (close) held until the right controller vibrates (the plum between the
        fingers), then the grip trigger (open) until the gripper is as open as it was; seconds from
        the press to the vibration."""
        t0 = time.monotonic()
        self._hold("index", lambda: [h for h in self.app.haptics("right") if h.t >= t0 and h.amplitude > 0.2],
                   timeout, "vibration on the right controller")
        felt_s = time.monotonic() - t0
        self._hold("middle", lambda: self.robot.last().gripper_width_m >= self.open_width_m - 5e-4, timeout,
                   "the gripper open again")
        return felt_s


# ---- one machine: the simulated stack ------------------------------------------------------------------


def _overlay(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def wan(engine, run):
    """The "internet" of the WAN pair: a network of its own (its test is the last before compose-down)."""
    name = f"{run}-wan"
    engine.cli("network", "create", name)
    try:
        yield name
    finally:
        engine.cli("network", "rm", name, check=False)


@pytest.fixture(scope="module")
def lab(engine, run, checkout, image, wan, tmp_path_factory):
    """`make compose-up`: the simulated stack (robot site + operator) of a fresh clone, started once
    for every test below. It doubles as the robot site of the WAN pair: on the "internet" it offers
    only a gateway that forwards its router's TLS port (as a site's firewall would).

    The gateway dials the router by a name of the robot site alone (robot-router): the operator
    site's router also joins the "internet" under its service name, router, and a container on two
    networks asks one network's DNS for a name both know: "router" then meant the operator's own
    router in some runs (the link never came up; the operator site's router does not listen on 7448)."""
    gateway = _overlay(tmp_path_factory.mktemp("overlays") / "robot-wan.yaml", f"""
services:
  router:
    networks:
      default: {{aliases: [robot-router]}}
  wan-gateway:
    image: {image}
    restart: unless-stopped
    command: ["wan-proxy", "--listen", "0.0.0.0:7448", "--target", "robot-router:7448"]
    networks:
      default: {{}}
      wan: {{aliases: [robot-site]}}
networks:
  default: {{}}
  wan: {{external: true, name: {wan}}}
""")
    env = site_env(run, image, f"{run}-lab", T2H_OVERLAYS=str(gateway))
    try:
        r = checkout.make("compose-up", env=env, timeout=600)
        FIGURES["lab_up_s"] = round(r.elapsed_s, 1)  # the (cached) build, up, and healthy
        healthy = re.search(r"up and healthy after (\d+) s", r.stderr)
        FIGURES["lab_up_to_healthy_s"] = int(healthy.group(1)) if healthy else None
        yield {"env": env, "status": r.stdout}
    finally:
        down(engine, checkout, "sim", env)


def containers_of(engine: Engine, project: str) -> dict[str, str]:
    """service name -> container name"""
    out = {}
    for c in engine.project(project)["containers"]:
        labels = engine.inspect(c)["Config"]["Labels"]
        out[labels["com.docker.compose.service"]] = c
    return out


def test_image_builds_from_a_fresh_clone_non_root_without_test_or_plot_packages(engine, image):
    info = engine.inspect(image)
    assert info["Config"]["User"] == "t2h"
    assert engine.exists("image", LOCAL_BASE) or engine.exists("image", "docker.io/library/python:3.12-slim")
    probe = ("import importlib.util as u, os; print(os.getuid()); "
             "print([m for m in ('pytest', 'matplotlib', 'ruff', 'yaml', 'cryptography', 'playwright', 'franky_sim', "
             "'mujoco', 'pip', 'setuptools') if u.find_spec(m)]); "
             "import t2h.services.console.service, t2h.services.sensor.service, franky, cv2; print('roles ok')")
    r = engine.cli("run", "--rm", "--network", "none", "--entrypoint", "python3", image, "-c", probe)
    uid, absent, ok = r.stdout.split("\n")[:3]
    assert uid == "10001" and absent == "[]" and ok == "roles ok", r.stdout
    # the one image, every role by its command
    r = engine.cli("run", "--rm", "--network", "none", image, "--help")
    for role in ("router", "sensor", "haptics", "autonomy", "commander", "quest-bridge", "world", "console"):
        assert role in r.stdout


def test_the_simulated_stack_comes_up_healthy_on_loopback_ports(engine, lab):
    project = lab["env"]["T2H_PROJECT"]
    names = containers_of(engine, project)
    assert set(names) == SITE_SERVICES | {"quest-bridge", "wan-gateway"}
    assert all(engine.healthy(c) for c in names.values())
    for service, c in names.items():
        for container_port, bindings in (engine.inspect(c)["NetworkSettings"]["Ports"] or {}).items():
            for b in bindings or []:
                assert b["HostIp"] == "127.0.0.1", f"{service} publishes {container_port} on {b['HostIp']}"
    # the bridge, on the host's network, listens on the host's loopback alone
    assert listening(int(lab["env"]["QUEST_PORT"])) == {"127.0.0.1"}
    # the console's page through its published port
    with urllib.request.urlopen(f"http://127.0.0.1:{lab['env']['CONSOLE_PORT']}/", timeout=10) as resp:
        assert resp.status == 200 and "text/html" in resp.headers["Content-Type"]


def listening(port: int) -> set[str]:
    """The local addresses with a TCP socket listening on ``port`` on this host (/proc/net/tcp, tcp6)."""
    out = set()
    for name in ("tcp", "tcp6"):
        try:
            lines = Path(f"/proc/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state != "0A" or int(p, 16) != port:  # 0A: LISTEN
                continue
            raw = bytes.fromhex(addr)
            # the kernel prints each 32-bit word in host (little-endian) order
            raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
            out.add(str(ipaddress.ip_address(raw)))
    return out


def test_a_healthcheck_costs_a_few_ms_of_cpu(engine, lab):
    haptics = containers_of(engine, lab["env"]["T2H_PROJECT"])["haptics"]
    measure = ("import resource, subprocess, sys\n"
               "def cpu(cmd, n):\n"
               "    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
               "    for _ in range(n):\n"
               "        subprocess.run(cmd, capture_output=True)\n"
               "    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
               "    return (r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime) / n * 1000\n"
               "print(cpu(['t2h-healthcheck'], 20), cpu(['t2h', 'health', 'haptics', '--timeout', '5'], 2))\n")
    assert engine.cli("exec", haptics, "t2h-healthcheck").returncode == 0
    check_ms, zenoh_ms = map(float, engine.cli("exec", haptics, "python3", "-c", measure).stdout.split())
    FIGURES["healthcheck_cpu_ms"] = round(check_ms, 1)
    FIGURES["t2h_health_cpu_ms"] = round(zenoh_ms)
    assert check_ms < 50, f"a healthcheck costs {check_ms:.1f} ms of CPU"
    assert check_ms < zenoh_ms / 10


def test_the_quest_app_calibrates_squeezes_the_plum_and_feels_it(engine, checkout, lab):
    session = observer(checkout, lab["env"])
    loop = None
    try:
        with logs_kept_on_failure(engine, "quest_app", lab["env"]["T2H_PROJECT"]):
            loop = Loop(session, int(lab["env"]["QUEST_PORT"]))
            status = loop.calibrate()
            assert set(status.sensors) == {"left", "right"}
            FIGURES["lab_felt_s"] = round(loop.squeeze_and_feel(), 2)
    finally:
        if loop is not None:
            loop.close()
        session.close()


def test_a_headset_is_paired_in_the_bridge_container_and_kept_in_its_volume(engine, lab):
    """docs/quest.md's pairing, the compose way: `exec quest-bridge t2h quest-bridge pair ADDRESS`
    (a documentation address: nothing is sent to it), kept in the bridge's state volume."""
    bridge = containers_of(engine, lab["env"]["T2H_PROJECT"])["quest-bridge"]
    headset = "192.0.2.37"
    r = engine.cli("exec", bridge, "t2h", "quest-bridge", "pair", headset, check=False, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert headset in engine.cli("exec", bridge, "t2h", "quest-bridge", "status", timeout=60).stdout
    mounts = {m["Destination"]: m for m in engine.inspect(bridge)["Mounts"]}
    assert mounts["/var/lib/t2h/state"]["Type"] == "volume"
    stored = engine.cli("exec", bridge, "sh", "-c", "cat /var/lib/t2h/state/t2h/quest-pairings-*.json").stdout
    assert headset in stored


def test_a_killed_haptics_process_is_restarted_and_the_feel_returns(engine, checkout, lab):
    haptics = containers_of(engine, lab["env"]["T2H_PROJECT"])["haptics"]
    session = observer(checkout, lab["env"])
    loop = None
    try:
        with logs_kept_on_failure(engine, "haptics_killed", lab["env"]["T2H_PROJECT"]):
            loop = Loop(session, int(lab["env"]["QUEST_PORT"]))
            made = loop.calibrate()
            loop.squeeze_and_feel()
            pid = engine.host_pid(haptics)
            restarts = engine.inspect(haptics)["RestartCount"]
            t_kill, t_kill_ns = time.monotonic(), time.time_ns()
            os.kill(pid, signal.SIGKILL)  # the service crashes (a user's `stop`/`kill` would not be restarted)
            wait_until(lambda: engine.host_pid(haptics) not in (0, pid), timeout=60, interval=0.2,
                       what="the restart policy to start haptics again")
            FIGURES["haptics_restarted_s"] = round(time.monotonic() - t_kill, 1)
            assert engine.inspect(haptics)["RestartCount"] == restarts + 1
            wait_until(lambda: engine.healthy(haptics), timeout=60, interval=0.5, what="haptics healthy again")
            FIGURES["haptics_healthy_again_s"] = round(time.monotonic() - t_kill, 1)
            # healthy on the new process's own file (the healthcheck refuses one of an earlier start)
            health = json.loads(engine.cli("exec", haptics, "cat", "/tmp/t2h-health").stdout.splitlines()[1])
            assert health["service"] == "haptics" and health["uptime_s"] < time.monotonic() - t_kill
            # the calibration kept: the restarted service resumes the stored one (its state volume), the
            # same calibration, without calibrating again (deploy/t2h.toml's calibrate_on_start keeps it)
            resumed = wait_until(lambda: loop.calibrated_since(t_kill_ns), timeout=60, what="the restarted haptics calibrated")
            assert resumed.calibration_id == made.calibration_id, resumed
            assert f"stored calibration {made.calibration_id}" in resumed.message, resumed.message
            assert not [m for m in loop.calib.msgs() if m.header.stamp_ns >= t_kill_ns and m.state == "calibrating"]
            loop.squeeze_and_feel()
            FIGURES["kill_to_feel_s"] = round(time.monotonic() - t_kill, 1)
    finally:
        if loop is not None:
            loop.close()
        session.close()


# ---- two sites: robot site and remote operator, linked only through the TLS port ----------------------


def test_wan_pair_feels_across_the_tls_link_and_refuses_the_unauthenticated(engine, run, checkout, image, lab, wan,
                                                                            tmp_path):
    """The lab's stack is the robot site; the operator site is a second project on a network of its
    own, whose router alone also joins the "internet" and dials the gateway (robot-site:7448)."""
    robot_env = lab["env"]
    operator_env = site_env(run, image, f"{run}-operator", REMOTE_ROUTER="tls/robot-site:7448")
    operator_env["T2H_OVERLAYS"] = str(_overlay(tmp_path / "operator-wan.yaml", f"""
services:
  router:
    networks: [default, wan]
networks:
  default: {{}}
  wan: {{external: true, name: {wan}}}
"""))
    session = loop = None
    try:
        with logs_kept_on_failure(engine, "wan_pair", robot_env["T2H_PROJECT"], operator_env["T2H_PROJECT"]):
            t0 = time.monotonic()
            checkout.compose_sh("up", "operator-site", env=operator_env, timeout=600)
            FIGURES["operator_site_up_s"] = round(time.monotonic() - t0, 1)
            robot_c = containers_of(engine, robot_env["T2H_PROJECT"])
            operator_c = containers_of(engine, operator_env["T2H_PROJECT"])
            assert set(operator_c) == {"router", "quest-bridge"}
            on_wan = {c for c in (*robot_c.values(), *operator_c.values()) if wan in (engine.inspect(c)["NetworkSettings"].get("Networks") or {})}
            assert on_wan == {robot_c["wan-gateway"], operator_c["router"]}

            # the operator at the operator site calibrates, squeezes the plum at the robot site and feels it
            session = observer(checkout, robot_env)
            loop = Loop(session, int(operator_env["QUEST_PORT"]))
            loop.calibrate()
            FIGURES["wan_felt_s"] = round(loop.squeeze_and_feel(), 2)

            operator_net = f"{operator_env['T2H_PROJECT']}_default"
            robot_ip = engine.inspect(robot_c["router"])["NetworkSettings"]["Networks"][f"{robot_env['T2H_PROJECT']}_default"]["IPAddress"]

            def probe(network: str, endpoint: str, credentials: bool = False) -> int:
                """``t2h health --router`` from a container of its own on ``network``: 0 if a session opens."""
                args = ["run", "--rm", "--name", f"{run}-probe-{free_port()}", "--network", network]
                if credentials:
                    args += ["-e", "T2H_ZENOH__USER=operator", "-e", "T2H_ZENOH__PASSWORD_FILE=/etc/t2h/certs/operator.password",
                             "-v", f"{checkout.certs / 'operator.password'}:/etc/t2h/certs/operator.password:ro"]
                args += [image, "health", "--router", "--timeout", "3", "--set", f'zenoh.connect=["{endpoint}"]']
                return engine.cli(*args, check=False, timeout=120).returncode

            # the control: with the operator's password a client on the operator network opens a session
            assert probe(operator_net, "tcp/router:7447", credentials=True) == 0
            # without credentials, nothing: not the operator site's router, not the robot site by name or address
            assert probe(operator_net, "tcp/router:7447") == 1
            assert probe(operator_net, "tls/robot-site:7448") == 1
            assert probe(operator_net, f"tcp/{robot_ip}:7447") == 1
            assert probe(operator_net, f"tls/{robot_ip}:7448") == 1
            # and on the "internet" the gateway offers the TLS port alone: no plain TCP to the robot site
            assert probe(wan, "tcp/robot-site:7447", credentials=True) == 1
    finally:
        if loop is not None:
            loop.close()
        if session is not None:
            session.close()
        down(engine, checkout, "operator-site", operator_env)
    assert leftovers(engine, operator_env["T2H_PROJECT"]) == {}


def test_compose_down_leaves_no_container_network_or_volume(engine, checkout, lab):
    project = lab["env"]["T2H_PROJECT"]
    before = leftovers(engine, project)
    assert before["containers"] and before["networks"] and before["volumes"]  # what there is to remove
    t0 = time.monotonic()
    checkout.make("compose-down", env=lab["env"], timeout=180)
    FIGURES["lab_down_s"] = round(time.monotonic() - t0, 1)
    assert leftovers(engine, project) == {}
