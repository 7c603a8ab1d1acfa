"""The message contract: round trips, and one typed error for every kind of bad payload."""
from __future__ import annotations

import struct

import msgpack
import pytest

from t2h.schemas import keys
from t2h.schemas import messages as m
from t2h.schemas.codec import MAX_PAYLOAD_BYTES, DecodeError, blob_head, checked_bytes, decode, encode

H = m.Header(seq=3, stamp_ns=1_700_000_000_000_000_000, source="test")

SAMPLES: list[m.Message] = [
    m.TactileFrame(header=H, sensor_id="left", height=2, width=3, data=bytes(range(18))),
    m.TactileFrame(header=H, sensor_id="left", height=2, width=3, pixel_format="gray8", data=bytes(6)),
    m.TactileFrame(header=H, sensor_id="right", height=240, width=320, encoding="jpeg", data=b"\xff\xd8\xff\xe0" + b"x" * 10),
    m.SensorContact(header=H, sensor_id="left", p=0.25, calibrated=True, eta=0.03),
    m.HapticFeedback(header=H, amplitude=0.7, p=0.1, frame_stamps_ns={"left": 1, "right": 2}, stale_sensors=["right"]),
    m.CalibrationRequest(header=H, sensors=["left"], reason="button"),
    m.CalibrationStatus(header=H, state="calibrating", progress=0.5,
                        sensors={"left": m.SensorCalibration(state="calibrating", frames=55)}),
    m.Health(header=H, service="haptics", instance="haptics", uptime_s=1.5, counters={"msgs_in": 3},
             latency_ms={"x_p50": 1.2}, flags=["left:stale"]),
    m.SimContact(header=H, sensor_id="left", depth_m=0.001, radius_m=0.01, shift_m=(0.001, 0.0)),
    m.ControllerState(header=H, hand="right", linear_mps=(0.1, 0, 0), button_a=True, index_trigger=0.8),
    m.BridgeRequest(header=H, action="pair", address="192.168.1.37"),
    m.BridgeStatus(header=H, message="paired", paired=["192.168.1.37"], allow=["127.0.0.0/8"],
                   connections=[m.BridgeConnection(connection=3, peer="127.0.0.1:5000", app="quest2ros", owner=True)],
                   pending=[m.PairingRequest(address="10.0.0.9", attempts=2, first_seen_s_ago=3.0, last_seen_s_ago=1.0)]),
    m.OperatorCommand(header=H, linear_mps=(0.01, 0, 0), deadman=True, gripper="close", gripper_speed_mps=0.005),
    m.GraspTighten(header=H, delta_m=0.001, grasp_id=2, slip_count=1),
    m.EStop(header=H, engage=True, reason="test"),
    m.RobotState(header=H, backend="kinematic", position_m=(0.4, 0, 0.4), orientation_xyzw=(1, 0, 0, 0),
                 gripper_width_m=0.05, mode="teleop"),
    m.AutonomyEnable(header=H, action="toggle"),
    m.AutonomyState(header=H, enabled=True, state="monitoring", slip_count=1, zeta=0.02, p_bar={"left": 0.001}),
    m.SlipEvent(header=H, sensor_id="left", p_bar=0.05, zeta=0.01, slip_count=1),
    m.ObjectState(header=H, object_id="grape", position_m=(0.5, 0.1, 0.02), held=True, grip_force_n=2.0),
    m.VariationImage(header=H, sensor_id="left", height=2, width=3, p=0.5, data=bytes([0, 255, 0, 255, 255, 0])),
]


def test_every_message_type_has_a_sample():
    assert {type(s) for s in SAMPLES} == set(m.ALL_MESSAGES)
    assert len({t.SCHEMA for t in m.ALL_MESSAGES}) == len(m.ALL_MESSAGES)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda s: type(s).__name__)
def test_round_trip(msg):
    data = encode(msg)
    assert isinstance(data, bytes)
    back = decode(data, type(msg))
    assert back == msg
    assert back.header.seq == 3 and back.header.source == "test"


def envelope(schema="t2h.SensorContact", v=1, body=None, **extra):
    body = body if body is not None else {"header": {"seq": 0, "stamp_ns": 1, "source": "x"}, "sensor_id": "left",
                                          "p": 0.5, "calibrated": True}
    d = {"schema": schema, "v": v, "msg": body}
    d.update(extra)
    return msgpack.packb(d, use_bin_type=True)


GOOD_CONTACT = envelope()
BAD_PAYLOADS = {
    "empty": b"",
    "not msgpack": b"\xc1\xc1\xc1",
    "truncated": GOOD_CONTACT[: len(GOOD_CONTACT) // 2],
    "trailing garbage": GOOD_CONTACT + b"\x00",
    "json text": b'{"schema": "t2h.SensorContact"}',
    "a list": msgpack.packb([1, 2, 3]),
    "an int": msgpack.packb(7),
    "missing envelope key": msgpack.packb({"schema": "t2h.SensorContact", "msg": {}}),
    "extra envelope key": envelope(extra=1),
    "wrong schema": envelope(schema="t2h.HapticFeedback"),
    "wrong version": envelope(v=2),
    "body not a map": envelope(body=[1, 2]),
    "p out of range": envelope(body={"header": {"seq": 0, "stamp_ns": 1, "source": "x"}, "sensor_id": "left", "p": 1.5, "calibrated": True}),
    "p is nan": envelope(body={"header": {"seq": 0, "stamp_ns": 1, "source": "x"}, "sensor_id": "left", "p": float("nan"), "calibrated": True}),
    "bad sensor id": envelope(body={"header": {"seq": 0, "stamp_ns": 1, "source": "x"}, "sensor_id": "a/b", "p": 0.5, "calibrated": True}),
    "unknown field": envelope(body={"header": {"seq": 0, "stamp_ns": 1, "source": "x"}, "sensor_id": "left", "p": 0.5, "calibrated": True, "evil": 1}),
    "negative seq": envelope(body={"header": {"seq": -1, "stamp_ns": 1, "source": "x"}, "sensor_id": "left", "p": 0.5, "calibrated": True}),
    "huge int": envelope(body={"header": {"seq": 2**64 - 1, "stamp_ns": 1, "source": "x"}, "sensor_id": "left", "p": 0.5, "calibrated": True}),
    "missing header": envelope(body={"sensor_id": "left", "p": 0.5, "calibrated": True}),
    "hostile bin length": b"\xc6\xff\xff\xff\xff" + b"x" * 8,
    "hostile array length": b"\xdd\xff\xff\xff\xff",
    "hostile map length": b"\xdf\xff\xff\xff\xff",
    "ext type": msgpack.packb(msgpack.ExtType(1, b"abc")),
}


@pytest.mark.parametrize("name", sorted(BAD_PAYLOADS))
def test_bad_payloads_raise_one_typed_error(name):
    with pytest.raises(DecodeError):
        decode(BAD_PAYLOADS[name], m.SensorContact)


def framed(body: dict, blob: bytes, v: int = 2, offset: int | None = None, env_len: int | None = None,
           pad: bool = True) -> bytes:
    """A TactileFrame payload built by hand: 0xC1 | envelope length | blob offset | envelope | blob."""
    env = msgpack.packb({"schema": "t2h.TactileFrame", "v": v, "msg": body}, use_bin_type=True)
    off = 9 + len(env) if offset is None else offset
    head = struct.pack("<BII", 0xC1, len(env) if env_len is None else env_len, off)
    return head + env + bytes(max(0, off - 9 - len(env)) if pad else 0) + blob


FRAME_BODY = {"header": {"seq": 0, "stamp_ns": 1, "source": "x"}, "sensor_id": "left", "height": 2, "width": 3,
              "pixel_format": "bgr8", "encoding": "raw", "frame_index": 0}


def test_frame_size_must_match_shape():
    with pytest.raises(ValueError):
        m.TactileFrame(header=H, sensor_id="left", height=2, width=3, data=bytes(17))
    with pytest.raises(DecodeError, match="needs 18 bytes"):
        decode(framed(FRAME_BODY, bytes(5)), m.TactileFrame)
    with pytest.raises(DecodeError):
        decode(framed(dict(FRAME_BODY, encoding="jpeg"), b"not a jpeg"), m.TactileFrame)
    assert decode(framed(FRAME_BODY, bytes(18)), m.TactileFrame).data == bytes(18)


def test_frame_pixels_travel_after_the_envelope_and_decode_as_a_view():
    pixels = bytes(range(18))
    frame = m.TactileFrame(header=H, sensor_id="left", height=2, width=3, data=pixels)
    wire = encode(frame)
    assert wire[0] == 0xC1 and wire.endswith(pixels)
    back = decode(wire, m.TactileFrame)
    assert isinstance(back.data, memoryview) and back.data.readonly and back.data.obj is wire  # no copy
    assert back.data == pixels and bytes(back.data) == pixels and back == frame
    # a sender may put the pixels at a fixed offset of its buffer and the envelope in front of them
    head = blob_head(frame, 512)
    assert len(head) == 512 and decode(head + pixels, m.TactileFrame) == frame
    with pytest.raises(ValueError, match="does not fit"):
        blob_head(frame, 20)


BAD_FRAMES = {
    "a version 1 payload (pixels inside the envelope)": msgpack.packb(
        {"schema": "t2h.TactileFrame", "v": 1, "msg": dict(FRAME_BODY, data=bytes(18))}, use_bin_type=True),
    "version 1 in the framing": framed(FRAME_BODY, bytes(18), v=1),
    "pixels inside the envelope too": framed(dict(FRAME_BODY, data=bytes(18)), bytes(18)),
    "envelope length past the end": framed(FRAME_BODY, bytes(18), env_len=10**6),
    "blob offset inside the envelope": framed(FRAME_BODY, bytes(18), offset=12),
    "blob offset past the end": framed(FRAME_BODY, bytes(18), offset=10**6, pad=False),
    "framing only": b"\xc1\x00\x00",
    "huge declared envelope": struct.pack("<BII", 0xC1, 2**32 - 1, 2**32 - 1) + b"x" * 32,
    "garbage envelope": struct.pack("<BII", 0xC1, 4, 13) + b"\xc1\xc1\xc1\xc1" + bytes(18),
}


@pytest.mark.parametrize("name", sorted(BAD_FRAMES))
def test_bad_frame_payloads_raise_one_typed_error(name):
    with pytest.raises(DecodeError):
        decode(BAD_FRAMES[name], m.TactileFrame)


def test_the_size_bounds_admit_the_largest_real_images():
    """A VGA DIGIT frame and its variation image (mono8, 307,200 bytes) decode within their types' bounds
    (the variation image used to be refused by the 64 KiB default, so no page ever showed one)."""
    h = m.Header(seq=1, stamp_ns=1, source="haptics")
    for side in ((240, 320), (480, 640)):
        v = m.VariationImage(header=h, sensor_id="left", height=side[0], width=side[1], p=0.25,
                             data=bytes(side[0] * side[1]))
        assert decode(v.encode(), m.VariationImage).width == side[1]
        f = m.TactileFrame(header=h, sensor_id="left", height=side[0], width=side[1], pixel_format="bgr8",
                           encoding="raw", frame_index=1, data=bytes(side[0] * side[1] * 3))
        assert decode(f.encode(), m.TactileFrame).height == side[0]


def test_every_type_has_a_size_bound_checked_before_copying():
    assert m.TactileFrame.MAX_BYTES == m.MAX_FRAME_BYTES and m.SensorContact.MAX_BYTES == 64 * 1024
    big = envelope(body={"header": {"seq": 0, "stamp_ns": 1, "source": "x"}, "sensor_id": "left", "p": 0.5,
                         "calibrated": True, "pad": "x" * 70_000})
    with pytest.raises(DecodeError, match="exceeds 65536"):
        decode(big, m.SensorContact)

    class Payload:  # a transport payload: its length is known without copying it
        copied = 0

        def __len__(self):
            return 10**7

        def to_bytes(self):
            Payload.copied += 1
            return b""

    with pytest.raises(DecodeError, match="exceeds"):
        checked_bytes(Payload(), m.SensorContact)
    assert Payload.copied == 0


def test_oversize_payload_rejected_without_parsing():
    with pytest.raises(DecodeError, match="exceeds"):
        decode(b"\x00" * (MAX_PAYLOAD_BYTES + 1), m.TactileFrame)
    with pytest.raises(DecodeError, match="exceeds"):
        decode(b"\x00" * (m.MAX_FRAME_BYTES + 1), m.TactileFrame)


def test_messages_are_immutable():
    with pytest.raises(Exception):
        SAMPLES[3].p = 0.9  # type: ignore[misc]


def test_keys_are_built_from_single_chunk_ids():
    assert keys.tactile_frame("panda", "left") == "t2h/panda/tactile/left/frame"
    assert keys.haptic_feedback("fr3_a") == "t2h/fr3_a/haptics/feedback"
    assert keys.controller_state("panda", "right") == "t2h/panda/operator/right/controller"
    assert keys.calibrate("panda").startswith("t2h/panda/ctl/")
    for bad in ("a/b", "", "A", "x*", "x y", "a" * 65, "$"):
        with pytest.raises(ValueError):
            keys.tactile_frame("panda", bad)
        with pytest.raises(ValueError):
            keys.robot_state(bad)
    with pytest.raises(ValueError):
        keys.controller_state("panda", "middle")


def test_control_keys_are_outside_data_branches():
    data_wildcards = ["t2h/panda/tactile/**", "t2h/panda/haptics/**", "t2h/panda/robot/**", "t2h/panda/autonomy/**"]
    control = [keys.calibrate("panda"), keys.grasp_tighten("panda"), keys.estop("panda"), keys.autonomy_enable("panda")]
    for k in control:
        for w in data_wildcards:
            assert not k.startswith(w[:-2]), (k, w)


def test_key_table_matches_docs():
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "keys.md").read_text(encoding="utf-8")
    assert keys.markdown_table() in doc, "docs/keys.md is out of date: paste the output of `t2h keys`"
