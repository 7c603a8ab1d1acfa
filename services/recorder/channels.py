"""One T2H key -> one Foxglove channel: topic, schema and message encoding, shared by the MCAP recorder,
the replay and the live view (``t2h view``), so one Foxglove/Lichtblick layout serves a recording and a
live system alike. Pure: no Zenoh, no files.

- Topic: ``/`` + the Zenoh key (``/t2h/panda/haptics/feedback``): Foxglove's message paths read topics
  that start with a slash without quoting; the replay strips it again.
- Tactile frames (``TactileFrame`` raw) -> ``foxglove.RawImage`` (protobuf, the SDK's own schema;
  ``bgr8``/``rgb8``/``mono8``), JPEG frames -> ``foxglove.CompressedImage``; the frame id is the sensor
  id, the image's timestamp the acquisition stamp. Variation images -> ``foxglove.RawImage`` ``mono8``.
  What an image message cannot carry is kept so a replay rebuilds the exact ``TactileFrame``: the
  header's ``seq`` is the MCAP message's sequence number (mod 2^32), the ``source``, pixel format and
  size are the channel's metadata (from its first message); ``frame_index`` is not kept.
- Every other message -> JSON (``model_dump(mode="json")``) with the JSON Schema pydantic generates for
  its model (references inlined, so a viewer needs nothing else); tuples are arrays.
- Liveliness tokens -> JSON ``{"alive", "service", "instance"}`` on the token's key.

:func:`to_record` turns a decoded message into ``(bytes, publish_time_ns, sequence)``;
:func:`from_record` turns a recorded message back into the T2H message (for replay).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, Message
from t2h.schemas.messages import ALL_MESSAGES, Header, TactileFrame, VariationImage

from . import protowire

#: pixel format of a TactileFrame <-> encoding of a foxglove.RawImage
RAW_ENCODINGS = {"bgr8": "bgr8", "rgb8": "rgb8", "gray8": "mono8"}
PIXEL_FORMATS = {v: k for k, v in RAW_ENCODINGS.items()}
BYTES_PER_PIXEL = {"bgr8": 3, "rgb8": 3, "gray8": 1}
LIVELINESS_SCHEMA = "t2h.Liveliness"
SCHEMAS = {cls.SCHEMA: cls for cls in ALL_MESSAGES}
SEQ_MOD = 2**32  # MCAP's sequence field is a uint32


@dataclass(frozen=True)
class ChannelSpec:
    """How one key is written: topic, message encoding, schema (name, encoding, bytes) and metadata."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    metadata: dict[str, str] = field(default_factory=dict)


def topic_of(key: str) -> str:
    return "/" + key


def key_of(topic: str) -> str:
    return topic[1:] if topic.startswith("/") else topic


# ---- JSON schemas ----------------------------------------------------------------------------------
def _inline(node: Any, defs: dict) -> Any:
    if isinstance(node, dict):
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/"):
            target = _inline(defs[ref.split("/")[-1]], defs)
            rest = {k: _inline(v, defs) for k, v in node.items() if k != "$ref"}
            return {**target, **rest}
        return {k: _inline(v, defs) for k, v in node.items() if k != "$defs"}
    if isinstance(node, list):
        return [_inline(v, defs) for v in node]
    return node


@lru_cache(maxsize=None)
def json_schema(model: type[Message]) -> bytes:
    """The model's JSON Schema with every ``$ref`` inlined (our models are not recursive)."""
    raw = model.model_json_schema(mode="serialization")
    schema = _inline(raw, raw.get("$defs", {}))
    schema["title"] = model.SCHEMA
    return json.dumps(schema, sort_keys=True).encode()


LIVELINESS_JSON_SCHEMA = json.dumps({
    "title": LIVELINESS_SCHEMA, "type": "object",
    "properties": {"alive": {"type": "boolean"}, "service": {"type": "string"}, "instance": {"type": "string"}},
    "required": ["alive", "service", "instance"]}, sort_keys=True).encode()


@lru_cache(maxsize=None)
def _foxglove_schema(name: str) -> tuple[str, str, bytes]:
    import foxglove.messages as fm

    s = getattr(fm, name).get_schema()
    return s.name, s.encoding, bytes(s.data)


# ---- key -> channel ---------------------------------------------------------------------------------
def payload_type(robot: str, key: str) -> type[Message] | None:
    spec = keys.spec_of(robot, key)
    return spec.payload if spec is not None else None


def channel_for(key: str, msg: Message | None) -> ChannelSpec:
    """The channel of ``key``, whose first message is ``msg`` (None: a liveliness token)."""
    topic = topic_of(key)
    meta = {"key": key}
    if msg is None:
        return ChannelSpec(topic, "json", LIVELINESS_SCHEMA, "jsonschema", LIVELINESS_JSON_SCHEMA, meta)
    meta["t2h_schema"] = msg.SCHEMA
    if isinstance(msg, TactileFrame):
        meta.update(source=msg.header.source, pixel_format=msg.pixel_format, width=str(msg.width),
                    height=str(msg.height))
        name = "RawImage" if msg.encoding == "raw" else "CompressedImage"
        return ChannelSpec(topic, "protobuf", *_foxglove_schema(name), meta)
    if isinstance(msg, VariationImage):
        meta.update(source=msg.header.source)
        return ChannelSpec(topic, "protobuf", *_foxglove_schema("RawImage"), meta)
    return ChannelSpec(topic, "json", msg.SCHEMA, "jsonschema", json_schema(type(msg)), meta)


# ---- message -> record ------------------------------------------------------------------------------
def _stamp(ns: int) -> tuple[int, int]:
    return ns // 1_000_000_000, ns % 1_000_000_000


def to_record(msg: Message) -> tuple[bytes, int, int]:
    """``(data, publish_time_ns, sequence)`` of one message on its channel (see the module docstring)."""
    h = msg.header
    if isinstance(msg, TactileFrame):
        if msg.encoding == "raw":
            step = msg.width * BYTES_PER_PIXEL[msg.pixel_format]
            data = protowire.raw_image(_stamp(h.stamp_ns), msg.sensor_id, msg.width, msg.height,
                                       RAW_ENCODINGS[msg.pixel_format], step, msg.data)
        else:
            data = protowire.compressed_image(_stamp(h.stamp_ns), msg.sensor_id, msg.data, "jpeg")
        return data, h.stamp_ns, h.seq % SEQ_MOD
    if isinstance(msg, VariationImage):
        data = protowire.raw_image(_stamp(h.stamp_ns), msg.sensor_id, msg.width, msg.height, "mono8", msg.width,
                                   msg.data)
        return data, h.stamp_ns, h.seq % SEQ_MOD
    return json.dumps(msg.model_dump(mode="json"), separators=(",", ":")).encode(), h.stamp_ns, h.seq % SEQ_MOD


def liveliness_record(key: str, alive: bool, robot: str) -> bytes:
    rest = key[len(keys.alive_prefix(robot)):].split("/")
    service, instance = (rest + ["", ""])[:2]
    return json.dumps({"alive": alive, "service": service, "instance": instance}).encode()


# ---- record -> message (replay) -------------------------------------------------------------------------
def from_record(schema_name: str, metadata: dict[str, str], data: bytes, sequence: int,
                publish_time: int) -> Message | None:
    """The T2H message a recorded message was made from; None for a liveliness record. Raises
    :class:`DecodeError` for data that does not decode (a damaged file, a foreign channel)."""
    t2h_schema = metadata.get("t2h_schema", "")
    if schema_name == LIVELINESS_SCHEMA:
        return None
    model = SCHEMAS.get(t2h_schema)
    if model is None:
        raise DecodeError(f"channel {metadata.get('key', '?')}: no T2H schema {t2h_schema!r}")
    try:
        if model is TactileFrame:
            return _frame(schema_name, metadata, data, sequence)
        if model is VariationImage:
            img = protowire.read_raw_image(data)
            return VariationImage(header=Header(seq=sequence, stamp_ns=img["stamp_ns"],
                                                source=metadata.get("source", "replay")),
                                  sensor_id=img["frame_id"], width=img["width"], height=img["height"], p=0.0,
                                  data=img["data"])
        return model.model_validate(json.loads(data))
    except DecodeError:
        raise
    except (ValueError, TypeError, KeyError) as exc:  # pydantic's ValidationError is a ValueError
        raise DecodeError(f"{t2h_schema}: {exc}") from None


def _frame(schema_name: str, metadata: dict[str, str], data: bytes, sequence: int) -> TactileFrame:
    source = metadata.get("source", "replay")
    if schema_name == "foxglove.RawImage":
        img = protowire.read_raw_image(data)
        fmt = PIXEL_FORMATS.get(img["encoding"])
        if fmt is None:
            raise DecodeError(f"RawImage encoding {img['encoding']!r} is not one of {sorted(PIXEL_FORMATS)}")
        want = img["width"] * BYTES_PER_PIXEL[fmt]
        pixels = img["data"]
        if img["step"] != want:  # rows padded by another writer: drop the padding
            pixels = b"".join(pixels[r * img["step"]:r * img["step"] + want] for r in range(img["height"]))
        return TactileFrame(header=Header(seq=sequence, stamp_ns=img["stamp_ns"], source=source),
                            sensor_id=img["frame_id"], height=img["height"], width=img["width"], pixel_format=fmt,
                            encoding="raw", data=pixels)
    if schema_name == "foxglove.CompressedImage":
        img = protowire.read_compressed_image(data)
        return TactileFrame(header=Header(seq=sequence, stamp_ns=img["stamp_ns"], source=source),
                            sensor_id=img["frame_id"], height=int(metadata.get("height", 0)),
                            width=int(metadata.get("width", 0)), pixel_format=metadata.get("pixel_format", "bgr8"),
                            encoding="jpeg", data=img["data"])
    raise DecodeError(f"a tactile frame channel with schema {schema_name!r}")
