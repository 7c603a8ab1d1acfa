"""Counters and latency windows reported in every service's health message."""
from __future__ import annotations

import collections
import threading

import numpy as np


class Counters:
    """Thread-safe named counters (messages in/out, decode errors, overruns, ...)."""

    def __init__(self, *names: str):
        self._lock = threading.Lock()
        self._c: dict[str, int] = {n: 0 for n in names}

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] = self._c.get(name, 0) + n

    def get(self, name: str) -> int:
        with self._lock:
            return self._c.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


class LatencyWindow:
    """The last ``size`` latency samples in ms; reports last, p50, p99 and max."""

    def __init__(self, size: int = 512):
        self._d: collections.deque[float] = collections.deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, ms: float) -> None:
        with self._lock:
            self._d.append(float(ms))

    def __len__(self) -> int:
        return len(self._d)

    def summary(self) -> dict[str, float]:
        with self._lock:
            if not self._d:
                return {}
            a = np.fromiter(self._d, dtype=np.float64)
            last = self._d[-1]
        return {
            "last": round(last, 4),
            "p50": round(float(np.percentile(a, 50)), 4),
            "p99": round(float(np.percentile(a, 99)), 4),
            "max": round(float(a.max()), 4),
        }
