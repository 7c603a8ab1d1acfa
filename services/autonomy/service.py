"""``t2h autonomy``: slip-prevention partial autonomy (Algorithm 3) over Zenoh.

The Zenoh wiring only: Algorithm 3 and the stale rules are the pure :mod:`.logic` (settings in
:mod:`.config`), driven here with the service clock's monotonic time.

Inputs: tactile frames of both sensors (latest value, max age), the haptics service's per-sensor
contact (p against the background, for activation, and eta, so the detector uses the same
threshold), the commander's robot state (autonomy allowed, grasp id, gripper width and speed),
enable/disable/toggle requests (subscriber and queryable). Outputs: grasp-tightening requests,
slip events, its state (on change and at 10 Hz).

Never acts on stale data: if frames, contact or robot state are older than their max age the
autonomy deactivates and says so in its state.

Frames are received only while a grasp is referenced or monitored: the frame subscribers are
undeclared while the autonomy is idle, disabled or stale (Zenoh then routes no frame here at all)
and declared again when both sensors touch (:attr:`.logic.SlipPrevention.wants_frames`).
"""
from __future__ import annotations

import time

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError
from t2h.schemas.messages import (
    AutonomyEnable,
    AutonomyState,
    GraspTighten,
    RobotState,
    SensorContact,
    SlipEvent,
    TactileFrame,
)
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.config import ServiceSettings
from t2h.services.runtime.images import MAX_JPEG_BYTES, frame_to_array
from t2h.services.runtime.service import MAX_ZENOH_MESSAGE_BYTES, Service
from t2h.services.tactile.detector import set_opencv_threads

from .config import AutonomySettings
from .logic import AutonomyParams, InputWatch, SlipPrevention


class AutonomyService(Service):
    name = "autonomy"
    max_message_bytes = MAX_ZENOH_MESSAGE_BYTES  # it takes tactile frames

    def setup(self) -> None:
        cfg = self.cfg = self.settings.autonomy
        params = AutonomyParams(cfg.eps_t, cfg.n_reference, cfg.c, cfg.delta_s_m, cfg.max_slips,
                                cfg.tighten_timeout_ms)
        self.logic = SlipPrevention(list(cfg.sensors), params, enabled=cfg.enabled)
        self.watch = InputWatch(list(cfg.sensors), cfg.frame_max_age_ms, cfg.contact_max_age_ms, cfg.robot_max_age_ms)
        key_fn = keys.tactile_frame if cfg.input == "raw" else keys.tactile_jpeg
        set_opencv_threads(cfg.opencv_threads)
        bound = MAX_JPEG_BYTES if cfg.input == "jpeg" else None  # raw: TactileFrame.MAX_BYTES
        self.frames = {s: self.subscribe(key_fn(self.robot, s), TactileFrame, keys.IMAGES, cfg.frame_max_age_ms / 1000,
                                         max_bytes=bound) for s in cfg.sensors}
        self.contacts = {s: self.subscribe(keys.tactile_contact(self.robot, s), SensorContact, keys.STATE,
                                           cfg.contact_max_age_ms / 1000) for s in cfg.sensors}
        self.robot_in = self.subscribe(keys.robot_state(self.robot), RobotState, keys.STATE, cfg.robot_max_age_ms / 1000)
        self.enable_requests = self.requests(keys.autonomy_enable(self.robot), AutonomyEnable)
        self.out_tighten = self.publisher(keys.grasp_tighten(self.robot), keys.REQUEST)
        self.out_slip = self.publisher(keys.slip_event(self.robot), keys.EVENT)
        self.out_state = self.publisher(keys.autonomy_state(self.robot), keys.STATE)
        self.slips_total = 0
        self._last_state_key = None
        self._last_state_wall = 0.0
        self.sync_frames()  # idle at start: no frames until a grasp needs them

    def now_ns(self, wall: float | None = None) -> int:
        """The logic's time (:meth:`Clock.monotonic_ns`), now or at a ``time.monotonic()`` reading."""
        return self.clock.monotonic_ns(wall)

    def sync_frames(self) -> None:
        """Receive frames exactly while the logic uses them (see the module docstring)."""
        want = self.logic.wants_frames or self.cfg.frames_while_idle
        for s, inp in self.frames.items():
            if want and inp.paused:
                inp.resume()
                self.watch.resume(f"{s} frames", self.now_ns())
            elif not want and not inp.paused:
                inp.pause()
                self.watch.pause(f"{s} frames")

    def apply(self, action: str) -> None:
        enabled = {"enable": True, "disable": False, "toggle": not self.logic.enabled}[action]
        self.logic.set_enabled(enabled)
        self.log.info("autonomy %s (%s)", "enabled" if enabled else "disabled", action)

    def handle_enable(self) -> list:
        """Apply enable/disable/toggle messages and queries; return the queries still to be answered.

        Queries are answered at the end of the step (:meth:`answer`), so the reply carries the state
        after the request *and* the input freshness have been taken into account.
        """
        pending = []
        for req in self.enable_requests.take():
            if req.msg is not None:
                self.apply(req.msg.action)
            if req.is_query:
                pending.append(req)
        return pending

    def answer(self, queries: list) -> None:
        if not queries:
            return
        msg = self.state_message()
        for req in queries:
            req.reply(msg)

    def state_message(self) -> AutonomyState:
        lg = self.logic
        # The logic's internal "tightening" (waiting for the gripper) is part of monitoring on the wire;
        # the message says it is tightening.
        state = "monitoring" if lg.state == "tightening" else lg.state
        return AutonomyState(header=self.out_state.header(), enabled=lg.enabled, state=state,
                             slip_count=lg.slip_count, zeta=lg.zeta, grasp_id=lg.grasp_id,
                             p_bar={s: min(1.0, st.p_bar) for s, st in lg.s.items()}, message=lg.message[:200])

    def step(self) -> None:
        queries = self.handle_enable()
        # Decode everything that arrived first: the watch below only knows what is decoded.
        new_frames = {s: inp.take() for s, inp in self.frames.items()}
        for s, recs in new_frames.items():
            for rec in recs:
                self.watch.seen(f"{s} frames", self.now_ns(rec.recv_wall))
        for s, inp in self.contacts.items():
            for rec in inp.take():
                self.watch.seen(f"{s} contact", self.now_ns(rec.recv_wall))
                self.logic.on_contact(s, rec.msg.p, rec.msg.eta, rec.msg.c, rec.msg.compat)
        for rec in self.robot_in.take():
            self.watch.seen("robot state", self.now_ns(rec.recv_wall))
        now = self.now_ns()
        stale = self.watch.stale(now)
        fresh = not stale
        robot = self.robot_in.last if self.watch.fresh("robot state", now) else None
        self.logic.on_inputs(fresh=fresh, allowed=bool(robot and robot.msg.autonomy_allowed),
                             grasp_id=robot.msg.grasp_id if robot else self.logic.grasp_id, why_stale=", ".join(stale),
                             now_ns=now)
        if robot is not None:
            self.logic.on_gripper(robot.msg.gripper_width_m, robot.msg.gripper_speed_mps)
        self.logic.check_tightening(now)
        for s, recs in new_frames.items():
            for rec in recs:
                if not fresh:
                    continue  # never act on stale data
                try:
                    img = frame_to_array(rec.msg, self.cfg.input)
                except DecodeError as exc:
                    self.decode_error(rec.key, exc)
                    continue
                try:
                    slip = self.logic.on_frame(s, img, rec.msg.header.stamp_ns,
                                               robot.msg.gripper_width_m if robot else None)
                except ValueError as exc:  # e.g. the frame size changed mid-grasp
                    self.log.error("sensor %s: %s; deactivating", s, exc)
                    self.logic.frame_error(s, exc)
                    continue
                if slip is not None:
                    self.on_slip(slip)
        self.sync_frames()
        self.answer(queries)
        self.publish_state()

    def on_slip(self, slip) -> None:
        self.slips_total += 1
        self.out_tighten.put(GraspTighten(header=self.out_tighten.header(), delta_m=self.cfg.delta_s_m,
                                          grasp_id=self.logic.grasp_id, slip_count=slip.slip_count))
        self.out_slip.put(SlipEvent(header=self.out_slip.header(slip.stamp_ns), sensor_id=slip.sensor_id,
                                    p_bar=min(1.0, slip.p_bar), zeta=min(1.0, slip.zeta), slip_count=slip.slip_count,
                                    grasp_id=self.logic.grasp_id))
        self.log.info("slip %d on %s: p_bar=%.4f > zeta=%.3f -> tighten %.1f mm", slip.slip_count, slip.sensor_id,
                      slip.p_bar, slip.zeta, self.cfg.delta_s_m * 1000)

    def publish_state(self) -> None:
        key = (self.logic.enabled, self.logic.state, self.logic.slip_count, self.logic.grasp_id)
        if key != self._last_state_key or self.clock.age_s(self._last_state_wall) >= 1.0 / self.cfg.state_rate_hz:
            self._last_state_key = key
            self._last_state_wall = time.monotonic()
            self.out_state.put(self.state_message())
        self.flags = [f"stale:{self.logic.message}"] if self.logic.state == "stale" else []

    def loop(self) -> None:
        while not self.wait(0.02):
            self.step()

    def health_extra(self):
        return {"slips_total": self.slips_total, "frames_in": sum(i.received for i in self.frames.values())}, {}


def control_main(action: str, argv: list[str]) -> int:
    """``t2h autonomy enable|disable|toggle|status``: ask the running autonomy service (a Zenoh query)."""

    from t2h.services.runtime.cli import ask, parse_settings, settings_parser, tool_header

    prog = f"t2h autonomy {action}"
    p = settings_parser(prog, f"{action} the slip-prevention autonomy of a running `t2h autonomy`",
                        ServiceSettings, None)
    p.add_argument("--timeout", type=float, default=3.0, help="query timeout [s]")
    args, settings = parse_settings(p, ServiceSettings, argv)
    req = None if action == "status" else AutonomyEnable(header=tool_header("t2h_autonomy_cli"), action=action)
    st = ask(prog, settings, keys.autonomy_enable(settings.robot), req, AutonomyState, args.timeout, who="autonomy service")
    if st is None:
        return 1
    print(f"autonomy: {'enabled' if st.enabled else 'disabled'}, state {st.state}, #slip {st.slip_count}, "
          f"zeta {st.zeta:.3f}, grasp {st.grasp_id}; {st.message}")
    if action == "status":
        return 0
    return 0 if st.enabled == (action == "enable") or action == "toggle" else 1


def main(argv: list[str] | None = None) -> int:
    import sys
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("enable", "disable", "toggle", "status"):
        return control_main(argv[0], argv[1:])
    return run_service("t2h autonomy", "Slip-prevention partial autonomy (Algorithm 3 of the paper). "
                       "`t2h autonomy enable|disable|toggle|status` controls a running one.",
                       AutonomySettings, AutonomyService, "autonomy", argv)
