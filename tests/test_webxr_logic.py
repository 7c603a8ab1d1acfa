"""The WebXR front end's pure parts on a fake clock (:mod:`t2h.services.command.quest_bridge.webxr`) and
its certificate (:mod:`.tls`).

- what a page may send (parse_message) and what it means: the xr-standard mapping, velocity from
  XRPose or by finite differences of the pose, zero velocity for a lost or only estimated controller,
  the WebXR -> robot axis map giving the same robot motion as the authors' Unity map;
- the vibration as pulses (PulsePlanner): renewed every 100 ms while the core says vibrate, so the
  200 ms pulses never run out; a change goes out at once; a zero once; after the last pulse the
  controller is quiet within 200 ms (2x the renewal period), whatever happens to the bridge;
- the core with a page and an app at once: the same claim-then-keep ownership;
- Host / Origin rules, the token bucket; the certificate made once and reused.
"""
from __future__ import annotations

import json
import math
import stat

import pytest

from t2h.services.command.quest_bridge.apps import QUEST2ROS, make_core
from t2h.services.command.quest_bridge.config import QuestBridgeConfig, WebXRConfig
from t2h.services.command.quest_bridge.logic import AxisMap, HandUpdate, HapticSink
from t2h.services.command.quest_bridge.tls import fingerprint_sha256, load_or_create
from t2h.services.command.quest_bridge.webxr import (
    WEBXR_APP,
    PageError,
    PageHands,
    Pulse,
    PulsePlanner,
    TokenBucket,
    angular_velocity,
    control_state,
    host_allowed,
    origin_allowed,
    parse_message,
    refusal,
)

from .util import FakeClock

MS = 1_000_000
TOKEN = "t2h/panda/alive/haptics/haptics"


def frame(t_ms: float = 10.0, seq: int = 0, **hand) -> str:
    h = {"hand": "right", "pos": [0.0, 1.2, -0.3], "quat": [0.0, 0.0, 0.0, 1.0], "lin": [0.0, 0.0, 0.0],
         "ang": [0.0, 0.0, 0.0], "emu": False, "buttons": [[0, 0.0]] * 7, "axes": [0.0] * 4}
    h.update(hand)
    return json.dumps({"type": "frame", "seq": seq, "t": t_ms, "hands": [h]})


def buttons(trigger=0.0, squeeze=0.0, a=False, b=False) -> list:
    out = [[0, 0.0]] * 7
    out[0] = [int(trigger >= 0.5), trigger]
    out[1] = [int(squeeze >= 0.5), squeeze]
    out[4] = [int(a), float(a)]
    out[5] = [int(b), float(b)]
    return out


# ---- what a page may send -----------------------------------------------------------------------------
def test_a_frame_is_parsed():
    f = parse_message(frame(12.5, 3, buttons=buttons(trigger=0.7, a=True), axes=[0, 0, 0.5, -0.25]), 4096)
    assert f.seq == 3 and f.t_ms == 12.5 and len(f.hands) == 1
    h = f.hands[0]
    assert h.hand == "right" and h.position == (0.0, 1.2, -0.3) and h.orientation == (0.0, 0.0, 0.0, 1.0)
    assert h.buttons[0] == (True, 0.7) and h.buttons[4] == (True, 1.0) and h.axes == (0.0, 0.0, 0.5, -0.25)


@pytest.mark.parametrize("bad, why", [
    ("not json", "not JSON"),
    ('{"type": "frame", "seq": 0, "t": NaN, "hands": []}', "not a number JSON allows"),
    ('{"type": "frame", "seq": 0, "t": Infinity, "hands": []}', "not a number JSON allows"),
    ('{"type": "hello"}', "frame"),
    ('[1, 2]', "frame"),
    ('{"type": "frame", "seq": -1, "t": 0, "hands": []}', "seq"),
    ('{"type": "frame", "seq": true, "t": 0, "hands": []}', "seq"),
    ('{"type": "frame", "seq": 0, "t": "1", "hands": []}', "t must be a number"),
    ('{"type": "frame", "seq": 0, "t": 0, "hands": [{}, {}, {}]}', "at most 2"),
    ('{"type": "frame", "seq": 0, "t": 0, "hands": [{"hand": "head"}]}', "left or right"),
    ('{"type": "frame", "seq": 0, "t": 0, "hands": [{"hand": "right"}, {"hand": "right"}]}', "twice"),
])
def test_malformed_messages_are_refused(bad, why):
    with pytest.raises(PageError, match=why):
        parse_message(bad, 4096)


@pytest.mark.parametrize("field, value, why", [
    ("pos", [0.0, 1.0], "list of 3"),
    ("pos", [0.0, 1.0, 1e9], "out of"),
    ("quat", [0.0, 0.0, 0.0, 0.0], "zero quaternion"),
    ("lin", [0.0, "x", 0.0], "number"),
    ("buttons", [[0, 1.5]], "out of"),
    ("buttons", [[2, 0.5]], "pressed 0|1"),
    ("buttons", [[0, 0.0]] * 17, "at most 16"),
    ("axes", [0.0, 0.0, 1.5, 0.0], "out of"),
    ("axes", [0.0] * 9, "at most 8"),
    ("emu", "yes", "true or false"),
])
def test_out_of_range_values_are_refused(field, value, why):
    with pytest.raises(PageError, match=why):
        parse_message(frame(**{field: value}), 4096)


def test_an_oversized_message_is_refused_before_parsing():
    big = frame(axes=[0.0] * 4) + " " * 5000
    with pytest.raises(PageError, match="over 4096"):
        parse_message(big, 4096)


# ---- what it means ------------------------------------------------------------------------------------
def test_xr_standard_mapping():
    (u,) = PageHands().updates(parse_message(frame(buttons=buttons(trigger=0.8, squeeze=0.3, a=True, b=False),
                                                   axes=[0.1, 0.2, 0.5, -0.75]), 4096))
    assert u.hand == "right" and u.button_a is True and u.button_b is False
    assert u.index_trigger == 0.8 and u.grip_trigger == 0.3
    assert u.thumbstick == (0.5, 0.75)  # WebXR's stick y grows towards the user; the apps' away from them
    # a gamepad with fewer entries: what is missing counts as released
    (u,) = PageHands().updates(parse_message(frame(buttons=[[1, 1.0]], axes=[]), 4096))
    assert u.index_trigger == 1.0 and u.grip_trigger == 0.0 and not u.button_a and u.thumbstick == (0.0, 0.0)


def test_velocity_from_xrpose_when_given():
    hands = PageHands()
    (u,) = hands.updates(parse_message(frame(lin=[0.1, 0.0, -0.2], ang=[0.0, 0.5, 0.0]), 4096))
    assert u.linear == (0.1, 0.0, -0.2) and u.angular == (0.0, 0.5, 0.0) and hands.from_pose == 1


def quat_about_y(angle: float) -> list[float]:
    return [0.0, math.sin(angle / 2), 0.0, math.cos(angle / 2)]


def test_velocity_by_finite_differences_when_xrpose_has_none():
    hands = PageHands(max_gap_ms=100.0)
    (u0,) = hands.updates(parse_message(frame(10.0, 0, pos=[0.0, 1.0, 0.0], quat=quat_about_y(0.0), lin=None,
                                              ang=None), 4096))
    assert u0.linear == (0.0, 0.0, 0.0) and u0.angular == (0.0, 0.0, 0.0)  # the first pose: nothing to differ from
    (u1,) = hands.updates(parse_message(frame(30.0, 1, pos=[0.002, 1.0, -0.001], quat=quat_about_y(0.01), lin=None,
                                              ang=None), 4096))
    assert u1.linear == pytest.approx((0.1, 0.0, -0.05))  # 2 mm and -1 mm in 20 ms
    assert u1.angular == pytest.approx((0.0, 0.5, 0.0))  # 0.01 rad about y in 20 ms
    assert hands.from_differences == 1
    # a gap over max_gap_ms (a dropped frame run, a paused session): no speed from it
    (u2,) = hands.updates(parse_message(frame(300.0, 2, pos=[0.5, 1.0, 0.0], lin=None, ang=None), 4096))
    assert u2.linear == (0.0, 0.0, 0.0) and u2.angular == (0.0, 0.0, 0.0)


def test_bunched_frames_keep_the_estimate_and_difference_over_the_longer_span():
    """Frames that come together (a busy browser), or with the same time, say nothing about the speed on their
    own: the estimate is kept and the next difference spans from the older pose."""
    hands = PageHands()
    pose = {"lin": None, "ang": None}
    hands.updates(parse_message(frame(0.0, 0, pos=[0.0, 1.0, 0.0], **pose), 4096))
    (u,) = hands.updates(parse_message(frame(20.0, 1, pos=[0.002, 1.0, 0.0], **pose), 4096))
    assert u.linear == pytest.approx((0.1, 0.0, 0.0))
    for i, (t, x) in enumerate(((20.0, 0.002), (21.0, 0.0021), (22.5, 0.00225))):  # bunched: kept
        (u,) = hands.updates(parse_message(frame(t, 2 + i, pos=[x, 1.0, 0.0], **pose), 4096))
        assert u.linear == pytest.approx((0.1, 0.0, 0.0))
    (u,) = hands.updates(parse_message(frame(30.0, 9, pos=[0.0026, 1.0, 0.0], **pose), 4096))
    assert u.linear == pytest.approx((0.06, 0.0, 0.0))  # from the pose at 20 ms: 0.6 mm in 10 ms
    (u,) = hands.updates(parse_message(frame(25.0, 10, pos=[0.0, 1.0, 0.0], **pose), 4096))
    assert u.linear == (0.0, 0.0, 0.0)  # time going backwards: start again


@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.6, 0.0, 0.8)])
def test_angular_velocity_of_a_rotation_either_sign(axis):
    w = 0.8  # rad/s
    for sign in (1.0, -1.0):
        half = sign * w * 0.02 / 2
        q1 = [axis[0] * math.sin(half), axis[1] * math.sin(half), axis[2] * math.sin(half), math.cos(half)]
        # -q is the same rotation: the shorter way round either way
        for q in (q1, [-c for c in q1]):
            assert angular_velocity((0.0, 0.0, 0.0, 1.0), tuple(q), 0.02) == pytest.approx(
                tuple(sign * w * a for a in axis), abs=1e-9)


def test_a_lost_or_estimated_controller_does_not_move_the_arm():
    hands = PageHands()
    hands.updates(parse_message(frame(10.0, lin=[0.1, 0.0, 0.0]), 4096))
    (u,) = hands.updates(parse_message(frame(20.0, pos=None, quat=None, lin=[0.1, 0.0, 0.0]), 4096))
    assert u.linear == (0.0, 0.0, 0.0) and u.angular == (0.0, 0.0, 0.0) and u.position is None
    (u,) = hands.updates(parse_message(frame(30.0, emu=True, lin=[0.1, 0.0, 0.0], ang=[0.0, 0.2, 0.0]), 4096))
    assert u.linear == (0.0, 0.0, 0.0) and u.angular == (0.0, 0.2, 0.0)  # orientation is still tracked


def test_webxr_motion_maps_to_the_same_robot_motion_as_the_authors_unity_map():
    webxr, unity = WebXRConfig().axis_map.axis_map(), AxisMap()  # the defaults
    # the same physical motions in each frame: right, up, ahead (WebXR -z, Unity +z)
    for w, u in (((1, 0, 0), (1, 0, 0)), ((0, 1, 0), (0, 1, 0)), ((0, 0, -1), (0, 0, 1))):
        assert webxr.lin(w) == unity.lin(u)
    # the map is a proper rotation: a rotation about up (y) turns the robot about its z either way
    assert webxr.ang((0, 1, 0)) == (0.0, 0.0, 1.0)
    det = _det([webxr.lin(e) for e in ((1, 0, 0), (0, 1, 0), (0, 0, 1))])
    assert det == 1.0


def _det(m) -> float:
    (a, b, c), (d, e, f), (g, h, i) = m
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


# ---- the vibration as pulses ------------------------------------------------------------------------------
def run_planner(planner: PulsePlanner, clock: FakeClock, until_ms: float, commands: dict[float, float]) -> list:
    """Poll when due (as the service loop does) and at every 1 ms; ``commands``: ms -> the core's amplitude."""
    out = []
    start = clock()
    while clock() - start <= until_ms * MS:
        t_ms = (clock() - start) / MS
        if t_ms in commands:
            out += [(t_ms, p) for p in planner.command("right", commands[t_ms], 1.0, clock())]
        due = planner.next_due_ns()
        if due is not None and clock() >= due:
            out += [(t_ms, p) for p in planner.poll(clock())]
        clock.advance_ms(1)
    return out


def test_pulses_are_renewed_before_they_run_out():
    clock = FakeClock()
    planner = PulsePlanner(renew_ms=100.0, pulse_ms=200.0)
    sent = run_planner(planner, clock, 1000, {0: 0.4})
    times = [t for t, p in sent]
    assert times == [float(t) for t in range(0, 1001, 100)]  # at once, then every 100 ms exactly
    assert all(p.amplitude == 0.4 and p.duration_ms == 200.0 for _, p in sent)
    assert [p.renewal for _, p in sent] == [False] + [True] * 10
    # each pulse is renewed while it still runs: never a gap in the vibration
    assert all(b - a < p.duration_ms for (a, p), (b, _) in zip(sent, sent[1:]))


def test_a_new_value_goes_out_at_once_and_the_renewal_restarts_from_it():
    clock = FakeClock()
    planner = PulsePlanner(100.0, 200.0)
    sent = run_planner(planner, clock, 300, {0: 0.2, 30: 0.2, 50: 0.6})
    assert [(t, p.amplitude) for t, p in sent] == [(0.0, 0.2), (50.0, 0.6), (150.0, 0.6), (250.0, 0.6)]


def test_zero_stops_once_and_nothing_is_renewed_after_it():
    clock = FakeClock()
    planner = PulsePlanner(100.0, 200.0)
    sent = run_planner(planner, clock, 600, {0: 0.5, 120: 0.0, 150: 0.0, 300: 0.0})
    assert [(t, p.amplitude, p.duration_ms) for t, p in sent] == [(0.0, 0.5, 200.0), (100.0, 0.5, 200.0),
                                                                  (120.0, 0.0, 0.0)]
    assert planner.next_due_ns() is None
    assert planner.command("right", 0.0, 0.0, clock()) == []  # a zero to a quiet controller: nothing
    assert planner.command("left", 0.0, 0.0, clock()) == []  # nor to one that never vibrated


def test_the_vibration_ends_by_itself_within_two_renewal_periods_after_the_last_pulse():
    """Whatever stops the pulses (a bridge killed between two renewals, a dead link, a closed page), the
    controller is quiet by the end of the last pulse that reached it: at most pulse_ms = 2x renew after it."""
    clock = FakeClock()
    planner = PulsePlanner(100.0, 200.0)
    sent = run_planner(planner, clock, 1000, {0: 0.8})
    for cut_ms in (0.5, 99.0, 100.0, 437.0, 999.0):  # the bridge dies at cut_ms: what had the page got?
        last_t, last = [(t, p) for t, p in sent if t <= cut_ms][-1]
        quiet_at = last_t + last.duration_ms
        assert quiet_at - cut_ms <= 200.0
        assert quiet_at - last_t <= 2 * 100.0


def test_stop_all_stops_every_vibrating_hand():
    clock = FakeClock()
    planner = PulsePlanner(100.0, 200.0)
    planner.command("right", 0.3, 1.0, clock())
    planner.command("left", 0.0, 0.0, clock())
    assert [(p.hand, p.amplitude) for p in planner.stop_all()] == [("right", 0.0)]
    assert planner.stop_all() == []


def test_the_page_gets_each_pulse_with_its_number_and_the_bridges_send_time():
    assert Pulse("right", 0.1234567, 1.0, 200.0, renewal=True).message(3, 1_700_000_000_123_456_789) == {
        "type": "haptic", "seq": 3, "t": 1_700_000_000_123.457, "hand": "right", "amplitude": 0.123457,
        "frequency": 1.0, "duration_ms": 200.0}
    assert Pulse("left", 0.0, 0.0, 0.0).message(4, 0)["duration_ms"] == 0.0  # a stop


def test_pulse_lengths_shorter_than_the_renewal_are_refused():
    with pytest.raises(ValueError):
        PulsePlanner(200.0, 100.0)
    with pytest.raises(ValueError, match="pulse_ms"):
        WebXRConfig(pulse_renew_ms=200.0, pulse_ms=100.0)


def test_the_core_feeds_the_page_the_same_schedule_as_the_apps():
    """Feedback -> the core's sends for the page's sink -> pulses; stale feedback -> one stop."""
    core = make_core(QuestBridgeConfig())
    core.add_client(7, "page")
    core.set_haptics_alive(TOKEN, True, 0)
    planner = PulsePlanner(100.0, 200.0)

    def feed(sends, now):
        return [p for s in sends if s.sink.kind == WEBXR_APP for p in planner.command(s.hand, s.amplitude,
                                                                                      s.frequency, now)]
    out = feed(core.add_sink(7, HapticSink(("webxr", "right"), "right", WEBXR_APP), 0), 0)
    out += feed(core.set_feedback(0.5, 1.0, "right", 0, 0), 0)
    assert [(p.amplitude, p.duration_ms) for p in out] == [(0.5, 200.0)]
    timeline = []
    for t in range(1, 600):
        now = t * MS
        pulses = feed(core.poll(now), now)
        if (due := planner.next_due_ns()) is not None and now >= due:
            pulses += planner.poll(now)
        timeline += [(t, p.amplitude) for p in pulses]
    # renewed at 100 and 200 ms; the feedback (250 ms max age) goes stale at 251 ms: a stop, then nothing
    assert timeline == [(100, 0.5), (200, 0.5), (251, 0.0)]


# ---- one core, two front ends ---------------------------------------------------------------------------
def test_a_page_and_an_app_share_the_ownership_rules():
    core = make_core(QuestBridgeConfig())
    core.add_client(1, "app 127.0.0.1:5000", 0)
    core.set_controller(1, QUEST2ROS)
    core.add_client(2, "page 127.0.0.1:6000", 0)
    core.set_controller(2, WEBXR_APP)
    hands = PageHands()
    published = {1: 0, 2: 0}
    for t in range(0, 2000, 10):
        now = t * MS
        published[1] += len(core.update(1, QUEST2ROS, [HandUpdate("right", linear=(0.0, 0.0, 0.1))], now))
        if t >= 100:  # the page starts streaming later
            f = parse_message(frame(float(t), t, lin=[0.05, 0.0, 0.0]), 4096)
            published[2] += len(core.update(2, WEBXR_APP, hands.updates(f), now))
    assert core.owners == (1,) and published[2] == 0  # the app claimed first and keeps the controls
    assert control_state(2, core.owners, core.streaming(2, 2000 * MS)) == "other"
    core.remove_client(1, 2000 * MS)  # the app is gone: the page has streamed long enough to take over at once
    f = parse_message(frame(2000.0, 200, lin=[0.05, 0.0, 0.0]), 4096)
    (st,) = core.update(2, WEBXR_APP, hands.updates(f), 2000 * MS)
    assert core.owners == (2,) and control_state(2, core.owners, True) == "drives"
    assert st["app"] == WEBXR_APP and st["session"] == 2
    assert st["linear_mps"] == pytest.approx((-0.05, 0.0, 0.0))  # WebXR +x (right) -> robot -x, as Unity's


def test_control_state():
    assert control_state(3, (3,), True) == "drives"
    assert control_state(3, (1,), True) == "other"
    assert control_state(3, (), True) == "claiming"
    assert control_state(3, (), False) == "idle"


# ---- who may talk -----------------------------------------------------------------------------------------
def test_hosts_and_origins():
    assert host_allowed("192.168.1.20:8443", []) and host_allowed("[::1]:8443", []) and host_allowed("localhost:1", [])
    assert not host_allowed("evil.example:8443", []) and host_allowed("lab-pc.local:8443", ["lab-pc.local"])
    assert not host_allowed(None, []) and not host_allowed("a b", []) and not host_allowed("user@1.2.3.4", [])
    assert origin_allowed("https://192.168.1.20:8443", "192.168.1.20:8443")
    assert not origin_allowed("http://192.168.1.20:8443", "192.168.1.20:8443")  # the page is HTTPS only
    assert not origin_allowed("https://evil.example", "192.168.1.20:8443")
    assert not origin_allowed(None, "192.168.1.20:8443") and not origin_allowed("null", "192.168.1.20:8443")
    assert refusal("192.168.1.20:8443", None, False, []) is None  # a page load needs no Origin
    assert "origin" in refusal("192.168.1.20:8443", "https://evil.example", True, [])
    assert "host" in refusal("evil.example", "https://evil.example", True, [])


def test_token_bucket():
    clock = FakeClock()
    b = TokenBucket(100.0, 10, clock())
    assert sum(b.take(clock()) for _ in range(50)) == 10  # the burst
    taken = 0
    for _ in range(1000):  # one second at 1 kHz: 100 more
        clock.advance_ms(1)
        taken += b.take(clock())
    assert taken == pytest.approx(100, abs=1)


# ---- the certificate -------------------------------------------------------------------------------------
def test_the_certificate_is_made_once_and_reused(tmp_path):
    cert, key = tmp_path / "t2h" / "webxr.crt", tmp_path / "t2h" / "webxr.key"
    first = load_or_create(cert, key, "T2H test")
    assert first.created and cert.exists() and key.exists()
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert first.fingerprint == fingerprint_sha256(cert.read_bytes()) and len(first.fingerprint) == 95
    again = load_or_create(cert, key, "T2H test")
    assert not again.created and again.fingerprint == first.fingerprint
    from cryptography import x509

    c = x509.load_pem_x509_certificate(cert.read_bytes())
    names = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in names.get_values_for_type(x509.DNSName)
    assert "127.0.0.1" in {str(a) for a in names.get_values_for_type(x509.IPAddress)}
    key.unlink()  # half a pair is not silently replaced
    with pytest.raises(RuntimeError, match="missing but its pair exists"):
        load_or_create(cert, key, "T2H test")
