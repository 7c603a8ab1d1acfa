"""Settings of ``t2h sensor`` (table ``[sensor]``)."""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, field_validator

from t2h.services.runtime.config import Frozen, ServiceSettings

Driver = Literal["digit", "uvc", "replay", "sim"]
RESOLUTIONS = {"QVGA": (320, 240), "VGA": (640, 480)}


class SensorOverride(Frozen):
    """Per-sensor settings; anything left out comes from the ``[sensor]`` defaults."""

    driver: Driver | None = Field(None, description="this sensor's driver (default: sensor.driver)")
    serial: str | None = Field(None, description="DIGIT serial number (udev ID_SERIAL_SHORT), e.g. D20001")
    device: str | None = Field(None, description="V4L2 device path, e.g. /dev/video2")
    resolution: Literal["QVGA", "VGA"] | None = Field(None, description="DIGIT mode (default: sensor.resolution)")
    fps: float | None = Field(None, gt=0, le=240, description="frame rate [Hz] (default: sensor.fps)")
    crop_left_px: int | None = Field(None, ge=0, description="columns cut from the left [px] (default: sensor.crop_left_px)")
    resize: tuple[int, int] | None = Field(None, description="uvc: resize to (width, height) [px]")
    path: str | None = Field(None, description="replay: recorded folder")
    seed: int | None = Field(None, description="sim: this gel's seed (default: sensor.sim_seed + index)")


class SensorConfig(Frozen):
    ids: list[str] = Field(default_factory=lambda: ["left", "right"],
                           description="sensor ids served by this process (one key chunk each)")
    driver: Driver = Field("sim", description="driver for every sensor: digit | uvc | replay | sim")
    resolution: Literal["QVGA", "VGA"] = Field(
        "QVGA", description="DIGIT mode: QVGA 320x240 (60 or 30 fps) or VGA 640x480 (30 or 15 fps)")
    fps: float = Field(60.0, gt=0, le=240, description="frame rate [Hz] (DIGIT QVGA default 60)")
    crop_left_px: int = Field(0, ge=0, description="columns cut from the left of each frame [px] (authors: 100 at VGA)")
    resize: tuple[int, int] | None = Field(None, description="uvc: resize to (width, height) [px], e.g. GelSight Mini -> (320, 240)")
    read_timeout_ms: float = Field(500.0, gt=0, description="no frame for this long = read timeout, reported in health [ms]")
    frozen_after_frames: int = Field(
        30, ge=2, description="this many identical frames in a row = frozen camera (never published as new)")
    publish_raw: bool = Field(True, description="publish raw frames on .../frame")
    publish_jpeg: bool = Field(False, description="also publish JPEG frames on .../jpeg (thin links)")
    jpeg_quality: int = Field(85, ge=10, le=100, description="JPEG quality [%]")
    replay_loop: bool = Field(True, description="replay: start over at the end (false: stop after one pass)")
    sim_seed: int = Field(0, description="sim: seed of the first sensor (each next sensor adds 1)")
    sim_noise_sigma: float = Field(2.0, ge=0, le=20, description="sim: per-frame sensor noise [grey levels]")
    sim_contact_max_age_ms: float = Field(
        250.0, gt=0, description="sim: a contact state older than this is ignored (gel at rest) [ms]")
    per_sensor: dict[str, SensorOverride] = Field(default_factory=dict, description="per-sensor overrides by id")

    @field_validator("ids")
    @classmethod
    def _ids(cls, v: list[str]) -> list[str]:
        from t2h.schemas.keys import check_id

        if not v:
            raise ValueError("at least one sensor id")
        if len(set(v)) != len(v):
            raise ValueError("sensor ids must be unique")
        return [check_id(i, "sensor id") for i in v]

    def for_sensor(self, sensor_id: str) -> dict:
        """The effective settings of one sensor (defaults + its override)."""
        eff = {k: getattr(self, k) for k in ("driver", "resolution", "fps", "crop_left_px", "resize")}
        eff.update(serial=None, device=None, path=None, seed=self.sim_seed + self.ids.index(sensor_id))
        over = self.per_sensor.get(sensor_id)
        if over is not None:
            eff.update({k: v for k, v in over.model_dump().items() if v is not None})
        return eff


class SensorSettings(ServiceSettings):
    section: ClassVar[str] = "sensor"
    sensor: SensorConfig = Field(default_factory=SensorConfig)
