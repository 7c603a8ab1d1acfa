"""Two sites across real network boundaries: the robot site and the operator site each in its own
network namespace, reachable from each other only through Toxiproxy in a third namespace, the
routers configured by deploy/zenoh-robot.json5 and deploy/zenoh-operator.json5 with certificates
and passwords from ``t2h certs``.

Robot site: router (plain TCP on its loopback, TLS on its network address), sensor (sim), haptics,
autonomy, commander (kinematic), a scripted press on the gels, and a probe (a robot-site client
that records what arrives there). Operator site: router (dials the robot site over TLS through
the proxy), the Quest bridge, a probe, and the test's fake Quest app on the bridge's port.

What each test proves is listed in docs/deployment.md ("What the two-site tests prove"); the
measured numbers are written to out/test_sites_metrics.json.
"""
from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

import pytest

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import (
    AutonomyEnable,
    AutonomyState,
    CalibrationRequest,
    CalibrationStatus,
    ControllerState,
    EStop,
    HapticFeedback,
    Header,
    RobotState,
)
from t2h.services.tools import certs

from .netns import OP_IP, ROBOT_IP, WAN_OP_IP, WAN_ROBOT_IP, NetLab, Probe, Toxiproxy, netns_available, toxiproxy_server
from .quest_client import QuestClient
from .util import ROOT, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]

R = "panda"
K_CTL, K_STATE, K_FB = keys.controller_state(R, "right"), keys.robot_state(R), keys.haptic_feedback(R)
K_CAL, K_AUT = keys.calibration_status(R), keys.autonomy_state(R)
K_FRAME = keys.tactile_frame(R, "left")
WATCHDOG_MS = 200.0      # commander.safety.watchdog_timeout_ms here (see the fixture)
FEEDBACK_MAX_AGE_MS = 250.0  # the bridge's default
LATENCY_MS, JITTER_MS = 40, 10
BANDWIDTH_KBPS = 128     # toxiproxy's unit: KB/s, each direction (1 Mbit/s)
TLS_PORT, TCP_PORT, QUEST_PORT, API_PORT = 7448, 7447, 10000, 8474
PROXY = "robot_tls"
#: The path under test (app, bridge, both routers, the proxy, the commander) runs ahead of the rest,
#: as on its own machines: here both sites and the WAN share 2 cores with the sensor's rendering,
#: the probes and other test suites, and a starved process would stall the stream with the link in
#: perfect health (the commander also gets SYS_NICE and rtprio in compose.hardware.yaml).
AHEAD = -10
METRICS: dict[str, object] = {}
SPEED = 0.03             # m/s along the robot's x axis


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]


def summary(values: list[float]) -> dict:
    return {"n": len(values), "min": round(min(values), 1), "p50": round(statistics.median(values), 1),
            "p95": round(pct(values, 0.95), 1), "max": round(max(values), 1)}


class Sites:
    """Everything the fixture started, and the measurements the tests share."""

    def __init__(self, lab: NetLab, tmp: Path):
        self.lab, self.tmp = lab, tmp
        self.certs = tmp / "certs"
        self.tox: Toxiproxy | None = None
        self.services: dict[str, object] = {}
        self.robot_probe: Probe | None = None
        self.op_probe: Probe | None = None
        self.app: QuestClient | None = None
        self.extra: list[Probe] = []
        self.direction = 1.0

    # ---- processes ---------------------------------------------------------------------------
    def t2h(self, ns: str, name: str, args: list[str], user: str, connect: str = f"tcp/127.0.0.1:{TCP_PORT}",
            nice: int = 0):
        env = {"T2H_ZENOH__CONNECT": json.dumps([connect]), "T2H_ZENOH__USER": user,
               "T2H_ZENOH__PASSWORD_FILE": str(self.certs / f"{user}.password"), "T2H_CONFIG": ""}
        prefix = ["nice", "-n", str(nice)] if nice else []
        p = self.lab.popen(ns, [*prefix, sys.executable, "-m", "t2h", *args], log_path=self.tmp / f"{name}.log",
                           cwd=ROOT, env=env)
        self.services[name] = p
        return p

    def probe(self, ns: str, name: str, connect: str, subs=(), user=None, client_cert: str | None = None,
              ca: Path | None = None, password_file: Path | None = None, timeout_s: float = 0.0) -> Probe:
        cfg = None
        if client_cert is not None or ca is not None:
            tls = {"root_ca_certificate": str(ca or self.certs / "ca.pem")}
            if client_cert:
                tls.update(connect_certificate=str(self.certs / f"{client_cert}.pem"),
                           connect_private_key=str(self.certs / f"{client_cert}-key.pem"), enable_mtls=True)
            cfg = self.tmp / f"{name}.json5"
            cfg.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
        if user and password_file is None:
            password_file = self.certs / f"{user}.password"
        p = Probe(self.lab, ns, ROOT, connect, list(subs), user=user, password_file=password_file, config_file=cfg,
                  timeout_s=timeout_s, log_path=self.tmp / f"probe-{name}.log", python=sys.executable)
        self.extra.append(p)
        return p

    # ---- observations ------------------------------------------------------------------------
    def states(self, since_ns: int = 0) -> list[tuple[int, RobotState]]:
        return [(t, decode(p, RobotState)) for t, p in self.robot_probe.of(K_STATE, since_ns)]

    def last_state(self) -> RobotState | None:
        s = self.robot_probe.of(K_STATE)
        return decode(s[-1][1], RobotState) if s else None

    def controller_at_robot(self, since_ns: int = 0) -> list[tuple[int, ControllerState]]:
        return [(t, decode(p, ControllerState)) for t, p in self.robot_probe.of(K_CTL, since_ns)]

    def vibration(self, since_mono: float = 0.0):
        return [h for h in self.app.haptics("right") if h.t >= since_mono]

    def drive(self, deadman: bool, speed: float = 0.0) -> None:
        self.app.set_inputs("right", lower=deadman)
        # the Quest2ROS axis map sends the app's -x to the robot's +x
        self.app.set_twist("right", (-speed, 0.0, 0.0), (0.0, 0.0, 0.0))

    def arm(self) -> RobotState:
        """Deadman released, then pressed with a twist: the commander must be in teleop, moving."""
        self.direction = -self.direction  # back and forth, so the arm stays inside its workspace
        self.drive(False)
        t = time.time_ns()
        wait_until(lambda: any(not c.button_a for _, c in self.controller_at_robot(t)), timeout=20,
                   what="a released deadman reaching the commander")
        time.sleep(0.1)
        self.drive(True, self.direction * SPEED)
        return wait_until(lambda: (s := self.last_state()) is not None and s.mode == "teleop"
                          and abs(s.linear_mps[0]) > SPEED / 2 and s, timeout=20, what="teleop with motion")

    def toxic(self, name: str, kind: str, both: bool = True, **attributes) -> None:
        for stream in ("upstream", "downstream") if both else ("downstream",):
            self.tox.add(PROXY, f"{name}_{stream}", kind, stream, **attributes)

    def untoxic(self, name: str, both: bool = True) -> None:
        for stream in ("upstream", "downstream") if both else ("downstream",):
            self.tox.remove(PROXY, f"{name}_{stream}")


def _lab_preconditions() -> None:
    why = netns_available()
    if why:
        pytest.fail(f"the two-site tests need network namespaces: {why}")
    if toxiproxy_server() is None:
        pytest.fail("Toxiproxy's server is missing: `make test` installs it "
                    "(go install github.com/Shopify/toxiproxy/v2/cmd/server@v2.11.0)")


@pytest.fixture(scope="module")
def sites(tmp_path_factory):
    _lab_preconditions()
    tmp = tmp_path_factory.mktemp("sites")
    lab = NetLab()
    s = Sites(lab, tmp)
    try:
        lab.up()
        # the operator dials the proxy's address; the robot site's certificate names it
        certs.make_all(s.certs, ["localhost", "127.0.0.1", ROBOT_IP, WAN_OP_IP])
        for site in ("robot", "operator"):
            text = (ROOT / "deploy" / f"zenoh-{site}.json5").read_text().replace("/etc/t2h/certs", str(s.certs))
            (tmp / f"zenoh-{site}.json5").write_text(text)
        lab.popen(lab.wan, ["nice", "-n", str(AHEAD), toxiproxy_server(), "-host", "127.0.0.1", "-port", str(API_PORT)],
                  log_path=tmp / "toxiproxy.log", env={"LOG_LEVEL": "warn"})
        s.tox = Toxiproxy(lab, lab.wan, ("127.0.0.1", API_PORT))
        s.tox.wait_ready()
        s.tox.proxy(PROXY, f"{WAN_OP_IP}:{TLS_PORT}", f"{ROBOT_IP}:{TLS_PORT}")
        # ---- robot site
        s.t2h(lab.robot, "robot-router", [
            "router", "--set", f'router.listen=["tcp/127.0.0.1:{TCP_PORT}","tls/{ROBOT_IP}:{TLS_PORT}"]',
            "--set", f'router.config_file="{tmp / "zenoh-robot.json5"}"'], user="robot", nice=AHEAD)
        s.robot_probe = s.probe(lab.robot, "robot", f"tcp/127.0.0.1:{TCP_PORT}", user="robot",
                                subs=[K_CTL, K_STATE, K_FB, K_CAL, K_AUT, f"t2h/{R}/ctl/**"])
        assert s.robot_probe.wait_state() == "connected", s.robot_probe.error
        # 30 fps (not 60): the same loop at half the CPU, on a 2-core machine running both sites
        s.t2h(lab.robot, "sensor", ["sensor", "--set", "sensor.default.driver=sim", "--set", "sensor.default.fps=30"],
              user="robot")
        s.t2h(lab.robot, "haptics", ["haptics", "--set", "haptics.calibrate_on_start=true"], user="robot")
        s.t2h(lab.robot, "autonomy", ["autonomy"], user="robot")
        s.t2h(lab.robot, "commander", ["commander", "--set", "commander.backend=kinematic",
                                       "--set", f"commander.safety.watchdog_timeout_ms={WATCHDOG_MS}"], user="robot",
              nice=AHEAD)
        # ---- operator site
        s.t2h(lab.op, "operator-router", [
            "router", "--set", f'router.listen=["tcp/127.0.0.1:{TCP_PORT}"]',
            "--set", f'router.connect=["tls/{WAN_OP_IP}:{TLS_PORT}"]',
            "--set", f'router.config_file="{tmp / "zenoh-operator.json5"}"',
            "--set", "router.user=operator", "--set", f'router.password_file="{s.certs / "operator.password"}"'],
              user="operator", nice=AHEAD)
        s.op_probe = s.probe(lab.op, "operator", f"tcp/127.0.0.1:{TCP_PORT}", user="operator",
                             subs=[K_CTL, K_FB, K_FRAME])
        assert s.op_probe.wait_state() == "connected", s.op_probe.error
        s.t2h(lab.op, "quest-bridge", ["quest-bridge", "--set", 'quest_bridge.host="127.0.0.1"',
                                       "--set", f"quest_bridge.port={QUEST_PORT}"], user="operator", nice=AHEAD)
        # the haptics service calibrates on the resting gels, then the press holds an object on them
        wait_until(lambda: any(decode(p, CalibrationStatus).state == "calibrated" for _, p in s.robot_probe.of(K_CAL)),
                   timeout=90, what="the haptics calibration at the robot site")
        s.t2h(lab.robot, "press", ["press", "--set", "press.start_delay_s=0", "--set", "press.ramp_s=0.5",
                                   "--set", "press.hold_s=3600"], user="robot")

        def connect_app() -> QuestClient:
            # Linux: a thread's own nice value, inherited by the app's threads started here (not the test's)
            os.setpriority(os.PRIO_PROCESS, 0, AHEAD)
            app = QuestClient("127.0.0.1", QUEST_PORT, hands=("right",)).connect()
            app.set_inputs("right", lower=False)
            app.start_stream(72.0)
            return app

        s.app = wait_until(lambda: _try(lambda: lab.call_in(lab.op, connect_app)), timeout=60,
                           what="the Quest bridge at the operator site")
        # the whole loop across the link: feel at the operator site, commands at the robot site
        wait_until(lambda: any(h.amplitude > 0.05 for h in s.vibration()), timeout=60,
                   what="vibration at the operator's controller (press at the robot site)")
        wait_until(lambda: s.controller_at_robot(), timeout=30, what="controller state at the robot site")
        yield s
    finally:
        if s.app is not None:
            s.app.close()
        for p in s.extra:
            p.close()
        lab.down()
        if METRICS:
            out = ROOT / "out"
            out.mkdir(exist_ok=True)
            (out / "test_sites_metrics.json").write_text(json.dumps(METRICS, indent=2) + "\n")
            print("\ntwo-site metrics:", json.dumps(METRICS, indent=2))


def _try(fn):
    try:
        return fn()
    except OSError:
        return None


@pytest.fixture
def site(sites):
    """Each test starts on a clean link, its deadman released."""
    sites.tox.clear(PROXY)
    yield sites
    sites.tox.clear(PROXY)
    sites.drive(False)
    for p in sites.extra:
        p.trim()


# ---- the boundary itself --------------------------------------------------------------------------------


def test_only_the_tls_port_is_reachable_from_outside(site):
    lab = site.lab
    # plain TCP listens on the robot site's loopback only: from the next hop it is refused
    with pytest.raises(ConnectionRefusedError):
        lab.connect_in(lab.wan, (ROBOT_IP, TCP_PORT), timeout=3).close()
    lab.connect_in(lab.wan, (ROBOT_IP, TLS_PORT), timeout=3).close()  # the TLS port is open
    # the operator site has no route to the robot site except through the proxy
    with pytest.raises(OSError):
        lab.connect_in(lab.op, (ROBOT_IP, TLS_PORT), timeout=3).close()
    with pytest.raises(OSError):
        lab.connect_in(lab.op, (WAN_ROBOT_IP, TLS_PORT), timeout=3).close()
    # the operator site's own router and the bridge listen on its loopback only
    with pytest.raises(OSError):
        lab.connect_in(lab.wan, (OP_IP, TCP_PORT), timeout=3).close()
    with pytest.raises(OSError):
        lab.connect_in(lab.wan, (OP_IP, QUEST_PORT), timeout=3).close()


# ---- teleoperation across the link --------------------------------------------------------------------------


def _latencies(site: Sites, since_ns: int) -> dict[str, list[float]]:
    """Per message, in ms: controller state from the operator site's router to the robot site's
    (``cmd_link``: two receive times, one per site) and from the bridge's stamp (the app's sample
    arriving at the bridge) to the robot site (``cmd_e2e``); haptic feedback from the robot site to
    the operator site (``fb_link``) and from the haptics service's stamp to the operator site
    (``fb_e2e``). The ``_e2e`` ones start at a stamp taken before sending, so no scheduling delay of
    a probe can make them shorter than the link really was."""
    at_op = {decode(p, ControllerState).header.seq: t for t, p in site.op_probe.of(K_CTL, since_ns)}
    cmd_link, cmd_e2e = [], []
    for t, c in site.controller_at_robot(since_ns):
        cmd_e2e.append((t - c.header.stamp_ns) / 1e6)
        if c.header.seq in at_op:
            cmd_link.append((t - at_op[c.header.seq]) / 1e6)
    at_robot = {decode(p, HapticFeedback).header.seq: t for t, p in site.robot_probe.of(K_FB, since_ns)}
    fb_link, fb_e2e = [], []
    for t, p in site.op_probe.of(K_FB, since_ns):
        fb = decode(p, HapticFeedback)
        fb_e2e.append((t - fb.header.stamp_ns) / 1e6)
        if fb.header.seq in at_robot:
            fb_link.append((t - at_robot[fb.header.seq]) / 1e6)
    return {"cmd_link": cmd_link, "cmd_e2e": cmd_e2e, "fb_link": fb_link, "fb_e2e": fb_e2e}


def _window(site: Sites, secs: float) -> dict[str, list[float]]:
    t0 = time.time_ns()
    time.sleep(secs)
    time.sleep(0.3)  # the last messages of the window are still on the link
    return _latencies(site, t0)


def test_teleoperation_under_latency(site):
    site.arm()
    base = _window(site, 2.0)
    assert all(base.values()), {k: len(v) for k, v in base.items()}
    site.toxic("latency", "latency", latency=LATENCY_MS, jitter=JITTER_MS)
    time.sleep(0.5)  # the queue in flight before the toxic drains
    x0 = site.last_state().position_m[0]
    lat = _window(site, 4.0)
    METRICS["load_average_1min"] = round(__import__("os").getloadavg()[0], 1)
    METRICS["no_toxic_ms"] = {k: summary(v) for k, v in base.items()}
    METRICS["latency_40pm10_ms"] = {k: summary(v) for k, v in lat.items()}
    # commands and feedback keep arriving at about the rate they are sent (72 Hz, >= 20 Hz)
    assert len(lat["cmd_link"]) > 0.8 * 72 * 4.0, len(lat["cmd_link"])
    assert len(lat["fb_link"]) > 20 * 4.0, len(lat["fb_link"])
    for name in ("cmd_e2e", "fb_e2e"):
        # never faster than the link allows (a stamp taken before sending, a receive time after)
        assert min(lat[name]) >= LATENCY_MS - JITTER_MS - 1, (name, summary(lat[name]))
    for name in ("cmd_link", "fb_link", "cmd_e2e", "fb_e2e"):
        # the link's delay and a few ms more: the routers, TLS and T2H add little on top of it
        assert statistics.median(lat[name]) <= LATENCY_MS + JITTER_MS + 20, (name, summary(lat[name]))
    # the arm kept moving the whole time (no watchdog stop under a 40 +- 10 ms link)
    st = site.states(time.time_ns() - int(4.3e9))
    assert all(s.mode == "teleop" for _, s in st), ({s.mode for _, s in st}, _max_gap_ms(site, st[0][0]))
    assert abs(site.last_state().position_m[0] - x0) > SPEED * 3.0
    assert any(h.amplitude > 0.05 for h in site.vibration(time.monotonic() - 3.0))


def _max_gap_ms(site: Sites, since_ns: int) -> float:
    """Longest time between two controller states arriving at the robot site (what the watchdog sees)."""
    t = [t for t, _ in site.controller_at_robot(since_ns)]
    return round(max((b - a for a, b in zip(t, t[1:])), default=0) / 1e6, 1)


def test_teleoperation_under_a_bandwidth_limit(site):
    site.toxic("latency", "latency", latency=LATENCY_MS, jitter=JITTER_MS)
    site.toxic("bw", "bandwidth", rate=BANDWIDTH_KBPS)
    site.arm()
    t0 = time.time_ns()
    lat = _window(site, 4.0)
    METRICS[f"latency_40pm10_and_{BANDWIDTH_KBPS}KBps_ms"] = {k: summary(v) for k, v in lat.items()}
    assert len(lat["cmd_link"]) > 0.8 * 72 * 4.0 and len(lat["fb_link"]) > 20 * 4.0
    for name in ("cmd_link", "fb_link", "cmd_e2e", "fb_e2e"):
        assert statistics.median(lat[name]) <= LATENCY_MS + JITTER_MS + 20, (name, summary(lat[name]))
    gaps = _max_gap_ms(site, t0)
    assert all(s.mode == "teleop" for _, s in site.states(t0)), f"watchdog stop; longest gap between commands {gaps}"
    # raw tactile frames (230 KB each, 60 Hz) would need 200 times this link: the robot site's access
    # control never lets them out, so a subscriber at the operator site gets none
    assert site.op_probe.of(K_FRAME) == []


# ---- faults: a silently dead link, a reset ---------------------------------------------------------------


def _outage(site: Sites, name: str, kind: str, **attributes) -> dict:
    """Cut the link with a toxic while the operator drives and feels; measure the stop, the zero
    vibration, the reconnection and the re-arming rule."""
    site.toxic("latency", "latency", latency=LATENCY_MS, jitter=JITTER_MS)
    site.arm()
    time.sleep(0.5)
    cut_ns, cut_mono = time.time_ns(), time.monotonic()
    site.toxic(name, kind, **attributes)
    # the arm stops: the commander's watchdog, on samples that no longer arrive
    stop = wait_until(lambda: next(((t, s) for t, s in site.states(cut_ns) if s.mode == "watchdog"), None),
                      timeout=5, what="the watchdog stop at the robot site")
    last_cmd_ns = max(t for t, _ in site.controller_at_robot(cut_ns - int(1e9)) if t <= stop[0])
    zero = wait_until(lambda: next((t for t, s in site.states(stop[0]) if all(v == 0 for v in s.linear_mps)), None),
                      timeout=5, what="zero twist")
    # the vibration stops: the bridge sends amplitude 0 once its feedback is older than 250 ms
    silent = wait_until(lambda: next((h for h in site.vibration(cut_mono) if h.amplitude == 0.0), None),
                        timeout=5, what="amplitude 0 at the operator's controller")
    m = {"watchdog_after_last_command_ms": round((stop[0] - last_cmd_ns) / 1e6, 1),
         "stopped_after_cut_ms": round((stop[0] - cut_ns) / 1e6, 1),
         "zero_twist_after_cut_ms": round((zero - cut_ns) / 1e6, 1),
         "vibration_zero_after_cut_ms": round((silent.t - cut_mono) * 1e3, 1)}
    assert m["watchdog_after_last_command_ms"] <= WATCHDOG_MS + 50, m  # one control cycle and scheduling
    assert m["stopped_after_cut_ms"] <= WATCHDOG_MS + LATENCY_MS + JITTER_MS + 100, m
    # Zenoh's lease (10 s) is not what stops it: T2H's own bounds act within a second
    assert m["vibration_zero_after_cut_ms"] <= FEEDBACK_MAX_AGE_MS + LATENCY_MS + JITTER_MS + 250, m
    time.sleep(1.5)  # the link stays dead; the arm stays where it stopped
    x_stop = site.last_state().position_m[0]
    assert all(s.mode != "teleop" for _, s in site.states(stop[0]))
    # the link returns: nothing to restart, the routers find each other again
    restore_ns, restore_mono = time.time_ns(), time.monotonic()
    site.untoxic(name)
    back = wait_until(lambda: next((t for t, _ in site.controller_at_robot(restore_ns)), None), timeout=30,
                      what="controller state at the robot site after the link returns")
    felt = wait_until(lambda: next((h for h in site.vibration(restore_mono) if h.amplitude > 0.05), None),
                      timeout=30, what="vibration at the operator site after the link returns")
    m["commands_back_after_restore_ms"] = round((back - restore_ns) / 1e6, 1)
    m["vibration_back_after_restore_ms"] = round((felt.t - restore_mono) * 1e3, 1)
    # the deadman is still held, yet the arm does not move until it is released and pressed again
    time.sleep(1.0)
    held = site.controller_at_robot(back)
    assert held and all(c.button_a for _, c in held)
    after = site.states(back)
    assert all(s.mode != "teleop" for _, s in after), {s.mode for _, s in after}
    assert abs(site.last_state().position_m[0] - x_stop) < 1e-6
    site.arm()
    assert all(p.poll() is None for p in site.services.values()), "a service died during the outage"
    return m


def test_a_silently_dead_link_stops_the_arm_and_the_vibration_and_resumes(site):
    # timeout=0: every byte is swallowed and the connection stays open (no FIN, no RST)
    METRICS["dead_link"] = _outage(site, "dead", "timeout", timeout=0)


def test_a_reset_link_stops_the_arm_and_the_vibration_and_resumes(site):
    METRICS["reset_link"] = _outage(site, "reset", "reset_peer", timeout=0)


# ---- who may connect, who may command ------------------------------------------------------------------------


def test_a_client_without_the_right_certificate_or_password_cannot_connect(site, tmp_path):
    lab, ep = site.lab, f"tls/{WAN_OP_IP}:{TLS_PORT}"
    rogue = tmp_path / "rogue"
    certs.make_all(rogue, ["localhost"])  # a CA of its own, the right names, the wrong signer
    for name in ("operator", "operator-key", "ca"):
        (site.certs / f"rogue-{name}.pem").write_bytes((rogue / f"{name}.pem").read_bytes())
    attempts = {
        "no client certificate": dict(user="operator", ca=site.certs / "ca.pem"),
        "certificate of another CA": dict(user="operator", client_cert="rogue-operator"),
        "right certificate, wrong password": dict(user="operator", client_cert="operator",
                                                  password_file=site.certs / "viewer.password"),
        "right certificate, no password": dict(client_cert="operator"),
        "unknown user": dict(user="mallory", client_cert="viewer", password_file=site.certs / "viewer.password"),
    }
    probes = {why: site.probe(lab.op, f"bad-{i}", ep, timeout_s=4.0, **kw) for i, (why, kw) in enumerate(attempts.items())}
    # plain TCP across the proxy reaches a TLS port: no Zenoh session either
    probes["plain tcp to the TLS port"] = site.probe(lab.op, "bad-tcp", f"tcp/{WAN_OP_IP}:{TLS_PORT}", user="operator",
                                                     timeout_s=4.0)
    # and the robot site's own password is useless without the plain port, which is not reachable
    for why, p in probes.items():
        assert p.wait_state(60) == "refused", f"{why}: {p.state} {p.error}"
    # the control: the same probe with the right certificate and password connects
    good = site.probe(lab.op, "good-viewer", ep, user="viewer", client_cert="viewer", timeout_s=10.0)
    assert good.wait_state(60) == "connected", good.error


def _header(source: str) -> Header:
    return Header(seq=1, stamp_ns=time.time_ns(), source=source)


def test_a_connected_client_without_the_operator_identity_cannot_command(site):
    lab, ep = site.lab, f"tls/{WAN_OP_IP}:{TLS_PORT}"
    viewer = site.probe(lab.op, "viewer", ep, user="viewer", client_cert="viewer", subs=[K_STATE], timeout_s=10.0)
    assert viewer.wait_state(60) == "connected", viewer.error
    # the viewer reads what its role needs: the robot state crosses to it
    wait_until(lambda: viewer.of(K_STATE), timeout=20, what="robot state at the viewer")
    # the operator (the operator site's probe) engages the E-stop: allowed, across the link
    t0 = time.time_ns()
    site.op_probe.put(keys.estop(R), EStop(header=_header("operator_test"), engage=True, reason="test").encode())
    wait_until(lambda: (s := site.last_state()) is not None and s.estop, timeout=10, what="E-stop engaged by the operator")
    aut0 = [decode(p, AutonomyState).enabled for _, p in site.robot_probe.of(K_AUT)][-1]
    # the viewer tries everything an operator could: published and as queries
    intruder = _header("intruder")
    attempts = {
        keys.estop(R): EStop(header=intruder, engage=False, reason="intruder reset").encode(),
        keys.calibrate(R): CalibrationRequest(header=intruder, reason="intruder").encode(),
        keys.autonomy_enable(R): AutonomyEnable(header=intruder, action="toggle").encode(),
        K_CTL: ControllerState(header=intruder, hand="right", button_a=True, linear_mps=(0.05, 0, 0)).encode(),
        K_FB: HapticFeedback(header=intruder, amplitude=1.0, frequency=0.123).encode(),
    }
    ids = []
    for _ in range(5):
        for key, payload in attempts.items():
            viewer.put(key, payload)
            if key.split("/")[2] == "ctl":
                ids.append(viewer.get(key, payload, timeout=1.0))
        time.sleep(0.1)
    # a robot-site identity may not speak for the operator either
    robot_side = site.probe(lab.robot, "robot-intruder", f"tcp/127.0.0.1:{TCP_PORT}", user="robot", timeout_s=10.0)
    assert robot_side.wait_state(60) == "connected", robot_side.error
    for _ in range(5):
        robot_side.put(K_CTL, attempts[K_CTL])
        time.sleep(0.05)
    wait_until(lambda: all(i in viewer.replies for i in ids), timeout=10, what="the viewer's queries to end")
    time.sleep(0.5)
    # nothing of it arrived at the robot site, and nothing changed there
    seen = [k for k, t, p in site.robot_probe.samples if t >= t0 and b"intruder" in p]
    assert seen == [], seen
    assert all(not r["ok"] for r in viewer.replies.values()), "a query of the viewer was answered"
    assert site.last_state().estop, "the viewer reset the E-stop"
    assert all(decode(p, CalibrationStatus).state != "calibrating" for _, p in site.robot_probe.of(K_CAL, t0))
    assert [decode(p, AutonomyState).enabled for _, p in site.robot_probe.of(K_AUT)][-1] == aut0
    # nor at the operator's controller: no vibration at the intruder's frequency
    assert all(abs(h.frequency - 0.123) > 1e-3 for h in site.vibration())
    # the operator resets the E-stop with a query (t2h commander estop --reset) across the link
    qid = site.op_probe.get(keys.estop(R), EStop(header=_header("operator_test"), engage=False).encode(), timeout=5)
    reply = wait_until(lambda: site.op_probe.replies.get(qid), timeout=10, what="the commander's answer")
    assert reply["ok"] and not decode(__import__("base64").b64decode(reply["ok"][0]), RobotState).estop
    wait_until(lambda: not site.last_state().estop, timeout=10, what="E-stop reset by the operator")
