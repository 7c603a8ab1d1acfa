"""``t2h router``: a Zenoh router process the services connect to as clients.

Zenoh >= 1.9 routers do not relay between two *peers*, so the default deployment is one router
per site and every service a client of it (see docs/deployment.md). For a WAN, run one router on
each side and connect them (``--set router.connect='["tcp/<other-site>:7447"]'``).
"""
from __future__ import annotations

import logging
import signal
import threading
from typing import ClassVar

from pydantic import Field

from t2h.services.runtime.cli import parse_settings, settings_parser, setup_logging
from t2h.services.runtime.config import Frozen, ServiceSettings, ZenohConfig
from t2h.services.runtime.service import open_session

log = logging.getLogger("t2h.router")


class RouterConfig(Frozen):
    """The router's own endpoints. The shared ``[zenoh]`` table says how *services* reach the router
    (client mode, ``connect = ["tcp/router:7447"]``), so the router has its own section and ignores
    the shared mode and connect (a router told to connect to itself would loop)."""

    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"], description=(
        "endpoints to listen on; loopback by default: the bus carries E-stop resets and robot commands, so "
        "opening it to the LAN (tcp/0.0.0.0:7447) is a deliberate choice"))
    connect: list[str] = Field(default_factory=list, description="other routers to connect to (WAN: the other site)")
    config_file: str | None = Field(None, description="a zenoh JSON5 config file applied first (TLS, auth, ACL)")
    multicast: bool = Field(False, description="multicast scouting; off unless asked for")
    options: dict[str, str] = Field(default_factory=dict, description="raw zenoh settings, path -> JSON5 value")


class RouterSettings(ServiceSettings):
    section: ClassVar[str] = "router"
    router: RouterConfig = Field(default_factory=RouterConfig)


def router_zenoh(settings: RouterSettings) -> ZenohConfig:
    r = settings.router
    return ZenohConfig(mode="router", listen=list(r.listen), connect=list(r.connect),
                       config_file=r.config_file, multicast=r.multicast, options=dict(r.options))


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
    if settings.zenoh.listen:
        parser.exit(2, "t2h router: the router's endpoints are router.listen / router.connect "
                       "(zenoh.* says how services reach the router); got zenoh.listen\n")
    zc = router_zenoh(settings)
    session = open_session(zc)
    log.info("router %s listening on %s%s", session.zid(), ", ".join(zc.listen),
             f", connected to {', '.join(zc.connect)}" if zc.connect else "")
    try:
        # Polled: a signal that the kernel hands to one of zenoh's threads does not wake a main thread
        # blocked in an untimed wait, so its handler would not run (seen as a router killed after the
        # launcher's grace period).
        while not stop.wait(0.25):
            pass
    finally:
        session.close()
    log.info("router stopped")
    return 0
