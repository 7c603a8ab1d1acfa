"""ROS1 wire format of the messages the two Quest apps exchange, written from the message definitions.

No ROS is involved: ROS1 serialisation is little-endian with no padding (bool/uint8 1 byte,
int32/uint32/float32 4, float64 8, string = uint32 byte length + UTF-8 bytes, time = uint32 secs +
uint32 nsecs, Header = uint32 seq + time + string frame_id). Every message type here is a frozen
dataclass with ``serialize()`` and ``deserialize(data)``; deserialisation checks the exact size
(a payload that is one byte short or long is rejected, never guessed at) and bounds every string.

Whatever goes wrong, in either direction, the caller sees exactly one exception type,
:class:`Ros1Error`.

| type | layout | bytes |
|---|---|---|
| geometry_msgs/Twist | ``<6d`` | 48 |
| geometry_msgs/PoseStamped | Header + ``<7d`` | 72 + len(frame_id) |
| quest2ros/OVR2ROSInputs | ``<??ffff`` | 18 |
| quest2ros/OVR2ROSHapticFeedback | ``<ff`` | 8 |
| quest2_ros_msg/OVRbuttons | ``<??ffff??ffff`` | 36 |
| quest2_ros_msg/OVRHandPosRotVel | ``<6f`` | 24 |
| quest2_ros_msg/HapticFeedback | ``<ff`` + string | 12 + len(handid) |
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import ClassVar, Union

#: Longest string accepted in either direction [bytes]. frame ids and hand ids are a few bytes long.
MAX_STRING_BYTES = 1024

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

_U32 = struct.Struct("<I")
_TIME = struct.Struct("<II")
_TWIST = struct.Struct("<6d")
_POSE = struct.Struct("<7d")
_INPUTS = struct.Struct("<??ffff")
_FF = struct.Struct("<ff")
_BUTTONS = struct.Struct("<??ffff??ffff")
_VEL6F = struct.Struct("<6f")


class Ros1Error(ValueError):
    """A payload that is not the ROS1 serialisation of the expected type, or a value that cannot be sent."""


class _Reader:
    """Cursor over a payload; every read is bounds-checked."""

    __slots__ = ("data", "pos", "what")

    def __init__(self, data: bytes | bytearray | memoryview, what: str):
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise Ros1Error(f"{what}: payload must be bytes, not {type(data).__name__}")
        self.data = bytes(data)
        self.pos = 0
        self.what = what

    def unpack(self, st: struct.Struct) -> tuple:
        end = self.pos + st.size
        if end > len(self.data):
            raise Ros1Error(f"{self.what}: truncated at byte {self.pos} (need {st.size} more, have "
                            f"{len(self.data) - self.pos}; payload is {len(self.data)} bytes)")
        out = st.unpack_from(self.data, self.pos)
        self.pos = end
        return out

    def string(self) -> str:
        (n,) = self.unpack(_U32)
        if n > MAX_STRING_BYTES:
            raise Ros1Error(f"{self.what}: string length {n} exceeds {MAX_STRING_BYTES} bytes")
        end = self.pos + n
        if end > len(self.data):
            raise Ros1Error(f"{self.what}: string of {n} bytes runs past the end of the payload")
        raw = self.data[self.pos:end]
        self.pos = end
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise Ros1Error(f"{self.what}: string is not valid UTF-8") from None

    def done(self) -> None:
        if self.pos != len(self.data):
            raise Ros1Error(f"{self.what}: {len(self.data) - self.pos} unexpected trailing bytes "
                            f"(payload is {len(self.data)} bytes, message is {self.pos})")


def _pack(st: struct.Struct, what: str, *values) -> bytes:
    try:
        return st.pack(*values)
    except (struct.error, OverflowError, TypeError) as exc:
        raise Ros1Error(f"{what}: cannot serialise {values!r}: {exc}") from None


def _guarded(method):
    """Turn any failure while serialising (wrong arity, not a number, out of range) into Ros1Error."""
    def serialize(self) -> bytes:
        try:
            return method(self)
        except Ros1Error:
            raise
        except (struct.error, OverflowError, TypeError, ValueError, AttributeError) as exc:
            raise Ros1Error(f"{self.ROS_TYPE}: cannot serialise {self!r}: {exc}") from None
    serialize.__doc__ = method.__doc__
    return serialize


def _components(value, n: int, what: str, name: str) -> tuple:
    """A vector field with exactly ``n`` components (a short one must not borrow from the next field)."""
    try:
        out = tuple(value)
    except TypeError:
        raise Ros1Error(f"{what}: {name} must be a sequence of {n} numbers, not {type(value).__name__}") from None
    if len(out) != n:
        raise Ros1Error(f"{what}: {name} needs {n} components, got {len(out)}")
    return out


def _pack_string(value: str, what: str) -> bytes:
    if not isinstance(value, str):
        raise Ros1Error(f"{what}: string field must be str, not {type(value).__name__}")
    raw = value.encode("utf-8")
    if len(raw) > MAX_STRING_BYTES:
        raise Ros1Error(f"{what}: string of {len(raw)} bytes exceeds {MAX_STRING_BYTES}")
    return _U32.pack(len(raw)) + raw


# --------------------------------------------------------------------------------------------
# std_msgs / geometry_msgs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Time:
    secs: int = 0
    nsecs: int = 0


@dataclass(frozen=True, slots=True)
class Header:
    """std_msgs/Header: uint32 seq, time stamp, string frame_id."""

    seq: int = 0
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""

    def _serialize(self, what: str) -> bytes:
        return (_pack(_U32, what, self.seq) + _pack(_TIME, what, self.stamp.secs, self.stamp.nsecs)
                + _pack_string(self.frame_id, what))

    @classmethod
    def _read(cls, r: _Reader) -> "Header":
        (seq,) = r.unpack(_U32)
        secs, nsecs = r.unpack(_TIME)
        return cls(seq, Time(secs, nsecs), r.string())


@dataclass(frozen=True, slots=True)
class Twist:
    """geometry_msgs/Twist (Quest2ROS ``q2r_<hand>_hand_twist``): [m/s] and [rad/s]."""

    ROS_TYPE: ClassVar[str] = "geometry_msgs/Twist"
    linear: Vec3 = (0.0, 0.0, 0.0)
    angular: Vec3 = (0.0, 0.0, 0.0)

    @_guarded
    def serialize(self) -> bytes:
        return _pack(_TWIST, self.ROS_TYPE, *_components(self.linear, 3, self.ROS_TYPE, "linear"),
                     *_components(self.angular, 3, self.ROS_TYPE, "angular"))

    @classmethod
    def deserialize(cls, data: bytes) -> "Twist":
        r = _Reader(data, cls.ROS_TYPE)
        v = r.unpack(_TWIST)
        r.done()
        return cls(v[0:3], v[3:6])


@dataclass(frozen=True, slots=True)
class PoseStamped:
    """geometry_msgs/PoseStamped (Quest2ROS ``q2r_<hand>_hand_pose``): position [m], quaternion xyzw."""

    ROS_TYPE: ClassVar[str] = "geometry_msgs/PoseStamped"
    header: Header = field(default_factory=Header)
    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)

    @_guarded
    def serialize(self) -> bytes:
        return self.header._serialize(self.ROS_TYPE) + _pack(
            _POSE, self.ROS_TYPE, *_components(self.position, 3, self.ROS_TYPE, "position"),
            *_components(self.orientation, 4, self.ROS_TYPE, "orientation"))

    @classmethod
    def deserialize(cls, data: bytes) -> "PoseStamped":
        r = _Reader(data, cls.ROS_TYPE)
        header = Header._read(r)
        v = r.unpack(_POSE)
        r.done()
        return cls(header, v[0:3], v[3:7])


# --------------------------------------------------------------------------------------------
# quest2ros (the stock Quest2ROS app)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class OVR2ROSInputs:
    """quest2ros/OVR2ROSInputs: lower = A/X, upper = B/Y, index = trigger, middle = grip."""

    ROS_TYPE: ClassVar[str] = "quest2ros/OVR2ROSInputs"
    button_upper: bool = False
    button_lower: bool = False
    thumb_stick_horizontal: float = 0.0
    thumb_stick_vertical: float = 0.0
    press_index: float = 0.0
    press_middle: float = 0.0

    @_guarded
    def serialize(self) -> bytes:
        return _pack(_INPUTS, self.ROS_TYPE, bool(self.button_upper), bool(self.button_lower),
                     self.thumb_stick_horizontal, self.thumb_stick_vertical, self.press_index, self.press_middle)

    @classmethod
    def deserialize(cls, data: bytes) -> "OVR2ROSInputs":
        r = _Reader(data, cls.ROS_TYPE)
        v = r.unpack(_INPUTS)
        r.done()
        return cls(*v)


@dataclass(frozen=True, slots=True)
class OVR2ROSHapticFeedback:
    """quest2ros/OVR2ROSHapticFeedback (``q2r_<hand>_hand_haptic_feedback``): both in [0, 1]."""

    ROS_TYPE: ClassVar[str] = "quest2ros/OVR2ROSHapticFeedback"
    frequency: float = 0.0
    amplitude: float = 0.0

    @_guarded
    def serialize(self) -> bytes:
        return _pack(_FF, self.ROS_TYPE, self.frequency, self.amplitude)

    @classmethod
    def deserialize(cls, data: bytes) -> "OVR2ROSHapticFeedback":
        r = _Reader(data, cls.ROS_TYPE)
        v = r.unpack(_FF)
        r.done()
        return cls(*v)


# --------------------------------------------------------------------------------------------
# quest2_ros_msg (the paper's own Unity app)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class OVRButtons:
    """quest2_ros_msg/OVRbuttons (``ovr_inputs``): both hands; ``st`` = index trigger, ``lt`` = grip."""

    ROS_TYPE: ClassVar[str] = "quest2_ros_msg/OVRbuttons"
    rh_one_a: bool = False
    rh_two_b: bool = False
    rh_asx: float = 0.0
    rh_asy: float = 0.0
    rh_st: float = 0.0
    rh_lt: float = 0.0
    lh_three_x: bool = False
    lh_four_y: bool = False
    lh_asx: float = 0.0
    lh_asy: float = 0.0
    lh_st: float = 0.0
    lh_lt: float = 0.0

    @_guarded
    def serialize(self) -> bytes:
        return _pack(_BUTTONS, self.ROS_TYPE, bool(self.rh_one_a), bool(self.rh_two_b), self.rh_asx, self.rh_asy,
                     self.rh_st, self.rh_lt, bool(self.lh_three_x), bool(self.lh_four_y), self.lh_asx, self.lh_asy,
                     self.lh_st, self.lh_lt)

    @classmethod
    def deserialize(cls, data: bytes) -> "OVRButtons":
        r = _Reader(data, cls.ROS_TYPE)
        v = r.unpack(_BUTTONS)
        r.done()
        return cls(*v)


@dataclass(frozen=True, slots=True)
class OVRHandPosRotVel:
    """quest2_ros_msg/OVRHandPosRotVel (``ovr_<hand>_hand_vel``): Unity world frame, [m/s], [rad/s]."""

    ROS_TYPE: ClassVar[str] = "quest2_ros_msg/OVRHandPosRotVel"
    vel_x: float = 0.0
    vel_y: float = 0.0
    vel_z: float = 0.0
    vel_eul_x: float = 0.0
    vel_eul_y: float = 0.0
    vel_eul_z: float = 0.0

    @_guarded
    def serialize(self) -> bytes:
        return _pack(_VEL6F, self.ROS_TYPE, self.vel_x, self.vel_y, self.vel_z, self.vel_eul_x, self.vel_eul_y,
                     self.vel_eul_z)

    @classmethod
    def deserialize(cls, data: bytes) -> "OVRHandPosRotVel":
        r = _Reader(data, cls.ROS_TYPE)
        v = r.unpack(_VEL6F)
        r.done()
        return cls(*v)


@dataclass(frozen=True, slots=True)
class HapticFeedback:
    """quest2_ros_msg/HapticFeedback (``haptic_feedback``): frequency, amplitude in [0, 1], hand id."""

    ROS_TYPE: ClassVar[str] = "quest2_ros_msg/HapticFeedback"
    frequency: float = 0.0
    amplitude: float = 0.0
    handid: str = "right"

    @_guarded
    def serialize(self) -> bytes:
        return _pack(_FF, self.ROS_TYPE, self.frequency, self.amplitude) + _pack_string(self.handid, self.ROS_TYPE)

    @classmethod
    def deserialize(cls, data: bytes) -> "HapticFeedback":
        r = _Reader(data, cls.ROS_TYPE)
        frequency, amplitude = r.unpack(_FF)
        handid = r.string()
        r.done()
        return cls(frequency, amplitude, handid)


RosMessage = Union[Twist, PoseStamped, OVR2ROSInputs, OVR2ROSHapticFeedback, OVRButtons, OVRHandPosRotVel,
                   HapticFeedback]

#: ROS type name -> message class.
MESSAGES: dict[str, type] = {c.ROS_TYPE: c for c in (
    Twist, PoseStamped, OVR2ROSInputs, OVR2ROSHapticFeedback, OVRButtons, OVRHandPosRotVel, HapticFeedback)}

# The bare type name ("OVR2ROSInputs") also resolves, so an app rebuilt with a renamed message package
# still works; every bare name here is unique.
_BY_SHORT_NAME: dict[str, type] = {name.split("/", 1)[1]: c for name, c in MESSAGES.items()}


def lookup(message_name: str) -> type | None:
    """The message class for a ROS type name (``pkg/Type``, ``pkg/msg/Type`` or bare ``Type``), or None."""
    if not isinstance(message_name, str):
        return None
    cls = MESSAGES.get(message_name)
    if cls is None:
        cls = _BY_SHORT_NAME.get(message_name.rsplit("/", 1)[-1])
    return cls


def deserialize(message_name: str, data: bytes) -> RosMessage:
    """Decode ``data`` as ``message_name``; raises :class:`Ros1Error` on an unknown type or a bad payload."""
    cls = lookup(message_name)
    if cls is None:
        raise Ros1Error(f"unknown message type {message_name!r}")
    return cls.deserialize(data)


def serialize(msg: RosMessage) -> bytes:
    """Encode one of this module's messages; raises :class:`Ros1Error` on a value that does not fit."""
    if type(msg) not in MESSAGES.values():
        raise Ros1Error(f"cannot serialise {type(msg).__name__}: not a known ROS1 message")
    return msg.serialize()
