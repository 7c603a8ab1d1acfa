"""Settings of ``t2h sensor`` (table ``[sensor]``).

The process settings sit in ``[sensor]``; each sensor's driver is one table, a model per driver
chosen by its ``driver`` field (a pydantic discriminated union), so a table can only hold fields
its driver has. ``[sensor.default]`` is the driver of every sensor; ``[sensor.per_sensor.<id>]``
is laid over it for one sensor::

    [sensor]
    ids = ["left", "right"]

    [sensor.default]            # every sensor: a DIGIT at QVGA 60 fps
    driver = "digit"
    resolution = "QVGA"

    [sensor.per_sensor.left]    # + this sensor's own fields
    serial = "D20001"
    [sensor.per_sensor.right]
    serial = "D20002"

A per-sensor table that names another driver keeps only the default fields that driver also has
(``crop_left_px``, ``fps``...). A field of another driver is ignored, with a warning (so one
``--set sensor.default.driver=sim`` turns a DIGIT file into a simulated rig); a field no driver has
is an error. On the command line: ``--set sensor.default.driver=sim``,
``--set 'sensor.per_sensor.left.path="recordings/press1"'``.
"""
from __future__ import annotations

import logging
from typing import Annotated, Any, ClassVar, Literal, Union

from pydantic import BaseModel, Field, model_validator

from t2h.services.runtime.config import Frozen, SensorIds, ServiceSettings

Resolution = Literal["QVGA", "VGA"]
#: DIGIT modes by name -> (width, height) [px]; the simulator renders the same sizes.
RESOLUTIONS = {"QVGA": (320, 240), "VGA": (640, 480)}
DEFAULT_IDS = ("left", "right")
log = logging.getLogger("t2h.sensor")


def _crop_left_px():
    """Every driver's table has the per-frame crop (the service applies it, whatever the driver)."""
    return Field(0, ge=0, description="columns cut from the left of each frame [px] (authors: 100 at VGA)")


class DigitConfig(Frozen):
    """A real DIGIT, found by serial number (or by device path)."""

    driver: Literal["digit"] = Field("digit", description="DIGIT tactile sensor over V4L2")
    serial: str | None = Field(None, description="DIGIT serial number (udev ID_SERIAL_SHORT), e.g. D20001")
    device: str | None = Field(None, description="V4L2 device path, e.g. /dev/video2 (checked against serial if both)")
    resolution: Resolution = Field("QVGA", description="DIGIT mode: QVGA 320x240 (60 or 30 fps) or VGA 640x480 "
                                                       "(30 or 15 fps)")
    fps: float | None = Field(None, gt=0, le=240, description="frame rate [Hz]; null = the mode's first rate "
                                                              "(QVGA 60, VGA 30)")
    crop_left_px: int = _crop_left_px()


class UvcConfig(Frozen):
    """Any other UVC tactile camera (GelSight Mini, ...), or a video file played like one."""

    driver: Literal["uvc"] = Field("uvc", description="any V4L2 camera, by device path, index or video file")
    device: str | None = Field(None, description="/dev/videoN, a /dev/v4l/by-id link, an index or a video file "
                                                 "(required)")
    fps: float = Field(60.0, gt=0, le=240, description="frame rate asked of the camera [Hz] (a file plays at it)")
    resize: tuple[int, int] | None = Field(None, description="resize to (width, height) [px], e.g. GelSight Mini "
                                                             "-> [320, 240]")
    size: tuple[int, int] | None = Field(None, description="capture size asked of the camera (width, height) [px]; "
                                                           "checked after opening")
    fourcc: str | None = Field(None, min_length=4, max_length=4, description="pixel format asked of the camera, "
                                                                            "e.g. MJPG")
    crop_left_px: int = _crop_left_px()


class ReplayConfig(Frozen):
    """A recorded folder (index.csv + PNGs, the pre-MCAP ``t2h record`` format) played at its recorded timing."""

    driver: Literal["replay"] = Field("replay", description="a recording played at its recorded pace")
    path: str | None = Field(None, description="recorded folder (required; a one-sensor recording plays under "
                                               "any id)")
    loop: bool = Field(True, description="start over at the end (false: stop after one pass, then the service ends)")
    crop_left_px: int = _crop_left_px()


class SimConfig(Frozen):
    """DIGIT-like synthetic images of the simulated gel, pressed by the world's contact state."""

    driver: Literal["sim"] = Field("sim", description="simulated DIGIT (the world's contact state on the gel)")
    resolution: Resolution = Field("QVGA", description="image size as the DIGIT mode: QVGA 320x240 or VGA 640x480")
    fps: float = Field(60.0, gt=0, le=240, description="frame rate [Hz] (DIGIT QVGA default 60)")
    seed: int = Field(0, description="gel seed of the first sensor in ids; each next one adds 1 unless its "
                                     "per-sensor table sets its own")
    noise_sigma: float = Field(2.0, ge=0, le=20, description="per-frame sensor noise [grey levels]")
    contact_max_age_ms: float = Field(
        250.0, gt=0, description="a contact state older than this is ignored (gel at rest) [ms]")
    crop_left_px: int = _crop_left_px()


DriverConfig = Annotated[Union[DigitConfig, UvcConfig, ReplayConfig, SimConfig], Field(discriminator="driver")]
#: driver name -> its settings model (the discriminator's values)
DRIVER_MODELS: dict[str, type[Frozen]] = {
    "digit": DigitConfig, "uvc": UvcConfig, "replay": ReplayConfig, "sim": SimConfig}


def _fit(table: dict, where: str) -> dict:
    """``table`` without the fields that only other drivers have, with a warning naming them.

    So switching a driver by one override (``--set sensor.default.driver=sim`` over a file written
    for DIGITs, with serials) keeps the file valid; a field no driver has is still an error.
    """
    model = DRIVER_MODELS.get(table.get("driver"))
    if model is None:
        return table
    foreign = [k for k in table if k not in model.model_fields
               and any(k in m.model_fields for m in DRIVER_MODELS.values())]
    if foreign:
        log.warning("%s: ignoring %s (not fields of the %s driver)", where, ", ".join(foreign), table["driver"])
    return {k: v for k, v in table.items() if k not in foreign}


def _table(value: Any) -> Any:
    """A driver table as a plain dict of what was written (a model: its set fields and driver)."""
    if isinstance(value, BaseModel):
        out = value.model_dump(exclude_unset=True)
        out["driver"] = getattr(value, "driver")
        return out
    return dict(value) if isinstance(value, dict) else value


class SensorConfig(Frozen):
    ids: SensorIds = Field(default_factory=lambda: list(DEFAULT_IDS),
                           description="sensor ids served by this process (one key chunk each)")
    default: DriverConfig = Field(
        default_factory=SimConfig,
        description="the driver table of every sensor; its driver field (digit | uvc | replay | sim; default sim) "
                    "picks the fields below")
    per_sensor: dict[str, DriverConfig] = Field(
        default_factory=dict, description="one sensor's table by id, laid over sensor.default (same fields)")
    read_timeout_ms: float = Field(500.0, gt=0, description="no frame for this long = read timeout, reported in health [ms]")
    frozen_after_frames: int = Field(
        30, ge=2, description="this many identical frames in a row = frozen camera (never published as new)")
    publish_raw: bool = Field(True, description="publish raw frames on .../frame")
    publish_jpeg: bool = Field(False, description="also publish JPEG frames on .../jpeg (thin links)")
    jpeg_quality: int = Field(85, ge=10, le=100, description="JPEG quality [%]")

    @model_validator(mode="before")
    @classmethod
    def _lay_over_default(cls, data: Any) -> Any:
        """Each per-sensor table = the default table's fields its driver has + its own fields."""
        if not isinstance(data, dict):
            return data
        data = dict(data)
        default = _table(data.get("default", {}))
        if not isinstance(default, dict):
            return data  # not a table: validation says so
        default.setdefault("driver", "sim")
        default = data["default"] = _fit(default, "sensor.default")
        per = data.get("per_sensor")
        if not isinstance(per, dict):
            return data
        ids = data.get("ids", DEFAULT_IDS)
        merged = {}
        for sid, own in per.items():
            own = _table(own)
            if not isinstance(own, dict):
                merged[sid] = own
                continue
            kind = own.get("driver", default["driver"])
            model = DRIVER_MODELS.get(kind)
            if model is None:
                merged[sid] = own  # an unknown driver: the union's error names the choices
                continue
            table = {k: v for k, v in default.items() if k in model.model_fields}
            table.update(own, driver=kind)
            table = _fit(table, f"sensor.per_sensor.{sid}")
            if model is SimConfig and "seed" not in own:
                table["seed"] = table.get("seed", 0) + _index(ids, sid)
            merged[sid] = table
        data["per_sensor"] = merged
        return data


    @model_validator(mode="after")
    def _complete(self):
        # Fail at load time, naming the key to set, rather than when the sensor thread starts.
        for sid in self.ids:
            cfg = self.for_sensor(sid)
            if isinstance(cfg, ReplayConfig) and not cfg.path:
                raise ValueError(f"sensor {sid}: the replay driver needs a recording: set "
                                 f"sensor.per_sensor.{sid}.path (or sensor.default.path)")
            if isinstance(cfg, UvcConfig) and not cfg.device:
                raise ValueError(f"sensor {sid}: the uvc driver needs a device: set sensor.per_sensor.{sid}.device "
                                 '(e.g. "/dev/video2", an index, or a video file)')
        return self

    def for_sensor(self, sensor_id: str) -> DigitConfig | UvcConfig | ReplayConfig | SimConfig:
        """The effective driver table of one sensor (its per-sensor table, else the default)."""
        own = self.per_sensor.get(sensor_id)
        if own is not None:
            return own
        d = self.default
        if isinstance(d, SimConfig):
            return d.model_copy(update={"seed": d.seed + _index(self.ids, sensor_id)})
        return d


def _index(ids: Any, sensor_id: str) -> int:
    """Position of a sensor in ids (0 if it is not served: its table is then unused)."""
    try:
        return list(ids).index(sensor_id)
    except (TypeError, ValueError):
        return 0


class SensorSettings(ServiceSettings):
    section: ClassVar[str] = "sensor"
    sensor: SensorConfig = Field(default_factory=SensorConfig)
