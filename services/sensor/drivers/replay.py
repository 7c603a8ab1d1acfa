"""``replay``: plays a recorded folder of tactile frames at their recorded timing.

Recording format (written by ``t2h record``, :mod:`services.sensor.record`; version 1)::

    <folder>/
      index.csv          one row per frame, in recording order
      recording.json     what was recorded: format, version, robot, sensors, frame counts (informative)
      <sensor_id>/000000.png, 000001.png, ...

``index.csv`` starts with the header ``sensor_id,frame_index,seq,stamp_ns,file``:

- ``sensor_id``: the sensor the frame came from (a folder may hold several sensors);
- ``frame_index``: the driver's frame index (``TactileFrame.frame_index``);
- ``seq``: the publisher's sequence number (a gap = a frame lost before it was recorded);
- ``stamp_ns``: the acquisition stamp (``header.stamp_ns``, the producer's clock, ns);
- ``file``: the PNG, relative to the folder.

The PNGs are lossless 8-bit BGR (or grey) images, so a replay gives back the recorded pixels bit
for bit. Rows are appended only after their PNG is complete, so an interrupted recording is still
a valid one.

Playback: frame *i* is due ``stamp_i - stamp_0`` simulated seconds after the first one, so intervals
follow the recording and scale with the clock speed (``clock.speed=2`` halves them in wall time). A
reader that falls far behind is re-anchored instead of being sent a burst. ``loop=True`` starts over
after the last frame (one median interval later); ``loop=False`` plays once, then ``finished`` is
True and ``read`` returns None at once. Frames are stamped when they are played (they are acquired
now, as far as the rest of the system is concerned).
"""
from __future__ import annotations

import csv
import json
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .base import DriverError, RawFrame, TactileDriver

FORMAT = "t2h-tactile-recording"
VERSION = 1
INDEX_FILE = "index.csv"
META_FILE = "recording.json"
COLUMNS = ("sensor_id", "frame_index", "seq", "stamp_ns", "file")


@dataclass(frozen=True)
class IndexRow:
    sensor_id: str
    frame_index: int
    seq: int
    stamp_ns: int
    file: str


def read_index(folder: str | os.PathLike) -> list[IndexRow]:
    """Every row of a recording's index (recording order); DriverError if it is not a recording."""
    root = Path(folder)
    path = root / INDEX_FILE
    meta = root / META_FILE
    if meta.exists():
        try:
            info = json.loads(meta.read_text())
        except (OSError, ValueError) as exc:
            raise DriverError(f"{meta}: unreadable ({exc})") from None
        if info.get("format") != FORMAT or info.get("version") != VERSION:
            raise DriverError(f"{meta}: not a {FORMAT} version {VERSION} "
                              f"(format={info.get('format')!r}, version={info.get('version')!r})")
    try:
        f = open(path, newline="", encoding="utf-8")
    except OSError:
        raise DriverError(f"{root}: not a recording (no {INDEX_FILE})") from None
    rows = []
    with f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) != COLUMNS:
            raise DriverError(f"{path}: header must be {','.join(COLUMNS)}, got {header!r}")
        for lineno, rec in enumerate(reader, start=2):
            if not rec:
                continue
            try:
                sid, fidx, seq, stamp, file = rec
                row = IndexRow(sid, int(fidx), int(seq), int(stamp), file)
            except ValueError:
                raise DriverError(f"{path}:{lineno}: bad row {rec!r}") from None
            rel = Path(row.file)
            if rel.is_absolute() or ".." in rel.parts:
                raise DriverError(f"{path}:{lineno}: file {row.file!r} is outside the recording")
            rows.append(row)
    return rows


class RecordingWriter:
    """Writes a recording folder: PNG first, then its index row (flushed), metadata on close."""

    def __init__(self, folder: str | os.PathLike, overwrite: bool = False, meta: dict | None = None):
        self.root = Path(folder)
        if (self.root / INDEX_FILE).exists() and not overwrite:
            raise FileExistsError(f"{self.root} already holds a recording (choose another folder, or overwrite)")
        self.root.mkdir(parents=True, exist_ok=True)
        self.meta = dict(meta or {})
        self.counts: dict[str, int] = {}
        self.sizes: dict[str, tuple[int, int]] = {}
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self._index = open(self.root / INDEX_FILE, "w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._index)
        self._csv.writerow(COLUMNS)
        self._index.flush()
        self._closed = False
        self._write_meta()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def add(self, sensor_id: str, image: np.ndarray, stamp_ns: int, frame_index: int = 0, seq: int = 0) -> str:
        """Store one HxWx3 BGR (or HxW / HxWx1 grey) uint8 image; returns its file, relative to the folder."""
        n = self.counts.get(sensor_id, 0)
        rel = f"{sensor_id}/{n:06d}.png"
        path = self.root / rel
        if n == 0:
            path.parent.mkdir(parents=True, exist_ok=True)
        # Level 1: fast, still lossless (a 60 fps stream must not fall behind).
        if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"could not write {path}")
        self._csv.writerow((sensor_id, int(frame_index), int(seq), int(stamp_ns), rel))
        self.counts[sensor_id] = n + 1
        self.sizes.setdefault(sensor_id, (int(image.shape[1]), int(image.shape[0])))
        self.first_ns = stamp_ns if self.first_ns is None else min(self.first_ns, stamp_ns)
        self.last_ns = stamp_ns if self.last_ns is None else max(self.last_ns, stamp_ns)
        return rel

    def flush(self) -> None:
        if not self._closed:
            self._index.flush()

    def _write_meta(self) -> None:
        info = dict(self.meta)
        info.update(format=FORMAT, version=VERSION,
                    sensors={s: {"frames": c, "width": self.sizes[s][0], "height": self.sizes[s][1]}
                             for s, c in self.counts.items()},
                    first_stamp_ns=self.first_ns, last_stamp_ns=self.last_ns)
        tmp = self.root / (META_FILE + ".tmp")
        tmp.write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, self.root / META_FILE)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._index.close()
        self._write_meta()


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
        rows = read_index(self.path)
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
