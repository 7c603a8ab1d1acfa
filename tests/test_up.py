"""``t2h up --sim``: every service as its own process, a Quest port to connect to, clean stop on SIGINT,
--set passed to its owner, supervision (restart with back-off) that never restarts into motion."""
from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import HapticFeedback, Health, RobotState
from t2h.services.harness.up import build_parser, check_settings, plan
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import port_in_use
from t2h.services.runtime.service import open_session

from .util import LOADED_WATCHDOG_MS, ROOT, Collector, commander_has_stream, free_port, wait_until

SERVICES = {"sensor", "haptics", "autonomy", "commander", "quest_bridge", "world"}
#: The operator's console runs too where its extra is installed.
CONSOLE = importlib.util.find_spec("aiohttp") is not None


class Up:
    """``t2h up --sim`` as a child process on free loopback ports; its output in a file."""

    def __init__(self, tmp_path, *extra: str, zport: int | None = None, qport: int | None = None, tag: str = "up"):
        self.zport, self.qport, self.cport = zport or free_port(), qport or free_port(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zport}"
        self.out_path = tmp_path / f"{tag}.out"
        self.logs = tmp_path / f"{tag}_logs"
        self._log = open(self.out_path, "w")
        self.p = subprocess.Popen([sys.executable, "-m", "t2h", "up", "--sim", "--router", self.endpoint,
                                   "--quest-host", "127.0.0.1", "--quest-port", str(self.qport),
                                   "--console-port", str(self.cport), "--webxr-port", "0", "--logs", str(self.logs), *extra],
                                  cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT, text=True)

    def out(self) -> str:
        return self.out_path.read_text()

    def wait_up(self, timeout: float = 90.0) -> str:
        wait_until(lambda: "T2H is up" in self.out() or self.p.poll() is not None, timeout=timeout,
                   what="the ready message")
        assert self.p.poll() is None, self.out()
        return self.out()

    def child_pid(self, command: str) -> int:
        """The PID of the child running ``t2h <command>`` (found by its parent, this launcher)."""
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    argv = f.read().split(b"\0")
            except (OSError, ValueError, IndexError):
                continue
            if ppid == self.p.pid and argv[1:4] == [b"-m", b"t2h", command.encode()]:
                return int(entry)
        raise AssertionError(f"no child running t2h {command}")

    def interrupt(self) -> list[str]:
        """Ctrl-C: SIGINT to the launcher only (its children are in sessions of their own)."""
        self.p.send_signal(signal.SIGINT)
        assert self.p.wait(60) == 0, self.out()
        self._log.close()
        stopped = [line for line in self.out().splitlines() if line.startswith("stopped:")]
        assert stopped, self.out()
        return stopped[0][len("stopped: "):].split(", ")

    def close(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(30)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._log.close()


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_up_sim_starts_everything_and_stops_on_sigint_then_starts_again(tmp_path):
    # the watchdog widened, as in every test not about it (a loaded machine stalls the app's stream)
    up = Up(tmp_path, "--set", f"commander.safety.watchdog_timeout_ms={LOADED_WATCHDOG_MS}")
    session = None
    try:
        out = up.wait_up()
        # a live line while starting, then "up" once every service's liveliness token was seen
        assert "starting: " in out.split("T2H is up")[0], out
        assert f"T2H is up: {6 + CONSOLE} services alive after " in out and f"127.0.0.1:{up.qport}" in out
        session = open_session(ZenohConfig(mode="client", connect=[up.endpoint]))
        services: set[str] = set()
        health = Collector(session, keys.health_all("panda"), Health, keep=1,
                           on_message=lambda h, _t: services.add(h.service))
        feedback = Collector(session, keys.haptic_feedback("panda"), HapticFeedback)
        robot = Collector(session, keys.robot_state("panda"), RobotState)
        cols = [health, feedback, robot]
        wait_until(lambda: SERVICES | {"up"} <= services, timeout=40, what=f"health from {SERVICES} and up (got {services})")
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
        # a Quest app connects, holds the index trigger and feels the plum within seconds
        from .quest_client import QuestClient
        with QuestClient("127.0.0.1", up.qport) as app:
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
        codes = up.interrupt()
        assert codes and all(part.endswith("=0") for part in codes), up.out()  # clean stops, not -15 / -2
        # Started again at once on the same ports: what the last run left in TIME-WAIT is not a listener.
        # (This test's own session is still open, so the router closed its link actively.)
        assert not port_in_use("127.0.0.1", up.zport) and not port_in_use("127.0.0.1", up.qport)
        again = Up(tmp_path, zport=up.zport, qport=up.qport, tag="again")
        try:
            again.wait_up()
            assert all(part.endswith("=0") for part in again.interrupt()), again.out()
        finally:
            again.close()
    finally:
        if session is not None:
            session.close()
        up.close()


def test_set_goes_to_the_service_that_owns_the_key():
    args = build_parser().parse_args(["--sim", "--set", "haptics.alpha=500", "--set", "log_level=debug",
                                      "--set", "sensor.default.fps=30", "--set", "commander.safety.watchdog_timeout_ms=200"])
    children = dict(plan(args, "tcp/127.0.0.1:7447"))
    assert set(children) == {"router"} | SERVICES | ({"console"} if CONSOLE else set())
    for name, argv in children.items():
        sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
        assert ("haptics.alpha=500" in sets) == (name == "haptics"), (name, sets)
        assert ("sensor.default.fps=30" in sets) == (name == "sensor"), (name, sets)
        assert ("commander.safety.watchdog_timeout_ms=200" in sets) == (name == "commander"), (name, sets)
        assert "log_level=debug" in sets  # a shared key: every service
    check_settings(list(children.items()))  # every child accepts what it is given


@pytest.mark.parametrize("bad, says", [
    ("foo.bar=1", "no service has a [foo] table"),
    ("press.cycles=2", "t2h up does not start the press service"),
    ("haptics.alpha=abc", "haptics: invalid configuration"),
    ("robot=other", "use --robot"),
])
def test_a_key_no_started_service_takes_is_an_error_before_anything_starts(tmp_path, bad, says):
    r = subprocess.run([sys.executable, "-m", "t2h", "up", "--sim", "--logs", str(tmp_path / "logs"), "--set", bad],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and says in r.stderr, r.stderr
    assert r.stderr.startswith("t2h up: ") and "Traceback" not in r.stderr
    assert not (tmp_path / "logs").exists()  # nothing was started


def _held_still(robot: Collector[RobotState], seconds: float) -> list[RobotState]:
    """``seconds`` of robot states (by their stamps) from now, from one commander."""
    t0 = time.time_ns()
    msgs = wait_until(lambda: (m := [s for s in robot.msgs() if s.header.stamp_ns >= t0]) and
                      m[-1].header.stamp_ns - m[0].header.stamp_ns >= seconds * 1e9 and m,
                      timeout=30 + 5 * seconds, what=f"{seconds} s of robot states")
    return msgs


def _moved_mm(states: list[RobotState]) -> float:
    p0 = states[0].position_m
    return max(max(abs(a - b) for a, b in zip(s.position_m, p0)) for s in states) * 1000


def _drive(app, robot: Collector[RobotState], attempts: int = 3) -> None:
    """Release the deadman, press it again with the hand moving: the arm moves (teleop). (A stalled
    stream on a loaded machine can trip the watchdog, which also wants a re-press: try again.)"""
    for attempt in range(attempts):
        app.set_inputs("right", lower=False)
        app.set_twist("right")
        time.sleep(0.3)
        app.set_twist("right", linear=(0.03, 0.0, 0.0))
        app.set_inputs("right", lower=True)
        wait_until(lambda: (s := robot.last()) is not None and s.mode == "teleop", timeout=20, what="teleop")
        window = _held_still(robot, 0.5)
        if all(s.mode == "teleop" for s in window) or attempt == attempts - 1:
            assert _moved_mm(window) > 3.0, [s.mode for s in window]
            return


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_up_restarts_a_killed_commander_and_bridge_and_nothing_restarts_into_motion(tmp_path):
    from .quest_client import QuestClient

    # The watchdog widened as in the other tests that are not about it (a loaded machine stalls streams);
    # a dead bridge still trips it, long before the restarted bridge is up.
    up = Up(tmp_path, "--set", "haptics.alpha=500",
            "--set", f"commander.safety.watchdog_timeout_ms={LOADED_WATCHDOG_MS}")
    session = app = None
    try:
        up.wait_up()
        assert '"alpha": 500.0' in (up.logs / "haptics.log").read_text()  # --set reached its owner ...
        session = open_session(ZenohConfig(mode="client", connect=[up.endpoint]))
        robot = Collector(session, keys.robot_state("panda"), RobotState, keep=5000)
        up_health = Collector(session, keys.health("panda", "up", "up"), Health, keep=1)
        app = QuestClient("127.0.0.1", up.qport).connect()
        app.start_stream(72.0)
        commander_has_stream(robot)
        _drive(app, robot)  # the operator holds A and moves the hand: the arm follows

        # kill -9 the commander while the operator keeps holding A and moving
        pid = up.child_pid("commander")
        os.kill(pid, signal.SIGKILL)
        t_kill = time.time_ns() + 200_000_000  # states stamped later are the new commander's
        wait_until(lambda: "commander exited with code -9; restarting in 1 s" in up.out(), timeout=20,
                   what="the launcher seeing the commander die")
        wait_until(lambda: (h := up_health.last()) is not None and h.counters.get("restarts_commander") == 1
                   and "commander:down" not in h.flags, timeout=60, what=f"up's health (last {up_health.last()})")
        new_pid = up.child_pid("commander")
        assert new_pid != pid
        wait_until(lambda: (s := robot.last()) is not None and s.header.stamp_ns > t_kill
                   and s.last_command_age_ms is not None, timeout=60, what="the restarted commander's state")
        still = _held_still(robot, 2.0)
        assert all(s.mode != "teleop" for s in still) and _moved_mm(still) < 0.5, \
            "a restarted commander must not move on a deadman held through its restart"
        _drive(app, robot)  # released and pressed again: moves
        wait_until(lambda: "commander restarted 1x" in up.out(), timeout=20, what="the restart in the status line")

        # kill -9 the Quest bridge: the app reconnects to the restarted one, A still held, hand moving
        os.kill(up.child_pid("quest-bridge"), signal.SIGKILL)
        wait_until(lambda: "quest_bridge exited with code -9" in up.out(), timeout=20, what="the bridge's death seen")
        t_dead = time.time_ns()
        deadline = time.monotonic() + 60
        while True:
            try:
                app.reconnect(pause_s=0.5)
                break
            except OSError:
                assert time.monotonic() < deadline, "the restarted bridge never accepted the app"
        app.start_stream(72.0)  # a failed attempt stopped the app's stream
        wait_until(lambda: (s := robot.last()) is not None and s.header.stamp_ns > t_dead
                   and s.last_command_age_ms is not None and s.last_command_age_ms < 200, timeout=30,
                   what="the commander receiving the restarted bridge's stream")
        still = _held_still(robot, 2.0)
        assert all(s.mode != "teleop" for s in still) and _moved_mm(still) < 0.5, \
            "the deadman held through a bridge restart must be pressed again"
        _drive(app, robot)
        wait_until(lambda: (h := up_health.last()) is not None and h.counters.get("restarts_quest_bridge") == 1,
                   timeout=30, what="the bridge's restart in up's health")
        app.close()
        app = None
        robot.close()
        up_health.close()
        codes = up.interrupt()
        assert all(part.endswith("=0") for part in codes), up.out()
    finally:
        if app is not None:
            app.close()
        if session is not None:
            session.close()
        up.close()


def test_health_command_sees_live_services(router, make_settings):
    from t2h.services.haptics.config import HapticsSettings
    from t2h.services.haptics.service import HapticsService
    svc = HapticsService(make_settings(HapticsSettings)).start()
    try:
        base = [sys.executable, "-m", "t2h", "health", "--set", f'zenoh.connect=["{router}"]']
        ok = subprocess.run(base + ["haptics", "--watch", "2.5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert ok.returncode == 0, ok.stderr
        assert "alive: haptics (haptics)" in ok.stdout
        # the compact table: a header, one row per service (alive, state, rate, latency, flags)
        table = ok.stdout.split("alive:")[0]
        assert "service" in table and "alive" in table and "flags" in table, ok.stdout
        row = next(line for line in table.splitlines() if line.startswith("haptics"))
        assert "yes" in row and "degraded" in row and "left,right:no_frames" in table, ok.stdout
        assert max(len(line) for line in table.splitlines()) <= 100, ok.stdout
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
    assert ".rs:" not in down.stderr and "no answer within 1 s" in down.stderr  # no Rust source paths
