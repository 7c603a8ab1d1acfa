"""``t2h router``: a Zenoh router process the services connect to as clients.

Zenoh >= 1.9 routers do not relay between two *peers*, and access control acts only at a router,
so every service is a client of its site's router (services refuse peer mode, see
runtime.config.ZenohConfig) and the router is the one process that listens. For two sites, each
runs a router with its JSON5 file from deploy/ (mutual TLS, user/password, access control) and the
operator site's router dials the robot site's over TLS (docs/deployment.md).
"""
from __future__ import annotations

import ipaddress
import json
import logging
import signal
import threading
import time
from typing import ClassVar

import pydantic
import zenoh
from pydantic import Field

from t2h.services.runtime.cli import parse_settings, settings_parser, setup_logging
from t2h.services.runtime.config import Frozen, ServiceSettings
from t2h.services.runtime.healthfile import HealthFile
from t2h.services.runtime.service import apply_credentials, close_session

log = logging.getLogger("t2h.router")


class RouterConfig(Frozen):
    """The router's own endpoints. The shared ``[zenoh]`` table says how *services* reach the router
    (client mode, ``connect = ["tcp/router:7447"]``), so the router has its own section and ignores
    the shared ``[zenoh]`` table (a router told to connect to itself would loop)."""

    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"], description=(
        "endpoints to listen on; loopback by default: the bus carries E-stop resets and robot commands, so "
        "opening it to the LAN (tcp/0.0.0.0:7447) is a deliberate choice"))
    connect: list[str] = Field(default_factory=list, description="other routers to connect to (the robot site's, over tls/)")
    config_file: str | None = Field(None, description="a zenoh JSON5 config file applied first (TLS, auth, ACL): "
                                    "deploy/zenoh-robot.json5 or deploy/zenoh-operator.json5")
    user: str | None = Field(None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$",
                             description="user name this router presents when it dials another router")
    password_file: str | None = Field(None, description="file holding that user's password")
    multicast: bool = Field(False, description="multicast scouting; off unless asked for")
    options: dict[str, str] = Field(default_factory=dict, description="raw zenoh settings, path -> JSON5 value")

    @pydantic.model_validator(mode="after")
    def _user_and_password(self):
        if (self.user is None) != (self.password_file is None):
            raise ValueError("router.user and router.password_file go together")
        return self


class RouterSettings(ServiceSettings):
    section: ClassVar[str] = "router"
    router: RouterConfig = Field(default_factory=RouterConfig)


def router_config(r: RouterConfig) -> zenoh.Config:
    """The router's ``zenoh.Config``: its file first, then endpoints, credentials and raw options."""
    conf = zenoh.Config.from_file(r.config_file) if r.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps(list(r.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(r.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(r.multicast))
    apply_credentials(conf, r.user, r.password_file)
    for path, value in r.options.items():
        conf.insert_json5(path, value)
    return conf


def open_plain_endpoints(listen: list[str]) -> list[str]:
    """The plain-TCP endpoints in ``listen`` that are not on loopback (reachable from a network)."""
    out = []
    for ep in listen:
        proto, _, rest = ep.partition("/")
        if proto != "tcp":
            continue
        host = rest.split("#", 1)[0].rpartition(":")[0].strip("[]")
        try:
            if ipaddress.ip_address(host).is_loopback:
                continue
        except ValueError:
            if host == "localhost":
                continue
        out.append(ep)
    return out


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
    r = settings.router
    try:
        conf = router_config(r)
    except (ValueError, zenoh.ZError) as exc:
        log.error("t2h router: %s", exc)
        return 2
    plain = open_plain_endpoints(r.listen)
    if plain:
        # Plain TCP carries E-stop resets and robot commands: fine on a private compose network or
        # inside one host, not on a network others share (there: tls/ with deploy/zenoh-*.json5).
        log.warning("plain TCP reachable beyond loopback on %s: keep it on a private network; "
                    "other machines should use tls/ (docs/deployment.md)", ", ".join(plain))
    if r.config_file is None and plain:
        log.warning("no access control (router.config_file unset): every client on that network can drive the robot")
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:  # a missing certificate, a busy port, a bad ACL
        log.error("t2h router: cannot start: %s", exc)
        return 2
    log.info("router %s listening on %s%s", session.zid(), ", ".join(r.listen),
             f", connected to {', '.join(r.connect)}" if r.connect else "")
    health = HealthFile(settings.health_file)
    health.clear()
    t0 = time.monotonic()
    try:
        # Polled: a signal that the kernel hands to one of zenoh's threads does not wake a main thread
        # blocked in an untimed wait, so its handler would not run (seen as a router killed after the
        # launcher's grace period). The health file (container healthcheck) is rewritten while the
        # Zenoh runtime answers.
        # The routers this one is linked to are logged as they come and go (a remote site's link
        # up or down: the first thing to look at when an operator site feels nothing).
        period_s, next_beat = min(1.0, 1.0 / settings.health_rate_hz), 0.0
        linked: set[str] = set()
        while not stop.wait(min(0.25, period_s)):
            if time.monotonic() >= next_beat:
                next_beat = time.monotonic() + period_s
                now = {str(z) for z in session.info.routers_zid()}
                for z in sorted(now - linked):
                    log.info("linked to router %s", z)
                for z in sorted(linked - now):
                    log.warning("link to router %s lost", z)
                linked = now
                if not health:
                    continue
                try:
                    health.beat({"service": "router", "zid": str(session.zid()), "routers": sorted(now),
                                 "uptime_s": round(time.monotonic() - t0, 1)})
                except OSError as exc:  # the router keeps routing; the healthcheck will say it
                    log.warning("cannot write the health file %s: %s", health.path, exc)
                    health = HealthFile("")
    finally:
        health.clear()
        close_session(session, what="the router's session")
    log.info("router stopped")
    return 0
