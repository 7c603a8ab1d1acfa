"""Threaded OpenCV capture shared by the real-camera drivers (``digit`` and ``uvc``).

``cv2.VideoCapture.read`` blocks until the camera delivers, and the V4L2 backend has no read timeout
of its own (``CAP_PROP_READ_TIMEOUT_MSEC`` is FFmpeg-only). So each open camera gets a capture thread
that owns the ``VideoCapture`` and grabs continuously into a one-slot buffer:

- :meth:`CaptureDriver.read` waits on that slot with a real timeout (simulated seconds, via the
  clock) and empties it, so each frame is handed out exactly once and a stalled camera shows up as
  a timeout instead of a hung sensor thread;
- a newer frame replaces an unread one (counted as ``dropped``): the service always gets the
  freshest image, never a queue of old ones;
- the acquisition stamp is taken right after ``grab()`` returns, before decoding (``retrieve()``
  decodes MJPG, which takes milliseconds at GelSight resolution);
- every frame is a fresh array (never a buffer handed out before), converted to HxWx3 BGR and
  resized if asked;
- a live device whose grabs keep failing for ``lost_after_s`` is reported lost (:class:`DriverError`
  from ``read``) so the service closes and reopens it; a video file simply ends (flag ``eof``).

A video file is accepted wherever a device is (OpenCV's FFmpeg path) and is played at ``fps`` the
way a camera would deliver it; the tests use this to exercise the real capture path without hardware.
"""
from __future__ import annotations

import logging
import os
import stat
import sys
import threading
import time

# OpenCV's V4L2 backend waits 10 s (its default) in select() for a frame of a stalled camera, and
# the capture thread cannot be joined meanwhile. OpenCV reads this once, at the first capture.
os.environ.setdefault("OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT", "2")

import cv2  # noqa: E402  (after the environment tweak above)
import numpy as np  # noqa: E402

from .base import DriverError, RawFrame, TactileDriver

log = logging.getLogger("t2h.sensor.capture")

Source = str | int


def is_device(source: Source) -> bool:
    """True for a camera (an integer index or a character device such as ``/dev/video2``)."""
    if isinstance(source, int):
        return True
    try:
        return stat.S_ISCHR(os.stat(source).st_mode)
    except OSError:
        return source.startswith("/dev/")  # a device path that is not there (yet): still a device


def fourcc_str(value: float) -> str:
    """The four characters of a ``CAP_PROP_FOURCC`` value (``"MJPG"``, ``"YUYV"``; ``"?"`` if unset)."""
    code = int(value)
    if code <= 0:
        return "?"
    return "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00") or "?"


class _Run:
    """One open of the camera: the capture, its thread and its stop event (a reopen gets a new one)."""

    def __init__(self, cap: cv2.VideoCapture, source: Source, live: bool):
        self.cap = cap
        self.source = source
        self.live = live
        self.stop = threading.Event()
        self.thread: threading.Thread | None = None


class CaptureDriver(TactileDriver):
    """Base of the OpenCV drivers; subclasses pick the source and configure / check the capture.

    Counters (in health as ``<sensor>_<name>``): ``frames`` captured, ``dropped`` (replaced before
    being read), ``grab_failures``, ``bad_frames`` (empty or undecodable), ``reopens``.
    """

    kind = "capture"
    #: A live camera whose grabs fail for this long [wall s] is lost (unplugged, crashed firmware).
    lost_after_s = 2.0
    #: Seconds to wait for the capture thread on close (it may sit in a blocking grab).
    join_timeout_s = 3.0

    def __init__(self, sensor_id: str, clock, fps: float | None, resize: tuple[int, int] | None = None):
        super().__init__(sensor_id)
        if fps is not None and not fps > 0:
            raise ValueError(f"sensor {sensor_id}: fps must be > 0, got {fps}")
        if resize is not None:
            if len(resize) != 2 or min(resize) < 1:
                raise ValueError(f"sensor {sensor_id}: resize must be (width, height) in px, got {resize!r}")
            resize = (int(resize[0]), int(resize[1]))
        self.clock = clock
        self.fps = fps
        self.resize = resize
        #: (width, height) every captured frame must have (set by :meth:`_check`), None = any.
        self.expected_size: tuple[int, int] | None = None
        #: What the camera agreed to: width, height, fps, fourcc (for logs and ``describe``).
        self.negotiated: dict[str, object] = {}
        self.status.counters.update(frames=0, dropped=0, grab_failures=0, bad_frames=0, reopens=0)
        self._cond = threading.Condition()
        self._slot: RawFrame | None = None
        self._error: str | None = None
        self._run: _Run | None = None
        self._index = 0
        self._opens = 0

    # ---- subclass hooks ------------------------------------------------------------------
    def _resolve(self) -> Source:
        """The device path / index / file to open (may search for it); raise DriverError if none."""
        raise NotImplementedError

    def _configure(self, cap: cv2.VideoCapture, live: bool) -> None:
        """Ask for a mode (format, size, rate) before the first grab."""

    def _check(self, cap: cv2.VideoCapture, live: bool) -> None:
        """Verify what was negotiated; raise DriverError if the camera gave something unusable."""

    # ---- TactileDriver ---------------------------------------------------------------------
    def open(self) -> None:
        if self._run is not None and self._run.thread is not None and self._run.thread.is_alive():
            return
        source = self._resolve()
        live = is_device(source)
        if live and isinstance(source, str):
            if not os.path.exists(source):
                raise DriverError(f"{self.describe()}: {source} does not exist (unplugged? see `ls /dev/video*`)")
            if not os.access(source, os.R_OK | os.W_OK):
                raise DriverError(f"{self.describe()}: no permission to open {source} (add the user to group "
                                  "'video' or install the udev rule in docs/hardware.md)")
        elif not live and not os.path.exists(str(source)):
            raise DriverError(f"{self.describe()}: no such device or video file: {source}")
        api = cv2.CAP_V4L2 if live and sys.platform.startswith("linux") else cv2.CAP_ANY
        cap = cv2.VideoCapture(source, api)
        if not cap.isOpened():
            cap.release()
            raise DriverError(f"{self.describe()}: OpenCV could not open {source} (busy in another program? "
                              "not a video capture node?)")
        try:
            self._configure(cap, live)
            self.negotiated = {
                "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                "fps": round(float(cap.get(cv2.CAP_PROP_FPS)), 3),
                "fourcc": fourcc_str(cap.get(cv2.CAP_PROP_FOURCC)),
            }
            self._check(cap, live)
        except BaseException:
            cap.release()
            raise
        n = self.negotiated
        log.info("%s: opened %s: %sx%s @ %s fps, %s", self.describe(), source, n["width"], n["height"], n["fps"],
                 n["fourcc"])
        if self._opens:
            self.status.counters["reopens"] += 1
        self._opens += 1
        run = _Run(cap, source, live)
        with self._cond:
            self._slot = None
            self._error = None
            self._run = run
            self._index = 0
        self.status.flags = []
        run.thread = threading.Thread(target=self._capture, args=(run,), name=f"capture-{self.sensor_id}",
                                      daemon=True)
        run.thread.start()

    def read(self, timeout_s: float) -> RawFrame | None:
        deadline = time.monotonic() + self.clock.to_wall(max(timeout_s, 0.0))
        with self._cond:
            while self._slot is None:
                if self._error is not None:
                    raise DriverError(self._error)
                run = self._run
                if run is None or run.stop.is_set():
                    return None  # closed (or closing): the caller is stopping
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            frame, self._slot = self._slot, None
            return frame

    def close(self) -> None:
        with self._cond:
            run, self._run = self._run, None
            self._cond.notify_all()
        if run is None:
            return
        run.stop.set()
        if run.thread is not None and run.thread is not threading.current_thread():
            run.thread.join(self.join_timeout_s)
            if run.thread.is_alive():
                # Still inside a blocking grab: the thread releases the capture itself when it returns.
                log.warning("%s: capture thread still blocked in the camera; it will release it on return",
                            self.describe())

    # ---- capture thread ------------------------------------------------------------------------
    def _fail(self, run: _Run, message: str) -> None:
        with self._cond:
            if self._run is run:
                self._error = message
            self._cond.notify_all()

    def _capture(self, run: _Run) -> None:
        cap = run.cap
        counters = self.status.counters
        period = self.clock.to_wall(1.0 / self.fps) if (self.fps and not run.live) else 0.0
        next_due = time.monotonic()
        failing_since: float | None = None
        prev: np.ndarray | None = None
        try:
            while not run.stop.is_set():
                if period:  # a file has no sensor clock of its own: deliver at the camera's rate
                    delay = next_due - time.monotonic()
                    if delay > 0 and run.stop.wait(delay):
                        break
                    next_due = max(next_due + period, time.monotonic() - period)
                ok = cap.grab()
                stamp = self.clock.now_ns()
                if not ok:
                    if not run.live:
                        self.status.flags = ["eof"]
                        log.info("%s: end of video file %s", self.describe(), run.source)
                        break
                    counters["grab_failures"] += 1
                    now = time.monotonic()
                    failing_since = failing_since or now
                    if now - failing_since > self.lost_after_s:
                        self._fail(run, f"{self.describe()}: {run.source} stopped delivering frames for "
                                        f"{now - failing_since:.1f} s (unplugged?)")
                        break
                    run.stop.wait(0.02)  # do not spin on a device that fails at once
                    continue
                failing_since = None
                ok, img = cap.retrieve()
                if not ok or img is None or img.size == 0:
                    counters["bad_frames"] += 1
                    continue
                img = self._to_bgr(img)
                if img is None:
                    counters["bad_frames"] += 1
                    continue
                if self.expected_size is not None and (img.shape[1], img.shape[0]) != self.expected_size:
                    ew, eh = self.expected_size
                    self._fail(run, f"{self.describe()}: camera delivers {img.shape[1]}x{img.shape[0]} frames, "
                                    f"expected {ew}x{eh}")
                    break
                if self.resize is not None and (img.shape[1], img.shape[0]) != self.resize:
                    img = cv2.resize(img, self.resize, interpolation=cv2.INTER_AREA)
                if prev is not None and np.may_share_memory(img, prev):
                    img = img.copy()  # a backend that reuses its output buffer must not alias frames
                if not img.flags.c_contiguous:
                    img = np.ascontiguousarray(img)
                prev = img
                with self._cond:
                    if run.stop.is_set() or self._run is not run:
                        break
                    if self._slot is not None:
                        counters["dropped"] += 1
                    self._slot = RawFrame(img, stamp, self._index)
                    self._index += 1
                    counters["frames"] += 1
                    self._cond.notify_all()
        except Exception as exc:  # an OpenCV error must surface as a driver failure, not a dead thread
            log.exception("%s: capture thread failed", self.describe())
            self._fail(run, f"{self.describe()}: capture failed: {exc}")
        finally:
            cap.release()

    @staticmethod
    def _to_bgr(img: np.ndarray) -> np.ndarray | None:
        if img.dtype != np.uint8:
            return None
        if img.ndim == 2:
            return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if img.ndim == 3 and img.shape[2] == 3:
            return img
        if img.ndim == 3 and img.shape[2] == 4:
            return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
        if img.ndim == 3 and img.shape[2] == 1:
            return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR)
        return None

    # ---- helpers for subclasses ---------------------------------------------------------------
    def _request_size(self, cap: cv2.VideoCapture, width: int, height: int) -> None:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)

    def _require_size(self, width: int, height: int, what: str) -> None:
        """Raise unless the negotiated size is ``width`` x ``height``; frames are then checked too."""
        got = (self.negotiated.get("width"), self.negotiated.get("height"))
        if got != (width, height):
            n = self.negotiated
            raise DriverError(f"{self.describe()}: asked for {what} {width}x{height}, the camera gave "
                              f"{n.get('width')}x{n.get('height')} @ {n.get('fps')} fps ({n.get('fourcc')})")
        self.expected_size = (width, height)

    def _warn_fps(self, wanted: float) -> None:
        got = float(self.negotiated.get("fps") or 0.0)
        if got > 0 and abs(got - wanted) > 0.5:
            log.warning("%s: asked for %g fps, the camera reports %g fps", self.describe(), wanted, got)
