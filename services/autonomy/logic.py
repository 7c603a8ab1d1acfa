"""Algorithm 3 (partial autonomy for slip prevention) as pure logic: no Zenoh, no clock of its own.

The service feeds it what it knows (per-sensor touch p against the background and eta from the
haptics service, tactile frames, whether the robot allows autonomy, whether any input is stale)
and publishes what it returns. Times are passed in: monotonic simulated ns (``now_ns``), so the
stale rules and the tightening timeout are decided, and tested, on a fake clock. One detector
implementation: :class:`VariationDetector` from the tactile library, used here with the
*slippage* reference image R̄ instead of the background.

:class:`InputWatch` says which inputs are stale: tactile frames, haptics contact and robot state
each have a max age (default 100 / 150 / 100 ms); an input is stale when its newest sample
arrived longer ago than that (exactly the max age is still fresh) or never arrived. An input the
service does not listen to (paused) is not judged; once resumed its age counts from the resume.

Frames are used only while a grasp is referenced or monitored (:attr:`SlipPrevention.wants_frames`):
the rest of the time (idle, disabled, stale) the service does not even receive them, so an idle
autonomy decodes nothing of 230 KB per frame; touch is decided on the haptics contact, which is
computed from the same frames.

States of :class:`SlipPrevention`:
- ``disabled``: switched off (config, controller button, query);
- ``idle``: waiting for touch on both sensors (p1 > eps_t and p2 > eps_t) with autonomy allowed;
- ``referencing``: collecting N frames per sensor for the slippage references R̄^s;
- ``monitoring``: p̄^s against R̄^s each frame; p̄^s > zeta on either sensor is a slip: request a
  tightening of delta_s, #slip += 1, zeta = 2^#slip eps_t, then new references;
- ``tightening``: waiting for the gripper to finish the requested tightening before the new
  references (a reference taken while the fingers move would capture the motion), at most
  ``tighten_timeout_ms``;
- ``stale``: an input went stale: deactivated, never acts; back to ``idle`` when data returns.

Opening the gripper (the operator's side trigger; the commander then reports autonomy not
allowed) deactivates it; the next grasp starts again at #slip = 0.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from t2h.services.tactile.detector import ReferenceAccumulator, VariationDetector

NS_PER_MS = 1_000_000


def ms_to_ns(ms: float) -> int:
    return round(ms * NS_PER_MS)


@dataclass(frozen=True)
class AutonomyParams:
    eps_t: float = 0.01
    n_reference: int = 10
    c: int = 2
    delta_s_m: float = 0.001
    max_slips: int = 10
    tighten_timeout_ms: float = 1000.0


class InputWatch:
    """The arrival time of each input's newest sample, and which are stale at a given time.

    Inputs, in the order a stale message names them: ``<sensor> frames`` and ``<sensor> contact``
    for every sensor, then ``robot state``. Times are monotonic simulated ns.
    """

    def __init__(self, sensors: list[str], frame_max_age_ms: float = 100.0, contact_max_age_ms: float = 150.0,
                 robot_max_age_ms: float = 100.0):
        self.max_age_ns: dict[str, int] = {}
        for s in sensors:
            self.max_age_ns[f"{s} frames"] = ms_to_ns(frame_max_age_ms)
        for s in sensors:
            self.max_age_ns[f"{s} contact"] = ms_to_ns(contact_max_age_ms)
        self.max_age_ns["robot state"] = ms_to_ns(robot_max_age_ms)
        self.last_ns: dict[str, int | None] = {name: None for name in self.max_age_ns}
        self.paused: set[str] = set()

    def pause(self, name: str) -> None:
        """The service stopped listening to ``name``: it is not judged until :meth:`resume`."""
        self._known(name)
        self.paused.add(name)

    def resume(self, name: str, now_ns: int) -> None:
        """Listening again from ``now_ns``: stale if no sample arrives within its max age from now."""
        self._known(name)
        self.paused.discard(name)
        self.last_ns[name] = now_ns

    def _known(self, name: str) -> None:
        if name not in self.last_ns:
            raise KeyError(f"unknown input {name!r} (known: {', '.join(self.last_ns)})")

    def seen(self, name: str, t_ns: int) -> None:
        """A valid sample of input ``name`` arrived at ``t_ns``."""
        self._known(name)
        last = self.last_ns[name]
        self.last_ns[name] = t_ns if last is None else max(last, t_ns)

    def fresh(self, name: str, now_ns: int) -> bool:
        if name in self.paused:
            return True  # not listened to: not judged
        last = self.last_ns[name]
        return last is not None and now_ns - last <= self.max_age_ns[name]

    def stale(self, now_ns: int) -> list[str]:
        """The inputs stale at ``now_ns`` (empty: every input is fresh)."""
        return [name for name in self.max_age_ns if not self.fresh(name, now_ns)]


@dataclass
class Slip:
    sensor_id: str
    p_bar: float
    zeta: float
    slip_count: int
    stamp_ns: int


@dataclass
class SensorSlipState:
    eta: float | None = None
    c: int | None = None  # the haptics service's c and compat for this eta (None: the autonomy's own c)
    compat: str = "paper"
    touch_p: float = 0.0
    acc: ReferenceAccumulator | None = None
    detector: VariationDetector | None = None
    p_bar: float = 0.0


@dataclass
class SlipPrevention:
    sensors: list[str]
    params: AutonomyParams = field(default_factory=AutonomyParams)
    enabled: bool = True

    def __post_init__(self):
        self.s: dict[str, SensorSlipState] = {sid: SensorSlipState() for sid in self.sensors}
        self.state = "idle" if self.enabled else "disabled"
        self.slip_count = 0
        self.grasp_id = 0
        self.message = ""
        self.tighten_requested_at_width: float | None = None
        self._allowed = True
        self._fresh = True
        self._gave_up_grasp: int | None = None
        self._now_ns: int | None = None
        self._tighten_since_ns: int | None = None

    # ---- derived -----------------------------------------------------------------------------
    @property
    def zeta(self) -> float:
        """zeta = 2^#slip * eps_t (Algorithm 3, lines 5 and 14)."""
        return min(1.0, (2 ** self.slip_count) * self.params.eps_t)

    @property
    def active(self) -> bool:
        return self.state in ("referencing", "monitoring", "tightening")

    @property
    def wants_frames(self) -> bool:
        """Frames are used (references, monitoring, the re-references after a tightening)."""
        return self.enabled and self.active

    # ---- control -----------------------------------------------------------------------------
    def set_enabled(self, enabled: bool) -> None:
        if enabled == self.enabled:
            return
        self.enabled = enabled
        self._deactivate("disabled" if not enabled else "idle", "disabled" if not enabled else "enabled")

    def _deactivate(self, state: str, why: str) -> None:
        for st in self.s.values():
            st.acc, st.detector, st.p_bar = None, None, 0.0
        self.slip_count = 0
        self.state = state
        self.message = why
        self.tighten_requested_at_width = None
        self._tighten_since_ns = None

    def frame_error(self, sensor_id: str, error: Exception) -> None:
        """A frame the detector cannot take (e.g. its size changed mid-grasp): back to idle."""
        self._deactivate("idle", f"sensor {sensor_id}: {error}")

    def _start_references(self) -> None:
        for st in self.s.values():
            st.acc = ReferenceAccumulator(self.params.n_reference)
            st.detector = None
        self.state = "referencing"
        self._tighten_since_ns = None

    # ---- inputs ------------------------------------------------------------------------------
    def on_inputs(self, *, fresh: bool, allowed: bool, grasp_id: int, why_stale: str = "",
                  now_ns: int | None = None) -> None:
        """Called every loop with the freshness of every input (see :class:`InputWatch`) and the
        commander's permission; ``now_ns`` (monotonic ns) times a tightening that starts in this step."""
        self._allowed, self._fresh = allowed, fresh
        self._now_ns = now_ns
        if not self.enabled:
            return
        if not fresh:
            if self.state != "stale":
                self._deactivate("stale", f"stale input: {why_stale}; deactivated")
            return
        if self.state == "stale":
            self._deactivate("idle", "inputs fresh again; waiting for two-sided touch")
        if not allowed:
            if self.active:
                self._deactivate("idle", "gripper opened by the operator; deactivated until the next grasp")
            return
        if grasp_id != self.grasp_id:
            if self.active:
                self._deactivate("idle", f"new grasp {grasp_id}")
            self.grasp_id = grasp_id

    def on_contact(self, sensor_id: str, p: float, eta: float | None, c: int | None = None,
                   compat: str | None = None) -> None:
        """The haptics service's p^s (against the background) and eta^s for one sensor, with the c and
        compat that eta was computed with (so the slip detector is exactly the haptics detector)."""
        st = self.s.get(sensor_id)
        if st is None:
            return
        st.touch_p = p
        if eta is not None:
            st.eta = eta
            st.c = c
            st.compat = compat or "paper"
        if self.active and all(x.touch_p <= self.params.eps_t for x in self.s.values()):
            self._deactivate("idle", "contact lost on both sensors; waiting for the next grasp")
            return
        if self.state == "idle" and self.enabled and self._allowed and self._fresh \
                and self._gave_up_grasp != self.grasp_id and all(
                x.touch_p > self.params.eps_t and x.eta is not None for x in self.s.values()):
            self.slip_count = 0
            self.message = "touch on both sensors: taking slippage references"
            self._start_references()

    def on_gripper(self, width_m: float, speed_mps: float) -> None:
        """While tightening, wait until the gripper has moved and stopped, then re-reference."""
        if self.state != "tightening":
            return
        start = self.tighten_requested_at_width
        moved = start is None or abs(start - width_m) >= 0.5 * self.params.delta_s_m
        if moved and abs(speed_mps) < 1e-4:
            self.message = "tightened: taking new slippage references"
            self._start_references()

    def tightening_timeout(self) -> None:
        """The gripper did not report the tightening in time (e.g. it is blocked): re-reference anyway."""
        if self.state == "tightening":
            self.message = "tightening not observed in time: taking new slippage references"
            self._start_references()

    def check_tightening(self, now_ns: int) -> None:
        """Re-reference anyway once a tightening has been waited for longer than ``tighten_timeout_ms``."""
        since = self._tighten_since_ns
        if self.state == "tightening" and since is not None and \
                now_ns - since > ms_to_ns(self.params.tighten_timeout_ms):
            self.tightening_timeout()

    def on_frame(self, sensor_id: str, image: np.ndarray, stamp_ns: int, gripper_width_m: float | None = None
                 ) -> Slip | None:
        """One tactile frame; returns a :class:`Slip` when one is detected (request a tightening)."""
        st = self.s.get(sensor_id)
        if st is None or not self.enabled:
            return None
        if self.state == "referencing" and st.acc is not None and st.detector is None:
            if st.acc.add(image):
                det = VariationDetector(c=st.c or self.params.c, compat=st.compat)
                det.set_eta(st.eta)
                det.set_reference(st.acc)
                st.detector = det
            if all(x.detector is not None for x in self.s.values()):
                self.state = "monitoring"
                self.message = f"monitoring (#slip={self.slip_count}, zeta={self.zeta:.3f})"
            return None
        if self.state != "monitoring" or st.detector is None:
            return None
        if (2 ** self.slip_count) * self.params.eps_t >= 1.0:
            # p_bar is a fraction of pixels: once zeta reaches 1 no further slip can be detected. Say so
            # instead of monitoring silently (with eps_t = 0.01 this is after 7 slips).
            self._gave_up_grasp = self.grasp_id
            self._deactivate("idle", f"zeta = 2^{self.slip_count} * eps_t >= 1 after {self.slip_count} slips: no "
                                     "further slip is detectable; idle until the next grasp")
            return None
        st.p_bar = st.detector.step(image)
        zeta = self.zeta
        if st.p_bar > zeta:
            if self.slip_count >= self.params.max_slips:
                self._gave_up_grasp = self.grasp_id
                self._deactivate("idle", f"{self.slip_count} slips in this grasp: giving up until the next grasp")
                return None
            self.slip_count += 1
            slip = Slip(sensor_id, st.p_bar, zeta, self.slip_count, stamp_ns)
            self.state = "tightening"
            self.tighten_requested_at_width = gripper_width_m
            self._tighten_since_ns = self._now_ns
            self.message = f"slip on {sensor_id}: p_bar={st.p_bar:.4f} > zeta={zeta:.3f}; tightening"
            return slip
        return None
