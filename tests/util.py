"""Helpers shared by the tests: free loopback ports, wait-until, child processes stopped by PID."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parent.parent
T2H = [sys.executable, "-m", "t2h"]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred: Callable[[], object], timeout: float = 10.0, interval: float = 0.02, what: str = "condition"):
    """Poll ``pred`` until it returns something truthy; fail the test after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)


class Proc:
    """A ``t2h`` child process; stopped by its own PID (SIGTERM, then SIGKILL) and never by name."""

    def __init__(self, args: list[str], env: dict | None = None, log_path: Path | None = None):
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "wb") if log_path else subprocess.DEVNULL
        full_env = dict(os.environ)
        full_env.update(env or {})
        self.p = subprocess.Popen(T2H + args, cwd=ROOT, env=full_env, stdout=self._log, stderr=subprocess.STDOUT)

    @property
    def pid(self) -> int:
        return self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        if self._log is not subprocess.DEVNULL:
            self._log.close()
        return self.p.returncode

    def output(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""


class Collector:
    """Decodes every sample on a key into a list (test side; the callback only decodes and appends)."""

    def __init__(self, session, key, model):
        from t2h.schemas.codec import decode

        self._decode = decode
        self.items: list = []  # (time.monotonic() at arrival, message)
        self.model = model
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        self.items.append((time.monotonic(), self._decode(sample.payload.to_bytes(), self.model)))

    def last(self):
        return self.items[-1][1] if self.items else None

    def since(self, t):
        return [m for (ts, m) in self.items if ts >= t]

    def msgs(self):
        return [m for _, m in self.items]

    def close(self):
        self._sub.undeclare()
