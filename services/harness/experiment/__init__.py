"""``t2h experiment``: the paper's Section V experiment, in simulation, every service its own process.

The protocol (Section V): the experienced operator moves each of the nine objects from its start
pose around the obstacle (the mustard bottle) into the bowl three times without and three times
with the partial autonomy (PA) for slip prevention; non-experienced user 1 twice per object
without PA, non-experienced user 2 twice with PA: 90 runs. Here the operators are the simulated
ones of :mod:`services.sim.operators`, acting only on the haptic feedback and the visible robot /
object motion.

Processes over Zenoh (loopback, one router): ``t2h router``, ``t2h sensor`` (sim driver, two
DIGIT-like gels) and ``t2h haptics`` for the whole experiment; per run ``t2h autonomy`` (enabled or
not), ``t2h commander`` (kinematic backend), ``t2h world`` (the run's object) and ``t2h experiment
operator`` (the simulated person), started fresh so no state leaks from one run into the next.
Everything runs faster than real time on the shared clock (``clock.speed``, ``clock.epoch_ns`` given
to every process); all measurements are in simulated time from the messages' stamps.

Measured per run, from the Zenoh streams (not from the operator's own account):
- duration: first deadman press -> the object rests in the bowl, released [s];
- minimum gripper opening while the object is in the fingers [cm] (the paper's compression proxy);
- #slip: the autonomy's slip events (PA on only; N.A. with PA off, as in the paper);
- also: drops, regrasps, damage (grip force above the object's fragility), success.

Outputs (``--out``, default ``out/experiment``): ``table.csv``, ``table.json`` (Table I layout with
the paper's numbers beside ours), ``runs.json`` (every run), ``feedback_grape.png`` (f over time for
the grape, experienced operator, without and with PA, slip events marked), process logs.

THE NUMBERS ARE FROM A SIMULATION, NOT THE PAPER'S MEASUREMENTS: the paper's are listed next to
them for comparison only.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import signal
import sys
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, decode
from t2h.schemas.messages import ControllerState, HapticFeedback, ObjectState, RobotState, SlipEvent
from t2h.services.harness.sim_operator.service import PROFILES
from t2h.services.runtime.clock import Clock
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import ProcessGroup, free_port
from t2h.services.runtime.service import open_session
from t2h.services.sim import objects

ROBOT = "panda"
SIM_NOTE = ("These numbers come from a SIMULATION (simulated operators, sensors, robot and objects); they are "
            "NOT the paper's measurements. The paper's Table I values are listed beside them for comparison only.")

#: Table I of the paper: object -> group -> PA -> (duration s, min opening cm, #slip) as (mean, std).
PAPER_TABLE: dict[str, dict[str, dict[str, dict[str, tuple[float, float] | None]]]] = {}


def _paper(obj, e_off, e_on, n_off, n_on):
    PAPER_TABLE[obj] = {
        "experienced": {"off": {"duration_s": e_off[0], "min_opening_cm": e_off[1], "slips": None},
                        "on": {"duration_s": e_on[0], "min_opening_cm": e_on[1], "slips": e_on[2]}},
        "non-experienced": {"off": {"duration_s": n_off[0], "min_opening_cm": n_off[1], "slips": None},
                            "on": {"duration_s": n_on[0], "min_opening_cm": n_on[1], "slips": n_on[2]}},
    }


#            experienced PA off             experienced PA on                         non-exp PA off                  non-exp PA on
_paper("bottle", ((29.4, 2.1), (3.16, 0.52)), ((28.1, 5.2), (2.64, 0.51), (2.7, 0.9)), ((49.0, 7.6), (3.24, 0.33)), ((43.3, 4.3), (2.27, 0.03), (1.0, 0.0)))
_paper("cup", ((31.4, 3.1), (3.96, 0.09)), ((30.8, 3.6), (4.04, 0.14), (1.7, 0.5)), ((47.4, 5.7), (3.75, 0.13)), ((36.4, 0.5), (4.25, 0.13), (1.5, 0.5)))
_paper("aux", ((41.3, 7.6), (0.90, 0.05)), ((36.9, 3.5), (0.89, 0.00), (5.0, 0.8)), ((39.8, 11.8), (0.72, 0.03)), ((44.0, 9.3), (0.83, 0.05), (6.5, 1.5)))
_paper("box", ((33.0, 2.5), (5.04, 0.34)), ((26.6, 1.4), (5.19, 0.06), (1.0, 0.0)), ((28.8, 5.9), (5.09, 0.09)), ((40.5, 0.4), (4.61, 0.58), (1.0, 0.0)))
_paper("nut", ((35.4, 1.8), (1.53, 0.22)), ((26.1, 2.3), (1.53, 0.34), (2.7, 1.2)), ((52.7, 13.2), (1.07, 0.17)), ((50.7, 3.1), (1.44, 0.20), (2.5, 0.5)))
_paper("lime", ((28.4, 3.0), (4.95, 0.09)), ((25.5, 3.0), (4.83, 0.14), (1.0, 0.0)), ((38.3, 0.1), (4.44, 0.02)), ((45.1, 0.4), (4.75, 0.00), (1.0, 0.0)))
_paper("plum", ((27.6, 2.3), (4.59, 0.20)), ((27.7, 4.3), (4.33, 0.19), (1.0, 0.0)), ((43.4, 1.0), (3.78, 0.08)), ((37.7, 0.8), (3.98, 0.02), (1.0, 0.0)))
_paper("grape", ((44.3, 3.4), (1.68, 0.11)), ((38.0, 3.2), (1.75, 0.18), (1.0, 0.0)), ((102.5, 22.1), (1.30, 0.00)), ((33.7, 2.0), (1.56, 0.09), (1.0, 0.0)))
_paper("tomato", ((33.8, 5.2), (2.73, 0.28)), ((31.8, 1.0), (3.20, 0.10), (1.0, 0.0)), ((60.0, 29.3), (2.48, 0.65)), ((35.1, 1.6), (2.56, 0.15), (1.0, 0.0)))

LABELS = {"bottle": "Bottle", "cup": "Cup", "aux": "AUX", "box": "Box", "nut": "Nut", "lime": "Lime", "plum": "Plum",
          "grape": "Grape", "tomato": "Tomato"}


# ----------------------------------------------------------------------------------------------
# Protocol
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    index: int
    object: str
    profile: str
    group: str  # experienced | non-experienced
    pa: bool
    repeat: int
    seed: int

    @property
    def label(self) -> str:
        return f"{self.object}/{self.profile}/PA {'on' if self.pa else 'off'}/#{self.repeat + 1}"


#: (profile, PA, runs per object) of the paper's protocol.
PAPER_CELLS: tuple[tuple[str, bool, int], ...] = (
    ("experienced", False, 3), ("experienced", True, 3), ("novice_1", False, 2), ("novice_2", True, 2),
)


def run_seed(base: int, obj: str, profile: str, pa: bool, repeat: int) -> int:
    """A stable per-run seed (same run, same seed, whatever else is selected)."""
    return zlib.crc32(f"{base}/{obj}/{profile}/{int(pa)}/{repeat}".encode()) & 0x7FFFFFFF


def build_protocol(object_names: list[str], runs: int | None = None, quick: bool = False, seed: int = 0,
                   cells: tuple[tuple[str, bool, int], ...] = PAPER_CELLS) -> list[RunSpec]:
    """The run list: ``runs`` overrides the per-cell repeat count; ``quick`` = the experienced operator
    only, once per object with and once without PA."""
    if quick:
        cells = (("experienced", False, 1), ("experienced", True, 1))
    out: list[RunSpec] = []
    for obj in object_names:
        objects.get(obj)
        for profile, pa, n in cells:
            group = "experienced" if PROFILES[profile].experienced else "non-experienced"
            for r in range(runs if runs is not None else n):
                out.append(RunSpec(len(out), obj, profile, group, pa, r, run_seed(seed, obj, profile, pa, r)))
    return out


# ----------------------------------------------------------------------------------------------
# Measurement (from the Zenoh streams)
# ----------------------------------------------------------------------------------------------
@dataclass
class RunResult:
    spec: RunSpec
    success: bool = False
    duration_s: float | None = None
    min_opening_m: float | None = None
    slips: int = 0
    drops: int = 0
    slip_onsets: int = 0
    damaged: bool = False
    max_force_n: float = 0.0
    operator: dict = field(default_factory=dict)
    exit_codes: dict = field(default_factory=dict)
    wall_s: float = 0.0
    speed: float = 1.0
    error: str = ""
    retried: str = ""  # set if the run was repeated (a long-lived process died, or the machine stalled it)
    stalls: int = 0
    max_gap_s: float = 0.0

    def row(self) -> dict:
        d = dataclasses.asdict(self.spec)
        d.update({k: v for k, v in dataclasses.asdict(self).items() if k not in ("spec",)})
        return d


#: A gap in the commander's 100 Hz robot state longer than this (simulated s) means the machine did
#: not give the processes their time: the fast clock ran on while they stood still.
STALL_S = 1.0
#: How often a stalled run is repeated.
STALL_REPEATS = 2


class Recorder:
    """Collects one run's measurements. Callbacks only decode and append (no Zenoh calls)."""

    def __init__(self, session, keep_trace: bool = False):
        self.lock = threading.Lock()
        self.keep_trace = keep_trace
        self.reset()
        self._subs = [
            session.declare_subscriber(keys.controller_state(ROBOT, "right"), self._on_ctl),
            session.declare_subscriber(keys.robot_state(ROBOT), self._on_robot),
            session.declare_subscriber(keys.sim_object(ROBOT), self._on_object),
            session.declare_subscriber(keys.slip_event(ROBOT), self._on_slip),
            session.declare_subscriber(keys.haptic_feedback(ROBOT), self._on_feedback),
        ]

    def reset(self, keep_trace: bool | None = None) -> None:
        with self.lock:
            if keep_trace is not None:
                self.keep_trace = keep_trace
            self.active = False
            self.t_first_ctl: int | None = None
            self.t_start: int | None = None
            self.t_end: int | None = None
            self.held = False
            self.min_open: float | None = None
            self.slip_events: list[SlipEvent] = []
            self.drops: list[int] = []
            self.slip_onsets: list[int] = []
            self.dropped = False
            self.slipping = False
            self.damaged = False
            self.max_force = 0.0
            self.f: float = 0.0
            self.width: float | None = None
            self.t_last: int | None = None
            self.stalls = 0  # robot-state gaps longer than STALL_S (the machine starved a process)
            self.max_gap_s = 0.0
            self.trace: list[tuple[int, float]] = []
            self.errors = 0

    def start(self) -> None:
        with self.lock:
            self.active = True

    def _dec(self, sample, model):
        try:
            return decode(sample.payload.to_bytes(), model)
        except DecodeError:
            self.errors += 1
            return None

    def _on_ctl(self, sample):
        m = self._dec(sample, ControllerState)
        if m is None or not self.active:
            return
        with self.lock:
            if self.t_first_ctl is None:
                self.t_first_ctl = m.header.stamp_ns
            if m.button_a and self.t_start is None:
                self.t_start = m.header.stamp_ns

    def _on_robot(self, sample):
        m = self._dec(sample, RobotState)
        if m is None or not self.active:
            return
        with self.lock:
            self.width = m.gripper_width_m
            if self.t_last is not None and self.t_start is not None and self.t_end is None:
                gap = (m.header.stamp_ns - self.t_last) / 1e9
                self.max_gap_s = max(self.max_gap_s, gap)
                if gap > STALL_S:
                    self.stalls += 1
            self.t_last = m.header.stamp_ns
            if self.held and self.t_start is not None and self.t_end is None:
                self.min_open = m.gripper_width_m if self.min_open is None else min(self.min_open, m.gripper_width_m)

    def _on_object(self, sample):
        m = self._dec(sample, ObjectState)
        if m is None or not self.active:
            return
        with self.lock:
            self.held = m.held
            if m.dropped and not self.dropped:
                self.drops.append(m.header.stamp_ns)
            if m.slipping and not self.slipping:
                self.slip_onsets.append(m.header.stamp_ns)
            self.dropped, self.slipping = m.dropped, m.slipping
            self.damaged = self.damaged or m.damaged
            self.max_force = max(self.max_force, m.max_force_n)
            if m.in_bowl and not m.held and self.t_start is not None and self.t_end is None:
                self.t_end = m.header.stamp_ns

    def _on_slip(self, sample):
        m = self._dec(sample, SlipEvent)
        if m is None or not self.active:
            return
        with self.lock:
            self.slip_events.append(m)

    def _on_feedback(self, sample):
        m = self._dec(sample, HapticFeedback)
        if m is None or not self.active:
            return
        with self.lock:
            self.f = m.amplitude
            if self.keep_trace and self.t_first_ctl is not None:
                self.trace.append((m.header.stamp_ns, m.amplitude))

    def close(self):
        for s in self._subs:
            s.undeclare()


# ----------------------------------------------------------------------------------------------
# Running
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunnerConfig:
    speed: float = 5.0
    fps: float = 60.0
    out: Path = Path("out/experiment")
    max_run_s: float = 180.0  # simulated seconds before the operator gives up
    seed: int = 0
    variation: float = 0.05  # object-to-object spread in the world (each run its own seeded object)


#: Settings every run's processes get. The clock speed compresses the wall-time margins of the
#: staleness limits and the watchdog; these simulated-time values keep a loaded 2-core machine
#: from tripping them at speed (and are the same at speed 1, so the --check-speed comparison
#: compares like with like). The workspace floor is lowered to the table so that the nut (its
#: centre 6.5 mm above the table) can be reached between the pads.
COMMON_SETS = {
    "sensor": ["sensor.default.driver=sim", "sensor.default.contact_max_age_ms=400"],
    "haptics": ["haptics.frame_max_age_ms=300"],
    "autonomy": ["autonomy.frame_max_age_ms=300", "autonomy.contact_max_age_ms=400", "autonomy.robot_max_age_ms=300"],
    "commander": ["commander.backend=kinematic", "commander.safety.watchdog_timeout_ms=400",
                  "commander.safety.workspace_min_m=[0.2, -0.5, 0.0]", "commander.object_max_age_ms=400"],
    "world": ["world.robot_max_age_ms=300", 'world.scene="paper"'],
    "sim_operator": ["sim_operator.input_max_age_ms=600"],
}


def _sets(items: list[str]) -> list[str]:
    out = []
    for it in items:
        out += ["--set", it]
    return out


class Progress:
    def __init__(self, total_runs: int, stream=sys.stderr):
        self.total = total_runs
        self.stream = stream
        self.tty = stream.isatty()
        self.t0 = time.monotonic()
        self._last = 0.0
        self.done_runs = 0
        self.done_wall = 0.0

    def eta(self) -> str:
        if not self.done_runs:
            return "?"
        per = self.done_wall / self.done_runs
        left = per * (self.total - self.done_runs)
        return f"{left / 60:4.1f} min"

    def show(self, spec: RunSpec, sim_s: float, f: float, width: float | None):
        el = time.monotonic() - self.t0
        w = f"{width * 1000:5.1f} mm" if width is not None else "  -   "
        line = (f"[{self.done_runs:3d}/{self.total}] {spec.label:<34} t_sim={sim_s:6.1f} s  f={f:4.2f} "
                f"{'|' * int(f * 15):<15} grip={w}  elapsed {el / 60:4.1f} min  eta {self.eta()}")
        if self.tty:
            self.stream.write("\r" + line[:160].ljust(160))
            self.stream.flush()
        elif el - self._last >= 10.0:
            self._last = el
            print(line, file=self.stream, flush=True)

    def finished(self, r: RunResult):
        self.done_runs += 1
        self.done_wall += r.wall_s
        d = f"{r.duration_s:6.1f} s" if r.duration_s is not None else "   -    "
        mo = f"{r.min_opening_m * 100:5.2f} cm" if r.min_opening_m is not None else "   -    "
        status = "ok" if r.success else f"FAILED ({r.error or r.operator.get('result', '?')})"
        line = (f"[{self.done_runs:3d}/{self.total}] {r.spec.label:<34} duration {d}  min opening {mo}  "
                f"#slip {r.slips if r.spec.pa else 'N.A.':>4}  drops {r.drops}  {status}  ({r.wall_s:4.1f} s wall)")
        if self.tty:
            self.stream.write("\r" + " " * 160 + "\r")
        print(line, file=self.stream, flush=True)


class Experiment:
    """Starts the long-lived processes, runs the protocol run by run, stops everything it started."""

    def __init__(self, cfg: RunnerConfig, progress: Progress | None = None):
        self.cfg = cfg
        self.progress = progress
        self.epoch_ns = time.time_ns()
        self.clock = Clock(cfg.speed, self.epoch_ns)
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        env = {"T2H_ZENOH__CONNECT": json.dumps([self.endpoint]), "T2H_ROBOT": ROBOT,
               "T2H_CLOCK__SPEED": repr(float(cfg.speed)), "T2H_CLOCK__EPOCH_NS": str(self.epoch_ns)}
        self.group = ProcessGroup(cfg.out / "logs", env)
        self.session = None
        self.rec: Recorder | None = None
        self.traces: dict[str, dict] = {}
        self.infra_restarts = 0

    # ---- lifecycle ----------------------------------------------------------------------------
    def __enter__(self) -> "Experiment":
        try:
            self.group.start("router", ["router", "--set", f'router.listen=["{self.endpoint}"]'])
            self.session = open_session(ZenohConfig(mode="client", connect=[self.endpoint]))
            self.rec = Recorder(self.session)
            self._start_infra()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> dict:
        if self.rec is not None:
            self.rec.close()
            self.rec = None
        if self.session is not None:
            self.session.close()
            self.session = None
        return self.group.stop()

    def _start_infra(self, suffix: str = "") -> None:
        self.group.start(f"sensor{suffix}", ["sensor", *_sets(COMMON_SETS["sensor"] + [
            f"sensor.default.fps={self.cfg.fps}", f"sensor.default.seed={self.cfg.seed}"])])
        self.group.start(f"haptics{suffix}", ["haptics", *_sets(COMMON_SETS["haptics"])])
        self._wait_feedback()

    def infra_ok(self) -> bool:
        return all(c.alive() for c in self.group.children if c.name.split("_")[0] in ("router", "sensor", "haptics"))

    def restart_infra(self) -> str:
        """Restart a sensor / haptics process that died (its log is kept); returns what died."""
        dead = [c for c in self.group.children if c.name.split("_")[0] in ("router", "sensor", "haptics")
                and not c.alive()]
        if any(c.name.startswith("router") for c in dead):
            raise RuntimeError("the Zenoh router exited")
        self.infra_restarts += 1
        for c in [c for c in self.group.children if c.name.split("_")[0] in ("sensor", "haptics")]:
            self._stop_run([c.name])
        self._start_infra(f"_{self.infra_restarts}")
        return ", ".join(f"{c.name} (code {c.proc.returncode})" for c in dead)

    def _check_alive(self, names: tuple[str, ...] = ("router", "sensor", "haptics")) -> None:
        for c in self.group.children:
            if c.name.split("_")[0] in names and not c.alive():
                raise RuntimeError(f"{c.name} exited early (code {c.proc.returncode}):\n{c.tail()}")

    def _wait_feedback(self, timeout_s: float = 60.0) -> None:
        """Wait until the haptics service publishes feedback computed from both sensors."""
        got = threading.Event()

        def on_fb(sample):
            try:
                m = decode(sample.payload.to_bytes(), HapticFeedback)
            except DecodeError:
                return
            if not m.stale_sensors:
                got.set()

        sub = self.session.declare_subscriber(keys.haptic_feedback(ROBOT), on_fb)
        try:
            deadline = time.monotonic() + timeout_s
            while not got.wait(0.2):
                self._check_alive()
                if time.monotonic() > deadline:
                    raise RuntimeError("no tactile feedback from both sensors within 60 s")
        finally:
            sub.undeclare()

    # ---- one run ------------------------------------------------------------------------------
    def run(self, spec: RunSpec, keep_trace: bool = False) -> RunResult:
        cfg = self.cfg
        res = RunResult(spec, speed=cfg.speed)
        rec = self.rec
        rec.reset(keep_trace)
        result_path = cfg.out / "runs" / f"{spec.index:03d}_{spec.object}_{spec.profile}_{'pa' if spec.pa else 'nopa'}_{spec.repeat}.json"
        result_path.parent.mkdir(parents=True, exist_ok=True)
        if result_path.exists():
            result_path.unlink()
        tag = f"r{spec.index:03d}"
        wall0 = time.monotonic()
        names = []
        rec.start()
        try:
            names.append(self.group.start(f"{tag}_autonomy", ["autonomy", *_sets(COMMON_SETS["autonomy"] + [
                f"autonomy.enabled={'true' if spec.pa else 'false'}"])]).name)
            names.append(self.group.start(f"{tag}_commander", ["commander", *_sets(COMMON_SETS["commander"])]).name)
            names.append(self.group.start(f"{tag}_world", ["world", *_sets(COMMON_SETS["world"] + [
                f'world.object="{spec.object}"', f"world.seed={spec.seed}", f"world.variation={cfg.variation}"])]).name)
            op = self.group.start(f"{tag}_operator", ["sim-operator", *_sets(COMMON_SETS["sim_operator"] + [
                f'sim_operator.profile="{spec.profile}"', f'sim_operator.object="{spec.object}"',
                f"sim_operator.seed={spec.seed}", f"sim_operator.max_duration_s={cfg.max_run_s}",
                f'sim_operator.result_path="{result_path.as_posix()}"'])])
            names.append(op.name)
            wall_limit = 40.0 + (cfg.max_run_s + 30.0) / cfg.speed * 1.5
            while op.alive():
                self._check_alive()
                for c in self.group.children:
                    if c.name in names and c is not op and not c.alive():
                        raise RuntimeError(f"{c.name} exited early (code {c.proc.returncode}):\n{c.tail()}")
                if time.monotonic() - wall0 > wall_limit:
                    raise RuntimeError(f"run did not finish within {wall_limit:.0f} s of wall time")
                if self.progress is not None:
                    with rec.lock:
                        t0 = rec.t_first_ctl
                        now = self.clock.now_ns()
                        sim = (now - t0) / 1e9 if t0 else 0.0
                        f, w = rec.f, rec.width
                    self.progress.show(spec, sim, f, w)
                time.sleep(0.1)
            time.sleep(self.clock.to_wall(0.3))  # the last object states after the operator let go
        except RuntimeError as exc:
            res.error = str(exc).splitlines()[0][:200]
        finally:
            rec.active = False
            res.exit_codes = self._stop_run(names)
        res.wall_s = time.monotonic() - wall0
        try:
            res.operator = json.loads(result_path.read_text())
        except (OSError, ValueError):
            res.operator = {}
        with rec.lock:
            if rec.t_start is not None and rec.t_end is not None:
                res.duration_s = (rec.t_end - rec.t_start) / 1e9
            res.min_opening_m = rec.min_open
            res.slips = len(rec.slip_events)
            res.drops = len(rec.drops)
            res.slip_onsets = len(rec.slip_onsets)
            res.damaged = rec.damaged
            res.max_force_n = round(rec.max_force, 3)
            res.stalls, res.max_gap_s = rec.stalls, round(rec.max_gap_s, 3)
            if keep_trace:
                t0 = rec.t_first_ctl or (rec.trace[0][0] if rec.trace else 0)
                self.traces[f"{spec.object}/{'on' if spec.pa else 'off'}"] = {
                    "label": spec.label,
                    "t_s": [round((t - t0) / 1e9, 4) for t, _ in rec.trace],
                    "f": [round(v, 4) for _, v in rec.trace],
                    "slip_events_s": [round((e.header.stamp_ns - t0) / 1e9, 3) for e in rec.slip_events],
                    "drops_s": [round((t - t0) / 1e9, 3) for t in rec.drops],
                    "slip_onsets_s": [round((t - t0) / 1e9, 3) for t in rec.slip_onsets],
                    "t_start_s": round((rec.t_start - t0) / 1e9, 3) if rec.t_start else None,
                    "t_end_s": round((rec.t_end - t0) / 1e9, 3) if rec.t_end else None,
                }
        res.success = (res.duration_s is not None and res.operator.get("result") == "placed" and not res.error)
        if not res.success and not res.error:
            res.error = f"operator: {res.operator.get('result', 'no result')}"
        return res

    def _stop_run(self, names: list[str]) -> dict:
        """Stop this run's children (newest first, by PID) and forget them."""
        codes = {}
        keep = []
        mine = [c for c in self.group.children if c.name in names]
        for c in reversed(mine):
            if c.alive():
                c.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10.0
        for c in reversed(mine):
            try:
                c.proc.wait(max(0.1, deadline - time.monotonic()))
            except Exception:
                c.proc.kill()
                c.proc.wait(5)
            codes[c.name.split("_", 1)[1] if c.name.startswith("r") and "_" in c.name else c.name] = c.proc.returncode
            c.log_file.close()
        for c in self.group.children:
            if c.name not in names:
                keep.append(c)
        self.group.children[:] = keep
        return codes


# ----------------------------------------------------------------------------------------------
# Aggregation, table, figure
# ----------------------------------------------------------------------------------------------
def _ms(values: list[float]) -> tuple[float, float] | None:
    if not values:
        return None
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def aggregate(results: list[RunResult]) -> list[dict]:
    """One row per (object, group, PA): mean and sample std over the successful runs."""
    rows = []
    cells: dict[tuple[str, str, bool], list[RunResult]] = {}
    for r in results:
        cells.setdefault((r.spec.object, r.spec.group, r.spec.pa), []).append(r)
    order = {n: i for i, n in enumerate(objects.NAMES)}
    for (obj, group, pa), rs in sorted(cells.items(), key=lambda kv: (order[kv[0][0]], kv[0][1], kv[0][2])):
        ok = [r for r in rs if r.success]
        dur = _ms([r.duration_s for r in ok])
        mo = _ms([r.min_opening_m * 100 for r in ok if r.min_opening_m is not None])
        sl = _ms([float(r.slips) for r in ok]) if pa else None
        paper = PAPER_TABLE[obj][group]["on" if pa else "off"]
        rows.append({
            "object": obj, "group": group, "pa": pa, "runs": len(rs), "successful": len(ok),
            "profiles": sorted({r.spec.profile for r in rs}),
            "duration_s_mean": _r(dur, 0, 1), "duration_s_std": _r(dur, 1, 1),
            "min_opening_cm_mean": _r(mo, 0, 2), "min_opening_cm_std": _r(mo, 1, 2),
            "slips_mean": _r(sl, 0, 1), "slips_std": _r(sl, 1, 1),
            "drops_total": sum(r.drops for r in rs), "damaged_runs": sum(int(r.damaged) for r in rs),
            "regrips_total": sum(int(r.operator.get("regrips", 0)) for r in rs),
            "paper_duration_s_mean": paper["duration_s"][0], "paper_duration_s_std": paper["duration_s"][1],
            "paper_min_opening_cm_mean": paper["min_opening_cm"][0], "paper_min_opening_cm_std": paper["min_opening_cm"][1],
            "paper_slips_mean": paper["slips"][0] if paper["slips"] else None,
            "paper_slips_std": paper["slips"][1] if paper["slips"] else None,
        })
    return rows


def _r(ms: tuple[float, float] | None, i: int, nd: int) -> float | None:
    return None if ms is None else round(ms[i], nd)


CSV_FIELDS = ["object", "group", "pa", "runs", "successful", "duration_s_mean", "duration_s_std",
              "min_opening_cm_mean", "min_opening_cm_std", "slips_mean", "slips_std", "drops_total", "damaged_runs",
              "regrips_total", "paper_duration_s_mean", "paper_duration_s_std", "paper_min_opening_cm_mean",
              "paper_min_opening_cm_std", "paper_slips_mean", "paper_slips_std"]


def write_outputs(out: Path, rows: list[dict], results: list[RunResult], meta: dict) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "table.csv", "json": out / "table.json", "runs": out / "runs.json"}
    with open(paths["csv"], "w", newline="") as fh:
        fh.write(f"# {SIM_NOTE}\n")
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in CSV_FIELDS})
    paths["json"].write_text(json.dumps({"note": SIM_NOTE, "meta": meta, "table": rows}, indent=1) + "\n")
    paths["runs"].write_text(json.dumps({"note": SIM_NOTE, "meta": meta, "runs": [r.row() for r in results]},
                                        indent=1, default=str) + "\n")
    return paths


def _pm(m, s, nd=1) -> str:
    if m is None:
        return "-"
    return f"{m:.{nd}f} ± {s:.{nd}f}"


def format_table(rows: list[dict]) -> str:
    """Table I's layout: per object, experienced | non-experienced; duration, min opening, #slip; PA off/on.
    Each object has a 'sim' line (ours) and a 'paper' line (Table I)."""
    by = {(r["object"], r["group"], r["pa"]): r for r in rows}
    objs = [o for o in objects.NAMES if any(k[0] == o for k in by)]
    colw = 14
    head1 = f"{'':16}|{'Experienced user':^{6 * colw}}||{'Non-experienced users':^{6 * colw}}|"
    sub = "".join(f"{h:^{2 * colw}}" for h in ("Duration [s]", "Min. opening [cm]", "#slip"))
    head2 = f"{'':16}|{sub}||{sub}|"
    pa = "".join(f"{h:^{colw}}" for h in ("PA off", "PA on") * 3)
    head3 = f"{'Object':16}|{pa}||{pa}|"
    lines = [SIM_NOTE, "", head1, head2, head3, "-" * len(head3)]
    for o in objs:
        for src in ("sim", "paper"):
            cells = []
            for group in ("experienced", "non-experienced"):
                for metric, nd in (("duration_s", 1), ("min_opening_cm", 2), ("slips", 1)):
                    for p in (False, True):
                        r = by.get((o, group, p))
                        if metric == "slips" and not p:
                            cells.append("N.A.")
                            continue
                        if src == "paper":
                            v = PAPER_TABLE[o][group]["on" if p else "off"][metric]
                            cells.append(_pm(v[0], v[1], nd) if v else "-")
                            continue
                        if r is None:
                            cells.append("")
                            continue
                        m, s = r[f"{metric}_mean"], r[f"{metric}_std"]
                        txt = _pm(m, s, nd)
                        if src == "sim" and metric == "duration_s" and r["successful"] < r["runs"]:
                            txt += f" ({r['successful']}/{r['runs']})"
                        cells.append(txt)
            left = "".join(f"{c:^{colw}}" for c in cells[:6])
            right = "".join(f"{c:^{colw}}" for c in cells[6:])
            name = f"{LABELS[o]} ({src})" if src == "sim" else "  (paper)"
            lines.append(f"{name:16}|{left}||{right}|")
        lines.append("-" * len(head3))
    lines.append("mean ± sample std over the successful runs; (k/n) = k of n runs completed; #slip is only "
                 "recorded with PA, as in the paper.")
    return "\n".join(lines)


def plot_feedback(traces: dict[str, dict], path: Path, obj: str = "grape") -> Path | None:
    """f over time for one object, without (top) and with (bottom) PA, slip events marked."""
    panels = [(k, traces.get(f"{obj}/{k}")) for k in ("off", "on")]
    panels = [(k, t) for k, t in panels if t is not None]
    if not panels:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.8 * len(panels) + 0.6), sharex=True, squeeze=False)
    for ax, (k, tr) in zip(axes[:, 0], panels):
        ax.plot(tr["t_s"], tr["f"], color="tab:red", lw=1.2, label="haptic feedback f")
        for i, t in enumerate(tr["slip_events_s"]):
            ax.axvline(t, color="tab:blue", ls="--", lw=1.2, label="slip detected by PA (tighten 1 mm)" if i == 0 else None)
        for i, t in enumerate(tr["drops_s"]):
            ax.axvline(t, color="black", ls=":", lw=1.5, label="object lost from the fingers (world)" if i == 0 else None)
        for i, t in enumerate(tr["slip_onsets_s"]):
            ax.plot([t], [1.02], marker="v", color="tab:orange", ms=6, ls="none",
                    label="object starts sliding in the fingers (world)" if i == 0 else None)
        if tr.get("t_end_s"):
            ax.axvline(tr["t_end_s"], color="tab:green", lw=1.0, alpha=0.7, label="in the bowl")
        ax.set_ylim(-0.02, 1.08)
        ax.set_ylabel("f")
        ax.grid(alpha=0.3)
        ax.set_title(f"{obj}, experienced operator, {'with' if k == 'on' else 'without'} partial autonomy "
                     f"({tr['label']})", fontsize=9)
        ax.legend(loc="upper left", fontsize=7)
    axes[-1, 0].set_xlabel("time since the operator started [s, simulated]")
    fig.suptitle("SIMULATION (not the paper's measurement): haptic feedback during the grape manipulation", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------
# Top level
# ----------------------------------------------------------------------------------------------
def run_protocol(specs: list[RunSpec], cfg: RunnerConfig, progress: Progress | None = None,
                 trace_object: str = "grape") -> tuple[list[RunResult], dict[str, dict], dict]:
    results: list[RunResult] = []
    t0 = time.monotonic()
    traced: set[str] = set()
    with Experiment(cfg, progress) as ex:
        for spec in specs:
            key = f"{spec.object}/{spec.pa}"
            # The figure shows the first successful experienced run per PA condition (a failed
            # one is kept only until a successful one replaces it).
            want = spec.object == trace_object and spec.profile == "experienced" and key not in traced
            r = ex.run(spec, keep_trace=want)
            if not ex.infra_ok():
                # A long-lived process died under this run (e.g. the sim sensor driver crashed):
                # restart it and repeat the run, same seed; the retry is recorded.
                what = ex.restart_infra()
                print(f"t2h experiment: {what} died during {spec.label}; restarted, repeating the run",
                      file=sys.stderr, flush=True)
                r = ex.run(spec, keep_trace=want)
                r.retried = what
            else:
                # The machine starved the processes (other load): simulated time ran on while they
                # stood still, so such a run measures the machine, not the task. Repeat it (twice at
                # most; a run still stalled then is kept and says so).
                for _ in range(STALL_REPEATS):
                    if not r.stalls:
                        break
                    why = f"stalled ({r.stalls} robot-state gaps, longest {r.max_gap_s:.2f} s)"
                    print(f"t2h experiment: {spec.label} {why}; repeating the run", file=sys.stderr, flush=True)
                    r = ex.run(spec, keep_trace=want)
                    r.retried = why
            if want and r.success:
                traced.add(key)
            results.append(r)
            if progress is not None:
                progress.finished(r)
        traces = ex.traces
    meta = {"speed": cfg.speed, "fps": cfg.fps, "seed": cfg.seed, "variation": cfg.variation,
            "runs": len(results), "successful": sum(r.success for r in results),
            "wall_s": round(time.monotonic() - t0, 1), "max_run_s": cfg.max_run_s,
            "infra_restarts": ex.infra_restarts, "repeated_runs": sum(bool(r.retried) for r in results)}
    return results, traces, meta


def check_speed(specs: list[RunSpec], cfg: RunnerConfig, fast: float) -> dict:
    """The same seeded runs at speed 1 and at ``fast``: the differences per run and on average."""
    out = {"fast_speed": fast, "runs": []}
    res = {}
    for speed in (1.0, fast):
        c = dataclasses.replace(cfg, speed=speed, out=cfg.out / f"check_speed_{speed:g}")
        prog = Progress(len(specs))
        print(f"check-speed: {len(specs)} runs at speed {speed:g}", file=sys.stderr, flush=True)
        res[speed], _, _ = run_protocol(specs, c, prog)
    diffs = {"duration_s": [], "min_opening_cm": [], "slips": []}
    for a, b in zip(res[1.0], res[fast]):
        row = {"run": a.spec.label, "success": [a.success, b.success],
               "duration_s": [a.duration_s, b.duration_s],
               "min_opening_cm": [None if a.min_opening_m is None else round(a.min_opening_m * 100, 3),
                                  None if b.min_opening_m is None else round(b.min_opening_m * 100, 3)],
               "slips": [a.slips, b.slips], "drops": [a.drops, b.drops]}
        out["runs"].append(row)
        for k in diffs:
            x, y = row[k]
            if x is not None and y is not None:
                diffs[k].append(abs(y - x))
    out["mean_abs_diff"] = {k: (round(float(np.mean(v)), 3) if v else None) for k, v in diffs.items()}
    out["note"] = ("same seeds, same operators, same objects; differences come from thread scheduling on "
                   "the shared machine, which shifts when each process sees each message")
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="t2h experiment", description=__doc__.split("\n\n")[0],
                                epilog="`t2h sim-operator --help`: the simulated operator process on its own.\n\n"
                                + SIM_NOTE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default=",".join(objects.NAMES), help="comma-separated objects (default: all nine)")
    p.add_argument("--runs", type=int, default=None, help="runs per (operator, PA) cell instead of the paper's 3/2")
    p.add_argument("--quick", action="store_true", help="the experienced operator only, one run per object with and without PA")
    p.add_argument("--speed", type=float, default=5.0, help="clock speed factor (simulated s per wall s)")
    p.add_argument("--fps", type=float, default=60.0, help="simulated DIGIT frame rate [Hz]")
    p.add_argument("--seed", type=int, default=0, help="base seed of the protocol")
    p.add_argument("--variation", type=float, default=0.05, help="object-to-object spread of width, stiffness, mass, friction")
    p.add_argument("--max-run-s", type=float, default=180.0, help="simulated seconds before an operator gives up")
    p.add_argument("--out", default="out/experiment", help="folder for the table, runs, figure and logs")
    p.add_argument("--check-speed", action="store_true",
                   help="run the selected runs at speed 1 and at --speed and report the differences (use a small subset)")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.objects.split(",") if n.strip()]
    try:
        for n in names:
            objects.get(n)
    except ValueError as exc:
        p.error(str(exc))
    if not 0 < args.speed <= 100:
        p.error("--speed must be in (0, 100]")
    specs = build_protocol(names, runs=args.runs, quick=args.quick, seed=args.seed)
    out = Path(args.out)
    cfg = RunnerConfig(speed=args.speed, fps=args.fps, out=out, max_run_s=args.max_run_s, seed=args.seed,
                       variation=args.variation)
    try:
        if args.check_speed:
            report = check_speed(specs, cfg, args.speed)
            out.mkdir(parents=True, exist_ok=True)
            (out / "check_speed.json").write_text(json.dumps(report, indent=1) + "\n")
            print(json.dumps(report["mean_abs_diff"]))
            for row in report["runs"]:
                print(f"  {row['run']:<34} duration {row['duration_s']}  min opening cm {row['min_opening_cm']}  "
                      f"#slip {row['slips']}  drops {row['drops']}")
            print(f"check-speed report: {out / 'check_speed.json'}")
            return 0
        print(f"t2h experiment: {len(specs)} runs at speed {args.speed:g} ({SIM_NOTE.split(';')[0]})",
              file=sys.stderr, flush=True)
        progress = Progress(len(specs))
        results, traces, meta = run_protocol(specs, cfg, progress)
    except KeyboardInterrupt:
        print("\ninterrupted; every process stopped", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"\nt2h experiment failed: {exc}", file=sys.stderr)
        return 1
    rows = aggregate(results)
    paths = write_outputs(out, rows, results, meta)
    fig = plot_feedback(traces, out / "feedback_grape.png")
    (out / "traces.json").write_text(json.dumps(traces) + "\n")
    print(format_table(rows))
    print(f"\n{meta['successful']}/{meta['runs']} runs completed in {meta['wall_s'] / 60:.1f} min of wall time "
          f"(speed {cfg.speed:g}).")
    print(f"table: {paths['csv']}, {paths['json']}; runs: {paths['runs']}; figure: {fig or '(no grape runs)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
