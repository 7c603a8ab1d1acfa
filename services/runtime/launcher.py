"""Start T2H services as separate child processes and stop them again, by PID.

Used by the harness (``t2h up``, ``t2h demo``, ``t2h experiment``): every child is a ``t2h <service>``
process of its own with its log in a file; stopping sends SIGTERM to each child we started (newest
first), waits, and only then SIGKILLs a child that did not exit. A group can stop a named subset of
its children (the experiment's per-run processes) and keep the others. Nothing is ever stopped by a
process name: only the PIDs this group started.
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
from typing import Iterable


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

    @property
    def returncode(self) -> int | None:
        """The exit code (negative: killed by that signal); None while it runs."""
        return self.proc.poll()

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

    def get(self, name: str) -> Child | None:
        """The running-or-exited child started under ``name`` (None: none, or already stopped)."""
        return next((c for c in self.children if c.name == name), None)

    def stop(self, names: Iterable[str] | None = None, timeout_s: float = 8.0) -> dict[str, int]:
        """Stop the children called ``names`` (all of them: None) and forget them; their exit codes.

        SIGTERM to each (newest first), a shared wait of ``timeout_s``, then SIGKILL for the ones
        that hang. The other children keep running."""
        wanted = None if names is None else set(names)
        mine = [c for c in self.children if wanted is None or c.name in wanted]
        for child in reversed(mine):
            if child.alive():
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int] = {}
        for child in reversed(mine):
            try:
                child.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait(5)
            codes[child.name] = child.proc.returncode
            child.log_file.close()
        self.children = [c for c in self.children if c not in mine]
        return codes
