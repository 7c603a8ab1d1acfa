"""The haptics rules as pure logic on a fake clock (no Zenoh): calibration, stale sensors, Algorithm 2.

The bounds are the exact ones: a sensor is fresh while its newest frame is at most
``frame_max_age_ms`` (100 ms) old and stale 1 ns later; the calibration fails 1 ns after
``calibration_timeout_s`` without a frame; the slip pattern's pulses switch every ``slip_pulse_ms``.
"""
from __future__ import annotations

import pytest

from t2h.schemas.messages import Header, SimContact
from t2h.services.haptics.config import HapticsConfig
from t2h.services.haptics.logic import HapticsLogic
from t2h.services.tactile.detector import authors_amplitude, feedback_amplitude
from t2h.services.tactile.gel import SimGel

from .util import FakeClock

SENSORS = ("left", "right")
PERIOD_NS = 16_666_667  # 60 fps
MS = 1_000_000
H0 = Header(seq=0, stamp_ns=0, source="t")


class Rig:
    """Two seeded simulated gels feeding one HapticsLogic at 60 fps of fake time."""

    def __init__(self, seed: int = 0, **cfg):
        self.cfg = HapticsConfig(**cfg)
        self.logic = HapticsLogic(self.cfg)
        self.clock = FakeClock()
        self.gels = {s: SimGel(80, 60, seed=seed + i) for i, s in enumerate(SENSORS)}
        self.contact: SimContact | None = None
        self.stamp_ns = 1_700_000_000_000_000_000  # acquisition stamps (epoch ns), one per frame

    def press(self, depth_m: float) -> None:
        self.contact = SimContact(header=H0, sensor_id="left", depth_m=depth_m, radius_m=0.008) if depth_m else None

    def frame(self, sensor: str) -> str:
        """One frame of ``sensor`` arriving now; returns what the logic did with it."""
        self.stamp_ns += PERIOD_NS
        return self.logic.on_frame(sensor, self.gels[sensor].render(self.contact), self.stamp_ns, self.clock())

    def tick(self, sensors=SENSORS, n: int = 1):
        """``n`` frame periods, a frame of each of ``sensors`` in each; the last calibration event."""
        ev = None
        for _ in range(n):
            self.clock.advance_ns(PERIOD_NS)
            for s in sensors:
                self.frame(s)
            ev = self.logic.calibrator.step(self.clock()) or ev
        return ev

    def calibrate(self, sensors: list[str] | None = None):
        ev = self.logic.calibrator.start(sensors or [], "test", self.clock())
        assert ev.kind == "started" and not ev.finished
        for _ in range(1000):
            ev = self.tick()
            if ev is not None and ev.finished:
                return ev
        raise AssertionError("calibration did not finish")


@pytest.fixture
def rig() -> Rig:
    return Rig()


def pressed(rig: Rig, depth_m: float = 0.0008) -> dict[str, float]:
    """Calibrate, press both gels until p settles; the per-sensor p."""
    assert rig.calibrate().state == "calibrated"
    rig.press(depth_m)
    rig.tick(n=10)
    ps = {s: rig.logic.tracks[s].p for s in SENSORS}
    assert all(p > 0.02 for p in ps.values()), ps
    return ps


# ---- safe meanings before and during calibration ----------------------------------------------


def test_uncalibrated_gives_zero_and_says_so(rig):
    rig.press(0.0008)
    rig.tick(n=5)
    fb = rig.logic.feedback(rig.clock())
    assert (fb.amplitude, fb.p, fb.frequency, fb.state) == (0.0, 0.0, 0.0, "uncalibrated")
    assert fb.stale_sensors == [] and set(fb.frame_stamps_ns) == set(SENSORS)
    assert rig.logic.flags(rig.clock()) == ["calibration:uncalibrated"]


def test_calibration_takes_n_plus_k_frames_with_progress_and_zero_during():
    rig = Rig(n_reference=10, k_noise=100)
    rig.logic.calibrator.start([], "test", rig.clock())
    progress = []
    for i in range(1, 111):
        ev = rig.tick()
        report = rig.logic.calibrator.report()
        if i < 110:
            assert ev.kind == "progress" and report.state == "calibrating"
            assert rig.logic.feedback(rig.clock()).state == "calibrating"
            assert rig.logic.feedback(rig.clock()).amplitude == 0.0
            assert {s.frames for s in report.sensors.values()} == {i}
            progress.append(report.progress)
    assert progress == sorted(progress) and 0 < progress[0] and progress[-1] < 1.0
    assert ev.kind == "done" and ev.finished and ev.state == "calibrated"
    report = rig.logic.calibrator.report()
    assert report.state == "calibrated" and report.progress == 1.0 and report.calibration_id == 1
    assert all(0 < s.eta < 0.2 and s.state == "calibrated" for s in report.sensors.values())
    assert "left eta=" in report.message and "right eta=" in report.message
    assert rig.logic.flags(rig.clock()) == []
    assert rig.logic.feedback(rig.clock()).state == "active"


@pytest.mark.parametrize("silent_ms, fails", [
    (0, False),
    (2500, False),
    (5000, False),  # exactly calibration_timeout_s (5 s) without a frame: not yet
    (5000.000001, True),  # 1 ns later: failed
])
def test_calibration_timeout_is_exact(rig, silent_ms, fails):
    rig.logic.calibrator.start([], "test", rig.clock())
    rig.tick(n=3)
    rig.clock.advance_ms(silent_ms)
    ev = rig.logic.calibrator.step(rig.clock())
    if fails:
        assert ev.kind == "failed" and ev.state == "failed" and ev.finished
        assert rig.logic.calibrator.state == "failed"  # nothing older to keep
        assert "no frames from left for 5.0 s" in rig.logic.calibrator.message
        assert all(t.calibration is None for t in rig.logic.tracks.values())
        assert rig.logic.flags(rig.clock())[0] == "calibration:failed"
    else:
        assert ev.kind == "progress" and rig.logic.calibrator.state == "calibrating"


def test_failed_recalibration_keeps_the_previous_one(rig):
    rig.calibrate()
    etas = {s: t.eta for s, t in rig.logic.tracks.items()}
    rig.logic.calibrator.start([], "again", rig.clock())
    rig.tick(sensors=["left"], n=400)  # the right sensor has gone silent: 400 frames = 6.7 s
    assert rig.logic.calibrator.state == "calibrated"  # the old calibration stands
    assert {s: t.eta for s, t in rig.logic.tracks.items()} == etas
    assert rig.logic.calibrator.report("failed").state == "failed"
    assert rig.logic.calibrator.calibration_id == 2


@pytest.mark.parametrize("sensors, kind, state", [
    (["left"], "started", "calibrating"),
    (["left", "right"], "started", "calibrating"),
    (["middle"], "rejected", "failed"),
    (["left", "middle"], "rejected", "failed"),
])
def test_calibration_request_names_known_sensors(rig, sensors, kind, state):
    ev = rig.logic.calibrator.start(sensors, "test", rig.clock())
    assert (ev.kind, ev.state, ev.finished) == (kind, state, kind == "rejected")
    if kind == "rejected":
        assert rig.logic.calibrator.state == "uncalibrated" and rig.logic.calibrator.calibration_id == 0
        assert "unknown sensors" in rig.logic.calibrator.message


def test_one_sensor_calibrated_alone_counts_and_the_other_gives_p_zero(rig):
    assert rig.calibrate(["left"]).state == "uncalibrated"  # right has no calibration yet
    rig.press(0.0008)
    rig.tick(n=10)
    fb = rig.logic.feedback(rig.clock())
    p_left = rig.logic.tracks["left"].p
    assert rig.logic.tracks["right"].p == 0.0 and p_left > 0.02
    assert fb.state == "active" and fb.p == pytest.approx(p_left / 2)


def test_calibrate_on_start_waits_for_every_sensor():
    rig = Rig(calibrate_on_start=True)
    rig.clock.advance_ns(PERIOD_NS)
    rig.frame("left")
    assert rig.logic.calibrator.start_if_wanted(rig.clock()) is None  # right has sent nothing yet
    rig.frame("right")
    ev = rig.logic.calibrator.start_if_wanted(rig.clock())
    assert ev is not None and ev.kind == "started" and "calibrate_on_start" in rig.logic.calibrator.message
    assert rig.logic.calibrator.start_if_wanted(rig.clock()) is None  # once


# ---- stale sensors (Algorithm 2's safe meanings) -------------------------------------------------

STALE_AGES = [  # (age of the right sensor's newest frame [ns], stale?) with the default 100 ms
    (0, False),
    (50 * MS, False),
    (100 * MS - 1, False),
    (100 * MS, False),  # exactly frame_max_age_ms: still fresh
    (100 * MS + 1, True),  # 1 ns later: stale
    (1000 * MS, True),
]


@pytest.mark.parametrize("age_ns, stale", STALE_AGES)
def test_a_stale_sensor_counts_p_zero_and_is_flagged(rig, age_ns, stale):
    ps = pressed(rig)
    rig.clock.advance_ns(PERIOD_NS)
    rig.frame("right")
    rig.clock.advance_ns(age_ns)
    rig.frame("left")  # left stays fresh
    p_left = rig.logic.tracks["left"].p
    fb = rig.logic.feedback(rig.clock())
    assert fb.state == "active"
    flags = rig.logic.flags(rig.clock())
    if stale:
        assert fb.stale_sensors == ["right"] and set(fb.frame_stamps_ns) == {"left"}
        assert fb.p == p_left / 2 and fb.amplitude == pytest.approx(feedback_amplitude(p_left / 2))
        assert "right:stale" in flags and "left:stale" not in flags
    else:
        p_right = rig.logic.tracks["right"].p
        assert fb.stale_sensors == [] and set(fb.frame_stamps_ns) == set(SENSORS)
        assert fb.p == pytest.approx((p_left + p_right) / 2) and fb.amplitude > 0.5
        assert flags == []
    assert ps  # both were touching


@pytest.mark.parametrize("age_ns, stale", STALE_AGES)
def test_every_sensor_stale_gives_f_zero_state_stale(rig, age_ns, stale):
    pressed(rig)
    rig.clock.advance_ns(age_ns)
    fb = rig.logic.feedback(rig.clock())
    if stale:
        assert (fb.amplitude, fb.p, fb.frequency, fb.state) == (0.0, 0.0, 0.0, "stale")
        assert fb.stale_sensors == list(SENSORS) and fb.frame_stamps_ns == {}
        assert rig.logic.flags(rig.clock()) == ["left:stale", "right:stale"]
    else:
        assert fb.state == "active" and fb.amplitude > 0.5 and fb.stale_sensors == []


def test_the_max_age_is_the_configured_one():
    rig = Rig(frame_max_age_ms=250)
    pressed(rig)
    rig.clock.advance_ms(250)
    assert rig.logic.feedback(rig.clock()).state == "active"
    rig.clock.advance_ns(1)
    assert rig.logic.feedback(rig.clock()).state == "stale"


def test_never_seen_sensor_is_stale_and_flagged_no_frames(rig):
    rig.clock.advance_ns(PERIOD_NS)
    rig.frame("left")
    fb = rig.logic.feedback(rig.clock())
    assert fb.stale_sensors == ["right"]
    assert "right:no_frames" in rig.logic.flags(rig.clock())


def test_frames_resuming_after_a_gap_start_a_new_history(rig, monkeypatch):
    pressed(rig)
    det = rig.logic.tracks["left"].detector
    resets = []
    monkeypatch.setattr(det, "reset_history", lambda: resets.append(rig.clock()))
    rig.clock.advance_ms(100)  # exactly the max age: still consecutive
    rig.frame("left")
    assert resets == []
    rig.clock.advance_ns(100 * MS + 1)
    rig.frame("left")
    assert resets == [rig.clock()]


# ---- frames of another shape ---------------------------------------------------------------------


def test_frames_of_another_shape_are_rejected_and_flagged_for_5_s(rig):
    import numpy as np

    rig.calibrate()
    rig.clock.advance_ns(PERIOD_NS)
    assert rig.frame("left") == "contact"
    assert rig.logic.on_frame("left", np.zeros((2, 2, 3), np.uint8), 1, rig.clock()) == "rejected"
    t = rig.logic.tracks["left"]
    assert t.shape_rejects == 1 and t.shape == (60, 80, 3) and t.detector is not None
    assert "left:wrong_shape" in rig.logic.flags(rig.clock())
    rig.clock.advance_ms(5000)
    rig.tick()
    assert "left:wrong_shape" not in rig.logic.flags(rig.clock())
    # only wrong frames arriving: the sensor goes stale (p = 0, flagged), the calibration stays
    for _ in range(10):
        rig.clock.advance_ms(20)
        rig.frame("right")
        rig.logic.on_frame("left", np.zeros((2, 2, 3), np.uint8), 1, rig.clock())
    fb = rig.logic.feedback(rig.clock())
    assert fb.stale_sensors == ["left"] and rig.logic.calibrator.state == "calibrated"


# ---- the amplitude --------------------------------------------------------------------------------


@pytest.mark.parametrize("compat", ["paper", "authors-code"])
def test_amplitude_follows_the_compat_formula(compat):
    rig = Rig(compat=compat, alpha=1000.0)
    ps = pressed(rig)
    fb = rig.logic.feedback(rig.clock())
    mean = (ps["left"] + ps["right"]) / 2
    want = authors_amplitude([ps["left"], ps["right"]]) if compat == "authors-code" else feedback_amplitude(mean)
    assert fb.amplitude == pytest.approx(want) and fb.p == pytest.approx(mean)
    assert fb.frequency == 1.0 and fb.pattern == "continuous"


def test_nothing_touching_gives_almost_zero(rig):
    rig.calibrate()
    rig.tick(n=30)
    assert rig.logic.feedback(rig.clock()).amplitude < 0.05


# ---- the slip pattern ------------------------------------------------------------------------------


@pytest.mark.parametrize("age_ms, pattern, amplitude", [
    (0, "slip", 1.0),
    (59.999999, "slip", 1.0),
    (60, "slip", 0.0),  # pulses switch every slip_pulse_ms (60 ms)
    (119.999999, "slip", 0.0),
    (120, "slip", 1.0),
    (299.999999, "slip", 1.0),
    (300, "continuous", None),  # slip_pattern_ms (300 ms) after the event: back to the grasp's f
])
def test_slip_pattern_timing(age_ms, pattern, amplitude):
    rig = Rig(slip_pattern=True, slip_pattern_ms=300, slip_pulse_ms=60)
    pressed(rig, 0.0004)
    steady = rig.logic.feedback(rig.clock()).amplitude
    rig.logic.on_slip(rig.clock())
    rig.clock.advance_ms(age_ms)
    rig.frame("left"), rig.frame("right")
    fb = rig.logic.feedback(rig.clock())
    assert fb.pattern == pattern and fb.state == "active"
    if amplitude is not None:
        assert fb.amplitude == amplitude
    else:
        assert fb.amplitude == pytest.approx(steady, abs=0.1) and 0 < fb.amplitude < 1


def test_slip_events_are_ignored_without_the_pattern(rig):
    pressed(rig, 0.0004)
    rig.logic.on_slip(rig.clock())
    assert rig.logic.feedback(rig.clock()).pattern == "continuous"


def test_no_slip_pattern_when_not_active():
    rig = Rig(slip_pattern=True)
    rig.tick(n=3)
    rig.logic.on_slip(rig.clock())
    fb = rig.logic.feedback(rig.clock())
    assert (fb.state, fb.pattern, fb.amplitude) == ("uncalibrated", "continuous", 0.0)


# ---- when a feedback is published: frame pairs, "latest", the authors' timing ---------------------

T0 = 1_700_000_000_000_000_000  # acquisition stamps (epoch ns)


class Pairs:
    """A calibrated HapticsLogic fed frames with explicit stamps and arrival times (fake clock)."""

    def __init__(self, sensors=SENSORS, **cfg):
        self.rig = Rig(**cfg) if tuple(sensors) == SENSORS else None
        self.logic = HapticsLogic(HapticsConfig(sensors=list(sensors), **cfg))
        self.clock = FakeClock()
        self.gels = {s: SimGel(80, 60, seed=i) for i, s in enumerate(sensors)}

    def frame(self, sensor: str, k: int, offset_ns: int = 0, arrive_ms: float | None = None):
        """Frame ``k`` of ``sensor`` (stamp T0 + k periods + offset), arriving now (or ``arrive_ms`` later)."""
        if arrive_ms is not None:
            self.clock.advance_ms(arrive_ms)
        return self.logic.receive(sensor, self.gels[sensor].render(None), T0 + k * PERIOD_NS + offset_ns, self.clock())

    def published(self, outcome) -> list:
        return [p.feedback for p in outcome.publish]

    def prime(self, right_offset_ns: int = 0) -> None:
        """Frame -1 of every sensor (a pair): each is fresh, so the next pairs wait for all of them."""
        for s in self.gels:
            self.frame(s, -1, offset_ns=right_offset_ns if s == "right" else 0)
        self.clock.advance_ms(16)


def test_one_feedback_per_pair_when_both_frames_are_in():
    r = Pairs()
    assert len(r.published(r.frame("left", -1))) == 1  # right never seen: nothing to wait for
    r.frame("right", -1)
    r.clock.advance_ms(16)
    assert r.published(r.frame("left", 0)) == []  # waits for its partner
    fb = r.published(r.frame("right", 0, offset_ns=1 * MS, arrive_ms=1))
    assert len(fb) == 1 and fb[0].late_sensors == [] and set(fb[0].frame_stamps_ns) == set(SENSORS)
    assert fb[0].frame_stamps_ns == {"left": T0, "right": T0 + MS}
    r.clock.advance_ms(15)
    assert r.published(r.frame("right", 1)) == []  # either sensor may come first
    assert len(r.published(r.frame("left", 1, arrive_ms=0.5))) == 1


@pytest.mark.parametrize("offset_ns, pair", [
    (PERIOD_NS // 2, True),       # exactly half a frame period from the pair's first frame: the same pair
    (PERIOD_NS // 2 + 1, False),  # 1 ns more: not this pair's
    (-(PERIOD_NS // 2), True),    # earlier stamps count alike
])
def test_a_pair_is_within_half_a_frame_period_by_stamp(offset_ns, pair):
    r = Pairs()
    r.prime(offset_ns if pair else 0)  # the same phase frame after frame (a camera's steady offset)
    r.frame("left", 0)
    out = r.frame("right", 0, offset_ns=offset_ns, arrive_ms=1)
    fb = r.published(out)
    assert len(fb) == 1
    if pair:
        assert fb[0].late_sensors == [] and fb[0].frame_stamps_ns == {"left": T0, "right": T0 + offset_ns}
    else:  # right's frame closes the open pair first: published with right's newest (older) frame, named late
        assert fb[0].late_sensors == ["right"] and fb[0].frame_stamps_ns == {"left": T0, "right": T0 - PERIOD_NS}


def test_a_late_sensor_is_used_with_its_newest_frame_and_named():
    r = Pairs()
    r.prime()
    r.frame("left", 0)
    r.frame("right", 0, arrive_ms=1)  # pair 0 complete
    r.clock.advance_ms(16)
    assert r.published(r.frame("left", 1)) == []
    due = r.logic.next_due_ns()
    assert due == r.clock() + PERIOD_NS // 2 + 1  # the open pair waits half a frame period
    r.clock.t_ns = due - 1
    assert r.logic.poll(r.clock()) == []
    r.clock.t_ns = due
    pubs = r.logic.poll(r.clock())
    assert len(pubs) == 1
    fb = pubs[0].feedback
    assert fb.late_sensors == ["right"] and fb.frame_stamps_ns == {"left": T0 + PERIOD_NS, "right": T0}
    assert r.logic.late_pairs == 1
    # its frame arrives after all: it belongs to the pair already published (no second message)
    assert r.published(r.frame("right", 1, arrive_ms=2)) == []
    assert r.logic.tracks["right"].stamp_ns == T0 + PERIOD_NS  # but it counts for the next pair
    r.clock.advance_ms(14)
    r.frame("left", 2)
    assert len(r.published(r.frame("right", 2, arrive_ms=1))) == 1


def test_pair_wait_lets_a_pair_wait_longer_for_a_delayed_frame():
    """haptics.pair_wait_ms (a lockstep replay): arrival time no longer makes a sensor late; the stamps
    still decide which frames are a pair."""
    r = Pairs(pair_wait_ms=2000, frame_max_age_ms=600000)  # as a lockstep replay sets them
    r.prime()
    r.frame("left", 0)
    assert r.logic.next_due_ns() == r.clock() + 2000 * MS + 1
    r.clock.advance_ms(1500)
    assert r.logic.poll(r.clock()) == []  # half a frame period is long past: still waiting
    fb = r.published(r.frame("right", 0))
    assert len(fb) == 1 and fb[0].late_sensors == [] and fb[0].frame_stamps_ns == {"left": T0, "right": T0}


def test_the_next_frame_of_a_sensor_closes_an_incomplete_pair_first():
    r = Pairs()
    r.prime()
    r.frame("left", 0)
    r.frame("right", 0, arrive_ms=1)
    r.frame("left", 1, arrive_ms=16)
    out = r.frame("left", 2, arrive_ms=2)  # before the deadline (e.g. a burst after a stall)
    fb = r.published(out)
    assert len(fb) == 1 and fb[0].late_sensors == ["right"]
    assert fb[0].frame_stamps_ns["left"] == T0 + PERIOD_NS  # composed before frame 2 counted


def test_a_stale_sensor_is_not_waited_for():
    r = Pairs()
    r.prime()
    r.frame("left", 0)
    r.frame("right", 0, arrive_ms=1)
    for k in range(1, 10):  # right goes silent: after 100 ms it is stale, pairs are left alone
        r.clock.advance_ms(16.667)
        out = r.published(r.frame("left", k))
        out += [p.feedback for p in r.logic.poll(r.clock() + PERIOD_NS)]
    r.clock.advance_ms(16.667)
    fb = r.published(r.frame("left", 10))
    assert len(fb) == 1 and fb[0].stale_sensors == ["right"] and fb[0].late_sensors == []


def test_one_sensor_publishes_per_frame():
    r = Pairs(sensors=("left",))
    for k in range(3):
        r.clock.advance_ms(16)
        assert len(r.published(r.frame("left", k))) == 1


def test_contacts_come_with_the_pair_one_per_sensor():
    r = Pairs()
    cal = r.logic.calibrator
    cal.start([], "test", r.clock())
    k = 0
    while cal.state == "calibrating":
        r.clock.advance_ms(16)
        r.frame("left", k)
        r.frame("right", k, arrive_ms=0.5)
        cal.step(r.clock())
        k += 1
    r.clock.advance_ms(16)
    assert r.frame("left", k).publish == []
    pubs = r.frame("right", k, arrive_ms=0.5).publish
    assert [c.sensor_id for c in pubs[0].contacts] == ["left", "right"]
    assert {c.stamp_ns for c in pubs[0].contacts} == {T0 + k * PERIOD_NS}


def test_latest_publishes_every_frame_with_every_sensors_newest_p():
    r = Pairs(pairing="latest")
    assert len(r.published(r.frame("left", 0))) == 1
    fb = r.published(r.frame("right", 0, arrive_ms=1))
    assert len(fb) == 1 and set(fb[0].frame_stamps_ns) == set(SENSORS)
    assert r.logic.next_due_ns() is None and r.logic.poll(r.clock()) == []


def test_authors_code_publishes_first_then_processes():
    """Each message on frame k of a sensor carries the p of the frames before it (the authors' node)."""
    r = Pairs(compat="authors-code", pairing="pairs")  # the authors' timing whatever the pairing
    cal = r.logic.calibrator
    cal.start([], "test", r.clock())
    k = 0
    while cal.state == "calibrating":
        r.clock.advance_ms(16)
        r.frame("left", k)
        r.frame("right", k)
        cal.step(r.clock())
        k += 1
    contact = SimContact(header=H0, sensor_id="left", depth_m=0.0008, radius_m=0.008)
    ps = []
    for j in range(4):
        r.clock.advance_ms(16)
        for s in SENSORS:
            before = {t: r.logic.tracks[t].p for t in SENSORS}
            out = r.logic.receive(s, r.gels[s].render(contact), T0 + (k + j) * PERIOD_NS, r.clock())
            fb = out.publish[0].feedback
            assert fb.amplitude == pytest.approx(authors_amplitude([before["left"], before["right"]]), abs=1e-15)
            ps.append(r.logic.tracks[s].p)
    assert ps[-1] > 0.02  # the press was seen, one message later
