"""``t2h press``: a scripted press-and-release of a simulated object on the simulated gels.

Publishes the contact-state stream that drives the sensor service's ``sim`` driver: rest, a ramp
to ``depth_mm`` over ``ramp_s``, a hold, a ramp back, rest, repeated ``cycles`` times. The world
service of the autonomy issue publishes the same stream from its physics; this is the minimal
scripted source for the first demo and for tests.
"""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from t2h.schemas import keys
from t2h.schemas.messages import SimContact
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.config import Frozen, ServiceSettings
from t2h.services.runtime.service import Service


class PressConfig(Frozen):
    sensors: list[str] = Field(default_factory=lambda: ["left", "right"], description="gels pressed")
    rate_hz: float = Field(100.0, gt=0, le=1000, description="contact-state rate [Hz]")
    start_delay_s: float = Field(4.0, ge=0, description="rest before the first press [s]")
    ramp_s: float = Field(2.0, gt=0, description="press (and release) ramp duration [s]")
    hold_s: float = Field(3.0, ge=0, description="hold at full depth [s]")
    rest_s: float = Field(2.0, ge=0, description="rest after the release [s]")
    cycles: int = Field(1, ge=1, description="press-and-release cycles")
    depth_mm: float = Field(0.8, gt=0, le=5, description="full contact depth [mm]")
    depth_steps_mm: list[float] = Field(
        default_factory=list, description="if set, cycle i presses to depth_steps_mm[i % len] instead [mm]")
    radius_mm: float = Field(8.0, gt=0, le=500, description="object curvature radius [mm]")
    shape: Literal["sphere", "cylinder", "box"] = Field("sphere", description="object shape")
    exit_when_done: bool = Field(True, description="stop the process after the last cycle")


class PressSettings(ServiceSettings):
    section: ClassVar[str] = "press"
    press: PressConfig = Field(default_factory=PressConfig)


def depth_at(cfg: PressConfig, t: float) -> float | None:
    """Contact depth [m] at time t [s] since start; None once every cycle is over."""
    cycle = 2 * cfg.ramp_s + cfg.hold_s + cfg.rest_s
    t -= cfg.start_delay_s
    if t < 0:
        return 0.0
    if t >= cycle * cfg.cycles:
        return None
    u = t % cycle
    steps = cfg.depth_steps_mm
    d = (steps[int(t // cycle) % len(steps)] if steps else cfg.depth_mm) / 1000.0
    if u < cfg.ramp_s:
        return d * u / cfg.ramp_s
    if u < cfg.ramp_s + cfg.hold_s:
        return d
    if u < 2 * cfg.ramp_s + cfg.hold_s:
        return d * (1 - (u - cfg.ramp_s - cfg.hold_s) / cfg.ramp_s)
    return 0.0


class PressService(Service):
    name = "press"

    def setup(self) -> None:
        self.cfg = self.settings.press
        self.outs = {s: self.publisher(keys.sim_contact(self.robot, s), keys.STATE) for s in self.cfg.sensors}
        self.done = False

    def loop(self) -> None:
        tick = self.ticker(self.cfg.rate_hz)
        t0 = self.clock.monotonic()
        while not tick.wait():
            d = depth_at(self.cfg, self.clock.monotonic() - t0)
            if d is None:
                self.done = True
                if self.cfg.exit_when_done:
                    return
                d = 0.0
            for s, out in self.outs.items():
                out.put(SimContact(header=out.header(), sensor_id=s, depth_m=d, radius_m=self.cfg.radius_mm / 1000.0,
                                   shape=self.cfg.shape, object_id="press"))


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h press", "Scripted press-and-release on the simulated gels.", PressSettings,
                       PressService, "press", argv)
