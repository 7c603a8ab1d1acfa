"""``t2h demo``: the whole loop on simulated hardware, as separate processes, telling the paper's story.

By default (:func:`run_pa_demo`) the simulated operator does the grape task twice with the same
seed, partial autonomy (PA) off and then on, through the experiment's runner: a Zenoh router, the
sensor service (sim driver, two DIGIT-like gels) and haptics for both runs; per run autonomy
(disabled / enabled), the commander (kinematic robot), the world (the grape on its stem) and the
operator, each its own ``t2h`` process on loopback, on a clock twice real time. The operator
(profile ``gentle``) squeezes lightly: enough to hold the grape, not to pull it off its stem, so
without PA it slides out of the fingers and has to be grasped again, and with PA the slip is
detected and the grip tightened. Stage lines and a live line from the first second; at the end a
side-by-side summary and figure (:mod:`.demo_story`): ``demo.png``, ``summary.json``,
``trace.json``.

``--tactile`` (:func:`run_tactile_demo`): the first, tactile-only demo: router, sensor, haptics and a
scripted press-and-release of a simulated object (three presses of growing depth); it calibrates
through the haptics service's queryable, prints a summary (frames, calibration, peak f,
frame-to-feedback latency p50/p99 measured at the receiver) and plots f over time.
"""
from __future__ import annotations

import argparse
import json
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import CalibrationStatus, HapticFeedback, Health, SimContact
from t2h.services.runtime.collect import Collector
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import ProcessGroup, free_port
from t2h.services.runtime.service import open_session

ROBOT = "panda"


class Recorder:
    """Collects what the demo shows, through runtime Collectors (their callbacks only record)."""

    def __init__(self, session):
        self.t0 = time.monotonic()
        self.feedback: list[tuple[float, HapticFeedback, float]] = []  # (t, msg, latency_ms)
        self.health: dict[str, Health] = {}
        # Arrival on the wall clock for the feedback: frame stamps are wall ns (speed 1).
        self._fb = Collector(session, keys.haptic_feedback(ROBOT), HapticFeedback, keep=1,
                             on_message=self._on_feedback, clock=time.time_ns)
        self._contact = Collector(session, keys.sim_contact(ROBOT, "left"), SimContact)
        self._health = Collector(session, keys.health_all(ROBOT), Health, keep=1, on_message=self._on_health)
        self._status = Collector(session, keys.calibration_status(ROBOT), CalibrationStatus, keep=1)
        self._cols = (self._fb, self._contact, self._health, self._status)

    def _on_feedback(self, msg: HapticFeedback, now_ns: int) -> None:
        lat = (now_ns - max(msg.frame_stamps_ns.values())) / 1e6 if msg.frame_stamps_ns else float("nan")
        self.feedback.append((time.monotonic() - self.t0, msg, lat))

    def _on_health(self, h: Health, _t: float) -> None:
        self.health[h.service] = h

    @property
    def depth(self) -> list[tuple[float, float]]:
        """(t since start [s], press depth [m]) of the left gel's contact."""
        return [(t - self.t0, m.depth_m) for t, m in self._contact.items]

    @property
    def last_depth(self) -> float:
        m = self._contact.last()
        return m.depth_m if m is not None else 0.0

    @property
    def status(self) -> CalibrationStatus | None:
        return self._status.last()

    @property
    def errors(self) -> int:
        return sum(c.errors for c in self._cols)

    def close(self):
        for c in self._cols:
            c.close()


class Progress:
    def __init__(self, total_s: float, stream=sys.stderr):
        self.total, self.stream = total_s, stream
        self.tty = stream.isatty()
        self._last_line = 0.0

    def show(self, elapsed: float, phase: str, f: float):
        frac = min(1.0, elapsed / self.total)
        bar = "#" * int(frac * 30)
        fbar = "|" * int(f * 20)
        line = f"[{bar:<30}] {elapsed:5.1f}/{self.total:.0f} s  {phase:<28} f={f:4.2f} {fbar:<20}"
        if self.tty:
            self.stream.write("\r" + line)
            self.stream.flush()
        elif elapsed - self._last_line >= 5.0:
            self._last_line = elapsed
            print(line, file=self.stream, flush=True)

    def done(self):
        if self.tty:
            self.stream.write("\n")


def plot(rec: Recorder, path: Path, cal_span: tuple[float, float] | None, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([x[0] for x in rec.feedback])
    f = np.array([x[1].amplitude for x in rec.feedback])
    p = np.array([x[1].p for x in rec.feedback])
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True, gridspec_kw={"height_ratios": [1, 2]})
    if rec.depth:
        td = np.array([d[0] for d in rec.depth])
        dd = np.array([d[1] for d in rec.depth]) * 1000
        ax0.plot(td, dd, color="tab:gray")
    ax0.set_ylabel("press depth [mm]")
    ax0.set_title(title)
    ax0.set_ylim(bottom=-0.05)
    ax1.plot(t, f, label="haptic feedback f", color="tab:red")
    ax1.plot(t, p, label="variation ratio p (mean of sensors)", color="tab:blue", alpha=0.6)
    for ax in (ax0, ax1):
        if cal_span:
            ax.axvspan(*cal_span, color="gold", alpha=0.3, label="calibration" if ax is ax1 else None)
        ax.grid(alpha=0.3)
    ax1.set_ylim(-0.02, 1.02)
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("f, p")
    ax1.legend(loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_tactile_demo(out: Path, seed: int = 0, quick: bool = False) -> dict:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {"T2H_ZENOH__CONNECT": json.dumps([endpoint]), "T2H_ROBOT": ROBOT}
    group = ProcessGroup(out / "logs", env)
    ramp, hold, rest, cycles = (1.0, 1.0, 1.0, 2) if quick else (3.0, 5.0, 4.0, 3)
    press_cfg = ["--set", "press.start_delay_s=3", "--set", f"press.ramp_s={ramp}", "--set", f"press.hold_s={hold}",
                 "--set", f"press.rest_s={rest}", "--set", f"press.cycles={cycles}",
                 "--set", "press.depth_steps_mm=[0.3, 0.7, 1.2]"]
    press_total = 3 + cycles * (2 * ramp + hold + rest)
    total = 6 + press_total + 1
    progress = Progress(total)
    summary: dict = {}
    session = None
    rec = None
    cal_span = None
    try:
        group.start("router", ["router", "--set", f'router.listen=["{endpoint}"]'])
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        rec = Recorder(session)
        group.start("sensor", ["sensor", "--set", f"sensor.default.seed={seed}"])
        group.start("haptics", ["haptics"])
        t0 = time.monotonic()

        def elapsed():
            return time.monotonic() - t0

        def last_f():
            return rec.feedback[-1][1].amplitude if rec.feedback else 0.0

        def check_children():
            dead = group.dead()
            if dead:
                raise RuntimeError(f"{dead[0].name} exited early (code {dead[0].proc.returncode}):\n{dead[0].tail()}")

        # 1. wait for both sensors' frames to reach the haptics service
        while not (rec.feedback and not rec.feedback[-1][1].stale_sensors):
            check_children()
            if elapsed() > 60:
                raise RuntimeError("no tactile frames reached the haptics service within 60 s")
            progress.show(elapsed(), "starting services", 0.0)
            time.sleep(0.1)
        # 2. calibrate (nothing touches the gels yet), through the queryable
        cal_start = time.monotonic() - rec.t0
        result: list = []
        th = threading.Thread(target=lambda: result.extend(session.get(keys.calibrate(ROBOT), timeout=20.0)), daemon=True)
        th.start()
        while th.is_alive():
            prog = rec.status.progress if rec.status and rec.status.state == "calibrating" else 0.0
            progress.show(elapsed(), f"calibrating {prog * 100:3.0f}%", last_f())
            time.sleep(0.1)
        if not result or result[0].ok is None:
            raise RuntimeError("calibration query got no answer")
        status = decode(result[0].ok.payload.to_bytes(), CalibrationStatus)
        if status.state != "calibrated":
            raise RuntimeError(f"calibration failed: {status.message}")
        cal_span = (cal_start, time.monotonic() - rec.t0)
        # 3. press and release, three times, deeper each time
        press_start = elapsed()
        press = group.start("press", ["press", *press_cfg])
        while press.alive():
            check_children() if press.alive() else None
            phase = "pressing" if rec.last_depth > 0 else "resting"
            progress.show(elapsed(), f"{phase} (script {elapsed() - press_start:4.1f} s)", last_f())
            time.sleep(0.1)
        time.sleep(1.0)
        progress.show(elapsed(), "done", last_f())
        progress.done()
        lat = np.array([x[2] for x in rec.feedback if x[1].state == "active" and np.isfinite(x[2])])
        sensor_h = rec.health.get("sensor")
        summary = {
            "duration_s": round(elapsed(), 1),
            "frames": {s: sensor_h.counters.get(f"{s}_frames", 0) for s in ("left", "right")} if sensor_h else {},
            "calibration": {"state": status.state, "duration_s": round(cal_span[1] - cal_span[0], 2),
                            "eta": {s: round(c.eta, 4) for s, c in status.sensors.items() if c.eta is not None}},
            "feedback_messages": len(rec.feedback),
            "peak_f": round(max(x[1].amplitude for x in rec.feedback), 3),
            "peak_p": round(max(x[1].p for x in rec.feedback), 4),
            "latency_frame_to_feedback_ms": {
                "p50": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
                "p99": round(float(np.percentile(lat, 99)), 2) if len(lat) else None,
                "samples": int(len(lat)),
            },
            "decode_errors": {k: h.counters.get("decode_errors", 0) for k, h in rec.health.items()},
        }
    finally:
        if rec is not None:
            rec.close()
        if session is not None:
            session.close()
        codes = group.stop()
        summary["exit_codes"] = codes
    plot_path = out / "feedback.png"
    plot(rec, plot_path, cal_span, "T2H demo: simulated DIGITs pressed three times, haptic feedback f")
    summary["plot"] = str(plot_path)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def print_summary(s: dict) -> None:
    print("\nT2H demo summary (simulated sensors and object)")
    print(f"  duration            {s['duration_s']} s")
    print("  frames published    " + ", ".join(f"{k}: {v}" for k, v in s["frames"].items()))
    c = s["calibration"]
    print(f"  calibration         {c['state']} in {c['duration_s']} s, eta " +
          ", ".join(f"{k}={v}" for k, v in c["eta"].items()))
    print(f"  peak feedback f     {s['peak_f']} (peak p {s['peak_p']})")
    lat = s["latency_frame_to_feedback_ms"]
    print(f"  frame -> feedback   p50 {lat['p50']} ms, p99 {lat['p99']} ms ({lat['samples']} samples, "
          "measured at the receiver)")
    print(f"  decode errors       {s['decode_errors']}")
    print(f"  processes exited    {s['exit_codes']}")
    print(f"  plot                {s['plot']}")


# ------------------------------------------------------------------------------------------------
# The default demo: the grape task twice, partial autonomy off and on
# ------------------------------------------------------------------------------------------------
#: The demo's simulated operator (see sim_operator.logic.PROFILES): the experienced operator's hands
#: with a light grip, which holds the grape but cannot pull it off its stem without PA.
DEMO_PROFILE = "gentle"
#: Clock speed of the default demo and of --quick (simulated s per wall s).
DEMO_SPEED, QUICK_SPEED = 2.0, 3.0
#: Rough simulated task time of each run (for the time-left estimate only) [s].
EXPECTED_SIM_S = {False: 45.0, True: 30.0}
#: Wall time to start a run's processes and to stop them again [s] (time-left estimate only).
RUN_OVERHEAD_S = 4.0
#: A run the machine disturbed (tactile feedback gone stale, robot-state gaps: other load starved the
#: processes, and the operator felt a "slip" that was the machine) is repeated, same seed, this often.
DISTURBED_REPEATS = 1


def stage(t0: float, text: str, stream=sys.stderr) -> None:
    """One progress line with the time since the demo started."""
    print(f"[{time.monotonic() - t0:5.1f} s] {text}", file=stream, flush=True)


class RunsProgress:
    """The live line during a run (the experiment runner calls :meth:`show` ten times a second):
    which run, simulated time, f, gripper opening, where the grape is, time left."""

    def __init__(self, t0: float, speed: float, stream=sys.stderr):
        self.t0, self.speed, self.stream = t0, speed, stream
        self.tty = stream.isatty()
        self.rec = None  # the experiment's Recorder, once it exists
        self.run_no = 0
        self._last = 0.0
        self.left_s = sum(EXPECTED_SIM_S.values()) / speed + 2 * RUN_OVERHEAD_S

    def begin(self, run_no: int, pa: bool) -> None:
        self.run_no = run_no
        self.left_s = sum(v for k, v in EXPECTED_SIM_S.items() if k >= pa) / self.speed + (3 - run_no) * RUN_OVERHEAD_S
        self._run_t0 = time.monotonic()

    def grape(self) -> str:
        r = self.rec
        if r is None:
            return ""
        with r.lock:
            if r.t_end is not None:
                return "in the bowl"
            if r.dropped:
                return "SLIPPED OUT"
            if r.slipping:
                return "sliding"
            return "held" if r.held else "not held"

    def show(self, spec, sim_s: float, f: float, width: float | None) -> None:
        el = time.monotonic() - self.t0
        left = max(0.0, self.left_s - (time.monotonic() - self._run_t0))
        w = f"{width * 1000:5.1f} mm" if width is not None else "   -    "
        line = (f"[{el:5.1f} s] run {self.run_no}/2 PA {'on ' if spec.pa else 'off'}  t={sim_s:5.1f} s  "
                f"f={f:4.2f} {'|' * int(f * 10):<10} opening {w}  grape {self.grape():<11} about {left:3.0f} s left")
        if self.tty:
            self.stream.write("\r" + line)
            self.stream.flush()
        elif el - self._last >= 5.0:
            self._last = el
            print(line, file=self.stream, flush=True)

    def end(self) -> None:
        if self.tty:
            self.stream.write("\r" + " " * 110 + "\r")
            self.stream.flush()


def disturbance(res) -> str:
    """What the machine did to a run ('' = nothing): stale tactile feedback, robot-state gaps."""
    parts = []
    if res.stale_feedback:
        parts.append(f"tactile feedback stale {res.stale_feedback}x while the grape was held")
    if res.stalls:
        parts.append(f"{res.stalls} robot-state gaps (longest {res.max_gap_s:.2f} s)")
    return ", ".join(parts)


def needed_grip_n(obj: str) -> float | None:
    """The grip force [N] at which the fingers' friction (2 mu F) can pull an attached object off its
    stem / out of its port (the attachment's pull plus the weight); None for a free object."""
    from t2h.services.sim import objects

    spec = objects.get(obj)
    if not spec.attached_at_start:
        return None
    return (spec.detach_n + spec.weight_n) / (2.0 * spec.friction)


def run_pa_demo(out: Path, seed: int = 0, speed: float = DEMO_SPEED, obj: str = "grape",
                profile: str = DEMO_PROFILE) -> dict:
    """The task twice with the same operator and seed, partial autonomy off then on; every service is
    its own process (the experiment's runner: router, sensor(sim), haptics; per run autonomy,
    commander(kinematic), world, sim-operator). Writes ``summary.json``, ``trace.json`` and the figure."""
    from t2h.services.sim import objects

    from .demo_story import outcome, plot_runs, task_steps
    from .experiment.protocol import RunSpec
    from .experiment.runner import Experiment, RunnerConfig
    from .sim_operator.logic import get_profile

    t0 = time.monotonic()
    prof = get_profile(profile)
    cfg = RunnerConfig(speed=speed, out=out, seed=seed, variation=0.0, max_run_s=120.0)
    progress = RunsProgress(t0, speed)
    lat_ms: list[float] = []
    health: dict[str, Health] = {}
    runs: dict[str, dict] = {}
    traces: dict[str, dict] = {}

    def on_feedback(m: HapticFeedback, now_ns: int) -> None:
        if m.state == "active" and m.frame_stamps_ns:
            lat_ms.append((now_ns - max(m.frame_stamps_ns.values())) / 1e6 / speed)  # wall ms

    def on_health(h: Health, _t: float) -> None:
        health[h.service] = h

    stage(t0, "starting the Zenoh router, the sensor service (two simulated DIGITs) and the haptics service")
    with Experiment(cfg, progress) as exp:
        progress.rec = exp.rec
        if speed <= 1.0:  # the session as MCAP (docs/recording.md); a faster clock would outrun the recorder
            exp.group.start("record", ["record", str(out / "session.mcap"), "--set", "record.overwrite=true"])
        stage(t0, "tactile feedback from both sensors is live")
        # Arrival on the experiment's simulated clock, which stamps the frames.
        cols = [Collector(exp.session, keys.haptic_feedback(ROBOT), HapticFeedback, keep=1, on_message=on_feedback,
                          clock=exp.clock.now_ns),
                Collector(exp.session, keys.health_all(ROBOT), Health, keep=1, on_message=on_health)]
        try:
            for i, pa in enumerate((False, True)):
                k = "on" if pa else "off"
                stage(t0, f"run {i + 1}/2, partial autonomy {k.upper()}: starting autonomy "
                          f"({'enabled' if pa else 'disabled'}), commander, world ({obj}) and the operator")
                spec = RunSpec(i, obj, profile, "experienced" if prof.experienced else "non-experienced", pa, 0, seed)
                repeats = 0
                while True:
                    progress.begin(i + 1, pa)
                    health.pop("commander", None)  # this run's commander reports its own counters
                    res = exp.run(spec, keep_trace=True)
                    progress.end()
                    disturbed = disturbance(res)
                    if not disturbed or repeats == DISTURBED_REPEATS or res.error and not res.operator:
                        break
                    repeats += 1
                    stage(t0, f"run {i + 1}/2: the machine disturbed it ({disturbed}); repeating it, same seed")
                tr = traces[k] = exp.traces[f"{obj}/{k}"]
                t_last = max([*tr["t_s"], *tr["object_t_s"], 0.0])
                steps = task_steps(res.operator.get("events", []), t_last)
                tr["steps"] = [s.__dict__ for s in steps]
                runs[k] = {
                    "pa": pa, "result": res.operator.get("result", res.error or "no result"),
                    "completed": res.success,
                    # the harness's own trouble (a process died, no result), not the operator's outcome
                    "error": "" if res.error.startswith("operator:") else res.error,
                    "duration_s": None if res.duration_s is None else round(res.duration_s, 1),
                    "drops": res.drops, "slips": res.slips, "tightens": res.tightens,
                    # the commander applies a tightening only while the operator is not driving the gripper
                    "tightens_applied": (health["commander"].counters.get("tighten_applied")
                                         if "commander" in health else None),
                    "slip_onsets": res.slip_onsets, "regrips": int(res.operator.get("regrips", 0)),
                    "max_slide_mm": round(max(tr["slide_m"] or [0.0]) * 1000, 1),
                    "min_opening_cm": None if res.min_opening_m is None else round(res.min_opening_m * 100, 2),
                    "max_grip_force_n": res.max_force_n, "damaged": res.damaged,
                    "slips_while_closing": sum(1 for t in tr["slip_events_s"]
                                               if any(s.name == "close" and s.t0_s <= t < s.t1_s for s in steps)),
                    "wall_s": round(res.wall_s, 1), "exit_codes": res.exit_codes,
                    "repeats": repeats, "disturbed": disturbance(res),
                }
                runs[k]["outcome"] = tr["outcome"] = outcome(pa, runs[k])
                stage(t0, f"run {i + 1}/2, partial autonomy {k.upper()}: {runs[k]['outcome']}"
                          + (f" ({runs[k]['duration_s']} s)" if runs[k]["duration_s"] is not None else ""))
        finally:
            for c in cols:
                c.close()
        stage(t0, "stopping the router, sensor and haptics")
        codes = exp.close()
    lat = np.array(lat_ms)
    spec = objects.get(obj)
    summary = {
        "scenario": (f"The {obj} task twice by the same simulated operator ('{profile}': {prof.description}) and "
                     f"seed {seed}, partial autonomy off then on; clock {speed:g}x real time. SIMULATION"),
        "object": obj, "profile": profile, "seed": seed, "speed": speed,
        "runs": runs,
        "latency_frame_to_feedback_ms": {
            "p50": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
            "p99": round(float(np.percentile(lat, 99)), 2) if len(lat) else None,
            "samples": int(len(lat)),
        },
        "decode_errors": sum(h.counters.get("decode_errors", 0) for h in health.values()),
        "exit_codes": {**{f"{k}_{n}": c for k, r in runs.items() for n, c in r["exit_codes"].items()}, **codes},
    }
    stage(t0, "drawing the figure")
    title = (f"SIMULATION (not the paper's measurement): the {obj} task by the simulated '{profile}' operator, "
             f"same seed, partial autonomy off (left) and on (right)")
    fig = plot_runs(traces, out / "demo.png", title, needed_grip_n(obj), spec.slip_limit_m)
    summary["figure"] = str(fig)
    summary["wall_s"] = round(time.monotonic() - t0, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "trace.json").write_text(json.dumps(traces) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _cell(v, unit: str = "", none: str = "-") -> str:
    return none if v is None else f"{v}{unit}"


def print_pa_summary(s: dict) -> None:
    off, on = s["runs"].get("off"), s["runs"].get("on")
    print(f"\nT2H demo summary. SIMULATION: simulated operator, sensors, robot and {s['object']}; not the "
          f"paper's measurements.\n{textwrap.fill(s['scenario'].rsplit('. SIMULATION', 1)[0] + '.', 100)}\n")
    for k, r in (("OFF", off), ("ON", on)):
        if r is not None:
            took = f" after {r['duration_s']} s" if r["duration_s"] is not None and r["result"] == "placed" else ""
            text = r["outcome"].replace(", placed", ", placed" + took, 1) if took else r["outcome"]
            print(f"  partial autonomy {k + ':':<4} {text}")
            if r["disturbed"]:
                print(f"    (disturbed by other load on this machine: {r['disturbed']}; the numbers measure the "
                      "machine as much as the task)")
    rows = [
        ("task time (simulated)", lambda r: _cell(r["duration_s"], " s", "not completed")),
        ("slipped out of the fingers", lambda r: f"{r['drops']} time{'s' if r['drops'] != 1 else ''}"),
        ("PA slip detections", lambda r: (f"{r['slips']}" + (f" ({r['slips_while_closing']} while closing)"
                                                               if r["slips_while_closing"] else "")) if r["pa"] else "-"),
        ("PA tightenings (1 mm each)", lambda r: (f"{r['tightens']} asked, {_cell(r['tightens_applied'])} applied"
                                                  if r["pa"] else "-")),
        ("operator's own regrips", lambda r: f"{r['regrips']}"),
        ("min. gripper opening", lambda r: _cell(r["min_opening_cm"], " cm")),
        ("max. grip force", lambda r: f"{r['max_grip_force_n']:.2f} N" + (" DAMAGED" if r["damaged"] else "")),
    ]
    width = max(len(n) for n, _ in rows) + 2
    cells = [(name, fn(off) if off else "-", fn(on) if on else "-") for name, fn in rows]
    colw = max(len("PA off"), *(len(c[1]) for c in cells)) + 4
    print(f"\n  {'':{width}}{'PA off':<{colw}}PA on")
    for name, a, b in cells:
        print(f"  {name:<{width}}{a:<{colw}}{b}")
    lat = s["latency_frame_to_feedback_ms"]
    print(f"\n  frame -> feedback latency: p50 {lat['p50']} ms, p99 {lat['p99']} ms ({lat['samples']} samples, "
          "measured at the receiver)")
    if on and on["slips_while_closing"]:
        print("  A slip detection while closing is Algorithm 3 reacting to the growing contact: it takes its\n"
              "  reference at first touch on both sensors, and the contact grows until the operator stops closing.")
    print(f"  figure: {s['figure']}   summary: {Path(s['figure']).parent / 'summary.json'}   "
          f"({s['wall_s']} s wall)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h demo", description=(
        "The whole T2H loop on simulated hardware, every service its own process: the simulated operator\n"
        "does the paper's grape task twice with the same seed, partial autonomy off then on, and the demo\n"
        "draws both runs side by side (f, gripper opening, grip force, slide in the fingers, task phases,\n"
        "slip detections and tightenings). About a minute. It is a simulation.\n"
        "--tactile runs the first, tactile-only demo (sensor + haptics + a scripted press)."),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="out/demo", help="folder for the figure, summary.json, trace.json and logs")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensors, object and operator")
    p.add_argument("--tactile", action="store_true", help="the tactile-only demo (three presses, about a minute)")
    p.add_argument("--quick", action="store_true",
                   help=f"shorter: the two runs at clock speed {QUICK_SPEED:g} / two shallow presses")
    p.add_argument("--speed", type=float, default=None,
                   help=f"clock speed factor of the two runs (default {DEMO_SPEED:g}; 1 = real time)")
    p.add_argument("--object", default="grape", help="object of the two runs (one of the nine)")
    p.add_argument("--profile", default=DEMO_PROFILE, help="the simulated operator (see t2h sim-operator --help)")
    args = p.parse_args(argv)
    out = Path(args.out)
    print("t2h demo: " + ("the tactile loop: simulated DIGITs pressed three times (SIMULATION)" if args.tactile else
                          f"the {args.object} task twice, partial autonomy off then on (SIMULATION; about "
                          f"{'half ' if args.quick else ''}a minute)"), file=sys.stderr, flush=True)
    try:
        if args.tactile:
            summary = run_tactile_demo(out, seed=args.seed, quick=args.quick)
        else:
            from t2h.services.sim import objects

            from .sim_operator.logic import PROFILES
            if args.object not in objects.NAMES:
                p.error(f"--object: one of {', '.join(objects.NAMES)}")
            if args.profile not in PROFILES:
                p.error(f"--profile: one of {', '.join(PROFILES)}")
            speed = args.speed if args.speed is not None else (QUICK_SPEED if args.quick else DEMO_SPEED)
            if not 0 < speed <= 10:
                p.error("--speed must be in (0, 10]")
            summary = run_pa_demo(out, seed=args.seed, speed=speed, obj=args.object, profile=args.profile)
    except KeyboardInterrupt:
        print("\ninterrupted; every process stopped", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"\nt2h demo failed: {exc}", file=sys.stderr)
        return 1
    if args.tactile:
        print_summary(summary)
        bad = {k: v for k, v in summary["exit_codes"].items() if v not in (0, None)}
        failed = False
    else:
        print_pa_summary(summary)
        bad = {k: v for k, v in summary["exit_codes"].items() if v not in (0, None)}
        failed = any(r["error"] for r in summary["runs"].values())
        for k, r in summary["runs"].items():
            if r["error"]:
                print(f"run PA {k}: {r['error']}", file=sys.stderr)
    if bad:
        print("processes that did not exit cleanly: " + ", ".join(f"{k} (code {v})" for k, v in bad.items()),
              file=sys.stderr)
    return 1 if bad or failed else 0
