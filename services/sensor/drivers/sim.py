"""``sim``: DIGIT-like synthetic tactile images driven by a contact-state stream.

Product code, not a test fake: it publishes exactly what a DIGIT does (QVGA/VGA BGR frames at the
configured rate) so the whole loop runs without hardware. The images come from the simulated gel
(:mod:`t2h.services.tactile.gel`); the contact state comes from the world over Zenoh
(``t2h/<robot>/sim/contact/<sensor>``) and is ignored when older than its max age (an old press
must not stay on the gel forever).
"""
from __future__ import annotations

import threading
import time
from typing import Callable

from t2h.schemas.messages import SimContact
from t2h.services.tactile.gel import SimGel

from .base import RawFrame, TactileDriver


class SimDriver(TactileDriver):
    """Frames at ``fps`` on the service clock, rendering the latest fresh contact state."""

    kind = "sim"

    def __init__(self, sensor_id: str, clock, fps: float = 60.0, width: int = 320, height: int = 240,
                 seed: int = 0, contact_source: Callable[[], SimContact | None] | None = None,
                 noise_sigma: float = 2.0):
        super().__init__(sensor_id)
        self.clock = clock
        self.fps = fps
        self.gel = SimGel(width, height, seed=seed, noise_sigma=noise_sigma)
        self.contact_source = contact_source or (lambda: None)
        self._next = None
        self._index = 0
        self._stop = threading.Event()

    def open(self) -> None:
        self._next = time.monotonic()
        self._stop.clear()

    def read(self, timeout_s: float) -> RawFrame | None:
        period = self.clock.to_wall(1.0 / self.fps)
        now = time.monotonic()
        if self._next is None:
            self._next = now
        delay = self._next - now
        if delay > self.clock.to_wall(timeout_s):
            self._stop.wait(self.clock.to_wall(timeout_s))
            return None
        if delay > 0 and self._stop.wait(delay):
            return None
        # Keep the cadence, but never burst to catch up after a stall.
        self._next = max(self._next + period, time.monotonic() - period)
        img = self.gel.render(self.contact_source())
        # stamped when the image exists, like a camera's buffer at dequeue (the exposure is over by
        # then): the render (~0.4 ms with a contact) is the simulated exposure, not the pipeline's
        stamp = self.clock.now_ns()
        frame = RawFrame(img, stamp, self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        self._stop.set()
