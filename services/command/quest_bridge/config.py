"""Settings of ``t2h quest-bridge`` (table ``[quest_bridge]``)."""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, field_validator

from t2h.services.runtime.config import Frozen, ServiceSettings

from .access import parse_network
from .logic import AUTHORS_ANGULAR, AUTHORS_LINEAR, AxisMap, parse_axes

#: The refresh is scheduled this fraction of ``haptic_refresh_ms`` after the last send, so that
#: scheduling and network jitter never stretch a gap past the configured bound (500 ms -> every 400 ms).
REFRESH_MARGIN = 0.8


class AxisMapConfig(Frozen):
    linear: tuple[str, str, str] = Field(
        AUTHORS_LINEAR, description="robot (x, y, z) velocity from the app's axes, e.g. ['-x','-z','y'] (authors)")
    angular: tuple[str, str, str] = Field(
        AUTHORS_ANGULAR, description="robot angular (x, y, z) from the app's, e.g. ['y','-z','-x'] (authors)")

    @field_validator("linear", "angular")
    @classmethod
    def _valid(cls, v: tuple[str, str, str]) -> tuple[str, str, str]:
        parse_axes(v)
        return v

    def axis_map(self) -> AxisMap:
        return AxisMap(tuple(self.linear), tuple(self.angular))


class QuestBridgeConfig(Frozen):
    """Table ``[quest_bridge]``."""

    host: str = Field("0.0.0.0", description="address to listen on (0.0.0.0 = every interface; who may connect: "
                                             "allow_loopback, allow, pairing)")
    port: int = Field(10000, ge=0, le=65535, description="ROS-TCP-Endpoint port the apps connect to (0 = any free)")
    hand: Literal["left", "right", "message"] = Field(
        "right", description="controller that vibrates; 'message' = the hand named in each feedback (paper: right)")
    axis_map: AxisMapConfig = Field(default_factory=AxisMapConfig,
                                    description="paper app (ovr_*): Unity world frame -> robot frame")
    q2r_axis_map: AxisMapConfig = Field(default_factory=AxisMapConfig,
                                        description="Quest2ROS app (q2r_*): app frame -> robot frame")
    allow_loopback: bool = Field(True, description="apps on this machine (127.0.0.0/8, ::1) may connect unasked")
    allow: list[str] = Field(default_factory=list,
                             description="headset addresses or networks that may connect unasked, "
                                         "e.g. ['192.168.1.37', '10.0.0.0/24']")
    pairing: bool = Field(True, description="an unknown address is refused and listed as a pairing request, "
                                            "confirmed with `t2h quest-bridge pair ADDRESS` (false: refused only)")
    pairing_store: str = Field("auto", description="file keeping paired addresses across restarts: 'auto' = "
                                                   "$XDG_STATE_HOME/t2h/quest-pairings-<robot>-<instance>.json, "
                                                   "'' = memory only, else a path")
    ownership: Literal["first", "all"] = Field(
        "first", description="first: the first app to stream valid input for claim_after_ms drives until it is gone "
                             "(or `t2h quest-bridge takeover`); all: every such app drives")
    claim_after_ms: float = Field(500.0, ge=0, le=10000,
                                  description="valid input streamed this long before an app may take the controls [ms]")
    stream_gap_ms: float = Field(250.0, gt=0, le=10000,
                                 description="a longer gap between valid samples restarts that stream [ms]")
    owner_timeout_ms: float = Field(1000.0, gt=0, le=60000,
                                    description="the controller silent this long is gone: another app may take over [ms]")
    haptics_to: Literal["all", "owner"] = Field(
        "all", description="apps that get the vibration: every subscribed app, or only the owner(s)")
    feedback_max_age_ms: float = Field(250.0, gt=0, le=10000,
                                       description="older feedback counts as missing: amplitude 0 [ms]")
    haptic_refresh_ms: float = Field(500.0, gt=0, le=1900,
                                     description="re-send the vibration at least this often (headset stops after 2 s) [ms]")
    require_haptics_alive: bool = Field(True, description="amplitude 0 while no haptics service liveliness token exists")
    max_connections: int = Field(8, ge=1, le=256, description="simultaneous app connections")
    max_payload_bytes: int = Field(65536, ge=64, le=16 * 1024 * 1024, description="largest frame payload accepted [bytes]")
    frame_timeout_ms: float = Field(2000.0, gt=0, description="a frame must complete within this, else close [ms]")
    idle_timeout_ms: float = Field(30000.0, ge=0, description="close a connection silent for this long; 0 = never [ms]")
    max_send_buffer_bytes: int = Field(262144, ge=1024, description="unsent bytes per app before it counts as stalled")

    @field_validator("allow")
    @classmethod
    def _networks(cls, v: list[str]) -> list[str]:
        if len(v) > 256:
            raise ValueError("at most 256 allow entries")
        for entry in v:
            parse_network(entry)
        return v

    @property
    def refresh_period_ms(self) -> float:
        """When a refresh is due after the last send [ms] (below ``haptic_refresh_ms``: see REFRESH_MARGIN)."""
        return REFRESH_MARGIN * self.haptic_refresh_ms


class QuestBridgeSettings(ServiceSettings):
    section: ClassVar[str] = "quest_bridge"
    quest_bridge: QuestBridgeConfig = Field(default_factory=QuestBridgeConfig)
