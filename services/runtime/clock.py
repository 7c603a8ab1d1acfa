"""One clock for every service.

``speed`` scales every rate and timeout: at ``speed=4`` a 60 Hz loop runs at 240 Hz of wall time and
a 100 ms watchdog fires after 25 ms of wall time, so the whole system (sensors, haptics, commander,
world, operators) runs four times faster than real time and stays consistent. Stamps are in
*simulated* ns: ``epoch + (wall - epoch) * speed``; every process given the same ``epoch_ns`` and
``speed`` agrees on them. With the defaults (speed 1, epoch 0) this is the wall clock.
"""
from __future__ import annotations

import threading
import time


class Clock:
    def __init__(self, speed: float = 1.0, epoch_ns: int = 0):
        if not speed > 0:
            raise ValueError("clock speed must be > 0")
        self.speed = float(speed)
        self.epoch_ns = int(epoch_ns)

    # -- simulated time ------------------------------------------------------------------------
    def now_ns(self) -> int:
        """Simulated time since the Unix epoch, in ns (the stamp put in message headers)."""
        wall = time.time_ns()
        if self.speed == 1.0:
            return wall
        return self.epoch_ns + int((wall - self.epoch_ns) * self.speed)

    def monotonic(self) -> float:
        """Simulated monotonic seconds (only differences are meaningful)."""
        return time.monotonic() * self.speed

    def monotonic_ns(self, wall_monotonic: float | None = None) -> int:
        """Simulated monotonic ns, now or at a ``time.monotonic()`` reading: the time base of the pure
        logic modules (integer ns, so exact bounds stay exact)."""
        wall = time.monotonic() if wall_monotonic is None else wall_monotonic
        return int(wall * self.speed * 1e9)

    def age_s(self, wall_monotonic: float) -> float:
        """Simulated seconds since a ``time.monotonic()`` reading."""
        return (time.monotonic() - wall_monotonic) * self.speed

    # -- waiting -------------------------------------------------------------------------------
    def to_wall(self, sim_s: float) -> float:
        return sim_s / self.speed

    def sleep(self, sim_s: float, stop: threading.Event | None = None) -> bool:
        """Sleep ``sim_s`` simulated seconds; return True if ``stop`` was set meanwhile."""
        if sim_s <= 0:
            return bool(stop and stop.is_set())
        if stop is None:
            time.sleep(sim_s / self.speed)
            return False
        return stop.wait(sim_s / self.speed)


class Ticker:
    """Fixed-rate loop timing in simulated time.

    Counts overruns (a tick that came after its period had already passed) and the worst lateness,
    while the loop runs: a service's health reports both live, so an overloaded loop shows itself
    before it exits. ``stop``: the event that ends the waits (a service's own, see
    :meth:`Service.ticker`).
    """

    def __init__(self, clock: Clock, rate_hz: float, stop: threading.Event | None = None):
        if not rate_hz > 0:
            raise ValueError("rate must be > 0")
        self.clock = clock
        self.rate_hz = rate_hz
        self.period_wall = 1.0 / rate_hz / clock.speed
        self.next = time.monotonic() + self.period_wall
        self.stop = stop if stop is not None else threading.Event()
        self.ticks = 0
        self.overruns = 0
        self.worst_late_s = 0.0  # simulated seconds a tick came late, worst so far

    def wait(self, stop: threading.Event | None = None) -> bool:
        """Wait for the next tick; return True if the stop event is set."""
        stop = stop if stop is not None else self.stop
        now = time.monotonic()
        delay = self.next - now
        self.ticks += 1
        if delay < 0:
            self.overruns += 1
            self.worst_late_s = max(self.worst_late_s, -delay * self.clock.speed)
            # Skip the missed ticks instead of bursting to catch up.
            missed = int(-delay / self.period_wall) + 1
            self.next += missed * self.period_wall
            return stop.is_set()
        self.next += self.period_wall
        return stop.wait(delay)


class CycleMeter:
    """The work time of a loop that waits for its inputs (:meth:`Service.wait`) instead of ticking.

    A pass is the time from one wait's return to the next wait's call; a pass longer than the
    wait it ends with (the loop's own wake period: it could not keep even that) is an overrun.
    Both are counted while the loop runs, like :class:`Ticker`'s, so health shows an overloaded
    loop at once. Simulated seconds.
    """

    def __init__(self, clock: Clock):
        self.clock = clock
        self.cycles = 0
        self.overruns = 0
        self.worst_s = 0.0
        self._start: float | None = None

    def begin(self) -> None:
        """A wait returned: a pass starts."""
        self._start = time.monotonic()

    def end(self, budget_s: float | None) -> None:
        """The loop waits again: the pass ends (``budget_s``: its bound, simulated seconds)."""
        if self._start is None:
            return
        took = (time.monotonic() - self._start) * self.clock.speed
        self._start = None
        self.cycles += 1
        if took > self.worst_s:
            self.worst_s = took
        if budget_s is not None and took > budget_s:
            self.overruns += 1
