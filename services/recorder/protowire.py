"""The protobuf wire format of the two Foxglove image messages T2H writes, ``foxglove.RawImage`` and
``foxglove.CompressedImage``: encode and decode, nothing else.

Why by hand: the images are the bulk of a recording (120 QVGA frames a second), and these two
messages are seven flat fields; a generic protobuf runtime would add a dependency to build a message
object per frame only to copy its bytes again. The schemas themselves (the ``FileDescriptorSet`` put in
the file) come from foxglove-sdk, and a test checks our bytes are exactly the SDK's encoding.

Field numbers (foxglove/schemas): RawImage: timestamp 1, width 2 (fixed32), height 3 (fixed32),
encoding 4, step 5 (fixed32), data 6, frame_id 7. CompressedImage: timestamp 1, data 2, format 3,
frame_id 4. Timestamp: seconds 1 (varint), nanos 2 (varint).
"""
from __future__ import annotations

import struct

from t2h.schemas.codec import DecodeError


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _key(field: int, wire: int) -> bytes:
    return _varint(field << 3 | wire)


def _len(field: int, data: bytes) -> bytes:
    return _key(field, 2) + _varint(len(data)) + data


def _timestamp(sec_nsec: tuple[int, int]) -> bytes:
    sec, nsec = sec_nsec
    body = (_key(1, 0) + _varint(sec) if sec else b"") + (_key(2, 0) + _varint(nsec) if nsec else b"")
    return _len(1, body)


def _fixed32(field: int, v: int) -> bytes:
    return _key(field, 5) + struct.pack("<I", v) if v else b""


def _str(field: int, s: str | bytes) -> bytes:
    b = s.encode() if isinstance(s, str) else s
    return _len(field, b) if b else b""


def raw_image(stamp: tuple[int, int], frame_id: str, width: int, height: int, encoding: str, step: int,
              data: bytes) -> bytes:
    """A ``foxglove.RawImage``; ``stamp`` = (seconds, nanoseconds)."""
    return b"".join((_timestamp(stamp), _fixed32(2, width), _fixed32(3, height), _str(4, encoding),
                     _fixed32(5, step), _str(6, data), _str(7, frame_id)))


def compressed_image(stamp: tuple[int, int], frame_id: str, data: bytes, fmt: str) -> bytes:
    """A ``foxglove.CompressedImage`` (``fmt``: jpeg, png, ...)."""
    return b"".join((_timestamp(stamp), _str(2, data), _str(3, fmt), _str(4, frame_id)))


# ---- decoding -----------------------------------------------------------------------------------------
def fields(buf: bytes) -> dict[int, object]:
    """Every field of a message (the last value of a repeated one): varints as int, fixed32/64 as int,
    length-delimited as bytes. Raises :class:`DecodeError` on truncated or malformed data."""
    out: dict[int, object] = {}
    i, n = 0, len(buf)
    mv = memoryview(buf)

    def varint() -> int:
        nonlocal i
        shift = result = 0
        while True:
            if i >= n or shift > 63:
                raise DecodeError("protobuf: truncated varint")
            b = buf[i]
            i += 1
            result |= (b & 0x7F) << shift
            if not b & 0x80:
                return result
            shift += 7

    while i < n:
        tag = varint()
        field, wire = tag >> 3, tag & 7
        if wire == 0:
            out[field] = varint()
        elif wire == 2:
            size = varint()
            if i + size > n:
                raise DecodeError("protobuf: field runs past the end")
            out[field] = bytes(mv[i:i + size])
            i += size
        elif wire == 5:
            if i + 4 > n:
                raise DecodeError("protobuf: truncated fixed32")
            out[field] = struct.unpack_from("<I", buf, i)[0]
            i += 4
        elif wire == 1:
            if i + 8 > n:
                raise DecodeError("protobuf: truncated fixed64")
            out[field] = struct.unpack_from("<Q", buf, i)[0]
            i += 8
        else:
            raise DecodeError(f"protobuf: unsupported wire type {wire}")
    return out


def _stamp_ns(raw: object) -> int:
    ts = fields(raw) if isinstance(raw, bytes) else {}
    return int(ts.get(1, 0)) * 1_000_000_000 + int(ts.get(2, 0))


def _text(v: object) -> str:
    try:
        return v.decode() if isinstance(v, bytes) else ""
    except UnicodeDecodeError:
        raise DecodeError("protobuf: a string field is not UTF-8") from None


def read_raw_image(buf: bytes) -> dict:
    f = fields(buf)
    return {"stamp_ns": _stamp_ns(f.get(1, b"")), "width": int(f.get(2, 0)), "height": int(f.get(3, 0)),
            "encoding": _text(f.get(4, b"")), "step": int(f.get(5, 0)), "data": f.get(6, b""),
            "frame_id": _text(f.get(7, b""))}


def read_compressed_image(buf: bytes) -> dict:
    f = fields(buf)
    return {"stamp_ns": _stamp_ns(f.get(1, b"")), "data": f.get(2, b""), "format": _text(f.get(3, b"")),
            "frame_id": _text(f.get(4, b""))}
