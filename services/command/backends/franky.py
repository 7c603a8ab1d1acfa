"""``franky``: a real Franka Panda / FR3 (or franky-sim) through franky-control.

Arm: every control cycle with a non-zero twist, a :class:`franky.CartesianVelocityMotion` with a
short ``duration`` is issued asynchronously; each new motion takes over from the previous one. If
the commander stops issuing them (it died, it hung, the watchdog zeroed the twist) the last motion
runs out after ``motion_duration_ms`` and franky brings the arm to rest by itself. When the twist
becomes zero one zero-velocity motion is issued so the arm decelerates at once.

Gripper: the Franka Hand's calls block (a move returns when it ends; even reading the state waits
for the hand's next state packet), so they run on a worker thread that executes the newest request
and polls the width; the control thread only reads a snapshot. Grasp flag: the hand's own
``is_grasped`` (set by grasp commands) or a stall of the fingers while closing at a width where
something must be between them.

franky is imported only when this backend connects, so the rest of T2H runs without it.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import Field

from services.runtime.config import Frozen

from .base import Backend, BackendError, BackendState, Vec3

log = logging.getLogger("t2h.commander.franky")


class FrankyConfig(Frozen):
    """Table ``[commander.franky]``."""

    host: str = Field("127.0.0.1", description="robot (FCI) address; franky-sim prints the one it listens on")
    realtime: Literal["ignore", "enforce"] = Field(
        "ignore", description="libfranka realtime config: 'enforce' needs a PREEMPT_RT kernel (real robot)")
    motion_duration_ms: int = Field(
        100, ge=10, le=1000, description="each velocity motion holds for this long unless replaced [ms]")
    relative_dynamics_factor: float = Field(
        0.2, gt=0, le=1, description="scales the robot's velocity/acceleration/jerk limits [-]")
    torque_threshold_nm: float = Field(20.0, gt=0, description="collision torque threshold [Nm] (franky default)")
    force_threshold_n: float = Field(30.0, gt=0, description="collision force threshold [N] (franky default)")
    recover_interval_s: float = Field(
        1.0, gt=0, description="after a reflex, try automatic error recovery this often while the twist is zero [s]")
    gripper: bool = Field(True, description="drive the Franka Hand")
    gripper_poll_hz: float = Field(50.0, gt=0, le=500, description="gripper width polling rate [Hz]")
    close_command: Literal["move", "grasp"] = Field(
        "move", description="'move' = position move towards the close width; 'grasp' = force grasp (grasp_force_n)")
    grasp_force_n: float = Field(20.0, gt=0, le=70, description="force of 'grasp' closing [N]")
    stall_speed_mps: float = Field(0.0005, gt=0, description="fingers slower than this while closing = stalled [m/s]")
    stall_time_s: float = Field(0.15, gt=0, description="a stall this long while closing = an object is grasped [s]")
    stall_min_width_m: float = Field(0.002, ge=0, description="stalls below this width are empty fingers [m]")


@dataclass
class _GripperSnapshot:
    width_m: float = 0.0
    speed_mps: float = 0.0
    grasped: bool = False
    error: str = ""
    valid: bool = False


class _GripperWorker:
    """Runs the hand's blocking calls off the control thread; newest request wins."""

    def __init__(self, gripper: Any, cfg: FrankyConfig):
        self.g = gripper
        self.cfg = cfg
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._request: tuple | None = None
        self.snapshot = _GripperSnapshot()
        self._closing = False
        self._stall_since: float | None = None
        self._stall_grasp = False
        self._t_prev: float | None = None
        self.commands = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="franky-gripper", daemon=True)

    def start(self) -> None:
        self._poll()
        self._thread.start()

    def request(self, req: tuple) -> None:
        with self._lock:
            self._request = req
        self._wake.set()

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        period = 1.0 / self.cfg.gripper_poll_hz
        while not self._stop.is_set():
            self._wake.wait(period)
            self._wake.clear()
            with self._lock:
                req, self._request = self._request, None
            if req is not None:
                self._execute(req)
            self._poll()
        try:
            self.g.stop()
        except Exception:  # the connection may already be gone
            pass

    def _execute(self, req: tuple) -> None:
        kind = req[0]
        self.commands += 1
        try:
            if kind == "stop":
                self._closing = False
                self.g.stop()
                return
            _, width, speed = req
            width = min(max(width, 0.0), self.g.max_width or 0.08)
            closing = width < self.snapshot.width_m
            if not closing:
                self._stall_grasp = False  # opening ends the grasp
            self._closing = closing
            self._stall_since = None
            if closing and self.cfg.close_command == "grasp":
                # Wide epsilons: whatever width the object stops the fingers at counts as grasped.
                self.g.grasp_async(width, speed, self.cfg.grasp_force_n, 0.08, 0.08)
            else:
                self.g.move_async(width, speed)
        except Exception as exc:
            self.errors += 1
            self.snapshot.error = f"gripper {kind}: {exc}"[:200]
            log.warning("gripper %s failed: %s", kind, exc)

    def _poll(self) -> None:
        try:
            st = self.g.state
        except Exception as exc:
            self.errors += 1
            self.snapshot = _GripperSnapshot(self.snapshot.width_m, 0.0, self.snapshot.grasped,
                                             f"gripper state: {exc}"[:200], self.snapshot.valid)
            return
        now = time.monotonic()
        prev = self.snapshot
        speed = 0.0
        if prev.valid and self._t_prev is not None and now > self._t_prev:
            speed = (st.width - prev.width_m) / (now - self._t_prev)
        self._t_prev = now
        if self._closing and abs(speed) < self.cfg.stall_speed_mps and st.width > self.cfg.stall_min_width_m:
            if self._stall_since is None:
                self._stall_since = now
            elif now - self._stall_since >= self.cfg.stall_time_s:
                self._stall_grasp = True
        else:
            self._stall_since = None
        self.snapshot = _GripperSnapshot(float(st.width), speed, bool(st.is_grasped) or self._stall_grasp, "", True)


class FrankyBackend(Backend):
    name = "franky"

    def __init__(self, cfg: FrankyConfig | None = None):
        self.cfg = cfg or FrankyConfig()
        self.robot: Any = None
        self.gripper: _GripperWorker | None = None
        self._f: Any = None  # the franky module
        self._cmd: tuple[Vec3, Vec3] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self._moving = False
        self._error = ""
        self._last_recover = 0.0
        self._last_state: BackendState | None = None
        self.motions = 0
        self.motion_errors = 0
        self.recoveries = 0

    def connect(self) -> None:
        try:
            import franky
        except ImportError as exc:
            raise BackendError(
                f"backend 'franky' needs franky-control: pip install 'franky-control>=1.0' ({exc})") from None
        self._f = franky
        c = self.cfg
        rt = franky.RealtimeConfig.Enforce if c.realtime == "enforce" else franky.RealtimeConfig.Ignore
        try:
            self.robot = franky.Robot(c.host, realtime_config=rt, default_torque_threshold=c.torque_threshold_nm,
                                      default_force_threshold=c.force_threshold_n)
            self.robot.relative_dynamics_factor = c.relative_dynamics_factor
            if self.robot.has_errors:
                self.robot.recover_from_errors()
        except Exception as exc:
            self.robot = None
            raise BackendError(f"cannot connect to the Franka robot at {c.host}: {type(exc).__name__}: {exc} "
                               "(FCI enabled in Desk? brakes open? right address? see docs/franka.md)") from None
        if c.gripper:
            try:
                hand = franky.Gripper(c.host)
            except Exception as exc:
                raise BackendError(f"cannot connect to the Franka Hand at {c.host}: {type(exc).__name__}: {exc} "
                                   "(set commander.franky.gripper=false to run without it)") from None
            self.gripper = _GripperWorker(hand, c)
            self.gripper.start()
        log.info("connected to the Franka robot at %s (realtime %s)", c.host, c.realtime)

    # ---- commands ---------------------------------------------------------------------------
    def command_twist(self, linear_mps: Vec3, angular_radps: Vec3) -> None:
        self._cmd = (tuple(float(v) for v in linear_mps), tuple(float(v) for v in angular_radps))  # type: ignore[assignment]

    def gripper_move(self, width_m: float, speed_mps: float) -> None:
        if self.gripper is not None:
            self.gripper.request(("move", float(width_m), float(speed_mps)))

    def gripper_stop(self) -> None:
        if self.gripper is not None:
            self.gripper.request(("stop",))

    # ---- control cycle ----------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        if self.robot is None:
            return
        f = self._f
        lin, ang = self._cmd
        nonzero = any(v != 0.0 for v in lin) or any(v != 0.0 for v in ang)
        if self._error:
            self._try_recover(nonzero)
            return
        if not nonzero and not self._moving:
            return  # at rest: let the last (zero) motion run out; the robot holds its pose
        try:
            motion = f.CartesianVelocityMotion(f.Twist(list(lin), list(ang)),
                                               duration=f.Duration(self.cfg.motion_duration_ms))
            self.robot.move(motion, asynchronous=True)
            self.motions += 1
            self._moving = nonzero
        except Exception as exc:
            self.motion_errors += 1
            self._error = f"{type(exc).__name__}: {exc}"[:200]
            self._moving = False
            log.error("franky motion failed: %s", self._error)

    def _try_recover(self, nonzero: bool) -> None:
        now = time.monotonic()
        if nonzero or now - self._last_recover < self.cfg.recover_interval_s:
            return  # recover only while the operator commands no motion
        self._last_recover = now
        try:
            self.robot.recover_from_errors()
            if not self.robot.has_errors:
                log.info("franky: recovered from errors")
                self.recoveries += 1
                self._error = ""
        except Exception as exc:
            log.warning("franky error recovery failed: %s", exc)

    def read(self) -> BackendState:
        g = self.gripper.snapshot if self.gripper is not None else _GripperSnapshot()
        if self.robot is None:
            raise BackendError("franky backend is not connected")
        try:
            cs = self.robot.current_cartesian_state
            pose = cs.pose.end_effector_pose
            tw = cs.velocity.end_effector_twist
            p, q = pose.translation, pose.quaternion
            lin, ang = tw.linear, tw.angular
            state = BackendState(
                position_m=(float(p[0]), float(p[1]), float(p[2])),
                orientation_xyzw=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                linear_mps=(float(lin[0]), float(lin[1]), float(lin[2])),
                angular_radps=(float(ang[0]), float(ang[1]), float(ang[2])),
                gripper_width_m=g.width_m, gripper_speed_mps=g.speed_mps, grasped=g.grasped,
                error=self._error, gripper_error=g.error,
            )
        except Exception as exc:
            err = f"robot state: {type(exc).__name__}: {exc}"[:200]
            last = self._last_state
            if last is None:
                raise BackendError(err) from None
            state = BackendState(last.position_m, last.orientation_xyzw, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                 g.width_m, g.speed_mps, g.grasped, err, g.error)
        self._last_state = state
        return state

    def halt(self) -> None:
        self.command_twist((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self.step(0.0)
        self.gripper_stop()

    def counters(self) -> dict[str, int]:
        c = {"franky_motions": self.motions, "franky_motion_errors": self.motion_errors,
             "franky_recoveries": self.recoveries}
        if self.gripper is not None:
            c["gripper_commands"] = self.gripper.commands
            c["gripper_errors"] = self.gripper.errors
        return c

    def close(self) -> None:
        if self.gripper is not None:
            self.gripper.close()
            self.gripper = None
        if self.robot is not None:
            try:
                if self.robot.is_in_control:
                    self.robot.join_motion(timeout=1.0)  # the last motion ends by itself within its duration
            except Exception:
                pass
            self.robot = None
