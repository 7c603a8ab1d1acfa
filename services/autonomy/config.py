"""Settings of ``t2h autonomy`` (table ``[autonomy]``). Defaults are the paper's parameters."""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from t2h.services.runtime.config import Frozen, SensorIds, ServiceSettings


class AutonomyConfig(Frozen):
    enabled: bool = Field(True, description="partial autonomy on at start (toggle at runtime: button or query)")
    sensors: SensorIds = Field(default_factory=lambda: ["left", "right"], description="the two finger sensors")
    eps_t: float = Field(0.01, gt=0, lt=1, description="touch threshold eps_t on p [-] (paper: 0.01)")
    n_reference: int = Field(10, ge=1, le=85, description="frames in each slippage reference [frames] (paper: N=10)")
    c: int = Field(2, ge=1, le=16, description="consecutive binary images in V [frames] (paper: c=2)")
    delta_s_m: float = Field(0.001, gt=0, le=0.01, description="grasp tightening per slip [m] (paper: 0.001)")
    max_slips: int = Field(10, ge=1, description="give up after this many slips in one grasp (safety cap; with "
                           "eps_t = 0.01, zeta = 2^#slip * eps_t reaches 1 after 7 slips, which ends monitoring first)")
    input: Literal["raw", "jpeg"] = Field("raw", description="tactile stream: raw or jpeg")
    frame_max_age_ms: float = Field(100.0, gt=0, description="tactile frames older than this are stale [ms]")
    contact_max_age_ms: float = Field(150.0, gt=0, description="haptics contact older than this is stale [ms]")
    robot_max_age_ms: float = Field(100.0, gt=0, description="robot state older than this is stale [ms]")
    tighten_timeout_ms: float = Field(1000.0, gt=0, description="re-reference anyway if the tightening is not seen [ms]")
    state_rate_hz: float = Field(10.0, gt=0, le=200, description="state publication rate [Hz]")



class AutonomySettings(ServiceSettings):
    section: ClassVar[str] = "autonomy"
    autonomy: AutonomyConfig = Field(default_factory=AutonomyConfig)
