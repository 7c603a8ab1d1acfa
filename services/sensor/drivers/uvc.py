"""``uvc``: any other UVC tactile camera (GelSight Mini, ...), by device path or index.

A GelSight Mini streams 3280x2464 MJPG at about 25 fps; the haptics pipeline wants small frames,
so it is usually resized to 320x240 (``resize``), on the capture thread, before publishing. A
camera that needs a given format or size to reach its rate (MJPG at full resolution over USB 2)
can be asked for one with ``fourcc`` / ``size``; the negotiated size is then checked.

``device`` is ``/dev/videoN`` (or a stable ``/dev/v4l/by-id/...`` link), an integer index, or a
video file (played once at ``fps``, then the driver only times out; flag ``eof``). The threaded
capture is shared with the DIGIT driver (:mod:`.capture`).
"""
from __future__ import annotations

import cv2

from .base import DriverError
from .capture import CaptureDriver, Source


def parse_source(device: str | int | None, sensor_id: str) -> Source:
    """``"2"`` or ``2`` -> index 2; anything else is a path."""
    if device is None or device == "":
        raise ValueError(f"sensor {sensor_id}: the uvc driver needs a device (sensor.per_sensor.{sensor_id}.device = "
                         '"/dev/video2", an index, or a video file)')
    if isinstance(device, int):
        return device
    text = str(device).strip()
    return int(text) if text.isdigit() else text


class UvcDriver(CaptureDriver):
    kind = "uvc"

    def __init__(self, sensor_id: str, clock, device: str | int | None = None, fps: float | None = None,
                 resize: tuple[int, int] | None = None, size: tuple[int, int] | None = None,
                 fourcc: str | None = None):
        super().__init__(sensor_id, clock, fps=fps, resize=tuple(resize) if resize is not None else None)
        self.source = parse_source(device, sensor_id)
        if fourcc is not None and len(fourcc) != 4:
            raise ValueError(f"sensor {sensor_id}: fourcc must be 4 characters (e.g. MJPG), got {fourcc!r}")
        if size is not None and (len(size) != 2 or min(size) < 1):
            raise ValueError(f"sensor {sensor_id}: size must be (width, height) in px, got {size!r}")
        self.fourcc = fourcc
        self.size = (int(size[0]), int(size[1])) if size is not None else None

    def describe(self) -> str:
        return f"uvc:{self.sensor_id} ({self.source})"

    def _resolve(self) -> Source:
        return self.source

    def _configure(self, cap: cv2.VideoCapture, live: bool) -> None:
        if not live:
            return  # a file has its own format; setting properties on it is meaningless
        if self.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
        if self.size:
            self._request_size(cap, *self.size)
        if self.fps:
            cap.set(cv2.CAP_PROP_FPS, self.fps)

    def _check(self, cap: cv2.VideoCapture, live: bool) -> None:
        n = self.negotiated
        if self.size:
            self._require_size(*self.size, what="size")
        if live and self.fourcc and n.get("fourcc") not in ("?", self.fourcc):
            raise DriverError(f"{self.describe()}: asked for {self.fourcc}, the camera gave {n.get('fourcc')}")
        if live and self.fps:
            self._warn_fps(self.fps)
