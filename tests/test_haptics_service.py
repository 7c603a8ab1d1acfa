"""The haptics service over real Zenoh sessions on loopback (multicast off, an in-process router)."""
from __future__ import annotations

import signal
import threading
import time

import numpy as np
import pytest

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import (
    CalibrationRequest,
    CalibrationStatus,
    HapticFeedback,
    Header,
    Health,
    SensorContact,
    SimContact,
    TactileFrame,
)
from t2h.services.haptics.config import HapticsSettings
from t2h.services.haptics.service import HapticsService
from t2h.services.sensor.config import SensorSettings
from t2h.services.sensor.service import SensorService
from t2h.services.tactile.gel import SimGel

from .util import Collector, Proc, stamped_since, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]
ROBOT = "panda"




class FrameSource:
    """Publishes synthetic tactile frames for one sensor from a thread, like a sensor would."""

    def __init__(self, session, sensor, seed, fps=60.0):
        self.sensor, self.fps = sensor, fps
        self.gel = SimGel(80, 60, seed=seed)
        self.pub = session.declare_publisher(keys.tactile_frame(ROBOT, sensor), **keys.IMAGES.publisher_kwargs())
        self.contact: SimContact | None = None
        self.running = threading.Event()
        self.running.set()
        self.last_stamp_ns = 0
        self.seq = 0
        self._lock = threading.Lock()  # a frame is made and published whole, or not at all, around pause()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.wait(1.0 / self.fps):
            with self._lock:
                if not self.running.is_set():
                    continue
                img = self.gel.render(self.contact)
                stamp = time.time_ns()
                msg = TactileFrame(header=Header(seq=self.seq, stamp_ns=stamp, source="test"), sensor_id=self.sensor,
                                   height=60, width=80, data=img.tobytes())
                self.pub.put(msg.encode())
                self.seq += 1
                self.last_stamp_ns = stamp

    def pause(self) -> int:
        """Stop publishing; the stamp of the last frame published (none follows it)."""
        with self._lock:
            self.running.clear()
            return self.last_stamp_ns

    def press(self, depth_m):
        h = Header(seq=0, stamp_ns=0, source="test")
        self.contact = SimContact(header=h, sensor_id=self.sensor, depth_m=depth_m, radius_m=0.005) if depth_m else None

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.pub.undeclare()


@pytest.fixture
def haptics(make_settings):
    svc = HapticsService(make_settings(HapticsSettings, "haptics.frame_max_age_ms=100")).start()
    yield svc
    svc.stop()


@pytest.fixture
def sources(zsession):
    srcs = {s: FrameSource(zsession, s, seed=i) for i, s in enumerate(("left", "right"))}
    yield srcs
    for s in srcs.values():
        s.close()


def calibrate_by_query(zsession, timeout=15.0) -> CalibrationStatus:
    replies = list(zsession.get(keys.calibrate(ROBOT), timeout=timeout))
    assert replies and replies[0].ok is not None, "no reply from the calibration queryable"
    return decode(replies[0].ok.payload.to_bytes(), CalibrationStatus)


def test_uncalibrated_sends_zero_and_says_so(haptics, sources, zsession):
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback)
    status = Collector(zsession, keys.calibration_status(ROBOT), CalibrationStatus)
    sources["left"].press(0.001)
    wait_until(lambda: len(fb.items) > 20, what="feedback")
    assert all(m.amplitude == 0.0 and m.state == "uncalibrated" for m in [x[1] for x in fb.items[5:]])
    wait_until(lambda: status.last() is not None, what="calibration status")
    assert status.last().state == "uncalibrated"
    fb.close(), status.close()


def test_sensor_to_feedback_with_query_calibration(make_settings, zsession):
    """sensor(sim) -> haptics -> feedback: calibrate by query, press, release."""
    sensor = SensorService(make_settings(SensorSettings)).start()
    haptics = HapticsService(make_settings(HapticsSettings)).start()
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback)
    contact = Collector(zsession, keys.tactile_contact(ROBOT, "left"), SensorContact)
    pubs = {s: zsession.declare_publisher(keys.sim_contact(ROBOT, s)) for s in ("left", "right")}
    try:
        wait_until(lambda: fb.last() is not None and not fb.last().stale_sensors, timeout=20, what="fresh frames")
        st = calibrate_by_query(zsession)
        assert st.state == "calibrated" and st.progress == 1.0
        assert all(0 < s.eta < 0.2 for s in st.sensors.values())
        active = wait_until(lambda: (m := fb.last()).state == "active" and m, what="active feedback")
        quiet = stamped_since(fb, active.header.stamp_ns + 100_000_000, span_ms=200, what="feedback")
        assert max(m.amplitude for m in quiet) < 0.05  # nothing touches: ~0

        def push(depth):
            for s, p in pubs.items():
                p.put(SimContact(header=Header(seq=0, stamp_ns=time.time_ns(), source="test"), sensor_id=s,
                                 depth_m=depth, radius_m=0.008).encode())

        stop = threading.Event()
        depth = [0.0008]

        def pusher():
            while not stop.wait(0.02):
                push(depth[0])

        t = threading.Thread(target=pusher, daemon=True)
        t.start()
        wait_until(lambda: fb.last().amplitude > 0.5, timeout=10, what="pressed feedback")
        pressed = fb.last()
        assert pressed.p > 0.02 and set(pressed.frame_stamps_ns) == {"left", "right"}
        # the left contact follows with its own frame (the pressed feedback may come from the right's first)
        left = wait_until(lambda: (m := contact.last()) is not None and m.p > 0.02 and m, timeout=10,
                          what="pressed left contact")
        assert left.calibrated and 0 < left.eta < 0.2
        depth[0] = 0.0
        wait_until(lambda: fb.last().amplitude < 0.05, timeout=10, what="released feedback")
        stop.set()
        t.join(2)
        h = haptics.health_message()
        assert h.latency_ms["frame_to_feedback_p50"] > 0  # measured (its size is the bench's business)
        assert h.counters["decode_errors"] == 0
    finally:
        for p in pubs.values():
            p.undeclare()
        fb.close(), contact.close()
        haptics.stop()
        sensor.stop()


def test_calibration_by_request_reports_progress_and_zero_during(haptics, sources, zsession):
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback)
    status = Collector(zsession, keys.calibration_status(ROBOT), CalibrationStatus)
    wait_until(lambda: fb.last() is not None and not fb.last().stale_sensors, what="fresh frames")
    pub = zsession.declare_publisher(keys.calibrate(ROBOT))
    pub.put(CalibrationRequest(header=Header(seq=0, stamp_ns=time.time_ns(), source="test"), reason="button").encode())
    wait_until(lambda: status.last() is not None and status.last().state == "calibrated", timeout=15,
               what="calibrated status")
    cal = [m for _, m in status.items if m.state == "calibrating"]
    progress = [m.progress for m in cal]
    assert len(progress) >= 3 and progress == sorted(progress) and progress[-1] < 1.0
    during = [m for _, m in fb.items if m.state == "calibrating"]
    assert during and all(m.amplitude == 0.0 for m in during)
    assert status.last().calibration_id == 1 and set(status.last().sensors) == {"left", "right"}
    pub.undeclare()
    fb.close(), status.close()


def test_stale_sensor_counts_zero_then_all_stale_gives_zero(haptics, sources, zsession):
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback)
    wait_until(lambda: fb.last() is not None and not fb.last().stale_sensors, what="fresh frames")
    assert calibrate_by_query(zsession).state == "calibrated"
    for s in sources.values():
        s.press(0.0008)
    pressed = wait_until(lambda: (m := fb.last()).amplitude > 0.5 and m, what="pressed")
    # let the imprint settle (the press ramps over a few frames): 0.5 s of the service's feedback
    both_p = stamped_since(fb, pressed.header.stamp_ns, span_ms=500, what="feedback")[-1].p
    sources["right"].pause()
    wait_until(lambda: fb.last().stale_sensors == ["right"], what="right flagged stale")
    one = fb.last()
    assert one.state == "active" and one.p == pytest.approx(both_p / 2, rel=0.35)  # right counts as p = 0
    assert set(one.frame_stamps_ns) == {"left"}
    wait_until(lambda: "right:stale" in haptics.health_message().flags, what="health flag")
    last_frame_ns = max(sources["left"].pause(), sources["right"].last_stamp_ns)
    wait_until(lambda: fb.last().state == "stale", what="all stale")
    max_age_ns = 100_000_000
    slack_ns = 30_000_000  # delivery of the last frame
    late = wait_until(
        lambda: [m for _, m in list(fb.items) if m.header.stamp_ns > last_frame_ns + max_age_ns + slack_ns][5:],
        what="feedback to keep coming while the sensors are silent")
    assert all(m.amplitude == 0.0 and m.state == "stale" for m in late)
    # f went to 0 within the max age (plus one idle period of the service and the slack)
    first_zero = min(m.header.stamp_ns for _, m in fb.items if m.state == "stale")
    assert first_zero - last_frame_ns < max_age_ns + 50_000_000 + slack_ns
    fb.close()


def test_garbage_on_every_input_does_not_stop_the_service(haptics, sources, zsession):
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback)
    wait_until(lambda: fb.last() is not None and not fb.last().stale_sensors, what="fresh frames")
    assert calibrate_by_query(zsession).state == "calibrated"
    for s in sources.values():
        s.press(0.0008)
    pressed = wait_until(lambda: (m := fb.last()).amplitude > 0.5 and m, what="pressed")
    before = stamped_since(fb, pressed.header.stamp_ns, span_ms=500, what="feedback")[-1].p
    junk = [b"", b"\x00", b"\xff" * 64, b"garbage", np.random.default_rng(0).bytes(5000),
            TactileFrame(header=Header(seq=0, stamp_ns=1, source="x"), sensor_id="left", height=2, width=2,
                         data=bytes(12)).encode(),  # a valid frame of another size: rejected, not adopted
            TactileFrame(header=Header(seq=0, stamp_ns=1, source="x"), sensor_id="left", height=4, width=4,
                         encoding="jpeg", data=b"\xff\xd8not really").encode()]
    targets = [keys.tactile_frame(ROBOT, "left"), keys.tactile_frame(ROBOT, "right"), keys.calibrate(ROBOT)]
    for key in targets:
        pub = zsession.declare_publisher(key)
        for j in junk:
            pub.put(j)
        pub.undeclare()
    # frames are latest-value inputs: keep a stray publisher of another size going for a while
    stray = zsession.declare_publisher(keys.tactile_frame(ROBOT, "left"))
    for _ in range(60):
        stray.put(junk[5])
        time.sleep(0.01)
    stray.undeclare()
    # queries with garbage payloads get an error reply, not a crash
    replies = list(zsession.get(keys.calibrate(ROBOT), payload=b"\x01\x02junk", timeout=5))
    assert replies and replies[0].err is not None
    # the calibrate key is a FIFO (all 7 arrive); frame keys are latest-value (junk may be overwritten)
    wait_until(lambda: haptics.counters.get("decode_errors") >= 7, what="decode errors counted")
    wait_until(lambda: "left:wrong_shape" in haptics.health_message().flags, what="wrong-shape frames flagged")
    assert haptics.health_message().counters["left_shape_rejects"] >= 1
    n = len(fb.items)
    wait_until(lambda: len(fb.items) > n + 20, what="feedback continues")
    # the stray frames may have crowded out left's real ones (a latest-value input) until it stopped: once
    # the feedback is fresh again, nothing was lost: still calibrated, both sensors live, the same feedback
    # for the same press
    wait_until(lambda: (m := fb.last()).state == "active" and not m.stale_sensors, what="fresh feedback again")
    t_fresh = time.monotonic()
    wait_until(lambda: len(fb.since(t_fresh)) >= 10, what="feedback after it")
    after = fb.since(t_fresh)
    assert after and all(m.state == "active" and not m.stale_sensors for m in after)
    assert after[-1].p == pytest.approx(before, rel=0.2)
    assert haptics.logic.calibrator.state == "calibrated"
    assert all(t.detector is not None for t in haptics.logic.tracks.values())
    for s in sources.values():
        s.press(0.0)
    wait_until(lambda: fb.last().amplitude < 0.05, what="released")
    assert calibrate_by_query(zsession).state == "calibrated"  # and it still recalibrates
    assert haptics.error is None and not haptics.stopping()
    fb.close()


def test_processes_publish_and_stop_cleanly_on_sigterm(router, zsession, tmp_path):
    """`t2h sensor` and `t2h haptics` as separate processes; both exit 0 on SIGTERM/SIGINT."""
    env = {"T2H_ZENOH__CONNECT": f'["{router}"]'}
    sensor = Proc(["sensor"], env=env, log_path=tmp_path / "sensor.log")
    haptics = Proc(["haptics"], env=env, log_path=tmp_path / "haptics.log")
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback)
    health = Collector(zsession, keys.health_all(ROBOT), Health)
    try:
        wait_until(lambda: fb.last() is not None and not fb.last().stale_sensors, timeout=30, what="feedback")
        wait_until(lambda: {h.service for _, h in health.items} >= {"sensor", "haptics"}, timeout=10, what="health")
        alive = list(zsession.liveliness().get(keys.alive_service(ROBOT, "haptics"), timeout=5))
        assert any(r.ok is not None for r in alive)
    finally:
        rc_h = haptics.stop(signal.SIGTERM)
        rc_s = sensor.stop(signal.SIGINT)
        fb.close(), health.close()
    assert rc_h == 0, haptics.output()
    assert rc_s == 0, sensor.output()
    assert "stopped" in haptics.output()


def test_slip_event_plays_a_distinct_pattern_when_enabled(make_settings, sources, zsession):
    from t2h.schemas.messages import SlipEvent

    svc = HapticsService(make_settings(HapticsSettings, "haptics.slip_pattern=true", "haptics.slip_pattern_ms=300",
                                       "haptics.slip_pulse_ms=60")).start()
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback)
    pub = zsession.declare_publisher(keys.slip_event(ROBOT))
    try:
        wait_until(lambda: fb.last() is not None and not fb.last().stale_sensors, what="fresh frames")
        assert calibrate_by_query(zsession).state == "calibrated"
        for s in sources.values():
            s.press(0.0004)
        wait_until(lambda: 0.3 < fb.last().amplitude < 0.95, what="steady grasp feedback")
        t = time.monotonic()
        pub.put(SlipEvent(header=Header(seq=0, stamp_ns=time.time_ns(), source="test"), sensor_id="left",
                          p_bar=0.05, zeta=0.01, slip_count=1).encode())
        wait_until(lambda: any(m.pattern == "slip" for m in fb.since(t)), what="slip pattern")
        wait_until(lambda: fb.last().pattern == "continuous", what="back to the continuous feedback after the pattern")
        after = fb.since(t)
        slip = [m for m in after if m.pattern == "slip"]
        assert 1.0 in [m.amplitude for m in slip] and 0.0 in [m.amplitude for m in slip]  # pulses, not steady
        span_ms = (slip[-1].header.stamp_ns - slip[0].header.stamp_ns) / 1e6
        assert span_ms < 300 + 100  # slip_pattern_ms, plus one feedback period of slack
        assert after[-1].pattern == "continuous" and 0.3 < after[-1].amplitude < 0.95
    finally:
        pub.undeclare()
        fb.close()
        svc.stop()


def test_calibrate_command_reports_progress_and_result(haptics, sources, router, zsession, tmp_path):
    import subprocess
    import sys

    from .util import ROOT
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback)
    wait_until(lambda: fb.last() is not None and not fb.last().stale_sensors, what="fresh frames")
    fb.close()
    out = subprocess.run([sys.executable, "-m", "t2h", "calibrate", "--set", f'zenoh.connect=["{router}"]',
                          "--timeout", "30"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "calibration 1: calibrated" in out.stdout and "left eta=" in out.stdout and "right eta=" in out.stdout
    progress = [line for line in out.stderr.splitlines() if "% calibrating" in line]
    assert progress, out.stderr  # progress lines while it ran (stderr is not a tty here: one per status)


def test_calibrate_command_without_haptics_says_so(router):
    import subprocess
    import sys

    from .util import ROOT
    out = subprocess.run([sys.executable, "-m", "t2h", "calibrate", "--set", f'zenoh.connect=["{router}"]',
                          "--timeout", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "no haptics service answered" in out.stderr
