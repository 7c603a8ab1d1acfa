"""``t2h sensor``: one process serving the gripper's tactile sensors (two by default).

The Zenoh wiring and the capture threads. Each sensor's driver is built from its table
(:mod:`.config`, :data:`.drivers.BUILDERS`); each sensor runs its own capture thread: read a frame
from its driver (blocking, with a timeout), reject repeats (a frozen camera's identical frames are
never published as new; :mod:`.logic`), optionally crop, then publish the raw frame (and a JPEG
copy if asked). The pixels are copied once, into the payload (the crop is that copy): each
channel keeps one payload buffer with the frame's envelope in front of the pixels
(:func:`~t2h.schemas.codec.blob_head`) and hands it to Zenoh as it is. Read timeouts, frozen frames and driver errors are counted and shown as health
flags (``left:timeout``, ``right:frozen``). The process ends by itself when every driver has
finished (replays played once).
"""
from __future__ import annotations

import threading

import cv2
import numpy as np

from t2h.schemas import keys
from t2h.schemas.codec import blob_head
from t2h.schemas.messages import SimContact, TactileFrame
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.service import Service

from .config import SensorSettings
from .drivers import ContactSource, DriverContext, check_static, make_driver
from .drivers.base import DriverError, RawFrame
from .logic import PIXELS_OFFSET, Backoff, FrozenFrames, crop_left_view


def contact_source(service: "SensorService", sensor_id: str, max_age_s: float) -> ContactSource:
    """The world's contact state on one gel, for the sim driver: the newest one, None when stale."""
    inp = service.subscribe(keys.sim_contact(service.robot, sensor_id), SimContact, keys.STATE, max_age_s=max_age_s)

    def contact() -> SimContact | None:
        rec = inp.fresh()
        return rec.msg if rec is not None else None

    return contact


class SensorChannel:
    """One sensor: driver, publishers and its health counters."""

    def __init__(self, service: "SensorService", sensor_id: str):
        self.service = service
        self.sensor_id = sensor_id
        cfg = service.settings.sensor
        table = cfg.for_sensor(sensor_id)
        self.crop = table.crop_left_px
        ctx = DriverContext(service.clock, lambda sid, max_age_s: contact_source(service, sid, max_age_s))
        self.driver = make_driver(sensor_id, table, ctx)
        self.raw = service.publisher(keys.tactile_frame(service.robot, sensor_id), keys.IMAGES) if cfg.publish_raw else None
        self.jpeg = service.publisher(keys.tactile_jpeg(service.robot, sensor_id), keys.IMAGES) if cfg.publish_jpeg else None
        self.published = 0
        self.timeouts = 0
        self.errors = 0
        self.freeze = FrozenFrames(cfg.frozen_after_frames)
        self.timed_out = False
        self.failed: str | None = None
        self._buf: bytearray | None = None
        self._buf_view: np.ndarray | None = None
        self._buf_shape: tuple | None = None

    @property
    def repeats(self) -> int:
        return self.freeze.repeats

    def flags(self) -> list[str]:
        out = []
        if self.timed_out:
            out.append(f"{self.sensor_id}:timeout")
        if self.freeze.frozen:
            out.append(f"{self.sensor_id}:frozen")
        if self.failed:
            out.append(f"{self.sensor_id}:failed")
        out.extend(f"{self.sensor_id}:{f}" for f in self.driver.status.flags)
        return out

    def _is_repeat(self, img: np.ndarray) -> bool:
        same, change = self.freeze.check(img)
        if change == "frozen":
            self.service.log.warning("sensor %s: frozen (%d identical frames)", self.sensor_id, self.freeze.run + 1)
        elif change == "moving":
            self.service.log.info("sensor %s: frames changing again", self.sensor_id)
        return same

    def payload_buffer(self, shape: tuple) -> tuple[bytearray, np.ndarray]:
        """This channel's payload buffer for frames of ``shape`` and the view of its pixel part.

        Reused frame after frame: Zenoh has copied a payload by the time ``put`` returns."""
        if self._buf is None or self._buf_shape != shape:
            n = int(np.prod(shape))
            self._buf = bytearray(PIXELS_OFFSET + n)
            self._buf_view = np.frombuffer(self._buf, np.uint8, n, PIXELS_OFFSET).reshape(shape)
            self._buf_shape = shape
        return self._buf, self._buf_view

    def publish(self, frame: RawFrame) -> None:
        img = crop_left_view(frame.image, self.crop)
        h, w = img.shape[:2]
        fmt = "bgr8" if img.ndim == 3 else "gray8"
        if self.raw is not None:
            buf, pixels = self.payload_buffer(img.shape)
            np.copyto(pixels, img)  # the one copy of the pixels (and the crop)
            msg = TactileFrame(header=self.raw.header(frame.stamp_ns), sensor_id=self.sensor_id, height=h, width=w,
                               pixel_format=fmt, encoding="raw", frame_index=frame.index,
                               data=memoryview(buf)[PIXELS_OFFSET:])
            buf[:PIXELS_OFFSET] = blob_head(msg, PIXELS_OFFSET)
            self.raw.put_payload(buf)
            img = pixels  # contiguous now: the JPEG encoder reads it as is
        if self.jpeg is not None:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.service.settings.sensor.jpeg_quality])
            if ok:
                msg = TactileFrame(header=self.jpeg.header(frame.stamp_ns), sensor_id=self.sensor_id, height=h,
                                   width=w, pixel_format=fmt, encoding="jpeg", frame_index=frame.index,
                                   data=buf)  # the encoder's array, no copy
                self.jpeg.put(msg)
        self.published += 1

    def run(self, stop: threading.Event) -> None:
        cfg = self.service.settings.sensor
        timeout_s = cfg.read_timeout_ms / 1000.0
        backoff = Backoff()
        opened = False
        while not stop.is_set():
            try:
                if not opened:
                    self.driver.open()
                    opened = True
                    self.failed = None
                    backoff.reset()
                frame = self.driver.read(timeout_s)
            except DriverError as exc:
                # A camera unplugged mid-run: report it, keep retrying (it may come back).
                self.errors += 1
                self.failed = str(exc)
                wait_s = backoff.failed()
                self.service.log.error("sensor %s: %s (retrying in %.1f s)", self.sensor_id, exc, wait_s)
                try:
                    self.driver.close()
                except Exception:
                    pass
                opened = False
                if stop.wait(wait_s):
                    break
                continue
            if frame is None:
                if self.driver.finished:
                    self.service.log.info("sensor %s: replay finished", self.sensor_id)
                    break
                self.timeouts += 1
                if not self.timed_out:
                    self.service.log.warning("sensor %s: no frame for %.0f ms", self.sensor_id, cfg.read_timeout_ms)
                self.timed_out = True
                continue
            self.timed_out = False
            if self._is_repeat(frame.image):
                continue
            self.publish(frame)
        self.driver.close()


class SensorService(Service):
    name = "sensor"

    def __init__(self, settings: SensorSettings, session=None):
        super().__init__(settings, session)
        self.channels: list[SensorChannel] = []
        # Static checks before connecting: a bad table is an error now (exit 2), a device not there yet
        # is said now (the capture thread keeps retrying it).
        for sid in settings.sensor.ids:
            warning = check_static(sid, settings.sensor.for_sensor(sid))
            if warning:
                self.log.warning("%s", warning)

    def setup(self) -> None:
        for sid in self.settings.sensor.ids:
            self.channels.append(SensorChannel(self, sid))

    def loop(self) -> None:
        threads = [threading.Thread(target=ch.run, args=(self.stop_event,), name=f"sensor-{ch.sensor_id}", daemon=True)
                   for ch in self.channels]
        for t in threads:
            t.start()
        while not self.stop_event.wait(0.1):
            self.flags = [f for ch in self.channels for f in ch.flags()]
            if all(not t.is_alive() for t in threads):
                break  # every driver finished (replays played once)
        for t in threads:
            t.join(2.0)

    def teardown(self) -> None:
        for ch in self.channels:
            try:
                ch.driver.close()
            except Exception:
                pass

    def health_extra(self):
        c = {}
        for ch in self.channels:
            s = ch.sensor_id
            c.update({f"{s}_frames": ch.published, f"{s}_timeouts": ch.timeouts, f"{s}_repeats": ch.repeats,
                      f"{s}_errors": ch.errors})
            c.update({f"{s}_{k}": v for k, v in ch.driver.status.counters.items()})
        return c, {}


def list_digits(argv: list[str]) -> int:
    """``t2h sensor --list [--all]``: the DIGITs connected to this machine."""
    from .drivers.digit import list_main

    return list_main([a for a in argv if a != "--list"])


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h sensor", "Tactile sensor service (DIGIT / UVC / replay / sim). Every sensor's driver "
                       "is one table: [sensor.default] (its driver field picks the fields) for all sensors, "
                       "[sensor.per_sensor.<id>] laid over it for one (docs/hardware.md).", SensorSettings,
                       SensorService, "sensor", argv,
                       actions={"--list": ("list the DIGITs connected to this machine (serial, device, resolution "
                                           "modes) and exit; with --all every video device", list_digits)})
