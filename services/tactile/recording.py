"""The folder format of tactile recordings (version 1): what ``t2h record`` wrote before it wrote MCAP
files. Folders people already made stay usable: the sensor's ``replay`` driver plays them, ``t2h
replay`` republishes them, ``t2h record --convert FOLDER OUT.mcap`` turns one into an MCAP file, and
:class:`RecordingWriter` still writes the format (tests, tools). Pure file I/O, no Zenoh.

Layout::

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
"""
from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


class RecordingError(ValueError):
    """A folder that is not a valid recording (the message says what is wrong, and where)."""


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
    """Every row of a recording's index (recording order); RecordingError if it is not a recording."""
    root = Path(folder)
    path = root / INDEX_FILE
    meta = root / META_FILE
    if meta.exists():
        try:
            info = json.loads(meta.read_text())
        except (OSError, ValueError) as exc:
            raise RecordingError(f"{meta}: unreadable ({exc})") from None
        if info.get("format") != FORMAT or info.get("version") != VERSION:
            raise RecordingError(f"{meta}: not a {FORMAT} version {VERSION} "
                              f"(format={info.get('format')!r}, version={info.get('version')!r})")
    try:
        f = open(path, newline="", encoding="utf-8")
    except OSError:
        raise RecordingError(f"{root}: not a recording (no {INDEX_FILE})") from None
    rows = []
    with f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) != COLUMNS:
            raise RecordingError(f"{path}: header must be {','.join(COLUMNS)}, got {header!r}")
        for lineno, rec in enumerate(reader, start=2):
            if not rec:
                continue
            try:
                sid, fidx, seq, stamp, file = rec
                row = IndexRow(sid, int(fidx), int(seq), int(stamp), file)
            except ValueError:
                raise RecordingError(f"{path}:{lineno}: bad row {rec!r}") from None
            rel = Path(row.file)
            if rel.is_absolute() or ".." in rel.parts:
                raise RecordingError(f"{path}:{lineno}: file {row.file!r} is outside the recording")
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
