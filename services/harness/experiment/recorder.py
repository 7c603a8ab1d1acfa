"""What one run measured, from the Zenoh streams (never from the operator's own account).

- duration: first deadman press -> the object rests in the bowl, released [s];
- minimum gripper opening while the object is in the fingers [m] (the paper's compression proxy);
- #slip: the autonomy's slip events; also drops, slip onsets, damage, the largest grip force;
- stalls: gaps in the commander's 100 Hz robot state longer than :data:`STALL_S`, i.e. the machine
  did not give the processes their time (the fast clock ran on while they stood still).

All times are message stamps (simulated ns). The :class:`Recorder` listens through runtime
Collectors whose callbacks only update running aggregates under a lock (no Zenoh calls). With
``keep_trace`` it also keeps the run's time series (f, gripper opening, grip force, the object's
slide in the fingers, tightenings) for the figures of the experiment and the demo.
"""
from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass, field

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, GraspTighten, HapticFeedback, ObjectState, RobotState, SlipEvent
from t2h.services.runtime.collect import Collector

from .protocol import ROBOT, RunSpec

#: A gap in the commander's 100 Hz robot state longer than this (simulated s) means the machine did
#: not give the processes their time: the fast clock ran on while they stood still.
STALL_S = 1.0


@dataclass
class RunResult:
    spec: RunSpec
    success: bool = False
    duration_s: float | None = None
    min_opening_m: float | None = None
    slips: int = 0
    tightens: int = 0  # the autonomy's tightening requests (GraspTighten)
    drops: int = 0
    slip_onsets: int = 0
    damaged: bool = False
    max_force_n: float = 0.0
    operator: dict = field(default_factory=dict)
    exit_codes: dict = field(default_factory=dict)
    wall_s: float = 0.0
    speed: float = 1.0
    error: str = ""
    retried: str = ""  # set if the run was repeated (a long-lived process died, or the machine stalled it)
    stalls: int = 0
    max_gap_s: float = 0.0
    #: Times the haptic feedback went stale while the object was held (a sensor's frames late: the
    #: machine, not the task; the operator feels f drop to 0). Recorded; the demo repeats such a run.
    stale_feedback: int = 0

    def row(self) -> dict:
        d = dataclasses.asdict(self.spec)
        d.update({k: v for k, v in dataclasses.asdict(self).items() if k not in ("spec",)})
        return d


class Recorder:
    """Collects one run's measurements (see the module docstring); :meth:`reset` before each run."""

    def __init__(self, session, keep_trace: bool = False):
        self.lock = threading.Lock()
        self.keep_trace = keep_trace
        self.reset()
        # keep=1: the collectors' own lists stay short; the running aggregates are kept here.
        self._cols = [
            Collector(session, keys.controller_state(ROBOT, "right"), ControllerState, keep=1, on_message=self._on_ctl),
            Collector(session, keys.robot_state(ROBOT), RobotState, keep=1, on_message=self._on_robot),
            Collector(session, keys.sim_object(ROBOT), ObjectState, keep=1, on_message=self._on_object),
            Collector(session, keys.slip_event(ROBOT), SlipEvent, keep=1, on_message=self._on_slip),
            Collector(session, keys.haptic_feedback(ROBOT), HapticFeedback, keep=1, on_message=self._on_feedback),
            Collector(session, keys.grasp_tighten(ROBOT), GraspTighten, keep=1, on_message=self._on_tighten),
        ]

    def reset(self, keep_trace: bool | None = None) -> None:
        with self.lock:
            if keep_trace is not None:
                self.keep_trace = keep_trace
            self.active = False
            self.t_first_ctl: int | None = None
            self.t_start: int | None = None
            self.t_end: int | None = None
            self.held = False
            self.min_open: float | None = None
            self.slip_events: list[SlipEvent] = []
            self.drops: list[int] = []
            self.slip_onsets: list[int] = []
            self.dropped = False
            self.slipping = False
            self.damaged = False
            self.max_force = 0.0
            self.f: float = 0.0
            self.width: float | None = None
            self.t_last: int | None = None
            self.stalls = 0  # robot-state gaps longer than STALL_S (the machine starved a process)
            self.stale_feedback = 0  # feedback turning stale (a sensor's frames late) while held
            self._fb_stale = False
            self.max_gap_s = 0.0
            self.trace: list[tuple[int, float]] = []
            # with keep_trace: (stamp, gripper width [m]); (stamp, grip force [N], slide [m], held, dropped)
            self.width_trace: list[tuple[int, float]] = []
            self.object_trace: list[tuple[int, float, float, bool, bool]] = []
            self.tightens: list[int] = []

    def start(self) -> None:
        with self.lock:
            self.active = True

    def stop(self) -> None:
        with self.lock:
            self.active = False

    @property
    def errors(self) -> int:
        """Undecodable samples on the recorded keys since the start."""
        return sum(c.errors for c in self._cols)

    # ---- callbacks (Zenoh threads: record only) -------------------------------------------------
    def _on_ctl(self, m: ControllerState, _t: float) -> None:
        if not self.active:
            return
        with self.lock:
            if self.t_first_ctl is None:
                self.t_first_ctl = m.header.stamp_ns
            if m.button_a and self.t_start is None:
                self.t_start = m.header.stamp_ns

    def _on_robot(self, m: RobotState, _t: float) -> None:
        if not self.active:
            return
        with self.lock:
            self.width = m.gripper_width_m
            if self.t_last is not None and self.t_start is not None and self.t_end is None:
                gap = (m.header.stamp_ns - self.t_last) / 1e9
                self.max_gap_s = max(self.max_gap_s, gap)
                if gap > STALL_S:
                    self.stalls += 1
            self.t_last = m.header.stamp_ns
            if self.keep_trace and self.t_first_ctl is not None:
                self.width_trace.append((m.header.stamp_ns, m.gripper_width_m))
            if self.held and self.t_start is not None and self.t_end is None:
                self.min_open = m.gripper_width_m if self.min_open is None else min(self.min_open, m.gripper_width_m)

    def _on_object(self, m: ObjectState, _t: float) -> None:
        if not self.active:
            return
        with self.lock:
            self.held = m.held
            if m.dropped and not self.dropped:
                self.drops.append(m.header.stamp_ns)
            if m.slipping and not self.slipping:
                self.slip_onsets.append(m.header.stamp_ns)
            self.dropped, self.slipping = m.dropped, m.slipping
            self.damaged = self.damaged or m.damaged
            self.max_force = max(self.max_force, m.max_force_n)
            if self.keep_trace and self.t_first_ctl is not None:
                self.object_trace.append((m.header.stamp_ns, m.grip_force_n, m.slip_m, m.held, m.dropped))
            if m.in_bowl and not m.held and self.t_start is not None and self.t_end is None:
                self.t_end = m.header.stamp_ns

    def _on_slip(self, m: SlipEvent, _t: float) -> None:
        if not self.active:
            return
        with self.lock:
            self.slip_events.append(m)

    def _on_tighten(self, m: GraspTighten, _t: float) -> None:
        if not self.active:
            return
        with self.lock:
            self.tightens.append(m.header.stamp_ns)

    def _on_feedback(self, m: HapticFeedback, _t: float) -> None:
        if not self.active:
            return
        with self.lock:
            self.f = m.amplitude
            stale = bool(m.stale_sensors) or m.state == "stale"
            if stale and not self._fb_stale and self.t_first_ctl is not None and self.held:
                self.stale_feedback += 1
            self._fb_stale = stale
            if self.keep_trace and self.t_first_ctl is not None:
                self.trace.append((m.header.stamp_ns, m.amplitude))

    # ---- results ------------------------------------------------------------------------------
    def measure(self, res: RunResult) -> None:
        """Fill ``res`` with this run's measurements."""
        with self.lock:
            if self.t_start is not None and self.t_end is not None:
                res.duration_s = (self.t_end - self.t_start) / 1e9
            res.min_opening_m = self.min_open
            res.slips = len(self.slip_events)
            res.tightens = len(self.tightens)
            res.drops = len(self.drops)
            res.slip_onsets = len(self.slip_onsets)
            res.damaged = self.damaged
            res.max_force_n = round(self.max_force, 3)
            res.stalls, res.max_gap_s = self.stalls, round(self.max_gap_s, 3)
            res.stale_feedback = self.stale_feedback

    def feedback_trace(self, label: str) -> dict:
        """f over the run and its events, in s since the operator's first controller state; also the
        gripper opening [m] (``width_t_s``, ``width_m``) and the object in the fingers (``object_t_s``,
        ``grip_force_n``, ``slide_m``, ``held``, ``dropped``) and the tightenings (``tightens_s``)."""
        with self.lock:
            t0 = self.t_first_ctl or (self.trace[0][0] if self.trace else 0)

            def s(t: int) -> float:
                return round((t - t0) / 1e9, 4)

            return {
                "label": label,
                "t_s": [s(t) for t, _ in self.trace],
                "f": [round(v, 4) for _, v in self.trace],
                "width_t_s": [s(t) for t, _ in self.width_trace],
                "width_m": [round(w, 6) for _, w in self.width_trace],
                "object_t_s": [s(o[0]) for o in self.object_trace],
                "grip_force_n": [round(o[1], 4) for o in self.object_trace],
                "slide_m": [round(o[2], 6) for o in self.object_trace],
                "held": [o[3] for o in self.object_trace],
                "dropped": [o[4] for o in self.object_trace],
                "tightens_s": [s(t) for t in self.tightens],
                "slip_events_s": [round((e.header.stamp_ns - t0) / 1e9, 3) for e in self.slip_events],
                "drops_s": [round((t - t0) / 1e9, 3) for t in self.drops],
                "slip_onsets_s": [round((t - t0) / 1e9, 3) for t in self.slip_onsets],
                "t_start_s": round((self.t_start - t0) / 1e9, 3) if self.t_start else None,
                "t_end_s": round((self.t_end - t0) / 1e9, 3) if self.t_end else None,
            }

    def close(self) -> None:
        for c in self._cols:
            c.close()
