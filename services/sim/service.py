"""``t2h world``: the simulated object between the fingers.

Follows the commander's :class:`~schemas.messages.RobotState` (end-effector pose and twist,
gripper width and speed), advances :class:`services.sim.physics.World` at ``rate_hz`` on the shared
clock and publishes, every cycle:

- one :class:`~schemas.messages.SimContact` per sensor on ``t2h/<robot>/sim/contact/<sensor>``
  (depth = the gel's indentation from the grip force, radius and shape of the object, shift = the
  object's position on the gel, which moves when it slips): this drives the sensor service's
  ``sim`` driver;
- the :class:`~schemas.messages.ObjectState` on ``t2h/<robot>/sim/object`` (position, held,
  slipping, dropped, attached, damaged, in_bowl, grip force, max force, slip); the commander's
  kinematic backend reads its grip force (grasp flag, force limit).

The fingers' acceleration is estimated from consecutive robot states (twist change over stamp
change). Between robot states the pose is extrapolated with the reported velocities (at most
``max_extrapolation_ms``).

Safe behaviour on stale robot state (older than ``robot_max_age_ms``, or none yet): the physics is
not advanced (no new events: no slip, no drop, no damage), the last contact and object state are
published as they are, and the health message carries the flag ``robot_state:stale`` (or
``robot_state:missing`` before the first one).
"""
from __future__ import annotations

import math
from typing import ClassVar, Literal

from pydantic import Field, field_validator

from t2h.schemas import keys
from t2h.schemas.messages import ObjectState, RobotState, SimContact
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.config import Frozen, ServiceSettings
from t2h.services.runtime.service import Service

from . import objects
from .physics import Fingers, PhysicsParams, World, vary
from .scene import SCENE_NAMES, make_scene


class WorldConfig(Frozen):
    """Table ``[world]``."""

    object: objects.ObjectName = Field("plum", description="object between the fingers: " + ", ".join(objects.NAMES))
    scene: Literal["paper", "grasp"] = Field(
        "paper", description="'paper' = Section V set-up; 'grasp' = same, gripper expected to start around the object")
    seed: int = Field(0, ge=0, description="seed of the object's variation (same seed, same object)")
    variation: float = Field(
        0.0, ge=0.0, le=0.3, description="relative spread of width, stiffness, mass, friction (0 = nominal) [-]")
    rate_hz: float = Field(100.0, gt=0, le=1000, description="physics and publication rate [Hz]")
    sensors: list[str] = Field(default_factory=lambda: ["left", "right"],
                               description="sim sensors fed: the first is the left finger, the second the right")
    robot_max_age_ms: float = Field(
        200.0, gt=0, description="robot state older than this is stale: physics frozen [ms] (20 states at 100 Hz)")
    max_extrapolation_ms: float = Field(
        100.0, ge=0, description="extrapolate the fingers with the reported twist at most this long [ms]")
    max_accel_mps2: float = Field(50.0, gt=0, description="clamp of the estimated finger acceleration [m/s^2]")
    table_z_m: float = Field(0.0, description="height of the table top in the robot base frame [m]")
    gel_k_n: float = Field(4.0, gt=0, description="gel force at 1 mm indentation by a 10 mm sphere [N]")
    substep_ms: float = Field(0.5, gt=0, le=5, description="physics integration sub-step [ms]")
    obstacle: Literal["count", "knock", "off"] = Field(
        "count", description="touching the mustard bottle: 'count' (health counter and flag), 'knock' (a held "
        "object is knocked out of the fingers), 'off'")

    @field_validator("sensors")
    @classmethod
    def _sensors(cls, v: list[str]) -> list[str]:
        if len(v) != 2 or len(set(v)) != 2:
            raise ValueError("sensors must be two distinct ids (left finger, right finger)")
        return [keys.check_id(s, "sensor id") for s in v]


class WorldSettings(ServiceSettings):
    section: ClassVar[str] = "world"
    world: WorldConfig = Field(default_factory=WorldConfig)


def build_world(cfg: WorldConfig) -> World:
    """The physics world a config describes (also used by the experiment and the tests)."""
    if cfg.scene not in SCENE_NAMES:
        raise ValueError(f"unknown scene {cfg.scene!r}")
    spec = vary(objects.get(cfg.object), cfg.variation, cfg.seed)
    params = PhysicsParams(gel_k_n=cfg.gel_k_n, substep_s=cfg.substep_ms / 1000.0, obstacle=cfg.obstacle)
    return World(spec, make_scene(cfg.scene, cfg.table_z_m), params)


class WorldService(Service):
    name = "world"

    def setup(self) -> None:
        cfg = self.cfg = self.settings.world
        self.world = build_world(cfg)
        self.robot_in = self.subscribe(keys.robot_state(self.robot), RobotState, keys.STATE,
                                       cfg.robot_max_age_ms / 1000.0)
        self.out_contact = {s: self.publisher(keys.sim_contact(self.robot, s), keys.STATE) for s in cfg.sensors}
        self.out_object = self.publisher(keys.sim_object(self.robot), keys.STATE)
        self._prev: RobotState | None = None
        self._accel = (0.0, 0.0, 0.0)
        self._last_seq: tuple[str, int] | None = None
        self.stale_cycles = 0
        self.steps = 0
        self.log.info("world: %s in scene %s (seed %d, variation %.2f), object at %s", cfg.object, cfg.scene,
                      cfg.seed, cfg.variation, tuple(round(c, 3) for c in self.world.pos))

    # ---- robot state -> fingers ---------------------------------------------------------------
    def _update_accel(self, msg: RobotState) -> None:
        seq = (msg.header.source, msg.header.seq)
        if seq == self._last_seq:
            return
        self._last_seq = seq
        prev, self._prev = self._prev, msg
        if prev is None or prev.header.source != msg.header.source:
            self._accel = (0.0, 0.0, 0.0)
            return
        dt = (msg.header.stamp_ns - prev.header.stamp_ns) / 1e9
        if not 0.0 < dt <= 0.1:
            self._accel = (0.0, 0.0, 0.0)
            return
        a = tuple((v1 - v0) / dt for v0, v1 in zip(prev.linear_mps, msg.linear_mps))
        n = math.sqrt(sum(c * c for c in a))
        lim = self.cfg.max_accel_mps2
        self._accel = tuple(c * lim / n for c in a) if n > lim else a  # type: ignore[assignment]

    def fingers(self, msg: RobotState, age_s: float) -> Fingers:
        h = min(max(age_s, 0.0), self.cfg.max_extrapolation_ms / 1000.0)
        pos = tuple(p + v * h for p, v in zip(msg.position_m, msg.linear_mps))
        width = min(max(msg.gripper_width_m + msg.gripper_speed_mps * h, 0.0), 0.2)
        return Fingers(position_m=pos, orientation_xyzw=msg.orientation_xyzw, linear_mps=msg.linear_mps,  # type: ignore[arg-type]
                       accel_mps2=self._accel, width_m=width, width_speed_mps=msg.gripper_speed_mps)

    # ---- outputs ------------------------------------------------------------------------------
    def publish(self) -> None:
        w = self.world
        st = w.status()
        contacts = w.contacts()
        for side, (sid, out) in zip(("left", "right"), self.out_contact.items()):
            c = contacts[side]
            out.put(SimContact(header=out.header(), sensor_id=sid, depth_m=min(max(c.depth_m, 0.0), 0.01),
                               radius_m=c.radius_m, shape=c.shape, shift_m=c.shift_m, object_id=w.spec.name))
        self.out_object.put(ObjectState(
            header=self.out_object.header(), object_id=w.spec.name, position_m=st.position_m, held=st.held,
            slipping=st.slipping, dropped=st.dropped, attached=st.attached, damaged=st.damaged, in_bowl=st.in_bowl,
            grip_force_n=st.grip_force_n, max_force_n=st.max_force_n, slip_m=st.slip_m))

    def cycle(self, dt_s: float) -> bool:
        """One cycle: step the physics if the robot state is fresh; publish. True if stepped."""
        rec = self.robot_in.fresh()
        stepped = False
        if rec is None:
            self.stale_cycles += 1
            self.flags = ["robot_state:missing" if self.robot_in.last is None else "robot_state:stale"]
        else:
            self._update_accel(rec.msg)
            fingers = self.fingers(rec.msg, self.clock.age_s(rec.recv_wall))
            if any(f.startswith("robot_state:") for f in self.flags):  # back from a gap: the jump is no motion
                self.world.resync(fingers)
            self.world.step(fingers, dt_s)
            self.steps += 1
            stepped = True
            self.flags = ["obstacle:touching"] if self.world.hitting_obstacle else []
        self.publish()
        return stepped

    def loop(self) -> None:
        tick = self.ticker(self.cfg.rate_hz)
        max_dt = 5.0 / self.cfg.rate_hz
        last = self.clock.monotonic()
        self.publish()
        while not tick.wait():
            now = self.clock.monotonic()
            dt, last = min(now - last, max_dt), now
            self.cycle(dt)

    def health_extra(self):
        e = self.world.events
        c = {"steps": self.steps, "stale_cycles": self.stale_cycles, "grasps": e.grasps, "slip_onsets": e.slip_onsets,
             "drops": e.drops, "releases": e.releases, "detached": e.detached, "damage": e.damage,
             "obstacle_hits": e.obstacle_hits}
        return c, {}


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h world", "Simulated object between the fingers: follows the robot state, drives the sim "
                       "sensors.", WorldSettings, WorldService, "world", argv)
