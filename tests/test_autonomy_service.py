"""``t2h autonomy`` over real Zenoh: enable/disable, slip events and tightening, stale input."""
from __future__ import annotations

import signal
import threading
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import (
    AutonomyEnable,
    AutonomyState,
    GraspTighten,
    Header,
    Health,
    RobotState,
    SensorContact,
    SimContact,
    SlipEvent,
    TactileFrame,
)
from t2h.services.autonomy.config import AutonomySettings
from t2h.services.autonomy.service import AutonomyService
from t2h.services.tactile.detector import Calibration
from t2h.services.tactile.gel import SimGel

from .util import Collector, Proc, stamped_since, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
ROBOT = "panda"
SENSORS = ("left", "right")
H0 = Header(seq=0, stamp_ns=0, source="test")




class Rig:
    """What the autonomy listens to: both sensors' frames, the haptics contact (p, eta), the robot state.

    One thread publishes, at 60 Hz, a frame and a contact per sensor (unless that sensor is paused)
    and, at every other tick, a robot state (unless paused).
    """

    def __init__(self, session):
        self.gels = {s: SimGel(80, 60, seed=i) for i, s in enumerate(SENSORS)}
        self.eta = {}
        for s, g in self.gels.items():
            cal = Calibration()
            while not cal.add(g.render(None)):
                pass
            self.eta[s] = cal.detector.eta
        kw = keys.IMAGES.publisher_kwargs()
        self.frames = {s: session.declare_publisher(keys.tactile_frame(ROBOT, s), **kw) for s in SENSORS}
        self.contacts = {s: session.declare_publisher(keys.tactile_contact(ROBOT, s)) for s in SENSORS}
        self.robot = session.declare_publisher(keys.robot_state(ROBOT))
        self.contact: SimContact | None = None
        self.paused: set[str] = set()
        self.allowed = True
        self.grasp_id = 3
        self.width = 0.017
        self.speed = 0.0
        self.seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def press(self, depth_m: float, shift_y_m: float = 0.0) -> None:
        with self._lock:
            self.contact = SimContact(header=H0, sensor_id="left", depth_m=depth_m, radius_m=0.006,
                                      shift_m=(0.0, shift_y_m)) if depth_m > 0 else None

    def _run(self):
        while not self._stop.wait(1 / 60):
            with self._lock:
                contact = self.contact
            now = time.time_ns()
            h = Header(seq=self.seq, stamp_ns=now, source="test")
            for s in SENSORS:
                if s in self.paused:
                    continue
                img = self.gels[s].render(contact)
                self.frames[s].put(TactileFrame(header=h, sensor_id=s, height=60, width=80, data=img.tobytes()).encode())
                p = 0.2 if contact is not None else 0.0
                self.contacts[s].put(SensorContact(header=h, sensor_id=s, p=p, calibrated=True,
                                                   eta=self.eta[s]).encode())
            if "robot" not in self.paused:
                self.robot.put(RobotState(header=h, backend="kinematic", position_m=(0.5, -0.2, 0.06),
                                          gripper_width_m=self.width, gripper_speed_mps=self.speed, grasped=True,
                                          grasp_id=self.grasp_id, autonomy_allowed=self.allowed).encode())
            self.seq += 1

    def close(self):
        self._stop.set()
        self._t.join(2)
        for p in (*self.frames.values(), *self.contacts.values(), self.robot):
            p.undeclare()


@pytest.fixture
def rig(zsession):
    r = Rig(zsession)
    yield r
    r.close()


@pytest.fixture
def collectors(zsession):
    c = {
        "state": Collector(zsession, keys.autonomy_state(ROBOT), AutonomyState),
        "slip": Collector(zsession, keys.slip_event(ROBOT), SlipEvent),
        "tighten": Collector(zsession, keys.grasp_tighten(ROBOT), GraspTighten),
    }
    yield c
    for x in c.values():
        x.close()


def query(zsession, action: str | None = None, payload: bytes | None = None):
    if payload is None and action is not None:
        payload = AutonomyEnable(header=H0, action=action).encode()
    # Right after start the queryable's declaration may not have reached the router yet: no reply
    # at all then (not an error reply); ask again.
    deadline = time.monotonic() + 15
    while True:
        replies = list(zsession.get(keys.autonomy_enable(ROBOT), payload=payload, timeout=5))
        if replies or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert replies, "no reply from the autonomy's queryable"
    return replies[0]


def test_enable_disable_by_query_and_by_message(make_settings, zsession, collectors):
    svc = AutonomyService(make_settings(AutonomySettings, "autonomy.enabled=false")).start()
    try:
        st = decode(query(zsession).ok.payload.to_bytes(), AutonomyState)  # empty query = status
        assert not st.enabled and st.state == "disabled"
        st = decode(query(zsession, "enable").ok.payload.to_bytes(), AutonomyState)
        assert st.enabled and st.state == "stale"  # enabled, but nothing to act on: it says why
        assert "stale" in st.message and "robot state" in st.message
        st = decode(query(zsession, "toggle").ok.payload.to_bytes(), AutonomyState)
        assert not st.enabled and st.state == "disabled"
        # The commander's button sends a message, not a query.
        pub = zsession.declare_publisher(keys.autonomy_enable(ROBOT), **keys.REQUEST.publisher_kwargs())
        pub.put(AutonomyEnable(header=H0, action="toggle").encode())
        wait_until(lambda: collectors["state"].last() is not None and collectors["state"].last().enabled,
                   what="enabled by message")
        pub.put(AutonomyEnable(header=H0, action="disable").encode())
        wait_until(lambda: not collectors["state"].last().enabled, what="disabled by message")
        pub.undeclare()
        bad = query(zsession, payload=b"\x00garbage")
        assert bad.err is not None and bad.ok is None
        assert svc.counters.get("decode_errors") >= 1 and svc.error is None
    finally:
        svc.stop()


def test_slip_events_and_tightening(make_settings, zsession, rig, collectors):
    # Wider max ages than the defaults: a stalled test publisher on a loaded machine must not make
    # the inputs stale here (staleness has its own test below).
    svc = AutonomyService(make_settings(AutonomySettings, "autonomy.frame_max_age_ms=500",
                                        "autonomy.contact_max_age_ms=500", "autonomy.robot_max_age_ms=500")).start()
    state, slips, tightens = collectors["state"], collectors["slip"], collectors["tighten"]
    try:
        wait_until(lambda: state.last() is not None and state.last().state == "idle", timeout=10, what="idle")
        rig.press(0.0006)  # touch on both sensors
        wait_until(lambda: state.last().state == "monitoring", timeout=10, what="monitoring")
        assert state.last().grasp_id == 3 and state.last().slip_count == 0
        assert state.last().zeta == pytest.approx(0.01)
        stamped_since(state, state.last().header.stamp_ns, span_ms=300, what="autonomy state")
        assert not slips.items and not tightens.items, "a steady grasp is no slip"
        rig.press(0.0006, shift_y_m=0.001)  # the object slides 1 mm on the gels
        wait_until(lambda: tightens.items and slips.items, timeout=10, what="slip event and tightening")
        ev, tg = slips.last(), tightens.last()
        assert ev.slip_count == 1 and ev.zeta == pytest.approx(0.01) and ev.p_bar > ev.zeta
        assert ev.sensor_id in SENSORS and ev.grasp_id == 3
        assert tg.delta_m == pytest.approx(0.001) and tg.grasp_id == 3 and tg.slip_count == 1
        stamped_since(state, tg.header.stamp_ns, span_ms=300, what="autonomy state")
        assert len(tightens.items) == 1, "one tightening per slip, then it waits for the gripper"
        # The gripper closes 1 mm and stops: new references, doubled threshold.
        rig.width -= 0.001
        wait_until(lambda: state.last().state == "monitoring" and state.last().zeta == pytest.approx(0.02),
                   timeout=10, what="re-referenced with zeta = 2 eps_t")
        assert state.last().slip_count == 1
        # The operator opens the gripper: deactivated until the next grasp.
        rig.allowed = False
        wait_until(lambda: state.last().state == "idle" and state.last().slip_count == 0, timeout=5, what="idle")
        rig.press(0.0006, shift_y_m=0.003)
        stamped_since(state, time.time_ns(), span_ms=300, what="autonomy state")
        assert len(tightens.items) == 1 and len(slips.items) == 1
        assert svc.health_message().counters["slips_total"] == 1
    finally:
        svc.stop()
    assert svc.error is None


@pytest.mark.parametrize("what", ["right", "robot"])
def test_stale_input_deactivates_and_never_tightens(make_settings, zsession, rig, collectors, what):
    svc = AutonomyService(make_settings(AutonomySettings, "autonomy.frame_max_age_ms=100",
                                        "autonomy.robot_max_age_ms=100")).start()
    state, slips, tightens = collectors["state"], collectors["slip"], collectors["tighten"]
    try:
        rig.press(0.0006)
        wait_until(lambda: state.last() is not None and state.last().state == "monitoring", timeout=10,
                   what="monitoring")
        rig.paused.add(what)  # that input goes silent
        wait_until(lambda: state.last().state == "stale", timeout=5, what="stale")
        msg = state.last().message  # names the silent input (the right sensor's frames or its contact)
        assert (("right frames" in msg or "right contact" in msg) if what == "right" else "robot state" in msg), msg
        assert any(f.startswith("stale:") for f in svc.health_message().flags)
        rig.press(0.0006, shift_y_m=0.002)  # a slip on the sensor(s) still sending: must not be acted on
        stamped_since(state, time.time_ns(), span_ms=500, what="autonomy state")
        assert not tightens.items and not slips.items
        assert state.last().state == "stale"
        rig.paused.clear()
        wait_until(lambda: state.last().state in ("referencing", "monitoring"), timeout=5, what="active again")
        assert not tightens.items
    finally:
        svc.stop()
    assert svc.error is None


def test_autonomy_process_publishes_state_and_stops_cleanly(router, zsession, tmp_path):
    state = Collector(zsession, keys.autonomy_state(ROBOT), AutonomyState)
    health = Collector(zsession, keys.health(ROBOT, "autonomy", "autonomy"), Health)
    proc = Proc(["autonomy", "--set", f'zenoh.connect=["{router}"]'], log_path=tmp_path / "autonomy.log")
    try:
        wait_until(lambda: state.last() is not None and health.last() is not None, timeout=90, what="state, health")
        assert state.last().enabled and state.last().state == "stale"  # no inputs at all
        assert health.last().state == "degraded" and health.last().flags
    finally:
        rc = proc.stop(signal.SIGTERM)
        state.close(), health.close()
    assert rc == 0, proc.output()
    assert "autonomy stopped" in proc.output()


def test_autonomy_control_commands(router, make_settings):
    import subprocess
    import sys

    from .util import ROOT

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "t2h", "autonomy", *args, "--set",
                               f'zenoh.connect=["{router}"]'], cwd=ROOT, capture_output=True, text=True, timeout=60)

    svc = AutonomyService(make_settings(AutonomySettings, "autonomy.enabled=false")).start()
    try:
        st = cli("status")
        assert st.returncode == 0 and st.stdout.startswith("autonomy: disabled"), st.stdout + st.stderr
        on = cli("enable")
        assert on.returncode == 0 and on.stdout.startswith("autonomy: enabled") and svc.logic.enabled
        off = cli("disable")
        assert off.returncode == 0 and off.stdout.startswith("autonomy: disabled") and not svc.logic.enabled
        tog = cli("toggle")
        assert tog.returncode == 0 and svc.logic.enabled
    finally:
        svc.stop()
    gone = cli("status", "--timeout", "1")
    assert gone.returncode == 1 and "no autonomy service answered" in gone.stderr


def test_idle_autonomy_receives_no_frames_until_a_grasp_needs_them(make_settings, zsession, rig, collectors):
    """Idle (nothing touching): the frame subscribers are undeclared, nothing of the 60 Hz frames
    reaches the process; touch on both sensors declares them again and the references are taken."""
    svc = AutonomyService(make_settings(AutonomySettings, "autonomy.frame_max_age_ms=500",
                                        "autonomy.contact_max_age_ms=500", "autonomy.robot_max_age_ms=500")).start()
    state = collectors["state"]
    try:
        wait_until(lambda: state.last() is not None and state.last().state == "idle", timeout=10, what="idle")
        stamped_since(state, state.last().header.stamp_ns, span_ms=500, what="autonomy state")
        assert all(inp.paused for inp in svc.frames.values())
        assert sum(inp.received for inp in svc.frames.values()) == 0
        assert svc.health_message().counters["frames_in"] == 0
        rig.press(0.0006)
        wait_until(lambda: state.last().state == "monitoring", timeout=10, what="monitoring")
        assert not any(inp.paused for inp in svc.frames.values())
        assert all(inp.received >= 10 for inp in svc.frames.values())  # N = 10 references each
        rig.allowed = False  # the operator opens the gripper: idle, and the frames stop again
        wait_until(lambda: state.last().state == "idle", timeout=5, what="idle again")
        wait_until(lambda: all(inp.paused for inp in svc.frames.values()), timeout=5, what="frames paused")
        n = sum(inp.received for inp in svc.frames.values())
        stamped_since(state, time.time_ns(), span_ms=300, what="autonomy state")
        assert sum(inp.received for inp in svc.frames.values()) == n
    finally:
        svc.stop()
    assert svc.error is None
