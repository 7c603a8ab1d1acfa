"""``t2h commander``: the robot side of teleoperation (Section IV-B) with its safety rules.

Inputs: the operator's :class:`ControllerState` (the configured hand drives the robot; the hand
of the autonomy-toggle button is read for that button only), the autonomy's
:class:`GraspTighten` requests, :class:`EStop` requests (subscriber and queryable), and, with the
kinematic backend, the simulated world's :class:`ObjectState` (grip force on the object).

Every control cycle (``control_rate_hz``, on the shared clock): new controller samples go through
the mapping (:mod:`.mapping`), the arbiter (:mod:`.arbitration`) decides what is applied (deadman,
watchdog, limits, workspace box, E-stop, operator vs autonomy on the gripper), the backend gets it.

Outputs: :class:`RobotState` at ``state_rate_hz`` (>= 100 Hz) and the command actually applied
(:class:`OperatorCommand`) on ``robot/command``; on the operator's button edges a
:class:`CalibrationRequest` (B) and an ``AutonomyEnable(action="toggle")``.

Safe meanings: no fresh controller state for ``watchdog_timeout_ms`` -> zero twist, gripper holds
(mode ``watchdog``); E-stop latched -> zero twist, gripper stopped (mode ``estop``) until an
explicit reset; SIGTERM -> arm stopped, gripper stopped, a last state with mode ``stopped``.

``t2h commander estop [--reset]`` engages (or resets) the E-stop of a running commander.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import ClassVar, Literal

import zenoh
from pydantic import Field, model_validator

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
from t2h.services.runtime.cli import ask, parse_settings, run_service, settings_parser, setup_logging, tool_header
from t2h.services.runtime.config import Frozen, ServiceSettings
from t2h.services.runtime.service import Service

from .arbitration import Arbiter, Decision, GripperAction, GripperConfig, Measured, SafetyConfig
from .backends import Backend, BackendState, FrankyConfig, KinematicConfig, make_backend
from .mapping import MappingConfig, TeleopCommand, TeleopMapping


class CommanderConfig(Frozen):
    """Table ``[commander]``."""

    backend: Literal["kinematic", "franky"] = Field("kinematic", description="robot backend")
    control_rate_hz: float = Field(200.0, gt=0, le=1000, description="control cycle rate [Hz]")
    state_rate_hz: float = Field(100.0, gt=0, le=1000, description="robot state publication rate [Hz] (>= 100)")
    follow_world: bool = Field(True, description="kinematic backend: read the simulated world's grip force")
    object_max_age_ms: float = Field(200.0, gt=0, description="world object state older than this is ignored [ms]")
    object_lost_ms: float = Field(2000.0, gt=0, description="no world object state for this long: the world is gone, "
                                  "the grasp flag falls back to the fingers; shorter gaps keep the last grip force [ms]")
    publish_command: bool = Field(True, description="publish the applied command on robot/command")
    stop_timeout_s: float = Field(2.0, gt=0, le=30, description="on shutdown, wait this long for the arm to rest [s]")
    mapping: MappingConfig = Field(default_factory=MappingConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    gripper: GripperConfig = Field(default_factory=GripperConfig)
    kinematic: KinematicConfig = Field(default_factory=KinematicConfig)
    franky: FrankyConfig = Field(default_factory=FrankyConfig)

    @model_validator(mode="after")
    def _rates(self) -> "CommanderConfig":
        if self.state_rate_hz > self.control_rate_hz:
            raise ValueError("state_rate_hz cannot exceed control_rate_hz (state is published from the control cycle)")
        return self


class CommanderSettings(ServiceSettings):
    section: ClassVar[str] = "commander"
    commander: CommanderConfig = Field(default_factory=CommanderConfig)


#: Controller samples are all kept (not just the newest): the mapping's window and button edges
#: need every sample, and several can arrive within one control cycle.

_ZERO = (0.0, 0.0, 0.0)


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

    # ---- setup ------------------------------------------------------------------------------
    def setup(self) -> None:
        cfg: CommanderConfig = self.settings.commander
        self.cfg = cfg
        if cfg.backend == "franky" and self.clock.speed != 1.0:
            raise ValueError("the franky backend drives real time hardware: clock.speed must be 1")
        robot = self.robot
        self.watchdog_s = cfg.safety.watchdog_timeout_ms / 1000.0
        self.mapping = TeleopMapping(cfg.mapping)
        self.arbiter = Arbiter(cfg.safety, cfg.gripper, control_period_s=1.0 / cfg.control_rate_hz)
        hands = {cfg.mapping.hand}
        if cfg.mapping.toggle_binding is not None:
            hands.add(cfg.mapping.toggle_binding[0])
        self.ctl = {h: self.subscribe(keys.controller_state(robot, h), ControllerState, keys.CONTROL_FIFO, self.watchdog_s)
                    for h in sorted(hands)}
        self.tighten_in = self.subscribe(keys.grasp_tighten(robot), GraspTighten, keys.REQUEST)
        self.estop_requests = self.requests(keys.estop(robot), EStop)
        self.object_in = None
        if cfg.backend == "kinematic" and cfg.follow_world:
            self.object_in = self.subscribe(keys.sim_object(robot), ObjectState, keys.STATE, cfg.object_max_age_ms / 1000.0)
        self.out_state = self.publisher(keys.robot_state(robot), keys.STATE)
        self.out_command = self.publisher(keys.robot_command(robot), keys.STATE) if cfg.publish_command else None
        self.out_calibrate = self.publisher(keys.calibrate(robot), keys.REQUEST)
        self.out_autonomy = self.publisher(keys.autonomy_enable(robot), keys.REQUEST)
        self.lat = self.latency_window("controller_to_command")

        self.backend = self._backend_override or make_backend(cfg.backend, cfg)
        self.backend.connect()  # BackendError (a RuntimeError) -> clear message, exit code 2
        self.measured: BackendState = self.backend.read()
        self.decision = Decision()
        self.mode = "idle"
        self.message = ""
        self.stats = {"state_out": 0, "calibrations_requested": 0, "autonomy_toggles": 0, "estop_queries": 0,
                      "source_changes": 0, "old_samples_dropped": 0}
        self._accepted_wall: dict[str, float] = {}  # hand -> time.monotonic() of the last accepted sample
        self._sources: dict[str, tuple] = {}  # hand -> (header.source, app, session) of the last sample
        if cfg.safety.estop_on_start:
            self.message = "E-stop latched at start (estop_on_start): reset it to move"

    # ---- one control cycle ------------------------------------------------------------------
    def cycle(self, dt_s: float) -> None:
        self._handle_estop()
        command = self._read_operator()
        ctl = self.ctl[self.cfg.mapping.hand]
        age = ctl.age_s()
        if self.cfg.safety.max_command_stamp_age_ms > 0:  # the watchdog counts only accepted samples
            acc = self._accepted_wall.get(self.cfg.mapping.hand)
            age = None if acc is None else self.clock.age_s(acc)
        fresh = age is not None and age <= self.watchdog_s
        tightens = [rec.msg for rec in self.tighten_in.take()]
        if self.object_in is not None:
            rec = self.object_in.fresh()
            age_obj = self.object_in.age_s()
            if rec is not None:
                self.backend.observe_object(rec.msg.grip_force_n)
            elif age_obj is None or age_obj > self.cfg.object_lost_ms / 1000.0:
                self.backend.observe_object(None)  # no world (any more): fingers alone decide the grasp flag
            # else: the world is late (a loaded machine, a network hiccup): keep its last grip force, so a
            # short gap does not end the grasp and start a new grasp id (which resets the autonomy).

        m = self.measured
        d = self.arbiter.step(command, fresh, Measured(m.position_m, m.gripper_width_m, m.grasped, m.error), tightens)
        if "watchdog_tripped" in d.events:
            self.mapping.reset(require_release=self.cfg.safety.rearm_after_watchdog)
            self.log.warning("watchdog: no controller state for %.0f ms, arm stopped", self.cfg.safety.watchdog_timeout_ms)
        elif "watchdog_cleared" in d.events:
            self.log.info("controller state is fresh again")
        for ev in d.events:
            if ev in ("grasp_started", "grasp_ended"):
                self.log.info("%s (grasp_id %d, width %.1f mm)", ev, self.arbiter.grasp_id, m.gripper_width_m * 1000)

        b = self.backend
        b.command_twist(d.linear_mps, d.angular_radps)
        if d.gripper_action is not None:
            self._apply_gripper(d.gripper_action)
        b.step(dt_s)
        self.measured = b.read()
        self.decision = d
        self.mode = d.mode
        if self.arbiter.last_message:
            self.message = self.arbiter.last_message

    def _apply_gripper(self, a: GripperAction) -> None:
        if a.kind == "stop":
            self.backend.gripper_stop()
        else:
            self.backend.gripper_move(a.width_m, a.speed_mps)
        self.log.debug("gripper %s %.4f m at %.4f m/s (%s)", a.kind, a.width_m, a.speed_mps, a.reason)

    def _read_operator(self) -> TeleopCommand | None:
        """Feed every new controller sample to the mapping; return the merged command of this cycle."""
        command: TeleopCommand | None = None
        changed = False
        for hand, inp in self.ctl.items():
            for rec in inp.take():
                max_stamp_ms = self.cfg.safety.max_command_stamp_age_ms
                if max_stamp_ms > 0:
                    stamp_age_ms = (self.clock.now_ns() - rec.msg.header.stamp_ns) / 1e6
                    if stamp_age_ms > max_stamp_ms:
                        self.stats["old_samples_dropped"] += 1
                        continue
                self._accepted_wall[hand] = rec.recv_wall
                ident = (rec.msg.header.source, rec.msg.app, rec.msg.session)
                prev = self._sources.get(hand)
                self._sources[hand] = ident
                if prev is not None and prev != ident:
                    # Another app (or a reconnected one) took over this hand: whatever it holds must be
                    # pressed again before it moves the robot, as after a watchdog stop.
                    self.mapping.reset(require_release=True)
                    self.stats["source_changes"] += 1
                    self.log.warning("%s controller now from %s/%s#%d (was %s/%s#%d): press the deadman again",
                                     hand, ident[0], ident[1], ident[2], prev[0], prev[1], prev[2])
                out = self.mapping.step(rec.msg)
                for ev in out.events:
                    self._on_event(ev)
                if out.command is not None:
                    command = out.command
                    changed = changed or out.command.gripper_changed
                    self.lat.add(max(0.0, (self.clock.now_ns() - rec.msg.header.stamp_ns) / 1e6 / self.clock.speed))
        if command is not None and changed != command.gripper_changed:
            # A press and a release inside one cycle still count as a change (the net intent is sent).
            command = dataclasses.replace(command, gripper_changed=changed)
        return command

    def _on_event(self, ev: str) -> None:
        if ev == "calibrate":
            self.out_calibrate.put(CalibrationRequest(header=self.out_calibrate.header(), reason="operator: B button"))
            self.stats["calibrations_requested"] += 1
            self.log.info("B pressed: tactile calibration requested")
        elif ev == "toggle_autonomy":
            self.out_autonomy.put(AutonomyEnable(header=self.out_autonomy.header(), action="toggle"))
            self.stats["autonomy_toggles"] += 1
            self.log.info("%s pressed: autonomy toggle requested", self.cfg.mapping.autonomy_toggle)

    def _apply_estop(self, msg: EStop) -> None:
        if msg.engage:
            if self.arbiter.engage_estop(msg.reason or msg.header.source):
                self.backend.halt()
                self.log.warning("E-stop engaged (%s)", msg.reason or msg.header.source)
        elif self.arbiter.reset_estop():
            # Held controls must be released first: a reset must not start a motion by itself.
            self.mapping.reset(require_release=True)
            self.log.warning("E-stop reset (%s)", msg.reason or msg.header.source)

    def _handle_estop(self) -> None:
        for req in self.estop_requests.take():
            if req.is_query:
                self.stats["estop_queries"] += 1
            if req.msg is not None:
                self._apply_estop(req.msg)
            if req.is_query:  # an empty query asks for the state; either way: the state after the request
                req.reply(self.state_message())

    # ---- outputs ----------------------------------------------------------------------------
    def state_message(self, mode: str | None = None) -> RobotState:
        m, a = self.measured, self.arbiter
        age = self.ctl[self.cfg.mapping.hand].age_s()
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
            mode=mode or self._current_mode(),
            estop=a.estop,
            autonomy_allowed=a.autonomy_allowed,
            last_command_age_ms=None if age is None else age * 1000.0,
            workspace_limited=self.decision.workspace_limited,
            message=(m.error or self.message)[:200],
        )

    def _current_mode(self) -> str:
        # An E-stop request answered between two cycles (the queryable) must already show in the mode.
        if self.arbiter.estop:
            return "estop"
        if self.mode == "estop":
            return "idle"
        return self.mode

    def publish(self, mode: str | None = None) -> None:
        self.out_state.put(self.state_message(mode))
        self.stats["state_out"] += 1
        if self.out_command is not None:
            d = self.decision
            stopped = mode == "stopped"
            self.out_command.put(OperatorCommand(
                header=self.out_command.header(),
                linear_mps=_ZERO if stopped else d.linear_mps,
                angular_radps=_ZERO if stopped else d.angular_radps,
                deadman=d.deadman and not stopped,
                gripper="stop" if stopped and d.gripper != "none" else d.gripper,
                gripper_speed_mps=0.0 if stopped else min(d.gripper_speed_mps, 0.2),
            ))

    def compute_flags(self) -> list[str]:
        flags = []
        a = self.arbiter
        if a.estop:
            flags.append("estop")
        if self.mode == "watchdog":
            flags.append("watchdog")
        if self.measured.error:
            flags.append("backend_error")
        if self.decision.workspace_limited:
            flags.append("workspace_limited")
        return flags

    def health_extra(self):
        c = dict(self.stats)
        c.update(self.arbiter.counts)
        if self.backend is not None:
            c.update(self.backend.counters())
        return c, {}

    # ---- loop -------------------------------------------------------------------------------
    def loop(self) -> None:
        cfg = self.cfg
        tick = self.ticker(cfg.control_rate_hz)
        every = max(1, int(cfg.control_rate_hz // cfg.state_rate_hz))
        # After a stall (a loaded machine), integrate the time that passed, but at most 0.1 s: as long as a
        # real arm's last velocity motion would have kept it moving, no longer.
        max_dt = max(5.0 / cfg.control_rate_hz, 0.1)
        last = self.clock.monotonic()
        n = 0
        self.publish()
        try:
            while not tick.wait():
                now = self.clock.monotonic()
                dt, last = min(now - last, max_dt), now
                self.cycle(dt)
                n += 1
                if n % every == 0:
                    self.publish()
                    self.flags = self.compute_flags()
        finally:
            self.shutdown_motion()

    def shutdown_motion(self) -> None:
        """Stop the arm and the gripper and publish the final state (mode ``stopped``)."""
        b = self.backend
        if b is None:
            return
        try:
            b.halt()
            self.decision = Decision(mode="stopped", gripper=self.decision.gripper)
            deadline = time.monotonic() + self.cfg.stop_timeout_s
            dt = 1.0 / self.cfg.control_rate_hz
            while True:
                b.command_twist(_ZERO, _ZERO)
                b.step(dt)
                self.measured = b.read()
                speed = max(abs(v) for v in self.measured.linear_mps + self.measured.angular_radps)
                if speed < 1e-3 or time.monotonic() > deadline:
                    break
                self.clock.sleep(dt)
            self.mode = "stopped"
            self.publish("stopped")
            self.log.info("arm stopped at %s (speed %.4f)", tuple(round(p, 4) for p in self.measured.position_m), speed)
        except Exception:
            self.log.exception("stopping the robot failed")

    def teardown(self) -> None:
        if self.backend is not None:
            self.backend.close()


# ---- CLI --------------------------------------------------------------------------------------
def estop_main(argv: list[str]) -> int:
    """``t2h commander estop [--reset] [--reason TEXT]``: ask a running commander, print its state."""
    parser = settings_parser("t2h commander estop", "Engage (or --reset) the E-stop of a running commander.",
                             CommanderSettings, "commander")
    parser.add_argument("--reset", action="store_true", help="release the latched E-stop instead of engaging it")
    parser.add_argument("--reason", default="t2h commander estop", help="why (shown in the commander's log)")
    parser.add_argument("--timeout-s", type=float, default=3.0, help="how long to wait for the commander's reply")
    args, settings = parse_settings(parser, CommanderSettings, argv)
    setup_logging(settings.log_level)
    msg = EStop(header=tool_header("estop_cli"), engage=not args.reset, reason=args.reason[:200])
    st = ask("t2h commander estop", settings, keys.estop(settings.robot), msg, RobotState, args.timeout_s, who="commander")
    if st is None:
        return 1
    print(f"commander: mode={st.mode} estop={st.estop} position_m={tuple(round(p, 4) for p in st.position_m)}")
    return 0 if st.estop == (not args.reset) else 1


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "estop":
        return estop_main(argv[1:])
    return run_service("t2h commander", "Robot commander: teleop mapping, arbitration, safety, backends "
                       "(`t2h commander estop [--reset]` to latch/reset the E-stop).",
                       CommanderSettings, CommanderService, "commander", argv)


if __name__ == "__main__":
    sys.exit(main())
