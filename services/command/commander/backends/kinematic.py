"""``kinematic``: a built-in, deterministic stand-in for the arm and the Franka Hand.

The arm is a free-flying end effector: the commanded twist (base frame) is followed under
Cartesian acceleration limits and integrated into a pose. The hand is a width 0..max_width with a
speed and an acceleration limit. Nothing here knows about objects: when the simulated world
publishes the grip force on its object (:meth:`KinematicBackend.observe_object`), closing stalls
while that force is at or above the hand's force limit (as the real hand stops when its force
limit is reached), and the grasp flag is "the world reports a grip force". Without a world, the
grasp flag is set only when the fingers close completely.

Everything is driven by :meth:`KinematicBackend.step` with simulated time, so the commander's
clock speed factor applies, and the same inputs always give the same trajectory.
"""
from __future__ import annotations

import math

from pydantic import Field, field_validator

from t2h.schemas.types import Quat, Vec3
from t2h.services.runtime.config import Frozen

from .base import Backend, BackendState


class KinematicConfig(Frozen):
    """Table ``[commander.kinematic]``."""

    start_position_m: tuple[float, float, float] = Field(
        (0.4, 0.0, 0.4), description="start end-effector position in the base frame [m] (a Panda ready pose)")
    start_orientation_xyzw: tuple[float, float, float, float] = Field(
        (1.0, 0.0, 0.0, 0.0), description="start orientation, unit quaternion x,y,z,w (gripper pointing down)")
    linear_accel_max_mps2: float = Field(13.0, gt=0, description="Cartesian acceleration limit [m/s^2] (Panda: 13)")
    angular_accel_max_radps2: float = Field(25.0, gt=0, description="angular acceleration limit [rad/s^2] (Panda: 25)")
    gripper_start_width_m: float = Field(0.08, ge=0, le=0.08, description="start gripper width [m]")
    gripper_max_width_m: float = Field(0.08, gt=0, le=0.08, description="widest opening [m] (Franka Hand: 0.08)")
    gripper_speed_max_mps: float = Field(0.1, gt=0, le=0.2, description="finger speed limit [m/s] (Franka Hand: ~0.1)")
    gripper_accel_max_mps2: float = Field(0.5, gt=0, description="finger acceleration limit [m/s^2]")
    gripper_force_limit_n: float = Field(
        70.0, gt=0, le=140, description="closing stalls at this grip force from the world [N] (Franka Hand: 70 continuous)")
    closed_width_m: float = Field(
        0.0005, ge=0, le=0.01, description="without a world, fingers closer than this count as grasped [m]")

    @field_validator("start_orientation_xyzw")
    @classmethod
    def _unit(cls, q):
        n = math.sqrt(sum(c * c for c in q))
        if not 0.99 < n < 1.01:
            raise ValueError("start_orientation_xyzw must be a unit quaternion")
        return tuple(c / n for c in q)


def quat_mul(a: Quat, b: Quat) -> Quat:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def integrate_orientation(q: Quat, omega: Vec3, dt: float) -> Quat:
    """Rotate ``q`` by the base-frame angular velocity ``omega`` for ``dt`` (exact for constant omega)."""
    wx, wy, wz = omega
    rate = math.sqrt(wx * wx + wy * wy + wz * wz)
    angle = rate * dt
    if angle < 1e-12:
        return q
    s = math.sin(angle / 2) / rate
    dq = (wx * s, wy * s, wz * s, math.cos(angle / 2))
    out = quat_mul(dq, q)  # base-frame rotation: left-multiply
    n = math.sqrt(sum(c * c for c in out))
    return tuple(c / n for c in out)  # type: ignore[return-value]


def _approach(v: float, target: float, max_delta: float) -> float:
    if target > v + max_delta:
        return v + max_delta
    if target < v - max_delta:
        return v - max_delta
    return target


class KinematicBackend(Backend):
    name = "kinematic"
    config_model = KinematicConfig
    follows_world = True

    def __init__(self, cfg: KinematicConfig | None = None):
        super().__init__(cfg)
        c = self.cfg
        self.position: list[float] = list(c.start_position_m)
        self.orientation: Quat = c.start_orientation_xyzw
        self.linear: list[float] = [0.0, 0.0, 0.0]
        self.angular: list[float] = [0.0, 0.0, 0.0]
        self._cmd_lin: Vec3 = (0.0, 0.0, 0.0)
        self._cmd_ang: Vec3 = (0.0, 0.0, 0.0)
        self.width = min(c.gripper_start_width_m, c.gripper_max_width_m)
        self.finger_speed = 0.0  # d(width)/dt [m/s], negative while closing
        self._g_mode = "idle"  # idle | move | stop
        self._g_target = self.width
        self._g_speed = 0.0
        self._grip_force_n: float | None = None
        self.stalled = False

    # ---- commands ---------------------------------------------------------------------------
    def command_twist(self, linear_mps: Vec3, angular_radps: Vec3) -> None:
        self._cmd_lin = tuple(float(v) for v in linear_mps)  # type: ignore[assignment]
        self._cmd_ang = tuple(float(v) for v in angular_radps)  # type: ignore[assignment]

    def gripper_move(self, width_m: float, speed_mps: float) -> None:
        c = self.cfg
        self._g_target = min(max(float(width_m), 0.0), c.gripper_max_width_m)
        self._g_speed = min(max(float(speed_mps), 0.0), c.gripper_speed_max_mps)
        self._g_mode = "move"

    def gripper_stop(self) -> None:
        self._g_mode = "stop"

    def observe_object(self, grip_force_n: float | None) -> None:
        self._grip_force_n = grip_force_n

    # ---- simulation -------------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        if dt_s <= 0:
            return
        c = self.cfg
        dv = c.linear_accel_max_mps2 * dt_s
        dw = c.angular_accel_max_radps2 * dt_s
        for i in range(3):
            v0 = self.linear[i]
            v1 = _approach(v0, self._cmd_lin[i], dv)
            self.position[i] += 0.5 * (v0 + v1) * dt_s
            self.linear[i] = v1
        w0 = tuple(self.angular)
        for i in range(3):
            self.angular[i] = _approach(self.angular[i], self._cmd_ang[i], dw)
        mid = tuple(0.5 * (a + b) for a, b in zip(w0, self.angular))
        self.orientation = integrate_orientation(self.orientation, mid, dt_s)  # type: ignore[arg-type]
        self._step_gripper(dt_s)

    def _step_gripper(self, dt: float) -> None:
        c = self.cfg
        a = c.gripper_accel_max_mps2
        v = self.finger_speed
        if self._g_mode == "move":
            err = self._g_target - self.width
            # Speed that still lets the fingers stop on the target under the acceleration limit.
            v_des = math.copysign(min(self._g_speed, math.sqrt(2 * a * abs(err))), err) if err else 0.0
        else:
            v_des = 0.0
        self.stalled = False
        force = self._grip_force_n
        if v_des < 0 and force is not None and force >= c.gripper_force_limit_n:
            # The hand stops closing at its force limit; it does not squeeze harder.
            v_des, v = 0.0, 0.0
            self.stalled = True
        v_new = _approach(v, v_des, a * dt)
        w_new = self.width + 0.5 * (v + v_new) * dt
        if self._g_mode == "move" and (self.width - self._g_target) * (w_new - self._g_target) <= 0 and v_des != 0:
            w_new, v_new = self._g_target, 0.0  # arrived (do not overshoot)
        if w_new <= 0.0:
            w_new, v_new = 0.0, 0.0
        elif w_new >= c.gripper_max_width_m:
            w_new, v_new = c.gripper_max_width_m, 0.0
        self.width, self.finger_speed = w_new, v_new
        if self._g_mode == "move" and self.width == self._g_target and v_new == 0.0:
            self._g_mode = "idle"
        elif self._g_mode == "stop" and v_new == 0.0:
            self._g_mode = "idle"

    # ---- state ------------------------------------------------------------------------------
    @property
    def grasped(self) -> bool:
        if self._grip_force_n is not None:
            return self._grip_force_n > 0.0
        return self.width <= self.cfg.closed_width_m

    def read(self) -> BackendState:
        return BackendState(
            position_m=(self.position[0], self.position[1], self.position[2]),
            orientation_xyzw=self.orientation,
            linear_mps=(self.linear[0], self.linear[1], self.linear[2]),
            angular_radps=(self.angular[0], self.angular[1], self.angular[2]),
            gripper_width_m=self.width,
            gripper_speed_mps=self.finger_speed,
            grasped=self.grasped,
        )
