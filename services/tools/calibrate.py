"""``t2h calibrate``: ask a running haptics service to calibrate, show progress, report the result.

The same request the operator's B button sends, as a Zenoh query on ``t2h/<robot>/haptics/calibrate``
(the haptics service answers when the calibration is over). While it waits, the command follows the
calibration status stream and prints progress. Keep the sensors untouched meanwhile.

Exit status: 0 calibrated, 1 failed / no haptics service answered, 2 bad settings.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, decode
from t2h.schemas.messages import CalibrationRequest, CalibrationStatus, Header
from t2h.services.runtime.cli import parse_settings, settings_parser, tool_session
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
    req = CalibrationRequest(header=Header(seq=0, stamp_ns=time.time_ns(), source="t2h_calibrate"),
                             sensors=list(args.sensors), reason="t2h calibrate")
    last: list[CalibrationStatus] = []
    lock = threading.Lock()

    def on_status(sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), CalibrationStatus)
        except DecodeError:
            return
        with lock:
            last[:] = [st]

    tty = sys.stderr.isatty()
    with tool_session("t2h calibrate", settings, min(args.timeout, 5.0)) as session:
        sub = session.declare_subscriber(keys.calibration_status(settings.robot), on_status)
        replies = session.get(keys.calibrate(settings.robot), payload=req.encode(), timeout=args.timeout)
        result: CalibrationStatus | None = None
        error = ""
        done = threading.Event()

        def collect() -> None:
            nonlocal result, error
            for r in replies:
                if r.ok is not None:
                    try:
                        result = decode(r.ok.payload.to_bytes(), CalibrationStatus)
                    except DecodeError as exc:
                        error = f"undecodable reply: {exc}"
                    break
                error = "error reply from the haptics service"
            done.set()

        t = threading.Thread(target=collect, daemon=True)
        t.start()
        shown = None
        while not done.wait(0.2):
            with lock:
                st = last[0] if last else None
            if st is not None and st is not shown and not args.quiet:
                line = render_progress(st)
                print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
                shown = st
        if tty and shown is not None:
            print(file=sys.stderr)
        sub.undeclare()
    if result is None:
        print(f"t2h calibrate: {error or 'no haptics service answered within the timeout'} "
              f"(robot {settings.robot!r}; is `t2h haptics` running on the same router?)", file=sys.stderr)
        return 1
    etas = ", ".join(f"{sid} eta={sc.eta:.4f}" for sid, sc in sorted(result.sensors.items()) if sc.eta is not None)
    print(f"calibration {result.calibration_id}: {result.state}; {etas}; {result.message}")
    return 0 if result.state == "calibrated" else 1


if __name__ == "__main__":
    sys.exit(main())
