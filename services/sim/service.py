"""``t2h world``: the simulated object between the fingers, as a process (the Zenoh wiring).

Follows the commander's :class:`~schemas.messages.RobotState` (end-effector pose and twist,
gripper width and speed), advances the physics (:mod:`.physics`, by the rules of :mod:`.logic`)
at ``rate_hz`` on the shared clock and publishes, every cycle:

- one :class:`~schemas.messages.SimContact` per sensor on ``t2h/<robot>/sim/contact/<sensor>``
  (depth = the gel's indentation from the grip force, radius and shape of the object, shift = the
  object's position on the gel, which moves when it slips): this drives the sensor service's
  ``sim`` driver;
- the :class:`~schemas.messages.ObjectState` on ``t2h/<robot>/sim/object`` (position, held,
  slipping, dropped, attached, damaged, in_bowl, grip force, max force, slip); the commander's
  kinematic backend reads its grip force (grasp flag, force limit).

Safe behaviour on stale robot state (older than ``robot_max_age_ms``, or none yet): the physics is
not advanced (no new events: no slip, no drop, no damage), the last contact and object state are
published as they are, and the health message carries the flag ``robot_state:stale`` (or
``robot_state:missing`` before the first one).
"""
from __future__ import annotations

from t2h.schemas import keys
from t2h.schemas.messages import RobotState
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.service import Service

from .config import WorldSettings
from .logic import WorldStepper


class WorldService(Service):
    name = "world"

    def setup(self) -> None:
        cfg = self.cfg = self.settings.world
        self.stepper = WorldStepper(cfg)
        self.world = self.stepper.world
        self.robot_in = self.subscribe(keys.robot_state(self.robot), RobotState, keys.STATE,
                                       cfg.robot_max_age_ms / 1000.0)
        self.out_contact = {s: self.publisher(keys.sim_contact(self.robot, s), keys.STATE) for s in cfg.sensors}
        self.out_object = self.publisher(keys.sim_object(self.robot), keys.STATE)
        self.log.info("world: %s in scene %s (seed %d, variation %.2f), object at %s", cfg.object, cfg.scene,
                      cfg.seed, cfg.variation, tuple(round(c, 3) for c in self.world.pos))

    def publish(self) -> None:
        for msg in self.stepper.contacts(self.cfg.sensors, lambda sid: self.out_contact[sid].header()):
            self.out_contact[msg.sensor_id].put(msg)
        self.out_object.put(self.stepper.object_state(self.out_object.header()))

    def cycle(self, dt_s: float) -> bool:
        """One cycle: step the physics if the robot state is fresh; publish. True if stepped."""
        rec = self.robot_in.fresh()
        age = self.clock.age_s(rec.recv_wall) if rec is not None else 0.0
        stepped = self.stepper.cycle(rec.msg if rec is not None else None, age, dt_s,
                                     ever_seen=self.robot_in.last is not None)
        self.flags = list(self.stepper.flags)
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
        return self.stepper.counters(), {}


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h world", "Simulated object between the fingers: follows the robot state, drives the sim "
                       "sensors.", WorldSettings, WorldService, "world", argv)
