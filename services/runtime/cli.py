"""Command-line plumbing shared by every ``t2h <service>`` subcommand."""
from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Callable

from t2h.schemas.messages import Header

from .config import ConfigError, describe, load_settings

LOG_FORMAT = "%(asctime)s %(levelname).1s %(name)s: %(message)s"


def setup_logging(level: str = "info") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format=LOG_FORMAT, stream=sys.stderr,
                        force=True)


def settings_parser(prog: str, description: str, settings_cls, section: str | None) -> argparse.ArgumentParser:
    where = f"[{section}] table of" if section else "top level of"
    epilog = (
        "Configuration: a TOML file (--config, or $T2H_CONFIG; keys at the top level and in the\n"
        f"{where} the file), environment variables T2H_<KEY> with __ between levels\n"
        "(T2H_ZENOH__MODE=client), and --set key=value (highest precedence).\n\n"
        "Options (key = default  (type)  meaning [unit] (paper value)):\n" + "\n".join(describe(settings_cls))
    )
    p = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=os.environ.get("T2H_CONFIG"), help="TOML configuration file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one option (repeatable), e.g. --set haptics.alpha=500")
    p.add_argument("--print-config", action="store_true", help="print the effective configuration and exit")
    return p


def parse_settings(parser: argparse.ArgumentParser, settings_cls, argv: list[str] | None):
    args = parser.parse_args(argv)
    try:
        settings = load_settings(settings_cls, args.config, args.overrides)
    except ConfigError as exc:
        parser.exit(2, f"{parser.prog}: {exc}\n")
    return args, settings


def run_service(prog: str, description: str, settings_cls, service_factory: Callable, section: str | None,
                argv: list[str] | None) -> int:
    parser = settings_parser(prog, description, settings_cls, section)
    args, settings = parse_settings(parser, settings_cls, argv)
    if args.print_config:
        print(settings.model_dump_json(indent=2))
        return 0
    setup_logging(settings.log_level)
    try:
        service = service_factory(settings)
    except (ValueError, OSError) as exc:  # e.g. a camera that cannot be opened: say so plainly
        logging.getLogger("t2h").error("%s: %s", prog, exc)
        return 2
    return service.run_forever()


def tool_session(prog: str, settings, timeout_s: float):
    """The Zenoh session of a one-shot command (``t2h calibrate``, ``t2h health``, ``t2h commander estop``,
    ``t2h autonomy enable``...): fails after ``timeout_s`` with a plain message (exit 1) when no router
    answers, instead of waiting for one forever like a service does."""
    from .service import open_tool_session

    try:
        return open_tool_session(settings.zenoh, timeout_s)
    except Exception as exc:  # zenoh raises its ZError (not a stable exported type) when no router answers
        print(f"{prog}: cannot reach a router at {', '.join(settings.zenoh.connect)}: {exc}", file=sys.stderr)
        raise SystemExit(1) from None


def tool_header(source: str) -> Header:
    """The header of a one-shot command's request (its own source id, sequence 0, wall-clock stamp)."""
    import time

    return Header(seq=0, stamp_ns=time.time_ns(), source=source)


def ask(prog: str, settings, key: str, request, reply_model, timeout_s: float, who: str = "service",
        while_waiting: Callable[[], None] | None = None, session=None):
    """Send one request as a Zenoh query and return the first valid reply (a ``reply_model``), or
    None after printing why there was none (nobody answered, an error reply, an undecodable reply).

    ``request``: a message, or None for a status query (empty payload); ``who`` names the service
    that should answer (for the message when none does). ``while_waiting`` is called about five
    times a second until the reply arrives (a progress line). ``session``: an open session to use
    (else one is opened, and closed again, for this request)."""
    import contextlib
    import threading

    from t2h.schemas.codec import DecodeError, decode

    payload = request.encode() if request is not None else b""
    box: dict = {}
    own = session is None
    with (tool_session(prog, settings, min(timeout_s, 5.0)) if own else contextlib.nullcontext(session)) as session:
        replies = session.get(key, payload=payload, timeout=timeout_s)
        done = threading.Event()

        def collect() -> None:
            for r in replies:
                if r.ok is not None:
                    try:
                        box["reply"] = decode(r.ok.payload.to_bytes(), reply_model)
                    except DecodeError as exc:
                        box["error"] = f"undecodable reply: {exc}"
                    break
                box["error"] = "error reply: " + r.err.payload.to_string()[:300]
            done.set()

        threading.Thread(target=collect, name="ask", daemon=True).start()
        while not done.wait(0.2):
            if while_waiting is not None:
                while_waiting()
    if "reply" in box:
        return box["reply"]
    why = box.get("error") or f"no {who} answered within {timeout_s:g} s (is it running?)"
    print(f"{prog}: {why} (robot {settings.robot!r}, router {', '.join(settings.zenoh.connect)})", file=sys.stderr)
    return None
