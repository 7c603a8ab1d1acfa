"""A tactile rig of real processes for the benchmarks: router, sensor processes, haptics processes.

Sensors are simulated DIGITs (``t2h sensor``, driver sim); several sensors share a sensor process
(``per_sensor_process``), as several cameras on one edge box would. Each haptics process serves
the sensors it is given (``haptics.sensors``), calibrates on start and publishes on the robot's
feedback key; this process listens to the feedback and to every service's health.
"""
from __future__ import annotations

import json
import threading
import time

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, checked_bytes, decode
from t2h.schemas.messages import HapticFeedback
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import free_port
from t2h.services.runtime.service import open_session

from .common import Child, HealthWatch, Procs, cpu_seconds, wait_for

ROBOT = "panda"


def sensor_ids(n: int) -> list[str]:
    return [f"s{i:02d}" for i in range(n)]


class FeedbackLog:
    """Every feedback message with its arrival time (``time.time_ns()``)."""

    def __init__(self, session):
        self.items: list[tuple[int, HapticFeedback]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.haptic_feedback(ROBOT), self._on)

    def _on(self, sample) -> None:
        t = time.time_ns()
        try:
            m = decode(checked_bytes(sample.payload, HapticFeedback), HapticFeedback)
        except DecodeError:  # someone else's garbage on the key (the hostile bench)
            return
        with self._lock:
            self.items.append((t, m))
            if len(self.items) > 200_000:
                del self.items[:100_000]

    def window(self, t0: int, t1: int) -> list[tuple[int, HapticFeedback]]:
        with self._lock:
            return [(t, m) for t, m in self.items if t0 <= t < t1]

    def active(self, source: str | None = None) -> bool:
        with self._lock:
            items = self.items[-20:]
        return any(m.state == "active" and (source is None or m.header.source == source) for _, m in items)

    def close(self) -> None:
        self._sub.undeclare()


class Rig:
    """Router + sensors + haptics as processes (see the module docstring); use as a context manager."""

    def __init__(self, log_dir: str, n_sensors: int = 2, resolution: str = "QVGA", fps: float = 60.0,
                 haptics_split: int = 1, per_sensor_process: int = 8, haptics_args: list[str] | None = None,
                 extra: dict[str, list[str]] | None = None):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.procs = Procs(log_dir, {"T2H_ZENOH__CONNECT": json.dumps([self.endpoint])})
        self.ids = sensor_ids(n_sensors)
        self.resolution, self.fps = resolution, fps
        self.haptics_split = haptics_split
        self.per_sensor_process = per_sensor_process
        self.haptics_args = haptics_args or []
        self.extra = extra or {}
        self.sensors: list[Child] = []
        self.haptics: list[Child] = []
        self.haptics_sensors: dict[str, list[str]] = {}
        self.session = None
        self.health: HealthWatch | None = None
        self.feedback: FeedbackLog | None = None

    def __enter__(self) -> "Rig":
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        p = self.procs
        p.t2h("router", ["router", "--set", f'router.listen=["{self.endpoint}"]'])
        self.session = open_session(ZenohConfig(mode="client", connect=[self.endpoint]))
        self.health = HealthWatch(self.session, ROBOT)
        self.feedback = FeedbackLog(self.session)
        k = self.per_sensor_process
        for g, i in enumerate(range(0, len(self.ids), k)):
            ids = self.ids[i:i + k]
            self.sensors.append(p.t2h(f"sensor{g}", [
                "sensor", "--set", f"instance=sensor{g}", "--set", f"sensor.ids={json.dumps(ids)}",
                "--set", f'sensor.default.resolution="{self.resolution}"', "--set", f"sensor.default.fps={self.fps}"]))
        per = -(-len(self.ids) // self.haptics_split)
        for j, i in enumerate(range(0, len(self.ids), per)):
            ids = self.ids[i:i + per]
            name = "haptics" if self.haptics_split == 1 else f"haptics{j}"
            self.haptics_sensors[name] = ids
            self.haptics.append(p.t2h(name, ["haptics", "--set", f"instance={name}", "--set",
                                             f"haptics.sensors={json.dumps(ids)}", "--set",
                                             "haptics.calibrate_on_start=true", *self.haptics_args]))
        for name, args in self.extra.items():
            p.t2h(name, args)
        for h in self.haptics:
            wait_for(lambda h=h: self.feedback.active(h.name), 120, f"{h.name} calibrated and active", p)

    def pids(self) -> dict[str, int]:
        return {c.name: c.pid for c in self.procs.children}

    def counters(self, instance: str, after: float) -> tuple[float, dict, float]:
        """(uptime_s, counters, cpu_s of the process) at the first health after ``after``."""
        h = self.health.after(instance, after, timeout_s=10)
        child = next(c for c in self.procs.children if c.name == instance)
        return h.uptime_s, dict(h.counters), cpu_seconds(child.pid) or 0.0

    def close(self) -> None:
        if self.feedback is not None:
            self.feedback.close()
        if self.health is not None:
            self.health.close()
        if self.session is not None:
            self.session.close()
            self.session = None
        self.procs.stop()
