"""``t2h router``: a Zenoh router process the services connect to as clients.

Zenoh >= 1.9 routers do not relay between two *peers*, so the default deployment is one router
per site and every service a client of it (see docs/deployment.md). For a WAN, run one router on
each side and connect them (``--set zenoh.connect='["tcp/<other-site>:7447"]'``).
"""
from __future__ import annotations

import logging
import signal
import threading

from pydantic import Field

from .cli import parse_settings, settings_parser, setup_logging
from .config import Frozen, ServiceSettings, ZenohConfig
from .service import open_session

log = logging.getLogger("t2h.router")


class RouterZenoh(ZenohConfig):
    mode: str = Field("router", description="always router")
    connect: list[str] = Field(default_factory=list, description="other routers to connect to (WAN)")
    listen: list[str] = Field(default_factory=lambda: ["tcp/0.0.0.0:7447"], description="endpoints to listen on")


class RouterSettings(ServiceSettings):
    zenoh: RouterZenoh = Field(default_factory=RouterZenoh)


def main(argv: list[str] | None = None) -> int:
    parser = settings_parser("t2h router", __doc__.splitlines()[0], RouterSettings, "router")
    args, settings = parse_settings(parser, RouterSettings, argv)
    if args.print_config:
        print(settings.model_dump_json(indent=2))
        return 0
    setup_logging(settings.log_level)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = open_session(settings.zenoh)
    log.info("router %s listening on %s", session.zid(), ", ".join(settings.zenoh.listen))
    try:
        stop.wait()
    finally:
        session.close()
    log.info("router stopped")
    return 0
