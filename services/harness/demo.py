"""``t2h demo``: the tactile-to-haptic loop on simulated hardware, as separate processes.

Starts a Zenoh router, the sensor service (sim driver, two DIGIT-like gels), the haptics service
and a scripted press-and-release of a simulated object (three presses of growing depth), each as
its own ``t2h`` process on loopback. It calibrates through the haptics service's queryable (as a
script would), shows progress while it runs, finishes by itself in about a minute, prints a
summary (frames, calibration, peak f, frame-to-feedback latency p50/p99 measured at the
receiver) and writes a plot of f over time.
"""
from __future__ import annotations

import argparse
import json
import sys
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


def run_loop_demo(out: Path, seed: int = 0, speed: float = 1.0, obj: str = "grape", pa: bool = True) -> dict:
    """The whole teleoperation loop: one run of the paper's task by the scripted experienced operator.

    Every service is its own process over Zenoh (the experiment's runner: router, sensor(sim),
    haptics, autonomy, commander(kinematic), world, operator); the demo adds a listener for the
    latency figures and the services' health.
    """
    from .experiment.plots import plot_feedback
    from .experiment.progress import Progress as RunProgress
    from .experiment.protocol import RunSpec, run_seed
    from .experiment.runner import Experiment, RunnerConfig

    cfg = RunnerConfig(speed=speed, out=out, seed=seed, variation=0.0)
    spec = RunSpec(0, obj, "experienced", "experienced", pa, 0, run_seed(seed, obj, "experienced", pa, 0))
    progress = RunProgress(1)
    lat_ms: list[float] = []
    health: dict[str, Health] = {}

    def on_feedback(m: HapticFeedback, now_ns: int) -> None:
        if m.state == "active" and m.frame_stamps_ns:
            lat_ms.append((now_ns - max(m.frame_stamps_ns.values())) / 1e6 / speed)  # wall ms

    def on_health(h: Health, _t: float) -> None:
        health[h.service] = h

    with Experiment(cfg, progress) as exp:
        if speed <= 1.0:  # the session as MCAP (docs/recording.md); a faster clock would outrun the recorder
            exp.group.start("record", ["record", str(out / "session.mcap"), "--set", "record.overwrite=true"])
        # Arrival on the experiment's simulated clock, which stamps the frames.
        cols = [Collector(exp.session, keys.haptic_feedback(ROBOT), HapticFeedback, keep=1, on_message=on_feedback,
                          clock=exp.clock.now_ns),
                Collector(exp.session, keys.health_all(ROBOT), Health, keep=1, on_message=on_health)]
        try:
            result = exp.run(spec, keep_trace=True)
        finally:
            for c in cols:
                c.close()
        progress.finished(result)
        traces = dict(exp.traces)
        codes = exp.close()
    lat = np.array(lat_ms)
    summary = {
        "scenario": f"{obj}, scripted experienced operator, partial autonomy {'on' if pa else 'off'} (SIMULATION)",
        "success": result.success,
        "result": result.operator.get("result", result.error or "?"),
        "duration_s": None if result.duration_s is None else round(result.duration_s, 1),
        "min_opening_cm": None if result.min_opening_m is None else round(result.min_opening_m * 100, 2),
        "slips": result.slips,
        "drops": result.drops,
        "damaged": result.damaged,
        "max_grip_force_n": result.max_force_n,
        "wall_s": round(result.wall_s, 1),
        "latency_frame_to_feedback_ms": {
            "p50": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
            "p99": round(float(np.percentile(lat, 99)), 2) if len(lat) else None,
            "samples": int(len(lat)),
        },
        "haptics_latency_ms": {k: round(v, 2) for k, v in (health["haptics"].latency_ms.items()
                                                           if "haptics" in health else {})},
        "decode_errors": {k: h.counters.get("decode_errors", 0) for k, h in health.items()},
        "exit_codes": {**result.exit_codes, **codes},
    }
    plot_path = plot_feedback(traces, out / "feedback.png", obj=obj)
    summary["plot"] = str(plot_path) if plot_path else None
    out.mkdir(parents=True, exist_ok=True)
    (out / "trace.json").write_text(json.dumps(traces) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def print_loop_summary(s: dict) -> None:
    print(f"\nT2H demo summary: {s['scenario']}")
    print(f"  result              {s['result']} ({'success' if s['success'] else 'NOT completed'})")
    print(f"  duration            {s['duration_s']} s (task time, simulated clock; {s['wall_s']} s wall)")
    print(f"  min gripper opening {s['min_opening_cm']} cm")
    print(f"  #slip (PA)          {s['slips']}   drops {s['drops']}")
    print(f"  damage              {'DAMAGED' if s['damaged'] else 'no damage'} (max grip force {s['max_grip_force_n']} N)")
    lat = s["latency_frame_to_feedback_ms"]
    print(f"  frame -> feedback   p50 {lat['p50']} ms, p99 {lat['p99']} ms ({lat['samples']} samples, at the receiver)")
    if s["haptics_latency_ms"]:
        print(f"  haptics (health)    {s['haptics_latency_ms']}")
    print(f"  decode errors       {s['decode_errors']}")
    print(f"  processes exited    {s['exit_codes']}")
    print(f"  plot                {s['plot']}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h demo", description=(
        "The whole T2H loop on simulated hardware, every service its own process: the scripted experienced\n"
        "operator picks the grape with partial autonomy on; summary and feedback plot at the end.\n"
        "--tactile runs the first, tactile-only demo (sensor + haptics + a scripted press)."),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="out/demo", help="folder for the plot, summary.json and process logs")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensors, object and operator")
    p.add_argument("--tactile", action="store_true", help="the tactile-only demo (three presses, about a minute)")
    p.add_argument("--quick", action="store_true", help="shorter: the loop at speed 3 / two shallow presses")
    p.add_argument("--speed", type=float, default=None, help="clock speed factor of the loop demo (default 1)")
    p.add_argument("--object", default="grape", help="object of the loop demo (one of the nine)")
    p.add_argument("--no-pa", action="store_true", help="loop demo without partial autonomy")
    args = p.parse_args(argv)
    out = Path(args.out)
    try:
        if args.tactile:
            summary = run_tactile_demo(out, seed=args.seed, quick=args.quick)
        else:
            from t2h.services.sim import objects
            try:
                objects.get(args.object)
            except ValueError as exc:
                p.error(str(exc))
            speed = args.speed if args.speed is not None else (3.0 if args.quick else 1.0)
            if not 0 < speed <= 100:
                p.error("--speed must be in (0, 100]")
            summary = run_loop_demo(out, seed=args.seed, speed=speed, obj=args.object, pa=not args.no_pa)
    except KeyboardInterrupt:
        print("\ninterrupted; every process stopped", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"\nt2h demo failed: {exc}", file=sys.stderr)
        return 1
    if args.tactile:
        print_summary(summary)
    else:
        print_loop_summary(summary)
    bad = {k: v for k, v in summary["exit_codes"].items() if v not in (0, None)}
    if bad:
        print(f"processes that did not exit cleanly: {bad}", file=sys.stderr)
    return 1 if bad or not summary.get("success", True) else 0
