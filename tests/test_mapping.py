"""The teleoperation mapping of Section IV-B, table-driven at the paper's parameters.

w = 5, v_lin_max = 0.1 m/s, v_ang_max = 1 rad/s, deadband 0.005 m/s / 0.05 rad/s, v_g = 0.005 m/s.
"""
from __future__ import annotations

import numpy as np
import pydantic
import pytest

from t2h.schemas.messages import ControllerState, Header
from t2h.services.command.commander.mapping import MappingConfig, TeleopMapping

H = Header(seq=0, stamp_ns=0, source="test")


def cs(hand="right", lin=(0.0, 0.0, 0.0), ang=(0.0, 0.0, 0.0), a=False, b=False, index=0.0, grip=0.0,
       stick=(0.0, 0.0)) -> ControllerState:
    return ControllerState(header=H, hand=hand, linear_mps=lin, angular_radps=ang, button_a=a, button_b=b,
                           index_trigger=index, grip_trigger=grip, thumbstick=stick)


def armed(cfg: MappingConfig | None = None) -> TeleopMapping:
    """A mapping that has seen every control released once (as after the first idle sample)."""
    m = TeleopMapping(cfg)
    m.step(cs())
    m.step(cs(hand="left"))
    return m


def held(m: TeleopMapping, lin, ang=(0.0, 0.0, 0.0)):
    out = m.step(cs(lin=lin, ang=ang, a=True))
    assert out.command is not None and out.command.deadman
    return out.command


def test_paper_defaults():
    c = MappingConfig()
    assert (c.window, c.v_lin_max_mps, c.v_ang_max_radps, c.v_lin_min_mps, c.v_ang_min_radps) == (5, 0.1, 1.0, 0.005, 0.05)
    assert (c.close_speed_mps, c.open_speed_mps, c.hand, c.compat) == (0.005, 0.01, "right", "paper")


# Single samples (window of one sample = the sample): per-component clamp, then deadband.
CLAMP_DEADBAND = [
    # linear in, angular in, linear out, angular out
    ((0.5, -0.5, 0.05), (2.0, -3.0, 0.5), (0.1, -0.1, 0.05), (1.0, -1.0, 0.5)),
    ((0.1, -0.1, 0.099), (1.0, -1.0, 0.99), (0.1, -0.1, 0.099), (1.0, -1.0, 0.99)),
    ((0.004, -0.0049, 0.005), (0.049, -0.04, 0.05), (0.0, 0.0, 0.005), (0.0, 0.0, 0.05)),
    ((-0.005, 0.0051, 0.0), (-0.05, 0.051, 0.0), (-0.005, 0.0051, 0.0), (-0.05, 0.051, 0.0)),
    ((1e3, -1e3, 1e-9), (1e3, -1e3, 1e-9), (0.1, -0.1, 0.0), (1.0, -1.0, 0.0)),
]


@pytest.mark.parametrize("lin,ang,lin_out,ang_out", CLAMP_DEADBAND)
@pytest.mark.parametrize("compat", ["paper", "authors-code"])
def test_clamp_and_deadband_per_component(compat, lin, ang, lin_out, ang_out):
    cmd = held(armed(MappingConfig(compat=compat)), lin, ang)
    assert cmd.linear_mps == pytest.approx(lin_out, abs=1e-12)
    assert cmd.angular_radps == pytest.approx(ang_out, abs=1e-12)


# Sliding-window mean (w = 5) of the x component; the mean of the samples present while the window fills.
WINDOW_X = [
    (0.05, 0.05),
    (0.0, 0.025),
    (0.1, 0.05),
    (0.05, 0.05),
    (0.0, 0.04),
    (0.0, 0.03),    # (0 + 0.1 + 0.05 + 0 + 0) / 5: the first sample has left the window
    (0.0, 0.03),    # (0.1 + 0.05 + 0 + 0 + 0) / 5
    (0.0, 0.01),    # 0.05 / 5
    (0.0, 0.0),
]


def test_window_mean_of_the_last_w_samples():
    m = armed()
    for x_in, x_out in WINDOW_X:
        cmd = held(m, (x_in, 0.0, 0.0))
        assert cmd.linear_mps[0] == pytest.approx(x_out, abs=1e-12), (x_in, x_out)


@pytest.mark.parametrize("w", [1, 2, 5, 9])
def test_window_length_is_configurable_and_matches_numpy(w):
    rng = np.random.default_rng(7)
    samples = rng.uniform(-0.08, 0.08, size=(40, 3))
    m = armed(MappingConfig(window=w))
    for k, s in enumerate(samples):
        cmd = held(m, tuple(s))
        mean = samples[max(0, k - w + 1):k + 1].mean(axis=0)
        want = [0.0 if abs(v) < 0.005 else v for v in np.clip(mean, -0.1, 0.1)]
        assert cmd.linear_mps == pytest.approx(want, abs=1e-12)


# Where the two orders differ: (sequence of x samples, paper output, authors-code output) after the last sample.
ORDER = [
    ([0.3, 0.0, 0.0, 0.0, 0.0], 0.06, 0.02),            # paper clamps the mean; the authors clamp each sample
    ([0.006, 0.004, 0.004, 0.004, 0.004], 0.0, 0.0012),  # mean 0.0044 is deadbanded; per-sample deadband leaves 0.006/5
    ([0.004] * 5, 0.0, 0.0),
    ([0.05] * 5, 0.05, 0.05),
]


@pytest.mark.parametrize("seq,paper,authors", ORDER)
def test_paper_and_authors_filter_orders(seq, paper, authors):
    for compat, want in (("paper", paper), ("authors-code", authors)):
        m = armed(MappingConfig(compat=compat))
        for x in seq:
            cmd = held(m, (x, 0.0, 0.0))
        assert cmd.linear_mps[0] == pytest.approx(want, abs=1e-12), compat


def test_deadman_release_sends_one_zero_twist_and_clears_the_window():
    m = armed()
    for _ in range(5):
        held(m, (0.08, 0.0, 0.0), (0.0, 0.0, 0.8))
    out = m.step(cs(lin=(0.08, 0.0, 0.0), ang=(0.0, 0.0, 0.8), a=False))
    assert out.command.linear_mps == (0.0, 0.0, 0.0) and out.command.angular_radps == (0.0, 0.0, 0.0)
    assert not out.command.deadman and out.events == ("deadman_released",)
    again = m.step(cs(lin=(0.08, 0.0, 0.0), a=False))
    assert again.events == () and again.command.linear_mps == (0.0, 0.0, 0.0)  # released: zero, no new event
    # Pressed again: the old samples are gone, the first output is the new sample alone.
    cmd = held(m, (0.02, 0.0, 0.0))
    assert cmd.linear_mps == pytest.approx((0.02, 0.0, 0.0))


def test_twist_is_zero_without_the_deadman():
    m = armed()
    out = m.step(cs(lin=(0.08, 0.05, -0.05), ang=(0.5, 0.5, 0.5), a=False))
    assert out.command.linear_mps == (0.0, 0.0, 0.0) and not out.command.deadman


def test_a_held_at_start_must_be_released_first():
    m = TeleopMapping()
    out = m.step(cs(lin=(0.05, 0.0, 0.0), a=True))
    assert not out.command.deadman and out.command.linear_mps == (0.0, 0.0, 0.0)
    m.step(cs(a=False))
    assert held(m, (0.05, 0.0, 0.0)).linear_mps == pytest.approx((0.05, 0.0, 0.0))
    # With the safety rule off, a held A acts at once.
    m2 = TeleopMapping(MappingConfig(require_release_on_start=False))
    assert held(m2, (0.05, 0.0, 0.0)).linear_mps == pytest.approx((0.05, 0.0, 0.0))


def test_reset_requires_held_controls_to_be_pressed_again():
    m = armed()
    held(m, (0.05, 0.0, 0.0))
    m.step(cs(a=True, index=1.0))
    m.reset(require_release=True)
    out = m.step(cs(lin=(0.05, 0.0, 0.0), a=True, index=1.0))
    assert not out.command.deadman and out.command.gripper == "stop"
    m.step(cs())
    out = m.step(cs(lin=(0.05, 0.0, 0.0), a=True, index=1.0))
    assert out.command.deadman and out.command.gripper == "close"


# Gripper: (index, grip) per sample -> (intent, speed, changed). Threshold 0.5, hysteresis 0.05.
GRIPPER = [
    ((0.0, 0.0), ("none", 0.0, False)),
    ((0.49, 0.0), ("none", 0.0, False)),
    ((0.5, 0.0), ("close", 0.005, True)),     # back trigger: close at v_g
    ((0.9, 0.0), ("close", 0.005, False)),    # held: no new command (edge-triggered)
    ((0.46, 0.0), ("close", 0.005, False)),   # hysteresis: still pressed
    ((0.44, 0.0), ("stop", 0.0, True)),       # released: stop at the current width
    ((0.0, 0.0), ("stop", 0.0, False)),
    ((0.0, 0.7), ("open", 0.01, True)),       # side trigger: open
    ((0.0, 0.0), ("stop", 0.0, True)),
    ((0.8, 0.8), ("open", 0.01, True)),       # both: open wins
    ((0.8, 0.0), ("close", 0.005, True)),
    ((0.0, 0.0), ("stop", 0.0, True)),
]


def test_gripper_triggers_edge_table():
    m = armed()
    for (index, grip), (intent, speed, changed) in GRIPPER:
        c = m.step(cs(index=index, grip=grip)).command
        assert (c.gripper, c.gripper_speed_mps, c.gripper_changed) == (intent, speed, changed), (index, grip)


def test_gripper_speeds_are_config_values():
    m = armed(MappingConfig(close_speed_mps=0.002, open_speed_mps=0.05, trigger_threshold=0.8, trigger_hysteresis=0.1))
    assert m.step(cs(index=0.75)).command.gripper == "none"
    c = m.step(cs(index=0.85)).command
    assert (c.gripper, c.gripper_speed_mps) == ("close", 0.002)
    assert m.step(cs(index=0.0, grip=0.9)).command.gripper_speed_mps == 0.05


def test_b_press_edge_requests_one_calibration():
    m = armed()
    seq = [False, True, True, True, False, True]
    events = [m.step(cs(b=b)).events for b in seq]
    assert events == [(), ("calibrate",), (), (), (), ("calibrate",)]


def test_b_with_a_held_does_not_calibrate_unless_configured():
    m = armed()
    assert "calibrate" not in m.step(cs(a=True, b=True)).events  # A+B re-aligns the Quest2ROS frame
    m2 = armed(MappingConfig(calibrate_while_deadman=True))
    assert "calibrate" in m2.step(cs(a=True, b=True)).events


def test_b_on_the_other_hand_does_not_calibrate():
    m = armed()
    assert m.step(cs(hand="left", b=True)).events == ()


@pytest.mark.parametrize("binding,sample", [
    ("left.button_a", cs(hand="left", a=True)),
    ("left.button_b", cs(hand="left", b=True)),
    ("right.thumbstick_up", cs(stick=(0.0, 0.9))),
    ("right.thumbstick_left", cs(stick=(-0.9, 0.0))),
    ("left.index_trigger", cs(hand="left", index=0.9)),
])
def test_autonomy_toggle_on_the_configured_press_edge(binding, sample):
    m = armed(MappingConfig(autonomy_toggle=binding))
    out = m.step(sample)
    assert "toggle_autonomy" in out.events
    assert "toggle_autonomy" not in m.step(sample).events  # held: no second toggle
    assert (out.command is None) == (sample.hand == "left")  # the other hand never drives the robot


def test_autonomy_toggle_none_and_left_hand_drives_when_configured():
    m = armed(MappingConfig(autonomy_toggle="none", hand="left"))
    assert m.step(cs(hand="left", a=True, stick=(0.0, 1.0))).events == ()
    assert m.step(cs(hand="right", a=True)).command is None
    assert held_left(m).deadman


def held_left(m):
    return m.step(cs(hand="left", a=True, lin=(0.05, 0.0, 0.0))).command


@pytest.mark.parametrize("bad", [
    {"autonomy_toggle": "left.button_c"},
    {"autonomy_toggle": "middle.button_a"},
    {"v_lin_min_mps": 0.2},
    {"window": 0},
    {"trigger_hysteresis": 0.6, "trigger_threshold": 0.5},
    {"close_speed_mps": 0.5},
])
def test_bad_config_is_rejected(bad):
    with pytest.raises(pydantic.ValidationError):
        MappingConfig(**bad)
