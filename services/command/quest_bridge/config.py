"""Settings of ``t2h quest-bridge`` (table ``[quest_bridge]``)."""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, field_validator, model_validator

from t2h.services.runtime.config import Frozen, ServiceSettings

from .access import parse_network
from .logic import AUTHORS_ANGULAR, AUTHORS_LINEAR, AxisMap, parse_axes
from .webxr import WEBXR_ANGULAR, WEBXR_LINEAR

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


class WebXRAxisMapConfig(AxisMapConfig):
    linear: tuple[str, str, str] = Field(
        WEBXR_LINEAR, description="robot (x, y, z) velocity from the WebXR reference space's axes (right-handed, "
                                  "y up, -z ahead): the same motion as the authors' Unity map")
    angular: tuple[str, str, str] = Field(WEBXR_ANGULAR, description="robot angular (x, y, z) from WebXR's")


class WebXRConfig(Frozen):
    """Table ``[quest_bridge.webxr]``: the headset's browser as a second front end of the same bridge."""

    enabled: bool = Field(False, description="serve the WebXR page over HTTPS (`t2h quest-webxr` turns it on)")
    host: str = Field("", max_length=253, description="address the page is served on; '' = quest_bridge.host "
                                                      "(who may connect: the same allow_loopback, allow, pairing)")
    port: int = Field(8443, ge=0, le=65535, description="HTTPS port of the page (0 = any free port, printed)")
    certificate: str = Field("auto", min_length=1, description="TLS certificate (PEM): 'auto' = $XDG_STATE_HOME/t2h/"
                                                 "quest-webxr-<robot>-<instance>.crt, created self-signed on first "
                                                 "run; else a path (created there if missing)")
    key: str = Field("", description="its private key (PEM); '' (or 'auto') = the certificate's path with .key")
    allowed_hosts: list[str] = Field(default_factory=list,
                                     description="host names the page may be opened under besides IP literals and "
                                                 "localhost, e.g. [\"lab-pc.local\"] (DNS-rebinding guard)")
    axis_map: WebXRAxisMapConfig = Field(default_factory=WebXRAxisMapConfig,
                                         description="WebXR reference space -> robot frame")
    pulse_renew_ms: float = Field(100.0, ge=20, le=1000,
                                  description="a vibrating controller gets a new pulse at least this often [ms]")
    pulse_ms: float = Field(200.0, ge=20, le=2000, description="length of each pulse: a controller whose bridge "
                                                               "or page is gone stops within this [ms]")
    max_pages: int = Field(4, ge=1, le=64, description="pages connected at once (the one least like a "
                                                       "working controller gives its place to a newcomer)")
    max_message_bytes: int = Field(4096, ge=512, le=65536, description="largest message a page may send [bytes]")
    max_frames_per_s: float = Field(200.0, gt=0, le=1000,
                                    description="controller frames per page, sustained (the headset: 72-120) [1/s]")
    frame_burst: int = Field(40, ge=1, le=1000, description="frames a page may send at once above that rate")
    max_frame_gap_ms: float = Field(100.0, gt=0, le=1000,
                                    description="finite differences span at most this between two poses [ms]")

    @field_validator("allowed_hosts")
    @classmethod
    def _hosts(cls, v: list[str]) -> list[str]:
        if len(v) > 32 or any(not h or len(h) > 253 or any(c in h for c in ":/@ ") for h in v):
            raise ValueError("allowed_hosts: at most 32 host names, without port or scheme")
        return [h.lower() for h in v]

    @model_validator(mode="after")
    def _pulses(self) -> "WebXRConfig":
        if self.pulse_ms < self.pulse_renew_ms:
            raise ValueError("webxr.pulse_ms must be at least webxr.pulse_renew_ms, or the vibration has gaps")
        return self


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
    webxr: WebXRConfig = Field(default_factory=WebXRConfig, description="the WebXR page (headset browser)")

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
