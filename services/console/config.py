"""Settings of ``t2h console`` (table ``[console]``): where the page is served, what it shows, its input bounds.

The console can engage and reset the robot's E-stop, so it binds to loopback unless
``allow_lan`` says otherwise, and a non-loopback ``host`` without it is a configuration error.
"""
from __future__ import annotations

import ipaddress
from typing import ClassVar, Literal

from pydantic import Field, field_validator, model_validator

from t2h.services.runtime.config import Frozen, SensorIds, ServiceSettings

LOOPBACK_NAMES = ("localhost",)


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback IP literals (127.0.0.0/8, ::1)."""
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class ConsoleConfig(Frozen):
    host: str = Field("127.0.0.1", min_length=1, max_length=253,
                      description="address the web server binds to (loopback unless allow_lan)")
    port: int = Field(8090, ge=0, le=65535, description="TCP port of the page (0 = any free port, printed)")
    allow_lan: bool = Field(False, description="allow a non-loopback host, e.g. 0.0.0.0: anyone who reaches the "
                            "port can stop the robot and reset its E-stop (trusted networks only)")
    allowed_hosts: list[str] = Field(
        default_factory=list, description="host names the page may be opened under besides localhost and IP "
        "literals, e.g. [\"lab-pc.local\"] (guards against DNS rebinding)")
    allowed_origins: list[str] = Field(
        default_factory=list, description="other origins that may open the WebSocket, e.g. [\"http://lab-pc:8090\"] "
        "(default: only the page's own)")
    sensors: SensorIds = Field(default_factory=lambda: ["left", "right"], max_length=8, description="tactile sensors shown")
    image_input: Literal["raw", "jpeg"] = Field("raw", description="tactile stream shown: raw or jpeg")
    image_rate_hz: float = Field(4.0, gt=0, le=30, description="tactile and variation images pushed to the page [Hz]")
    state_rate_hz: float = Field(10.0, gt=0, le=30, description="state and plot pushed to the page [Hz]")
    jpeg_quality: int = Field(80, ge=10, le=100, description="JPEG quality of the images sent to the page [-]")
    image_max_age_ms: float = Field(1000.0, gt=0, description="an image older than this is shown as stale [ms]")
    state_max_age_ms: float = Field(1000.0, gt=0, description="robot/autonomy/feedback state older than this is "
                                    "shown as stale [ms]")
    plot_window_s: float = Field(10.0, gt=0, le=120, description="time span of the f / p plot [s]")
    plot_bucket_ms: float = Field(50.0, ge=5, le=1000, description="plot resolution: the max of each bucket [ms]")
    health_silent_s: float = Field(3.0, gt=0, description="an alive service with no health for this long is "
                                   "shown as silent [s]")
    max_clients: int = Field(8, ge=1, le=64, description="pages connected at once (more are refused)")
    max_message_bytes: int = Field(1024, ge=128, le=65536, description="largest message a page may send [bytes]")
    commands_per_s: float = Field(5.0, gt=0, le=100, description="sustained commands per page [1/s]")
    command_burst: int = Field(10, ge=1, le=100, description="commands a page may send at once [-]")
    reset_confirm_s: float = Field(10.0, gt=0, le=120, description="time to confirm an E-stop reset after "
                                   "asking for it [s]")
    request_timeout_s: float = Field(3.0, gt=0, le=30, description="wait for the commander / autonomy reply [s]")
    calibrate_timeout_s: float = Field(30.0, gt=0, le=300, description="wait for the calibration result [s]")

    @field_validator("allowed_hosts")
    @classmethod
    def _hosts(cls, v: list[str]) -> list[str]:
        if len(v) > 32 or any(not h or len(h) > 253 or ":" in h or "/" in h for h in v):
            raise ValueError("allowed_hosts: at most 32 host names, without port or scheme")
        return [h.lower() for h in v]

    @field_validator("allowed_origins")
    @classmethod
    def _origins(cls, v: list[str]) -> list[str]:
        if len(v) > 32 or any(not o.startswith(("http://", "https://")) or o.endswith("/") for o in v):
            raise ValueError("allowed_origins: at most 32 origins like http://host:port (no trailing /)")
        return [o.lower() for o in v]

    @model_validator(mode="after")
    def _bind_rule(self) -> "ConsoleConfig":
        if not is_loopback(self.host) and not self.allow_lan:
            raise ValueError(f"console.host={self.host} is not a loopback address: the console can stop the robot "
                             "and reset its E-stop, so serving it on the network is an explicit choice "
                             "(add console.allow_lan=true)")
        return self


class ConsoleSettings(ServiceSettings):
    section: ClassVar[str] = "console"
    console: ConsoleConfig = Field(default_factory=ConsoleConfig)
