"""Settings of ``t2h commander`` (table ``[commander]`` and its sub-tables).

The backend is chosen by one discriminator, ``commander.backend`` (``kinematic`` | ``franky``), and
each backend is configured by its own model in its own table named after it
(``[commander.kinematic]``, ``[commander.franky]``); only the chosen one is read. The tables sit
beside the discriminator rather than under it (a union at ``commander.backend``) on purpose: an
override of the kind alone (``--set commander.backend=franky``, as deploy/compose.hardware.yaml
does) then keeps a site file's ``[commander.franky]`` table (the robot's address) instead of
replacing the whole table, and one file can hold the settings of both backends.

The mapping's parameters live beside the mapping (:class:`~.mapping.MappingConfig`), the safety
limits and the gripper's beside the arbiter (:mod:`.arbitration`), each backend's beside it.
"""
from __future__ import annotations

from typing import ClassVar

from pydantic import Field, model_validator

from t2h.services.runtime.config import Frozen, ServiceSettings

from .arbitration import GripperConfig, SafetyConfig
from .backends import BACKENDS, BackendKind, FrankyConfig, KinematicConfig
from .mapping import MappingConfig


class CommanderConfig(Frozen):
    """Table ``[commander]``."""

    backend: BackendKind = Field(
        "kinematic", description="robot backend, configured by the table of that name: kinematic | franky")
    control_rate_hz: float = Field(200.0, gt=0, le=1000, description="control cycle rate [Hz]")
    state_rate_hz: float = Field(100.0, gt=0, le=1000, description="robot state publication rate [Hz] (>= 100)")
    follow_world: bool = Field(True, description="kinematic backend: read the simulated world's grip force")
    object_max_age_ms: float = Field(200.0, gt=0, description="world object state older than this is ignored [ms]")
    object_lost_ms: float = Field(2000.0, gt=0, description="no world object state for this long: the world is gone, "
                                  "the grasp flag falls back to the fingers; shorter gaps keep the last grip force [ms]")
    publish_command: bool = Field(True, description="publish the applied command on robot/command")
    stop_timeout_s: float = Field(2.0, gt=0, le=30, description="on shutdown, wait this long for the arm to rest [s]")
    mapping: MappingConfig = Field(default_factory=MappingConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    gripper: GripperConfig = Field(default_factory=GripperConfig)
    # One table per backend kind, typed by that backend's own model (see BACKENDS).
    kinematic: KinematicConfig = Field(default_factory=KinematicConfig)
    franky: FrankyConfig = Field(default_factory=FrankyConfig)

    @model_validator(mode="after")
    def _rates(self) -> "CommanderConfig":
        if self.state_rate_hz > self.control_rate_hz:
            raise ValueError("state_rate_hz cannot exceed control_rate_hz (state is published from the control cycle)")
        return self

    @property
    def backend_config(self) -> Frozen:
        """The chosen backend's own settings (its table)."""
        return getattr(self, self.backend)

    @property
    def backend_class(self):
        return BACKENDS[self.backend]


class CommanderSettings(ServiceSettings):
    section: ClassVar[str] = "commander"
    commander: CommanderConfig = Field(default_factory=CommanderConfig)
