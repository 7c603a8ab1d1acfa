"""The command path end to end: Quest app (test client) -> ``t2h quest-bridge`` -> Zenoh -> ``t2h commander``.

Both services run as real processes against an in-process Zenoh router on a free loopback port; the
app is :class:`tests.quest_client.QuestClient` (the stock Quest2ROS app, streaming at 72 Hz). The
bridge's Quest2ROS axis map is set to identity here so the app's twist is the robot's twist. The robot
is observed only through the commander's published RobotState.
"""
from __future__ import annotations

import signal
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, OperatorCommand

from .quest_client import QuestClient
from .util import Collector, Proc, free_port, speed_of, states, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(150)]
ROBOT = "panda"
STARTUP = 60.0
WATCHDOG_MS = 250


class Loop:
    """A commander and a quest-bridge process, and the app connected to the bridge."""

    def __init__(self, router: str, tmp_path, *commander_sets: str):
        env = {"T2H_ZENOH__CONNECT": f'["{router}"]'}
        csets = []
        for s in commander_sets:
            csets += ["--set", s]
        self.commander = Proc(["commander", *csets], env=env, log_path=tmp_path / "commander.log")
        self.port = free_port()
        self.bridge = Proc(["quest-bridge", "--set", 'quest_bridge.host="127.0.0.1"',
                            "--set", f"quest_bridge.port={self.port}",
                            "--set", 'quest_bridge.q2r_axis_map.linear=["x","y","z"]',
                            "--set", 'quest_bridge.q2r_axis_map.angular=["x","y","z"]'],
                           env=env, log_path=tmp_path / "bridge.log")
        self.app: QuestClient | None = None

    def connect_app(self) -> QuestClient:
        def attempt():
            if not self.bridge.alive():
                raise AssertionError(f"quest-bridge exited early:\n{self.bridge.output()}")
            try:
                return QuestClient("127.0.0.1", self.port).connect()
            except (OSError, EOFError):  # not listening yet: again
                return None
        self.app = wait_until(attempt, STARTUP, interval=0.1, what="the bridge's TCP port")
        self.app.start_stream(72.0)
        return self.app

    def stop(self) -> tuple[int, int]:
        if self.app is not None:
            self.app.close()
        return self.bridge.stop(), self.commander.stop()


@pytest.fixture
def loop(router, tmp_path):
    made: list[Loop] = []

    def start(*commander_sets: str) -> Loop:
        lp = Loop(router, tmp_path, *commander_sets)
        made.append(lp)
        return lp
    yield start
    for lp in made:
        lp.stop()


def _fresh(watch: Collector):
    """The commander sees a fresh operator stream (the app -> bridge -> Zenoh -> commander path works)."""
    s = watch.last()
    return s is not None and s.last_command_age_ms is not None and s.last_command_age_ms < 100 and s


def _arm(app: QuestClient, watch: Collector, **twist):
    app.set_inputs("right", lower=False, index=0.0, middle=0.0)
    wait_until(lambda: _fresh(watch), timeout=STARTUP, what="operator state through the bridge")
    time.sleep(0.2)  # the mapping must see A released once before a press counts
    app.set_twist("right", **twist)
    app.set_inputs("right", lower=True)
    return wait_until(lambda: (s := watch.last()).mode == "teleop" and s, timeout=10, what="teleop mode")


def test_app_deadman_moves_release_stops_and_killing_the_bridge_stops_within_the_watchdog(loop, router, zsession):
    # 250 ms rather than the 100 ms default: two processes and the router share 2 loaded cores with other
    # suites, and a spurious trip (correctly) stops the arm until A is pressed again.
    lp = loop(f"commander.safety.watchdog_timeout_ms={WATCHDOG_MS}")
    watch = states(zsession)
    sent = Collector(zsession, keys.controller_state(ROBOT, "right"), ControllerState)  # the bridge's stamps
    try:
        app = lp.connect_app()
        s0 = _arm(app, watch, linear=(0.04, 0.0, 0.0))
        t = time.monotonic()
        time.sleep(1.0)
        moving = watch.since(t)
        assert all(s.mode == "teleop" for s in moving)
        assert moving[-1].linear_mps == pytest.approx((0.04, 0.0, 0.0))  # the app's twist, through the bridge
        v = speed_of(moving, "position_m", 0)
        assert 0.02 < v < 0.045, v  # 0.04 m/s (loose below: loop stalls on a loaded machine)
        assert watch.last().position_m[0] > s0.position_m[0] + 0.015

        # Releasing A stops it (the app keeps streaming the twist).
        app.set_inputs("right", lower=False)
        wait_until(lambda: watch.last().mode == "idle", timeout=10, what="idle after release")
        time.sleep(0.2)
        a = watch.last()
        time.sleep(0.5)
        assert watch.last().position_m == a.position_m and a.linear_mps == (0.0, 0.0, 0.0)

        # Moving again, then the bridge process dies (SIGKILL: no goodbye): the watchdog stops the arm.
        app.set_inputs("right", lower=True)
        wait_until(lambda: watch.last().mode == "teleop", timeout=10, what="teleop again")
        time.sleep(0.3)
        lp.bridge.p.send_signal(signal.SIGKILL)
        lp.bridge.p.wait(10)
        last = sent.last()  # (if the very last one is still in flight: an earlier one, the bound still holds)
        st = wait_until(lambda: [s for s in watch.msgs() if s.header.stamp_ns > last.header.stamp_ns
                                 and s.mode == "watchdog"], timeout=10, what="watchdog after the bridge died")[0]
        # On the messages' stamps (one host clock): at least the watchdog timeout after the bridge's last
        # sample, as the commander itself counted; loose above (a loaded machine delays the cycle).
        delay = (st.header.stamp_ns - last.header.stamp_ns) / 1e9
        assert WATCHDOG_MS / 1000 <= delay < WATCHDOG_MS / 1000 + 1.5, delay
        assert st.last_command_age_ms >= WATCHDOG_MS
        assert st.linear_mps == (0.0, 0.0, 0.0)
        time.sleep(0.3)
        b = watch.last()
        time.sleep(0.5)
        assert watch.last().position_m == b.position_m and watch.last().mode == "watchdog"
        print(f"\nbridge killed: commander in watchdog mode {delay * 1000:.0f} ms after its last sample")
        assert lp.commander.alive()
    finally:
        watch.close(), sent.close()


def test_app_index_closes_at_vg_and_release_stops(loop, zsession):
    lp = loop("commander.kinematic.gripper_start_width_m=0.06", "commander.safety.watchdog_timeout_ms=300")
    watch = states(zsession)
    cmds = Collector(zsession, keys.robot_command(ROBOT), OperatorCommand)
    try:
        app = lp.connect_app()
        app.set_inputs("right", lower=False, index=0.0, middle=0.0)
        wait_until(lambda: _fresh(watch), timeout=STARTUP, what="operator state through the bridge")
        time.sleep(0.2)
        w0 = watch.last().gripper_width_m
        app.set_inputs("right", index=0.9)
        wait_until(lambda: watch.last().gripper_speed_mps < -0.004, timeout=10, what="closing")
        t = time.monotonic()
        time.sleep(1.0)
        closing = watch.since(t)
        v = speed_of(closing, "gripper_width_m")
        assert -0.0055 < v < -0.0025, v  # v_g = 0.005 m/s (loose below: loop stalls on a loaded machine)
        assert closing[-1].gripper_speed_mps == pytest.approx(-0.005)  # the fingers' own speed: exactly v_g
        assert cmds.last().gripper == "close" and cmds.last().gripper_speed_mps == pytest.approx(0.005)
        app.set_inputs("right", index=0.0)
        wait_until(lambda: watch.last().gripper_speed_mps == 0.0, timeout=10, what="gripper stopped")
        time.sleep(0.1)
        a = watch.last().gripper_width_m
        time.sleep(0.5)
        assert watch.last().gripper_width_m == a and 0.0 < a < w0 - 0.004
        assert cmds.last().gripper == "stop"
        rc_b, rc_c = lp.stop()
        assert rc_b == 0 and rc_c == 0, (lp.bridge.output(), lp.commander.output())
    finally:
        watch.close(), cmds.close()
