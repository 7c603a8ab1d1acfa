"""Helpers shared by the tests (the one module they come from): free loopback ports, wait-until, child
processes stopped by PID, collectors, a test-side operator and the robot-state helpers."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from t2h.schemas import keys
from t2h.schemas.messages import (
    AutonomyState,
    CalibrationStatus,
    ControllerState,
    GraspTighten,
    HapticFeedback,
    Header,
    Health,
    ObjectState,
    RobotState,
)
from t2h.services.runtime.collect import Collector
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import free_port
from t2h.services.runtime.service import open_session

__all__ = ["Collector", "free_port"]  # re-exported: tests take them from here

ROOT = Path(__file__).resolve().parent.parent
T2H = [sys.executable, "-m", "t2h"]


def wait_until(pred: Callable[[], object], timeout: float = 10.0, interval: float = 0.02,
               what: str | Callable[[], str] = "condition"):
    """Poll ``pred`` until it returns something truthy; fail the test after ``timeout`` seconds.
    ``what`` may be a callable, evaluated at the failure (to say what was seen by then)."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what() if callable(what) else what}")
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


def sigstop(pid: int, timeout: float = 5.0) -> float:
    """SIGSTOP ``pid`` and wait until every one of its threads is stopped; the wall-clock time then
    (it runs no more code after it). kill() returns once the signal is queued: a thread running on
    another core may still run for a few ms, and a message it stamps meanwhile is not "before the stop"."""
    os.kill(pid, signal.SIGSTOP)

    def all_stopped() -> bool:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                stat = (task / "stat").read_text()
            except OSError:
                continue  # a thread that ended meanwhile
            if stat.rpartition(")")[2].split()[0] not in ("T", "t"):
                return False
        return True

    wait_until(all_stopped, timeout=timeout, interval=0.001, what=f"every thread of {pid} stopped")
    return time.time()


# ---- the command path, test side (commander, franky-sim and command-loop tests) ----------------------
ROBOT = "panda"
#: Tests that are not about the watchdog widen it so that a loaded machine (several test suites at
#: once on 2 cores) cannot trip it mid-test; the watchdog tests set the 100 ms default back.
LOADED_WATCHDOG_MS = 1000


class Operator:
    """Publishes one hand's ControllerState from a thread at ``rate_hz``; fields are set live."""

    def __init__(self, session, hand: str = "right", rate_hz: float = 100.0, robot: str = ROBOT):
        self.hand, self.rate_hz = hand, rate_hz
        self.pub = session.declare_publisher(keys.controller_state(robot, hand), **keys.CONTROL.publisher_kwargs())
        self.fields: dict = {}
        self.seq = 0
        self.sent = 0
        self.last_sent = 0.0  # time.monotonic() of the last sample
        self.max_gap_s = 0.0  # longest time between two samples (a loaded machine shows here)
        self.running = threading.Event()
        self.running.set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True, name=f"operator-{hand}")
        self._t.start()

    def set(self, **fields) -> None:
        with self._lock:
            self.fields.update(fields)

    def release_all(self) -> None:
        with self._lock:
            self.fields = {}

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.wait(period):
            if not self.running.is_set():
                continue
            with self._lock:
                f = dict(self.fields)
            msg = ControllerState(header=Header(seq=self.seq, stamp_ns=time.time_ns(), source="test_operator"),
                                  hand=self.hand, app="test", **f)
            self.pub.put(msg.encode())
            self.seq += 1
            self.sent += 1
            now = time.monotonic()
            if self.last_sent:
                self.max_gap_s = max(self.max_gap_s, now - self.last_sent)
            self.last_sent = now

    def pause(self) -> float:
        """Stop sending; returns the time of the last sample sent."""
        self.running.clear()
        time.sleep(2.0 / self.rate_hz)  # let a sample in flight finish
        return self.last_sent

    def resume(self) -> None:
        self.last_sent = 0.0
        self.running.set()

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.pub.undeclare()


def states(session, robot: str = ROBOT) -> Collector[RobotState]:
    return Collector(session, keys.robot_state(robot), RobotState)


def put(session, key: str, msg) -> None:
    session.put(key, msg.encode())


def header(seq: int = 0) -> Header:
    return Header(seq=seq, stamp_ns=time.time_ns(), source="test")


def settle(watch: Collector, secs: float = 0.3) -> RobotState:
    """Wait ``secs`` and return the newest state (after the wait)."""
    t = time.monotonic()
    time.sleep(secs)
    wait_until(lambda: watch.since(t), timeout=10, what="a fresh robot state")
    return watch.last()


def arm_deadman(op: Operator, watch: Collector, **twist) -> RobotState:
    """Released first (the mapping's arming rule), then A held with the given twist -> teleop."""
    op.set(button_a=False, linear_mps=(0.0, 0.0, 0.0), angular_radps=(0.0, 0.0, 0.0))
    wait_until(lambda: (s := watch.last()) is not None and s.last_command_age_ms is not None
               and s.last_command_age_ms < 100, timeout=15, what="commander sees the operator")
    time.sleep(0.1)
    op.set(button_a=True, **twist)
    return wait_until(lambda: (s := watch.last()) is not None and s.mode == "teleop" and s, timeout=10,
                      what="teleop mode")


def speed_of(samples: list[RobotState], attr: str, index: int | None = None) -> float:
    """Mean rate of change of a state field over the samples (by their header stamps)."""
    assert len(samples) >= 2, f"only {len(samples)} states in the window"
    a, b = samples[0], samples[-1]
    va, vb = getattr(a, attr), getattr(b, attr)
    if index is not None:
        va, vb = va[index], vb[index]
    dt = (b.header.stamp_ns - a.header.stamp_ns) / 1e9
    return (vb - va) / dt


# ---- the tactile path (sensor, haptics, autonomy tests) ------------------------------------------


def stamped_since(col: Collector, stamp_ns: int, span_ms: float = 0.0, timeout: float = 10.0,
                  what: str = "messages") -> list:
    """Wait until ``col`` holds a message stamped at least ``span_ms`` after ``stamp_ns`` (its
    publisher's clock has passed that time: the service has done its work up to then), and return
    every message stamped at or after ``stamp_ns``. A window measured on message stamps, not on a
    sleep of the test's own (which a loaded machine may spend without the service running)."""
    end_ns = stamp_ns + round(span_ms * 1e6)
    wait_until(lambda: any(m.header.stamp_ns >= end_ns for m in col.msgs()), timeout=timeout,
               what=f"{what} stamped {span_ms:g} ms on")
    return [m for m in col.msgs() if m.header.stamp_ns >= stamp_ns]


class FakeClock:
    """A monotonic time in integer ns that only the test moves (the pure logic's ``now_ns``)."""

    def __init__(self, start_ns: int = 1_000_000_000_000):
        self.t_ns = start_ns

    def __call__(self) -> int:
        return self.t_ns

    def advance_ms(self, ms: float) -> int:
        self.t_ns += round(ms * 1e6)
        return self.t_ns

    def advance_ns(self, ns: int) -> int:
        self.t_ns += ns
        return self.t_ns


# ---- the whole simulated loop as processes (fault matrix, soak: tests/test_faults.py, test_soak.py) ----
SPEED = 0.02  # [m/s] the LoopOperator moves the arm at this speed
MS = 1_000_000


def rss_kb(pid: int) -> int | None:
    """Resident memory of a process [kB] (Linux /proc), None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


class SimLoop:
    """Every service of ``t2h up --sim`` (the same argv: :func:`t2h.services.harness.up.plan`) as its own
    process on a loopback router, each one killable and restartable alone, logs in ``log_dir``."""

    def __init__(self, log_dir: Path, extra: dict[str, list[str]] | None = None):
        from t2h.services.harness import up

        self.zport, self.quest_port = free_port(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zport}"
        args = up.build_parser().parse_args(["--sim", "--router", self.endpoint, "--quest-host", "127.0.0.1",
                                             "--quest-port", str(self.quest_port), "--console-port", "0",
                                             "--webxr-port", "0"])
        self.argv = dict(up.plan(args, self.endpoint))
        for name, sets in (extra or {}).items():
            self.argv[name] = self.argv[name] + sets
        self.log_dir = log_dir
        self.procs: dict[str, Proc] = {}
        self.starts: dict[str, int] = {}

    @property
    def names(self) -> list[str]:
        return list(self.argv)

    def start(self, name: str) -> Proc:
        n = self.starts[name] = self.starts.get(name, 0) + 1
        env = {"T2H_ZENOH__CONNECT": f'["{self.endpoint}"]'}  # as `t2h up` gives its children
        p = self.procs[name] = Proc(self.argv[name], env=env, log_path=self.log_dir / f"{name}-{n}.log")
        return p

    def start_all(self) -> None:
        for name in self.argv:
            self.start(name)

    def kill(self, name: str) -> int:
        """SIGKILL (no goodbye), reaped; returns the wall-clock ns just before the signal."""
        p = self.procs[name]
        t = time.time_ns()
        p.p.send_signal(signal.SIGKILL)
        p.p.wait(10)
        p.stop()
        return t

    def dead(self) -> list[str]:
        return [n for n, p in self.procs.items() if not p.alive()]

    def rss_kb(self) -> dict[str, int | None]:
        return {n: rss_kb(p.pid) for n, p in self.procs.items()}

    def output(self, name: str) -> str:
        return self.procs[name].output()

    def stop_all(self) -> dict[str, int]:
        codes = {}
        for name in reversed(list(self.procs)):  # the router last
            codes[name] = self.procs[name].stop()
        return codes


class LoopWatch:
    """The test's eyes on the bus (one client session of the router)."""

    def __init__(self, endpoint: str):
        self.session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        s = self.session
        self.ctl = Collector(s, keys.controller_state(ROBOT, "right"), ControllerState, keep=20000)
        self.robot = Collector(s, keys.robot_state(ROBOT), RobotState, keep=20000)
        self.obj = Collector(s, keys.sim_object(ROBOT), ObjectState, keep=2000)
        self.autonomy = Collector(s, keys.autonomy_state(ROBOT), AutonomyState, keep=5000)
        self.feedback = Collector(s, keys.haptic_feedback(ROBOT), HapticFeedback, keep=20000)
        self.cal = Collector(s, keys.calibration_status(ROBOT), CalibrationStatus, keep=2000)
        self.tighten = Collector(s, keys.grasp_tighten(ROBOT), GraspTighten, keep=2000)
        self.health = Collector(s, keys.health_all(ROBOT), Health, keep=5000)

    def close(self) -> None:
        for c in (self.ctl, self.robot, self.obj, self.autonomy, self.feedback, self.cal, self.tighten, self.health):
            c.close()
        self.session.close()


def loop_running(w: "LoopWatch", op: "LoopOperator", loop: SimLoop, since_ns: int) -> bool:
    """The loop runs: grasped and moving under teleop, vibration felt at the app, autonomy active, all
    judged on messages stamped after ``since_ns`` (and on the app's receive stamps)."""
    now_ns = time.time_ns()
    r = w.robot.last()
    if r is None or r.header.stamp_ns < max(since_ns, now_ns - 500 * MS):
        return False
    if not (r.grasped and r.mode == "teleop" and max(abs(v) for v in r.linear_mps) > 0.8 * SPEED):
        return False
    felt = [h for h in op.app.haptics("right")[-200:] if h.kernel_ns and h.kernel_ns >= max(since_ns, now_ns - 10**9)]
    if not felt or max(h.amplitude for h in felt) < 0.2:
        return False
    a = w.autonomy.last()
    if a is None or a.header.stamp_ns < max(since_ns, now_ns - 500 * MS) or not a.enabled \
            or a.state not in ("referencing", "monitoring"):
        return False
    return not loop.dead()


class LoopOperator:
    """The operator, test side, for :class:`SimLoop`: one Quest app (``tests.quest_client``) through the bridge.

    From a thread at 20 Hz, as a person would: holds the grasp (index trigger) and the deadman (A), moves
    the arm back and forth along y at ``speed_mps`` within ``span_m`` of the object's start; after a
    watchdog stop (the commander then wants every held control released) releases and presses again;
    reconnects when the bridge goes away (the app retries every second). :meth:`regrasp` opens, goes back
    to the object (its ``ObjectState`` position) and closes again: after a new world or a new commander.
    """

    def __init__(self, port: int, robot: Collector, obj: Collector, speed_mps: float = 0.02, span_m: float = 0.015,
                 center_y_m: float = -0.2):
        from .quest_client import QuestClient

        self.port, self.robot, self.obj = port, robot, obj
        self.speed, self.span, self.center_y = speed_mps, span_m, center_y_m
        self.app = wait_until(lambda: _try_connect(QuestClient, port), 60, interval=0.2, what="the bridge's port")
        self.app.start_stream(72.0)
        self.phase = "hold"  # hold | open | close
        self.sign = 1.0
        self.rearms = 0
        self.disconnects = 0
        self.reconnects = 0
        self._not_driving_since: float | None = None
        self._last_rearm = 0.0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="loop-operator", daemon=True)
        time.sleep(0.5)  # everything released first: the mapping arms on a release
        self._t.start()

    # app frame -> robot frame (the authors' map): robot y = -app z
    def _twist_y(self, vy: float) -> None:
        self.app.set_twist("right", (0.0, 0.0, -vy), (0.0, 0.0, 0.0))

    def _run(self) -> None:
        connected = True
        while not self._stop.wait(0.05):
            if connected and self.app.closed:
                connected = False
                self.disconnects += 1
            if not connected:  # the app retries about every second, as the real one does
                try:
                    self.app.close()
                    self.app.connect()
                    self.app.start_stream(72.0)
                    connected = True
                    self.reconnects += 1
                except (OSError, EOFError, AssertionError):
                    time.sleep(0.5)
                    continue
            try:
                self._step()
            except OSError:
                pass

    def _step(self) -> None:
        st = self.robot.last()
        if st is None:
            return
        now = time.monotonic()
        y = st.position_m[1]
        if self.phase == "hold":
            if y > self.center_y + self.span:
                self.sign = -1.0
            elif y < self.center_y - self.span:
                self.sign = 1.0
            self._twist_y(self.sign * self.speed)
            self._press(index=1.0, grip=0.0)
        elif self.phase == "open":
            o = self.obj.last()
            target = o.position_m[1] if o is not None else self.center_y
            err = target - y
            # above the mapping's 5 mm/s deadband, or it would not move at all
            vy = 0.0 if abs(err) < 0.003 else (1.0 if err > 0 else -1.0) * max(0.008, min(self.speed, 2.0 * abs(err)))
            self._twist_y(vy)
            self._press(index=0.0, grip=1.0)
            if st.gripper_width_m > 0.065 and abs(err) < 0.003:
                self.phase = "close"
        elif self.phase == "close":
            self._twist_y(0.0)
            self._press(index=1.0, grip=0.0)
            if st.grasped:
                self.center_y = y
                self.phase = "hold"
        # a watchdog stop (or a new commander) disarms every held control: release, then press again
        driving = st.mode == "teleop" and now - self.robot.items[-1][0] < 0.5
        if driving:
            self._not_driving_since = None
        elif self._not_driving_since is None:
            self._not_driving_since = now
        elif now - self._not_driving_since > 0.3 and now - self._last_rearm > 1.0:
            self._last_rearm = now
            self.rearms += 1
            self.app.set_inputs("right", lower=False, index=0.0, middle=0.0)
            time.sleep(0.15)

    def _press(self, index: float, grip: float) -> None:
        self.app.set_inputs("right", lower=True, index=index, middle=grip)

    def regrasp(self) -> None:
        """Open, go back to the object, close (the thread does it; returns at once)."""
        self.phase = "open"

    def close(self) -> None:
        self._stop.set()
        self._t.join(5)
        self.app.close()


def _try_connect(cls, port: int):
    try:
        return cls("127.0.0.1", port, hands=("right",)).connect()
    except (OSError, EOFError):
        return None


# ---- harness and world tests: windows on message stamps, the commander's view of the operator ----------
def stamped_window(watch: Collector, since_ns: int, span_s: float) -> list | None:
    """The messages stamped at or after ``since_ns`` once they cover ``span_s`` seconds of their own
    stamps (None before): a window measured on the publisher's clock, not on a sleep of the test's."""
    msgs = [m for m in watch.msgs() if m.header.stamp_ns >= since_ns]
    if msgs and msgs[-1].header.stamp_ns - msgs[0].header.stamp_ns >= span_s * 1e9:
        return msgs
    return None


def wait_stamped(watch: Collector, span_s: float, since_ns: int | None = None, timeout: float = 10.0,
                 what: str = "a window of messages") -> list:
    """Wait until ``watch`` holds ``span_s`` seconds of messages (by stamp) from ``since_ns`` (default:
    now, on the wall clock: the stamps of a speed-1 service)."""
    t0 = time.time_ns() if since_ns is None else since_ns
    return wait_until(lambda: stamped_window(watch, t0, span_s), timeout=timeout, what=what)


def commander_has_stream(robot: Collector[RobotState], timeout: float = 15.0, max_age_ms: float = 500.0) -> RobotState:
    """Wait until the commander's robot state shows it receives the operator's controller stream now.

    A button the commander first sees held does nothing until it has been seen released (and B is
    edge-triggered): a press sent before the commander has the stream can be lost. While the test's
    operator sends nothing pressed, a reported command age means a release has been seen. The age
    must be recent (``max_age_ms``): a commander that had another operator's stream before (an
    earlier test on a shared stack) reports the age of that stream's last sample."""
    return wait_until(lambda: (s := robot.last()) is not None and s.last_command_age_ms is not None
                      and s.last_command_age_ms < max_age_ms and s,
                      timeout=timeout, what="the commander receiving the operator's stream")


# ---- browser tests (the console): Debian's Chromium driven by Playwright --------------------------------
CHROMIUM = "/usr/bin/chromium"
#: no GPU, no sandbox (root in CI), nothing fetched from the network by the browser itself
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def chromium(playwright, user_data_dir: Path, width: int = 1400, height: int = 1000):
    """A headless Chromium context with a fresh profile in ``user_data_dir`` (Playwright's own browser
    download is not used: it cannot be fetched here; ``make test`` installs Debian's ``chromium``)."""
    if not Path(CHROMIUM).exists():
        raise AssertionError(f"{CHROMIUM} is missing: apt-get install chromium (make test installs it)")
    return playwright.chromium.launch_persistent_context(
        str(user_data_dir), executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS,
        viewport={"width": width, "height": height})


class SimStack:
    """The simulated loop as processes on free loopback ports: router, simulated DIGITs, haptics
    (calibrating on start), kinematic commander and world with the plum between open fingers, then
    ``extra`` services (name -> ``t2h`` arguments, in start order). Each stopped by its own PID."""

    def __init__(self, tmp: Path, extra: dict[str, list[str]]):
        import json

        from t2h.services.sim import objects
        from t2h.services.sim.scene import make_scene

        self.tmp = tmp
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.env = {"T2H_ZENOH__CONNECT": json.dumps([self.endpoint])}
        start = make_scene("grasp").gripper_start(objects.get("plum"))
        self.start_width_m = start.width_m
        self.args = {
            "router": ["router", "--set", f'router.listen=["{self.endpoint}"]'],
            "sensor": ["sensor", "--set", "sensor.default.driver=sim"],
            "haptics": ["haptics", "--set", "haptics.calibrate_on_start=true"],
            "commander": ["commander", "--set", "commander.backend=kinematic",
                          "--set", f"commander.safety.watchdog_timeout_ms={LOADED_WATCHDOG_MS}",
                          "--set", f"commander.kinematic.start_position_m={json.dumps(list(start.position_m))}",
                          "--set", f"commander.kinematic.start_orientation_xyzw={json.dumps(list(start.orientation_xyzw))}",
                          "--set", f"commander.kinematic.gripper_start_width_m={start.width_m:.4f}"],
            "world": ["world", "--set", 'world.object="plum"', "--set", 'world.scene="grasp"'],
            **extra,
        }
        self.procs: dict[str, Proc] = {}
        try:
            for name in self.args:
                self.start(name)
            self.session = open_session(ZenohConfig(mode="client", connect=[self.endpoint]))
        except BaseException:
            self._stop_procs()
            raise

    def start(self, name: str) -> Proc:
        self.procs[name] = Proc(self.args[name], env=self.env, log_path=self.tmp / f"{name}.log")
        return self.procs[name]

    def _stop_procs(self) -> None:
        for name in reversed(list(self.procs)):
            self.procs[name].stop()

    def close(self) -> None:
        self.session.close()
        self._stop_procs()

