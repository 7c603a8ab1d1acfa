"""The per-frame rules of one sensor channel, pure (no Zenoh, no camera, no clock).

- :class:`FrozenFrames`: a camera whose firmware hangs keeps handing out the same buffer; a frame
  identical to the previous one is a repeat (never published as new), and ``frozen_after``
  identical frames in a row mark the camera frozen until the content changes again;
- :func:`crop_left`: the columns cut from the left of each frame (the authors cut the DIGIT gel's
  edge: 100 columns at VGA);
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
        same = prev is not None and prev.shape == image.shape and np.array_equal(prev, image)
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


def crop_left(image: np.ndarray, px: int) -> np.ndarray:
    """``image`` without its first ``px`` columns (contiguous, ready to publish); ValueError if
    nothing would be left."""
    if px <= 0:
        return image
    if px >= image.shape[1]:
        raise ValueError(f"crop_left_px={px} leaves nothing of a {image.shape[1]}-px-wide frame")
    return np.ascontiguousarray(image[:, px:])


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
