"""The world service's rules, one cycle at a time, without Zenoh or a clock.

:mod:`.physics` is the model of the object and the fingers (it knows nothing of messages or of
time passing between them); this module is what ``t2h world`` does with it each cycle, so that
its rules can be tested on made-up robot states and ages:

- the fingers are the newest robot state, extrapolated with its twist for the state's age (at most
  ``max_extrapolation_ms``); their acceleration is the twist change between consecutive states of
  one source over their stamp change, clamped to ``max_accel_mps2`` (0 after a source change, a
  repeat, or a stamp gap outside (0, 100 ms]);
- no fresh robot state: the physics is not advanced (no new events), and the flag says why
  (``robot_state:missing`` before the first one, ``robot_state:stale`` after); back from such a gap
  the fingers are taken where they are without motion (:meth:`.physics.World.resync`);
- what is published: one :class:`~schemas.messages.SimContact` per sensor (left finger first) and
  the :class:`~schemas.messages.ObjectState`, from the world's status.
"""
from __future__ import annotations

import math
from typing import Callable

from t2h.schemas.messages import Header, ObjectState, RobotState, SimContact
from t2h.schemas.types import Vec3

from . import objects
from .config import WorldConfig
from .physics import Fingers, PhysicsParams, World, vary
from .scene import SCENE_NAMES, make_scene

#: Consecutive robot states further apart than this (stamps) give no acceleration estimate [s].
MAX_ACCEL_STAMP_GAP_S = 0.1
#: The deepest imprint a SimContact carries (the message's bound) [m].
MAX_CONTACT_DEPTH_M = 0.01


def build_world(cfg: WorldConfig) -> World:
    """The physics world a config describes: the object (varied by ``seed``) in its scene."""
    if cfg.scene not in SCENE_NAMES:
        raise ValueError(f"unknown scene {cfg.scene!r}")
    spec = vary(objects.get(cfg.object), cfg.variation, cfg.seed)
    params = PhysicsParams(gel_k_n=cfg.gel_k_n, substep_s=cfg.substep_ms / 1000.0, obstacle=cfg.obstacle)
    return World(spec, make_scene(cfg.scene, cfg.table_z_m), params)


class WorldStepper:
    """One world and the robot-state stream that moves it (see the module docstring)."""

    def __init__(self, cfg: WorldConfig, world: World | None = None):
        self.cfg = cfg
        self.world = world if world is not None else build_world(cfg)
        self.accel: Vec3 = (0.0, 0.0, 0.0)
        self.flags: list[str] = []
        self.steps = 0
        self.stale_cycles = 0
        self._prev: RobotState | None = None
        self._last_seq: tuple[str, int] | None = None

    # ---- robot state -> fingers -----------------------------------------------------------------
    def update_accel(self, msg: RobotState) -> None:
        """Estimate the fingers' acceleration from this state and the previous one (a repeat is ignored)."""
        seq = (msg.header.source, msg.header.seq)
        if seq == self._last_seq:
            return
        self._last_seq = seq
        prev, self._prev = self._prev, msg
        if prev is None or prev.header.source != msg.header.source:
            self.accel = (0.0, 0.0, 0.0)
            return
        dt = (msg.header.stamp_ns - prev.header.stamp_ns) / 1e9
        if not 0.0 < dt <= MAX_ACCEL_STAMP_GAP_S:
            self.accel = (0.0, 0.0, 0.0)
            return
        a = tuple((v1 - v0) / dt for v0, v1 in zip(prev.linear_mps, msg.linear_mps))
        n = math.sqrt(sum(c * c for c in a))
        lim = self.cfg.max_accel_mps2
        self.accel = tuple(c * lim / n for c in a) if n > lim else a  # type: ignore[assignment]

    def fingers(self, msg: RobotState, age_s: float) -> Fingers:
        """The gripper ``age_s`` (simulated s) after ``msg`` was received: extrapolated with its twist."""
        h = min(max(age_s, 0.0), self.cfg.max_extrapolation_ms / 1000.0)
        pos = tuple(p + v * h for p, v in zip(msg.position_m, msg.linear_mps))
        width = min(max(msg.gripper_width_m + msg.gripper_speed_mps * h, 0.0), 0.2)
        return Fingers(position_m=pos, orientation_xyzw=msg.orientation_xyzw, linear_mps=msg.linear_mps,  # type: ignore[arg-type]
                       accel_mps2=self.accel, width_m=width, width_speed_mps=msg.gripper_speed_mps)

    # ---- one cycle ------------------------------------------------------------------------------
    def cycle(self, fresh: RobotState | None, age_s: float, dt_s: float, ever_seen: bool) -> bool:
        """Advance ``dt_s`` (simulated s) with the fresh robot state (None: none fresh; ``ever_seen``:
        whether one ever arrived) received ``age_s`` ago. True if the physics was stepped."""
        if fresh is None:
            self.stale_cycles += 1
            self.flags = ["robot_state:stale" if ever_seen else "robot_state:missing"]
            return False
        self.update_accel(fresh)
        fingers = self.fingers(fresh, age_s)
        if any(f.startswith("robot_state:") for f in self.flags):  # back from a gap: the jump is no motion
            self.world.resync(fingers)
        self.world.step(fingers, dt_s)
        self.steps += 1
        self.flags = ["obstacle:touching"] if self.world.hitting_obstacle else []
        return True

    # ---- outputs --------------------------------------------------------------------------------
    def contacts(self, sensors: list[str], header: Callable[[str], Header]) -> list[SimContact]:
        """One SimContact per sensor: the first is the left finger, the second the right one."""
        w = self.world
        per_side = w.contacts()
        out = []
        for side, sid in zip(("left", "right"), sensors):
            c = per_side[side]
            out.append(SimContact(header=header(sid), sensor_id=sid,
                                  depth_m=min(max(c.depth_m, 0.0), MAX_CONTACT_DEPTH_M), radius_m=c.radius_m,
                                  shape=c.shape, shift_m=c.shift_m, object_id=w.spec.name))
        return out

    def object_state(self, header: Header) -> ObjectState:
        w = self.world
        st = w.status()
        return ObjectState(header=header, object_id=w.spec.name, position_m=st.position_m, held=st.held,
                           slipping=st.slipping, dropped=st.dropped, attached=st.attached, damaged=st.damaged,
                           in_bowl=st.in_bowl, grip_force_n=st.grip_force_n, max_force_n=st.max_force_n,
                           slip_m=st.slip_m)

    def counters(self) -> dict[str, int]:
        """Health counters: cycles and the world's events since the start."""
        e = self.world.events
        return {"steps": self.steps, "stale_cycles": self.stale_cycles, "grasps": e.grasps,
                "slip_onsets": e.slip_onsets, "drops": e.drops, "releases": e.releases, "detached": e.detached,
                "damage": e.damage, "obstacle_hits": e.obstacle_hits}
