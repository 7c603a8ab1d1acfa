"""``t2h inspect FILE``: what an MCAP recording holds (the same as ``t2h record --info FILE``)."""
from __future__ import annotations

import argparse

from t2h.services.recorder.info import report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h inspect", description="Streams, counts, duration, rates, gaps and "
                                "metadata of an MCAP recording (also a truncated one).")
    p.add_argument("file", help="an MCAP file written by `t2h record`")
    p.add_argument("--json", action="store_true", help="as JSON")
    args = p.parse_args(argv)
    return report(args.file, as_json=args.json)
