"""Wire codec: pydantic models <-> msgpack bytes.

Every message on the wire is a msgpack map ``{"schema": <name>, "v": <version>, "msg": {...}}``.
Decoding checks the size bound, the msgpack structure, the schema name and version and then
validates the body with pydantic. Whatever goes wrong, the caller sees exactly one exception type,
:class:`DecodeError`, so a service can count it, log it and carry on with no partial state.

A type with a large binary field (:attr:`Message.BLOB`: the pixels of a tactile frame) carries that
field *after* the envelope instead of inside it, so neither side copies it through msgpack::

    0xC1 | uint32 LE envelope length n | uint32 LE blob offset o | envelope (n bytes) | padding | blob

0xC1 is the one byte msgpack never uses: such a payload cannot be mistaken for a plain envelope. The
blob is everything from offset ``o`` to the end; the decoder hands it to the model as a read-only
``memoryview`` of the received buffer (no copy), still validated by the model like any field.

Sizes are bounded per type (:attr:`Message.MAX_BYTES`): a subscriber checks the transport's length
before it copies a payload (:class:`t2h.services.runtime.service.Input`) and :func:`decode` checks
it again, so a hostile length costs nothing.
"""
from __future__ import annotations

import struct
from typing import Annotated, ClassVar, TypeVar

import msgpack
import pydantic
from pydantic import PlainSerializer, PlainValidator, WithJsonSchema

#: Upper bound on any payload we accept, whatever its type [bytes].
MAX_PAYLOAD_BYTES = 32 * 1024 * 1024
#: Default bound of one message type [bytes]: every message but the images is a few hundred bytes.
DEFAULT_MAX_BYTES = 64 * 1024
#: Bound on the envelope of a blob-carrying payload [bytes] (its fields other than the blob).
MAX_ENVELOPE_BYTES = 16 * 1024

BLOB_MARK = 0xC1
_BLOB_HEAD = struct.Struct("<BII")  # mark, envelope length, blob offset
BLOB_HEAD_BYTES = _BLOB_HEAD.size


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type (wrong, truncated or hostile)."""


def _blob(value: object) -> bytes | memoryview:
    """bytes stay bytes; a buffer (bytearray, memoryview, numpy array) becomes a read-only byte view
    of the same memory (no copy): the view a decoded blob is, or the sensor's payload buffer."""
    if isinstance(value, bytes):
        return value
    try:
        view = memoryview(value)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"expected bytes or a buffer, got {type(value).__name__}") from None
    if not view.c_contiguous:
        raise ValueError("a blob must be one contiguous buffer")
    if view.format != "B" or view.ndim != 1:
        view = view.cast("B")
    return view.toreadonly()


#: A binary field: ``bytes``, or a read-only ``memoryview`` of a received payload (compare, slice,
#: ``len`` and ``np.frombuffer`` it like bytes; ``bytes(field)`` makes a copy when one is needed).
Blob = Annotated[
    bytes | memoryview,
    PlainValidator(_blob),
    PlainSerializer(lambda v: bytes(v), return_type=bytes),
    WithJsonSchema({"type": "string", "format": "binary"}),
]


class Message(pydantic.BaseModel):
    """Base of every wire message: immutable, no unknown fields, a schema name and version."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid", strict=False)

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    #: Largest payload of this type a receiver accepts [bytes], checked before it is copied.
    MAX_BYTES: ClassVar[int] = DEFAULT_MAX_BYTES
    #: Name of a :data:`Blob` field carried after the envelope (see the module docstring), or None.
    BLOB: ClassVar[str | None] = None

    def encode(self) -> bytes:
        return encode(self)


M = TypeVar("M", bound=Message)


def _envelope(msg: Message) -> bytes:
    exclude = {msg.BLOB} if msg.BLOB else None
    body = msg.model_dump(mode="python", exclude=exclude)
    return msgpack.packb({"schema": msg.SCHEMA, "v": msg.VERSION, "msg": body}, use_bin_type=True)


def blob_head(msg: Message, blob_offset: int | None = None) -> bytes:
    """The bytes that precede ``msg``'s blob on the wire: framing + envelope, zero-padded up to
    ``blob_offset`` when given (a sender that wrote the blob at that offset of its buffer already
    then only writes this in front of it). ``ValueError`` if the envelope does not fit."""
    if not msg.BLOB:
        raise TypeError(f"{type(msg).__name__} carries no blob")
    env = _envelope(msg)
    end = BLOB_HEAD_BYTES + len(env)
    off = end if blob_offset is None else blob_offset
    if len(env) > MAX_ENVELOPE_BYTES or off < end:
        raise ValueError(f"{msg.SCHEMA}: envelope of {len(env)} bytes does not fit before offset {off}")
    return _BLOB_HEAD.pack(BLOB_MARK, len(env), off) + env + bytes(off - end)


def encode(msg: Message) -> bytes:
    """Serialise a message (``use_bin_type=True`` keeps bytes and str apart)."""
    if msg.BLOB:
        return b"".join((blob_head(msg), getattr(msg, msg.BLOB)))
    return _envelope(msg)


def checked_bytes(payload, expected: type[Message], max_bytes: int | None = None) -> bytes:
    """The bytes of a transport payload (anything with ``len()`` and ``to_bytes()``: a Zenoh
    ``ZBytes``), copied only once its length is within ``expected``'s bound (or ``max_bytes``);
    DecodeError otherwise, with nothing copied."""
    n = len(payload)
    limit = min(max_bytes or expected.MAX_BYTES, MAX_PAYLOAD_BYTES)
    if n > limit:
        raise DecodeError(f"{expected.SCHEMA}: payload of {n} bytes exceeds {limit}")
    return payload.to_bytes()


def _unpack(data, schema: str):
    try:
        # Bounds make a hostile length prefix inside the msgpack data fail fast instead of allocating.
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_PAYLOAD_BYTES,
            max_str_len=1 << 20,
            max_array_len=1 << 16,
            max_map_len=1 << 12,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises several unrelated types (ExtraData, ValueError, ...)
        raise DecodeError(f"{schema}: not msgpack ({type(exc).__name__}: {exc})") from None


def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """Decode ``payload`` as a message of type ``expected`` or raise :class:`DecodeError`.

    For a blob type the blob field is a view of ``payload`` (keep ``payload`` immutable: bytes)."""
    n = len(payload)
    if n == 0:
        raise DecodeError(f"{expected.SCHEMA}: empty payload")
    limit = min(expected.MAX_BYTES, MAX_PAYLOAD_BYTES)
    if n > limit:
        raise DecodeError(f"{expected.SCHEMA}: payload of {n} bytes exceeds {limit}")
    blob = None
    if expected.BLOB:
        view = memoryview(payload)
        if n < BLOB_HEAD_BYTES or view[0] != BLOB_MARK:
            raise DecodeError(f"{expected.SCHEMA}: not a framed payload (envelope + blob); "
                              f"a sender older than version {expected.VERSION}?")
        _, env_len, off = _BLOB_HEAD.unpack_from(view)
        if env_len > MAX_ENVELOPE_BYTES or BLOB_HEAD_BYTES + env_len > off or off > n:
            raise DecodeError(f"{expected.SCHEMA}: bad framing (envelope {env_len} bytes, blob at {off} of {n})")
        obj = _unpack(view[BLOB_HEAD_BYTES:BLOB_HEAD_BYTES + env_len], expected.SCHEMA)
        blob = view[off:].toreadonly()
    else:
        obj = _unpack(payload, expected.SCHEMA)
    if not isinstance(obj, dict) or set(obj) != {"schema", "v", "msg"}:
        raise DecodeError(f"{expected.SCHEMA}: not an envelope {{schema, v, msg}}")
    if obj["schema"] != expected.SCHEMA:
        raise DecodeError(f"expected schema {expected.SCHEMA!r}, got {obj['schema']!r}")
    if obj["v"] != expected.VERSION:
        raise DecodeError(f"{expected.SCHEMA}: version {obj['v']!r} not supported (want {expected.VERSION})")
    body = obj["msg"]
    if not isinstance(body, dict):
        raise DecodeError(f"{expected.SCHEMA}: body is not a map")
    if blob is not None:
        if expected.BLOB in body:
            raise DecodeError(f"{expected.SCHEMA}: {expected.BLOB!r} belongs after the envelope, not in it")
        body[expected.BLOB] = blob
    try:
        return expected.model_validate(body)
    except pydantic.ValidationError as exc:
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(p) for p in first.get("loc", ()))
        raise DecodeError(f"{expected.SCHEMA}: invalid field {where!r}: {first.get('msg', exc)}") from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise DecodeError(f"{expected.SCHEMA}: {exc}") from None
