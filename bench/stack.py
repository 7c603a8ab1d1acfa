"""``t2h up --sim`` as a user starts it, its services found by PID, and a stand-in Quest app.

Shared by the services bench (CPU and memory of every service, idle and during a grasp) and the
hostile-input bench (memory under a garbage flood and the JPEG bomb).
"""
from __future__ import annotations

import time
from pathlib import Path

from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import free_port
from t2h.services.runtime.service import open_session

from .common import HealthWatch, Procs, children, cmdline, wait_for
from .quest import FakeQuest
from .rig import FeedbackLog

SERVICES = ("router", "sensor", "haptics", "autonomy", "commander", "world", "quest-bridge")


class Stack:
    """``t2h up --sim`` in a child process; :attr:`pids` maps each service to its process."""

    def __init__(self, log_dir: str, extra_args: list[str] | None = None):
        self.log_dir = Path(log_dir)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.quest_port = free_port()
        self.procs = Procs(self.log_dir)
        self.extra_args = extra_args or []
        self.pids: dict[str, int] = {}
        self.session = None
        self.health: HealthWatch | None = None
        self.feedback: FeedbackLog | None = None
        self.app: FakeQuest | None = None

    def __enter__(self) -> "Stack":
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        up = self.procs.t2h("up", ["up", "--sim", "--router", self.endpoint, "--quest-host", "127.0.0.1",
                                   "--quest-port", str(self.quest_port), "--console-port", str(free_port()),
                                   "--webxr-port", str(free_port()), "--logs", str(self.log_dir / "services"),
                                   *self.extra_args])
        wait_for(lambda: "T2H is up" in up.log_path.read_text(errors="replace"), 120, "t2h up", self.procs)
        self.session = open_session(ZenohConfig(mode="client", connect=[self.endpoint]))
        self.health = HealthWatch(self.session)
        self.feedback = FeedbackLog(self.session)

        def found():
            for pid in children(up.pid):
                argv = cmdline(pid)  # python -m t2h <service> ...
                rest = argv[argv.index("-m") + 2:] if "-m" in argv else []
                if rest and rest[0] in SERVICES:
                    self.pids[rest[0].replace("-", "_")] = pid
            return len(self.pids) == len(SERVICES)

        wait_for(found, 60, "every service of t2h up", self.procs)
        wait_for(lambda: self.feedback.active(), 120, "calibrated haptic feedback", self.procs)

    def connect_app(self) -> FakeQuest:
        """A stand-in Quest app streaming at 72 Hz, triggers released (the mapping's start rule)."""
        self.app = FakeQuest("127.0.0.1", self.quest_port, rate_hz=72.0)
        time.sleep(0.5)
        return self.app

    def grasp(self, amplitude: float = 0.2, timeout_s: float = 60.0) -> float:
        """Close the gripper on the object (index trigger) until the vibration exceeds ``amplitude``;
        returns how long that took [s]."""
        app = self.app or self.connect_app()
        t0 = time.monotonic()

        def felt() -> bool:
            return bool(self.feedback.items) and self.feedback.items[-1][1].amplitude > amplitude

        # The trigger acts on its edge; if the commander's watchdog stopped the gripper (a loaded
        # machine), release and press again, as an operator would.
        while not felt():
            app.index = 1.0
            try:
                wait_for(felt, 4.0, "the grasp felt", self.procs)
            except RuntimeError:
                if time.monotonic() - t0 > timeout_s:
                    raise
                app.index = 0.0
                time.sleep(0.3)
        app.index = 0.0
        return time.monotonic() - t0

    def close(self) -> None:
        if self.app is not None:
            self.app.close()
        if self.feedback is not None:
            self.feedback.close()
        if self.health is not None:
            self.health.close()
        if self.session is not None:
            self.session.close()
            self.session = None
        self.procs.stop(timeout_s=30)
