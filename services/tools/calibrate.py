"""``t2h calibrate``: ask a running haptics service to calibrate, show progress, report the result.

The same request the operator's B button sends, as a Zenoh query on ``t2h/<robot>/haptics/calibrate``
(the haptics service answers when the calibration is over). While it waits, the command follows the
calibration status stream and prints progress. Keep the sensors untouched meanwhile.

Exit status: 0 calibrated, 1 failed / no haptics service answered, 2 bad settings.
"""
from __future__ import annotations

import argparse
import sys

from t2h.schemas import keys
from t2h.schemas.messages import CalibrationRequest, CalibrationStatus
from t2h.services.runtime.cli import ask, parse_settings, settings_parser, tool_header, tool_session
from t2h.services.runtime.collect import Collector
from t2h.services.runtime.config import ServiceSettings


def build_parser() -> argparse.ArgumentParser:
    p = settings_parser("t2h calibrate",
                        "Ask the haptics service to (re)take reference images and noise thresholds, and wait.",
                        ServiceSettings, None)
    p.add_argument("--sensors", nargs="*", default=[], help="sensor ids to calibrate (default: all)")
    p.add_argument("--timeout", type=float, default=30.0, help="give up after this many seconds [s]")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def render_progress(st: CalibrationStatus) -> str:
    width = 30
    done = int(round(st.progress * width))
    per = " ".join(f"{sid}:{sc.frames}" for sid, sc in sorted(st.sensors.items()) if sc.state == "calibrating")
    return f"[{'#' * done}{'.' * (width - done)}] {st.progress * 100:5.1f}% {st.state} {per}"


def main(argv: list[str] | None = None) -> int:
    args, settings = parse_settings(build_parser(), ServiceSettings, argv)
    req = CalibrationRequest(header=tool_header("t2h_calibrate"), sensors=list(args.sensors), reason="t2h calibrate")
    tty = sys.stderr.isatty()
    shown: list[CalibrationStatus] = []

    def show_progress(status: Collector[CalibrationStatus]) -> None:
        st = status.last()
        if st is None or args.quiet or (shown and st is shown[-1]):
            return
        line = render_progress(st)
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
        shown[:] = [st]

    with tool_session("t2h calibrate", settings, min(args.timeout, 5.0)) as session, \
            Collector(session, keys.calibration_status(settings.robot), CalibrationStatus, keep=1) as status:
        result = ask("t2h calibrate", settings, keys.calibrate(settings.robot), req, CalibrationStatus, args.timeout,
                     who="haptics service", while_waiting=lambda: show_progress(status), session=session)
    if tty and shown:
        print(file=sys.stderr)
    if result is None:
        return 1
    etas = ", ".join(f"{sid} eta={sc.eta:.4f}" for sid, sc in sorted(result.sensors.items()) if sc.eta is not None)
    # the haptics service's message repeats the etas when all went well; it says why otherwise
    why = "" if result.state == "calibrated" else f"; {result.message}"
    print(f"calibration {result.calibration_id}: {result.state}; {etas}{why}")
    return 0 if result.state == "calibrated" else 1


if __name__ == "__main__":
    sys.exit(main())
