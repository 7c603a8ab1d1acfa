"""``franky``: a real Franka Panda / FR3 (or franky-sim) through franky-control.

Arm: every control cycle with a non-zero twist, a :class:`franky.CartesianVelocityMotion` with a
short ``duration`` is issued asynchronously; each new motion takes over from the previous one. If
the commander stops issuing them (it died, it hung, the watchdog zeroed the twist) the last motion
runs out after ``motion_duration_ms`` and franky brings the arm to rest by itself. When the twist
becomes zero one zero-velocity motion is issued so the arm decelerates at once.

Arm state: reading it blocks until the next state packet while no motion runs, so a reader thread
polls it (``state_poll_hz``) and :meth:`FrankyBackend.read` returns the newest snapshot, with the
robot's own clock (``time_s``). The reported twist is franky's end-effector twist.

Gripper: the Franka Hand's calls block (a move returns when it ends; reading the state waits for
the hand's next state packet), so they run off the control thread (:class:`_GripperWorker`); the
control thread only reads a snapshot. Grasp flag: the hand's own ``is_grasped`` or a stall of the
fingers while closing at a width where something must be between them.

franky is imported only when this backend connects, so the rest of T2H runs without it.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import Field

from t2h.schemas.types import Vec3
from t2h.services.runtime.config import Frozen

from .base import Backend, BackendError, BackendState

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
    state_poll_hz: float = Field(
        500.0, gt=0, le=1000, description="arm state polling rate of the reader thread [Hz] (the robot sends 1 kHz)")
    gripper: bool = Field(True, description="drive the Franka Hand")
    gripper_poll_hz: float = Field(50.0, gt=0, le=500, description="gripper width polling rate [Hz]")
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
    max_width_m: float = 0.08
    time_s: float = 0.0  # the hand's own clock at this reading [s]


class _GripperWorker:
    """Runs the hand's blocking calls off the control thread; the newest request wins.

    A move is a blocking ``Gripper.move(width, speed)`` on a thread of its own, so the worker stays free
    to stop it: a stop request, or a new move while one runs, first sends the hand's ``stop``, which ends
    the running move on the real hand (it returns). franky-sim never answers a move that a stop ended,
    so there that thread stays blocked: it is a daemon, counted in ``orphaned_moves``, and harmless.
    """

    def __init__(self, gripper: Any, cfg: FrankyConfig):
        self.g = gripper
        self.cfg = cfg
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._request: tuple | None = None
        self._move_thread: threading.Thread | None = None
        self.snapshot = _GripperSnapshot()
        self._closing = False
        self._stall_since: float | None = None
        self._stall_grasp = False
        self._t_prev: float | None = None
        self.commands = 0
        self.errors = 0
        self.orphaned_moves = 0
        self.stops = 0  # stop commands the hand acknowledged
        self._thread = threading.Thread(target=self._run, name="franky-gripper", daemon=True)

    def start(self) -> None:
        self._poll()
        self._thread.start()

    def request(self, req: tuple) -> None:
        with self._lock:
            self._request = req
        self._wake.set()

    def close(self, timeout_s: float = 3.0) -> None:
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
            self._halt_running()
        except Exception:  # the connection may already be gone
            pass

    def _moving(self) -> bool:
        return self._move_thread is not None and self._move_thread.is_alive()

    def _halt_running(self) -> None:
        self._closing = False
        if self._moving():
            self.g.stop()
            self.stops += 1
            log.debug("gripper stop acknowledged")
            self._move_thread.join(0.2)
            if self._move_thread.is_alive():
                self.orphaned_moves += 1  # franky-sim: the stopped move is never answered
        self._move_thread = None

    def _execute(self, req: tuple) -> None:
        kind = req[0]
        self.commands += 1
        log.debug("gripper %s at width %.4f m", req, self.snapshot.width_m)
        try:
            self._halt_running()
            if kind == "stop":
                return
            _, width, speed = req
            width = min(max(width, 0.0), self.snapshot.max_width_m or 0.08)
            closing = width < self.snapshot.width_m
            if not closing:
                self._stall_grasp = False  # opening ends the grasp
            self._closing = closing
            self._stall_since = None
            t = threading.Thread(target=self._move, args=(width, speed), name="franky-gripper-move", daemon=True)
            self._move_thread = t
            t.start()
        except Exception as exc:
            self.errors += 1
            self.snapshot.error = f"gripper {kind}: {exc}"[:200]
            log.warning("gripper %s failed: %s", kind, exc)

    def _move(self, width: float, speed: float) -> None:
        try:
            self.g.move(width, speed)  # False when stopped or blocked by an object: both are fine here
        except Exception as exc:
            log.info("gripper move to %.4f m ended: %s", width, exc)

    def _poll(self) -> None:
        try:
            st = self.g.state
        except Exception as exc:
            self.errors += 1
            prev = self.snapshot
            self.snapshot = _GripperSnapshot(prev.width_m, 0.0, prev.grasped, f"gripper state: {exc}"[:200],
                                             prev.valid, prev.max_width_m, prev.time_s)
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
        self.snapshot = _GripperSnapshot(float(st.width), speed, bool(st.is_grasped) or self._stall_grasp, prev.error,
                                         True, float(st.max_width) or 0.08, float(st.time.to_sec()))


class _KeepScheduling:
    """libfranka's ``Robot()`` moves the calling thread to SCHED_FIFO priority 99 whenever it may (root,
    or an rtprio limit), with ``RealtimeConfig.Ignore`` too. Every thread and process that thread
    starts afterwards inherits it: a commander's Python threads, or, in a test process, every service
    and browser started later (on 2 cores two spinning FIFO-99 processes starved everything else).
    With ``realtime = "ignore"`` the calling thread gets its own policy back; ``"enforce"`` (a
    PREEMPT_RT kernel, a real robot) keeps libfranka's choice, as libfranka intends."""

    def __init__(self, keep: bool):
        self.keep = keep and hasattr(os, "sched_getscheduler")
        self.saved: tuple[int, int] | None = None

    def __enter__(self) -> "_KeepScheduling":
        if self.keep:
            try:
                self.saved = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            except OSError:
                self.saved = None
        return self

    def __exit__(self, *exc) -> None:
        if self.saved is None:
            return
        try:
            now = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            if now != self.saved:
                os.sched_setscheduler(0, self.saved[0], os.sched_param(self.saved[1]))
                log.info("franky: libfranka raised this thread to scheduling policy %d priority %d; restored "
                         "policy %d priority %d (realtime = ignore)", *now, *self.saved)
        except OSError as exc:
            log.warning("franky: could not restore this thread's scheduling policy: %s", exc)


class FrankyBackend(Backend):
    name = "franky"
    config_model = FrankyConfig
    real_time = True

    def __init__(self, cfg: FrankyConfig | None = None):
        super().__init__(cfg)
        self.robot: Any = None
        self.gripper: _GripperWorker | None = None
        self._f: Any = None  # the franky module
        self._cmd: tuple[Vec3, Vec3] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self._moving = False
        self._error = ""
        self._last_recover = 0.0
        self._last_state: BackendState | None = None
        self._arm: tuple | None = None  # (position, quaternion, linear, angular, robot time [s]) from the reader
        self._arm_error = ""
        self._reader: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self.state_reads = 0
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
            with _KeepScheduling(c.realtime == "ignore"):
                self.robot = franky.Robot(c.host, realtime_config=rt, default_torque_threshold=c.torque_threshold_nm,
                                          default_force_threshold=c.force_threshold_n)
            self.robot.relative_dynamics_factor = c.relative_dynamics_factor
            if self.robot.has_errors:
                self.robot.recover_from_errors()
            self._read_arm()  # one synchronous read: read() has a state from the start
        except Exception as exc:
            self.robot = None
            raise BackendError(f"cannot connect to the Franka robot at {c.host}: {type(exc).__name__}: {exc} "
                               "(FCI enabled in Desk? brakes open? right address? see docs/franka.md)") from None
        if c.gripper:
            try:
                with _KeepScheduling(c.realtime == "ignore"):
                    hand = franky.Gripper(c.host)
            except Exception as exc:
                raise BackendError(f"cannot connect to the Franka Hand at {c.host}: {type(exc).__name__}: {exc} "
                                   "(set commander.franky.gripper=false to run without it)") from None
            self.gripper = _GripperWorker(hand, c)
            self.gripper.start()
        self._reader = threading.Thread(target=self._run_reader, name="franky-state", daemon=True)
        self._reader.start()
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

    # ---- state ------------------------------------------------------------------------------
    def _read_arm(self) -> None:
        """One arm state read (blocks for the next state packet while no motion runs: reader thread only)."""
        cs = self.robot.current_cartesian_state
        t = self.robot.state.time.to_sec()
        pose = cs.pose.end_effector_pose
        tw = cs.velocity.end_effector_twist
        p, q = pose.translation, pose.quaternion  # quaternion as x, y, z, w
        lin, ang = tw.linear, tw.angular
        self._arm = ((float(p[0]), float(p[1]), float(p[2])), (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                     (float(lin[0]), float(lin[1]), float(lin[2])), (float(ang[0]), float(ang[1]), float(ang[2])),
                     float(t))
        self.state_reads += 1

    def _run_reader(self) -> None:
        period = 1.0 / self.cfg.state_poll_hz
        while not self._reader_stop.wait(period):
            robot = self.robot
            if robot is None:
                break
            try:
                self._read_arm()
                self._arm_error = ""
            except Exception as exc:
                self._arm_error = f"robot state: {type(exc).__name__}: {exc}"[:200]
                self._reader_stop.wait(0.1)  # lost connection: do not spin

    def read(self) -> BackendState:
        """The newest snapshot of the reader thread (never blocks on the robot)."""
        g = self.gripper.snapshot if self.gripper is not None else _GripperSnapshot()
        if self.robot is None or self._arm is None:
            raise BackendError("franky backend is not connected")
        pos, quat, lin, ang, t = self._arm
        if self._arm_error:
            lin, ang = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)  # unknown: do not report the last motion as ongoing
        state = BackendState(pos, quat, lin, ang, g.width_m, g.speed_mps, g.grasped,
                             self._error or self._arm_error, g.error, time_s=t)
        self._last_state = state
        return state

    def halt(self) -> None:
        self.command_twist((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self.step(0.0)
        self.gripper_stop()

    def counters(self) -> dict[str, int]:
        c = {"franky_motions": self.motions, "franky_motion_errors": self.motion_errors, "franky_state_reads": self.state_reads,
             "franky_recoveries": self.recoveries}
        if self.gripper is not None:
            c["gripper_commands"] = self.gripper.commands
            c["gripper_orphaned_moves"] = self.gripper.orphaned_moves
            c["gripper_errors"] = self.gripper.errors
        return c

    def close(self) -> None:
        self._reader_stop.set()
        if self._reader is not None:
            self._reader.join(2.0)
            self._reader = None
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
