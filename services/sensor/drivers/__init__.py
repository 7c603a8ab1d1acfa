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
