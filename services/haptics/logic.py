"""The haptics service's rules as pure logic: calibration and Algorithm 2 (the T2H mapping).

No Zenoh and no clock of its own: every decision that depends on time takes ``now_ns``, a
monotonic time in simulated ns (the service passes its clock's reading; tests a fake clock), so
the exact bounds (a sensor stale after ``frame_max_age_ms``, the calibration timeout, the slip
pattern's timing) are decided, and tested, without a bus.

- :class:`Calibrator`: on request, per sensor, the reference image R from N frames and the noise
  threshold eta from K more (Algorithm 1's calibration, :class:`~t2h.services.tactile.detector.Calibration`);
  progress, a timeout when a sensor sends nothing, ``calibrate_on_start``; a failed calibration
  keeps the previous one.
- :class:`HapticsLogic`: the per-sensor tracks (frames of a shape other than the calibrated one are
  rejected and counted), p^s from Algorithm 1, and the feedback f (Algorithm 2) with its safe
  meanings: calibrating or never calibrated -> f = 0; a sensor without a frame for longer than
  ``frame_max_age_ms`` counts as p = 0 and is listed as stale; every sensor stale -> f = 0, state
  ``stale``; optionally, an autonomy slip event played as a distinct pulse pattern.
- Restarts that keep the feel (:meth:`HapticsLogic.restore`, file format in :mod:`.store`): a stored
  calibration is used at once (flag ``calibration:resumed``) and checked against each sensor's
  first frame (another image size refuses it); ``calibrate_on_start`` then keeps it instead of
  recalibrating a gel that may be pressed. The guard (:meth:`HapticsLogic.holding`): a calibration
  requested while the robot reports a grasp, or while a sensor's contact p is over
  ``guard_contact_p``, is refused (``calibration_guard = "refuse"``) or run and flagged
  ``calibration:under_load`` (``"flag"``).
- :class:`FramePairer`: when a feedback is due (``pairing = "pairs"``): the frames of all sensors
  that belong together by acquisition stamp (within half a frame period) make one pair, and the
  pair gives one feedback; a sensor whose frame of the pair has not arrived half a frame period
  after the pair's first frame is late: the pair is published with its newest (older) frame and
  names it in ``late_sensors``. :meth:`HapticsLogic.receive` applies the configured timing
  (``pairs``, ``latest`` or the authors' code's) to each frame.
"""
from __future__ import annotations

import collections
import logging
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from t2h.schemas.messages import SensorCalibration
from t2h.services.tactile.detector import Calibration, VariationDetector, authors_amplitude, feedback_amplitude

from .config import HapticsConfig
from .store import StoredCalibration, StoredSensor

log = logging.getLogger("t2h.haptics")  # the service's logger: the logic's messages read as the service's

NS_PER_MS = 1_000_000
#: a sensor is flagged ``wrong_shape`` for this long after its last rejected frame [ns]
WRONG_SHAPE_FLAG_NS = 5_000_000_000
#: frame period assumed until a sensor's stamps tell (DIGIT QVGA: 60 fps) [ns]
DEFAULT_FRAME_PERIOD_NS = 16_666_667


def ms_to_ns(ms: float) -> int:
    return round(ms * NS_PER_MS)


@dataclass
class SensorTrack:
    """One sensor as the haptics logic sees it. Times (``*_ns``) are monotonic simulated ns."""

    sensor_id: str
    detector: VariationDetector | None = None
    calibration: Calibration | None = None
    eta: float | None = None
    p: float = 0.0
    stamp_ns: int | None = None  # acquisition stamp (epoch ns) of the frame p comes from
    contact_new: bool = False  # p is from a frame whose contact has not been published yet
    last_frame_ns: int | None = None  # arrival of the newest accepted frame
    last_cal_frame_ns: int | None = None  # arrival of the newest frame of the running calibration
    shape: tuple | None = None  # the frames' shape this sensor is calibrated on (None: adopt the next)
    frames: int = 0
    shape_rejects: int = 0
    last_reject_ns: int | None = None
    stored: bool = False  # the calibration in use was loaded from the store (not made by this process)
    stored_unconfirmed: bool = False  # ... and no frame has confirmed its image size yet


CalibrationState = Literal["uncalibrated", "calibrating", "calibrated", "failed"]


@dataclass(frozen=True)
class CalibrationEvent:
    """What a calibration call changed, for the service to publish.

    ``kind``: ``started``, ``progress`` (frames were collected), ``rejected`` (a request naming
    unknown sensors), ``failed`` (timeout) or ``done``. ``state``: the state to publish (a
    rejected or failed calibration is published as ``failed`` even when an older calibration is
    kept). ``finished``: the calibration has ended; queries waiting for it get ``state``.
    """

    kind: Literal["started", "progress", "rejected", "failed", "done"]
    state: CalibrationState
    finished: bool


@dataclass(frozen=True)
class CalibrationReport:
    """The calibration status, as published (less the header)."""

    state: CalibrationState
    progress: float
    calibration_id: int
    sensors: dict[str, SensorCalibration]
    message: str


class Calibrator:
    """The calibration state machine over a set of tracks.

    ``state``: ``uncalibrated`` (no calibration yet) -> ``calibrating`` -> ``calibrated`` (every
    sensor has R and eta) | ``uncalibrated`` (only some have) | ``failed`` (a sensor sent no frame
    for ``calibration_timeout_s`` and not every sensor had an older calibration to keep).
    """

    def __init__(self, cfg: HapticsConfig, tracks: list[SensorTrack]):
        self.cfg = cfg
        self.tracks = tracks
        self.state: CalibrationState = "uncalibrated"
        self.calibration_id = 0
        self.message = "press B (or run `t2h calibrate`) with nothing touching the sensors"
        self.wanted_on_start = cfg.calibrate_on_start
        self.timeout_ns = round(cfg.calibration_timeout_s * 1e9)
        self.under_load: str | None = None  # why the running / last calibration was made under load

    def start(self, sensors: list[str], reason: str, now_ns: int, holding: str | None = None) -> CalibrationEvent:
        """Calibrate ``sensors`` (empty: all) from the next frames on. ``holding``: why the gripper
        seems to hold something now (:meth:`HapticsLogic.holding`), None if it does not."""
        ids = [t.sensor_id for t in self.tracks]
        unknown = [s for s in sensors if s not in ids]
        if unknown:
            self.message = f"unknown sensors {unknown}; serving {ids}"
            log.warning("calibration request ignored: %s", self.message)
            return CalibrationEvent("rejected", "failed", finished=True)
        if holding is not None and self.cfg.calibration_guard == "refuse":
            # A reference taken on a pressed gel reads that contact as "nothing": f = 0 while holding.
            self.message = (f"calibration refused ({reason}): {holding}; open the gripper, keep the sensors "
                            "untouched and ask again (haptics.calibration_guard)")
            log.warning(self.message)
            return CalibrationEvent("rejected", "failed", finished=True)
        self.under_load = holding if self.cfg.calibration_guard == "flag" else None
        targets = sensors or ids
        self.calibration_id += 1
        for t in self.tracks:
            if t.sensor_id in targets:
                t.calibration = Calibration(self.cfg.n_reference, self.cfg.k_noise, self.cfg.c, self.cfg.compat)
                t.last_cal_frame_ns = now_ns
                t.shape = None  # a recalibration adopts the size of the frames that arrive now
        self.state = "calibrating"
        self.message = f"calibration {self.calibration_id} ({reason}): keep the sensors untouched"
        if self.under_load:
            self.message += f"; WARNING: started while {self.under_load}"
            log.warning("calibration %d started while %s (calibration_guard = flag)", self.calibration_id,
                        self.under_load)
        log.info("calibration %d started for %s (%s)", self.calibration_id, targets, reason)
        return CalibrationEvent("started", "calibrating", finished=False)

    def start_if_wanted(self, now_ns: int, holding: str | None = None) -> CalibrationEvent | None:
        """``calibrate_on_start``: start once every sensor has sent a frame (once), unless a stored
        calibration is in use (a restart mid-grasp must not recalibrate on the pressed gel)."""
        if self.wanted_on_start and all(t.last_frame_ns is not None for t in self.tracks):
            self.wanted_on_start = False
            if all(t.detector is not None and t.stored for t in self.tracks):
                self.message = (f"calibrate_on_start: kept the stored calibration {self.calibration_id} instead of "
                                "recalibrating (the gel may be pressed); press B to recalibrate with nothing touching")
                log.info(self.message)
                return None
            return self.start([], "calibrate_on_start", now_ns, holding)
        return None

    def step(self, now_ns: int) -> CalibrationEvent | None:
        """Finish the running calibration when every sensor has its frames, or fail it when one has
        sent nothing for longer than the timeout; None when no calibration runs."""
        if self.state != "calibrating":
            return None
        active = [t for t in self.tracks if t.calibration is not None]
        if not active:
            return None
        for t in active:
            if now_ns - t.last_cal_frame_ns > self.timeout_ns:
                # Nothing is lost: sensors keep their previous calibration, if they had one.
                for u in active:
                    u.calibration = None
                self.state = "calibrated" if all(u.detector is not None for u in self.tracks) else "failed"
                self.message = (f"calibration {self.calibration_id} failed: no frames from {t.sensor_id} for "
                                f"{self.cfg.calibration_timeout_s:.1f} s")
                log.error(self.message)
                return CalibrationEvent("failed", "failed", finished=True)
        if not all(t.calibration.done for t in active):
            return CalibrationEvent("progress", "calibrating", finished=False)
        for t in active:
            t.detector = t.calibration.detector
            t.eta = t.detector.eta
            t.calibration = None
            t.stored = t.stored_unconfirmed = False
        self.state = "calibrated" if all(t.detector is not None for t in self.tracks) else "uncalibrated"
        self.message = "calibrated: " + ", ".join(f"{t.sensor_id} eta={t.eta:.4f}" for t in self.tracks
                                                  if t.eta is not None)
        if self.under_load:
            self.message += f"; WARNING: made while {self.under_load}"
        log.info("calibration %d done: %s", self.calibration_id, self.message)
        return CalibrationEvent("done", self.state, finished=True)

    def report(self, state: CalibrationState | None = None) -> CalibrationReport:
        """The status to publish; ``state`` replaces the current one (a rejected or failed request)."""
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
        st = state or self.state
        progress = min(progresses) if progresses else (1.0 if st == "calibrated" else 0.0)
        return CalibrationReport(state=st, progress=min(1.0, progress), calibration_id=self.calibration_id,
                                 sensors=sensors, message=self.message[:500])


@dataclass(frozen=True)
class Feedback:
    """One haptic feedback value, as published (less the header and the hand)."""

    amplitude: float
    frequency: float
    p: float
    state: Literal["uncalibrated", "calibrating", "active", "stale"]
    pattern: Literal["continuous", "slip"]
    frame_stamps_ns: dict[str, int] = field(default_factory=dict)
    stale_sensors: list[str] = field(default_factory=list)
    late_sensors: list[str] = field(default_factory=list)


@dataclass
class OpenPair:
    """The pair being collected: its first frame's stamp (epoch ns) and arrival (monotonic ns)."""

    anchor_ns: int
    first_arrival_ns: int
    members: set[str]


class FramePairer:
    """Groups the sensors' frames into pairs by acquisition stamp (see the module docstring).

    A frame joins the open pair when its sensor has no frame in it yet and its stamp is within
    the tolerance (half the frame period, estimated per sensor from its stamps: the median of the
    last deltas) of the pair's first frame. Any other frame closes the open pair, incomplete, and
    opens the next one, unless it belongs to a pair already published (a late frame: it only
    updates its sensor).
    """

    def __init__(self, sensors: list[str], wait_ns: int = 0):
        self.wait_ns = wait_ns  # how long an open pair waits by arrival time (0: the stamp tolerance)
        self.open: OpenPair | None = None
        self.last_anchor_ns: int | None = None
        self._last_stamp: dict[str, int] = {}
        self._deltas: dict[str, collections.deque[int]] = {s: collections.deque(maxlen=9) for s in sensors}
        self._period: dict[str, int] = {}

    def period_ns(self, sensor_id: str) -> int:
        return self._period.get(sensor_id, DEFAULT_FRAME_PERIOD_NS)

    def tolerance_ns(self) -> int:
        """Half the shortest frame period of the sensors [ns]."""
        return min(self._period.values(), default=DEFAULT_FRAME_PERIOD_NS) // 2

    def _learn(self, sensor_id: str, stamp_ns: int, max_gap_ns: int) -> None:
        last = self._last_stamp.get(sensor_id)
        self._last_stamp[sensor_id] = stamp_ns
        if last is not None and 0 < stamp_ns - last <= max_gap_ns:
            d = self._deltas[sensor_id]
            d.append(stamp_ns - last)
            self._period[sensor_id] = sorted(d)[len(d) // 2]

    def frame(self, sensor_id: str, stamp_ns: int, now_ns: int, max_gap_ns: int) -> tuple[OpenPair | None, bool]:
        """A frame of ``sensor_id`` acquired at ``stamp_ns`` arrived at ``now_ns``: returns the open pair it
        closes (incomplete: publish it first, before this frame counts) or None, and whether the frame
        is a member of the open pair (False: a late frame of a pair already published)."""
        self._learn(sensor_id, stamp_ns, max_gap_ns)
        tol = self.tolerance_ns()
        closed = None
        op = self.open
        if op is not None:
            if sensor_id not in op.members and abs(stamp_ns - op.anchor_ns) <= tol:
                op.members.add(sensor_id)
                return None, True
            closed, self.open = op, None
            self.last_anchor_ns = op.anchor_ns
        last = self.last_anchor_ns
        if last is not None and stamp_ns <= last + tol:
            return closed, False  # belongs to (or is older than) the pair last published
        self.open = OpenPair(stamp_ns, now_ns, {sensor_id})
        return closed, True

    def complete(self, expected: set[str]) -> bool:
        """The open pair has a frame of every expected sensor."""
        return self.open is not None and expected <= self.open.members

    def due_ns(self) -> int | None:
        """When the open pair stops waiting for its late sensors (monotonic ns), None if none is open."""
        return None if self.open is None else self.open.first_arrival_ns + (self.wait_ns or self.tolerance_ns()) + 1

    def publish(self) -> OpenPair:
        """The open pair is published (complete or not): it closes."""
        op, self.open = self.open, None
        self.last_anchor_ns = op.anchor_ns
        return op


@dataclass(frozen=True)
class Contact:
    """One sensor's p as published on its contact key (less the header)."""

    sensor_id: str
    p: float
    eta: float | None
    stamp_ns: int


@dataclass(frozen=True)
class Publication:
    """A feedback to publish, with the per-sensor contact values due with it (same rate)."""

    feedback: Feedback
    contacts: list[Contact]


@dataclass(frozen=True)
class FrameOutcome:
    """What a frame did: its use, and what to publish now (in order: 0, 1 or 2 publications)."""

    use: "FrameUse"
    publish: list[Publication]


#: What became of a frame: ``rejected`` (wrong shape), ``calibration`` (taken by the running
#: calibration), ``uncalibrated`` (p = 0: nothing to compare with), ``contact`` (p^s computed).
FrameUse = Literal["rejected", "calibration", "uncalibrated", "contact"]


class HapticsLogic:
    """Every sensor's track, the calibrator and the feedback of one haptics service."""

    def __init__(self, cfg: HapticsConfig):
        self.cfg = cfg
        self.tracks: dict[str, SensorTrack] = {s: SensorTrack(s) for s in cfg.sensors}
        self.calibrator = Calibrator(cfg, list(self.tracks.values()))
        self.max_age_ns = ms_to_ns(cfg.frame_max_age_ms)
        self._slip_ns: int | None = None
        self._robot: tuple[bool, int, int] | None = None  # (grasped, grasp_id, arrival ns) of the newest state
        self.robot_max_age_ns = ms_to_ns(cfg.robot_state_max_age_ms)
        #: when a feedback is published: the authors' code's timing, one per frame, or one per pair
        self.timing = "authors-code" if cfg.compat == "authors-code" else cfg.pairing
        self.pairer = FramePairer(list(cfg.sensors), ms_to_ns(cfg.pair_wait_ms))
        self.late_pairs = 0  # pairs published with at least one late sensor

    # ---- the stored calibration and the guard ---------------------------------------------------
    def restore(self, stored: StoredCalibration, where: str) -> str:
        """Use a stored calibration (validated by :func:`.store.decode`) until a new one is made;
        each sensor's first frame confirms its image size. Returns the message that says so."""
        for sid, s in stored.sensors.items():
            t = self.tracks[sid]
            t.detector = s.detector(self.cfg.c, self.cfg.compat)
            t.eta = s.eta
            t.shape = s.shape
            t.stored = t.stored_unconfirmed = True
        cal = self.calibrator
        cal.calibration_id = max(cal.calibration_id, stored.calibration_id)
        cal.state = "calibrated" if all(t.detector is not None for t in self.tracks.values()) else "uncalibrated"
        cal.message = (f"resumed the stored calibration {stored.calibration_id} from {where}: "
                       + ", ".join(f"{s.sensor_id} eta={s.eta:.4f}" for s in stored.sensors.values())
                       + "; press B to recalibrate with nothing touching")
        log.info(cal.message)
        return cal.message

    def stored_sensors(self) -> list[StoredSensor]:
        """The calibrations to store (every sensor that has one)."""
        out = []
        for t in self.tracks.values():
            d = t.detector
            if d is not None and d.rsum is not None and d.eta is not None:
                out.append(StoredSensor(t.sensor_id, self.cfg.sensor_serials.get(t.sensor_id, ""),
                                        tuple(d.rsum.shape), d.n, d.eta, d.rsum))
        return out

    def _confirm_stored(self, t: SensorTrack, shape: tuple) -> None:
        t.stored_unconfirmed = False
        if shape == t.shape:
            return
        cal = self.calibrator
        cal.message = (f"stored calibration of {t.sensor_id} refused: made on {t.shape} frames, the sensor sends "
                       f"{shape}; recalibrate (press B with nothing touching)")
        log.error(cal.message)
        t.detector, t.eta, t.shape, t.stored = None, None, None, False
        if cal.state == "calibrated":
            cal.state = "uncalibrated"

    def on_robot_state(self, grasped: bool, grasp_id: int, now_ns: int) -> None:
        """The commander's newest robot state (for the calibration guard)."""
        self._robot = (bool(grasped), int(grasp_id), now_ns)

    def holding(self, now_ns: int) -> str | None:
        """Why the gripper seems to hold something now (a fresh robot state says grasped, or a
        sensor's fresh contact p is over ``guard_contact_p``), None if nothing says so. Without a
        fresh robot state and without a calibration there is nothing to go by: None."""
        if self.cfg.calibration_guard == "off":
            return None
        r = self._robot
        if r is not None and r[0] and now_ns - r[2] <= self.robot_max_age_ns:
            return f"the robot reports a grasp (grasp {r[1]})"
        pressed = [f"{t.sensor_id} p={t.p:.3f}" for t in self.tracks.values()
                   if t.detector is not None and t.calibration is None and self.fresh(t, now_ns)
                   and t.p > self.cfg.guard_contact_p]
        if pressed:
            return f"contact on {', '.join(pressed)} (over {self.cfg.guard_contact_p:g})"
        return None

    def start_calibration(self, sensors: list[str], reason: str, now_ns: int) -> CalibrationEvent:
        """A calibration request, through the guard."""
        return self.calibrator.start(sensors, reason, now_ns, self.holding(now_ns))

    def start_if_wanted(self, now_ns: int) -> CalibrationEvent | None:
        """``calibrate_on_start``, through the guard (and not over a stored calibration)."""
        return self.calibrator.start_if_wanted(now_ns, self.holding(now_ns))

    # ---- when a feedback is due ------------------------------------------------------------------
    def fresh_sensors(self, now_ns: int) -> set[str]:
        return {s for s, t in self.tracks.items() if self.fresh(t, now_ns)}

    def receive(self, sensor_id: str, image: np.ndarray, stamp_ns: int, now_ns: int) -> FrameOutcome:
        """One frame (as :meth:`on_frame`), and the feedback it makes due under the configured timing:

        - ``authors-code``: one per frame, computed *before* the frame counts (the authors' node
          publishes first and then processes its new frame: the message sent on frame k of a
          sensor carries that sensor's p of frame k-1);
        - ``latest``: one per frame, with every sensor's newest p;
        - ``pairs``: one per pair (:class:`FramePairer`), when the pair's last frame has counted;
          a frame that closes an incomplete pair first publishes that pair (late sensors named).
        """
        t = self.tracks[sensor_id]
        if t.shape is not None and image.shape != t.shape:
            return FrameOutcome(self.on_frame(sensor_id, image, stamp_ns, now_ns), [])
        if self.timing == "authors-code":
            fb = self.feedback(now_ns)
            use = self.on_frame(sensor_id, image, stamp_ns, now_ns)
            return FrameOutcome(use, [Publication(fb, self.take_contacts())])
        if self.timing == "latest":
            use = self.on_frame(sensor_id, image, stamp_ns, now_ns)
            return FrameOutcome(use, [Publication(self.feedback(now_ns), self.take_contacts())])
        out: list[Publication] = []
        before = self.fresh_sensors(now_ns)
        closed, member = self.pairer.frame(sensor_id, stamp_ns, now_ns, self.max_age_ns)
        if closed is not None:
            out.append(self._pair(now_ns, closed.members, before))
        use = self.on_frame(sensor_id, image, stamp_ns, now_ns)
        if member and self.pairer.complete(self.fresh_sensors(now_ns)):
            out.append(self._pair(now_ns, self.pairer.publish().members, set()))
        return FrameOutcome(use, out)

    def poll(self, now_ns: int) -> list[Publication]:
        """``pairs``: publish the open pair once it is complete (a sensor it waited for went stale) or
        has waited half a frame period for its late sensors."""
        if self.timing != "pairs" or self.pairer.open is None:
            return []
        expected = self.fresh_sensors(now_ns)
        if self.pairer.complete(expected) or now_ns >= self.pairer.due_ns():
            return [self._pair(now_ns, self.pairer.publish().members, expected)]
        return []

    def next_due_ns(self) -> int | None:
        """When :meth:`poll` may have something to publish (monotonic ns), or None."""
        return self.pairer.due_ns() if self.timing == "pairs" else None

    def _pair(self, now_ns: int, members: set[str], expected: set[str]) -> Publication:
        late = sorted(expected - members)
        if late:
            self.late_pairs += 1
        return Publication(self.feedback(now_ns, late=late), self.take_contacts())

    def take_contacts(self) -> list[Contact]:
        """The p of every sensor not yet published as contact (one contact per sensor per feedback)."""
        out = []
        for t in self.tracks.values():
            if t.contact_new:
                t.contact_new = False
                out.append(Contact(t.sensor_id, t.p, t.eta, t.stamp_ns))
        return out

    # ---- inputs -------------------------------------------------------------------------------
    def on_frame(self, sensor_id: str, image: np.ndarray, stamp_ns: int, now_ns: int) -> FrameUse:
        """One decoded frame of a sensor: ``stamp_ns`` its acquisition stamp (epoch ns), ``now_ns``
        when it arrived (monotonic ns)."""
        t = self.tracks[sensor_id]
        if t.stored_unconfirmed:
            self._confirm_stored(t, image.shape)
        if t.shape is not None and image.shape != t.shape:
            # Not the frames this sensor was calibrated on (a second sensor process at another
            # resolution, a stray publisher): rejected and counted; the calibration stays, and if
            # only such frames arrive the sensor goes stale (p = 0, flagged). A deliberate change
            # of resolution needs a recalibration, which adopts the new size.
            t.shape_rejects += 1
            t.last_reject_ns = now_ns
            if t.shape_rejects in (1, 10, 100) or t.shape_rejects % 1000 == 0:
                log.error("sensor %s: frame of shape %s rejected (calibrated on %s; %d so far); "
                          "recalibrate if the resolution changed on purpose",
                          t.sensor_id, image.shape, t.shape, t.shape_rejects)
            return "rejected"
        gap = t.last_frame_ns is not None and now_ns - t.last_frame_ns > self.max_age_ns
        t.last_frame_ns = now_ns
        t.frames += 1
        t.shape = image.shape
        t.stamp_ns = stamp_ns
        if t.calibration is not None:
            t.calibration.add(image)
            t.last_cal_frame_ns = now_ns
            t.p = 0.0
            return "calibration"
        if t.detector is None:
            t.p = 0.0
            return "uncalibrated"
        if gap:
            t.detector.reset_history()  # frames before a gap are not "consecutive"
        t.p = t.detector.step(image)
        t.contact_new = True
        return "contact"

    def on_slip(self, now_ns: int) -> None:
        """An autonomy slip event arrived (played as the slip pattern if ``slip_pattern`` is on)."""
        if self.cfg.slip_pattern:
            self._slip_ns = now_ns

    # ---- outputs ------------------------------------------------------------------------------
    def fresh(self, t: SensorTrack, now_ns: int) -> bool:
        """A frame arrived no longer than ``frame_max_age_ms`` ago (exactly that age is still fresh)."""
        return t.last_frame_ns is not None and now_ns - t.last_frame_ns <= self.max_age_ns

    def feedback(self, now_ns: int, late: list[str] | None = None) -> Feedback:
        """Algorithm 2 at ``now_ns``: p = mean of p^s (stale sensors count 0), f = log-mapped p;
        ``late``: the sensors whose newest frame stands in for their frame of the pair."""
        stale, used, ps = [], {}, []
        tracks = list(self.tracks.values())
        for t in tracks:
            if not self.fresh(t, now_ns):
                stale.append(t.sensor_id)
                ps.append(0.0)
            else:
                ps.append(t.p)
                if t.stamp_ns is not None:
                    used[t.sensor_id] = t.stamp_ns
        p = sum(ps) / len(ps)
        if self.calibrator.state == "calibrating":
            state, f = "calibrating", 0.0
        elif len(stale) == len(tracks):
            state, f = "stale", 0.0
        elif all(t.detector is None for t in tracks):
            state, f = "uncalibrated", 0.0
        else:
            # Uncalibrated sensors contribute p = 0 (their p is held at 0 in on_frame).
            state = "active"
            f = authors_amplitude(ps) if self.cfg.compat == "authors-code" else feedback_amplitude(p, self.cfg.alpha)
        if state != "active":
            p = 0.0
        pattern = "continuous"
        if state == "active" and self._slip_ns is not None:
            age_ns = now_ns - self._slip_ns
            if age_ns < ms_to_ns(self.cfg.slip_pattern_ms):
                # A distinct pattern: full-amplitude pulses, on/off every slip_pulse_ms.
                pattern = "slip"
                f = 1.0 if (age_ns // ms_to_ns(self.cfg.slip_pulse_ms)) % 2 == 0 else 0.0
            else:
                self._slip_ns = None
        return Feedback(amplitude=min(1.0, max(0.0, f)), frequency=self.cfg.frequency if f > 0 else 0.0,
                        p=min(1.0, p), state=state, pattern=pattern, frame_stamps_ns=used, stale_sensors=stale,
                        late_sensors=list(late or []))

    def flags(self, now_ns: int) -> list[str]:
        """Health flags: ``calibration:<state>``, ``calibration:resumed`` (a stored calibration is in use),
        ``calibration:under_load`` (made while holding, guard ``flag``), ``<id>:no_frames``, ``<id>:stale``, ``<id>:wrong_shape``."""
        flags = []
        if self.calibrator.state in ("uncalibrated", "failed"):
            flags.append(f"calibration:{self.calibrator.state}")
        if any(t.stored for t in self.tracks.values()):
            flags.append("calibration:resumed")
        if self.calibrator.under_load and self.calibrator.state in ("calibrating", "calibrated"):
            flags.append("calibration:under_load")
        for t in self.tracks.values():
            if t.last_frame_ns is None:
                flags.append(f"{t.sensor_id}:no_frames")
            elif now_ns - t.last_frame_ns > self.max_age_ns:
                flags.append(f"{t.sensor_id}:stale")
            if t.last_reject_ns is not None and now_ns - t.last_reject_ns < WRONG_SHAPE_FLAG_NS:
                flags.append(f"{t.sensor_id}:wrong_shape")
        return flags
