"""Invariants of the simulated world's physics (services/sim/physics.py), no Zenoh."""
from __future__ import annotations

import math

import pytest

from t2h.services.sim import objects
from t2h.services.sim.physics import Fingers, GripModel, PhysicsParams, World, vary
from t2h.services.sim.scene import make_scene

DT = 0.01


class Rig:
    """Drives the fingers like the commander would: position, width; velocity and acceleration follow."""

    def __init__(self, name: str, scene: str = "grasp"):
        self.spec = objects.get(name)
        self.scene = make_scene(scene)
        self.world = World(self.spec, self.scene)
        start = self.scene.gripper_start(self.spec)
        self.pos = list(start.position_m)
        self.q = start.orientation_xyzw
        self.width = start.width_m
        self.vel = (0.0, 0.0, 0.0)
        self.trace = []
        self.step()

    def step(self, vel=(0.0, 0.0, 0.0), width_speed: float = 0.0, n: int = 1):
        for _ in range(n):
            acc = tuple((v1 - v0) / DT for v0, v1 in zip(self.vel, vel))
            self.vel = tuple(vel)
            self.pos = [p + v * DT for p, v in zip(self.pos, vel)]
            self.width = max(0.0, self.width + width_speed * DT)
            self.world.step(Fingers(tuple(self.pos), self.q, self.vel, acc, self.width, width_speed), DT)
            self.trace.append(self.world.status())
        return self.world.status()

    def move(self, delta, speed: float = 0.1, accel: float = 1.0):
        """Move the fingers by ``delta`` with a trapezoidal speed profile (``accel`` m/s^2)."""
        dist = math.sqrt(sum(d * d for d in delta))
        u = [d / dist for d in delta]
        done, v = 0.0, 0.0
        while done < dist - 1e-9:
            remaining = dist - done
            v = min(speed, v + accel * DT, math.sqrt(2 * accel * remaining) + accel * DT / 2)
            v = min(v, remaining / DT)
            self.step(vel=tuple(c * v for c in u))
            done += v * DT
        return self.step()

    def squeeze_to(self, force_n: float, speed: float = 0.005):
        """Close at ``speed`` until the grip force reaches ``force_n``."""
        for _ in range(2000):
            if self.world.force_n >= force_n:
                return self.world.status()
            self.step(width_speed=-speed)
        raise AssertionError(f"never reached {force_n} N")

    def set_width_for(self, force_n: float):
        """Put the fingers exactly at the width that gives ``force_n``."""
        g = GripModel(self.spec, PhysicsParams())
        self.width = self.spec.width_m - g.squeeze(force_n)
        return self.step()


def test_all_nine_objects_with_the_issue_fields():
    assert objects.NAMES == ("bottle", "cup", "aux", "box", "nut", "lime", "plum", "grape", "tomato")
    assert set(objects.OBJECTS) == set(objects.NAMES)
    for name in objects.NAMES:
        o = objects.get(name)
        assert o.name == name
        for fld in ("width_m", "stiffness_n_per_m", "mass_kg", "friction", "fragility_n"):
            assert getattr(o, fld) > 0, (name, fld)
        assert 0.005 < o.width_m < 0.08, "fits the Franka Hand"
        assert 0.1 <= o.friction <= 1.0
        # Holding its own weight takes less grip than it takes to damage it.
        assert o.weight_n / (2 * o.friction) < o.fragility_n / 5
        if name in ("aux", "grape", "tomato"):
            assert o.detach_n > 0 and o.detach_travel_m > 0 and o.attached_at_start
        else:
            assert o.detach_n == 0 and not o.attached_at_start
    with pytest.raises(ValueError):
        objects.get("banana")


@pytest.mark.parametrize("name", objects.NAMES)
def test_springs_in_series(name):
    o = objects.get(name)
    g = GripModel(o, PhysicsParams())
    prev = 0.0
    for s_mm in (0.1, 0.5, 1.0, 2.0, 4.0):
        s = s_mm / 1000
        f = g.force(s)
        assert f > prev  # more squeeze, more force
        prev = f
        assert g.squeeze(f) == pytest.approx(s, rel=1e-6)
        # The same force through the object and both gels: their compressions add up to the squeeze.
        assert g.object_compression(f) + 2 * g.gel_depth(f) == pytest.approx(s, rel=1e-6)
        assert g.object_compression(f) == pytest.approx(o.compression_m(f), rel=1e-6)
    assert g.force(0.0) == 0.0 and g.force(-0.001) == 0.0
    # Closing the hand completely cannot pass through the object: it ends squashed solid, far above
    # the Franka Hand's 70 N, where the hand stalls.
    assert g.force(o.width_m) > 70.0


def test_no_contact_until_the_fingers_reach_the_object():
    rig = Rig("plum")
    assert not rig.world.in_contact and rig.world.contacts()["left"].depth_m == 0
    rig.step(width_speed=-0.005, n=int((rig.width - rig.spec.width_m) / 0.005 / DT) - 2)
    assert not rig.world.status().held
    st = rig.squeeze_to(1.0)
    assert st.held and not st.slipping and st.grip_force_n >= 1.0
    c = rig.world.contacts()
    assert c["left"].depth_m == c["right"].depth_m == pytest.approx(rig.world.gel_depth_m)
    assert c["left"].depth_m > 0
    assert c["left"].radius_m == rig.spec.radius_m and c["left"].shape == rig.spec.shape


def test_fingers_far_from_the_object_grasp_nothing():
    w = World(objects.get("plum"), make_scene("paper"))
    for width in (0.06, 0.03, 0.0):
        w.step(Fingers((0.4, 0.0, 0.4), width_m=width), DT)
    assert not w.status().held and w.force_n == 0


@pytest.mark.parametrize("name", ["plum", "bottle", "box", "nut"])
def test_no_slip_when_the_friction_capacity_exceeds_the_load(name):
    rig = Rig(name)
    o = rig.spec
    need = o.mass_kg * (9.81 + 3.0) / (2 * o.friction)  # weight plus 3 m/s^2 of upward acceleration
    rig.set_width_for(need * 1.5)
    assert rig.world.capacity_n > o.mass_kg * (9.81 + 3.0)
    # Accelerate up at 3 m/s^2 for 0.1 s, carry at 0.3 m/s, decelerate, then sideways.
    for k in range(10):
        rig.step(vel=(0.0, 0.0, 0.03 * (k + 1)))
    rig.step(vel=(0.0, 0.0, 0.3), n=10)
    for k in range(10):
        rig.step(vel=(0.0, 0.0, 0.3 - 0.03 * (k + 1)))
    rig.step(vel=(0.1, 0.0, 0.0), n=20)
    assert not any(s.slipping for s in rig.trace)
    st = rig.world.status()
    assert st.held and st.slip_m == 0.0 and not st.dropped
    start = rig.scene.object_start(o)
    assert st.position_m[2] == pytest.approx(rig.pos[2] - rig.scene.gripper_start(o).position_m[2] + start[2], abs=1e-9)


def test_slip_when_the_load_exceeds_the_capacity_and_the_imprint_moves():
    rig = Rig("plum")
    o = rig.spec
    rig.set_width_for(0.8 * o.weight_n / (2 * o.friction))  # cannot carry its weight
    assert rig.world.status().held  # still resting on the table: nothing to carry yet
    before = rig.world.contacts()["left"].shift_m
    rig.step(vel=(0.0, 0.0, 0.02), n=5)
    st = rig.world.status()
    assert st.slipping and st.slip_m > 0
    after = rig.world.contacts()
    assert after["left"].shift_m[1] > before[1]  # the object slides towards the finger tips (down)
    assert after["right"].shift_m[1] == after["left"].shift_m[1]
    rig.step(vel=(0.0, 0.0, 0.02), n=100)
    assert any(s.dropped for s in rig.trace) and not rig.world.status().held


def test_acceleration_alone_can_make_it_slip():
    rig = Rig("bottle")
    o = rig.spec
    rig.set_width_for(1.3 * o.weight_n / (2 * o.friction))  # 30 % margin over the weight
    rig.step(vel=(0.0, 0.0, 0.02), n=20)
    assert not any(s.slipping for s in rig.trace)
    # A sideways jerk across the fingers (x: along the gel surface): 0.1 m/s within one 10 ms step
    # = 10 m/s^2, more than the margin. Along the closing axis (y) the gels push, friction is not needed.
    rig.step(vel=(0.0, 0.1, 0.02))
    assert not rig.world.status().slipping
    rig.step(vel=(0.1, 0.1, 0.02))
    assert rig.world.status().slipping


def test_damage_above_fragility_and_not_below():
    for name in ("grape", "cup", "plum"):
        o = objects.get(name)
        below = Rig(name)
        below.set_width_for(0.95 * o.fragility_n)
        below.step(n=5)
        assert not below.world.status().damaged and below.world.status().max_force_n < o.fragility_n
        above = Rig(name)
        above.set_width_for(0.95 * o.fragility_n)
        st = above.squeeze_to(1.02 * o.fragility_n, speed=0.001)
        assert st.damaged and st.max_force_n > o.fragility_n
        above.step(width_speed=0.01, n=100)  # opening does not undo the damage
        assert above.world.status().damaged and above.world.status().max_force_n > o.fragility_n


@pytest.mark.parametrize("name", ["aux", "grape", "tomato"])
def test_detach_needs_the_extra_pull(name):
    o = objects.get(name)
    pull = o.detach_n + o.weight_n
    weak = Rig(name)
    weak.set_width_for(0.8 * pull / (2 * o.friction))  # holds the weight, not the extra pull
    assert weak.world.capacity_n > o.weight_n
    weak.step(vel=(0.0, 0.0, 0.01), n=150)
    assert all(s.attached for s in weak.trace), "it never came off"
    assert any(s.slipping for s in weak.trace) and any(s.dropped for s in weak.trace)
    assert weak.world.status().position_m == weak.scene.object_start(o), "it stays on its stem / in its port"

    strong = Rig(name)
    strong.set_width_for(1.2 * pull / (2 * o.friction))
    anchor = strong.scene.object_start(o)
    lifted = None
    for _ in range(150):
        st = strong.step(vel=(0.0, 0.0, 0.01))
        if not st.attached and lifted is None:
            lifted = st.position_m[2] - anchor[2]
    assert lifted is not None, "it came off"
    assert lifted == pytest.approx(o.detach_travel_m, abs=0.0005), "after the attachment's travel"
    st = strong.world.status()
    assert st.held and not st.dropped and st.position_m[2] > anchor[2] + 0.01


def test_dropped_object_falls_to_the_table():
    rig = Rig("lime")
    o = rig.spec
    rig.set_width_for(2 * o.weight_n / (2 * o.friction))
    rig.move((0.0, 0.0, 0.1))  # lift 10 cm
    assert rig.world.status().held and rig.world.status().position_m[2] > 0.1
    assert not any(s.slipping for s in rig.trace)
    rig.set_width_for(0.3 * o.weight_n / (2 * o.friction))  # the grip goes slack: it slides out
    rig.step(n=80)
    st = rig.world.status()
    assert st.dropped and not st.held and not st.in_bowl
    zs = [s.position_m[2] for s in rig.trace]
    assert min(zs) == pytest.approx(o.height_m / 2) and st.position_m[2] == pytest.approx(o.height_m / 2)
    assert rig.world.events.landings == 1


def test_released_above_the_bowl_lands_in_it():
    for over_bowl in (True, False):
        rig = Rig("plum")
        o = rig.spec
        rig.set_width_for(3 * o.weight_n / (2 * o.friction))
        rig.move((0.0, 0.0, 0.15))  # up 15 cm, over the obstacle
        bowl = rig.scene.bowl.center_xy if over_bowl else (0.5, -0.05)
        rig.move((0.0, bowl[1] - rig.pos[1], 0.0))
        st = rig.step()
        assert not any(s.slipping for s in rig.trace)
        assert st.held and abs(st.position_m[1] - bowl[1]) < 1e-6
        rig.step(width_speed=0.01, n=60)  # open
        st = rig.world.status()
        assert not st.held and not st.dropped and rig.world.events.releases == 1
        assert st.in_bowl == over_bowl
        floor = rig.scene.bowl.floor_height_m if over_bowl else 0.0
        assert st.position_m[2] == pytest.approx(floor + o.height_m / 2)


def test_attached_object_not_gripped_stays_at_its_anchor():
    w = World(objects.get("tomato"), make_scene("paper"))
    for _ in range(20):
        w.step(Fingers((0.4, 0.0, 0.4), width_m=0.08), DT)
    st = w.status()
    assert st.attached and not st.held and st.position_m == make_scene().object_start(objects.get("tomato"))


def test_deterministic_and_seeded_variation():
    def run():
        rig = Rig("grape")
        rig.set_width_for(1.2)
        rig.step(vel=(0.0, 0.0, 0.015), n=120)
        return [(s.position_m, s.slip_m, s.grip_force_n) for s in rig.trace]
    assert run() == run()
    o = objects.get("plum")
    assert vary(o, 0.0, 3) is o
    a, b, c = vary(o, 0.1, 1), vary(o, 0.1, 1), vary(o, 0.1, 2)
    assert a == b and a != c
    for v in (a, c):
        assert math.isclose(v.width_m, o.width_m, rel_tol=0.1) and math.isclose(v.mass_kg, o.mass_kg, rel_tol=0.1)


def test_grape_scenario_gentle_grasp_slips_and_one_tightening_saves_it():
    """The paper's grape (physics only): 1.3 N holds it but cannot pull it off its stem; 1 mm more does."""
    no_pa, pa = Rig("grape"), Rig("grape")
    for rig in (no_pa, pa):
        rig.set_width_for(1.3)
    tightened = False
    for _ in range(250):
        no_pa.step(vel=(0.0, 0.0, 0.015))
        st = pa.world.status()
        if st.slipping and st.slip_m > 0.0005 and not tightened:
            tightened = True
            target = pa.width - 0.001
        if tightened and pa.width > target:
            pa.step(vel=(0.0, 0.0, 0.015), width_speed=-0.005)
        else:
            pa.step(vel=(0.0, 0.0, 0.015))
    assert any(s.dropped for s in no_pa.trace) and no_pa.world.status().attached
    assert tightened
    st = pa.world.status()
    assert st.held and not st.attached and not st.dropped and not st.damaged
    assert max(s.slip_m for s in pa.trace) < pa.spec.slip_limit_m


def test_docs_objects_table_is_in_sync():
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "world.md").read_text()
    assert objects.markdown_table() in doc, "regenerate the table in docs/world.md from objects.markdown_table()"


@pytest.mark.parametrize("mode", ["count", "knock"])
def test_touching_the_obstacle(mode):
    rig = Rig("plum")
    rig.world = World(rig.spec, rig.scene, PhysicsParams(obstacle=mode))
    rig.step()
    o = rig.spec
    rig.set_width_for(3 * o.weight_n / (2 * o.friction))
    rig.move((0.0, 0.0, 0.05))  # 5 cm up: lower than the 19 cm mustard bottle
    assert rig.world.events.obstacle_hits == 0
    rig.move((0.0, 0.2, 0.0))  # straight through it
    assert rig.world.events.obstacle_hits == 1
    st = rig.world.status()
    if mode == "count":
        assert st.held and not st.dropped
    else:
        assert st.dropped and not st.held


def test_going_over_the_obstacle_touches_nothing():
    rig = Rig("plum")
    o = rig.spec
    rig.set_width_for(3 * o.weight_n / (2 * o.friction))
    rig.move((0.0, 0.0, 0.22))  # above the bottle (19 cm) with the plum below the fingers
    rig.move((0.0, rig.scene.bowl.center_xy[1] - rig.pos[1], 0.0))
    assert rig.world.events.obstacle_hits == 0 and rig.world.status().held


def test_a_jump_of_the_fingers_is_no_shortcut_past_the_stem():
    """Fingers reported 1 cm higher at once (a gap in the robot state): a gentle grip cannot carry
    the grape past its stem's travel in one go: it slips instead of coming off."""
    rig = Rig("grape")
    rig.set_width_for(1.3)
    rig.world.resync(Fingers(tuple(rig.pos), rig.q, width_m=rig.width))
    rig.pos[2] += 0.01
    rig.world.resync(Fingers(tuple(rig.pos), rig.q, width_m=rig.width))
    st = rig.step()
    assert st.attached and (st.slipping or st.dropped)


def test_fingers_closing_during_a_gap_still_grasp():
    rig = Rig("grape")
    assert rig.width > rig.spec.width_m
    rig.width = rig.spec.width_m - 0.002  # closed onto it while the robot state was missing
    rig.world.resync(Fingers(tuple(rig.pos), rig.q, width_m=rig.width))
    assert rig.step().held


def test_off_centre_grasp_of_an_attached_object_does_not_pull_it_off():
    rig = Rig("grape")
    rig.pos[1] += 0.003  # TCP 3 mm to the side of the berry
    rig.step()
    rig.set_width_for(1.0)
    st = rig.step(n=20)
    assert st.held and st.attached and st.position_m == rig.scene.object_start(rig.spec)
