"""``replay``: plays a recorded folder of tactile frames at their recorded timing.

The folder format (``index.csv`` + PNGs, written by ``t2h record`` before it wrote MCAP) is described in
:mod:`t2h.services.tactile.recording`.

Playback: frame *i* is due ``stamp_i - stamp_0`` simulated seconds after the first one, so intervals
follow the recording and scale with the clock speed (``clock.speed=2`` halves them in wall time). A
reader that falls far behind is re-anchored instead of being sent a burst. ``loop=True`` starts over
after the last frame (one median interval later); ``loop=False`` plays once, then ``finished`` is
True and ``read`` returns None at once. Frames are stamped when they are played (they are acquired
now, as far as the rest of the system is concerned).
"""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from t2h.services.tactile.recording import IndexRow, RecordingError, read_index

from .base import DriverError, RawFrame, TactileDriver


class ReplayDriver(TactileDriver):
    """Frames of one sensor of a recording, at the recorded pace (scaled by the clock speed).

    The rows of ``sensor_id`` are played; a recording of a single sensor plays under any id.
    Counters: ``frames`` played, ``loops`` completed, ``late`` (re-anchored after falling behind).
    """

    kind = "replay"
    #: Falling behind the recorded timing by more than this [simulated s] re-anchors the schedule.
    max_lag_s = 0.25

    def __init__(self, sensor_id: str, clock, path: str | os.PathLike, loop: bool = True):
        super().__init__(sensor_id)
        self.clock = clock
        self.path = Path(path)
        self.loop = loop
        self.finished = False
        self.status.counters.update(frames=0, loops=0, late=0)
        self._rows: list[IndexRow] = []
        self._offsets_s: list[float] = []
        self._loop_span_s = 0.0
        self._pos = 0
        self._anchor: float | None = None
        self._pending: np.ndarray | None = None
        self._index = 0
        self._stop = threading.Event()
        self._opened = False

    def describe(self) -> str:
        return f"replay:{self.sensor_id} ({self.path})"

    def open(self) -> None:
        try:
            rows = read_index(self.path)
        except RecordingError as exc:
            raise DriverError(str(exc)) from None
        mine = [r for r in rows if r.sensor_id == self.sensor_id]
        sensors = sorted({r.sensor_id for r in rows})
        if not mine and len(sensors) == 1:
            mine = rows
        if not mine:
            raise DriverError(f"{self.describe()}: no frames of sensor {self.sensor_id!r} in the recording "
                              f"(it holds: {', '.join(sensors) or 'no frames at all'})")
        self._rows = mine
        t0 = mine[0].stamp_ns
        offsets, last = [], 0.0
        for r in mine:
            last = max(last, (r.stamp_ns - t0) / 1e9)  # a stamp going backwards plays at once
            offsets.append(last)
        self._offsets_s = offsets
        steps = np.diff(offsets)
        positive = steps[steps > 0]
        gap = float(np.median(positive)) if positive.size else 1.0 / 30.0
        self._loop_span_s = offsets[-1] + gap
        self._pos = 0
        self._anchor = None
        self._pending = None
        self._index = 0
        self.finished = False
        self._stop.clear()
        self._opened = True

    def _load(self, row: IndexRow) -> np.ndarray:
        path = self.path / row.file
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DriverError(f"{self.describe()}: cannot read frame {path}")
        return img

    def read(self, timeout_s: float) -> RawFrame | None:
        if not self._opened or self.finished:
            return None
        if self._pending is None:
            self._pending = self._load(self._rows[self._pos])  # decode before waiting: keeps the timing
        now = time.monotonic()
        offset = self.clock.to_wall(self._offsets_s[self._pos])
        if self._anchor is None:
            self._anchor = now - offset  # the first frame is due at once
        due = self._anchor + offset
        if now - due > self.clock.to_wall(self.max_lag_s):
            self._anchor += now - due
            due = now
            self.status.counters["late"] += 1
        delay = due - now
        wait_max = self.clock.to_wall(max(timeout_s, 0.0))
        if delay > wait_max:
            self._stop.wait(wait_max)
            return None
        if delay > 0 and self._stop.wait(delay):
            return None
        frame = RawFrame(self._pending, self.clock.now_ns(), self._index)
        self._pending = None
        self._index += 1
        self.status.counters["frames"] += 1
        self._pos += 1
        if self._pos == len(self._rows):
            if self.loop:
                self._pos = 0
                self._anchor += self.clock.to_wall(self._loop_span_s)
                self.status.counters["loops"] += 1
            else:
                self.finished = True
        return frame

    def close(self) -> None:
        self._stop.set()
        self._opened = False
