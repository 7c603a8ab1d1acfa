"""The tactile drivers, behind one interface (:class:`.base.TactileDriver`), built from their table.

:data:`BUILDERS` maps each driver name of the config (``sensor.default.driver``) to the function
that builds that driver from its own config model; the driver modules are imported only when a
sensor uses them (``digit`` and ``uvc`` load OpenCV's capture stack). What a driver needs from its
service comes in a :class:`DriverContext`, so drivers are built (and tested) without Zenoh.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from t2h.schemas.messages import SimContact
from t2h.services.runtime.clock import Clock

from ..config import RESOLUTIONS, DigitConfig, ReplayConfig, SimConfig, UvcConfig
from .base import TactileDriver

ContactSource = Callable[[], SimContact | None]


@dataclass(frozen=True)
class DriverContext:
    """What a driver may take from its service.

    ``clock``: the shared clock (stamps, simulated-time waits). ``sim_contact(sensor_id, max_age_s)``:
    a source of the world's latest contact state on that sensor's gel, None when older than
    ``max_age_s`` [simulated s] (only the simulator asks for one).
    """

    clock: Clock
    sim_contact: Callable[[str, float], ContactSource] = lambda _sensor_id, _max_age_s: (lambda: None)


def _digit(sensor_id: str, cfg: DigitConfig, ctx: DriverContext) -> TactileDriver:
    from .digit import DigitDriver

    return DigitDriver(sensor_id, ctx.clock, serial=cfg.serial, device=cfg.device, resolution=cfg.resolution,
                       fps=cfg.fps)


def _uvc(sensor_id: str, cfg: UvcConfig, ctx: DriverContext) -> TactileDriver:
    from .uvc import UvcDriver

    return UvcDriver(sensor_id, ctx.clock, device=cfg.device, fps=cfg.fps, resize=cfg.resize, size=cfg.size,
                     fourcc=cfg.fourcc)


def _replay(sensor_id: str, cfg: ReplayConfig, ctx: DriverContext) -> TactileDriver:
    from .replay import ReplayDriver

    if not cfg.path:
        raise ValueError(f"sensor {sensor_id}: the replay driver needs sensor.per_sensor.{sensor_id}.path")
    return ReplayDriver(sensor_id, ctx.clock, path=cfg.path, loop=cfg.loop)


def _sim(sensor_id: str, cfg: SimConfig, ctx: DriverContext) -> TactileDriver:
    from .sim import SimDriver

    width, height = RESOLUTIONS[cfg.resolution]
    return SimDriver(sensor_id, ctx.clock, fps=cfg.fps, width=width, height=height, seed=cfg.seed,
                     contact_source=ctx.sim_contact(sensor_id, cfg.contact_max_age_ms / 1000.0),
                     noise_sigma=cfg.noise_sigma)


#: driver name (the ``driver`` field of a sensor's table) -> builder(sensor_id, its config, context)
BUILDERS: dict[str, Callable[..., TactileDriver]] = {
    "digit": _digit,
    "uvc": _uvc,
    "replay": _replay,
    "sim": _sim,
}


def make_driver(sensor_id: str, cfg: DigitConfig | UvcConfig | ReplayConfig | SimConfig,
                ctx: DriverContext) -> TactileDriver:
    """The driver of one sensor, from its effective table (:meth:`SensorConfig.for_sensor`)."""
    try:
        build = BUILDERS[cfg.driver]
    except KeyError:
        raise ValueError(f"sensor {sensor_id}: unknown driver {cfg.driver!r} (known: {', '.join(BUILDERS)})") from None
    return build(sensor_id, cfg, ctx)


def check_static(sensor_id: str, cfg: DigitConfig | UvcConfig | ReplayConfig | SimConfig) -> str | None:
    """What can be checked of one sensor's table before the service connects to anything.

    Raises ValueError (one line; the service exits 2) for a table that cannot work whatever is
    plugged in: a replay folder that does not exist or is not a recording, a device path of no known
    format. Returns a warning for a device that is not there *yet* (a DIGIT serial not connected, a
    ``/dev/...`` path missing): the sensor reports it at once and keeps retrying, as it does for a
    camera unplugged mid-run. None: nothing to say."""
    if isinstance(cfg, ReplayConfig):
        from pathlib import Path

        from t2h.services.tactile.recording import RecordingError, read_index

        path = Path(cfg.path or "")
        if not path.is_dir():
            raise ValueError(f"sensor {sensor_id}: the replay folder {path} does not exist "
                             "(`t2h record <folder>` makes one)")
        try:
            read_index(path)
        except RecordingError as exc:
            raise ValueError(f"sensor {sensor_id}: {exc}") from None
        return None
    if isinstance(cfg, DigitConfig):
        from .digit import find_digits

        if cfg.device is not None and not str(cfg.device).startswith("/dev/"):
            raise ValueError(f"sensor {sensor_id}: DIGIT device {cfg.device!s}: expected a device path such as "
                             "/dev/video2 or /dev/v4l/by-id/... (or set the serial instead)")
        if cfg.device is not None:
            return _missing_device(sensor_id, cfg.device)
        digits = find_digits()
        found = "; ".join(d.label() for d in digits) or "none"
        if cfg.serial and not any(d.serial == cfg.serial for d in digits):
            return (f"sensor {sensor_id}: no DIGIT with serial {cfg.serial} connected (DIGITs found: {found}); "
                    "waiting for it to be plugged in")
        if not cfg.serial and not digits:
            return f"sensor {sensor_id}: no DIGIT connected; waiting for one to be plugged in"
        return None
    if isinstance(cfg, UvcConfig):
        import os

        device = str(cfg.device).strip()
        if device.isdigit() or device.startswith("/dev/"):
            return _missing_device(sensor_id, device) if device.startswith("/dev/") else None
        if not os.path.isfile(device):
            raise ValueError(f"sensor {sensor_id}: uvc device {device}: neither a device (/dev/videoN, a "
                             "/dev/v4l/by-id/... link, an index) nor an existing video file")
    return None


def _missing_device(sensor_id: str, device: str) -> str | None:
    """A warning if the device path is not there (yet), listing the video devices that are."""
    import os

    if os.path.exists(device):
        return None
    from .digit import list_video_nodes

    nodes = [n for n in list_video_nodes() if n.capture]
    found = "; ".join(f"{n.device} ({n.name or n.model or '?'})" for n in nodes) or "none"
    return f"sensor {sensor_id}: {device} does not exist (video capture devices found: {found}); retrying"
