"""What the benchmarks share: child processes (started here, stopped by PID), CPU and memory read
from /proc, the machine and its load, latency statistics, the services' health.

Every figure a benchmark reports is measured in the same run as the baseline it is compared with,
and every result carries the load average at the time: this is a shared machine.
"""
from __future__ import annotations

import os
import platform
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CLK_TCK = os.sysconf("SC_CLK_TCK")


# ---- the machine ----------------------------------------------------------------------------------
def loadavg() -> list[float]:
    """The 1, 5 and 15 minute load averages."""
    return [round(x, 2) for x in os.getloadavg()]


def machine() -> dict:
    """Where the figures come from: CPU, cores, memory, software versions, load."""
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gb = round(int(line.split()[1]) / 1024 / 1024, 1)
    except OSError:
        pass
    versions = {}
    for mod in ("zenoh", "cv2", "numpy", "msgpack", "pydantic"):
        try:
            m = __import__(mod)
            versions[mod] = getattr(m, "__version__", "?")
        except ImportError:
            pass
    return {"cpu": model, "cores": os.cpu_count(), "memory_gb": mem_gb, "kernel": platform.release(),
            "python": platform.python_version(), "versions": versions, "loadavg": loadavg()}


# ---- /proc ----------------------------------------------------------------------------------------
def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process so far [s], None if it is gone."""
    try:
        data = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    f = data[data.rindex(")") + 2:].split()
    return (int(f[11]) + int(f[12])) / CLK_TCK


def _status_kb(pid: int, field_name: str) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return None


def rss_mb(pid: int) -> float | None:
    """Resident memory now [MB]."""
    kb = _status_kb(pid, "VmRSS")
    return None if kb is None else round(kb / 1024, 1)


def private_mb(pid: int) -> float | None:
    """Private (anonymous) resident memory [MB]: what the process itself allocated (RssAnon)."""
    kb = _status_kb(pid, "RssAnon")
    return None if kb is None else round(kb / 1024, 1)


def shared_mb(pid: int) -> float | None:
    """Resident shared memory [MB] (RssShmem): Zenoh's shared-memory pools of the processes that send
    to this one, mapped here; bounded by those pools' sizes, given back when they go."""
    kb = _status_kb(pid, "RssShmem")
    return None if kb is None else round(kb / 1024, 1)


def peak_rss_mb(pid: int) -> float | None:
    """The highest resident memory the process has had [MB] (VmHWM)."""
    kb = _status_kb(pid, "VmHWM")
    return None if kb is None else round(kb / 1024, 1)


def children(pid: int) -> list[int]:
    """The direct children of a process."""
    out: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                out += [int(x) for x in (task / "children").read_text().split()]
            except OSError:
                pass
    except OSError:
        pass
    return out


def cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")[:-1]
    except OSError:
        return []


class Usage:
    """CPU share and memory of named processes over a window: :meth:`start`, then :meth:`stop`."""

    def __init__(self, pids: dict[str, int]):
        self.pids = dict(pids)
        self._t0 = 0.0
        self._c0: dict[str, float | None] = {}

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._c0 = {n: cpu_seconds(p) for n, p in self.pids.items()}

    def stop(self) -> dict[str, dict]:
        """Per process: ``cpu_pct`` (of one core), ``cpu_s`` over the window, ``rss_mb`` now."""
        wall = time.monotonic() - self._t0
        out = {}
        for n, p in self.pids.items():
            c1, c0 = cpu_seconds(p), self._c0.get(n)
            cpu = None if c1 is None or c0 is None else c1 - c0
            out[n] = {"cpu_s": None if cpu is None else round(cpu, 3),
                      "cpu_pct": None if cpu is None else round(100 * cpu / wall, 1), "rss_mb": rss_mb(p)}
        return out


# ---- statistics -----------------------------------------------------------------------------------
def stats(samples: list[float] | np.ndarray) -> dict:
    """n, p50, p90, p99, max and mean of latency samples [ms]; empty dict without samples."""
    a = np.asarray(samples, dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": round(float(np.percentile(a, 50)), 3), "p90": round(float(np.percentile(a, 90)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3),
            "mean": round(float(a.mean()), 3)}


def ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else round(a / b, 2)


# ---- child processes ------------------------------------------------------------------------------
@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    log: object = field(repr=False)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def pause(self) -> None:
        """SIGSTOP: the process keeps its sessions but does nothing (alternating rounds)."""
        if self.alive():
            os.kill(self.pid, signal.SIGSTOP)

    def resume(self) -> None:
        if self.alive():
            os.kill(self.pid, signal.SIGCONT)

    def tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


class Procs:
    """Child processes of one benchmark; :meth:`stop` ends each one it started, by PID, newest first."""

    def __init__(self, log_dir: str | Path, env: dict[str, str] | None = None):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ)
        self.env.update(env or {})
        self.children: list[Child] = []

    def _start(self, name: str, argv: list[str], env: dict[str, str] | None) -> Child:
        path = self.log_dir / f"{name}.log"
        log = open(path, "wb")
        full = dict(self.env)
        full.update(env or {})
        proc = subprocess.Popen(argv, env=full, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        child = Child(name, proc, path, log)
        self.children.append(child)
        return child

    def t2h(self, name: str, args: list[str], env: dict[str, str] | None = None) -> Child:
        """``t2h <args>`` as a child."""
        return self._start(name, [sys.executable, "-m", "t2h", *args], env)

    def module(self, name: str, module: str, args: list[str], env: dict[str, str] | None = None) -> Child:
        """``python -m <module> <args>`` as a child (the bare-transport processes)."""
        return self._start(name, [sys.executable, "-m", module, *args], env)

    def dead(self) -> list[Child]:
        return [c for c in self.children if not c.alive()]

    def check(self) -> None:
        dead = self.dead()
        if dead:
            raise RuntimeError("; ".join(f"{c.name} exited ({c.proc.returncode}):\n{c.tail()}" for c in dead))

    def stop(self, timeout_s: float = 8.0) -> None:
        for c in reversed(self.children):
            if c.alive():
                c.resume()  # a paused child cannot act on SIGTERM
                c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for c in reversed(self.children):
            try:
                c.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait(5)
            c.log.close()
        self.children.clear()

    def __enter__(self) -> "Procs":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def wait_for(pred, timeout_s: float, what: str, procs: Procs | None = None, interval_s: float = 0.05):
    """Poll ``pred`` until truthy; RuntimeError after ``timeout_s`` (or when a child died)."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if procs is not None:
            procs.check()
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(interval_s)


# ---- the services' health -------------------------------------------------------------------------
class HealthWatch:
    """The newest Health of every service instance on a robot, with its arrival (``time.monotonic()``)."""

    def __init__(self, session, robot: str = "panda"):
        from t2h.schemas import keys
        from t2h.schemas.messages import Health
        from t2h.services.runtime.collect import Collector

        self.latest: dict[str, tuple[float, object]] = {}
        self._lock = threading.Lock()
        self._col = Collector(session, keys.health_all(robot), Health, keep=1, on_message=self._on)

    def _on(self, msg, t: float) -> None:
        with self._lock:
            self.latest[msg.instance] = (t, msg)

    def get(self, instance: str):
        with self._lock:
            item = self.latest.get(instance)
        return None if item is None else item[1]

    def after(self, instance: str, t: float, timeout_s: float = 5.0):
        """The first health of ``instance`` that arrived after ``t`` (waits for it)."""
        def newer():
            with self._lock:
                item = self.latest.get(instance)
            return item[1] if item is not None and item[0] > t else None
        return wait_for(newer, timeout_s, f"health of {instance}")

    def close(self) -> None:
        self._col.close()
