"""Running the protocol: every service its own process over Zenoh, started and stopped through the launcher.

For the whole experiment: ``t2h router``, ``t2h sensor`` (sim driver, two DIGIT-like gels) and
``t2h haptics``. Per run, started fresh so no state leaks from one run into the next: ``t2h
autonomy`` (enabled or not), ``t2h commander`` (kinematic backend), ``t2h world`` (the run's object)
and ``t2h sim-operator`` (the simulated person). Everything runs faster than real time on the
shared clock (``clock.speed`` and ``clock.epoch_ns`` given to every process); the measurements
(:mod:`.recorder`) are in simulated time from the messages' stamps.

A run is repeated (same seed) when a long-lived process died under it (it is restarted) or when
the machine stalled the processes (robot-state gaps): such a run measures the machine, not the task.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from t2h.schemas import keys
from t2h.schemas.messages import HapticFeedback
from t2h.services.runtime.clock import Clock
from t2h.services.runtime.collect import Collector
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import ProcessGroup, free_port
from t2h.services.runtime.service import open_session

from .progress import Progress
from .protocol import ROBOT, RunSpec
from .recorder import Recorder, RunResult


@dataclass(frozen=True)
class RunnerConfig:
    speed: float = 5.0
    fps: float = 60.0
    out: Path = Path("out/experiment")
    max_run_s: float = 180.0  # simulated seconds before the operator gives up
    seed: int = 0
    variation: float = 0.05  # object-to-object spread in the world (each run its own seeded object)


#: How often a stalled run is repeated.
STALL_REPEATS = 2
#: The processes that live for the whole experiment (names as started; a restart adds a suffix).
INFRA = ("router", "sensor", "haptics")
#: Wall time a run's processes get to exit on SIGTERM before they are killed [s].
RUN_STOP_TIMEOUT_S = 10.0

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


def _base(name: str) -> str:
    """A child's role without its restart suffix (``sensor_1`` -> ``sensor``)."""
    return name.split("_")[0]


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

    def _infra(self, roles: tuple[str, ...] = INFRA) -> list:
        return [c for c in self.group.children if _base(c.name) in roles]

    def _start_infra(self, suffix: str = "") -> None:
        self.group.start(f"sensor{suffix}", ["sensor", *_sets(COMMON_SETS["sensor"] + [
            f"sensor.default.fps={self.cfg.fps}", f"sensor.default.seed={self.cfg.seed}"])])
        self.group.start(f"haptics{suffix}", ["haptics", *_sets(COMMON_SETS["haptics"])])
        self._wait_feedback()

    def infra_ok(self) -> bool:
        return all(c.alive() for c in self._infra())

    def restart_infra(self) -> str:
        """Restart a sensor / haptics process that died (its log is kept); returns what died."""
        dead = [c for c in self._infra() if not c.alive()]
        if any(_base(c.name) == "router" for c in dead):
            raise RuntimeError("the Zenoh router exited")
        self.infra_restarts += 1
        self.group.stop([c.name for c in self._infra(("sensor", "haptics"))], timeout_s=RUN_STOP_TIMEOUT_S)
        self._start_infra(f"_{self.infra_restarts}")
        return ", ".join(f"{c.name} (code {c.returncode})" for c in dead)

    def _check_alive(self) -> None:
        for c in self._infra():
            if not c.alive():
                raise RuntimeError(f"{c.name} exited early (code {c.returncode}):\n{c.tail()}")

    def _wait_feedback(self, timeout_s: float = 60.0) -> None:
        """Wait until the haptics service publishes feedback computed from both sensors."""
        got = threading.Event()

        def on_fb(m: HapticFeedback, _t: float) -> None:
            if not m.stale_sensors:
                got.set()

        col = Collector(self.session, keys.haptic_feedback(ROBOT), HapticFeedback, keep=1, on_message=on_fb)
        try:
            deadline = time.monotonic() + timeout_s
            while not got.wait(0.2):
                self._check_alive()
                if time.monotonic() > deadline:
                    raise RuntimeError("no tactile feedback from both sensors within 60 s")
        finally:
            col.close()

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
        names: list[str] = []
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
                for name in names:
                    c = self.group.get(name)
                    if c is not None and c is not op and not c.alive():
                        raise RuntimeError(f"{c.name} exited early (code {c.returncode}):\n{c.tail()}")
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
            rec.stop()
            res.exit_codes = self._stop_run(names)
        res.wall_s = time.monotonic() - wall0
        try:
            res.operator = json.loads(result_path.read_text())
        except (OSError, ValueError):
            res.operator = {}
        rec.measure(res)
        if keep_trace:
            self.traces[f"{spec.object}/{'on' if spec.pa else 'off'}"] = rec.feedback_trace(spec.label)
        res.success = (res.duration_s is not None and res.operator.get("result") == "placed" and not res.error)
        if not res.success and not res.error:
            res.error = f"operator: {res.operator.get('result', 'no result')}"
        return res

    def _stop_run(self, names: list[str]) -> dict:
        """Stop this run's children through the launcher (newest first, by PID); codes by role."""
        codes = self.group.stop(names, timeout_s=RUN_STOP_TIMEOUT_S)
        return {(n.split("_", 1)[1] if n.startswith("r") and "_" in n else n): c for n, c in codes.items()}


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
