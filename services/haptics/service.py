"""``t2h haptics``: the Tactile-to-Haptic mapping (Algorithm 2) over Zenoh.

The Zenoh wiring only; the rules (calibration, stale sensors, the feedback value) are the pure
:mod:`.logic`, driven here with the service clock's monotonic time.

Inputs: the tactile frames of every configured sensor (latest value each, max age
``frame_max_age_ms``), calibration requests (subscriber and queryable), optionally the autonomy's
slip events. Outputs: the haptic feedback (on every processed frame, and at ``idle_rate_hz`` when
no frames come so the controller is told to stop), per-sensor contact, calibration status (on
every change, at most ``status_rate_hz`` while calibrating, and once a second for late joiners).

Restarts: the calibration is stored after every finished calibration and loaded at start
(:mod:`.store`, rules in :mod:`.logic`); a resumed calibration is said in the log, the calibration
status message and the health flag ``calibration:resumed``. The commander's robot state feeds the
calibration guard (no calibration while the gripper holds something).

Safe meanings: before the first calibration and while calibrating, f = 0 (state says why); a
sensor whose frames are stale counts as p = 0 and is listed in ``stale_sensors``; when every sensor
is stale, f = 0 with state ``stale``.
"""
from __future__ import annotations

import dataclasses
import time

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, decode
from t2h.schemas.messages import (
    CalibrationRequest,
    CalibrationStatus,
    HapticFeedback,
    RobotState,
    SensorContact,
    SlipEvent,
    TactileFrame,
)
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.images import frame_to_array
from t2h.services.runtime.service import Service

from . import store
from .config import HapticsSettings
from .logic import CalibrationEvent, CalibrationState, HapticsLogic
from .variation import VariationImages


class HapticsService(Service):
    name = "haptics"

    def setup(self) -> None:
        cfg = self.cfg = self.settings.haptics
        self.logic = HapticsLogic(cfg)
        key_fn = keys.tactile_frame if cfg.input == "raw" else keys.tactile_jpeg
        max_age = cfg.frame_max_age_ms / 1000.0
        self.frames = {s: self.subscribe(key_fn(self.robot, s), TactileFrame, keys.IMAGES, max_age)
                       for s in cfg.sensors}
        self.cal_requests = self.requests(keys.calibrate(self.robot), CalibrationRequest)
        self.out_feedback = self.publisher(keys.haptic_feedback(self.robot), keys.FEEDBACK)
        self.out_status = self.publisher(keys.calibration_status(self.robot), keys.EVENT)
        self.out_contact = {s: self.publisher(keys.tactile_contact(self.robot, s), keys.STATE)
                            for s in cfg.sensors} if cfg.publish_contact else {}
        self.pending_queries: list = []
        self.lat = self.latency_window("frame_to_feedback")
        self._last_feedback_wall = 0.0
        self._last_status_wall = 0.0
        self.feedback_count = 0
        self.slips = self.subscribe(keys.slip_event(self.robot), SlipEvent, keys.EVENT) if cfg.slip_pattern else None
        self.variation = VariationImages(self, list(cfg.sensors), cfg.variation_rate_hz)
        # The robot state (>= 100 Hz) only matters when a calibration starts: kept raw, decoded then, and
        # it does not wake the loop (which runs on every tactile frame).
        self._robot_raw: tuple[bytes, float] | None = None
        self._robot_used: tuple[bytes, float] | None = None
        self._decls.append(self.session.declare_subscriber(keys.robot_state(self.robot), self._on_robot_state))
        self.store_path = store.store_path(cfg, self.robot, self.instance)
        self.store_errors = 0
        self._restore()

    # Runs on a Zenoh thread: keep the newest, nothing else.
    def _on_robot_state(self, sample) -> None:
        self._robot_raw = (sample.payload.to_bytes(), time.monotonic())

    def _update_robot_state(self) -> None:
        raw = self._robot_raw
        if raw is None or raw is self._robot_used:
            return
        self._robot_used = raw
        try:
            msg = decode(raw[0], RobotState)
        except DecodeError as exc:
            self.decode_error(keys.robot_state(self.robot), exc)
            return
        self.logic.on_robot_state(msg.grasped, msg.grasp_id, self.now_ns(raw[1]))

    # ---- the stored calibration ---------------------------------------------------------------
    def _restore(self) -> None:
        if self.store_path is None:
            return
        try:
            stored = store.load(self.store_path, self.cfg, self.robot)
        except store.StoreError as exc:
            self.store_errors += 1
            self.log.error("stored calibration %s not used: %s", self.store_path, exc)
            self.logic.calibrator.message = f"stored calibration not used: {exc}"[:500]
            return
        if stored is None:
            self.log.info("no stored calibration at %s yet", self.store_path)
            return
        self.logic.restore(stored, str(self.store_path))
        self.publish_status(force=True)

    def _save(self) -> None:
        if self.store_path is None:
            return
        sensors = self.logic.stored_sensors()
        if not sensors:
            return
        try:
            store.save(self.store_path, store.encode(self.cfg, self.robot, self.logic.calibrator.calibration_id,
                                                     sensors))
            self.log.info("calibration %d stored in %s", self.logic.calibrator.calibration_id, self.store_path)
        except OSError as exc:  # a full or read-only disk must not stop the feedback
            self.store_errors += 1
            self.log.error("could not store the calibration in %s: %s", self.store_path, exc)

    def now_ns(self, wall: float | None = None) -> int:
        """The logic's time (:meth:`Clock.monotonic_ns`), now or at a ``time.monotonic()`` reading."""
        return self.clock.monotonic_ns(wall)

    # ---- calibration --------------------------------------------------------------------------
    def on_calibration(self, ev: CalibrationEvent | None) -> None:
        if ev is None:
            return
        if ev.kind == "progress":
            self.publish_status()
            return
        self.publish_status(force=True, state=None if ev.kind in ("started", "done") else ev.state)
        if ev.kind == "done":
            self._save()
        if ev.finished:
            self.finish_queries(ev.state)

    def status_message(self, state: CalibrationState | None = None) -> CalibrationStatus:
        r = self.logic.calibrator.report(state)
        return CalibrationStatus(header=self.out_status.header(), state=r.state, progress=r.progress,
                                 calibration_id=r.calibration_id, sensors=r.sensors, message=r.message)

    def publish_status(self, force: bool = False, state: CalibrationState | None = None) -> None:
        now = time.monotonic()
        if not force and self.clock.age_s(self._last_status_wall) < 1.0 / self.cfg.status_rate_hz:
            return
        self._last_status_wall = now
        self.out_status.put(self.status_message(state))

    def finish_queries(self, state: CalibrationState) -> None:
        msg = self.status_message(state)
        for req in self.pending_queries:
            req.reply(msg)
        self.pending_queries.clear()

    def handle_requests(self) -> None:
        requests = self.cal_requests.take()
        if requests or self.logic.calibrator.wanted_on_start:
            self._update_robot_state()  # the calibration guard needs the newest robot state
        for req in requests:
            sensors = list(req.msg.sensors) if req.msg is not None else []
            reason = (req.msg.reason if req.msg is not None else "") or ("query" if req.is_query else "request")
            if req.is_query:
                self.pending_queries.append(req)  # answered when this calibration has finished
            self.on_calibration(self.logic.start_calibration(sensors, reason, self.now_ns()))
        self.on_calibration(self.logic.start_if_wanted(self.now_ns()))

    # ---- frames -------------------------------------------------------------------------------
    def process_frames(self) -> bool:
        new = False
        for sid, inp in self.frames.items():
            for rec in inp.take():
                msg: TactileFrame = rec.msg
                try:
                    img = frame_to_array(msg)
                except DecodeError as exc:
                    self.decode_error(rec.key, exc)
                    continue
                use = self.logic.on_frame(sid, img, msg.header.stamp_ns, self.now_ns(rec.recv_wall))
                if use == "rejected":
                    continue
                new = True
                if use == "contact":  # a live view's variation image (only while one is watched)
                    self.variation.offer(sid, self.logic.tracks[sid], img, msg.header.stamp_ns, self.now_ns())
                out = self.out_contact.get(sid)
                if use == "contact" and out is not None:
                    t = self.logic.tracks[sid]
                    out.put(SensorContact(header=out.header(msg.header.stamp_ns), sensor_id=sid, p=t.p,
                                          calibrated=True, eta=t.eta, stale=False, c=self.cfg.c,
                                          compat=self.cfg.compat))
        return new

    def feedback_message(self) -> HapticFeedback:
        fb = self.logic.feedback(self.now_ns())
        return HapticFeedback(header=self.out_feedback.header(), hand=self.cfg.hand, **dataclasses.asdict(fb))

    def loop(self) -> None:
        idle = 1.0 / self.cfg.idle_rate_hz
        next_status = 0.0
        while not self.wait(idle):
            self.handle_requests()
            if self.slips is not None and self.slips.take():
                self.logic.on_slip(self.now_ns())
            new = self.process_frames()
            self.on_calibration(self.logic.calibrator.step(self.now_ns()))
            if new or self.clock.age_s(self._last_feedback_wall) >= idle:
                msg = self.feedback_message()
                self.out_feedback.put(msg)
                self.feedback_count += 1
                self._last_feedback_wall = time.monotonic()
                if new and msg.frame_stamps_ns:  # latency of the frame that triggered this feedback
                    newest = max(msg.frame_stamps_ns.values())
                    self.lat.add((self.clock.now_ns() - newest) / 1e6 / self.clock.speed)
            self.flags = self.logic.flags(self.now_ns())
            if time.monotonic() >= next_status:  # late joiners learn the calibration state within 1 s
                next_status = time.monotonic() + self.clock.to_wall(1.0)
                self.publish_status(force=True)
        state = self.logic.calibrator.state
        self.finish_queries("failed" if state == "calibrating" else state)

    def health_extra(self):
        c = {"feedback_out": self.feedback_count, "calibration_store_errors": self.store_errors}
        for t in self.logic.tracks.values():
            c[f"{t.sensor_id}_frames"] = t.frames
            c[f"{t.sensor_id}_shape_rejects"] = t.shape_rejects
        return c, {}


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h haptics", "Tactile-to-Haptic service (Algorithms 1-2 of the paper).", HapticsSettings,
                       HapticsService, "haptics", argv)
