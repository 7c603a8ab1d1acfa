"""Settings of ``t2h world`` (table ``[world]``): which object, which scene, and the world's rates and limits."""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, field_validator

from t2h.schemas import keys
from t2h.services.runtime.config import Frozen, ServiceSettings

from . import objects


class WorldConfig(Frozen):
    """Table ``[world]``."""

    object: objects.ObjectName = Field("plum", description="object between the fingers: " + ", ".join(objects.NAMES))
    scene: Literal["paper", "grasp"] = Field(
        "paper", description="'paper' = Section V set-up; 'grasp' = same, gripper expected to start around the object")
    seed: int = Field(0, ge=0, description="seed of the object's variation (same seed, same object)")
    variation: float = Field(
        0.0, ge=0.0, le=0.3, description="relative spread of width, stiffness, mass, friction (0 = nominal) [-]")
    rate_hz: float = Field(100.0, gt=0, le=1000, description="physics and publication rate [Hz]")
    sensors: list[str] = Field(default_factory=lambda: ["left", "right"],
                               description="sim sensors fed: the first is the left finger, the second the right")
    robot_max_age_ms: float = Field(
        200.0, gt=0, description="robot state older than this is stale: physics frozen [ms] (20 states at 100 Hz)")
    max_extrapolation_ms: float = Field(
        100.0, ge=0, description="extrapolate the fingers with the reported twist at most this long [ms]")
    max_accel_mps2: float = Field(50.0, gt=0, description="clamp of the estimated finger acceleration [m/s^2]")
    table_z_m: float = Field(0.0, description="height of the table top in the robot base frame [m]")
    gel_k_n: float = Field(4.0, gt=0, description="gel force at 1 mm indentation by a 10 mm sphere [N]")
    substep_ms: float = Field(0.5, gt=0, le=5, description="physics integration sub-step [ms]")
    obstacle: Literal["count", "knock", "off"] = Field(
        "count", description="touching the mustard bottle: 'count' (health counter and flag), 'knock' (a held "
        "object is knocked out of the fingers), 'off'")

    @field_validator("sensors")
    @classmethod
    def _sensors(cls, v: list[str]) -> list[str]:
        if len(v) != 2 or len(set(v)) != 2:
            raise ValueError("sensors must be two distinct ids (left finger, right finger)")
        return [keys.check_id(s, "sensor id") for s in v]


class WorldSettings(ServiceSettings):
    section: ClassVar[str] = "world"
    world: WorldConfig = Field(default_factory=WorldConfig)
