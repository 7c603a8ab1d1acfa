"""Wire codec: pydantic models <-> msgpack bytes.

Every message on the wire is a msgpack map ``{"schema": <name>, "v": <version>, "msg": {...}}``.
Decoding checks the size bound, the msgpack structure, the schema name and version and then
validates the body with pydantic. Whatever goes wrong, the caller sees exactly one exception type,
:class:`DecodeError`, so a service can count it, log it and carry on with no partial state.
"""
from __future__ import annotations

from typing import ClassVar, TypeVar

import msgpack
import pydantic

#: Upper bound on any payload we accept (a raw VGA RGB frame is 921,600 bytes; leave room for UHD).
MAX_PAYLOAD_BYTES = 32 * 1024 * 1024


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type (wrong, truncated or hostile)."""


class Message(pydantic.BaseModel):
    """Base of every wire message: immutable, no unknown fields, a schema name and version."""

    model_config = pydantic.ConfigDict(frozen=True, extra="forbid", strict=False)

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1

    def encode(self) -> bytes:
        return encode(self)


M = TypeVar("M", bound=Message)


def encode(msg: Message) -> bytes:
    """Serialise a message to msgpack bytes (``use_bin_type=True`` keeps bytes and str apart)."""
    body = msg.model_dump(mode="python")
    return msgpack.packb({"schema": msg.SCHEMA, "v": msg.VERSION, "msg": body}, use_bin_type=True)


def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """Decode ``payload`` as a message of type ``expected`` or raise :class:`DecodeError`."""
    n = len(payload)
    if n == 0:
        raise DecodeError(f"{expected.SCHEMA}: empty payload")
    if n > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"{expected.SCHEMA}: payload of {n} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        # Bounds make a hostile length prefix inside the msgpack data fail fast instead of allocating.
        obj = msgpack.unpackb(
            bytes(payload),
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_PAYLOAD_BYTES,
            max_str_len=1 << 20,
            max_array_len=1 << 16,
            max_map_len=1 << 12,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises several unrelated types (ExtraData, ValueError, ...)
        raise DecodeError(f"{expected.SCHEMA}: not msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict) or set(obj) != {"schema", "v", "msg"}:
        raise DecodeError(f"{expected.SCHEMA}: not an envelope {{schema, v, msg}}")
    if obj["schema"] != expected.SCHEMA:
        raise DecodeError(f"expected schema {expected.SCHEMA!r}, got {obj['schema']!r}")
    if obj["v"] != expected.VERSION:
        raise DecodeError(f"{expected.SCHEMA}: version {obj['v']!r} not supported (want {expected.VERSION})")
    if not isinstance(obj["msg"], dict):
        raise DecodeError(f"{expected.SCHEMA}: body is not a map")
    try:
        return expected.model_validate(obj["msg"])
    except pydantic.ValidationError as exc:
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(p) for p in first.get("loc", ()))
        raise DecodeError(f"{expected.SCHEMA}: invalid field {where!r}: {first.get('msg', exc)}") from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise DecodeError(f"{expected.SCHEMA}: {exc}") from None
