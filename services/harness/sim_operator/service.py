"""``t2h sim-operator``: a simulated person holding the Quest controller, as a process.

Reads what a real operator has (the haptic feedback, the robot state, the object's position: see
:mod:`.logic`), steps the :class:`~.logic.OperatorBrain` at ``rate_hz`` on the shared clock and
publishes the same :class:`~schemas.messages.ControllerState` stream as the Quest bridge
(``t2h/<robot>/operator/<hand>/controller``). At the end it writes the run's summary
(``result_path``) for the experiment.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, HapticFeedback, ObjectState, RobotState
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.service import Service

from .config import SimOperatorSettings
from .logic import Controls, DeadmanRearm, Observation, OperatorBrain, TcpHistory, get_profile

#: Controller states of "hands off" sent after the task, so the release is seen.
LET_GO_SAMPLES = 5


class SimOperatorService(Service):
    name = "sim-operator"

    def setup(self) -> None:
        cfg = self.cfg = self.settings.sim_operator
        self.brain = OperatorBrain(get_profile(cfg.profile), cfg.object, seed=cfg.seed, calibrate=cfg.calibrate,
                                   calibration_wait_s=cfg.calibration_wait_s, max_duration_s=cfg.max_duration_s)
        age = cfg.input_max_age_ms / 1000.0
        self.fb_in = self.subscribe(keys.haptic_feedback(self.robot), HapticFeedback, keys.FEEDBACK, age)
        self.robot_in = self.subscribe(keys.robot_state(self.robot), RobotState, keys.STATE, age)
        self.obj_in = self.subscribe(keys.sim_object(self.robot), ObjectState, keys.STATE, age)
        self.out = self.publisher(keys.controller_state(self.robot, cfg.hand), keys.CONTROL)
        self.tcp_hist = TcpHistory()
        self.rearm = DeadmanRearm()
        self.log.info("operator %s (%s), object %s, seed %d: traits %s", cfg.profile,
                      self.brain.profile.description, cfg.object, cfg.seed, self.brain.traits)

    def observe(self, t: float) -> Observation:
        fb, rb, ob = self.fb_in.fresh(), self.robot_in.fresh(), self.obj_in.fresh()
        if rb is not None:
            self.tcp_hist.add(rb.msg.header.stamp_ns, rb.msg.position_m)
        return Observation(
            t=t,
            tcp_m=rb.msg.position_m if rb else None,
            gripper_width_m=rb.msg.gripper_width_m if rb else None,
            robot_mode=rb.msg.mode if rb else None,
            # A vibration the operator can feel; a stale / uncalibrated stream vibrates at 0.
            f=fb.msg.amplitude if fb else None,
            object_m=ob.msg.position_m if ob else None,
            tcp_at_object_m=self.tcp_hist.at(ob.msg.header.stamp_ns) if ob else None,
            controls_seen=rb is not None and rb.msg.last_command_age_ms is not None,
        )

    def publish(self, c: Controls) -> None:
        self.out.put(ControllerState(header=self.out.header(), hand=self.cfg.hand, linear_mps=c.linear_mps,
                                     button_a=c.button_a, button_b=c.button_b, index_trigger=c.index_trigger,
                                     grip_trigger=c.grip_trigger, app="sim_operator"))

    def loop(self) -> None:
        tick = self.ticker(self.cfg.rate_hz)
        t0 = self.clock.monotonic()
        last = t0
        phase = None
        while not tick.wait():
            now = self.clock.monotonic()
            dt, last = now - last, now
            obs = self.observe(now - t0)
            c = self.rearm.filter(self.brain.step(obs, dt), obs.t, obs.robot_mode)
            self.publish(c)
            if self.brain.phase != phase:
                phase = self.brain.phase
                ev = self.brain.events[-1] if self.brain.events else None
                self.log.info("t=%6.2f s  %s %s", obs.t, phase, ev.detail if ev else "")
            if self.brain.finished and self.cfg.exit_when_done:
                for _ in range(LET_GO_SAMPLES):  # let go of everything, visibly
                    self.publish(Controls())
                    if tick.wait():
                        break
                break

    def teardown(self) -> None:
        if self.cfg.result_path:
            path = Path(self.cfg.result_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(self.brain.summary(), indent=1) + "\n")

    def health_extra(self):
        return {"regrips": self.brain.regrips, "attempts": self.brain.attempts}, {}


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h sim-operator", "A simulated operator (Section V experiment) publishing "
                       "controller state from the haptic feedback and the visible robot/object motion.",
                       SimOperatorSettings, SimOperatorService, "sim_operator", argv)


if __name__ == "__main__":
    sys.exit(main())
