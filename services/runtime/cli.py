"""Command-line plumbing shared by every ``t2h <service>`` subcommand."""
from __future__ import annotations

import argparse
import logging
import os
import re
import sys
from typing import Callable

from t2h.schemas.messages import Header

from .config import ConfigError, describe, load_settings

LOG_FORMAT = "%(asctime)s %(levelname).1s %(name)s: %(message)s"


def setup_logging(level: str = "info") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format=LOG_FORMAT, stream=sys.stderr,
                        force=True)


#: Where a zenoh error says which line of its Rust sources raised it (" at /root/.cargo/...rs:61.").
_RUST_AT = re.compile(r"\s+at\s+\S+\.rs:\d+(?::\d+)?\.?")


def plain_error(exc: BaseException) -> str:
    """An exception as one line a user can act on: zenoh's source locations and nesting brackets removed."""
    text = _RUST_AT.sub("", str(exc)).replace("[", "").replace("]", "")
    return " ".join(text.split()) or type(exc).__name__


def settings_parser(prog: str, description: str, settings_cls, section: str | None,
                    example: str | None = None) -> argparse.ArgumentParser:
    """The parser of a settings-driven command; ``example`` = a ``--set`` it accepts (default: its
    first option)."""
    where = f"[{section}] table of" if section else "top level of"
    options = describe(settings_cls)
    epilog = (
        "Configuration: a TOML file (--config, or $T2H_CONFIG; keys at the top level and in the\n"
        f"{where} the file), environment variables T2H_<KEY> with __ between levels\n"
        "(T2H_ZENOH__MODE=client), and --set key=value (highest precedence).\n\n"
        "Options: key = default, the paper's value where it gives one, (type) and meaning [unit]:\n"
        + "\n".join(options)
    )
    if example is None:
        example = _example(settings_cls, section)
    p = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=os.environ.get("T2H_CONFIG"), help="TOML configuration file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help=f"override one option (repeatable), e.g. --set {example}")
    p.add_argument("--print-config", action="store_true", help="print the effective configuration and exit")
    return p


def _example(settings_cls, section: str | None) -> str:
    """A ``key=value`` this command accepts: its own table's first option at its default."""
    import json

    model = settings_cls
    prefix = ""
    if section and section in settings_cls.model_fields:
        model, prefix = settings_cls.model_fields[section].annotation, section + "."
    for name, info in getattr(model, "model_fields", {}).items():
        default = info.get_default(call_default_factory=True)
        if isinstance(default, bool):
            return f"{prefix}{name}={'true' if default else 'false'}"
        if isinstance(default, (int, float)):
            return f"{prefix}{name}={default}"
        if isinstance(default, str):
            return f"{prefix}{name}={json.dumps(default)}"
    return "log_level=debug"


def parse_settings(parser: argparse.ArgumentParser, settings_cls, argv: list[str] | None):
    args = parser.parse_args(argv)
    try:
        settings = load_settings(settings_cls, args.config, args.overrides)
    except ConfigError as exc:
        parser.exit(2, f"{parser.prog}: {exc}\n")
    if getattr(args, "print_config", False):  # every settings-driven command, services and tools alike
        print(settings.model_dump_json(indent=2))
        parser.exit(0)
    return args, settings


def run_service(prog: str, description: str, settings_cls, service_factory: Callable, section: str | None,
                argv: list[str] | None, actions: dict[str, tuple[str, Callable[[list[str]], int]]] | None = None) -> int:
    """Parse the settings, build the service (static checks happen here, before any connection) and
    run it. ``actions``: ``{"--flag": (help, function)}``, flags that run ``function(argv)`` instead of
    the service (e.g. ``t2h sensor --list``)."""
    parser = settings_parser(prog, description, settings_cls, section)
    for flag, (text, _) in (actions or {}).items():
        parser.add_argument(flag, action="store_true", help=text)
    given = list(argv if argv is not None else sys.argv[1:])
    for flag, (_, fn) in (actions or {}).items():
        if flag in given and "-h" not in given and "--help" not in given:
            return fn(given)
    args, settings = parse_settings(parser, settings_cls, argv)
    if args.print_config:
        print(settings.model_dump_json(indent=2))
        return 0
    setup_logging(settings.log_level)
    try:
        service = service_factory(settings)
    except (ValueError, OSError) as exc:  # bad static configuration (a missing folder...): one line, exit 2
        print(f"{prog}: {plain_error(exc)}", file=sys.stderr)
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
        text = plain_error(exc)
        why = (f"no answer within {timeout_s:g} s (is `t2h router` or `t2h up` running there?)"
               if "timeout" in text.lower() else text)
        print(f"{prog}: cannot reach a router at {', '.join(settings.zenoh.connect)}: {why}", file=sys.stderr)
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
                box["error"] = "error reply: " + " ".join(r.err.payload.to_string()[:300].split())
            done.set()

        threading.Thread(target=collect, name="ask", daemon=True).start()
        while not done.wait(0.2):
            if while_waiting is not None:
                while_waiting()
    if "reply" in box:
        return box["reply"]
    why = box.get("error") or f"no {who} answered within {timeout_s:g} s (is it running?)"
    print(f"{prog}: {why} (robot {settings.robot}, router {', '.join(settings.zenoh.connect)})", file=sys.stderr)
    return None
