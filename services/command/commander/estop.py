"""``t2h commander estop [--reset] [--reason TEXT]``: engage (or reset) the E-stop of a running commander.

A one-shot client, not a service: it asks the commander's E-stop queryable (``t2h/<robot>/robot/estop``)
once, prints the robot state the commander answers with, and exits 0 when the E-stop is now what
was asked for, 1 otherwise (no commander answered, or it did not change).
"""
from __future__ import annotations

from t2h.schemas import keys
from t2h.schemas.messages import EStop, RobotState
from t2h.services.runtime.cli import ask, parse_settings, settings_parser, setup_logging, tool_header

from .config import CommanderSettings


def main(argv: list[str]) -> int:
    parser = settings_parser("t2h commander estop", "Engage (or --reset) the E-stop of a running commander.",
                             CommanderSettings, "commander")
    parser.add_argument("--reset", action="store_true", help="release the latched E-stop instead of engaging it")
    parser.add_argument("--reason", default="t2h commander estop", help="why (shown in the commander's log)")
    parser.add_argument("--timeout-s", type=float, default=3.0, help="how long to wait for the commander's reply")
    args, settings = parse_settings(parser, CommanderSettings, argv)
    setup_logging(settings.log_level)
    msg = EStop(header=tool_header("estop_cli"), engage=not args.reset, reason=args.reason[:200])
    st = ask("t2h commander estop", settings, keys.estop(settings.robot), msg, RobotState, args.timeout_s, who="commander")
    if st is None:
        return 1
    print(f"commander: mode={st.mode} estop={st.estop} position_m={tuple(round(p, 4) for p in st.position_m)}")
    return 0 if st.estop == (not args.reset) else 1
