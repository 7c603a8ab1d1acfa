"""The quest bridge's pure parts on a fake clock: the transport-independent core
(:mod:`t2h.services.command.quest_bridge.logic`) and the Quest apps' adapter (:mod:`.apps`).

The haptic schedule at the paper's bounds, exactly (integer ns, no sockets, no sleeps): a steady
vibration is re-sent every 400 ms (80 % of ``haptic_refresh_ms`` = 500 ms, so no gap reaches
0.5 s), feedback older than 250 ms gives amplitude 0 (at 250 ms it still counts), and the haptics
service's liveliness going away gives amplitude 0 at once.
"""
from __future__ import annotations

import math

import pytest

from t2h.services.command.quest_bridge import ros1
from t2h.services.command.quest_bridge.apps import PAPER_APP, QUEST2ROS, haptic_payload, make_core, route, updates_from
from t2h.services.command.quest_bridge.config import QuestBridgeConfig
from t2h.services.command.quest_bridge.logic import (
    AxisMap,
    BridgeCore,
    HandUpdate,
    HapticSend,
    HapticSink,
    SampleError,
    parse_axes,
)

MS = 1_000_000  # ns
TOKEN = "t2h/panda/alive/haptics/haptics"
RIGHT = HapticSink("q2r_right_hand_haptic_feedback", "right", QUEST2ROS)
LEFT = HapticSink("q2r_left_hand_haptic_feedback", "left", QUEST2ROS)


def core_with_app(cfg: QuestBridgeConfig | None = None, alive: bool = True) -> BridgeCore:
    """The core of these settings (default: the paper's), one app with both hands' haptic sinks."""
    core = make_core(cfg or QuestBridgeConfig())
    core.add_client(1, "app")
    if alive:
        core.set_haptics_alive(TOKEN, True, 0)
    core.add_sink(1, RIGHT, 0)
    core.add_sink(1, LEFT, 0)
    return core


def run(core: BridgeCore, until_ms: int, feedback: dict[int, float] | None = None, step_ns: int = MS,
        received_lag_ns: int = 0) -> list[tuple[int, HapticSend]]:
    """Poll every ``step_ns`` from 0 to ``until_ms``; ``feedback``: ms -> a new amplitude then."""
    feedback = dict(feedback or {})
    out = []
    for t in range(0, until_ms * MS + 1, step_ns):
        sends = []
        if t % MS == 0 and t // MS in feedback:
            sends += core.set_feedback(feedback[t // MS], 1.0, "right", t - received_lag_ns, t)
        sends += core.poll(t)
        out += [(t, s) for s in sends]
    return out


def right_hand(sends: list[tuple[int, HapticSend]]) -> list[tuple[float, float]]:
    """(time [ms], amplitude) of every frame to the right hand's sink."""
    return [(t / MS, round(s.amplitude, 6)) for t, s in sends if s.sink == RIGHT]


def test_paper_defaults():
    c = QuestBridgeConfig()
    assert (c.haptic_refresh_ms, c.refresh_period_ms, c.feedback_max_age_ms) == (500.0, 400.0, 250.0)
    core = make_core(c)
    assert (core.refresh_period_ns, core.feedback_max_age_ns) == (400 * MS, 250 * MS)
    assert core.require_haptics_alive and c.hand == "right"


# ---- the re-send schedule ------------------------------------------------------------------------
# (new feedback values: ms -> amplitude, the frames the right hand gets until 2 s). Feedback stays
# fresh here (max age 10 s), so only the refresh schedule decides; a new value restarts it.
REFRESH = [
    ({0: 0.5}, [(0, 0.5), (400, 0.5), (800, 0.5), (1200, 0.5), (1600, 0.5), (2000, 0.5)]),
    ({0: 0.5, 1000: 0.6}, [(0, 0.5), (400, 0.5), (800, 0.5), (1000, 0.6), (1400, 0.6), (1800, 0.6)]),
    ({0: 0.5, 399: 0.5}, [(0, 0.5), (399, 0.5), (799, 0.5), (1199, 0.5), (1599, 0.5), (1999, 0.5)]),
    ({0: 0.0}, [(0, 0.0), (400, 0.0), (800, 0.0), (1200, 0.0), (1600, 0.0), (2000, 0.0)]),  # a zero is refreshed too
]


@pytest.mark.parametrize("feedback,frames", REFRESH)
def test_steady_vibration_is_re_sent_every_400_ms(feedback, frames):
    core = core_with_app(QuestBridgeConfig(feedback_max_age_ms=10000))
    core.poll(0)  # the sinks' first (zero) frames
    got = right_hand(run(core, 2000, feedback))
    assert got == frames
    times = [t for t, _ in got]
    assert max(b - a for a, b in zip(times, times[1:])) < 500  # the paper's 0.5 s, with margin


def test_the_loop_wakes_exactly_when_something_is_due():
    """Jumping from one ``next_due_ns`` to the next (as the service's loop waits) gives the same frames
    as polling every millisecond: the refreshes, and the zero 1 ns after the feedback turns stale."""
    core = core_with_app()
    core.set_feedback(0.5, 1.0, "right", 0, 0)
    t, seen = 0, []
    while t <= 2000 * MS:
        seen += [(t, s.amplitude) for s in core.poll(t) if s.sink == RIGHT]
        t = max(t + 1, core.next_due_ns(t))
    assert seen == [(250 * MS + 1, 0.0), (400 * MS, 0.0), (800 * MS, 0.0), (1200 * MS, 0.0), (1600 * MS, 0.0),
                    (2000 * MS, 0.0)]


# ---- stale feedback ------------------------------------------------------------------------------
# (age of the newest feedback at the poll, amplitude the operator feels): older than 250 ms -> 0.
STALE = [(0, 0.7), (100, 0.7), (249, 0.7), (250, 0.7), (251, 0.0), (400, 0.0), (5000, 0.0)]


@pytest.mark.parametrize("age_ms,amplitude", STALE)
def test_feedback_older_than_250_ms_gives_amplitude_0(age_ms, amplitude):
    core = core_with_app()
    core.set_feedback(0.7, 1.0, "right", 10 * MS, 10 * MS)
    assert core.effective(10 * MS + age_ms * MS)[0] == pytest.approx(amplitude)
    assert core.feedback_fresh(10 * MS + age_ms * MS) == (amplitude > 0)


def test_the_zero_is_sent_the_first_millisecond_the_feedback_is_stale():
    core = core_with_app()
    core.poll(0)
    got = right_hand(run(core, 1000, {0: 0.7}))
    assert got == [(0, 0.7), (251, 0.0), (400, 0.0), (800, 0.0)]


def test_staleness_counts_from_the_arrival_not_from_the_processing():
    # The sample arrived 100 ms before the loop took it (a loaded machine): stale at 151 ms of loop time.
    core = core_with_app()
    core.poll(0)
    got = right_hand(run(core, 1000, {100: 0.7}, received_lag_ns=100 * MS))
    assert got[:2] == [(100, 0.7), (251, 0.0)]


# ---- the haptics service's liveliness ------------------------------------------------------------
def test_liveliness_gone_gives_0_at_once_and_back_vibrates_again():
    core = core_with_app()
    core.set_haptics_alive("t2h/panda/alive/haptics/second", True, 0)  # two haptics instances
    core.set_feedback(0.8, 1.0, "right", 0, 0)
    assert core.set_haptics_alive(TOKEN, False, 10 * MS) == []  # one of two is gone: still vibrating
    sends = core.set_haptics_alive("t2h/panda/alive/haptics/second", False, 20 * MS)
    assert [(s.sink, s.amplitude) for s in sends] == [(RIGHT, 0.0)]  # the last one gone: 0 in the same instant
    assert core.poll(30 * MS) == [] and not core.haptics_alive
    sends = core.set_haptics_alive(TOKEN, True, 40 * MS)
    assert [(s.sink, s.amplitude) for s in sends] == [(RIGHT, 0.8)]


@pytest.mark.parametrize("require,alive,amplitude", [(True, False, 0.0), (True, True, 0.8), (False, False, 0.8)])
def test_liveliness_required_unless_configured_off(require, alive, amplitude):
    core = core_with_app(QuestBridgeConfig(require_haptics_alive=require), alive=alive)
    sends = core.set_feedback(0.8, 1.0, "right", 0, 0)
    assert [(s.sink, s.amplitude) for s in sends if s.sink == RIGHT] == [(RIGHT, amplitude)]


# ---- hands, targets, ownership -------------------------------------------------------------------
def test_the_other_hand_gets_one_zero_then_nothing():
    core = make_core(QuestBridgeConfig())
    core.add_client(1, "app")
    core.set_haptics_alive(TOKEN, True, 0)
    first = core.add_sink(1, RIGHT, 0) + core.add_sink(1, LEFT, 0)
    assert sorted((s.sink.hand, s.amplitude) for s in first) == [("left", 0.0), ("right", 0.0)]
    sends = run(core, 1000, {0: 0.5, 500: 0.6})
    assert (0, 0.5) in right_hand(sends) and (500, 0.6) in right_hand(sends)
    assert [s for _, s in sends if s.sink == LEFT] == []


def test_core_axis_maps_ownership_and_haptic_targets():
    assert AxisMap().lin((1.0, 2.0, 3.0)) == (-1.0, -3.0, 2.0)
    assert AxisMap().ang((1.0, 2.0, 3.0)) == (2.0, -3.0, -1.0)
    assert AxisMap(("0", "x", "-y")).lin((1.0, 2.0, 3.0)) == (0.0, 1.0, -2.0)
    for bad in (("x", "y"), ("x", "y", "w"), ("x", "y", "--z")):
        with pytest.raises(ValueError):
            parse_axes(bad)

    core = BridgeCore(ownership="all", haptics_to="owner", refresh_period_ms=500.0, feedback_max_age_ms=1000.0,
                      require_haptics_alive=False, claim_after_ms=0.0, owner_timeout_ms=5000.0)
    for cid in (1, 2, 3):
        core.add_client(cid, f"peer{cid}")
    assert core.update(1, "quest2ros", [HandUpdate("right", index_trigger=2.0)], 0)[0]["index_trigger"] == 1.0
    core.update(2, "quest2ros", [HandUpdate("right", button_a=True)], 0)
    assert core.owners == (1, 2)  # client 3 never sent controls
    with pytest.raises(SampleError):
        core.update(1, "quest2ros", [HandUpdate("right", linear=(0.0, math.nan, 0.0))], 0)
    with pytest.raises(SampleError):
        core.update(1, "quest2ros", [HandUpdate("right", orientation=(0.0, 0.0, 0.0, 0.0))], 0)
    # haptics only to owners: client 3 (not an owner) gets one zero, then nothing
    for cid in (1, 2, 3):
        core.add_sink(cid, RIGHT, 0)
    sends = core.set_feedback(0.5, 1.0, "right", 1000 * MS, 1000 * MS)
    assert sorted((s.client, s.amplitude) for s in sends) == [(1, 0.5), (2, 0.5)]
    assert core.poll(1499 * MS) == []                                                  # not due yet
    assert {(s.client, s.amplitude) for s in core.poll(1500 * MS)} == {(1, 0.5), (2, 0.5)}  # refresh
    assert core.poll(1999 * MS) == []
    assert {(s.client, s.amplitude) for s in core.poll(2000 * MS)} == {(1, 0.5), (2, 0.5)}  # 1 s old: still fresh
    assert {(s.client, s.amplitude) for s in core.poll(2000 * MS + 1)} == {(1, 0.0), (2, 0.0)}  # stale
    core.set_feedback(0.25, 1.0, "right", 2000 * MS, 2000 * MS)
    stops = core.stop_all()
    assert sorted((s.client, s.amplitude) for s in stops) == [(1, 0.0), (2, 0.0)]
    assert core.stop_all() == []
    core.remove_client(2)
    assert core.owners == (1,)


def test_hand_from_the_message_stops_the_previous_hand_first():
    core = make_core(QuestBridgeConfig(hand="message", require_haptics_alive=False))
    core.add_client(1, "paper")
    both = HapticSink("haptic_feedback", None, PAPER_APP)
    core.add_sink(1, both, 0)
    core.set_feedback(0.5, 1.0, "left", 0, 0)
    sends = core.set_feedback(0.25, 1.0, "right", MS, MS)
    assert [(s.hand, s.amplitude) for s in sends] == [("left", 0.0), ("right", 0.25)]


# ---- the apps' adapter ---------------------------------------------------------------------------
ROUTES = [
    ("q2r_right_hand_twist", QUEST2ROS, "twist", "right"),
    ("/q2r_left_hand_inputs", QUEST2ROS, "inputs", "left"),
    ("q2r_left_hand_haptic_feedback", QUEST2ROS, "haptic", "left"),
    ("ovr_inputs", PAPER_APP, "buttons", None),
    ("ovr_right_hand_vel", PAPER_APP, "vel", "right"),
    ("haptic_feedback", PAPER_APP, "haptic", None),
]


@pytest.mark.parametrize("topic,app,kind,hand", ROUTES)
def test_routes(topic, app, kind, hand):
    r = route(topic)
    assert (r.app, r.kind, r.hand) == (app, kind, hand)


@pytest.mark.parametrize("topic", ["q2r_middle_hand_twist", "ovr_left_hand_pos", "cmd_vel", ""])
def test_unknown_topics_are_not_routed(topic):
    assert route(topic) is None


def test_updates_and_payloads():
    r = route("ovr_inputs")
    ups = updates_from(r, ros1.OVRButtons(rh_one_a=True, lh_four_y=True, rh_st=0.5, lh_lt=0.25))
    assert [(u.hand, u.button_a, u.button_b, u.index_trigger, u.grip_trigger) for u in ups] == \
        [("right", True, False, 0.5, 0.0), ("left", False, True, 0.0, 0.25)]
    paper = HapticSend(1, HapticSink("haptic_feedback", None, PAPER_APP), 0.5, 0.75, "left")
    assert ros1.HapticFeedback.deserialize(haptic_payload(paper)) == ros1.HapticFeedback(0.75, 0.5, "left")
    q2r = HapticSend(1, RIGHT, 0.5, 0.75, "right")
    assert ros1.OVR2ROSHapticFeedback.deserialize(haptic_payload(q2r)) == ros1.OVR2ROSHapticFeedback(0.75, 0.5)
