"""``t2h press``, the process: publishes the press script's contact on every sim gel at ``rate_hz``.

The contact-state stream drives the sensor service's ``sim`` driver, as the world's does: rest, a
ramp to ``depth_mm`` over ``ramp_s``, a hold, a ramp back, rest, repeated ``cycles`` times
(:mod:`.logic`). The minimal scripted source for the tactile demo and for tests.
"""
from __future__ import annotations

from t2h.schemas import keys
from t2h.schemas.messages import SimContact
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.service import Service

from .config import PressSettings
from .logic import depth_at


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
