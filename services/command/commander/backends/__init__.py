"""Robot backends behind one interface (:class:`~.base.Backend`): ``kinematic`` (built in) and ``franky``."""
from __future__ import annotations

from typing import Callable

from .base import Backend, BackendError, BackendState
from .franky import FrankyBackend, FrankyConfig
from .kinematic import KinematicBackend, KinematicConfig

#: backend name -> factory taking the commander's configuration table.
BACKENDS: dict[str, Callable[..., Backend]] = {
    "kinematic": lambda cfg: KinematicBackend(cfg.kinematic),
    "franky": lambda cfg: FrankyBackend(cfg.franky),
}


def make_backend(name: str, cfg) -> Backend:
    try:
        factory = BACKENDS[name]
    except KeyError:
        raise BackendError(f"unknown backend {name!r}; known: {', '.join(BACKENDS)}") from None
    return factory(cfg)


__all__ = ["BACKENDS", "Backend", "BackendError", "BackendState", "FrankyBackend", "FrankyConfig",
           "KinematicBackend", "KinematicConfig", "make_backend"]
