"""``t2h sensor``: one process serving the gripper's tactile sensors (two by default).

Each sensor runs its own capture thread: read a frame from its driver (blocking, with a timeout),
reject repeats (a frozen camera's identical frames are never published as new), optionally crop,
then publish the raw frame (and a JPEG copy if asked). Read timeouts, frozen frames and driver
errors are counted and shown as health flags (``left:timeout``, ``right:frozen``).
"""
from __future__ import annotations

import threading

import cv2
import numpy as np

from t2h.schemas import keys
from t2h.schemas.messages import SimContact, TactileFrame
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.service import Service

from .config import RESOLUTIONS, SensorSettings
from .drivers.base import DriverError, RawFrame, TactileDriver


def make_driver(service: "SensorService", sensor_id: str) -> TactileDriver:
    cfg = service.settings.sensor
    eff = cfg.for_sensor(sensor_id)
    width, height = RESOLUTIONS[eff["resolution"]]
    kind = eff["driver"]
    if kind == "sim":
        from .drivers.sim import SimDriver

        inp = service.subscribe(keys.sim_contact(service.robot, sensor_id), SimContact, keys.STATE,
                                max_age_s=cfg.sim_contact_max_age_ms / 1000.0)

        def contact() -> SimContact | None:
            rec = inp.fresh()
            return rec.msg if rec is not None else None

        return SimDriver(sensor_id, service.clock, fps=eff["fps"], width=width, height=height, seed=eff["seed"],
                         contact_source=contact, noise_sigma=cfg.sim_noise_sigma)
    if kind == "digit":
        from .drivers.digit import DigitDriver

        return DigitDriver(sensor_id, service.clock, serial=eff["serial"], device=eff["device"],
                           resolution=eff["resolution"], fps=eff["fps"])
    if kind == "uvc":
        from .drivers.uvc import UvcDriver

        return UvcDriver(sensor_id, service.clock, device=eff["device"], fps=eff["fps"], resize=eff["resize"])
    if kind == "replay":
        from .drivers.replay import ReplayDriver

        if not eff["path"]:
            raise ValueError(f"sensor {sensor_id}: the replay driver needs per_sensor.{sensor_id}.path")
        return ReplayDriver(sensor_id, service.clock, path=eff["path"], loop=cfg.replay_loop)
    raise ValueError(f"unknown driver {kind!r}")


class SensorChannel:
    """One sensor: driver, publishers and its health counters."""

    def __init__(self, service: "SensorService", sensor_id: str):
        self.service = service
        self.sensor_id = sensor_id
        cfg = service.settings.sensor
        self.crop = cfg.for_sensor(sensor_id)["crop_left_px"]
        self.driver = make_driver(service, sensor_id)
        self.raw = service.publisher(keys.tactile_frame(service.robot, sensor_id), keys.IMAGES) if cfg.publish_raw else None
        self.jpeg = service.publisher(keys.tactile_jpeg(service.robot, sensor_id), keys.IMAGES) if cfg.publish_jpeg else None
        self.published = 0
        self.timeouts = 0
        self.repeats = 0
        self.errors = 0
        self.same_run = 0
        self.frozen = False
        self.timed_out = False
        self.failed: str | None = None
        self._prev: np.ndarray | None = None

    def flags(self) -> list[str]:
        out = []
        if self.timed_out:
            out.append(f"{self.sensor_id}:timeout")
        if self.frozen:
            out.append(f"{self.sensor_id}:frozen")
        if self.failed:
            out.append(f"{self.sensor_id}:failed")
        out.extend(f"{self.sensor_id}:{f}" for f in self.driver.status.flags)
        return out

    def _is_repeat(self, img: np.ndarray) -> bool:
        prev = self._prev
        same = prev is not None and prev.shape == img.shape and np.array_equal(prev, img)
        self._prev = img
        if same:
            self.repeats += 1
            self.same_run += 1
            if self.same_run + 1 >= self.service.settings.sensor.frozen_after_frames and not self.frozen:
                self.frozen = True
                self.service.log.warning("sensor %s: frozen (%d identical frames)", self.sensor_id, self.same_run + 1)
        else:
            if self.frozen:
                self.service.log.info("sensor %s: frames changing again", self.sensor_id)
            self.same_run = 0
            self.frozen = False
        return same

    def publish(self, frame: RawFrame) -> None:
        img = frame.image
        if self.crop:
            if self.crop >= img.shape[1]:
                raise ValueError(f"crop_left_px={self.crop} leaves nothing of a {img.shape[1]}-px-wide frame")
            img = np.ascontiguousarray(img[:, self.crop:])
        h, w = img.shape[:2]
        fmt = "bgr8" if img.ndim == 3 else "gray8"
        if self.raw is not None:
            msg = TactileFrame(header=self.raw.header(frame.stamp_ns), sensor_id=self.sensor_id, height=h, width=w,
                               pixel_format=fmt, encoding="raw", frame_index=frame.index, data=img.tobytes())
            self.raw.put(msg)
        if self.jpeg is not None:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.service.settings.sensor.jpeg_quality])
            if ok:
                msg = TactileFrame(header=self.jpeg.header(frame.stamp_ns), sensor_id=self.sensor_id, height=h,
                                   width=w, pixel_format=fmt, encoding="jpeg", frame_index=frame.index,
                                   data=buf.tobytes())
                self.jpeg.put(msg)
        self.published += 1

    def run(self, stop: threading.Event) -> None:
        cfg = self.service.settings.sensor
        timeout_s = cfg.read_timeout_ms / 1000.0
        backoff = 0.5
        opened = False
        while not stop.is_set():
            try:
                if not opened:
                    self.driver.open()
                    opened = True
                    self.failed = None
                    backoff = 0.5
                frame = self.driver.read(timeout_s)
            except DriverError as exc:
                # A camera unplugged mid-run: report it, keep retrying (it may come back).
                self.errors += 1
                self.failed = str(exc)
                self.service.log.error("sensor %s: %s (retrying in %.1f s)", self.sensor_id, exc, backoff)
                try:
                    self.driver.close()
                except Exception:
                    pass
                opened = False
                if stop.wait(backoff):
                    break
                backoff = min(backoff * 2, 5.0)
                continue
            if frame is None:
                if getattr(self.driver, "finished", False):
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
                break  # every replay finished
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


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h sensor", "Tactile sensor service (DIGIT / UVC / replay / sim).", SensorSettings,
                       SensorService, "sensor", argv)
