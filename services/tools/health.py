"""``t2h health [SERVICE ...]``: which T2H services are alive, and their latest health, from Zenoh.

Alive = the service's liveliness token ``t2h/<robot>/alive/<service>/<instance>`` exists (it goes
away when the process ends or loses the network). With ``--watch`` it also prints each service's
1 Hz health message (counters, latency, flags) for a few seconds.

Exit status: 0 if every SERVICE named is alive (or, with none named, any service is), 1 otherwise,
2 on bad settings. Compose files use it as the containers' healthcheck.
"""
from __future__ import annotations

import argparse
import sys
import time

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, decode
from t2h.schemas.messages import Health
from t2h.services.runtime.cli import parse_settings, settings_parser, tool_session
from t2h.services.runtime.config import ServiceSettings


def build_parser() -> argparse.ArgumentParser:
    p = settings_parser("t2h health", __doc__.splitlines()[0], ServiceSettings, None)
    p.add_argument("services", nargs="*", help="service names to require (e.g. haptics commander)")
    p.add_argument("--timeout", type=float, default=3.0, help="liveliness query timeout [s]")
    p.add_argument("--router", action="store_true", help="only check that a Zenoh router is reachable")
    p.add_argument("--watch", type=float, default=0.0, metavar="S", help="also print health messages for S seconds")
    return p


def main(argv: list[str] | None = None) -> int:
    args, settings = parse_settings(build_parser(), ServiceSettings, argv)
    prefix = keys.alive_prefix(settings.robot)
    alive: dict[str, list[str]] = {}
    with tool_session("t2h health", settings, args.timeout) as session:
        if args.router:
            routers = list(session.info.routers_zid())
            print(f"routers: {', '.join(str(z) for z in routers) or 'none'}")
            return 0 if routers else 1
        for reply in session.liveliness().get(keys.alive_all(settings.robot), timeout=args.timeout):
            if reply.ok is None:
                continue
            rest = str(reply.ok.key_expr)[len(prefix):].split("/")
            if len(rest) == 2:
                alive.setdefault(rest[0], []).append(rest[1])
        if args.watch > 0:
            def show(sample) -> None:
                try:
                    h = decode(sample.payload.to_bytes(), Health)
                except DecodeError as exc:
                    print(f"undecodable health on {sample.key_expr}: {exc}")
                    return
                lat = " ".join(f"{k}={v:.2f}" for k, v in sorted(h.latency_ms.items()))
                print(f"{h.service}/{h.instance} {h.state} up {h.uptime_s:.0f} s {h.counters} {lat} "
                      f"{' '.join(h.flags)}", flush=True)
            sub = session.declare_subscriber(keys.health_all(settings.robot), show)
            time.sleep(args.watch)
            sub.undeclare()
    for name in sorted(alive):
        print(f"alive: {name} ({', '.join(sorted(alive[name]))})")
    wanted = [s.replace("-", "_") for s in args.services]
    missing = [s for s in wanted if s not in alive]
    for s in missing:
        print(f"not alive: {s}", file=sys.stderr)
    if not wanted and not alive:
        print(f"no T2H service alive for robot {settings.robot!r}", file=sys.stderr)
        return 1
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
