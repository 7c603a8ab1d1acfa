"""The paper's grape scenario end to end: every service its own process over Zenoh.

router, ``t2h sensor`` (driver sim), ``t2h haptics``, ``t2h autonomy``, ``t2h commander`` (kinematic
backend, gripper starting open around the grape), ``t2h world`` (the grape on its stem). The test
plays the operator through the controller-state stream only, as the Quest bridge would: B to
calibrate with nothing touching, the index trigger to close at 5 mm/s until the vibration says
the grape is held (a gentle grasp), release; then A (deadman) and an upward hand motion to pick
the berry off its stem. With partial autonomy on, the slip is detected (SlipEvent), the grasp is
tightened by 1 mm (GraspTighten) and the grape comes off the stem in the fingers; with it off,
the same gentle grasp and the same lift let the grape slip out of the fingers.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import (
    AutonomyState,
    CalibrationStatus,
    ControllerState,
    GraspTighten,
    HapticFeedback,
    Header,
    Health,
    ObjectState,
    RobotState,
    SlipEvent,
)
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.service import open_session
from t2h.services.sim import objects
from t2h.services.sim.scene import make_scene

from .util import Collector, Proc, commander_has_stream, free_port, stamped_since, wait_stamped, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(280)]
ROBOT = "panda"
#: The operator stops closing when the vibration reaches this amplitude: a gentle hold of the grape
#: (about 1.1-1.4 N: enough to hold its 6 g, not enough to pull it off its 2 N stem).
GENTLE_AMPLITUDE = 0.655
#: The grip (N) that shows both outcomes: it holds the berry but cannot pull it off its stem
#: (capacity 2 mu F < 2.06 N), and 1 mm more (gels and berry in series, ~0.7 N/mm) can.
GENTLE_WINDOW_N = (0.95, 1.65)
MAX_ATTEMPTS = 3
LIFT_MPS = 0.015
LIFT_M = 0.0375


def drive(op, robot, done, timeout: float, what: str, **controls) -> None:
    """Hold ``controls`` until ``done()``; if the commander's watchdog tripped (a stalled publisher
    on a loaded machine), release and press again, as an operator would."""
    op.set(**controls)
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
        if robot.last() is not None and robot.last().mode == "watchdog":
            op.set()
            time.sleep(0.1)
            op.set(**controls)
        time.sleep(0.01)


def hold(robot: Collector, sim_s: float, what: str) -> None:
    """Let ``sim_s`` seconds of the commander's own stamps pass (not a sleep of the test's: on a loaded
    machine the services may get less time than the test)."""
    wait_stamped(robot, sim_s, since_ns=robot.last().header.stamp_ns, timeout=30 + 10 * sim_s, what=what)


class Operator:
    """Publishes the right controller's state at 60 Hz; the test changes ``state`` between steps."""

    def __init__(self, session, rate_hz: float = 60.0):
        self.pub = session.declare_publisher(keys.controller_state(ROBOT, "right"), **keys.CONTROL.publisher_kwargs())
        self.state: dict = {}
        self.period = 1.0 / rate_hz
        self.seq = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def set(self, **kw) -> None:
        with self._lock:
            self.state = dict(kw)

    def _run(self):
        while not self._stop.wait(self.period):
            with self._lock:
                kw = dict(self.state)
            msg = ControllerState(header=Header(seq=self.seq, stamp_ns=time.time_ns(), source="test_operator"),
                                  hand="right", app="test", **kw)
            self.seq += 1
            self.pub.put(msg.encode())

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.pub.undeclare()


@dataclass
class Outcome:
    slips: list = field(default_factory=list)
    tightens: list = field(default_factory=list)
    objects: list = field(default_factory=list)
    min_width_m: float = 1.0
    grip_before_lift_n: float = 0.0
    final: ObjectState | None = None
    attempts: int = 0
    grip_at_release_n: float = 0.0
    lift_objects: list = field(default_factory=list)
    tighten_applied: int = 0
    tighten_ignored: int = 0
    logs: str = ""


def run_grape(zsession, router: str, tmp_path, pa: bool, speed: float = 1.0) -> Outcome:
    """One trial; ``speed`` > 1 runs every service on the shared clock that much faster."""
    spec = objects.get("grape")
    start = make_scene("grasp").gripper_start(spec)
    conn = f'zenoh.connect=["{router}"]'
    common = ["--set", conn, "--set", f"clock.speed={speed}", "--set", f"clock.epoch_ns={time.time_ns()}",
              "--set", "health_rate_hz=5"]
    # Staleness limits a little wider than the defaults: CI machines here are shared and loaded (a
    # stalled publisher must not turn this functional test into a watchdog test; those are elsewhere).
    procs = {
        "world": ["world", *common, "--set", "world.object=grape", "--set", "world.scene=grasp",
                  "--set", "world.robot_max_age_ms=300"],
        "commander": ["commander", *common, "--set", "commander.safety.watchdog_timeout_ms=1000",
                      "--set", "commander.object_max_age_ms=400",
                      "--set", f"commander.kinematic.start_position_m={list(start.position_m)}",
                      "--set", f"commander.kinematic.start_orientation_xyzw={list(start.orientation_xyzw)}",
                      "--set", f"commander.kinematic.gripper_start_width_m={start.width_m}"],
        "sensor": ["sensor", *common, "--set", "sensor.default.driver=sim", "--set", "sensor.default.contact_max_age_ms=400"],
        "haptics": ["haptics", *common, "--set", "haptics.frame_max_age_ms=300"],
        "autonomy": ["autonomy", *common, "--set", f"autonomy.enabled={'true' if pa else 'false'}",
                     "--set", "autonomy.frame_max_age_ms=300", "--set", "autonomy.contact_max_age_ms=400",
                     "--set", "autonomy.robot_max_age_ms=300"],
    }
    run = {}
    out = Outcome()
    cols = {
        "obj": Collector(zsession, keys.sim_object(ROBOT), ObjectState),
        "robot": Collector(zsession, keys.robot_state(ROBOT), RobotState),
        "fb": Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback),
        "cal": Collector(zsession, keys.calibration_status(ROBOT), CalibrationStatus),
        "slip": Collector(zsession, keys.slip_event(ROBOT), SlipEvent),
        "tighten": Collector(zsession, keys.grasp_tighten(ROBOT), GraspTighten),
        "cmd_health": Collector(zsession, keys.health(ROBOT, "commander", "commander"), Health),
        "autonomy": Collector(zsession, keys.autonomy_state(ROBOT), AutonomyState, keep=100),
    }
    op = Operator(zsession, rate_hz=60.0 * speed)  # 60 Hz of simulated time
    try:
        for name, args in procs.items():
            run[name] = Proc(args, log_path=tmp_path / f"{name}_{'pa' if pa else 'nopa'}.log")
        fb, obj, robot = cols["fb"], cols["obj"], cols["robot"]
        wait_until(lambda: fb.last() is not None and not fb.last().stale_sensors and robot.last() is not None
                   and obj.last() is not None, timeout=120, what="every service up (feedback, robot, world)")
        assert not obj.last().held, "the gripper starts open around the grape"
        # B with nothing touching: calibrate the tactile references and noise thresholds. The commander
        # ignores a button it first sees held (B is edge-triggered), so press only once its state shows
        # it has our stream (all released so far), and hold B until the haptics service answers: a
        # fixed-length pulse can fall into a stall of the publisher's thread and never be sent.
        commander_has_stream(robot)
        op.set(button_b=True)
        wait_until(lambda: any(m.calibration_id >= 1 for m in cols["cal"].msgs()), timeout=20,
                   what=f"a calibration started by B (commander health: {cols['cmd_health'].last()})")
        op.set()
        wait_until(lambda: any(m.state == "calibrated" for m in cols["cal"].msgs()), timeout=20, what="calibrated")
        # Close gently until the vibration says "held", then let go of the trigger. If the grip came
        # out harder or softer than meant (on a stalled, loaded machine the reaction comes late), let
        # go and grasp again, as an operator would.
        for attempt in range(1, MAX_ATTEMPTS + 1):
            out.attempts = attempt
            drive(op, robot, lambda: fb.last().amplitude >= GENTLE_AMPLITUDE, 30, "grasp feedback",
                  index_trigger=1.0)
            op.set()
            stopped = wait_until(lambda: (r := robot.last()).gripper_speed_mps == 0.0 and r, timeout=5,
                                 what="gripper stopped")
            # the world's grip force once it has stepped on the stopped fingers: its newest state may
            # still come from a robot state of the closing (a loaded machine lags 50-100 ms; the force
            # grows ~3.5 N/s while closing, so that reading would be low)
            out.grip_at_release_n = stamped_since(obj, stopped.header.stamp_ns, span_ms=100,
                                                  what="the world after the stop")[-1].grip_force_n
            if GENTLE_WINDOW_N[0] <= out.grip_at_release_n <= GENTLE_WINDOW_N[1] or attempt == MAX_ATTEMPTS:
                break
            drive(op, robot, lambda: robot.last().gripper_width_m >= start.width_m - 0.0005, 30, "opened",
                  grip_trigger=1.0)
            op.set()
            hold(robot, 0.5, "a pause before the next grasp")
        assert GENTLE_WINDOW_N[0] <= out.grip_at_release_n <= GENTLE_WINDOW_N[1], \
            f"no gentle grasp in {MAX_ATTEMPTS} attempts (last {out.grip_at_release_n:.2f} N)"
        hold(robot, 0.8, "the grasp settling")
        if pa:  # the autonomy has taken its references for this grasp before the lift
            wait_until(lambda: (a := cols["autonomy"].last()) is not None and a.state == "monitoring", timeout=20,
                       what=f"the autonomy monitoring the grasp (last: {cols['autonomy'].last()})")
        assert obj.last().held and obj.last().attached, obj.last()
        out.grip_before_lift_n = obj.last().grip_force_n
        t_lift = len(cols["obj"].items)
        # Pick the berry off its stem: deadman held, hand moving up until it is LIFT_M higher.
        z0 = robot.last().position_m[2]
        drive(op, robot, lambda: robot.last().position_m[2] >= z0 + LIFT_M, 5 * LIFT_M / LIFT_MPS / speed + 15,
              "lifted", button_a=True, linear_mps=(0.0, 0.0, LIFT_MPS))
        op.set(button_a=True)
        hold(robot, 1.0, "holding still after the lift")
        op.set()
        hold(robot, 0.3, "after letting go of the deadman")
        out.final = obj.last()
        out.lift_objects = [m for _, m in cols["obj"].items[t_lift:]]
        h = cols["cmd_health"].last()
        out.tighten_applied = h.counters.get("tighten_applied", 0) if h else -1
        out.tighten_ignored = h.counters.get("tighten_ignored", 0) if h else -1
        for name, p in run.items():
            assert p.alive(), f"{name} died:\n{p.output()[-3000:]}"
    finally:
        op.close()
        codes = {name: p.stop() for name, p in reversed(list(run.items()))}
        for c in cols.values():
            c.close()
    out.slips = cols["slip"].msgs()
    out.tightens = cols["tighten"].msgs()
    out.objects = cols["obj"].msgs()
    widths = [m.gripper_width_m for m in cols["robot"].msgs()]
    out.min_width_m = min(widths) if widths else 1.0
    bad = {n: c for n, c in codes.items() if c != 0}
    assert not bad, f"unclean exits {bad}:\n" + "\n".join(run[n].output()[-2000:] for n in bad)
    return out


@pytest.fixture
def router_proc(tmp_path):
    """The router as its own process (``t2h router``) on a free loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = Proc(["router", "--set", f'router.listen=["{endpoint}"]'], log_path=tmp_path / "router.log")
    try:
        yield endpoint
    finally:
        assert proc.stop() == 0, proc.output()


@pytest.fixture
def session(router_proc):
    s = open_session(ZenohConfig(mode="client", connect=[router_proc]))
    try:
        yield s
    finally:
        s.close()


def test_grape_with_partial_autonomy_holds(router_proc, session, tmp_path):
    out = run_grape(session, router_proc, tmp_path, pa=True)
    start_z = make_scene("grasp").object_start(objects.get("grape"))[2]
    f = out.final
    print(f"PA on: {out.attempts} grasp attempt(s), grip at release {out.grip_at_release_n:.2f} N, "
          f"slipping in the world during the lift {any(m.slipping for m in out.lift_objects)}, "
          f"grip before lift {out.grip_before_lift_n:.2f} N, slips {len(out.slips)}, "
          f"tightens {len(out.tightens)} (commander applied {out.tighten_applied}, ignored {out.tighten_ignored}), "
          f"max slip {max(m.slip_m for m in out.objects) * 1000:.2f} mm, min opening {out.min_width_m * 1000:.2f} mm, final {f}")
    assert out.slips, "the autonomy saw no slip"
    assert out.tightens and all(t.delta_m == pytest.approx(0.001) for t in out.tightens)
    assert out.tighten_applied >= 1, "the commander narrowed the gripper"
    # Threshold doubling: the k-th slip of an activation is seen against zeta = 2^(k-1) eps_t. (A loaded
    # machine can make an input stale for a moment, which deactivates it and starts again at #slip = 0.)
    for s in out.slips:
        assert s.zeta == pytest.approx(0.01 * 2 ** (s.slip_count - 1)) and s.p_bar > s.zeta
    assert f.held and not f.attached and not f.dropped and not f.damaged, f
    assert f.position_m[2] > start_z + 0.02, "the grape was carried up off its stem"
    assert not any(m.dropped for m in out.lift_objects), "never dropped"


def test_grape_without_partial_autonomy_slips_out(router_proc, session, tmp_path):
    out = run_grape(session, router_proc, tmp_path, pa=False)
    f = out.final
    print(f"PA off: {out.attempts} grasp attempt(s), grip before lift {out.grip_before_lift_n:.2f} N, min opening {out.min_width_m * 1000:.2f} mm, "
          f"final {f}")
    assert not out.slips and not out.tightens, "autonomy disabled: no slip events, no tightening"
    assert any(m.slipping for m in out.lift_objects)
    assert any(m.dropped for m in out.lift_objects), "the grape slipped out of the fingers"
    assert not f.held and f.attached and not f.damaged, f  # it stayed on its stem
