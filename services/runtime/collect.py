"""Listening to a key from outside a service: tools, the harness and the tests.

A :class:`Collector` decodes every sample on a key (undecodable ones are counted, not raised) and
keeps ``(arrival, message)`` pairs (arrival: ``time.monotonic()``, or another ``clock`` such as
``time.time_ns`` to compare with message stamps); an optional ``on_message`` callback sees each
message as it arrives. The callback runs on a Zenoh thread: it must only record (no Zenoh calls,
no blocking), like every callback in T2H.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Generic, TypeVar

from t2h.schemas.codec import DecodeError, Message, checked_bytes, decode

M = TypeVar("M", bound=Message)


class Collector(Generic[M]):
    def __init__(self, session, key: str, model: type[M], keep: int | None = None,
                 on_message: Callable[[M, float], None] | None = None, clock: Callable[[], float] = time.monotonic):
        self.key = key
        self.model = model
        self.keep = keep
        self.items: list[tuple[float, M]] = []  # a list (tests slice it); trimmed to ``keep`` when given
        self._keys: list[str] = []  # the key of each item (wildcard subscriptions)
        self.errors = 0
        self.received = 0
        self._on_message = on_message
        self._clock = clock
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        t = self._clock()
        try:
            msg = decode(checked_bytes(sample.payload, self.model), self.model)  # bounded before the copy
        except DecodeError:
            self.errors += 1
            return
        with self._lock:
            self.items.append((t, msg))
            self._keys.append(str(sample.key_expr))
            self.received += 1
            if self.keep is not None and len(self.items) > 2 * self.keep:  # amortised trim
                del self.items[:-self.keep]
                del self._keys[:-self.keep]
        if self._on_message is not None:
            self._on_message(msg, t)

    def last(self) -> M | None:
        with self._lock:
            return self.items[-1][1] if self.items else None

    def msgs(self) -> list[M]:
        with self._lock:
            return [m for _, m in self.items]

    def since(self, t: float) -> list[M]:
        """Messages that arrived at or after ``time.monotonic()`` value ``t``."""
        with self._lock:
            return [m for ts, m in self.items if ts >= t]

    def first_since(self, t: float, pred: Callable[[M], object]) -> tuple[float, M] | None:
        """The first ``(arrival, message)`` at or after ``t`` for which ``pred`` holds."""
        with self._lock:
            items = list(self.items)
        for ts, m in items:
            if ts >= t and pred(m):
                return ts, m
        return None

    def for_key(self, key: str) -> list[M]:
        """Messages that arrived on exactly ``key`` (for a wildcard subscription)."""
        with self._lock:
            return [m for (_, m), k in zip(self.items, self._keys) if k == key]

    def count(self, key: str | None = None) -> int:
        with self._lock:
            return len(self.items) if key is None else sum(1 for k in self._keys if k == key)

    def clear(self) -> None:
        with self._lock:
            self.items.clear()
            self._keys.clear()

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # the session may already be closed
            pass

    def __enter__(self) -> "Collector[M]":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
