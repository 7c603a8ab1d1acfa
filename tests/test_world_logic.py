"""The world service's per-cycle rules (t2h.services.sim.logic) and the press script's profile, without Zenoh.

Made-up robot states and ages stand in for the stream: acceleration from twist changes, the
fingers extrapolated with the twist, the physics frozen and flagged without a fresh state, the
resync after a gap, and what is published from the world's status.
"""
from __future__ import annotations

import pytest

from t2h.schemas.messages import Header, RobotState
from t2h.services.sim import objects
from t2h.services.sim.config import WorldConfig
from t2h.services.sim.logic import WorldStepper, build_world
from t2h.services.sim.physics import GripModel, PhysicsParams
from t2h.services.sim.press.config import PressConfig
from t2h.services.sim.press.logic import depth_at
from t2h.services.sim.scene import make_scene

DT = 0.01


def state(seq: int, t_s: float, pos=(0.4, 0.0, 0.4), vel=(0.0, 0.0, 0.0), width=0.08, wspeed=0.0, source="c",
          q=(0.0, 0.0, 0.0, 1.0)) -> RobotState:
    return RobotState(header=Header(seq=seq, stamp_ns=int(t_s * 1e9), source=source), backend="kinematic",
                      position_m=pos, orientation_xyzw=q, linear_mps=vel, gripper_width_m=width,
                      gripper_speed_mps=wspeed)


def grasp_stepper(name: str = "grape") -> tuple[WorldStepper, object, float]:
    """A stepper in the grasp scene with the fingers closed onto the object (0.8 N)."""
    cfg = WorldConfig(object=name, scene="grasp")
    s = WorldStepper(cfg)
    spec = s.world.spec
    start = make_scene("grasp").gripper_start(spec)
    width = spec.width_m - GripModel(spec, PhysicsParams()).squeeze(0.8)
    for k in range(20):
        s.cycle(state(k, k * DT, start.position_m, q=start.orientation_xyzw, width=start.width_m), 0.0, DT, True)
    for k in range(20, 40):
        s.cycle(state(k, k * DT, start.position_m, q=start.orientation_xyzw, width=width), 0.0, DT, True)
    return s, start, width


@pytest.mark.parametrize("dv, dt_ms, source, expect", [
    (0.1, 10, "c", 10.0),      # 0.1 m/s more in 10 ms
    (0.01, 20, "c", 0.5),
    (1.0, 10, "c", 50.0),      # 100 m/s^2 clamped to max_accel_mps2
    (0.1, 10, "other", 0.0),   # another source: no estimate across sources
    (0.1, 0, "c", 0.0),        # same stamp: no estimate
    (0.1, 150, "c", 0.0),      # a gap beyond 100 ms: no estimate
])
def test_acceleration_from_twist_changes(dv, dt_ms, source, expect):
    s = WorldStepper(WorldConfig(max_accel_mps2=50.0))
    s.update_accel(state(0, 1.0, vel=(0.0, 0.0, 0.0)))
    s.update_accel(state(1, 1.0 + dt_ms / 1000, vel=(0.0, 0.0, dv), source=source))
    assert s.accel[2] == pytest.approx(expect, rel=1e-9)
    assert s.accel[0] == s.accel[1] == 0.0


def test_a_repeated_state_is_not_a_second_estimate():
    s = WorldStepper(WorldConfig())
    s.update_accel(state(0, 1.0))
    later = state(1, 1.01, vel=(0.0, 0.1, 0.0))
    s.update_accel(later)
    assert s.accel[1] == pytest.approx(10.0)
    s.update_accel(later)  # the same sample seen again (no new state this cycle)
    assert s.accel[1] == pytest.approx(10.0)
    s.update_accel(state(2, 1.02, vel=(0.0, 0.1, 0.0)))
    assert s.accel == (0.0, 0.0, 0.0)  # constant twist


@pytest.mark.parametrize("age_ms, expect_dz_m, expect_width_m", [
    (0, 0.0, 0.05),
    (50, 0.005, 0.0495),
    (100, 0.01, 0.049),
    (400, 0.01, 0.049),  # extrapolated at most max_extrapolation_ms (100 ms)
    (-20, 0.0, 0.05),    # a negative age is none
])
def test_fingers_are_extrapolated_with_the_twist(age_ms, expect_dz_m, expect_width_m):
    s = WorldStepper(WorldConfig(max_extrapolation_ms=100.0))
    f = s.fingers(state(0, 1.0, vel=(0.0, 0.0, 0.1), width=0.05, wspeed=-0.01), age_ms / 1000)
    assert f.position_m[2] == pytest.approx(0.4 + expect_dz_m)
    assert f.width_m == pytest.approx(expect_width_m)
    assert f.linear_mps == (0.0, 0.0, 0.1) and f.width_speed_mps == -0.01
    closing = s.fingers(state(0, 1.0, width=0.0005, wspeed=-0.05), 0.1)
    assert closing.width_m == 0.0  # never below closed


def test_no_fresh_robot_state_freezes_the_world_and_says_why():
    s = WorldStepper(WorldConfig(object="plum"))
    before = s.world.status()
    assert not s.cycle(None, 0.0, DT, ever_seen=False)
    assert s.flags == ["robot_state:missing"] and s.stale_cycles == 1 and s.steps == 0
    s, start, _ = grasp_stepper("grape")
    held, events = s.world.status(), s.counters()
    assert held.held and held.attached
    for k in range(50):
        assert not s.cycle(None, 0.0, DT, ever_seen=True)
    assert s.flags == ["robot_state:stale"] and s.stale_cycles == 50
    assert s.world.status() == held and s.counters()["steps"] == events["steps"]
    assert before.position_m == make_scene("paper").object_start(objects.get("plum"))


def test_back_from_a_gap_the_fingers_are_taken_where_they_are():
    # The hand moved 2 cm up during the gap while holding the plum: without a resync that jump would
    # be a 2 m/s motion in one cycle (the plum thrown up at that speed); with it, the plum is simply
    # where the fingers are now, at rest in them.
    runs = {}
    for resync in (True, False):
        s, start, width = grasp_stepper("plum")
        for _ in range(5):
            s.cycle(None, 0.0, DT, ever_seen=True)
        if not resync:
            s.flags = []  # as if there had been no gap
        moved = (start.position_m[0], start.position_m[1], start.position_m[2] + 0.02)
        assert s.cycle(state(100, 2.0, moved, q=start.orientation_xyzw, width=width), 0.0, DT, True)
        assert s.flags == []
        runs[resync] = (s.world.status(), s.world.vel)
    st, vel = runs[True]
    assert st.held and not st.dropped and not st.slipping
    assert st.position_m[2] == pytest.approx(make_scene("grasp").object_start(objects.get("plum"))[2] + 0.02, abs=1e-3)
    assert max(abs(v) for v in vel) < 1e-9
    assert runs[False][1][2] == pytest.approx(2.0, rel=0.01)  # what the resync prevents


def test_what_is_published_comes_from_the_world():
    s, _, _ = grasp_stepper("plum")
    sensors = ["l", "r"]
    msgs = s.contacts(sensors, lambda sid: Header(seq=0, stamp_ns=1, source=sid))
    st = s.world.status()
    assert [m.sensor_id for m in msgs] == sensors and [m.header.source for m in msgs] == sensors
    left, right = msgs
    assert left.depth_m == right.depth_m == pytest.approx(s.world.gel_depth_m) and left.depth_m > 0
    assert left.shift_m[0] == -right.shift_m[0] and left.shift_m[1] == right.shift_m[1]  # mirrored across
    assert left.object_id == "plum" and left.radius_m == s.world.spec.radius_m
    o = s.object_state(Header(seq=3, stamp_ns=2, source="w"))
    assert (o.held, o.grip_force_n, o.position_m) == (st.held, st.grip_force_n, st.position_m)
    assert s.counters()["grasps"] == 1 and s.counters()["steps"] == 40


def test_build_world_varies_the_object_by_seed():
    a = build_world(WorldConfig(object="lime", seed=1, variation=0.1)).spec
    b = build_world(WorldConfig(object="lime", seed=1, variation=0.1)).spec
    c = build_world(WorldConfig(object="lime", seed=2, variation=0.1)).spec
    assert a == b and a != c
    assert build_world(WorldConfig(object="lime")).spec == objects.get("lime")


PRESS = PressConfig(start_delay_s=1.0, ramp_s=2.0, hold_s=3.0, rest_s=1.0, cycles=2, depth_mm=0.8)


@pytest.mark.parametrize("t, depth_mm", [
    (0.0, 0.0), (0.99, 0.0),        # rest before the first press
    (2.0, 0.4), (3.0, 0.8),         # ramp in, full depth
    (5.9, 0.8), (7.0, 0.4),         # hold, ramp out
    (8.5, 0.0),                     # rest
    (10.0, 0.4), (11.0, 0.8),       # the second cycle
    (17.0, None), (20.0, None),     # every cycle over
])
def test_press_depth_profile(t, depth_mm):
    d = depth_at(PRESS, t)
    assert d == (None if depth_mm is None else pytest.approx(depth_mm / 1000))


def test_press_depth_steps_cycle_through_the_list():
    cfg = PressConfig(start_delay_s=0.0, ramp_s=1.0, hold_s=1.0, rest_s=1.0, cycles=4, depth_steps_mm=[0.3, 1.2])
    assert [round(depth_at(cfg, 1.5 + 4 * i) * 1000, 6) for i in range(4)] == [0.3, 1.2, 0.3, 1.2]
