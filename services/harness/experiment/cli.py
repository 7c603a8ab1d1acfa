"""``t2h experiment`` on the command line: select the runs, run them, write and print the report."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from t2h.services.sim import objects

from .plots import plot_feedback
from .progress import Progress
from .protocol import SIM_NOTE, build_protocol
from .report import aggregate, format_table, write_outputs
from .runner import RunnerConfig, check_speed, run_protocol

DESCRIPTION = "The paper's Section V experiment, in simulation, every service its own process."


def bounded(kind: type, lo: float | None = None, hi: float | None = None, lo_open: bool = False):
    """An argparse type: ``kind`` within [lo, hi] ((lo, hi] with ``lo_open``); a plain error otherwise."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text}") from None
        if v != v or (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi):
            low = "" if lo is None else (f"> {lo:g}" if lo_open else f">= {lo:g}")
            high = "" if hi is None else f"<= {hi:g}"
            raise argparse.ArgumentTypeError(f"must be {' and '.join(x for x in (low, high) if x)}, got {text}")
        return v
    return parse


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="t2h experiment", description=DESCRIPTION,
                                epilog="`t2h sim-operator --help`: the simulated operator process on its own.\n\n"
                                + SIM_NOTE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default=",".join(objects.NAMES),
                   help="comma-separated objects (default: all nine; paper: the nine)")
    p.add_argument("--runs", type=bounded(int, 1, 100), default=None,
                   help="runs per (operator, PA) cell (paper: 3 experienced, 2 non-experienced)")
    p.add_argument("--quick", action="store_true", help="the experienced operator only, one run per object with and without PA")
    p.add_argument("--speed", type=bounded(float, 0, 100, lo_open=True), default=5.0,
                   help="clock speed factor (simulated s per wall s; paper: 1, real time)")
    p.add_argument("--fps", type=bounded(float, 0, 240, lo_open=True), default=60.0,
                   help="simulated DIGIT frame rate [Hz] (paper: 60)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the protocol")
    p.add_argument("--variation", type=bounded(float, 0, 0.5), default=0.05,
                   help="object-to-object spread of width, stiffness, mass, friction [-]")
    p.add_argument("--max-run-s", type=bounded(float, 0, 3600, lo_open=True), default=180.0,
                   help="simulated seconds before an operator gives up [s]")
    p.add_argument("--out", default="out/experiment", help="folder for the table, runs, figure and logs")
    p.add_argument("--check-speed", action="store_true",
                   help="run the selected runs at speed 1 and at --speed and report the differences (use a small subset)")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.objects.split(",") if n.strip()]
    if not names:
        p.error(f"--objects: name at least one of {', '.join(objects.NAMES)}")
    unknown = [n for n in names if n not in objects.NAMES]
    if unknown:
        p.error(f"--objects: unknown {', '.join(unknown)}; one of {', '.join(objects.NAMES)}")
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
    print(f"table: {paths['csv']} (plain CSV), {paths['json']} (with the note), {paths['txt']}; runs: {paths['runs']}; "
          f"figure: {fig or '(no grape runs)'}")
    return 0
