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

DESCRIPTION = "``t2h experiment``: the paper's Section V experiment, in simulation, every service its own process."


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="t2h experiment", description=DESCRIPTION,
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
