"""``t2h commander`` with the kinematic backend over real Zenoh (an in-process router, real sessions).

The operator is the test: it publishes ControllerState on the right hand's key at ~100 Hz from a
thread, like the Quest bridge does; the robot is observed only through what the commander publishes
(robot/state, robot/command). Most tests run the commander in-process (fast to start); the SIGTERM,
garbage-input and E-stop CLI tests run it as a real ``t2h commander`` process.
"""
from __future__ import annotations

import math
import signal
import threading
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, EStop, GraspTighten, Header, ObjectState, OperatorCommand, RobotState
from t2h.services.command.commander.service import CommanderService, CommanderSettings

from .util import (
    LOADED_WATCHDOG_MS,
    T2H,
    Collector,
    Operator,
    Proc,
    arm_deadman,
    header,
    put,
    settle,
    speed_of,
    stamped_since,
    states,
    wait_until,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
ROBOT = "panda"


# ---- fixtures ---------------------------------------------------------------------------------------
@pytest.fixture
def commander_factory(make_settings):
    started: list[CommanderService] = []

    def _make(*overrides: str) -> CommanderService:
        # Tests that are not about the watchdog widen it so that a loaded machine (several test suites at
        # once on 2 cores) cannot trip it mid-test; the watchdog tests set the 100 ms default back.
        svc = CommanderService(make_settings(CommanderSettings, f"commander.safety.watchdog_timeout_ms={LOADED_WATCHDOG_MS}",
                                             *overrides)).start()
        started.append(svc)
        return svc

    yield _make
    for svc in started:
        svc.stop()


@pytest.fixture
def commander(commander_factory):
    return commander_factory()


@pytest.fixture
def op(zsession):
    o = Operator(zsession)
    yield o
    o.close()


@pytest.fixture
def watch(zsession):
    w = states(zsession)
    yield w
    w.close()


# ---- the arm ---------------------------------------------------------------------------------------
def test_deadman_twist_moves_and_release_stops(commander, op, watch):
    s0 = arm_deadman(op, watch, linear_mps=(0.05, 0.0, -0.02), angular_radps=(0.0, 0.0, 0.3))
    t = time.monotonic()
    time.sleep(1.0)
    moving = watch.since(t)
    v = speed_of(moving, "position_m", 0)
    vz = speed_of(moving, "position_m", 2)
    # 0.05 m/s commanded. Loose below: on a loaded machine the loop stalls and (by design) integrates at most
    # 0.1 s of a stall; never faster than commanded.
    assert 0.025 < v < 0.055, v
    assert -0.022 < vz < -0.01, vz
    assert all(s.mode == "teleop" for s in moving)
    assert abs(moving[-1].linear_mps[0] - 0.05) < 1e-6
    assert abs(moving[-1].angular_radps[2] - 0.3) < 1e-6
    assert moving[-1].orientation_xyzw != s0.orientation_xyzw  # the yaw rate turned it

    op.set(button_a=False)  # release A, still sending the twist
    wait_until(lambda: watch.last().mode == "idle", timeout=5, what="idle after release")
    rest = settle(watch, 0.2)
    assert rest.linear_mps == (0.0, 0.0, 0.0) and rest.angular_radps == (0.0, 0.0, 0.0)
    later = settle(watch, 0.5)
    assert later.position_m == rest.position_m  # it stays put while A is released
    assert rest.position_m[0] > s0.position_m[0] + 0.03


def test_watchdog_stops_arm_holds_gripper_and_rearms(commander_factory, op, watch, zsession):
    commander_factory("commander.safety.watchdog_timeout_ms=100")  # the default
    sent = Collector(zsession, keys.controller_state(ROBOT, "right"), ControllerState)  # the operator's stamps
    for _ in range(5):  # moving and closing; a loaded machine may trip the 100 ms watchdog here: re-arm then
        op.set(index_trigger=0.0)
        arm_deadman(op, watch, linear_mps=(0.05, 0.0, 0.0), index_trigger=1.0)
        time.sleep(0.5)
        if watch.last().mode == "teleop" and watch.last().gripper_speed_mps < 0:
            break
    else:
        raise AssertionError("could not get 0.5 s of teleop without a spurious watchdog trip")
    op.pause()  # the operator stream goes silent with A and the trigger held
    last = sent.last()  # (if the very last one is still in flight: an earlier one, the bound still holds)
    sent.close()
    st = wait_until(lambda: [s for s in watch.msgs() if s.header.stamp_ns > last.header.stamp_ns
                             and s.mode == "watchdog"], timeout=5, what="watchdog mode")[0]
    # Measured on the messages' own stamps (one host clock), not on when this test process saw them:
    # the trip comes after at least 100 ms without a sample (the sample reached the commander after it
    # was stamped), and the commander's own count of the silence says so too. The upper bound is loose
    # (a loaded machine delays the cycle); the exact 100 ms is held on a fake clock in test_commander_logic.
    delay = (st.header.stamp_ns - last.header.stamp_ns) / 1e9
    assert 0.1 <= delay < 1.0, delay
    assert st.last_command_age_ms >= 100
    assert st.linear_mps == (0.0, 0.0, 0.0)
    held = settle(watch, 0.4)
    still = settle(watch, 0.4)
    assert still.position_m == held.position_m  # the arm stays stopped
    assert abs(still.gripper_width_m - held.gripper_width_m) < 1e-9  # the gripper holds its width
    assert still.mode == "watchdog" and "watchdog" in still.message

    # The stream comes back with A still held: nothing moves until A is released and pressed again.
    op.resume()
    wait_until(lambda: watch.last().mode == "idle", timeout=5, what="idle once fresh again")
    back = settle(watch, 0.4)
    assert back.position_m == still.position_m and back.gripper_width_m == still.gripper_width_m
    op.set(button_a=False, index_trigger=0.0)
    time.sleep(0.1)
    op.set(button_a=True)
    wait_until(lambda: watch.last().mode == "teleop" and watch.last().position_m[0] > back.position_m[0] + 0.005,
               timeout=5, what="moving again after re-pressing A")


def test_limits_reapplied_whatever_the_sender_did(commander_factory, op, zsession, watch):
    # A permissive mapping (as a misconfigured or hostile sender would do) cannot get past the safety limits.
    commander_factory("commander.mapping.v_lin_max_mps=1.5", "commander.mapping.v_ang_max_radps=2.5",
                      "commander.safety.max_linear_mps=0.1", "commander.safety.max_angular_radps=1.0")
    cmds = Collector(zsession, keys.robot_command(ROBOT), OperatorCommand)
    try:
        arm_deadman(op, watch, linear_mps=(1.2, -1.4, 0.0), angular_radps=(2.4, 0.0, -2.0))
        t = time.monotonic()
        time.sleep(0.5)
        moving = watch.since(t)
        for s in moving:
            assert all(abs(v) <= 0.1 + 1e-9 for v in s.linear_mps), s.linear_mps
            assert all(abs(w) <= 1.0 + 1e-9 for w in s.angular_radps), s.angular_radps
        assert moving[-1].linear_mps[:2] == pytest.approx((0.1, -0.1))
        assert moving[-1].angular_radps == pytest.approx((1.0, 0.0, -1.0))
        assert abs(speed_of(moving, "position_m", 0) - 0.1) < 0.01
        applied = [c for c in cmds.since(t) if c.deadman]
        assert applied and all(max(abs(v) for v in c.linear_mps) <= 0.1 + 1e-9 for c in applied)
    finally:
        cmds.close()


def test_workspace_box(commander_factory, op, watch):
    # Start 2 cm below the box's top and 2 cm inside its +y side; push up and out.
    commander_factory("commander.kinematic.start_position_m=[0.5,0.28,0.48]",
                      "commander.safety.workspace_min_m=[0.3,-0.3,0.1]", "commander.safety.workspace_max_m=[0.7,0.3,0.5]")
    arm_deadman(op, watch, linear_mps=(0.05, 0.08, 0.08))
    wait_until(lambda: watch.last().workspace_limited, timeout=5, what="workspace_limited")
    # sliding along the wall in x: judged on the commander's own states (a stalled loop on a loaded
    # machine integrates less in the test's 0.8 s than the clock shows)
    s = wait_until(lambda: (s := watch.last()).position_m[0] > 0.53 and s, timeout=10, what="sliding along the wall")
    assert s.mode == "teleop" and s.workspace_limited
    assert s.position_m[1] <= 0.3 + 1e-3 and s.position_m[2] <= 0.5 + 1e-3, s.position_m
    assert s.position_m[1] > 0.295 and s.position_m[2] > 0.495  # it got to the wall...
    assert s.position_m[0] > 0.53  # ...and keeps sliding along it in x
    assert abs(s.linear_mps[1]) < 1e-6 and abs(s.linear_mps[2]) < 1e-6
    # Inward motion is allowed at once.
    op.set(linear_mps=(0.0, -0.05, -0.05))
    wait_until(lambda: watch.last().position_m[2] < 0.48, timeout=5, what="moving back inside")
    assert not watch.last().workspace_limited


# ---- E-stop ----------------------------------------------------------------------------------------
def test_estop_latches_until_reset(commander, op, watch, zsession):
    arm_deadman(op, watch, linear_mps=(0.05, 0.0, 0.0))
    put(zsession, keys.estop(ROBOT), EStop(header=header(), engage=True, reason="test"))
    wait_until(lambda: watch.last().estop and watch.last().mode == "estop", timeout=5, what="estop")
    a = settle(watch, 0.2)
    assert a.linear_mps == (0.0, 0.0, 0.0) and "E-stop" in a.message
    # Operator input keeps coming (release, press again, triggers): the latch holds.
    op.set(button_a=False)
    time.sleep(0.1)
    op.set(button_a=True, index_trigger=1.0)
    b = settle(watch, 0.6)
    assert b.mode == "estop" and b.estop and b.position_m == a.position_m and b.gripper_width_m == a.gripper_width_m
    # A second engage is harmless; the reset is explicit.
    put(zsession, keys.estop(ROBOT), EStop(header=header(), engage=True, reason="again"))
    put(zsession, keys.estop(ROBOT), EStop(header=header(), engage=False, reason="test reset"))
    wait_until(lambda: not watch.last().estop, timeout=5, what="estop reset")
    # After a reset held controls do nothing until released and pressed again.
    c = settle(watch, 0.4)
    assert c.mode == "idle" and c.position_m == b.position_m and c.gripper_width_m == b.gripper_width_m
    op.set(button_a=False, index_trigger=0.0)
    time.sleep(0.1)
    op.set(button_a=True)
    wait_until(lambda: watch.last().position_m[0] > c.position_m[0] + 0.005, timeout=5, what="moving after reset")


def _cli(router: str, *args: str) -> tuple[int, str]:
    import subprocess
    r = subprocess.run(T2H + ["commander", "estop", *args, "--set", f'zenoh.connect=["{router}"]'],
                       capture_output=True, text=True, timeout=60)
    return r.returncode, r.stdout + r.stderr


def test_estop_cli(commander, op, watch, router):
    arm_deadman(op, watch, linear_mps=(0.03, 0.0, 0.0))
    rc, out = _cli(router)
    answered_ns = time.time_ns()
    assert rc == 0, out
    assert "estop=True" in out and "mode=estop" in out
    # the commander answered once the E-stop was engaged: every state it published after the answer
    # shows it (a state published just before may still be on its way when the CLI returns)
    after = stamped_since(watch, answered_ns, span_ms=50, what="robot states after the E-stop answer")
    assert after and all(s.estop and s.mode == "estop" for s in after), after[:3]
    a = settle(watch, 0.3)
    assert a.position_m == settle(watch, 0.3).position_m
    rc, out = _cli(router, "--reset", "--reason", "operator checked the cell")
    assert rc == 0, out
    assert "estop=False" in out
    wait_until(lambda: not watch.last().estop, timeout=5, what="estop reset")


def test_estop_cli_without_commander_fails_clearly(router):
    rc, out = _cli(router, "--timeout-s", "1")
    assert rc == 1 and "no commander answered" in out


# ---- the gripper -----------------------------------------------------------------------------------
def test_index_closes_at_vg_release_stops_grip_opens(commander_factory, op, watch):
    commander_factory("commander.kinematic.gripper_start_width_m=0.05")  # below the open width (0.07)
    arm_deadman(op, watch)  # A held, no twist: the gripper does not need A
    op.set(button_a=False)
    w0 = watch.last().gripper_width_m
    assert w0 == pytest.approx(0.05)
    op.set(index_trigger=0.9)
    wait_until(lambda: watch.last().gripper_speed_mps < -0.004, timeout=5, what="closing")
    t = time.monotonic()
    time.sleep(1.0)
    closing = watch.since(t)
    v = speed_of(closing, "gripper_width_m")
    assert -0.0055 < v < -0.0025, v  # v_g = 0.005 m/s (loose below: stalls on a loaded machine)
    assert closing[-1].gripper_speed_mps == pytest.approx(-0.005)  # the fingers' own speed: exactly v_g
    assert all(s.position_m == closing[0].position_m for s in closing)  # the arm does not move
    op.set(index_trigger=0.0)
    wait_until(lambda: watch.last().gripper_speed_mps == 0.0, timeout=5, what="stopped")
    stopped = settle(watch, 0.1)
    assert 0.04 < stopped.gripper_width_m < 0.0495
    assert settle(watch, 0.5).gripper_width_m == stopped.gripper_width_m  # stays at the current width
    op.set(grip_trigger=1.0)
    wait_until(lambda: watch.last().gripper_speed_mps > 0.005, timeout=5, what="opening")
    t = time.monotonic()
    time.sleep(0.3)
    assert 0.005 < speed_of(watch.since(t), "gripper_width_m") < 0.011  # open speed 0.01 m/s
    assert watch.last().gripper_speed_mps == pytest.approx(0.01)
    op.set(grip_trigger=0.0)
    wait_until(lambda: watch.last().gripper_speed_mps == 0.0, timeout=5, what="stopped")
    assert stopped.gripper_width_m < settle(watch, 0.1).gripper_width_m < 0.07


def test_operator_open_wins_and_disables_tightening_until_next_grasp(commander_factory, op, watch, zsession):
    # A generous world max age: a gap in the test's world stream must not end the grasp mid-test.
    commander_factory("commander.kinematic.gripper_start_width_m=0.05", "commander.object_max_age_ms=3000")
    def world(force: float) -> None:
        put(zsession, keys.sim_object(ROBOT), ObjectState(header=header(), object_id="cube", position_m=(0.4, 0, 0.1),
                                                          held=force > 0, grip_force_n=force))

    def tighten(grasp_id: int, delta: float = 0.002) -> None:
        put(zsession, keys.grasp_tighten(ROBOT), GraspTighten(header=header(), delta_m=delta, grasp_id=grasp_id))

    stop_world = threading.Event()
    force = {"n": 0.0}

    def world_loop():
        while not stop_world.wait(0.02):
            world(force["n"])

    wt = threading.Thread(target=world_loop, daemon=True)
    wt.start()
    try:
        arm_deadman(op, watch)
        op.set(button_a=False, index_trigger=1.0)
        time.sleep(0.5)
        force["n"] = 5.0  # the fingers meet the object
        wait_until(lambda: watch.last().grasped and watch.last().grasp_id == 1, timeout=5, what="grasp 1")
        op.set(index_trigger=0.0)  # operator stops closing
        wait_until(lambda: watch.last().gripper_speed_mps == 0.0, timeout=5, what="gripper stopped")
        s = settle(watch, 0.2)
        assert s.autonomy_allowed

        # Tightening narrows the grasp and never moves the arm.
        tighten(grasp_id=1, delta=0.002)
        wait_until(lambda: watch.last().gripper_width_m < s.gripper_width_m - 0.0019, timeout=5, what="tightened")
        t = settle(watch, 0.4)
        assert t.gripper_width_m == pytest.approx(s.gripper_width_m - 0.002, abs=1e-4)
        assert t.position_m == s.position_m and t.linear_mps == (0.0, 0.0, 0.0) and t.mode != "teleop"
        tighten(grasp_id=7)  # not the current grasp: ignored
        assert settle(watch, 0.3).gripper_width_m == t.gripper_width_m

        # The operator opens: it wins, and the autonomy is disabled for this grasp.
        op.set(grip_trigger=1.0)
        wait_until(lambda: not watch.last().autonomy_allowed, timeout=5, what="autonomy disabled")
        wait_until(lambda: watch.last().gripper_speed_mps > 0, timeout=5, what="opening")
        op.set(grip_trigger=0.0)
        wait_until(lambda: watch.last().gripper_speed_mps == 0.0, timeout=5, what="stopped")
        o = settle(watch, 0.2)
        assert o.grasped and o.gripper_width_m > t.gripper_width_m  # still touching, but opened
        tighten(grasp_id=1)
        # the reason is this request's own (the earlier grasp-7 request left "tighten ignored: grasp_id 7 ...")
        wait_until(lambda: "tighten ignored: operator opened the gripper" in watch.last().message, timeout=5,
                   what="the request ignored: autonomy disabled")
        after = settle(watch, 0.4)
        assert after.gripper_width_m == o.gripper_width_m and not after.autonomy_allowed

        # The next grasp re-allows it.
        force["n"] = 0.0
        wait_until(lambda: not watch.last().grasped, timeout=5, what="grasp ended")
        force["n"] = 6.0
        wait_until(lambda: watch.last().grasped and watch.last().grasp_id == 2, timeout=5, what="grasp 2")
        g2 = settle(watch, 0.2)
        assert g2.autonomy_allowed
        tighten(grasp_id=2, delta=0.001)
        wait_until(lambda: watch.last().gripper_width_m < g2.gripper_width_m - 0.0009, timeout=5, what="tightened 2")
        assert watch.last().position_m == g2.position_m
    finally:
        stop_world.set()
        wt.join(2)


def test_tightening_is_refused_while_the_operator_drives_the_gripper(commander_factory, op, watch, zsession):
    commander_factory("commander.object_max_age_ms=3000")
    put_obj = lambda f: put(zsession, keys.sim_object(ROBOT), ObjectState(  # noqa: E731
        header=header(), object_id="cube", position_m=(0.4, 0, 0.1), held=True, grip_force_n=f))
    arm_deadman(op, watch)
    op.set(button_a=False, index_trigger=1.0)  # operator keeps closing
    stop = threading.Event()
    th = threading.Thread(target=lambda: [put_obj(3.0) for _ in iter(lambda: stop.wait(0.02), True)], daemon=True)
    th.start()
    try:
        wait_until(lambda: watch.last().grasped, timeout=5, what="grasped")
        s = settle(watch, 0.2)
        put(zsession, keys.grasp_tighten(ROBOT), GraspTighten(header=header(), delta_m=0.005, grasp_id=s.grasp_id))
        t = time.monotonic()
        time.sleep(0.5)
        # Still closing at v_g (not jumping by 5 mm at the tightening speed): the operator drives.
        v = speed_of(watch.since(t), "gripper_width_m")
        assert -0.0055 < v < -0.0025, v
        assert watch.last().gripper_speed_mps == pytest.approx(-0.005)
        wait_until(lambda: watch.last().message == "tighten ignored: operator is driving the gripper", timeout=5,
                   what="the tightening ignored while the operator drives")
    finally:
        stop.set()
        th.join(2)


# ---- state stream ----------------------------------------------------------------------------------
def test_state_published_at_100hz_or_more(commander, watch):
    wait_until(lambda: len(watch.items) > 10, timeout=10, what="states")
    t = time.monotonic()
    time.sleep(2.0)
    got = watch.since(t)
    # 100 Hz over 2 s is 200 states (measured ~100 Hz on an idle machine); the bounds are loose because
    # a loaded 2-core machine stalls the loop (skipped cycles are not made up): this checks the behaviour.
    assert len(got) >= 100, len(got)
    seqs = [s.header.seq for s in got]
    assert seqs == sorted(seqs)
    span = (got[-1].header.stamp_ns - got[0].header.stamp_ns) / 1e9
    assert (seqs[-1] - seqs[0]) / span >= 50, (seqs[-1] - seqs[0]) / span
    s = got[-1]
    assert s.backend == "kinematic" and s.mode == "idle" and s.last_command_age_ms is None
    assert math.isclose(sum(c * c for c in s.orientation_xyzw), 1.0, rel_tol=1e-6)


# ---- as a real process -----------------------------------------------------------------------------
def _garbage_payloads() -> list[bytes]:
    return [b"", b"\x00", b"\xff" * 64, b"not msgpack at all", b"\x81\xa6schema\xa3bad",
            # well-formed envelopes of the wrong type / bad values
            RobotState(header=header(), backend="x", position_m=(0, 0, 0), gripper_width_m=0).encode(),
            b"\x83\xa6schema\xb3t2h.ControllerState\xa1v\x01\xa3msg\x81\xa4hand\xa4both",
            b"\xdf\xff\xff\xff\xff" + b"\x00" * 16]


def test_process_survives_garbage_and_stops_on_sigterm(router, zsession, tmp_path):
    env = {"T2H_ZENOH__CONNECT": f'["{router}"]'}
    proc = Proc(["commander", "--set", f"commander.safety.watchdog_timeout_ms={LOADED_WATCHDOG_MS}"], env=env,
                log_path=tmp_path / "commander.log")
    watch = states(zsession)
    op = Operator(zsession)
    try:
        wait_until(lambda: watch.last() is not None, timeout=30, what="first state from the process")
        all_keys = [keys.controller_state(ROBOT, "right"), keys.controller_state(ROBOT, "left"),
                    keys.grasp_tighten(ROBOT), keys.estop(ROBOT), keys.sim_object(ROBOT)]
        for _ in range(3):
            for k in all_keys:
                for g in _garbage_payloads():
                    zsession.put(k, g)
        for g in _garbage_payloads():  # the E-stop queryable too
            replies = list(zsession.get(keys.estop(ROBOT), payload=g or None, timeout=5))
            assert replies, "the E-stop queryable stopped answering"
        time.sleep(0.3)
        assert proc.alive(), proc.output()
        s = watch.last()
        assert not s.estop and s.mode == "idle"
        # ...and it still does its job.
        arm_deadman(op, watch, linear_mps=(0.0, 0.05, 0.0))
        y0 = watch.last().position_m[1]
        wait_until(lambda: watch.last().position_m[1] > y0 + 0.01, timeout=20, what="motion after garbage")
        assert proc.alive()
        n_before = len(watch.items)
        rc = proc.stop(signal.SIGTERM, timeout=20)
    finally:
        op.close()
        if proc.alive():
            proc.stop(signal.SIGKILL)
    out = proc.output()
    assert rc == 0, out
    assert "dropped bad payload" in out
    # its last publication (may still be on its way through the router when the process has exited)
    last = wait_until(lambda: (s := watch.last()).mode == "stopped" and s, timeout=5, what="the final stopped state")
    watch.close()
    assert len(watch.items) > n_before
    assert last.mode == "stopped", last
    assert last.linear_mps == (0.0, 0.0, 0.0) and last.angular_radps == (0.0, 0.0, 0.0)


def test_process_sigterm_while_moving_publishes_stopped(router, zsession, tmp_path):
    env = {"T2H_ZENOH__CONNECT": f'["{router}"]'}
    proc = Proc(["commander", "--set", f"commander.safety.watchdog_timeout_ms={LOADED_WATCHDOG_MS}"], env=env,
                log_path=tmp_path / "commander.log")
    watch = states(zsession)
    cmds = Collector(zsession, keys.robot_command(ROBOT), OperatorCommand)
    op = Operator(zsession)
    try:
        wait_until(lambda: watch.last() is not None, timeout=30, what="first state from the process")
        arm_deadman(op, watch, linear_mps=(0.05, 0.0, 0.0), grip_trigger=1.0)
        time.sleep(0.3)
        rc = proc.stop(signal.SIGTERM, timeout=20)
    finally:
        op.close()
        if proc.alive():
            proc.stop(signal.SIGKILL)
    assert rc == 0, proc.output()
    # the final state and, published after it, the final command (still on their way through the
    # router when the process has exited)
    wait_until(lambda: watch.last().mode == "stopped", timeout=5, what="the final stopped state")
    wait_until(lambda: not cmds.last().deadman, timeout=5, what="the final command")
    watch.close(), cmds.close()
    last = watch.last()
    assert last.mode == "stopped" and last.linear_mps == (0.0, 0.0, 0.0) and last.gripper_speed_mps == 0.0
    c = cmds.last()
    assert c.linear_mps == (0.0, 0.0, 0.0) and not c.deadman and c.gripper == "stop"


def test_another_app_taking_the_controls_must_press_the_deadman_again(commander_factory, zsession):
    svc = commander_factory()
    watch = states(zsession)
    op = Operator(zsession)
    try:
        op.set(session=1)
        arm_deadman(op, watch, linear_mps=(0.03, 0.0, 0.0))
        wait_until(lambda: abs(watch.last().linear_mps[0]) > 0.02, timeout=10, what="moving along +x")
        # a second headset connects and the bridge hands it the controls: it holds A too
        op.set(session=2)
        wait_until(lambda: watch.last().mode != "teleop" or not any(watch.last().linear_mps), timeout=10,
                   what="the arm stopping after the takeover")
        wait_until(lambda: all(abs(v) < 1e-9 for v in watch.last().linear_mps), timeout=10, what="zero twist")
        time.sleep(0.3)
        assert all(abs(v) < 1e-9 for v in watch.last().linear_mps)  # held A is not enough
        assert svc.core.counts["source_changes"] == 1
        arm_deadman(op, watch, linear_mps=(0.03, 0.0, 0.0))  # released, then pressed again: it moves
        wait_until(lambda: abs(watch.last().linear_mps[0]) > 0.02, timeout=10, what="moving again")
    finally:
        op.close()
        watch.close()


def test_old_stamped_samples_count_as_missing_when_stamp_checking_is_on(commander_factory, zsession):
    svc = commander_factory("commander.safety.max_command_stamp_age_ms=200", "commander.safety.watchdog_timeout_ms=300")
    watch = states(zsession)
    pub = zsession.declare_publisher(keys.controller_state(ROBOT, "right"), **keys.CONTROL.publisher_kwargs())

    def send(n, lag_s, a):
        for i in range(n):
            msg = ControllerState(header=Header(seq=i, stamp_ns=time.time_ns() - int(lag_s * 1e9), source="wan"),
                                  hand="right", button_a=a, linear_mps=(0.03, 0.0, 0.0) if a else (0.0, 0.0, 0.0))
            pub.put(msg.encode())
            time.sleep(0.01)

    try:
        wait_until(lambda: watch.last() is not None, what="robot state")
        send(50, 1.0, False)
        send(100, 1.0, True)  # a burst of 1 s old samples, as after a WAN stall: not commands
        # counted by the commander's own cycle (its input queue may still hold the last ones)
        wait_until(lambda: svc.core.counts["old_samples_dropped"] >= 140, timeout=5, what="the old samples counted")
        assert watch.last().mode in ("idle", "watchdog") and all(abs(v) < 1e-9 for v in watch.last().linear_mps)
        send(30, 0.0, False)
        send(60, 0.0, True)  # fresh samples drive as usual
        wait_until(lambda: watch.last().mode == "teleop" and watch.last().linear_mps[0] > 0.02, timeout=10,
                   what="teleop with fresh samples")
    finally:
        pub.undeclare()
        watch.close()


def test_estop_command_without_a_router_says_so_instead_of_hanging():
    import subprocess
    import sys

    from .util import ROOT, free_port
    r = subprocess.run([sys.executable, "-m", "t2h", "commander", "estop", "--timeout-s", "1", "--set",
                        f'zenoh.connect=["tcp/127.0.0.1:{free_port()}"]'], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and "cannot reach a router" in r.stderr
