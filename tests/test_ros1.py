"""ROS1 wire format of the Quest apps' messages: known byte layouts, round trips, hostile payloads.

The expected bytes below are written out by hand (IEEE 754 little-endian constants), not produced
with ``struct``, so a wrong format string in the codec cannot agree with itself.
"""
from __future__ import annotations

import dataclasses
import math
import random
import struct

import pytest

from t2h.services.command.quest_bridge import ros1
from t2h.services.command.quest_bridge.ros1 import (
    HapticFeedback,
    Header,
    OVR2ROSHapticFeedback,
    OVR2ROSInputs,
    OVRButtons,
    OVRHandPosRotVel,
    PoseStamped,
    Ros1Error,
    Time,
    Twist,
)

# little-endian constants
D0 = "0000000000000000"        # float64 0.0
D1 = "000000000000f03f"        # float64 1.0
DM2 = "00000000000000c0"       # float64 -2.0
D05 = "000000000000e03f"       # float64 0.5
F0 = "00000000"                # float32 0.0
F1 = "0000803f"                # float32 1.0
F05 = "0000003f"               # float32 0.5
FM1 = "000080bf"               # float32 -1.0
F025 = "0000803e"              # float32 0.25
T, FALSE = "01", "00"


def h(*parts: str) -> bytes:
    return bytes.fromhex("".join(parts))


KNOWN = [
    pytest.param(Twist((1.0, 0.0, 0.0), (0.0, 0.0, -2.0)), h(D1, D0, D0, D0, D0, DM2), id="Twist"),
    pytest.param(PoseStamped(Header(7, Time(1, 2), ""), (0.5, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)),
                 h("07000000", "01000000", "02000000", "00000000", D05, D0, D1, D0, D0, D0, D1), id="PoseStamped"),
    pytest.param(PoseStamped(Header(0, Time(0, 0), "map"), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
                 h("00000000" * 3, "03000000", "6d6170", D0, D0, D0, D0, D0, D0, D1), id="PoseStamped-frame_id"),
    pytest.param(OVR2ROSInputs(button_upper=True, button_lower=False, thumb_stick_horizontal=-1.0,
                               thumb_stick_vertical=0.5, press_index=1.0, press_middle=0.25),
                 h(T, FALSE, FM1, F05, F1, F025), id="OVR2ROSInputs"),
    pytest.param(OVR2ROSHapticFeedback(frequency=0.5, amplitude=1.0), h(F05, F1), id="OVR2ROSHapticFeedback"),
    pytest.param(OVRButtons(rh_one_a=True, rh_two_b=False, rh_asx=0.5, rh_asy=-1.0, rh_st=1.0, rh_lt=0.0,
                            lh_three_x=False, lh_four_y=True, lh_asx=0.0, lh_asy=0.25, lh_st=0.0, lh_lt=1.0),
                 h(T, FALSE, F05, FM1, F1, F0, FALSE, T, F0, F025, F0, F1), id="OVRbuttons"),
    pytest.param(OVRHandPosRotVel(1.0, -1.0, 0.5, 0.0, 0.25, 1.0), h(F1, FM1, F05, F0, F025, F1),
                 id="OVRHandPosRotVel"),
    pytest.param(HapticFeedback(0.5, 1.0, "right"), h(F05, F1, "05000000", "7269676874"), id="HapticFeedback"),
    pytest.param(HapticFeedback(0.0, 0.0, ""), h(F0, F0, "00000000"), id="HapticFeedback-empty-hand"),
]

SIZES = {Twist: 48, PoseStamped: 72, OVR2ROSInputs: 18, OVR2ROSHapticFeedback: 8, OVRButtons: 36,
         OVRHandPosRotVel: 24, HapticFeedback: 12}


@pytest.mark.parametrize("msg,wire", KNOWN)
def test_known_byte_layout(msg, wire):
    assert msg.serialize() == wire
    assert ros1.serialize(msg) == wire
    assert type(msg).deserialize(wire) == msg
    assert ros1.deserialize(msg.ROS_TYPE, wire) == msg


def test_sizes_match_the_protocol_table():
    for cls, size in SIZES.items():
        msg = cls(handid="") if cls is HapticFeedback else cls()
        assert len(msg.serialize()) == size, cls.ROS_TYPE
    assert len(HapticFeedback(0.0, 0.0, "right").serialize()) == 17
    assert len(PoseStamped(Header(frame_id="world")).serialize()) == 77


def test_every_supported_type_is_covered():
    assert set(ros1.MESSAGES.values()) == set(SIZES)
    assert set(ros1.MESSAGES) == {
        "geometry_msgs/Twist", "geometry_msgs/PoseStamped", "quest2ros/OVR2ROSInputs",
        "quest2ros/OVR2ROSHapticFeedback", "quest2_ros_msg/OVRbuttons", "quest2_ros_msg/OVRHandPosRotVel",
        "quest2_ros_msg/HapticFeedback"}


def _f32(rng: random.Random) -> float:
    return struct.unpack("<f", struct.pack("<f", rng.uniform(-10, 10)))[0]


def _random(cls, rng: random.Random):
    if cls is Twist:
        return Twist(tuple(rng.uniform(-5, 5) for _ in range(3)), tuple(rng.uniform(-5, 5) for _ in range(3)))
    if cls is PoseStamped:
        return PoseStamped(Header(rng.randrange(2**32), Time(rng.randrange(2**32), rng.randrange(10**9)),
                                  rng.choice(["", "world", "héllo"])),
                           tuple(rng.uniform(-5, 5) for _ in range(3)), tuple(rng.uniform(-1, 1) for _ in range(4)))
    if cls is HapticFeedback:
        return HapticFeedback(_f32(rng), _f32(rng), rng.choice(["left", "right", ""]))
    kw = {}
    for f in dataclasses.fields(cls):
        kw[f.name] = rng.random() < 0.5 if f.type in ("bool", bool) else _f32(rng)
    return cls(**kw)


@pytest.mark.parametrize("cls", list(SIZES), ids=lambda c: c.ROS_TYPE)
def test_round_trip_random_values(cls):
    rng = random.Random(cls.ROS_TYPE)
    for _ in range(200):
        msg = _random(cls, rng)
        assert cls.deserialize(msg.serialize()) == msg


@pytest.mark.parametrize("msg,wire", KNOWN)
def test_truncated_and_oversize_payloads_are_rejected(msg, wire):
    cls = type(msg)
    for n in range(len(wire)):
        with pytest.raises(Ros1Error):
            cls.deserialize(wire[:n])
    for extra in (b"\x00", b"\x00" * 8, b"\xff" * 100):
        with pytest.raises(Ros1Error, match="trailing"):
            cls.deserialize(wire + extra)


def test_wrong_type_of_payload_is_rejected():
    # a Twist's 48 bytes are not an OVR2ROSInputs (18) nor an OVRHandPosRotVel (24)
    wire = Twist().serialize()
    for cls in (OVR2ROSInputs, OVRHandPosRotVel, OVR2ROSHapticFeedback, OVRButtons):
        with pytest.raises(Ros1Error):
            cls.deserialize(wire)
    with pytest.raises(Ros1Error, match="must be bytes"):
        Twist.deserialize("not bytes")  # type: ignore[arg-type]
    assert Twist.deserialize(bytearray(wire)) == Twist()
    assert Twist.deserialize(memoryview(wire)) == Twist()


def test_string_fields_are_bounded_and_checked():
    base = h(F05, F1)
    # length prefix over the bound: rejected before looking for the bytes
    with pytest.raises(Ros1Error, match="exceeds"):
        HapticFeedback.deserialize(base + struct.pack("<I", ros1.MAX_STRING_BYTES + 1) + b"x" * 10)
    with pytest.raises(Ros1Error, match="exceeds"):
        HapticFeedback.deserialize(base + b"\xff\xff\xff\xff")
    # within the bound but past the end
    with pytest.raises(Ros1Error, match="past the end"):
        HapticFeedback.deserialize(base + struct.pack("<I", 6) + b"right")
    # not UTF-8
    with pytest.raises(Ros1Error, match="UTF-8"):
        HapticFeedback.deserialize(base + struct.pack("<I", 2) + b"\xff\xfe")
    # PoseStamped frame_id: same rules
    with pytest.raises(Ros1Error):
        PoseStamped.deserialize(h("00000000" * 3) + struct.pack("<I", 2**31) + h(D0 * 7))
    # the longest allowed string is accepted both ways
    longest = "x" * ros1.MAX_STRING_BYTES
    assert HapticFeedback.deserialize(HapticFeedback(0, 0, longest).serialize()).handid == longest
    with pytest.raises(Ros1Error, match="exceeds"):
        HapticFeedback(0, 0, longest + "x").serialize()


@pytest.mark.parametrize("msg", [
    OVR2ROSHapticFeedback(frequency=1e39, amplitude=0.0),          # does not fit a float32
    OVR2ROSHapticFeedback(frequency="loud", amplitude=0.0),        # not a number
    OVRHandPosRotVel(vel_x=None),
    Twist((1.0, 2.0), (3.0, 4.0, 5.0, 6.0)),                        # 6 numbers, wrong split
    Twist(5.0, (0.0, 0.0, 0.0)),
    PoseStamped(Header(2**32)),                                     # seq does not fit a uint32
    PoseStamped(Header(0, Time(-1, 0))),
    PoseStamped(Header(0, (0, 0))),                                 # stamp not a Time
    PoseStamped(orientation=(0.0, 0.0, 1.0)),
    HapticFeedback(0.5, 0.5, 7),                                     # hand id not a string
], ids=lambda m: type(m).__name__)
def test_values_that_cannot_be_serialised_raise_ros1error(msg):
    with pytest.raises(Ros1Error):
        msg.serialize()


def test_special_floats_survive():
    # ROS1 carries IEEE 754 as is; rejecting NaN is the bridge core's job, not the codec's
    m = OVRHandPosRotVel(math.inf, -math.inf, 0.0, 0.0, 0.0, 0.0)
    assert OVRHandPosRotVel.deserialize(m.serialize()) == m
    nan = Twist.deserialize(Twist((math.nan, 0, 0), (0, 0, 0)).serialize())
    assert math.isnan(nan.linear[0])


def test_booleans_are_one_byte_and_any_nonzero_byte_is_true():
    wire = bytearray(OVR2ROSInputs().serialize())
    wire[0], wire[1] = 0x02, 0xFF
    m = OVR2ROSInputs.deserialize(bytes(wire))
    assert m.button_upper is True and m.button_lower is True
    assert OVR2ROSInputs(button_upper=5).serialize()[0] == 1


def test_lookup_by_full_nested_and_bare_names():
    assert ros1.lookup("quest2ros/OVR2ROSInputs") is OVR2ROSInputs
    assert ros1.lookup("quest2ros/msg/OVR2ROSInputs") is OVR2ROSInputs
    assert ros1.lookup("OVR2ROSInputs") is OVR2ROSInputs
    assert ros1.lookup("quest2_ros_msg/OVRbuttons") is OVRButtons
    assert ros1.lookup("geometry_msgs/msg/Twist") is Twist
    assert ros1.lookup("std_msgs/String") is None
    assert ros1.lookup("") is None
    assert ros1.lookup(None) is None  # type: ignore[arg-type]
    with pytest.raises(Ros1Error, match="unknown message type"):
        ros1.deserialize("std_msgs/String", b"")
    with pytest.raises(Ros1Error, match="not a known"):
        ros1.serialize("hello")  # type: ignore[arg-type]


def test_ros1error_is_the_only_exception_type():
    assert issubclass(Ros1Error, ValueError)
    rng = random.Random(3)
    for _ in range(2000):
        cls = rng.choice(list(SIZES))
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 90)))
        try:
            cls.deserialize(junk)
        except Ros1Error:
            pass
