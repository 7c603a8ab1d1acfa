"""``t2h world`` over real Zenoh: robot state in, SimContact and ObjectState out; stale robot state."""
from __future__ import annotations

import signal
import threading
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import Header, Health, ObjectState, RobotState, SimContact
from t2h.services.sim import objects
from t2h.services.sim.config import WorldSettings
from t2h.services.sim.physics import GripModel, PhysicsParams
from t2h.services.sim.scene import make_scene
from t2h.services.sim.service import WorldService

from .util import Collector, Proc, wait_stamped, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
ROBOT = "panda"


class FakeCommander:
    """Publishes RobotState at 100 Hz like the commander; ``move``/``width`` change it, ``pause`` stops it."""

    def __init__(self, session, position, orientation, width):
        self.pub = session.declare_publisher(keys.robot_state(ROBOT), **keys.STATE.publisher_kwargs())
        self.pos = list(position)
        self.q = orientation
        self.width = width
        self.vel = (0.0, 0.0, 0.0)
        self.wspeed = 0.0
        self.running = threading.Event()
        self.running.set()
        self.seq = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def set(self, vel=None, wspeed=None):
        with self._lock:
            if vel is not None:
                self.vel = vel
            if wspeed is not None:
                self.wspeed = wspeed

    def _run(self):
        last = time.monotonic()
        while not self._stop.wait(0.01):
            now = time.monotonic()
            dt, last = now - last, now
            if not self.running.is_set():
                continue  # paused: the robot neither moves nor reports
            with self._lock:
                self.pos = [p + v * dt for p, v in zip(self.pos, self.vel)]
                self.width = max(0.0, self.width + self.wspeed * dt)
                msg = RobotState(header=Header(seq=self.seq, stamp_ns=time.time_ns(), source="fake_commander"),
                                 backend="kinematic", position_m=tuple(self.pos), orientation_xyzw=self.q,
                                 linear_mps=self.vel, gripper_width_m=self.width, gripper_speed_mps=self.wspeed)
            self.seq += 1
            self.pub.put(msg.encode())

    def close(self):
        self._stop.set()
        self._t.join(2)
        self.pub.undeclare()


def test_world_process_follows_the_robot_and_drives_the_sim_gels(router, zsession, tmp_path):
    spec = objects.get("plum")
    start = make_scene("grasp").gripper_start(spec)
    contact = {s: Collector(zsession, keys.sim_contact(ROBOT, s), SimContact) for s in ("left", "right")}
    obj = Collector(zsession, keys.sim_object(ROBOT), ObjectState)
    health = Collector(zsession, keys.health(ROBOT, "world", "world"), Health)
    world = Proc(["world", "--set", f'zenoh.connect=["{router}"]', "--set", "world.object=plum",
                  "--set", "world.scene=grasp", "--set", "health_rate_hz=5"], log_path=tmp_path / "world.log")
    fake = None
    try:
        # Before any robot state: the object at rest, nothing on the gels, flagged.
        wait_until(lambda: obj.last() is not None and health.last() is not None, timeout=90, what="world up")
        st = obj.last()
        assert st.object_id == "plum" and not st.held and st.grip_force_n == 0
        assert st.position_m == pytest.approx(make_scene("grasp").object_start(spec))
        assert contact["left"].last().depth_m == 0 and contact["left"].last().object_id == "plum"
        assert "robot_state:missing" in health.last().flags and health.last().state == "degraded"

        fake = FakeCommander(zsession, start.position_m, start.orientation_xyzw, start.width_m)
        wait_until(lambda: not health.last().flags, timeout=10, what="flag cleared on robot state")
        assert not obj.last().held  # still open around it
        g = GripModel(spec, PhysicsParams())
        with fake._lock:  # the fingers close onto it, to the width of a 0.35 N grip
            fake.width = spec.width_m - g.squeeze(0.35)
        st = wait_until(lambda: (m := obj.last()).grip_force_n == pytest.approx(0.35, rel=1e-3) and m, timeout=10,
                        what="a 0.35 N grip")
        assert st.held and not st.slipping and not st.damaged
        for s in ("left", "right"):
            c = contact[s].last()
            assert c.sensor_id == s and c.radius_m == spec.radius_m and c.shape == spec.shape
            assert c.depth_m == pytest.approx(g.gel_depth(st.grip_force_n), rel=0.05) and c.depth_m > 0
        # This grip is below what its weight needs (0.59 N): lifting makes it slide in the fingers,
        # the imprint moves on the gels, and it drops.
        assert st.grip_force_n < spec.weight_n / (2 * spec.friction)
        shift0 = contact["left"].last().shift_m
        t = time.monotonic()
        fake.set(vel=(0.0, 0.0, 0.02))
        wait_until(lambda: any(m.slipping for m in obj.since(t)), timeout=5, what="slipping")
        wait_until(lambda: any(c.shift_m[1] > shift0[1] + 0.0005 for c in contact["left"].since(t)), timeout=5,
                   what="the imprint moving on the gel")
        wait_until(lambda: obj.last().dropped, timeout=5, what="drop")
        fake.set(vel=(0.0, 0.0, 0.0))
        wait_until(lambda: obj.last().position_m[2] == pytest.approx(spec.height_m / 2), timeout=5, what="fell")
        assert contact["left"].last().depth_m == 0 and not obj.last().held
        assert world.alive()
    finally:
        if fake is not None:
            fake.close()
        rc = world.stop(signal.SIGINT)
        for c in (*contact.values(), obj, health):
            c.close()
    assert rc == 0, world.output()
    assert "world stopped" in world.output()


def test_stale_robot_state_freezes_the_world(make_settings, zsession):
    """No fresh robot state: the contact is held as it is, no new events, flagged; resumes afterwards."""
    spec = objects.get("grape")
    start = make_scene("grasp").gripper_start(spec)
    svc = WorldService(make_settings(WorldSettings, "world.object=grape", "world.scene=grasp",
                                     "world.robot_max_age_ms=100")).start()
    contact = Collector(zsession, keys.sim_contact(ROBOT, "left"), SimContact)
    obj = Collector(zsession, keys.sim_object(ROBOT), ObjectState)
    fake = FakeCommander(zsession, start.position_m, start.orientation_xyzw, start.width_m)
    try:
        fake.set(wspeed=-0.005)
        wait_until(lambda: obj.last() is not None and obj.last().grip_force_n > 1.0, timeout=10, what="grasp")
        fake.set(wspeed=0.0)
        wait_stamped(obj, 0.2, what="the grasp settled (0.2 s of world states)")
        held = obj.last()
        depth = contact.last().depth_m
        assert held.held and held.attached and depth > 0
        # The commander goes silent.
        fake.running.clear()
        wait_until(lambda: "robot_state:stale" in svc.flags, timeout=5, what="stale flag")
        # Everything the world stamps from now on comes from stale cycles: half a second of it, by
        # the world's own stamps.
        t_ns = time.time_ns()
        steps = svc.stepper.steps
        frozen = wait_stamped(obj, 0.5, since_ns=t_ns, what="0.5 s of world states while stale")
        assert len(frozen) >= 5, "the world keeps publishing while stale"
        assert all(m.position_m == held.position_m and m.held and not m.slipping and not m.dropped
                   and m.grip_force_n == held.grip_force_n and m.attached for m in frozen)
        frozen_contact = [c for c in contact.msgs() if c.header.stamp_ns >= t_ns]
        assert frozen_contact and all(c.depth_m == depth for c in frozen_contact), "contact held as it is"
        assert svc.stepper.steps == steps and svc.stepper.stale_cycles > 0
        assert "robot_state:stale" in svc.health_message().flags
        # The stream comes back (stopped again): the flag clears and the physics resumes without a jump.
        fake.set(vel=(0.0, 0.0, 0.0))
        fake.running.set()
        wait_until(lambda: not svc.flags, timeout=5, what="fresh again")
        wait_stamped(obj, 0.2, what="0.2 s of world states after the gap")
        st = obj.last()
        assert st.held and not st.dropped and svc.stepper.steps > steps
        assert st.position_m[2] == pytest.approx(fake.pos[2], abs=0.002)
    finally:
        fake.close()
        contact.close(), obj.close()
        svc.stop()
    assert svc.error is None


def test_acceleration_is_estimated_from_twist_changes(make_settings, zsession):
    svc = WorldService(make_settings(WorldSettings, "world.object=plum", "world.max_accel_mps2=50")).start()
    pub = zsession.declare_publisher(keys.robot_state(ROBOT))
    try:
        t0 = time.time_ns()
        for i, (vz, dt_ms) in enumerate(((0.0, 0), (0.1, 10), (0.1, 20), (0.1, 30))):
            pub.put(RobotState(header=Header(seq=i, stamp_ns=t0 + dt_ms * 1_000_000, source="c"), backend="kinematic",
                               position_m=(0.4, 0.0, 0.4), linear_mps=(0.0, 0.0, vz), gripper_width_m=0.08).encode())
            if i == 1:
                wait_until(lambda: svc.stepper.accel[2] > 0, timeout=5, what="acceleration")
                assert svc.stepper.accel[2] == pytest.approx(10.0, rel=1e-3)  # 0.1 m/s in 10 ms
            time.sleep(0.05)
        wait_until(lambda: svc.stepper.accel == (0.0, 0.0, 0.0), timeout=5, what="constant twist: no acceleration")
    finally:
        pub.undeclare()
        svc.stop()
