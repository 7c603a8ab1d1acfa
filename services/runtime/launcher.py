"""Start T2H services as separate child processes, supervise them, and stop them again, by PID.

Used by the harness (``t2h up``, ``t2h demo``, ``t2h experiment``): every child is a ``t2h <service>``
process of its own with its log in a file. Stopping sends SIGTERM to each child we started (newest
first), waits, and only then SIGKILLs a child that did not exit. A group can stop a named subset of
its children (the experiment's per-run processes) and keep the others. Nothing is ever stopped by a
process name: only the PIDs this group started.

Each child runs in a session (process group) of its own, so a Ctrl-C at the terminal reaches only
the launcher, which then stops the children through :meth:`ProcessGroup.stop` (their exit codes
read as clean stops, not as killed by the terminal's signal). A child gets SIGTERM from the kernel
if the launcher dies without stopping it (``T2H_LAUNCHER_PID``, see :func:`t2h.services.cli.die_with_launcher`).

Supervision (``t2h up``; like compose's restart policy): a child started with a
:class:`RestartPolicy` that exits is started again after a back-off (1 s, 2 s, 4 s ... at most
30 s; a child that ran for ``stable_s`` starts again from the first delay), by
:meth:`ProcessGroup.supervise`, called from the owner's loop. Exit code 2 (bad configuration, by
the services' convention) is not restarted: the same arguments would fail the same way; nor is
exit code 0 (it finished by itself). The restart decisions are :class:`RestartState` (pure, on explicit monotonic ns).
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

NS = 1_000_000_000


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def port_in_use(host: str, port: int) -> bool:
    """True if something listens on ``host:port`` (TCP). Sockets left in TIME-WAIT by a process that
    just stopped do not count: the check binds with SO_REUSEADDR, as servers (and Zenoh) do."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


@dataclass(frozen=True)
class RestartPolicy:
    """When a supervised child that exited is started again (all times in s)."""

    first_s: float = 1.0  # the first restart's delay
    factor: float = 2.0  # each further restart waits this much longer ...
    max_s: float = 30.0  # ... up to this
    stable_s: float = 30.0  # a child that ran this long starts again from ``first_s``
    #: Exit codes that are not restarted: 0 = it finished by itself (a replay played once), 2 = bad
    #: configuration (the same arguments would fail again).
    no_restart_codes: tuple[int, ...] = (0, 2)


@dataclass
class RestartState:
    """One supervised child's restart decisions, pure: times are monotonic ns passed in."""

    policy: RestartPolicy
    started_ns: int = 0
    failures: int = 0  # exits since the child last ran for ``stable_s``
    restarts: int = 0
    restart_at_ns: int | None = None  # a restart is due then (the child is down)
    gave_up: bool = False
    last_code: int | None = None

    def started(self, now_ns: int) -> None:
        self.started_ns = now_ns
        self.restart_at_ns = None

    def exited(self, code: int, now_ns: int) -> float | None:
        """The child exited with ``code``: the delay [s] before its restart, or None (not restarted)."""
        self.last_code = code
        if code in self.policy.no_restart_codes:
            self.gave_up = True
            return None
        if now_ns - self.started_ns >= self.policy.stable_s * NS:
            self.failures = 0
        delay = min(self.policy.max_s, self.policy.first_s * self.policy.factor ** self.failures)
        self.failures += 1
        self.restart_at_ns = now_ns + round(delay * NS)
        return delay

    def due(self, now_ns: int) -> bool:
        return self.restart_at_ns is not None and now_ns >= self.restart_at_ns


@dataclass
class Child:
    name: str
    args: list[str]
    proc: subprocess.Popen
    log_path: Path
    log_file: object
    env: dict[str, str] | None = None
    supervision: RestartState | None = None
    #: The current process's exit has been seen by :meth:`ProcessGroup.supervise`.
    seen_exit: bool = field(default=False, repr=False)

    def alive(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        """The exit code (negative: killed by that signal); None while it runs."""
        return self.proc.poll()

    @property
    def restarts(self) -> int:
        return self.supervision.restarts if self.supervision else 0

    @property
    def pid(self) -> int:
        return self.proc.pid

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

    def _spawn(self, args: list[str], env: dict[str, str] | None, log_file) -> subprocess.Popen:
        full_env = dict(self.env)
        full_env.update(env or {})
        # The child asks the kernel for a SIGTERM when we die (services/cli.py): no orphans, even if
        # this process is killed. The kernel means the thread that forks, so start children from a
        # thread that lives as long as they should (the owner's main thread).
        full_env["T2H_LAUNCHER_PID"] = str(os.getpid())
        # start_new_session: the terminal's Ctrl-C goes to the launcher only, which stops the children.
        return subprocess.Popen([sys.executable, "-m", "t2h", *args], env=full_env, stdout=log_file,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)

    def start(self, name: str, args: list[str], env: dict[str, str] | None = None,
              restart: RestartPolicy | None = None) -> Child:
        """Start ``t2h <args>`` as ``name`` (log: ``<log_dir>/<name>.log``); with ``restart`` it is
        supervised (see :meth:`supervise`)."""
        log_path = self.log_dir / f"{name}.log"
        log_file = open(log_path, "wb")
        proc = self._spawn(args, env, log_file)
        child = Child(name, args, proc, log_path, log_file, env,
                      RestartState(restart) if restart is not None else None)
        if child.supervision is not None:
            child.supervision.started(time.monotonic_ns())
        self.children.append(child)
        return child

    def supervise(self, now_ns: int | None = None) -> list[str]:
        """Restart the supervised children that exited, once their back-off has passed; call it
        from the owner's loop (a few times a second). Returns what happened, one line each."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        events: list[str] = []
        for c in self.children:
            st = c.supervision
            if st is None or st.gave_up:
                continue
            code = c.proc.poll()
            if code is None:
                continue
            if not c.seen_exit:
                c.seen_exit = True
                delay = st.exited(code, now_ns)
                if delay is None:
                    why = "finished by itself" if code == 0 else "bad configuration"
                    events.append(f"{c.name} exited with code {code} ({why}): not restarted")
                else:
                    events.append(f"{c.name} exited with code {code}; restarting in {delay:g} s")
            if st.due(now_ns):
                c.log_file.close()
                c.log_file = open(c.log_path, "ab")
                c.log_file.write(f"\n--- restarted by the launcher (restart {st.restarts + 1}, previous exit code "
                                 f"{code}) ---\n".encode())
                c.log_file.flush()
                c.proc = self._spawn(c.args, c.env, c.log_file)
                c.seen_exit = False
                st.restarts += 1
                st.started(now_ns)
                events.append(f"{c.name} restarted (restart {st.restarts}, pid {c.proc.pid})")
        return events

    def down(self) -> list[Child]:
        """Supervised children that exited and wait for their restart."""
        return [c for c in self.children if c.supervision is not None and not c.supervision.gave_up and not c.alive()]

    def dead(self) -> list[Child]:
        """Children that exited for good: unsupervised ones that exited, supervised ones given up on."""
        return [c for c in self.children if not c.alive() and (c.supervision is None or c.supervision.gave_up)]

    def get(self, name: str) -> Child | None:
        """The running-or-exited child started under ``name`` (None: none, or already stopped)."""
        return next((c for c in self.children if c.name == name), None)

    def stop(self, names: Iterable[str] | None = None, timeout_s: float = 8.0) -> dict[str, int]:
        """Stop the children called ``names`` (all of them: None) and forget them; their exit codes.

        SIGTERM to each (newest first), a shared wait of ``timeout_s``, then SIGKILL for the ones
        that hang. The other children keep running. A child that our SIGTERM ended by the signal's
        default action (code -15) had not yet set up its handler, which every service does before it
        opens anything: a clean stop, reported as 0."""
        wanted = None if names is None else set(names)
        mine = [c for c in self.children if wanted is None or c.name in wanted]
        termed: set[str] = set()
        for child in reversed(mine):
            if child.alive():
                child.proc.send_signal(signal.SIGTERM)
                termed.add(child.name)
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int] = {}
        for child in reversed(mine):
            try:
                child.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait(5)
            code = child.proc.returncode
            codes[child.name] = 0 if code == -signal.SIGTERM and child.name in termed else code
            child.log_file.close()
        self.children = [c for c in self.children if c not in mine]
        return codes
