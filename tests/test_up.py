"""``t2h up --sim``: every service as its own process, a Quest port to connect to, clean stop on SIGINT."""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import HapticFeedback, Health, RobotState
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.service import open_session

from .util import ROOT, Collector, commander_has_stream, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is fine; a listener is not
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def test_up_sim_starts_everything_and_stops_on_sigint(tmp_path):
    zport, qport, cport = free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    log = open(tmp_path / "up.out", "w+")
    p = subprocess.Popen([sys.executable, "-m", "t2h", "up", "--sim", "--router", endpoint,
                          "--quest-host", "127.0.0.1", "--quest-port", str(qport), "--console-port", str(cport),
                          "--logs", str(tmp_path / "logs")],
                         cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, text=True)
    session = None
    try:
        wait_until(lambda: "T2H is up" in (tmp_path / "up.out").read_text() or p.poll() is not None, timeout=30,
                   what="the ready message")
        assert p.poll() is None, (tmp_path / "up.out").read_text()
        assert f":{qport}" in (tmp_path / "up.out").read_text()  # where to point the app
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        services: set[str] = set()
        health = Collector(session, keys.health_all("panda"), Health, keep=1,
                           on_message=lambda h, _t: services.add(h.service))
        feedback = Collector(session, keys.haptic_feedback("panda"), HapticFeedback)
        robot = Collector(session, keys.robot_state("panda"), RobotState)
        cols = [health, feedback, robot]
        expected = {"sensor", "haptics", "autonomy", "commander", "quest_bridge", "world"}
        wait_until(lambda: expected <= services, timeout=40, what=f"health from {expected} (got {services})")
        # haptics calibrated itself on start, so feedback is live (f ~ 0: the gripper is open). Not exactly 0:
        # eta is the mean of the per-frame noise maxima, so one noise pixel can pass it in two consecutive
        # frames (1 px of 76,800 gives f = 0.0019).
        wait_until(lambda: (m := feedback.last()) and m.state == "active", timeout=30, what="calibrated feedback")
        assert feedback.last().amplitude < 0.05
        wait_until(lambda: (m := robot.last()) and m.backend == "kinematic", what="kinematic robot state")
        # the grasp scene: the gripper starts open around the plum, a few mm wider than it
        from t2h.services.sim import objects
        from t2h.services.sim.scene import make_scene
        start = make_scene("grasp").gripper_start(objects.get("plum"))
        assert robot.last().gripper_width_m == pytest.approx(start.width_m, abs=1e-4)
        assert robot.last().position_m == pytest.approx(start.position_m, abs=1e-4)
        assert start.width_m > objects.get("plum").width_m
        # a Quest app connects, holds the index trigger and feels the plum within seconds
        from .quest_client import QuestClient
        with QuestClient("127.0.0.1", qport) as app:  # connects (handshake checked)
            app.start_stream(72.0)
            # Triggers released first (the mapping requires it at start): press only once the
            # commander shows it receives the app's stream (the bridge gives the app the
            # controls after 0.5 s of streaming), which so far is all released.
            commander_has_stream(robot)
            app.set_inputs("right", index=1.0)
            t_close = time.monotonic()

            def felt():
                if robot.last().mode == "watchdog":  # a loaded machine tripped it: held controls count again
                    app.set_inputs("right", index=0.0)  # only after a release, as for a person
                    time.sleep(0.15)
                    app.set_inputs("right", index=1.0)
                return [h for h in app.haptics("right") if h.amplitude > 0.2]
            wait_until(felt, timeout=30, what="vibration on the right controller")
            felt_after = time.monotonic() - t_close
            app.set_inputs("right", index=0.0)
            app.stop_stream()
        assert felt_after < 15  # 6 mm of travel at 5 mm/s, plus the squeeze
        for c in cols:
            c.close()
        p.send_signal(signal.SIGINT)
        assert p.wait(30) == 0
        out = (tmp_path / "up.out").read_text()
        stopped = [line for line in out.splitlines() if line.startswith("stopped:")]
        assert stopped and all(part.endswith("=0") for part in stopped[0][len("stopped: "):].split(", ")), out
        wait_until(lambda: port_free(qport) and port_free(zport), what="ports released")
    finally:
        if session is not None:
            session.close()
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        log.close()


def test_health_command_sees_live_services(router, make_settings):
    from t2h.services.haptics.config import HapticsSettings
    from t2h.services.haptics.service import HapticsService
    svc = HapticsService(make_settings(HapticsSettings)).start()
    try:
        base = [sys.executable, "-m", "t2h", "health", "--set", f'zenoh.connect=["{router}"]']
        ok = subprocess.run(base + ["haptics", "--watch", "1.5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert ok.returncode == 0, ok.stderr
        assert "alive: haptics (haptics)" in ok.stdout and "haptics/haptics degraded" in ok.stdout and "left:no_frames" in ok.stdout
        missing = subprocess.run(base + ["haptics", "commander"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert missing.returncode == 1 and "not alive: commander" in missing.stderr
    finally:
        svc.stop()
    gone = subprocess.run(base + ["haptics"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert gone.returncode == 1  # its token went away with the service


def test_health_router_check(router):
    base = [sys.executable, "-m", "t2h", "health", "--router", "--timeout", "1"]
    up = subprocess.run(base + ["--set", f'zenoh.connect=["{router}"]'], cwd=ROOT, capture_output=True, text=True,
                        timeout=60)
    assert up.returncode == 0 and up.stdout.startswith("routers: ") and "none" not in up.stdout
    down = subprocess.run(base + ["--set", f'zenoh.connect=["tcp/127.0.0.1:{free_port()}"]'], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert down.returncode == 1 and "cannot reach a router" in down.stderr
