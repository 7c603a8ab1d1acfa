"""TactileFrame <-> numpy image, with the same single error type as the codec."""
from __future__ import annotations

import cv2
import numpy as np

from t2h.schemas.codec import DecodeError
from t2h.schemas.messages import PIXEL_FORMATS, TactileFrame


def frame_to_array(msg: TactileFrame) -> np.ndarray:
    """HxWxC uint8 view of a frame (raw: no copy; jpeg: decoded). Raises :class:`DecodeError`."""
    ch = PIXEL_FORMATS[msg.pixel_format]
    if msg.encoding == "raw":
        return np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, ch)
    flag = cv2.IMREAD_GRAYSCALE if ch == 1 else cv2.IMREAD_COLOR
    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), flag)
    if img is None:
        raise DecodeError(f"{msg.sensor_id}: JPEG data does not decode")
    if img.ndim == 2:
        img = img[:, :, None]
    if img.shape != (msg.height, msg.width, ch):
        raise DecodeError(f"{msg.sensor_id}: JPEG is {img.shape}, header says {(msg.height, msg.width, ch)}")
    return img
