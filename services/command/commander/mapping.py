"""The teleoperation mapping of Section IV-B: controller state -> end-effector twist + gripper intent.

Pure logic (no Zenoh, no hardware): the commander feeds it one :class:`~schemas.messages.ControllerState`
at a time and acts on what it returns.

- Deadman (A on the configured hand): while held, the controller's linear and angular velocities go
  through a sliding-window mean of length ``w``, each component is clamped to ``[-v_max, v_max]`` and
  components with magnitude below ``v_min`` are zeroed. On release: one zero twist, window cleared.
- Back (index) trigger held: close the gripper at ``v_g``; side (grip) trigger held: open it; both
  released: stop at the current width, so the operator modulates the closure. Edge-triggered, as in
  the authors' code: the commander sends a gripper command only when this intent changes.
- B press edge: tactile calibration request. A configurable button's press edge (possibly on the
  other hand): toggle the partial autonomy.

``compat="paper"`` orders the filter as the paper describes it (mean, then clamp, then deadband);
``compat="authors-code"`` as the authors' node did (deadband and clamp on each sample, then the
window mean is sent).

Safety choices (documented, configurable): a control does nothing until it has been seen released
once (``require_release_on_start``), so a button held while the commander starts, or while the link
was down (:meth:`TeleopMapping.reset`), must be released and pressed again before it acts.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Literal

from pydantic import Field, field_validator, model_validator

from t2h.schemas.messages import ControllerState
from t2h.schemas.types import ZERO3, Vec3
from t2h.services.runtime.config import Frozen

ZERO: Vec3 = ZERO3
GripperIntent = Literal["none", "close", "open", "stop"]

#: Controls a toggle can be bound to: ``<hand>.<control>``.
CONTROLS = ("button_a", "button_b", "index_trigger", "grip_trigger", "thumbstick_up", "thumbstick_down",
            "thumbstick_left", "thumbstick_right")


class MappingConfig(Frozen):
    """Table ``[commander.mapping]``. Defaults are the paper's parameters (Section V, implementation details)."""

    hand: Literal["left", "right"] = Field("right", description="controller that drives the robot (paper: right)")
    compat: Literal["paper", "authors-code"] = Field(
        "paper", description="'paper' = mean -> clamp -> deadband; 'authors-code' = deadband+clamp per sample -> mean")
    window: int = Field(5, ge=1, le=1000, description="sliding-window length w of the velocity mean [samples] (paper: 5)")
    v_lin_max_mps: float = Field(0.1, gt=0, le=1.7, description="per-component linear velocity bound [m/s] (paper: 0.1)")
    v_ang_max_radps: float = Field(1.0, gt=0, le=2.5, description="per-component angular velocity bound [rad/s] (paper: 1)")
    v_lin_min_mps: float = Field(0.005, ge=0, description="linear components below this are zeroed [m/s] (paper: 0.005)")
    v_ang_min_radps: float = Field(0.05, ge=0, description="angular components below this are zeroed [rad/s] (paper: 0.05)")
    close_speed_mps: float = Field(0.005, gt=0, le=0.1, description="gripper closing speed v_g [m/s] (paper: 0.005)")
    open_speed_mps: float = Field(0.01, gt=0, le=0.1, description="gripper opening speed [m/s] (authors' code: 0.01)")
    trigger_threshold: float = Field(0.5, gt=0, le=1, description="a trigger counts as pressed at or above this [0..1]")
    trigger_hysteresis: float = Field(0.05, ge=0, lt=0.5, description="released again below threshold - this [0..1]")
    thumbstick_threshold: float = Field(0.7, gt=0, le=1, description="a thumbstick direction counts as pressed above this")
    calibrate_on_b: bool = Field(True, description="B (Y on the left hand) press edge requests a tactile calibration")
    calibrate_while_deadman: bool = Field(
        False, description="also on B while A is held (Quest2ROS re-aligns its frame on A+B: off by default)")
    autonomy_toggle: str = Field(
        "left.button_a", description="'<hand>.<control>' whose press edge toggles the autonomy, or 'none'")
    require_release_on_start: bool = Field(
        True, description="a control held when first seen must be released before it acts (safety)")

    @model_validator(mode="after")
    def _check(self) -> "MappingConfig":
        if self.v_lin_min_mps >= self.v_lin_max_mps or self.v_ang_min_radps >= self.v_ang_max_radps:
            raise ValueError("deadbands must be below the velocity bounds")
        if self.trigger_hysteresis >= self.trigger_threshold:
            raise ValueError("trigger_hysteresis must be below trigger_threshold")
        return self

    @field_validator("autonomy_toggle")
    @classmethod
    def _toggle(cls, v: str) -> str:
        if v == "none":
            return v
        hand, _, control = v.partition(".")
        if hand not in ("left", "right") or control not in CONTROLS:
            raise ValueError(f"autonomy_toggle must be 'none' or '<left|right>.<{'|'.join(CONTROLS)}>', got {v!r}")
        return v

    @property
    def toggle_binding(self) -> tuple[str, str] | None:
        if self.autonomy_toggle == "none":
            return None
        hand, _, control = self.autonomy_toggle.partition(".")
        return hand, control


@dataclass(frozen=True)
class TeleopCommand:
    """What the operator's hand asks for after the mapping (one per control-hand sample)."""

    linear_mps: Vec3 = ZERO
    angular_radps: Vec3 = ZERO
    deadman: bool = False
    gripper: GripperIntent = "none"
    gripper_speed_mps: float = 0.0
    gripper_changed: bool = False  # the intent differs from the previous sample's: send it once


@dataclass(frozen=True)
class MappingOutput:
    """Result of one sample: ``command`` is None for a sample of the other hand (events only)."""

    command: TeleopCommand | None = None
    events: tuple[str, ...] = field(default_factory=tuple)  # "calibrate", "toggle_autonomy", "deadman_released"


def clamp(v: float, bound: float) -> float:
    return bound if v > bound else -bound if v < -bound else v


def deadband(v: float, vmin: float) -> float:
    return 0.0 if abs(v) < vmin else v


def shape(vec: Vec3, vmax: float, vmin: float) -> Vec3:
    """Clamp then deadband each component."""
    return tuple(deadband(clamp(c, vmax), vmin) for c in vec)  # type: ignore[return-value]


class _Button:
    """Edge detector with hysteresis and the 'seen released' arming rule."""

    __slots__ = ("on", "off", "pressed", "armed")

    def __init__(self, on: float, off: float, armed: bool):
        self.on, self.off = on, off
        self.pressed = False
        self.armed = armed  # False: a press does not count until a release has been seen

    def update(self, value: float) -> bool:
        """Feed the analogue value (1.0/0.0 for buttons); return True on an armed press edge."""
        was = self.pressed
        self.pressed = value >= self.on if not was else value >= self.off
        if not self.pressed:
            self.armed = True
            return False
        return (not was) and self.armed

    @property
    def active(self) -> bool:
        """Held and armed (a held-through-reset control stays inactive until released)."""
        return self.pressed and self.armed

    def disarm(self) -> None:
        self.armed = False


class TeleopMapping:
    """The mapping of Section IV-B, fed one :class:`ControllerState` at a time."""

    def __init__(self, cfg: MappingConfig | None = None):
        self.cfg = cfg or MappingConfig()
        c = self.cfg
        armed = not c.require_release_on_start
        self._lin: collections.deque[Vec3] = collections.deque(maxlen=c.window)
        self._ang: collections.deque[Vec3] = collections.deque(maxlen=c.window)
        t_on, t_off = c.trigger_threshold, c.trigger_threshold - c.trigger_hysteresis
        s_on = c.thumbstick_threshold
        self._buttons: dict[tuple[str, str], _Button] = {}
        for hand in ("left", "right"):
            for control in CONTROLS:
                if control.endswith("_trigger"):
                    on, off = t_on, t_off
                elif control.startswith("thumbstick"):
                    on, off = s_on, s_on * 0.8
                else:
                    on, off = 0.5, 0.5
                self._buttons[(hand, control)] = _Button(on, off, armed)
        self._deadman = False
        self._gripper: GripperIntent = "none"

    # ---- state -----------------------------------------------------------------------------
    @property
    def deadman(self) -> bool:
        return self._deadman

    @property
    def gripper(self) -> GripperIntent:
        return self._gripper

    def reset(self, require_release: bool = True) -> None:
        """Forget the window and the deadman (link lost, E-stop reset); held controls must be re-pressed."""
        self._lin.clear()
        self._ang.clear()
        self._deadman = False
        if self._gripper in ("close", "open"):
            self._gripper = "stop"
        if require_release:
            for b in self._buttons.values():
                if b.pressed:
                    b.disarm()

    # ---- the mapping -----------------------------------------------------------------------
    def step(self, cs: ControllerState) -> MappingOutput:
        c = self.cfg
        events: list[str] = []
        edges = self._update_buttons(cs)
        binding = c.toggle_binding
        if binding is not None and binding in edges:
            events.append("toggle_autonomy")
        if cs.hand != c.hand:
            return MappingOutput(None, tuple(events))

        hand = cs.hand
        deadman_now = self._buttons[(hand, "button_a")].active
        if c.calibrate_on_b and (hand, "button_b") in edges and (c.calibrate_while_deadman or not deadman_now):
            events.append("calibrate")

        if deadman_now:
            lin, ang = self._filter(cs.linear_mps, cs.angular_radps)
        else:
            lin, ang = ZERO, ZERO
            if self._deadman:
                # A released: exactly one zero twist is what the authors send; the window starts afresh.
                events.append("deadman_released")
                self._lin.clear()
                self._ang.clear()
        self._deadman = deadman_now

        before = self._gripper
        self._gripper = self._gripper_intent(hand)
        speed = c.close_speed_mps if self._gripper == "close" else c.open_speed_mps if self._gripper == "open" else 0.0
        cmd = TeleopCommand(lin, ang, deadman_now, self._gripper, speed, gripper_changed=self._gripper != before)
        return MappingOutput(cmd, tuple(events))

    def _update_buttons(self, cs: ControllerState) -> set[tuple[str, str]]:
        sx, sy = cs.thumbstick
        values = {
            "button_a": 1.0 if cs.button_a else 0.0,
            "button_b": 1.0 if cs.button_b else 0.0,
            "index_trigger": cs.index_trigger,
            "grip_trigger": cs.grip_trigger,
            "thumbstick_up": sy,
            "thumbstick_down": -sy,
            "thumbstick_left": -sx,
            "thumbstick_right": sx,
        }
        edges = set()
        for control, value in values.items():
            if self._buttons[(cs.hand, control)].update(value):
                edges.add((cs.hand, control))
        return edges

    def _gripper_intent(self, hand: str) -> GripperIntent:
        # Open wins over close when both are held: it can only release force on the object.
        if self._buttons[(hand, "grip_trigger")].active:
            return "open"
        if self._buttons[(hand, "index_trigger")].active:
            return "close"
        return "stop" if self._gripper != "none" else "none"

    def _filter(self, lin: Vec3, ang: Vec3) -> tuple[Vec3, Vec3]:
        c = self.cfg
        if c.compat == "authors-code":
            self._lin.append(shape(lin, c.v_lin_max_mps, c.v_lin_min_mps))
            self._ang.append(shape(ang, c.v_ang_max_radps, c.v_ang_min_radps))
            return _mean(self._lin), _mean(self._ang)
        self._lin.append(tuple(float(v) for v in lin))  # type: ignore[arg-type]
        self._ang.append(tuple(float(v) for v in ang))  # type: ignore[arg-type]
        return (shape(_mean(self._lin), c.v_lin_max_mps, c.v_lin_min_mps),
                shape(_mean(self._ang), c.v_ang_max_radps, c.v_ang_min_radps))


def _mean(window: collections.deque) -> Vec3:
    n = len(window)
    if n == 0:
        return ZERO
    return (sum(v[0] for v in window) / n, sum(v[1] for v in window) / n, sum(v[2] for v in window) / n)
