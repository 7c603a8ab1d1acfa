"""Settings of ``t2h script-operator`` (table ``[script_operator]``)."""
from __future__ import annotations

from typing import ClassVar

from pydantic import Field

from t2h.services.runtime.config import Frozen, ServiceSettings


class ScriptOperatorConfig(Frozen):
    """Table ``[script_operator]``."""

    script: str | None = Field(None, description="TOML or JSON timeline of segments; none = the built-in script")
    rate_hz: float = Field(72.0, gt=0.0, le=1000.0, description="controller state rate [Hz] (the Quest app: 72)")
    loop: bool = Field(False, description="start over when the script ends instead of exiting")


class ScriptOperatorSettings(ServiceSettings):
    section: ClassVar[str] = "script_operator"
    script_operator: ScriptOperatorConfig = Field(default_factory=ScriptOperatorConfig)
