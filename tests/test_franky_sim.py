"""The ``franky`` backend for real: franky-control against franky-sim (MuJoCo, the real libfranka protocol).

franky-sim listens on the fixed libfranka ports (1337 robot, 1338 gripper) of one loopback address; the
address is configurable (``--hostname``), so each test module picks its own 127.x.y.z and checks first
that both ports are free there (a busy port fails the test with a clear message instead of talking to
somebody else's simulator). The simulator is a child process stopped by its PID.

Numbers measured here are printed (``pytest -s`` shows them): arm speed against the commanded speed,
stop latency after the deadman release, after the operator stream stops, and after the commander
stops issuing motions altogether.
"""
from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import OperatorCommand
from t2h.services.command.commander.backends.franky import FrankyBackend, FrankyConfig
from t2h.services.command.commander.service import CommanderService, CommanderSettings

from .util import LOADED_WATCHDOG_MS, ROOT, Collector, Operator, Proc, arm_deadman, settle, states, wait_until

pytestmark = [pytest.mark.franky, pytest.mark.integration, pytest.mark.timeout(180)]
ROBOT = "panda"
LIBFRANKA_PORTS = (1337, 1338)  # robot, gripper: fixed by the protocol


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _pick_address() -> str:
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    return f"127.{rng.randint(100, 250)}.{rng.randint(1, 250)}.{rng.randint(1, 250)}"


class FrankySim:
    """``franky-sim -s mujoco --hostname <addr>`` as a child process."""

    def __init__(self, host: str, log_path: Path):
        busy = [p for p in LIBFRANKA_PORTS if not _port_free(host, p)]
        if busy:
            pytest.fail(f"libfranka port(s) {busy} on {host} are already in use: another franky-sim or robot "
                        "server is bound there; stop it (or rerun: the address is picked at random)")
        self.host = host
        self.log_path = log_path
        self._log = open(log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.setdefault("MUJOCO_GL", "egl")  # headless; franky-sim does not render without --render anyway
        self.t0 = time.monotonic()
        self.p = subprocess.Popen([sys.executable, "-m", "franky_sim.run_server", "-s", "mujoco", "--hostname", host],
                                  cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT)
        try:
            wait_until(lambda: self.p.poll() is not None or f"using '{host}'" in self.output(), timeout=60,
                       interval=0.1, what="franky-sim to listen")
            if self.p.poll() is not None:
                pytest.fail(f"franky-sim exited with {self.p.returncode}:\n{self.output()}")
        except BaseException:
            self.stop()
            raise
        self.startup_s = time.monotonic() - self.t0

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)  # its own clean shutdown (KeyboardInterrupt)
            try:
                self.p.wait(10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._log.close()
        return self.p.returncode


@pytest.fixture(scope="module")
def franky_sim(tmp_path_factory):
    sim = FrankySim(_pick_address(), tmp_path_factory.mktemp("franky_sim") / "franky-sim.log")
    print(f"\nfranky-sim on {sim.host} ready after {sim.startup_s:.1f} s")
    yield sim
    alive = sim.p.poll() is None
    sim.stop()
    assert alive, f"franky-sim died during the tests:\n{sim.output()}"


@pytest.fixture
def franky_factory(franky_sim, make_settings):
    started = []

    def _make(watchdog_ms: float = LOADED_WATCHDOG_MS) -> CommanderService:
        # A wide watchdog by default: on a loaded machine a 100 ms gap in the in-process operator stream must
        # not stop a measurement (the watchdog test uses the 100 ms default).
        svc = CommanderService(make_settings(CommanderSettings, "commander.backend=franky",
                                             f"commander.franky.host={franky_sim.host}",
                                             f"commander.safety.watchdog_timeout_ms={watchdog_ms}",
                                             # lighter than the defaults (200 Hz control, 500 Hz state reads): the
                                             # test process shares 2 cores with franky-sim and everybody else
                                             "commander.control_rate_hz=100", "commander.franky.state_poll_hz=200")).start()
        started.append(svc)
        return svc

    yield _make
    for svc in started:
        svc.stop()
    assert franky_sim.p.poll() is None, franky_sim.output()


@pytest.fixture
def franky_commander(franky_factory):
    return franky_factory()


@pytest.fixture
def op(zsession):
    o = Operator(zsession, rate_hz=50.0)
    yield o
    o.close()


@pytest.fixture
def watch(zsession):
    w = states(zsession)
    yield w
    w.close()


def _held_width(worker, stops_before: int, tol_m: float = 1e-4) -> tuple[float, float]:
    """After a stop: wait until the hand acknowledged it and the width is at rest on the hand's own clock
    (the simulator may run far slower than real time), then return (width at rest, width 0.5 s of hand
    time later)."""
    wait_until(lambda: worker.stops > stops_before, timeout=30, what="the hand to acknowledge the stop")

    def sample_after(dt_s: float):
        t0 = worker.snapshot.time_s
        wait_until(lambda: worker.snapshot.time_s >= t0 + dt_s, timeout=60, interval=0.01,
                   what=f"{dt_s} s of hand time")
        return worker.snapshot.width_m

    prev = [sample_after(0.05)]

    def rested():
        w = sample_after(0.1)
        ok = abs(w - prev[0]) < tol_m
        prev[0] = w
        return ok

    wait_until(rested, timeout=90, interval=0.0, what="the fingers to come to rest")
    return prev[0], sample_after(0.5)


class Trace:
    """Polls a BackendState source every few ms and keeps each new robot-clock sample.

    franky-sim runs its 1 kHz loop in Python and falls behind real time on a loaded machine (measured
    here: down to 1/18 of real time with 25 runnable processes on 2 cores). Speeds and stop latencies
    are therefore measured on the robot's own clock (libfranka state time), waits have wall timeouts.
    """

    def __init__(self, get):
        self.get = get
        self.items: list[tuple[float, object]] = []  # (wall monotonic, BackendState)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        last_t = None
        while not self._stop.wait(0.008):
            try:
                st = self.get()
            except Exception:
                continue
            if st is not None and st.time_s is not None and st.time_s != last_t:
                last_t = st.time_s
                self.items.append((time.monotonic(), st))

    def now(self) -> float:
        wait_until(lambda: self.items, timeout=30, what="robot state samples")
        return self.items[-1][1].time_s

    def wait_robot(self, dt_s: float, timeout: float = 90.0) -> float:
        """Wait until the robot clock has advanced ``dt_s``; returns the robot time then."""
        t0 = self.now()
        wait_until(lambda: self.items[-1][1].time_s >= t0 + dt_s, timeout=timeout, interval=0.01,
                   what=f"{dt_s} s of robot time")
        return self.items[-1][1].time_s

    def between(self, t0: float, t1: float) -> list:
        return [st for _, st in list(self.items) if t0 <= st.time_s <= t1]

    def at_wall(self, wall: float) -> float:
        """Robot time of the first sample at or after a wall time."""
        for w, st in list(self.items):
            if w >= wall:
                return st.time_s
        return self.items[-1][1].time_s

    def close(self):
        self._stop.set()
        self._t.join(2)


def _velocity(samples: list, i: int) -> float:
    a, b = samples[0], samples[-1]
    return (b.position_m[i] - a.position_m[i]) / (b.time_s - a.time_s)


def _rest_after(samples: list, t_from: float, tol_m: float = 3e-4) -> tuple[float | None, float]:
    """(robot seconds from ``t_from`` until the position stays within ``tol_m`` of its final value,
    distance travelled from ``t_from`` to the end)."""
    samples = [s for s in samples if s.time_s >= t_from]
    final = samples[-1].position_m
    t_rest = None
    for s in samples:
        if max(abs(a - b) for a, b in zip(s.position_m, final)) > tol_m:
            t_rest = None
        elif t_rest is None:
            t_rest = s.time_s
    travel = max(abs(a - b) for a, b in zip(final, samples[0].position_m))
    return (None if t_rest is None else t_rest - t_from), travel


@pytest.fixture
def trace(franky_commander):
    tr = Trace(lambda: franky_commander.measured)
    yield tr
    tr.close()


def test_arm_moves_as_commanded_and_stops_on_release(franky_commander, trace, op, watch, zsession):
    cmds = Collector(zsession, keys.robot_command(ROBOT), OperatorCommand)
    try:
        s0 = arm_deadman(op, watch, linear_mps=(0.03, -0.02, 0.0))
        assert s0.backend == "franky"
        t_a = trace.wait_robot(0.3)  # accelerated
        wall_a = time.monotonic()
        t_b = trace.wait_robot(0.5)
        wall_b = time.monotonic()
        moving = trace.between(t_a, t_b)
        vx, vy, vz = (_velocity(moving, i) for i in range(3))
        rtf = (t_b - t_a) / (wall_b - wall_a)
        print(f"\nfranky-sim arm: commanded (0.030, -0.020, 0) m/s, measured ({vx:.4f}, {vy:.4f}, {vz:.4f}) m/s "
              f"on the robot clock (sim ran at {rtf:.2f} x real time)")
        assert 0.018 < vx < 0.0345 and -0.023 < vy < -0.012 and abs(vz) < 0.004, (
            vx, vy, vz, f"operator max gap {op.max_gap_s:.3f} s", franky_commander.health_message().counters)
        assert watch.last().mode == "teleop"
        applied = [c for c in cmds.since(wall_a) if c.deadman]
        assert applied and all(c.linear_mps == pytest.approx((0.03, -0.02, 0.0)) for c in applied)

        wall_rel = time.monotonic()
        op.set(button_a=False)
        wait_until(lambda: watch.last().mode == "idle", timeout=10, what="idle after the release")
        t_rel = trace.at_wall(wall_rel)
        trace.wait_robot(0.8)
        latency, travel = _rest_after(trace.between(t_rel, 1e18), t_rel)
        print(f"franky-sim arm: at rest {latency:.3f} s (robot clock) after the deadman release, "
              f"{travel * 1000:.1f} mm further")
        assert latency is not None and latency < 0.5, latency
        assert travel < 0.036 * 0.5, travel
    finally:
        cmds.close()


def test_arm_stops_when_operator_commands_stop(franky_commander, trace, op, watch):
    """The operator stream stops (the bridge or the network died): the watchdog zeroes the twist and the
    arm comes to rest. (The watchdog is widened for in-process runs on a loaded machine; its 100 ms default
    is tested with the kinematic backend and through the bridge.)"""
    s0 = arm_deadman(op, watch, linear_mps=(0.0, 0.0, -0.03))
    trace.wait_robot(0.4)
    # the published states lag the backend the trace reads in-process: judged on them
    wait_until(lambda: (s := watch.last()).mode == "teleop" and s.position_m[2] < s0.position_m[2] - 0.005,
               timeout=30, what="the published state moving down")
    wall_last = op.pause()
    hit = wait_until(lambda: watch.first_since(wall_last, lambda s: s.mode == "watchdog"), timeout=30,
                     what="watchdog")
    t_trip = trace.at_wall(hit[0])
    trace.wait_robot(0.8)
    latency, travel = _rest_after(trace.between(t_trip, 1e18), t_trip)
    print(f"\nfranky-sim arm: watchdog {hit[0] - wall_last:.3f} s (wall) after the last operator sample "
          f"(timeout {LOADED_WATCHDOG_MS} ms), arm at rest {latency:.3f} s (robot clock) later, "
          f"{travel * 1000:.1f} mm further")
    assert latency is not None and latency < 0.4, latency
    s = watch.last()
    assert s.mode == "watchdog" and s.linear_mps == pytest.approx((0.0, 0.0, 0.0), abs=1e-3)


def test_motion_runs_out_by_itself_when_the_commander_stops_issuing(franky_sim):
    """No commander at all: the backend issues motions for a while, then nothing more (a hung or dead
    process). The last short-duration motion must end and the arm must rest by itself."""
    b = FrankyBackend(FrankyConfig(host=franky_sim.host, gripper=False, motion_duration_ms=100))
    b.connect()
    tr = Trace(b.read)
    try:
        b.command_twist((0.0, 0.03, 0.0), (0.0, 0.0, 0.0))
        t0 = tr.now()
        deadline = time.monotonic() + 60
        while tr.items[-1][1].time_s < t0 + 0.5 and time.monotonic() < deadline and not b._error:
            b.step(0.005)  # issue motions for 0.5 s of robot time
            time.sleep(0.005)
        assert b.motions > 10 and b.motion_errors == 0, (b.motions, b._error)
        assert tr.items[-1][1].time_s >= t0 + 0.5, "the simulator made no progress for 60 s"
        t_last = tr.now()  # never step again from here
        tr.wait_robot(0.8)
        latency, travel = _rest_after(tr.between(t_last, 1e18), t_last)
        print(f"\nfranky-sim arm: with no further motions, at rest after {latency:.3f} s (robot clock), "
              f"{travel * 1000:.1f} mm further (motion duration 100 ms at 0.03 m/s)")
        assert latency is not None and latency < 0.35, latency
        assert travel < 0.03 * 0.35, travel
    finally:
        tr.close()
        b.close()


def thread_policies(pid: int) -> dict[int, int]:
    """tid -> scheduling policy of every thread of ``pid`` (os.SCHED_OTHER, os.SCHED_FIFO, ...)."""
    out = {}
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(t)] = os.sched_getscheduler(int(t))
        except OSError:
            pass  # ended meanwhile
    return out


def test_commander_process_with_franky_backend_stops_on_sigterm(franky_sim, router, zsession, tmp_path):
    env = {"T2H_ZENOH__CONNECT": f'["{router}"]'}
    proc = Proc(["commander", "--set", "commander.backend=franky", "--set", f"commander.franky.host={franky_sim.host}",
                 "--set", f"commander.safety.watchdog_timeout_ms={LOADED_WATCHDOG_MS}"],
                env=env, log_path=tmp_path / "commander.log")
    watch = states(zsession)
    op = Operator(zsession)
    try:
        wait_until(lambda: watch.last() is not None, timeout=60, what="first state from the process")
        assert watch.last().backend == "franky"
        s0 = arm_deadman(op, watch, linear_mps=(-0.03, 0.0, 0.0))
        wait_until(lambda: watch.last().position_m[0] < s0.position_m[0] - 0.005, timeout=60, what="moving")
        # realtime = ignore (the default): no thread of the commander runs at a real-time policy
        # (libfranka's Robot() raises its calling thread to SCHED_FIFO 99 when it may, as root here)
        assert thread_policies(proc.pid) and set(thread_policies(proc.pid).values()) == {os.SCHED_OTHER}, \
            thread_policies(proc.pid)
        rc = proc.stop(signal.SIGTERM, timeout=20)
    finally:
        op.close()
        if proc.alive():
            proc.stop(signal.SIGKILL)
    assert rc == 0, proc.output()
    # its last publication (may still be on its way through the router when the process has exited)
    wait_until(lambda: watch.last().mode == "stopped", timeout=5, what=lambda: f"the final stopped state (last {watch.last()})")
    watch.close()
    last = watch.last()
    assert last.mode == "stopped", last
    assert max(abs(v) for v in last.linear_mps) < 0.005, last.linear_mps
    assert franky_sim.p.poll() is None, franky_sim.output()


def test_gripper_closes_stops_opens_stops(franky_commander, op, watch, zsession):
    cmds = Collector(zsession, keys.robot_command(ROBOT), OperatorCommand)
    try:
        arm_deadman(op, watch)
        op.set(button_a=False)
        w0 = settle(watch, 0.3).gripper_width_m
        assert 0.02 < w0 <= 0.08, w0
        op.set(index_trigger=1.0)
        wait_until(lambda: watch.last().gripper_width_m < w0 - 0.0015, timeout=30, what="closing")
        assert cmds.last().gripper == "close" and cmds.last().gripper_speed_mps == pytest.approx(0.005)
        worker = franky_commander.backend.gripper
        w_rel = worker.snapshot.width_m
        n_stops = worker.stops
        op.set(index_trigger=0.0)
        wait_until(lambda: cmds.last().gripper == "stop", timeout=5, what="stop applied")
        a, b = _held_width(worker, n_stops)
        print(f"\nfranky-sim hand: closed {w0 * 1000:.1f} -> {w_rel * 1000:.1f} mm at the release, came to rest at "
              f"{a * 1000:.1f} mm and held ({(b - a) * 1000:+.2f} mm over 0.5 s of hand time)")
        # franky-sim's hand does not always stop where the stop found it (seen: acknowledged at 36.6 mm, at
        # rest at 6.3 mm). Reproduced with plain franky calls and no T2H code: with an arm client connected,
        # a move sent just before a stop still runs to its target after the acknowledged stop. What must hold
        # here is that the fingers come to rest and stay there.
        assert 0.0 <= a < w0 - 0.001 and abs(b - a) < 2e-4, (w0, w_rel, a, b)

        op.set(grip_trigger=1.0)  # a new command after a stop must work (franky-sim's stop quirk)
        wait_until(lambda: watch.last().gripper_width_m > b + 0.002, timeout=30, what="opening")
        assert cmds.last().gripper == "open"
        w_rel = worker.snapshot.width_m
        n_stops = worker.stops
        op.set(grip_trigger=0.0)
        wait_until(lambda: cmds.last().gripper == "stop", timeout=5, what="stop applied")
        c, d = _held_width(worker, n_stops)
        print(f"franky-sim hand: opened to {w_rel * 1000:.1f} mm at the release, came to rest at {c * 1000:.1f} mm "
              f"and held ({(d - c) * 1000:+.2f} mm over 0.5 s of hand time)")
        assert b + 0.002 < c <= 0.0801 and abs(d - c) < 2e-4, (b, w_rel, c, d)
        counters = franky_commander.backend.counters()
        assert counters["gripper_errors"] == 0 and counters["gripper_commands"] >= 4, counters
        # Last test of the module: franky-sim never answers a move ended by a stop, so its thread (and the
        # hand connection) stays until the simulator stops; a later client could not connect the hand.
    finally:
        cmds.close()
