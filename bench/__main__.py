"""``t2h bench``: benchmarks, each measured as a ratio against a baseline in the same run.

    t2h bench                 # every benchmark
    t2h bench kernel          # Algorithm 1 kernel vs the float implementation
    t2h bench pipeline        # sensor -> haptics -> feedback latency over Zenoh, processes on loopback

Results are printed and written to out/bench/<name>.json.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

BENCHES = {
    "kernel": "bench.kernel",
    "pipeline": "bench.pipeline",
}


def main(argv: list[str] | None = None) -> int:
    import importlib

    p = argparse.ArgumentParser(prog="t2h bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("names", nargs="*", choices=[[]] + list(BENCHES) if False else None, help=f"any of {list(BENCHES)}")
    p.add_argument("--out", default="out/bench", help="folder for the JSON results")
    args = p.parse_args(argv)
    names = args.names or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        p.error(f"unknown benchmark(s) {unknown}; choose from {list(BENCHES)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        print(f"== {name}", file=sys.stderr)
        res = importlib.import_module(BENCHES[name]).main([])
        (out / f"{name}.json").write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
