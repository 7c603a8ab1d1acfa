"""The message contract: every type that crosses a process boundary.

pydantic v2 models, msgpack on the wire (see :mod:`schemas.codec`). Each type has a schema name and
a version; each message has a :class:`Header` (sequence number, acquisition stamp in ns, source id).
Units are SI and carried in field names where they are not obvious (``_m``, ``_ns``, ``_mps``).
"""
from __future__ import annotations

import math
from typing import Annotated, Literal

import pydantic
from pydantic import Field, field_validator, model_validator

from .codec import Blob, Message
from .types import Finite, Hand, Id, Quat, Unit, Vec3

#: Bytes per pixel of each raw pixel format.
PIXEL_FORMATS: dict[str, int] = {"bgr8": 3, "rgb8": 3, "gray8": 1}
MAX_IMAGE_SIDE = 4096
#: Largest tactile frame payload accepted [bytes]: a raw 2560x2048 bgr8 frame and its envelope
#: (a DIGIT's VGA frame is 921,600 bytes).
MAX_FRAME_BYTES = 16 * 1024 * 1024


class Header(pydantic.BaseModel):
    """On every message: who sent it, in which order, and when the data was acquired."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    seq: int = Field(ge=0, lt=2**63, description="per-publisher sequence number, starts at 0")
    stamp_ns: int = Field(ge=0, lt=2**63, description="acquisition time, ns since the epoch (service clock)")
    source: Id = Field(description="id of the producing service instance / device")


# --------------------------------------------------------------------------------------------
# Tactile (sensor service)
# --------------------------------------------------------------------------------------------


class TactileFrame(Message):
    """One tactile image. ``encoding="raw"`` for the edge host, ``"jpeg"`` for thin links.

    Version 2: ``data`` travels after the envelope (:mod:`schemas.codec`, blob framing), so the
    pixels are copied neither into nor out of msgpack; a decoded frame's ``data`` is a read-only
    view of the received payload."""

    SCHEMA = "t2h.TactileFrame"
    VERSION = 2
    MAX_BYTES = MAX_FRAME_BYTES
    BLOB = "data"

    header: Header
    sensor_id: Id
    height: int = Field(ge=1, le=MAX_IMAGE_SIDE)
    width: int = Field(ge=1, le=MAX_IMAGE_SIDE)
    pixel_format: Literal["bgr8", "rgb8", "gray8"] = "bgr8"
    encoding: Literal["raw", "jpeg"] = "raw"
    frame_index: int = Field(default=0, ge=0, description="index of the frame since the driver opened")
    data: Blob

    @model_validator(mode="after")
    def _check_size(self) -> "TactileFrame":
        if self.encoding == "raw":
            want = self.height * self.width * PIXEL_FORMATS[self.pixel_format]
            if len(self.data) != want:
                raise ValueError(
                    f"raw {self.pixel_format} {self.width}x{self.height} needs {want} bytes, got {len(self.data)}"
                )
        elif len(self.data) < 4 or self.data[:2] != b"\xff\xd8":
            raise ValueError("jpeg data does not start with an SOI marker")
        return self


class SensorContact(Message):
    """Per-sensor result of Algorithm 1: the variation ratio p of the latest frame."""

    SCHEMA = "t2h.SensorContact"
    VERSION = 1

    header: Header  # stamp_ns = acquisition stamp of the tactile frame it was computed from
    sensor_id: Id
    p: Unit = Field(description="variation ratio: fraction of changed pixels, [0,1]")
    calibrated: bool
    eta: Unit | None = Field(default=None, description="noise threshold of this sensor, [0,1]")
    stale: bool = False
    c: int = Field(default=2, ge=1, le=16, description="binary images multiplied in V (haptics.c)")
    compat: Literal["paper", "authors-code"] = Field(default="paper", description="detector variant (haptics.compat)")


class VariationImage(Message):
    """Algorithm 1's binary image B of one frame (255 where the difference to the reference is at
    least eta), for a live view: published by the haptics service at a reduced rate, and only while
    someone subscribes to it."""

    SCHEMA = "t2h.VariationImage"
    VERSION = 1
    #: one mono8 byte per pixel of the largest tactile frame, and its envelope (a QVGA image is 76.8 kB,
    #: above the 64 KiB default)
    MAX_BYTES = MAX_FRAME_BYTES // 3 + 4096

    header: Header  # stamp_ns = acquisition stamp of the tactile frame it was computed from
    sensor_id: Id
    height: int = Field(ge=1, le=MAX_IMAGE_SIDE)
    width: int = Field(ge=1, le=MAX_IMAGE_SIDE)
    p: Unit = Field(description="variation ratio of the same frame, [0,1]")
    data: bytes = Field(description="height x width bytes, 0 or 255 (mono8)")

    @model_validator(mode="after")
    def _check_size(self) -> "VariationImage":
        if len(self.data) != self.height * self.width:
            raise ValueError(f"mono8 {self.width}x{self.height} needs {self.height * self.width} bytes, "
                             f"got {len(self.data)}")
        return self


class HapticFeedback(Message):
    """Algorithm 2's output: the vibration the operator should feel (version 2: ``late_sensors``)."""

    SCHEMA = "t2h.HapticFeedback"
    VERSION = 2

    header: Header
    amplitude: Unit = Field(description="vibration amplitude f, [0,1]")
    frequency: Unit = Field(default=1.0, description="vibration frequency, normalised [0,1] as on the Quest")
    hand: Hand = "right"
    p: Unit = 0.0
    state: Literal["uncalibrated", "calibrating", "active", "stale"] = "active"
    pattern: Literal["continuous", "slip"] = "continuous"
    frame_stamps_ns: dict[Id, int] = Field(default_factory=dict, description="sensor -> acquisition stamp used")
    stale_sensors: list[Id] = Field(default_factory=list)
    late_sensors: list[Id] = Field(default_factory=list, description="sensors whose frame of this pair had not "
                                   "arrived in time: their newest (older) frame was used (haptics.pairing)")


class CalibrationRequest(Message):
    """Ask the haptics service to (re)take the reference images and noise thresholds."""

    SCHEMA = "t2h.CalibrationRequest"
    VERSION = 1

    header: Header
    sensors: list[Id] = Field(default_factory=list, description="sensors to calibrate; empty = all")
    reason: str = Field(default="request", max_length=200)


class SensorCalibration(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    state: Literal["uncalibrated", "calibrating", "calibrated", "failed"]
    eta: Unit | None = None
    frames: int = Field(default=0, ge=0, description="frames collected in the current calibration")


class CalibrationStatus(Message):
    """Progress and result of the tactile calibration."""

    SCHEMA = "t2h.CalibrationStatus"
    VERSION = 1

    header: Header
    state: Literal["uncalibrated", "calibrating", "calibrated", "failed"]
    progress: Unit = 0.0
    calibration_id: int = Field(default=0, ge=0)
    sensors: dict[Id, SensorCalibration] = Field(default_factory=dict)
    message: str = Field(default="", max_length=500)


class Health(Message):
    """Published by every service at 1 Hz."""

    SCHEMA = "t2h.Health"
    VERSION = 1

    header: Header
    service: Id
    instance: Id
    state: Literal["ok", "degraded", "starting", "stopping"] = "ok"
    uptime_s: Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
    counters: dict[str, int] = Field(default_factory=dict)
    latency_ms: dict[str, Finite] = Field(default_factory=dict)
    flags: list[str] = Field(default_factory=list, description="active warnings, e.g. 'left:stale'")


# --------------------------------------------------------------------------------------------
# Simulation (world -> simulated sensors)
# --------------------------------------------------------------------------------------------


class SimContact(Message):
    """What the simulated world presses onto one simulated gel (drives the `sim` sensor driver)."""

    SCHEMA = "t2h.SimContact"
    VERSION = 1

    header: Header
    sensor_id: Id
    depth_m: Annotated[float, Field(ge=0.0, le=0.01, allow_inf_nan=False)] = 0.0
    radius_m: Annotated[float, Field(gt=0.0, le=0.5, allow_inf_nan=False)] = 0.01
    shape: Literal["sphere", "cylinder", "box"] = "sphere"
    shift_m: tuple[Finite, Finite] = (0.0, 0.0)
    object_id: str = Field(default="", max_length=64)


# --------------------------------------------------------------------------------------------
# Operator and robot (command path)
# --------------------------------------------------------------------------------------------


class ControllerState(Message):
    """One hand of the operator's controller, in the robot frame (after the axis map)."""

    SCHEMA = "t2h.ControllerState"
    VERSION = 1

    header: Header  # stamp_ns = when the app's sample arrived at the bridge
    hand: Hand
    linear_mps: Vec3 = (0.0, 0.0, 0.0)
    angular_radps: Vec3 = (0.0, 0.0, 0.0)
    button_a: bool = False  # A (right) / X (left): the lower face button
    button_b: bool = False  # B (right) / Y (left): the upper face button
    index_trigger: Unit = 0.0
    grip_trigger: Unit = 0.0
    thumbstick: tuple[Finite, Finite] = (0.0, 0.0)
    position_m: Vec3 | None = None
    orientation_xyzw: Quat | None = None
    app: str = Field(default="", max_length=64, description="which app / transport produced it")
    session: int = Field(default=0, ge=0, description="which connection of that app: changes when another app "
                         "takes the controls (the commander then requires the deadman to be pressed again)")


class BridgeRequest(Message):
    """The operator's say over the headset port (``t2h quest-bridge pair`` / ``takeover`` / ``status``,
    the console): pair or unpair a headset address, hand the controls to a connection."""

    SCHEMA = "t2h.BridgeRequest"
    VERSION = 1

    header: Header
    action: Literal["status", "pair", "unpair", "takeover"] = "status"
    address: str = Field(default="", max_length=64, description="pair/unpair: the headset's IP address; "
                         "takeover: the address whose newest streaming connection takes the controls")
    connection: int = Field(default=0, ge=0, description="takeover: this connection (0: by address)")


class BridgeConnection(pydantic.BaseModel):
    """One app connection as the bridge sees it."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    connection: int = Field(ge=0, description="connection id (ControllerState.session when it drives)")
    peer: str = Field(max_length=80, description="address:port")
    app: str = Field(default="", max_length=64)
    registered: bool = False
    streaming: bool = False
    streamed_ms: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    owner: bool = False


class PairingRequest(pydantic.BaseModel):
    """An unknown headset address that tried to connect and waits for the operator to pair it."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid")

    address: str = Field(max_length=64)
    attempts: int = Field(ge=1)
    first_seen_s_ago: Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
    last_seen_s_ago: Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


class BridgeStatus(Message):
    """The bridge's answer to a :class:`BridgeRequest`: what it did, and who is connected / asks in."""

    SCHEMA = "t2h.BridgeStatus"
    VERSION = 1

    header: Header
    ok: bool = True
    message: str = Field(default="", max_length=500)
    connections: list[BridgeConnection] = Field(default_factory=list, max_length=256)
    pending: list[PairingRequest] = Field(default_factory=list, max_length=64)
    paired: list[str] = Field(default_factory=list, max_length=256)
    allow: list[str] = Field(default_factory=list, max_length=258, description="allowed without pairing")


class OperatorCommand(Message):
    """The teleoperation mapping's output (twist + gripper intent) towards the commander."""

    SCHEMA = "t2h.OperatorCommand"
    VERSION = 1

    header: Header
    linear_mps: Vec3 = (0.0, 0.0, 0.0)
    angular_radps: Vec3 = (0.0, 0.0, 0.0)
    deadman: bool = False
    gripper: Literal["none", "close", "open", "stop"] = "none"
    gripper_speed_mps: Annotated[float, Field(ge=0.0, le=0.2, allow_inf_nan=False)] = 0.0


class GraspTighten(Message):
    """Autonomy's request to tighten the grasp by ``delta_m`` (never moves the arm)."""

    SCHEMA = "t2h.GraspTighten"
    VERSION = 1

    header: Header
    delta_m: Annotated[float, Field(gt=0.0, le=0.01, allow_inf_nan=False)] = 0.001
    grasp_id: int = Field(default=0, ge=0)
    slip_count: int = Field(default=0, ge=0)


class EStop(Message):
    """Latch (``engage=True``) or explicitly reset (``engage=False``) the commander's E-stop."""

    SCHEMA = "t2h.EStop"
    VERSION = 1

    header: Header
    engage: bool = True
    reason: str = Field(default="", max_length=200)


class RobotState(Message):
    """The commander's view of the robot, published at >= 100 Hz."""

    SCHEMA = "t2h.RobotState"
    VERSION = 1

    header: Header
    backend: str = Field(max_length=32)
    position_m: Vec3
    orientation_xyzw: Quat = (0.0, 0.0, 0.0, 1.0)
    linear_mps: Vec3 = (0.0, 0.0, 0.0)
    angular_radps: Vec3 = (0.0, 0.0, 0.0)
    gripper_width_m: Annotated[float, Field(ge=0.0, le=0.2, allow_inf_nan=False)]
    gripper_speed_mps: Finite = 0.0
    grasped: bool = False
    grasp_id: int = Field(default=0, ge=0)
    mode: Literal["idle", "teleop", "watchdog", "estop", "stopped", "error"] = "idle"
    estop: bool = False
    autonomy_allowed: bool = True
    last_command_age_ms: Annotated[float, Field(ge=0.0)] | None = None
    workspace_limited: bool = False
    message: str = Field(default="", max_length=200)

    @field_validator("orientation_xyzw")
    @classmethod
    def _unit_quat(cls, q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        n = math.sqrt(sum(c * c for c in q))
        if not 0.9 < n < 1.1:
            raise ValueError("orientation is not a unit quaternion")
        return q


# --------------------------------------------------------------------------------------------
# Autonomy
# --------------------------------------------------------------------------------------------


class AutonomyEnable(Message):
    """Enable, disable or toggle the slip-prevention autonomy at runtime."""

    SCHEMA = "t2h.AutonomyEnable"
    VERSION = 1

    header: Header
    action: Literal["enable", "disable", "toggle"]


class AutonomyState(Message):
    SCHEMA = "t2h.AutonomyState"
    VERSION = 1

    header: Header
    enabled: bool
    state: Literal["disabled", "idle", "referencing", "monitoring", "stale"]
    slip_count: int = Field(default=0, ge=0)
    zeta: Unit = 0.0
    grasp_id: int = Field(default=0, ge=0)
    p_bar: dict[Id, Unit] = Field(default_factory=dict)
    message: str = Field(default="", max_length=200)


class SlipEvent(Message):
    SCHEMA = "t2h.SlipEvent"
    VERSION = 1

    header: Header  # stamp_ns = acquisition stamp of the frame in which the slip was seen
    sensor_id: Id
    p_bar: Unit
    zeta: Unit
    slip_count: int = Field(ge=1, description="#slip after this event")
    grasp_id: int = Field(default=0, ge=0)


class ObjectState(Message):
    """The simulated world's object: where it is and what happened to it."""

    SCHEMA = "t2h.ObjectState"
    VERSION = 1

    header: Header
    object_id: str = Field(max_length=64)
    position_m: Vec3
    held: bool = False
    slipping: bool = False
    dropped: bool = False
    attached: bool = False
    damaged: bool = False
    in_bowl: bool = False
    grip_force_n: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    max_force_n: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0
    slip_m: Finite = 0.0


ALL_MESSAGES: tuple[type[Message], ...] = (
    TactileFrame,
    SensorContact,
    VariationImage,
    HapticFeedback,
    CalibrationRequest,
    CalibrationStatus,
    Health,
    SimContact,
    ControllerState,
    BridgeRequest,
    BridgeStatus,
    OperatorCommand,
    GraspTighten,
    EStop,
    RobotState,
    AutonomyEnable,
    AutonomyState,
    SlipEvent,
    ObjectState,
)
