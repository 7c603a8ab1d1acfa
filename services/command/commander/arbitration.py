"""Arbitration and safety of the commander: who may move the arm and the gripper, and how far.

Pure logic (no Zenoh, no hardware), stepped once per control cycle by the commander with the
newest mapped operator command, the robot's measured state and the autonomy's tightening requests.
It decides what is actually applied, whatever the senders did:

- operator twist only while the deadman is held and the operator stream is fresh (watchdog),
  per-component limits re-applied, and outward motion stopped at the workspace box;
- a latched E-stop: zero twist, gripper stopped, until an explicit reset;
- the gripper: the operator's edges (close / open / stop), and the autonomy's tightening, which
  only narrows the gripper of an active grasp, never moves the arm, is refused for a grasp id that
  is not the current one, and is disabled by the operator's open until the next grasp.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from pydantic import Field, model_validator

from t2h.schemas.messages import GraspTighten
from t2h.schemas.types import Vec3
from t2h.services.runtime.config import Frozen

from .mapping import ZERO, GripperIntent, TeleopCommand

Mode = Literal["idle", "teleop", "watchdog", "estop", "stopped", "error"]


class SafetyConfig(Frozen):
    """Table ``[commander.safety]``: limits the commander enforces whatever the sender did."""

    watchdog_timeout_ms: float = Field(
        100.0, gt=0, le=10000, description="no fresh controller state for this long: zero twist, gripper holds [ms]")
    max_linear_mps: float = Field(0.1, gt=0, le=1.7, description="hard per-component linear limit [m/s] (paper: 0.1)")
    max_angular_radps: float = Field(1.0, gt=0, le=2.5, description="hard per-component angular limit [rad/s] (paper: 1)")
    max_gripper_speed_mps: float = Field(0.1, gt=0, le=0.2, description="hard gripper speed limit [m/s] (Franka Hand)")
    workspace_min_m: Vec3 = Field(
        (0.2, -0.5, 0.02), description="workspace box, lower corner in the base frame [m] (Panda table space)")
    workspace_max_m: Vec3 = Field(
        (0.8, 0.5, 0.8), description="workspace box, upper corner in the base frame [m]")
    rearm_after_watchdog: bool = Field(
        True, description="after a watchdog stop, held controls must be released and pressed again")
    estop_on_start: bool = Field(False, description="start with the E-stop latched (reset it to move)")
    max_command_stamp_age_ms: float = Field(
        0.0, ge=0, description="drop controller samples whose acquisition stamp is older than this [ms]; 0 = off. "
        "Needs the bridge's and the commander's clocks in sync (chrony/PTP): after a WAN stall, a burst of "
        "old samples then counts as missing (watchdog), not as fresh commands")

    @model_validator(mode="after")
    def _box(self) -> "SafetyConfig":
        if any(lo >= hi for lo, hi in zip(self.workspace_min_m, self.workspace_max_m)):
            raise ValueError("workspace_min_m must be below workspace_max_m on every axis")
        return self


class GripperConfig(Frozen):
    """Table ``[commander.gripper]``: where close and open go, and how tightening moves."""

    close_width_m: float = Field(0.0, ge=0, le=0.08, description="target width of 'close' [m] (authors: ~0)")
    open_width_m: float = Field(0.07, ge=0, le=0.08, description="target width of 'open' [m] (authors: 0.07)")
    tighten_speed_mps: float = Field(0.005, gt=0, le=0.1, description="speed of a tightening step [m/s] (v_g)")

    @model_validator(mode="after")
    def _order(self) -> "GripperConfig":
        if self.close_width_m >= self.open_width_m:
            raise ValueError("close_width_m must be below open_width_m")
        return self


@dataclass(frozen=True)
class Measured:
    """The robot as the backend reports it (the arbiter's only view of the world)."""

    position_m: Vec3
    gripper_width_m: float
    grasped: bool = False
    error: str = ""


@dataclass(frozen=True)
class GripperAction:
    """One gripper command to send to the backend (edge-triggered: at most one per cycle)."""

    kind: Literal["move", "stop"]
    width_m: float = 0.0
    speed_mps: float = 0.0
    reason: str = ""


@dataclass
class Decision:
    """What the commander applies this cycle, and what it tells the world about it."""

    linear_mps: Vec3 = ZERO
    angular_radps: Vec3 = ZERO
    mode: Mode = "idle"
    deadman: bool = False
    gripper: GripperIntent = "none"
    gripper_speed_mps: float = 0.0
    gripper_action: GripperAction | None = None
    workspace_limited: bool = False
    events: list[str] = field(default_factory=list)  # watchdog_tripped, watchdog_cleared, grasp_started, ...


class Arbiter:
    """Per-cycle arbitration between the operator, the autonomy and the safety rules."""

    def __init__(self, safety: SafetyConfig | None = None, gripper: GripperConfig | None = None,
                 control_period_s: float = 0.005):
        self.safety = safety or SafetyConfig()
        self.gripper_cfg = gripper or GripperConfig()
        self.period_s = control_period_s
        self.estop = self.safety.estop_on_start
        self.estop_reason = "estop_on_start" if self.estop else ""
        self.grasp_id = 0
        self.grasped = False
        self.autonomy_allowed = True
        self.teleop = TeleopCommand()
        self.fresh = False
        self.ever_fresh = False
        self.tighten_target_m: float | None = None
        self.gripper_state: GripperIntent = "none"  # what the gripper was last told, as a label
        self.gripper_speed_mps = 0.0
        self.counts: dict[str, int] = {
            "tighten_applied": 0, "tighten_ignored": 0, "watchdog_trips": 0, "estops": 0, "workspace_clips": 0,
        }
        self.last_message = ""
        self._pending_estop_stop = self.estop

    # ---- E-stop -------------------------------------------------------------------------------
    def engage_estop(self, reason: str = "") -> bool:
        """Latch the E-stop; True if it was not latched before."""
        if self.estop:
            return False
        self.estop = True
        self.estop_reason = reason or "estop"
        self.counts["estops"] += 1
        self._pending_estop_stop = True
        self.last_message = f"E-stop engaged: {self.estop_reason}"[:200]
        return True

    def reset_estop(self) -> bool:
        """Release the latch (explicit reset only); True if it was latched."""
        if not self.estop:
            return False
        self.estop = False
        self.estop_reason = ""
        self.teleop = TeleopCommand(gripper=self.teleop.gripper if self.teleop.gripper == "none" else "stop")
        self.last_message = "E-stop reset"
        return True

    # ---- one cycle ----------------------------------------------------------------------------
    def step(self, command: TeleopCommand | None, fresh: bool, measured: Measured,
             tightens: list[GraspTighten] | None = None) -> Decision:
        """Decide this cycle. ``command``: the newest mapped sample of this cycle (None if none came);
        ``fresh``: the operator stream is younger than the watchdog timeout."""
        d = Decision()
        action: GripperAction | None = None

        # Grasp bookkeeping: each new grasp gets an id and re-allows the autonomy.
        if measured.grasped and not self.grasped:
            self.grasp_id += 1
            self.autonomy_allowed = True
            self.tighten_target_m = None
            d.events.append("grasp_started")
        elif not measured.grasped and self.grasped:
            d.events.append("grasp_ended")
        self.grasped = measured.grasped

        # Watchdog on the operator stream.
        if fresh and not self.fresh:
            if self.ever_fresh:
                d.events.append("watchdog_cleared")
            self.ever_fresh = True
        elif not fresh and self.fresh:
            self.counts["watchdog_trips"] += 1
            d.events.append("watchdog_tripped")
            self.teleop = TeleopCommand(gripper="stop" if self.teleop.gripper != "none" else "none")
            if not self.estop:
                action = GripperAction("stop", reason="watchdog")
                if self.gripper_state != "none":
                    self._set_gripper("stop", 0.0)
            self.last_message = "watchdog: no fresh controller state, arm stopped, gripper holds"
        self.fresh = fresh

        if command is not None and fresh:
            changed = command.gripper_changed
            self.teleop = command
            if changed and not self.estop:
                action = self._operator_gripper(command, measured)

        if self.estop and self._pending_estop_stop:
            action = GripperAction("stop", reason="estop")
            self._pending_estop_stop = False
            if self.gripper_state != "none":
                self._set_gripper("stop", 0.0)

        for req in tightens or ():
            tighten = self._tighten(req, measured, busy=action is not None)
            if tighten is not None:
                action = tighten

        # Mode and the arm twist.
        if self.estop:
            d.mode = "estop"
        elif measured.error:
            d.mode = "error"
        elif not fresh:
            d.mode = "watchdog" if self.ever_fresh else "idle"
        else:
            d.mode = "teleop" if self.teleop.deadman else "idle"
        if d.mode == "teleop":
            lin = tuple(_clamp(v, self.safety.max_linear_mps) for v in self.teleop.linear_mps)
            ang = tuple(_clamp(v, self.safety.max_angular_radps) for v in self.teleop.angular_radps)
            lin, limited = self._workspace(lin, measured.position_m)  # type: ignore[arg-type]
            if limited:
                self.counts["workspace_clips"] += 1
            d.linear_mps, d.angular_radps, d.deadman, d.workspace_limited = lin, ang, True, limited  # type: ignore[assignment]

        d.gripper_action = action
        d.gripper = self.gripper_state
        d.gripper_speed_mps = self.gripper_speed_mps
        return d

    # ---- gripper --------------------------------------------------------------------------------
    def _operator_gripper(self, cmd: TeleopCommand, measured: Measured) -> GripperAction | None:
        g = self.gripper_cfg
        vmax = self.safety.max_gripper_speed_mps
        self.tighten_target_m = None
        if cmd.gripper == "close":
            speed = min(cmd.gripper_speed_mps, vmax)
            self._set_gripper("close", speed)
            return GripperAction("move", g.close_width_m, speed, "operator_close")
        if cmd.gripper == "open":
            # The operator's open always wins: autonomy may not tighten again before the next grasp.
            self.autonomy_allowed = False
            speed = min(cmd.gripper_speed_mps, vmax)
            self._set_gripper("open", speed)
            # Opening never narrows: fingers already wider than open_width_m stay where they are.
            return GripperAction("move", max(g.open_width_m, measured.gripper_width_m), speed, "operator_open")
        if cmd.gripper == "stop":
            self._set_gripper("stop", 0.0)
            return GripperAction("stop", reason="operator_release")
        return None

    def _tighten(self, req: GraspTighten, measured: Measured, busy: bool) -> GripperAction | None:
        reason = None
        if self.estop:
            reason = "estop latched"
        elif req.grasp_id != self.grasp_id:
            reason = f"grasp_id {req.grasp_id} is not the current grasp {self.grasp_id}"
        elif not self.grasped:
            reason = "no active grasp"
        elif not self.autonomy_allowed:
            reason = "operator opened the gripper: autonomy disabled until the next grasp"
        elif self.teleop.gripper in ("close", "open") or busy:
            reason = "operator is driving the gripper"
        if reason is not None:
            self.counts["tighten_ignored"] += 1
            self.last_message = f"tighten ignored: {reason}"[:200]
            return None
        g = self.gripper_cfg
        base = measured.gripper_width_m
        if self.tighten_target_m is not None:
            base = min(base, self.tighten_target_m)  # steps accumulate on the commanded width
        target = max(g.close_width_m, base - req.delta_m)
        self.tighten_target_m = target
        self.counts["tighten_applied"] += 1
        speed = min(g.tighten_speed_mps, self.safety.max_gripper_speed_mps)
        self.last_message = f"tightened grasp {self.grasp_id} by {req.delta_m * 1000:.1f} mm to {target * 1000:.1f} mm"
        return GripperAction("move", target, speed, "tighten")

    def _set_gripper(self, label: GripperIntent, speed: float) -> None:
        self.gripper_state = label
        self.gripper_speed_mps = speed

    # ---- workspace ------------------------------------------------------------------------------
    def _workspace(self, lin: Vec3, pos: Vec3) -> tuple[Vec3, bool]:
        """Zero (or shorten) the outward components that would leave the box within one period."""
        out = list(lin)
        limited = False
        h = self.period_s
        for i, (v, p, lo, hi) in enumerate(zip(lin, pos, self.safety.workspace_min_m, self.safety.workspace_max_m)):
            if v > 0 and p + v * h > hi:
                out[i] = max(0.0, (hi - p) / h)
                limited = True
            elif v < 0 and p + v * h < lo:
                out[i] = min(0.0, (lo - p) / h)
                limited = True
        return (out[0], out[1], out[2]), limited


def _clamp(v: float, bound: float) -> float:
    if not math.isfinite(v):
        return 0.0
    return bound if v > bound else -bound if v < -bound else v
