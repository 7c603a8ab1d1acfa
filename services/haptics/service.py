"""``t2h haptics``: the Tactile-to-Haptic mapping (Algorithm 2) over Zenoh.

Inputs: the tactile frames of every configured sensor (latest value each, max age
``frame_max_age_ms``), calibration requests (subscriber and queryable). Outputs: the haptic
feedback (on every processed frame, and at ``idle_rate_hz`` when no frames come so the controller
is told to stop), per-sensor contact, calibration status.

Safe meanings: before the first calibration and while calibrating, f = 0 (state says why); a
sensor whose frames are stale counts as p = 0 and is listed in ``stale_sensors``; when every sensor
is stale, f = 0 with state ``stale``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError
from t2h.schemas.messages import (
    CalibrationRequest,
    CalibrationStatus,
    HapticFeedback,
    SensorCalibration,
    SensorContact,
    SlipEvent,
    TactileFrame,
)
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.images import frame_to_array
from t2h.services.runtime.service import Input, Service
from t2h.services.tactile.detector import Calibration, VariationDetector, authors_amplitude, feedback_amplitude

from .config import HapticsSettings


@dataclass
class SensorTrack:
    sensor_id: str
    inp: Input
    detector: VariationDetector | None = None
    calibration: Calibration | None = None
    eta: float | None = None
    p: float = 0.0
    stamp_ns: int | None = None
    last_frame_wall: float | None = None
    last_cal_frame_wall: float | None = None
    shape: tuple | None = None
    frames: int = 0
    errors: int = 0
    shape_rejects: int = 0
    last_reject_wall: float | None = None
    flags: list[str] = field(default_factory=list)


class HapticsService(Service):
    name = "haptics"

    def setup(self) -> None:
        cfg = self.settings.haptics
        self.cfg = cfg
        key_fn = keys.tactile_frame if cfg.input == "raw" else keys.tactile_jpeg
        max_age = cfg.frame_max_age_ms / 1000.0
        self.tracks = [SensorTrack(s, self.subscribe(key_fn(self.robot, s), TactileFrame, keys.IMAGES, max_age))
                       for s in cfg.sensors]
        self.cal_requests = self.requests(keys.calibrate(self.robot), CalibrationRequest)
        self.out_feedback = self.publisher(keys.haptic_feedback(self.robot), keys.FEEDBACK)
        self.out_status = self.publisher(keys.calibration_status(self.robot), keys.EVENT)
        self.out_contact = {t.sensor_id: self.publisher(keys.tactile_contact(self.robot, t.sensor_id), keys.STATE)
                            for t in self.tracks} if cfg.publish_contact else {}
        self.cal_state = "uncalibrated"
        self.cal_id = 0
        self.cal_message = "press B (or run `t2h calibrate`) with nothing touching the sensors"
        self.pending_queries: list = []
        self.lat = self.latency_window("frame_to_feedback")
        self.calib_wanted = cfg.calibrate_on_start
        self._last_feedback_wall = 0.0
        self._last_status_wall = 0.0
        self.feedback_count = 0
        self.slips = self.subscribe(keys.slip_event(self.robot), SlipEvent, keys.EVENT) if cfg.slip_pattern else None
        self._slip_wall: float | None = None

    # ---- calibration --------------------------------------------------------------------------
    def start_calibration(self, sensors: list[str], reason: str) -> None:
        unknown = [s for s in sensors if s not in {t.sensor_id for t in self.tracks}]
        if unknown:
            self.cal_message = f"unknown sensors {unknown}; serving {[t.sensor_id for t in self.tracks]}"
            self.log.warning("calibration request ignored: %s", self.cal_message)
            self.publish_status(force=True, state="failed")
            self.finish_queries("failed")
            return
        targets = sensors or [t.sensor_id for t in self.tracks]
        self.cal_id += 1
        now = time.monotonic()
        for t in self.tracks:
            if t.sensor_id in targets:
                t.calibration = Calibration(self.cfg.n_reference, self.cfg.k_noise, self.cfg.c, self.cfg.compat)
                t.last_cal_frame_wall = now
                t.shape = None  # a recalibration adopts the size of the frames that arrive now
        self.cal_state = "calibrating"
        self.cal_message = f"calibration {self.cal_id} ({reason}): keep the sensors untouched"
        self.log.info("calibration %d started for %s (%s)", self.cal_id, targets, reason)
        self.publish_status(force=True)

    def calibration_step(self) -> None:
        if self.cal_state != "calibrating":
            return
        active = [t for t in self.tracks if t.calibration is not None]
        if not active:
            return
        timeout = self.cfg.calibration_timeout_s
        for t in active:
            if self.clock.age_s(t.last_cal_frame_wall) > timeout:
                # Nothing is lost: sensors keep their previous calibration, if they had one.
                for u in active:
                    u.calibration = None
                self.cal_state = "calibrated" if all(u.detector is not None for u in self.tracks) else "failed"
                self.cal_message = f"calibration {self.cal_id} failed: no frames from {t.sensor_id} for {timeout:.1f} s"
                self.log.error(self.cal_message)
                self.publish_status(force=True, state="failed")
                self.finish_queries("failed")
                return
        if all(t.calibration.done for t in active):
            for t in active:
                t.detector = t.calibration.detector
                t.eta = t.detector.eta
                t.calibration = None
            self.cal_state = "calibrated" if all(t.detector is not None for t in self.tracks) else "uncalibrated"
            self.cal_message = "calibrated: " + ", ".join(f"{t.sensor_id} eta={t.eta:.4f}" for t in self.tracks if t.eta is not None)
            self.log.info("calibration %d done: %s", self.cal_id, self.cal_message)
            self.publish_status(force=True)
            self.finish_queries(self.cal_state)
        else:
            self.publish_status()

    def status_message(self, state: str | None = None) -> CalibrationStatus:
        sensors = {}
        progresses = []
        for t in self.tracks:
            if t.calibration is not None:
                sensors[t.sensor_id] = SensorCalibration(state="calibrating", eta=t.eta, frames=t.calibration.frames)
                progresses.append(t.calibration.progress)
            elif t.detector is not None:
                sensors[t.sensor_id] = SensorCalibration(state="calibrated", eta=t.eta)
            else:
                sensors[t.sensor_id] = SensorCalibration(state="uncalibrated")
        st = state or self.cal_state
        progress = min(progresses) if progresses else (1.0 if st == "calibrated" else 0.0)
        return CalibrationStatus(header=self.out_status.header(), state=st, progress=min(1.0, progress),
                                 calibration_id=self.cal_id, sensors=sensors, message=self.cal_message[:500])

    def publish_status(self, force: bool = False, state: str | None = None) -> None:
        now = time.monotonic()
        if not force and self.clock.age_s(self._last_status_wall) < 1.0 / self.cfg.status_rate_hz:
            return
        self._last_status_wall = now
        self.out_status.put(self.status_message(state))

    def finish_queries(self, state: str) -> None:
        msg = self.status_message(state)
        for req in self.pending_queries:
            req.reply(msg)
        self.pending_queries.clear()

    def handle_requests(self) -> None:
        for req in self.cal_requests.take():
            sensors = list(req.msg.sensors) if req.msg is not None else []
            reason = (req.msg.reason if req.msg is not None else "") or ("query" if req.is_query else "request")
            if req.is_query:
                self.pending_queries.append(req)  # answered when this calibration has finished
            self.start_calibration(sensors, reason)
        if self.calib_wanted and all(t.last_frame_wall is not None for t in self.tracks):
            self.calib_wanted = False
            self.start_calibration([], "calibrate_on_start")

    # ---- frames -------------------------------------------------------------------------------
    def process_frames(self) -> bool:
        new = False
        for t in self.tracks:
            for rec in t.inp.take():
                msg: TactileFrame = rec.msg
                try:
                    img = frame_to_array(msg)
                except DecodeError as exc:
                    self.decode_error(rec.key, exc)
                    continue
                if t.shape is not None and img.shape != t.shape:
                    # Not the frames this sensor was calibrated on (a second sensor process at another
                    # resolution, a stray publisher): rejected and counted; the calibration stays, and if
                    # only such frames arrive the sensor goes stale (p = 0, flagged). A deliberate change
                    # of resolution needs a recalibration, which adopts the new size.
                    t.shape_rejects += 1
                    t.last_reject_wall = rec.recv_wall
                    if t.shape_rejects in (1, 10, 100) or t.shape_rejects % 1000 == 0:
                        self.log.error("sensor %s: frame of shape %s rejected (calibrated on %s; %d so far); "
                                       "recalibrate if the resolution changed on purpose",
                                       t.sensor_id, img.shape, t.shape, t.shape_rejects)
                    continue
                gap = t.last_frame_wall is not None and self.clock.age_s(t.last_frame_wall) > t.inp.max_age_s
                t.last_frame_wall = rec.recv_wall
                t.frames += 1
                t.shape = img.shape
                if t.calibration is not None:
                    t.calibration.add(img)
                    t.last_cal_frame_wall = rec.recv_wall
                    t.p, t.stamp_ns = 0.0, msg.header.stamp_ns
                    new = True
                    continue
                if t.detector is None:
                    t.p, t.stamp_ns = 0.0, msg.header.stamp_ns
                    new = True
                    continue
                if gap:
                    t.detector.reset_history()  # frames before a gap are not "consecutive"
                t.p = t.detector.step(img)
                t.stamp_ns = msg.header.stamp_ns
                new = True
                out = self.out_contact.get(t.sensor_id)
                if out is not None:
                    out.put(SensorContact(header=out.header(msg.header.stamp_ns), sensor_id=t.sensor_id, p=t.p,
                                          calibrated=True, eta=t.eta, stale=False, c=self.cfg.c,
                                          compat=self.cfg.compat))
        return new

    def feedback_message(self) -> HapticFeedback:
        stale, used = [], {}
        ps = []
        for t in self.tracks:
            fresh = t.last_frame_wall is not None and self.clock.age_s(t.last_frame_wall) <= t.inp.max_age_s
            if not fresh:
                stale.append(t.sensor_id)
                ps.append(0.0)
            else:
                ps.append(t.p)
                if t.stamp_ns is not None:
                    used[t.sensor_id] = t.stamp_ns
        p = sum(ps) / len(ps)
        if self.cal_state == "calibrating":
            state, f = "calibrating", 0.0
        elif len(stale) == len(self.tracks):
            state, f = "stale", 0.0
        elif any(t.detector is None for t in self.tracks) and not any(t.detector for t in self.tracks):
            state, f = "uncalibrated", 0.0
        else:
            # Uncalibrated sensors contribute p = 0 (their p is held at 0 above).
            state = "active"
            f = authors_amplitude(ps) if self.cfg.compat == "authors-code" else feedback_amplitude(p, self.cfg.alpha)
        if state != "active":
            p = 0.0
        pattern = "continuous"
        if state == "active" and self._slip_wall is not None:
            age_ms = self.clock.age_s(self._slip_wall) * 1000.0
            if age_ms < self.cfg.slip_pattern_ms:
                # A distinct pattern: full-amplitude pulses, on/off every slip_pulse_ms.
                pattern = "slip"
                f = 1.0 if int(age_ms // self.cfg.slip_pulse_ms) % 2 == 0 else 0.0
            else:
                self._slip_wall = None
        return HapticFeedback(header=self.out_feedback.header(), amplitude=min(1.0, max(0.0, f)),
                              frequency=self.cfg.frequency if f > 0 else 0.0, hand=self.cfg.hand, p=min(1.0, p),
                              state=state, pattern=pattern, frame_stamps_ns=used, stale_sensors=stale)

    def loop(self) -> None:
        idle = 1.0 / self.cfg.idle_rate_hz
        next_status = 0.0
        while not self.wait(idle):
            self.handle_requests()
            if self.slips is not None and self.slips.take():
                self._slip_wall = time.monotonic()
            new = self.process_frames()
            self.calibration_step()
            if new or self.clock.age_s(self._last_feedback_wall) >= idle:
                msg = self.feedback_message()
                self.out_feedback.put(msg)
                self.feedback_count += 1
                self._last_feedback_wall = time.monotonic()
                if new and msg.frame_stamps_ns:  # latency of the frame that triggered this feedback
                    newest = max(msg.frame_stamps_ns.values())
                    self.lat.add((self.clock.now_ns() - newest) / 1e6 / self.clock.speed)
            self.flags = self.compute_flags()
            if time.monotonic() >= next_status:  # late joiners learn the calibration state within 1 s
                next_status = time.monotonic() + self.clock.to_wall(1.0)
                self.publish_status(force=True)
        self.finish_queries("failed" if self.cal_state == "calibrating" else self.cal_state)

    def compute_flags(self) -> list[str]:
        flags = []
        if self.cal_state in ("uncalibrated", "failed"):
            flags.append(f"calibration:{self.cal_state}")
        for t in self.tracks:
            if t.last_frame_wall is None:
                flags.append(f"{t.sensor_id}:no_frames")
            elif self.clock.age_s(t.last_frame_wall) > t.inp.max_age_s:
                flags.append(f"{t.sensor_id}:stale")
            if t.last_reject_wall is not None and self.clock.age_s(t.last_reject_wall) < 5.0:
                flags.append(f"{t.sensor_id}:wrong_shape")
        return flags

    def health_extra(self):
        c = {"feedback_out": self.feedback_count}
        for t in self.tracks:
            c[f"{t.sensor_id}_frames"] = t.frames
            c[f"{t.sensor_id}_shape_rejects"] = t.shape_rejects
        return c, {}


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h haptics", "Tactile-to-Haptic service (Algorithms 1-2 of the paper).", HapticsSettings,
                       HapticsService, "haptics", argv)
