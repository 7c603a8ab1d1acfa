"""Algorithm 3 on synthetic tactile sequences, and its stale rules on a fake clock (pure logic, no Zenoh)."""
from __future__ import annotations

import pytest

from t2h.schemas.messages import Header, SimContact
from t2h.services.autonomy.config import AutonomyConfig
from t2h.services.autonomy.logic import AutonomyParams, InputWatch, SlipPrevention
from t2h.services.tactile.detector import Calibration
from t2h.services.tactile.gel import SimGel

from .util import FakeClock

SENSORS = ["left", "right"]
H0 = Header(seq=0, stamp_ns=0, source="t")


class Fingers:
    """Two simulated gels and their haptics calibration (eta per sensor)."""

    def __init__(self, seed=0):
        self.gels = {s: SimGel(120, 90, seed=seed + i) for i, s in enumerate(SENSORS)}
        self.eta = {}
        for s, g in self.gels.items():
            cal = Calibration()
            while not cal.add(g.render(None)):
                pass
            self.eta[s] = cal.detector.eta
        self.contact = {s: None for s in SENSORS}

    def press(self, sensor, depth_m, shift_x=0.0):
        self.contact[sensor] = SimContact(header=H0, sensor_id=sensor, depth_m=depth_m, radius_m=0.006,
                                          shift_m=(shift_x, 0.0)) if depth_m > 0 else None

    def frame(self, sensor):
        return self.gels[sensor].render(self.contact[sensor])


def feed(pa: SlipPrevention, f: Fingers, frames=1, touch=None, allowed=True, fresh=True, grasp_id=1,
         width=0.02, speed=0.0):
    slips = []
    for k in range(frames):
        pa.on_inputs(fresh=fresh, allowed=allowed, grasp_id=grasp_id, why_stale="test")
        for s in SENSORS:
            p = (touch or {}).get(s, 0.2 if f.contact[s] is not None else 0.0)
            pa.on_contact(s, p, f.eta[s])
        pa.on_gripper(width, speed)
        for s in SENSORS:
            slip = pa.on_frame(s, f.frame(s), k, width)
            if slip:
                slips.append(slip)
    return slips


@pytest.fixture
def fingers():
    return Fingers()


def test_activation_only_on_two_sided_touch(fingers):
    pa = SlipPrevention(SENSORS)
    fingers.press("left", 0.0008)
    feed(pa, fingers, 20)
    assert pa.state == "idle"  # one sensor touching is not a grasp
    feed(pa, fingers, 5, touch={"left": 0.2, "right": 0.005})  # right under eps_t = 0.01
    assert pa.state == "idle"
    fingers.press("right", 0.0008)
    feed(pa, fingers, 1)
    assert pa.state == "referencing"
    feed(pa, fingers, 10)
    assert pa.state == "monitoring" and pa.slip_count == 0 and pa.zeta == pytest.approx(0.01)


def test_steady_grasp_gives_no_slip(fingers):
    pa = SlipPrevention(SENSORS)
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    slips = feed(pa, fingers, 120)
    assert pa.state == "monitoring" and slips == []
    assert max(st.p_bar for st in pa.s.values()) < 0.01


def test_slip_requests_tightening_and_doubles_threshold(fingers):
    pa = SlipPrevention(SENSORS, AutonomyParams(delta_s_m=0.001))
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    feed(pa, fingers, 12)
    assert pa.state == "monitoring"
    zetas = []
    for n in range(1, 4):
        fingers.press("left", 0.0008, shift_x=0.001 * n)  # the object moves in the fingers
        slips = feed(pa, fingers, 2)
        assert len(slips) == 1, f"slip {n}"
        s = slips[0]
        assert s.slip_count == n and s.sensor_id == "left" and s.p_bar > s.zeta
        zetas.append(s.zeta)
        assert pa.state == "tightening"
        # no new references while the gripper moves; they start once it moved and stopped
        feed(pa, fingers, 3, width=0.02 - 0.001 * n + 0.0005, speed=-0.005)
        assert pa.state == "tightening"
        feed(pa, fingers, 1, width=0.02 - 0.001 * n, speed=0.0)
        assert pa.state in ("referencing", "monitoring")
        feed(pa, fingers, 11, width=0.02 - 0.001 * n)
        assert pa.state == "monitoring"
        assert pa.zeta == pytest.approx(2 ** n * 0.01)
    assert zetas == pytest.approx([0.01, 0.02, 0.04])


def test_small_change_below_doubled_threshold_is_not_a_slip(fingers):
    pa = SlipPrevention(SENSORS)
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    feed(pa, fingers, 12)
    pa.slip_count = 4  # zeta = 0.16: a small shift no longer counts
    fingers.press("left", 0.0008, shift_x=0.00005)
    assert feed(pa, fingers, 10) == []


def test_deactivates_on_open_and_restarts_at_zero(fingers):
    pa = SlipPrevention(SENSORS)
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    feed(pa, fingers, 12)
    fingers.press("left", 0.0008, shift_x=0.0005)
    assert len(feed(pa, fingers, 2)) == 1 and pa.slip_count == 1
    feed(pa, fingers, 1, allowed=False)  # the operator pressed the side trigger
    assert pa.state == "idle" and pa.slip_count == 0
    assert feed(pa, fingers, 20, allowed=False) == [] and pa.state == "idle"
    feed(pa, fingers, 1, allowed=True, grasp_id=2)  # next grasp
    assert pa.state == "referencing" and pa.slip_count == 0 and pa.zeta == pytest.approx(0.01)


def test_no_action_on_stale_data(fingers):
    pa = SlipPrevention(SENSORS)
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    feed(pa, fingers, 12)
    fingers.press("left", 0.0008, shift_x=0.001)  # a big change, but the data is stale
    assert feed(pa, fingers, 10, fresh=False) == []
    assert pa.state == "stale" and "stale" in pa.message
    feed(pa, fingers, 1, fresh=True)
    assert pa.state in ("idle", "referencing")  # starts over: new references, no action on old ones


def test_disable_and_enable(fingers):
    pa = SlipPrevention(SENSORS, enabled=False)
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    feed(pa, fingers, 15)
    assert pa.state == "disabled"
    pa.set_enabled(True)
    feed(pa, fingers, 12)
    assert pa.state == "monitoring"
    pa.set_enabled(False)
    assert pa.state == "disabled" and feed(pa, fingers, 5) == []


def test_contact_lost_deactivates(fingers):
    pa = SlipPrevention(SENSORS)
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    feed(pa, fingers, 12)
    fingers.press("left", 0), fingers.press("right", 0)
    feed(pa, fingers, 1, touch={"left": 0.0, "right": 0.0})
    assert pa.state == "idle"


def test_max_slips_cap(fingers):
    pa = SlipPrevention(SENSORS, AutonomyParams(max_slips=2))
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    feed(pa, fingers, 12)
    count = 0
    for n in range(1, 6):
        fingers.press("left", 0.0008, shift_x=0.002 * n)
        count += len(feed(pa, fingers, 2))
        pa.tightening_timeout()
        feed(pa, fingers, 11)
    assert count == 2 and pa.state == "idle"


def test_slip_detector_uses_the_haptics_c_and_compat(fingers):
    pa = SlipPrevention(SENSORS, AutonomyParams(c=2))
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    pa.on_inputs(fresh=True, allowed=True, grasp_id=1, why_stale="test")
    for s in SENSORS:
        pa.on_contact(s, 0.2, fingers.eta[s], c=3, compat="authors-code")
    for _ in range(12):
        for s in SENSORS:
            pa.on_frame(s, fingers.frame(s), 0, 0.02)
    assert pa.state == "monitoring"
    assert all(st.detector.c == 3 and st.detector.compat == "authors-code" for st in pa.s.values())


def test_zeta_reaching_one_ends_monitoring_and_says_so(fingers):
    pa = SlipPrevention(SENSORS, AutonomyParams(eps_t=0.3))  # zeta: 0.3, 0.6, then 1.2 after two slips
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    feed(pa, fingers, 12, touch={"left": 0.5, "right": 0.5})
    assert pa.state == "monitoring"
    pa.slip_count = 2  # as if two slips were handled in this grasp
    feed(pa, fingers, 1, touch={"left": 0.5, "right": 0.5})
    assert pa.state == "idle" and "no further slip is detectable" in pa.message
    feed(pa, fingers, 20, touch={"left": 0.5, "right": 0.5})
    assert pa.state == "idle"  # not re-armed until the next grasp
    feed(pa, fingers, 1, touch={"left": 0.5, "right": 0.5}, grasp_id=2)
    assert pa.state == "referencing" and pa.slip_count == 0


# ---- the stale rules and the tightening timeout, on a fake clock ---------------------------------

MS = 1_000_000


def watch_with_defaults() -> InputWatch:
    cfg = AutonomyConfig()  # the defaults: frames 100 ms, contact 150 ms, robot state 100 ms
    return InputWatch(list(cfg.sensors), cfg.frame_max_age_ms, cfg.contact_max_age_ms, cfg.robot_max_age_ms)


def see_all(watch: InputWatch, t_ns: int) -> None:
    for name in watch.max_age_ns:
        watch.seen(name, t_ns)


def test_default_max_ages():
    assert watch_with_defaults().max_age_ns == {
        "left frames": 100 * MS, "right frames": 100 * MS, "left contact": 150 * MS, "right contact": 150 * MS,
        "robot state": 100 * MS}


@pytest.mark.parametrize("silent, age_ns, stale", [
    ("right frames", 100 * MS, False),  # exactly the max age: still fresh
    ("right frames", 100 * MS + 1, True),  # 1 ns later: stale
    ("left contact", 100 * MS + 1, False),  # contact may be 150 ms old
    ("left contact", 150 * MS, False),
    ("left contact", 150 * MS + 1, True),
    ("robot state", 100 * MS, False),
    ("robot state", 100 * MS + 1, True),
])
def test_each_input_goes_stale_after_exactly_its_max_age(silent, age_ns, stale):
    clock = FakeClock()
    watch = watch_with_defaults()
    see_all(watch, clock())
    clock.advance_ns(age_ns)
    for name in watch.max_age_ns:
        if name != silent:
            watch.seen(name, clock())
    assert watch.stale(clock()) == ([silent] if stale else [])
    assert watch.fresh(silent, clock()) is not stale


def test_never_seen_is_stale_and_the_message_lists_inputs_in_order():
    clock = FakeClock()
    watch = watch_with_defaults()
    assert watch.stale(clock()) == ["left frames", "right frames", "left contact", "right contact", "robot state"]
    watch.seen("robot state", clock())
    watch.seen("robot state", clock() - 5 * MS)  # an older arrival does not make it older
    clock.advance_ms(100)
    assert "robot state" not in watch.stale(clock())
    with pytest.raises(KeyError):
        watch.seen("middle frames", clock())


def step(pa: SlipPrevention, f: Fingers, watch: InputWatch, clock: FakeClock, silent=(), width=0.02, speed=0.0):
    """One service step at the fake clock's time: inputs arrive (but the silent ones), staleness is
    decided by the watch, then the frames go to the logic (never while anything is stale)."""
    now = clock.advance_ns(16_666_666)  # 60 Hz, rounded down: 6 steps stay within 100 ms
    for name in watch.max_age_ns:
        if not any(name.startswith(s) for s in silent):
            watch.seen(name, now)
    stale = watch.stale(now)
    pa.on_inputs(fresh=not stale, allowed=True, grasp_id=1, why_stale=", ".join(stale), now_ns=now)
    for s in SENSORS:
        if f"{s} contact" not in silent and s not in silent:
            pa.on_contact(s, 0.2 if f.contact[s] is not None else 0.0, f.eta[s])
    pa.on_gripper(width, speed)
    pa.check_tightening(now)
    slips = []
    for s in SENSORS:
        if not stale and s not in silent:
            slip = pa.on_frame(s, f.frame(s), now, width)
            if slip:
                slips.append(slip)
    return slips


@pytest.mark.parametrize("silent", ["right", "robot"])
def test_stale_input_on_the_fake_clock_deactivates_and_never_tightens(fingers, silent):
    clock, watch = FakeClock(), watch_with_defaults()
    pa = SlipPrevention(SENSORS)
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    for _ in range(12):
        step(pa, fingers, watch, clock)
    assert pa.state == "monitoring"
    # the input goes silent: 6 steps = 100 ms, still fresh; the 7th (116.7 ms) is stale
    for _ in range(6):
        step(pa, fingers, watch, clock, silent=(silent,))
    assert pa.state == "monitoring"
    fingers.press("left", 0.0008, shift_x=0.001)  # a slip that must not be acted on
    slips = step(pa, fingers, watch, clock, silent=(silent,))
    assert pa.state == "stale" and slips == []
    assert ("right frames" if silent == "right" else "robot state") in pa.message
    for _ in range(30):
        assert step(pa, fingers, watch, clock, silent=(silent,)) == []
    assert pa.state == "stale"
    step(pa, fingers, watch, clock)  # data again: starts over with new references
    assert pa.state in ("idle", "referencing") and pa.slip_count == 0


@pytest.mark.parametrize("waited_ms, re_referenced", [(1000, False), (1000.000001, True)])
def test_tightening_timeout_is_exact(fingers, waited_ms, re_referenced):
    clock = FakeClock()
    pa = SlipPrevention(SENSORS, AutonomyParams(tighten_timeout_ms=1000))
    fingers.press("left", 0.0008), fingers.press("right", 0.0008)
    pa.on_inputs(fresh=True, allowed=True, grasp_id=1, now_ns=clock())
    for s in SENSORS:
        pa.on_contact(s, 0.2, fingers.eta[s])
    for _ in range(12):
        for s in SENSORS:
            pa.on_frame(s, fingers.frame(s), 0, 0.02)
    assert pa.state == "monitoring"
    fingers.press("left", 0.0008, shift_x=0.001)
    slips = [pa.on_frame("left", fingers.frame("left"), 0, 0.02) for _ in range(2)]  # c = 2 frames
    assert slips[-1] is not None and pa.state == "tightening"
    clock.advance_ms(waited_ms)
    pa.on_gripper(0.02, 0.0)  # the gripper has not moved (blocked)
    pa.check_tightening(clock())
    assert pa.state == ("referencing" if re_referenced else "tightening")
    if re_referenced:
        assert "not observed in time" in pa.message


# ---- frames only while a grasp needs them ------------------------------------------------------------


def test_a_paused_input_is_not_judged_and_counts_from_its_resume():
    w = InputWatch(["left", "right"], frame_max_age_ms=100)
    t = 1_000_000_000
    for name in w.last_ns:
        w.seen(name, t)
    w.pause("left frames")
    assert w.stale(t + 10_000_000_000) == [n for n in w.last_ns if n != "left frames"]
    w.resume("left frames", t + 10_000_000_000)
    now = t + 10_000_000_000
    assert w.fresh("left frames", now + 100_000_000)  # exactly the max age after the resume: fresh
    assert not w.fresh("left frames", now + 100_000_001)  # 1 ns later, still no frame: stale
    with pytest.raises(KeyError):
        w.pause("middle frames")


@pytest.mark.parametrize("state, wants", [
    ("disabled", False), ("idle", False), ("stale", False),
    ("referencing", True), ("monitoring", True), ("tightening", True),
])
def test_frames_are_wanted_only_while_a_grasp_is_referenced_or_monitored(state, wants):
    pa = SlipPrevention(["left", "right"])
    pa.state = state
    assert pa.wants_frames is wants
