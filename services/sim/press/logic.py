"""The press script's depth over time, pure: rest, ramp in, hold, ramp out, rest, per cycle."""
from __future__ import annotations

from .config import PressConfig


def cycle_s(cfg: PressConfig) -> float:
    """One press-and-release cycle [s]."""
    return 2 * cfg.ramp_s + cfg.hold_s + cfg.rest_s


def depth_at(cfg: PressConfig, t: float) -> float | None:
    """Contact depth [m] at time t [s] since start; None once every cycle is over."""
    cycle = cycle_s(cfg)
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
