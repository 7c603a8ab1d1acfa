"""The interface every tactile driver implements (real cameras, replay and the simulator)."""
from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np


@dataclass
class RawFrame:
    """One captured image: HxWx3 uint8 BGR, acquisition stamp (service clock, ns), driver index."""

    image: np.ndarray
    stamp_ns: int
    index: int


@dataclass
class DriverStatus:
    counters: dict[str, int] = field(default_factory=dict)
    flags: list[str] = field(default_factory=list)


class DriverError(RuntimeError):
    """The device cannot be opened or has failed for good (clear message for the operator)."""


class TactileDriver(abc.ABC):
    """Open, read frames one at a time (blocking, with a timeout), close; ``finished`` when done."""

    kind = "base"

    def __init__(self, sensor_id: str):
        self.sensor_id = sensor_id
        self.status = DriverStatus()
        #: True once the driver has nothing more to deliver (a replay that played once): ``read``
        #: then returns None at once and the service ends this sensor's thread. A camera never
        #: finishes: a None from it is a timeout.
        self.finished = False

    @abc.abstractmethod
    def open(self) -> None:
        """Acquire the device; raise :class:`DriverError` with a clear message on failure."""

    @abc.abstractmethod
    def read(self, timeout_s: float) -> RawFrame | None:
        """The next new frame, or None if none arrived within ``timeout_s`` (simulated seconds) or the
        driver is :attr:`finished`."""

    def close(self) -> None:
        """Release the device (idempotent)."""

    def describe(self) -> str:
        return f"{self.kind}:{self.sensor_id}"
