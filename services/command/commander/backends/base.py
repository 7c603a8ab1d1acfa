"""The one interface every robot backend implements (kinematic model, franky, ...).

The commander calls, from its control thread and once per control cycle: the commands
(:meth:`Backend.command_twist` every cycle; :meth:`Backend.gripper_move` / :meth:`Backend.gripper_stop`
only on a change), then :meth:`Backend.step` with the simulated time since the previous cycle,
then :meth:`Backend.read`. No method may block for long: hardware calls that can (the Franka
gripper's) run on the backend's own worker thread.

Frames and units: positions in the robot base frame [m], orientation as a unit quaternion
(x, y, z, w), twists of the end effector expressed in the base frame [m/s, rad/s], gripper width
between the fingers [m].
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

from t2h.schemas.types import Quat, Vec3


class BackendError(RuntimeError):
    """A backend that cannot start (library missing, robot unreachable); the message says what to do."""


@dataclass(frozen=True)
class BackendState:
    position_m: Vec3
    orientation_xyzw: Quat
    linear_mps: Vec3
    angular_radps: Vec3
    gripper_width_m: float
    gripper_speed_mps: float
    grasped: bool = False
    error: str = ""  # non-empty while the arm cannot move (reflex, lost connection, ...)
    gripper_error: str = ""  # the last gripper failure (the arm keeps working)
    time_s: float | None = None  # the robot's own clock where it has one (franky: libfranka state time) [s]


class Backend(ABC):
    """A robot the commander drives. Subclasses are built from their own config model:
    ``Backend(config)`` (the factory table in :mod:`.` maps each kind to its class)."""

    name: ClassVar[str] = "base"
    #: The settings model of this backend (its table ``[commander.<name>]``); set by every subclass.
    config_model: ClassVar[type | None] = None
    #: Drives real-time hardware: the commander refuses a clock speed other than 1.
    real_time: ClassVar[bool] = False
    #: Wants the simulated world's grip force on the held object (:meth:`observe_object`).
    follows_world: ClassVar[bool] = False

    def __init__(self, cfg: Any = None):
        if cfg is None and self.config_model is not None:
            cfg = self.config_model()
        self.cfg = cfg

    def connect(self) -> None:
        """Open the hardware (may raise :class:`BackendError`)."""

    @abstractmethod
    def command_twist(self, linear_mps: Vec3, angular_radps: Vec3) -> None:
        """The end-effector twist to hold until the next call (called every control cycle)."""

    @abstractmethod
    def gripper_move(self, width_m: float, speed_mps: float) -> None:
        """Move the fingers towards ``width_m`` at ``speed_mps`` (returns at once)."""

    @abstractmethod
    def gripper_stop(self) -> None:
        """Stop the fingers where they are (returns at once)."""

    def observe_object(self, grip_force_n: float | None) -> None:
        """Grip force the simulated world reports on the held object (None: no fresh world state)."""

    @abstractmethod
    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` simulated seconds (the kinematic model integrates; hardware re-issues)."""

    @abstractmethod
    def read(self) -> BackendState:
        """The latest measured state (never blocks on hardware)."""

    def halt(self) -> None:
        """Zero twist and gripper stop, immediately (E-stop, shutdown)."""
        self.command_twist((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        self.gripper_stop()

    def counters(self) -> dict[str, int]:
        return {}

    def close(self) -> None:
        """Release the hardware; safe to call on a backend that never connected."""
