"""``t2h commander``: the robot side of teleoperation (Section IV-B) with its safety rules.

Inputs: the operator's :class:`ControllerState` (the configured hand drives the robot; the hand
of the autonomy-toggle button is read for that button only), the autonomy's
:class:`GraspTighten` requests, :class:`EStop` requests (subscriber and queryable), and, with the
kinematic backend, the simulated world's :class:`ObjectState` (grip force on the object).

Every control cycle (``control_rate_hz``, on the shared clock) this module takes what arrived and
hands it to the pure control cycle (:mod:`.logic`: the mapping, the watchdog, the arbiter, the
E-stop latch, the world's grip force), applies the decision to the backend (:mod:`.backends`) and
publishes. Nothing is decided here: this is the Zenoh wiring.

Outputs: :class:`RobotState` at ``state_rate_hz`` (>= 100 Hz) and the command actually applied
(:class:`OperatorCommand`) on ``robot/command``; on the operator's button edges a
:class:`CalibrationRequest` (B) and an ``AutonomyEnable(action="toggle")``.

Safe meanings: no fresh controller state for ``watchdog_timeout_ms`` -> zero twist, gripper holds
(mode ``watchdog``); E-stop latched -> zero twist, gripper stopped (mode ``estop``) until an
explicit reset; SIGTERM -> arm stopped, gripper stopped, a last state with mode ``stopped``.

``t2h commander estop [--reset]`` (:mod:`.estop`) engages (or resets) the E-stop of a running commander.
"""
from __future__ import annotations

import math
import sys
import time

import zenoh

from t2h.schemas import keys
from t2h.schemas.messages import (
    AutonomyEnable,
    CalibrationRequest,
    ControllerState,
    EStop,
    GraspTighten,
    ObjectState,
    OperatorCommand,
    RobotState,
)
from t2h.schemas.types import ZERO3
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.service import Service

from .backends import Backend, BackendState, make_backend
from .config import CommanderConfig, CommanderSettings
from .logic import CommanderCore, apply, integration_step_s, measured_of, publish_every


def _unit(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    n = math.sqrt(sum(c * c for c in q))
    if not n > 0 or not math.isfinite(n):
        return (0.0, 0.0, 0.0, 1.0)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


class CommanderService(Service):
    name = "commander"

    def __init__(self, settings: CommanderSettings, session: zenoh.Session | None = None,
                 backend: Backend | None = None):
        super().__init__(settings, session)
        self._backend_override = backend
        self.backend: Backend | None = None

    def sim_ns(self, wall_monotonic: float | None = None) -> int:
        """The core's time base (:meth:`Clock.monotonic_ns`)."""
        return self.clock.monotonic_ns(wall_monotonic)

    # ---- setup ------------------------------------------------------------------------------
    def setup(self) -> None:
        cfg: CommanderConfig = self.settings.commander
        self.cfg = cfg
        backend = self._backend_override or make_backend(cfg.backend, cfg.backend_config)
        if backend.real_time and self.clock.speed != 1.0:
            raise ValueError(f"the {backend.name} backend drives real time hardware: clock.speed must be 1")
        self.core = CommanderCore(cfg, follow_world=cfg.follow_world and backend.follows_world)
        robot = self.robot
        # Controller samples are all kept (FIFO, not just the newest): the mapping's window and button
        # edges need every sample, and several can arrive within one control cycle.
        self.ctl = {h: self.subscribe(keys.controller_state(robot, h), ControllerState, keys.CONTROL_FIFO)
                    for h in self.core.hands}
        self.tighten_in = self.subscribe(keys.grasp_tighten(robot), GraspTighten, keys.REQUEST)
        self.estop_requests = self.requests(keys.estop(robot), EStop)
        self.object_in = None
        if self.core.follow_world:
            self.object_in = self.subscribe(keys.sim_object(robot), ObjectState, keys.STATE)
        self.out_state = self.publisher(keys.robot_state(robot), keys.STATE)
        self.out_command = self.publisher(keys.robot_command(robot), keys.STATE) if cfg.publish_command else None
        self.out_calibrate = self.publisher(keys.calibrate(robot), keys.REQUEST)
        self.out_autonomy = self.publisher(keys.autonomy_enable(robot), keys.REQUEST)
        self.lat = self.latency_window("controller_to_command")

        self.backend = backend
        self.backend.connect()  # BackendError (a RuntimeError) -> clear message, exit code 2
        self.measured: BackendState = self.backend.read()
        self.stats = {"state_out": 0, "calibrations_requested": 0, "autonomy_toggles": 0, "estop_queries": 0}

    # ---- one control cycle ------------------------------------------------------------------
    def cycle(self, dt_s: float) -> None:
        core = self.core
        self._handle_estop()
        self._read_operator()
        tightens = [rec.msg for rec in self.tighten_in.take()]
        if self.object_in is not None:
            for rec in self.object_in.take():
                core.world(rec.msg.grip_force_n, self.sim_ns(rec.recv_wall))

        m = self.measured
        c = core.cycle(self.sim_ns(), measured_of(m), tightens)
        for ev in c.decision.events:
            if ev == "watchdog_tripped":
                self.log.warning("watchdog: no controller state for %.0f ms, arm stopped",
                                 self.cfg.safety.watchdog_timeout_ms)
            elif ev == "watchdog_cleared":
                self.log.info("controller state is fresh again")
            elif ev in ("grasp_started", "grasp_ended"):
                self.log.info("%s (grasp_id %d, width %.1f mm)", ev, core.arbiter.grasp_id, m.gripper_width_m * 1000)
        a = c.decision.gripper_action
        if a is not None:
            self.log.debug("gripper %s %.4f m at %.4f m/s (%s)", a.kind, a.width_m, a.speed_mps, a.reason)
        self.measured = apply(c, self.backend, dt_s)

    def _read_operator(self) -> None:
        """Hand every new controller sample to the core (oldest first); act on the mapping's events."""
        for hand, inp in self.ctl.items():
            for rec in inp.take():
                res = self.core.controller(hand, rec.msg, self.sim_ns(rec.recv_wall), self.clock.now_ns())
                if res.source_change is not None:
                    (p_src, p_app, p_ses), (n_src, n_app, n_ses) = res.source_change
                    self.log.warning("%s controller now from %s/%s#%d (was %s/%s#%d): press the deadman again",
                                     hand, n_src, n_app, n_ses, p_src, p_app, p_ses)
                for ev in res.events:
                    self._on_event(ev)
                if res.command:
                    self.lat.add(max(0.0, (self.clock.now_ns() - rec.msg.header.stamp_ns) / 1e6 / self.clock.speed))

    def _on_event(self, ev: str) -> None:
        if ev == "calibrate":
            self.out_calibrate.put(CalibrationRequest(header=self.out_calibrate.header(), reason="operator: B button"))
            self.stats["calibrations_requested"] += 1
            self.log.info("B pressed: tactile calibration requested")
        elif ev == "toggle_autonomy":
            self.out_autonomy.put(AutonomyEnable(header=self.out_autonomy.header(), action="toggle"))
            self.stats["autonomy_toggles"] += 1
            self.log.info("%s pressed: autonomy toggle requested", self.cfg.mapping.autonomy_toggle)

    def _handle_estop(self) -> None:
        for req in self.estop_requests.take():
            if req.is_query:
                self.stats["estop_queries"] += 1
            msg = req.msg
            if msg is not None and self.core.estop(msg.engage, msg.reason or msg.header.source):
                if msg.engage:
                    self.backend.halt()
                self.log.warning("E-stop %s (%s)", "engaged" if msg.engage else "reset", msg.reason or msg.header.source)
            if req.is_query:  # an empty query asks for the state; either way: the state after the request
                req.reply(self.state_message())

    # ---- outputs ----------------------------------------------------------------------------
    def state_message(self, mode: str | None = None) -> RobotState:
        m, core = self.measured, self.core
        a = core.arbiter
        age_ns = core.received_age_ns(self.sim_ns())
        return RobotState(
            header=self.out_state.header(),
            backend=self.backend.name if self.backend else "none",
            position_m=m.position_m,
            orientation_xyzw=_unit(m.orientation_xyzw),
            linear_mps=m.linear_mps,
            angular_radps=m.angular_radps,
            gripper_width_m=min(max(m.gripper_width_m, 0.0), 0.2),
            gripper_speed_mps=m.gripper_speed_mps,
            grasped=a.grasped,
            grasp_id=a.grasp_id,
            mode=mode or core.mode_now(),
            estop=a.estop,
            autonomy_allowed=a.autonomy_allowed,
            last_command_age_ms=None if age_ns is None else age_ns / 1e6,
            workspace_limited=core.decision.workspace_limited,
            message=(m.error or core.message)[:200],
        )

    def publish(self, mode: str | None = None) -> None:
        self.out_state.put(self.state_message(mode))
        self.stats["state_out"] += 1
        if self.out_command is not None:
            self.out_command.put(OperatorCommand(header=self.out_command.header(),
                                                 **self.core.command_fields(stopped=mode == "stopped")))

    def health_extra(self):
        c = dict(self.stats)
        c.update(self.core.counters())
        if self.backend is not None:
            c.update(self.backend.counters())
        return c, {}

    # ---- loop -------------------------------------------------------------------------------
    def loop(self) -> None:
        cfg = self.cfg
        tick = self.ticker(cfg.control_rate_hz)
        every = publish_every(cfg.control_rate_hz, cfg.state_rate_hz)
        last = self.clock.monotonic()
        n = 0
        self.publish()
        try:
            while not tick.wait():
                now = self.clock.monotonic()
                dt, last = integration_step_s(now - last, cfg.control_rate_hz), now
                self.cycle(dt)
                n += 1
                if n % every == 0:
                    self.publish()
                    self.flags = self.core.flags(self.measured.error)
        finally:
            self.shutdown_motion()

    def shutdown_motion(self) -> None:
        """Stop the arm and the gripper and publish the final state (mode ``stopped``)."""
        b = self.backend
        if b is None:
            return
        try:
            b.halt()
            self.core.stopped()
            deadline = time.monotonic() + self.cfg.stop_timeout_s
            dt = 1.0 / self.cfg.control_rate_hz
            while True:
                b.command_twist(ZERO3, ZERO3)
                b.step(dt)
                self.measured = b.read()
                speed = max(abs(v) for v in self.measured.linear_mps + self.measured.angular_radps)
                if speed < 1e-3 or time.monotonic() > deadline:
                    break
                self.clock.sleep(dt)
            self.publish("stopped")
            self.log.info("arm stopped at %s (speed %.4f)", tuple(round(p, 4) for p in self.measured.position_m), speed)
        except Exception:
            self.log.exception("stopping the robot failed")

    def teardown(self) -> None:
        if self.backend is not None:
            self.backend.close()


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "estop":
        from .estop import main as estop_main

        return estop_main(argv[1:])
    return run_service("t2h commander", "Robot commander: teleop mapping, arbitration, safety, backends "
                       "(`t2h commander estop [--reset]` to latch/reset the E-stop).",
                       CommanderSettings, CommanderService, "commander", argv)


if __name__ == "__main__":
    sys.exit(main())
