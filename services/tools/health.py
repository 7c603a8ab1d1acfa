"""``t2h health [SERVICE ...]``: which T2H services are alive, and their latest health, from Zenoh.

Alive = the service's liveliness token ``t2h/<robot>/alive/<service>/<instance>`` exists (it goes
away when the process ends or loses the network). With ``--watch S`` it follows the services' 1 Hz
health messages for S seconds and shows them as a compact table, one row per service: alive, state,
message rates in and out (from the counters of two successive messages), the main latency figure
(p50/p99 of its first latency window), flags. On a terminal the table is redrawn every second;
otherwise it is printed once at the end. ``--json`` prints the last health messages in full.

Exit status: 0 if every SERVICE named is alive (or, with none named, any service is), 1 otherwise,
2 on bad settings. Compose files use it as the containers' healthcheck.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import textwrap
import threading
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
    p.add_argument("--watch", type=float, default=0.0, metavar="S",
                   help="follow the health messages for S seconds, as a table (one row per service)")
    p.add_argument("--json", action="store_true", help="with --watch: the last health message of each service, in full")
    return p


class Row:
    """One service instance in the table: its last two health messages."""

    def __init__(self) -> None:
        self.last: Health | None = None
        self.prev: Health | None = None

    def update(self, h: Health) -> None:
        self.prev, self.last = self.last, h

    def rate(self, counter: str) -> float | None:
        """Messages per second of ``counter`` between the last two messages (service clock)."""
        a, b = self.prev, self.last
        if a is None or b is None or b.uptime_s <= a.uptime_s or counter not in b.counters:
            return None
        return (b.counters[counter] - a.counters.get(counter, 0)) / (b.uptime_s - a.uptime_s)


def latency_text(lat: dict[str, float]) -> str:
    """The first latency window's p50/p99 (``name p50/p99``), else the loop's worst lateness, else -."""
    for k in sorted(lat):
        if k.endswith("_p50") and k[:-4] + "_p99" in lat:
            return f"{k[:-4]} {lat[k]:.1f}/{lat[k[:-4] + '_p99']:.1f}"
    if "loop_worst_late_ms" in lat:
        return f"loop late {lat['loop_worst_late_ms']:.1f}"
    return "-"


def flags_text(flags: list[str]) -> str:
    """Flags with the same condition merged: ``left:no_frames right:no_frames`` -> ``left,right:no_frames``."""
    by: dict[str, list[str]] = {}
    for f in flags:
        who, sep, what = f.rpartition(":")
        key = what if sep else f
        by.setdefault(key, [])
        if who:
            by[key].append(who)
    return " ".join(f"{','.join(w)}:{k}" if w else k for k, w in by.items())


def table(rows: dict[str, Row], alive: dict[str, list[str]], width: int = 100) -> str:
    """The compact table: one row per service instance (alive from its liveliness token), at most
    ``width`` columns (long flags wrap onto more lines under their column)."""
    names = sorted(set(rows) | {f"{s}/{i}" for s, insts in alive.items() for i in insts})
    head = f"{'service/instance':<22} {'alive':<5} {'state':<8} {'up s':>5} {'in/s':>6} {'out/s':>6}  {'latency ms p50/p99':<20} flags"
    lines = [head]
    for n in names:
        svc, _, inst = n.partition("/")
        r = rows.get(n)
        h = r.last if r else None
        is_alive = "yes" if inst in alive.get(svc, []) else "no"

        def rate(c: str) -> str:
            v = r.rate(c) if r else None
            return "-" if v is None else f"{v:.1f}"

        start = (f"{n[:22]:<22} {is_alive:<5} {(h.state if h else '-'):<8} "
                 f"{(f'{h.uptime_s:.0f}' if h else '-'):>5} {rate('msgs_in'):>6} {rate('msgs_out'):>6}  "
                 f"{(latency_text(h.latency_ms) if h else '-')[:20]:<20} ")
        flags = textwrap.wrap(flags_text(h.flags) if h else "", max(20, width - len(start))) or [""]
        lines.append((start + flags[0]).rstrip())
        lines += [" " * len(start) + more for more in flags[1:]]  # long flags wrap under their column
    return "\n".join(lines)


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
            rows: dict[str, Row] = {}
            lock = threading.Lock()
            bad = [0]

            def on_health(sample) -> None:
                try:
                    h = decode(sample.payload.to_bytes(), Health)
                except DecodeError:
                    bad[0] += 1
                    return
                with lock:
                    rows.setdefault(f"{h.service}/{h.instance}", Row()).update(h)

            sub = session.declare_subscriber(keys.health_all(settings.robot), on_health)
            tty = sys.stdout.isatty() and not args.json
            shown = 0
            end = time.monotonic() + args.watch
            while time.monotonic() < end:
                time.sleep(min(1.0, max(0.0, end - time.monotonic())))
                if tty:
                    with lock:
                        text = table(rows, alive, max(60, shutil.get_terminal_size().columns))
                    # redraw in place: up to the table's first line, clear to the end of the screen
                    print(("\033[%dA\033[J" % shown if shown else "") + text, flush=True)
                    shown = text.count("\n") + 1
            sub.undeclare()
            with lock:
                if args.json:
                    print(json.dumps({n: r.last.model_dump(mode="json") for n, r in sorted(rows.items()) if r.last},
                                     indent=1))
                elif not tty:
                    print(table(rows, alive))
            if bad[0]:
                print(f"{bad[0]} undecodable health messages", file=sys.stderr)
    for name in sorted(alive):
        print(f"alive: {name} ({', '.join(sorted(alive[name]))})")
    wanted = [s.replace("-", "_") for s in args.services]
    missing = [s for s in wanted if s not in alive]
    for s in missing:
        print(f"not alive: {s}", file=sys.stderr)
    if not wanted and not alive:
        print(f"no T2H service alive for robot {settings.robot}", file=sys.stderr)
        return 1
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
