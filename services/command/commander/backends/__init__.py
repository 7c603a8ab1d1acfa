"""Robot backends behind one interface (:class:`~.base.Backend`): ``kinematic`` (built in) and ``franky``.

:data:`BACKENDS` is the factory table: a backend kind -> its class, which is built from its own
config model (``cls.config_model``, the table ``[commander.<kind>]``). Adding a backend is one
module, one row here, one name in :data:`BackendKind` and its table in the commander's config
(a test keeps the four in step).
"""
from __future__ import annotations

from typing import Literal

from .base import Backend, BackendError, BackendState
from .franky import FrankyBackend, FrankyConfig
from .kinematic import KinematicBackend, KinematicConfig

#: The ``commander.backend`` discriminator: which backend (and so which backend table) is used.
BackendKind = Literal["kinematic", "franky"]

BACKENDS: dict[str, type[Backend]] = {
    "kinematic": KinematicBackend,
    "franky": FrankyBackend,
}


def make_backend(kind: str, cfg=None) -> Backend:
    """A backend of ``kind`` built from ``cfg`` (its own config model; None = its defaults)."""
    try:
        cls = BACKENDS[kind]
    except KeyError:
        raise BackendError(f"unknown backend {kind!r}; known: {', '.join(BACKENDS)}") from None
    if cfg is not None and not isinstance(cfg, cls.config_model):
        raise TypeError(f"backend {kind!r} is configured by {cls.config_model.__name__}, got {type(cfg).__name__}")
    return cls(cfg)


__all__ = ["BACKENDS", "Backend", "BackendError", "BackendKind", "BackendState", "FrankyBackend", "FrankyConfig",
           "KinematicBackend", "KinematicConfig", "make_backend"]
