"""Settings of ``t2h press`` (table ``[press]``): the press cycles, depths and the object's shape."""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from t2h.services.runtime.config import Frozen, ServiceSettings


class PressConfig(Frozen):
    sensors: list[str] = Field(default_factory=lambda: ["left", "right"], description="gels pressed")
    rate_hz: float = Field(100.0, gt=0, le=1000, description="contact-state rate [Hz]")
    start_delay_s: float = Field(4.0, ge=0, description="rest before the first press [s]")
    ramp_s: float = Field(2.0, gt=0, description="press (and release) ramp duration [s]")
    hold_s: float = Field(3.0, ge=0, description="hold at full depth [s]")
    rest_s: float = Field(2.0, ge=0, description="rest after the release [s]")
    cycles: int = Field(1, ge=1, description="press-and-release cycles")
    depth_mm: float = Field(0.8, gt=0, le=5, description="full contact depth [mm]")
    depth_steps_mm: list[float] = Field(
        default_factory=list, description="if set, cycle i presses to depth_steps_mm[i % len] instead [mm]")
    radius_mm: float = Field(8.0, gt=0, le=500, description="object curvature radius [mm]")
    shape: Literal["sphere", "cylinder", "box"] = Field("sphere", description="object shape")
    exit_when_done: bool = Field(True, description="stop the process after the last cycle")


class PressSettings(ServiceSettings):
    section: ClassVar[str] = "press"
    press: PressConfig = Field(default_factory=PressConfig)
