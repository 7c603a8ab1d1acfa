"""``t2h bench``: the touch path measured, each figure beside a baseline measured in the same run.

    t2h bench                      # everything (about 15 minutes on a 2-core machine)
    t2h bench kernel latency       # some of them
    t2h bench --quick              # a smoke run for CI: checks that every benchmark works, no figure asserted
    t2h bench --img docs/img       # also write the plots the README shows there

Benchmarks: ``kernel`` (Algorithm 1 per frame, QVGA and VGA, vs the float reference and the
memory-bandwidth floor), ``latency`` (frame -> feedback, frame -> haptic frame on the bridge's
socket, controller -> command, each beside the bare Zenoh floor with the same hops and payload
sizes, alternating), ``cpu`` (haptics CPU per frame as a user measures it, the autonomy idle),
``scaling`` (2..32 sensors at QVGA 60 Hz and 2 at VGA 30 Hz: rate, drops, latency, CPU; the
saturation point), ``services`` (CPU and memory of every service of ``t2h up --sim``, idle and
during a grasp), ``hostile`` (memory of every service under a garbage flood, the JPEG bomb).

Prints a table, writes ``<out>/results.json`` (every figure, the machine, its load average at each
measurement) and the plots (``<out>/*.png``). Where a target is missed the results say so and why.
"""
from __future__ import annotations

import argparse
import importlib
import json
import shutil
import sys
import time
import traceback
from pathlib import Path

BENCHES = ("kernel", "latency", "cpu", "scaling", "services", "hostile")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h bench", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("names", nargs="*", metavar="NAME", help=f"benchmarks to run (default: all of {', '.join(BENCHES)})")
    p.add_argument("--quick", action="store_true", help="smoke run: every benchmark, tiny windows, no figure asserted")
    p.add_argument("--out", default="out/bench", help="folder for results.json, the plots and the logs")
    p.add_argument("--img", default=None, help="also copy the plots into this folder (docs/img for the README)")
    args = p.parse_args(argv)
    names = args.names or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        p.error(f"unknown benchmark(s) {unknown}; choose from {list(BENCHES)}")
    from . import report
    from .common import machine

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    info = machine()
    label = f"{info['cores']} cores, {info['cpu']}, load {info['loadavg'][0]}"
    results: dict = {"machine": info, "quick": args.quick, "command": "t2h bench " + " ".join(argv or sys.argv[1:]),
                     "started": time.strftime("%Y-%m-%d %H:%M:%S"), "results": {}}
    rows: list[tuple[str, str, str]] = []
    plots: list[Path] = []
    failed = []
    for name in names:
        print(f"== {name} (load {machine()['loadavg']})", file=sys.stderr, flush=True)
        mod = importlib.import_module(f"t2h.bench.{name}")
        try:
            res = mod.run(quick=args.quick, **({} if name == "kernel" else {"log_dir": str(out / "logs" / name)}))
        except Exception as exc:  # one broken benchmark must not hide the others' figures
            traceback.print_exc()
            failed.append(name)
            results["results"][name] = {"error": f"{type(exc).__name__}: {exc}"}
            continue
        results["results"][name] = res
        rows += mod.rows(res)
        plot = {"scaling": report.plot_scaling, "hostile": report.plot_hostile, "latency": report.plot_latency}.get(name)
        if plot is not None:
            path = plot(res, out / f"{name}.png", label)
            if path is not None:
                plots.append(path)
    results["missed"] = {n: r["missed"] for n, r in results["results"].items() if isinstance(r, dict) and r.get("missed")}
    results["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    results["loadavg_end"] = machine()["loadavg"]
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    print(report.table(rows))
    for n, why in results["missed"].items():
        print(f"target missed ({n}): {why}")
    if args.img:
        img = Path(args.img)
        img.mkdir(parents=True, exist_ok=True)
        for path in plots:
            shutil.copy(path, img / f"bench_{path.name}")
    print(f"results: {out / 'results.json'}; plots: {', '.join(str(x) for x in plots) or 'none'}",
          file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
