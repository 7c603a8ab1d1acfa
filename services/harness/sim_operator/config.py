"""Settings of ``t2h sim-operator`` (table ``[sim_operator]``): who operates, which object, how fast."""
from __future__ import annotations

from typing import ClassVar

from pydantic import Field

from t2h.services.runtime.config import Frozen, ServiceSettings
from t2h.services.sim import objects

from .logic import PROFILES


class SimOperatorConfig(Frozen):
    """Table ``[sim_operator]`` of ``t2h sim-operator``."""

    profile: str = Field("experienced", description=f"operator profile: {', '.join(PROFILES)}")
    object: str = Field("grape", description=f"the object to move: {', '.join(objects.NAMES)}")
    seed: int = Field(0, description="seed of this run's traits and noise")
    hand: str = Field("right", pattern="^(left|right)$", description="controller hand the operator uses")
    rate_hz: float = Field(60.0, gt=0, le=500, description="controller state rate [Hz] (Quest app: 60-72)")
    calibrate: bool = Field(True, description="press B at the start (calibration with nothing touching)")
    calibration_wait_s: float = Field(2.5, ge=0, description="wait after B before moving [s]")
    max_duration_s: float = Field(240.0, gt=0, description="give up after this long [s]")
    input_max_age_ms: float = Field(500.0, gt=0, description="inputs older than this are not seen [ms]")
    result_path: str = Field("", description="write the run's summary (JSON) here on exit; '' = don't")
    exit_when_done: bool = Field(True, description="stop the process when the task is done or failed")


class SimOperatorSettings(ServiceSettings):
    section: ClassVar[str] = "sim_operator"
    sim_operator: SimOperatorConfig = Field(default_factory=SimOperatorConfig)
