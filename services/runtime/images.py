"""TactileFrame <-> numpy image, with the same single error type as the codec.

Bounded before any work: a raw frame is a view of the received payload (its size was checked
against its shape when the message was validated); a JPEG frame is decoded only on the key that
carries JPEG, and only after the dimensions written in the JPEG itself (its SOF segment, read
without decoding) have been found equal to the frame's declared shape and within ``max_pixels``:
a small JPEG that declares 16000x16000 pixels costs a header scan, not 768 MB.
"""
from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

from t2h.schemas.codec import DecodeError
from t2h.schemas.messages import PIXEL_FORMATS, TactileFrame

#: Largest image a JPEG frame may decode to [pixels] unless the caller gives a bound (2048x2048).
MAX_JPEG_PIXELS = 2048 * 2048
#: Largest JPEG frame payload a subscriber of a ``.../jpeg`` key accepts [bytes].
MAX_JPEG_BYTES = 4 * 1024 * 1024
#: SOF markers (baseline, extended, progressive, lossless, arithmetic); C4, C8 and CC are not frames.
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
#: Markers without a length field.
_STANDALONE = frozenset(range(0xD0, 0xD8)) | {0x01, 0xD8}


def jpeg_shape(data: bytes | memoryview) -> tuple[int, int, int]:
    """(height, width, components) from a JPEG's frame header, without decoding; DecodeError if the
    data has none before its first scan. Cost: one step per marker segment (bounded by the size)."""
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise DecodeError("JPEG data does not start with an SOI marker")
    i = 2
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise DecodeError(f"JPEG: no marker at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _STANDALONE:
            i += 2
            continue
        length = (data[i + 2] << 8) | data[i + 3]
        if length < 2:
            raise DecodeError(f"JPEG: segment length {length} at byte {i}")
        if marker in _SOF:
            if i + 10 > n:
                break
            height = (data[i + 5] << 8) | data[i + 6]
            width = (data[i + 7] << 8) | data[i + 8]
            return height, width, data[i + 9]
        if marker == 0xDA:  # start of scan before any frame header
            break
        i += 2 + length
    raise DecodeError("JPEG: no frame header (SOF) before the scan data")


def frame_to_array(msg: TactileFrame, encoding: Literal["raw", "jpeg"] | None = None,
                   max_pixels: int = MAX_JPEG_PIXELS) -> np.ndarray:
    """HxWxC uint8 image of a frame (raw: a read-only view, no copy; jpeg: decoded).

    ``encoding``: the encoding the caller's key carries (``"raw"`` on ``.../frame``, ``"jpeg"`` on
    ``.../jpeg``); a frame of another encoding is refused before any decoding. Raises
    :class:`DecodeError`."""
    if encoding is not None and msg.encoding != encoding:
        raise DecodeError(f"{msg.sensor_id}: a {msg.encoding} frame on a key that carries {encoding} frames")
    ch = PIXEL_FORMATS[msg.pixel_format]
    if msg.encoding == "raw":
        return np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, ch)
    if msg.height * msg.width > max_pixels:
        raise DecodeError(f"{msg.sensor_id}: JPEG frame of {msg.width}x{msg.height} exceeds {max_pixels} pixels")
    h, w, comps = jpeg_shape(msg.data)
    if (h, w) != (msg.height, msg.width) or comps not in (1, 3):
        raise DecodeError(f"{msg.sensor_id}: JPEG says {w}x{h}x{comps}, the frame declares "
                          f"{msg.width}x{msg.height}x{ch}: not decoded")
    flag = cv2.IMREAD_GRAYSCALE if ch == 1 else cv2.IMREAD_COLOR
    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), flag)
    if img is None:
        raise DecodeError(f"{msg.sensor_id}: JPEG data does not decode")
    if img.ndim == 2:
        img = img[:, :, None]
    if img.shape != (msg.height, msg.width, ch):
        raise DecodeError(f"{msg.sensor_id}: JPEG is {img.shape}, header says {(msg.height, msg.width, ch)}")
    return img
