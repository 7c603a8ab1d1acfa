"""Start T2H services as separate child processes and stop them again, by PID.

Used by ``t2h demo`` and ``t2h up``: every child is a ``t2h <service>`` process of its own with its
log in a file; stopping sends SIGTERM to each child we started (newest first), waits, and only
then SIGKILLs a child that did not exit. Nothing is ever stopped by name.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class Child:
    name: str
    args: list[str]
    proc: subprocess.Popen
    log_path: Path
    log_file: object

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


class ProcessGroup:
    def __init__(self, log_dir: Path, env: dict[str, str] | None = None):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ)
        self.env.update(env or {})
        self.children: list[Child] = []

    def start(self, name: str, args: list[str], env: dict[str, str] | None = None) -> Child:
        log_path = self.log_dir / f"{name}.log"
        log_file = open(log_path, "wb")
        full_env = dict(self.env)
        full_env.update(env or {})
        proc = subprocess.Popen([sys.executable, "-m", "t2h", *args], env=full_env, stdout=log_file,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        child = Child(name, args, proc, log_path, log_file)
        self.children.append(child)
        return child

    def dead(self) -> list[Child]:
        return [c for c in self.children if not c.alive()]

    def stop(self, timeout_s: float = 8.0) -> dict[str, int]:
        """SIGTERM every child (newest first), wait for them, SIGKILL the ones that hang."""
        codes: dict[str, int] = {}
        for child in reversed(self.children):
            if child.alive():
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for child in reversed(self.children):
            remaining = max(0.1, deadline - time.monotonic())
            try:
                child.proc.wait(remaining)
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait(5)
            codes[child.name] = child.proc.returncode
            child.log_file.close()
        self.children.clear()
        return codes
