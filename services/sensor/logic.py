"""The per-frame rules of one sensor channel, pure (no Zenoh, no camera, no clock).

- :class:`FrozenFrames`: a camera whose firmware hangs keeps handing out the same buffer; a frame
  identical to the previous one is a repeat (never published as new), and ``frozen_after``
  identical frames in a row mark the camera frozen until the content changes again. A live
  camera's frames differ almost everywhere (sensor noise), so a sparse sample of pixels decides
  "different" at once; only frames equal on the sample are compared in full (exact either way);
- :func:`crop_left` / :func:`crop_left_view`: the columns cut from the left of each frame (the
  authors cut the DIGIT gel's edge: 100 columns at VGA), as a copy or as a view;
- :class:`Backoff`: the wait before reopening a failed camera (0.5 s doubling to 5 s).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Change = Literal["frozen", "moving"]


class FrozenFrames:
    """Repeat and frozen-camera detection over consecutive frames.

    ``repeats`` counts every frame identical to its predecessor; ``frozen`` is True from the
    ``frozen_after``-th identical frame in a row (the first of the run included) until a frame differs.
    """

    def __init__(self, frozen_after: int):
        if frozen_after < 2:
            raise ValueError(f"frozen_after must be >= 2 frames, got {frozen_after}")
        self.frozen_after = frozen_after
        self.repeats = 0
        self.run = 0  # repeats in a row (identical frames in the run - 1)
        self.frozen = False
        self._prev: np.ndarray | None = None

    def check(self, image: np.ndarray) -> tuple[bool, Change | None]:
        """``(is_repeat, change)``: whether ``image`` repeats the previous frame, and ``"frozen"`` /
        ``"moving"`` when the camera has just become frozen / has just started changing again."""
        prev = self._prev
        same = prev is not None and prev.shape == image.shape and _equal(prev, image)
        self._prev = image
        if same:
            self.repeats += 1
            self.run += 1
            if self.run + 1 >= self.frozen_after and not self.frozen:
                self.frozen = True
                return True, "frozen"
            return True, None
        was_frozen = self.frozen
        self.run = 0
        self.frozen = False
        return False, "moving" if was_frozen else None


#: Where the pixels start in a frame payload [bytes]: room for the framing and the envelope (a
#: TactileFrame's envelope is under 300 bytes with the longest ids).
PIXELS_OFFSET = 512
#: pixels of the sample compared before a full comparison (a few µs whatever the frame size)
SAMPLE_PIXELS = 4096


def _equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Exactly ``np.array_equal(a, b)`` for same-shape frames, usually decided on a sparse sample."""
    fa, fb = a.reshape(-1), b.reshape(-1)
    step = max(1, fa.size // SAMPLE_PIXELS)
    if step > 1 and not np.array_equal(fa[::step], fb[::step]):
        return False
    return np.array_equal(fa, fb)


def crop_left_view(image: np.ndarray, px: int) -> np.ndarray:
    """``image`` without its first ``px`` columns, as a view (no copy); ValueError if nothing would be left."""
    if px <= 0:
        return image
    if px >= image.shape[1]:
        raise ValueError(f"crop_left_px={px} leaves nothing of a {image.shape[1]}-px-wide frame")
    return image[:, px:]


def crop_left(image: np.ndarray, px: int) -> np.ndarray:
    """``image`` without its first ``px`` columns (contiguous); ValueError if nothing would be left."""
    return np.ascontiguousarray(crop_left_view(image, px))


@dataclass
class Backoff:
    """Seconds to wait before the next reopen: ``first_s``, doubling up to ``max_s``; reset on success."""

    first_s: float = 0.5
    max_s: float = 5.0

    def __post_init__(self):
        self.next_s = self.first_s

    def failed(self) -> float:
        """The wait after a failure [s] (the next failure waits twice as long, up to ``max_s``)."""
        wait = self.next_s
        self.next_s = min(self.next_s * 2, self.max_s)
        return wait

    def reset(self) -> None:
        self.next_s = self.first_s
