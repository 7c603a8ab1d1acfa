"""``t2h up --sim``: every T2H service as its own process on this machine, ready for a real Quest.

Starts a Zenoh router, the sensor service (sim driver, two DIGIT-like gels), haptics (calibrates
itself on start, with nothing touching the gels), autonomy, the commander (kinematic robot), the
simulated world (the gripper starts open around an object, the plum by default, so closing the
gripper is felt within a second or two) and the Quest bridge listening for the headset app
(ROS-TCP-Endpoint, port 10000). It shows which services are alive until every one's liveliness
token is seen, then prints "T2H is up" and the address to type into the Quest2ROS app, then a
one-line status (feedback, gripper width, autonomy, restarts) until SIGINT/SIGTERM, and stops
every child it started, by PID.

Each ``--set`` goes to the service that owns its first key chunk (``haptics.alpha=500`` to haptics
only; the owner is found from the settings registry, entry points ``t2h.settings``); shared
top-level keys (``log_level``, ``zenoh.*``, ``clock.*``, ...) go to every service; a key no
service knows, or a bad value, is an error before anything starts.

The children are supervised like compose's restart policy: one that exits is started again after
a back-off (1 s, 2 s, 4 s ... 30 s), shown in the status line and in the health message of
``t2h up`` itself (service ``up`` on the health key, so ``t2h health --watch`` shows it). Nothing
restarts into motion: a restarted commander, or a commander whose bridge restarted, waits for the
deadman to be released and pressed again.

The operator's console (``t2h console``, a web page on 127.0.0.1:8090) starts with them and its
address is printed (``--console-port 0``: none); so does the Quest bridge's WebXR page (the
controller in the headset's browser, HTTPS on port 8443 of the bridge's address; ``--webxr-port 0``:
none).

Without ``--sim`` it starts the same set with the drivers of ``--config`` (a real DIGIT, franky):
the same processes, your hardware.
"""
from __future__ import annotations

import argparse
import json
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from t2h.services.runtime.launcher import ProcessGroup, RestartPolicy, port_in_use

#: The services ``t2h up`` starts (besides the router), by settings section, in start order.
SERVICES = ("sensor", "haptics", "autonomy", "commander", "world", "quest_bridge", "console")
#: What ``t2h up`` calls itself on the health and liveliness keys.
UP_NAME = "up"


def local_addresses() -> list[str]:
    """This machine's IPv4 addresses a headset on the LAN could reach (best effort, no traffic sent)."""
    found: list[str] = []
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))  # no packet is sent for a UDP connect
            found.append(s.getsockname()[0])
    except OSError:
        pass
    try:
        for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET):
            if info[4][0] not in found:
                found.append(info[4][0])
    except OSError:
        pass
    return [a for a in found if not a.startswith("127.")] or ["127.0.0.1"]


class PlanError(ValueError):
    """A ``t2h up`` argument that cannot work (said before anything starts)."""


def shared_keys() -> set[str]:
    """Top-level keys every service has (``robot``, ``log_level``, ``zenoh``, ``clock``, ...)."""
    from t2h.services.runtime.config import ServiceSettings

    return set(ServiceSettings.model_fields)


def route_overrides(overrides: list[str], started: list[str]) -> dict[str, list[str]]:
    """Each ``key=value`` by the child it goes to: the service whose section is the key's first
    chunk, or every child for a shared top-level key (under ``"*"``). PlanError for a key no service
    knows or whose service ``t2h up`` does not start."""
    from t2h.services.runtime.config import known_sections

    sections = known_sections()
    shared = shared_keys()
    out: dict[str, list[str]] = {name: [] for name in [*started, "*"]}
    for item in overrides:
        key, eq, _ = item.partition("=")
        head = key.strip().split(".")[0]
        if not eq or not head:
            raise PlanError(f"--set {item}: expected key=value")
        if head == "robot":
            raise PlanError(f"--set {item}: use --robot (t2h up watches that robot's keys)")
        if head in shared:
            out["*"].append(item)
        elif head in started:
            out[head].append(item)
        elif head in sections:
            raise PlanError(f"--set {item}: t2h up does not start the {head} service "
                            f"(it starts {', '.join(started)})")
        else:
            raise PlanError(f"--set {item}: no service has a [{head}] table; known: {', '.join(sorted(sections))}, "
                            f"and the shared keys {', '.join(sorted(shared))}")
    return out


def plan(args: argparse.Namespace, endpoint: str) -> list[tuple[str, list[str]]]:
    """(name, t2h argv) per child, in start order. PlanError before anything starts."""
    started = ["router"] + [s for s in SERVICES
                            if not (s == "autonomy" and args.no_autonomy) and not (s == "world" and not args.sim)
                            and not (s == "console" and not console_enabled(args))]
    routed = route_overrides(args.overrides, started)
    common = ["--set", f"robot={args.robot}"] + (["--config", args.config] if args.config else [])
    extra: dict[str, list[str]] = {name: [] for name in started}
    extra["router"] += ["--set", f'router.listen=["{endpoint}"]']
    if args.sim:
        extra["sensor"] += ["--set", "sensor.default.driver=sim"]
        extra["commander"] += ["--set", "commander.backend=kinematic"]
    extra["haptics"] += ["--set", "haptics.calibrate_on_start=true"]
    extra["quest_bridge"] += ["--set", f"quest_bridge.port={args.quest_port}",
                              "--set", f'quest_bridge.host="{args.quest_host}"']
    if webxr_enabled(args):  # one bridge serves both front ends: one core decides who drives
        extra["quest_bridge"] += ["--set", "quest_bridge.webxr.enabled=true",
                                  "--set", f"quest_bridge.webxr.port={args.webxr_port}"]
    if args.sim:
        from t2h.services.sim import objects
        from t2h.services.sim.scene import make_scene

        spec = objects.get(args.object)
        start = make_scene("grasp").gripper_start(spec)
        extra["world"] += ["--set", f'world.object="{args.object}"', "--set", 'world.scene="grasp"']
        extra["commander"] += [
            "--set", f"commander.kinematic.start_position_m={json.dumps(list(start.position_m))}",
            "--set", f"commander.kinematic.start_orientation_xyzw={json.dumps(list(start.orientation_xyzw))}",
            "--set", f"commander.kinematic.gripper_start_width_m={start.width_m:.4f}",
        ]
    if "console" in started:
        extra["console"] += ["--set", f"console.port={args.console_port}"]
    children = []
    for name in started:
        own = [a for item in routed[name] + routed["*"] for a in ("--set", item)]
        children.append((name, [name.replace("_", "-"), *common, *extra[name], *own]))
    return children


def console_enabled(args: argparse.Namespace) -> bool:
    """The operator's console runs when asked for (a port) and installed (the console extra)."""
    import importlib.util

    return bool(args.console_port) and importlib.util.find_spec("aiohttp") is not None


def check_settings(children: list[tuple[str, list[str]]]) -> None:
    """Load every child's settings here, as the child will (same file, same overrides): a bad value is
    a PlanError naming the service, before anything starts."""
    from t2h.services.runtime.config import ConfigError, load_settings, settings_model

    for name, argv in children:
        config = argv[argv.index("--config") + 1] if "--config" in argv else None
        sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
        try:
            load_settings(settings_model(name), config, sets)
        except ConfigError as exc:
            raise PlanError(f"{name}: {exc}") from None


def webxr_enabled(args: argparse.Namespace) -> bool:
    """The bridge's WebXR page is served when asked for (a port) and installed (the webxr extra)."""
    import importlib.util

    return bool(getattr(args, "webxr_port", 0)) and all(importlib.util.find_spec(m) is not None
                                                       for m in ("aiohttp", "cryptography"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t2h up", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    p.add_argument("--sim", action="store_true", help="simulated sensors, kinematic robot, simulated object")
    p.add_argument("--config", help="TOML configuration file passed to every service")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override, passed to the service that owns the key (shared top-level keys: to every service)")
    p.add_argument("--robot", default="panda", help="robot id (key prefix t2h/<robot>/)")
    p.add_argument("--object", default="plum", help="simulated object between the fingers (with --sim)")
    p.add_argument("--router", default="tcp/127.0.0.1:7447",
                   help="endpoint of the Zenoh router to start (use tcp/0.0.0.0:7447 to let other machines in)")
    p.add_argument("--quest-host", default="0.0.0.0", help="address the Quest bridge listens on")
    p.add_argument("--quest-port", type=int, default=10000, help="port the Quest bridge listens on")
    p.add_argument("--console-port", type=int, default=8090,
                   help="port of the operator's console page on 127.0.0.1 (0 = no console)")
    p.add_argument("--webxr-port", type=int, default=8443,
                   help="HTTPS port of the Quest bridge's WebXR page on --quest-host (0 = no page)")
    p.add_argument("--no-autonomy", action="store_true", help="do not start the slip-prevention autonomy")
    p.add_argument("--logs", default="out/up/logs", help="folder for the services' logs")
    p.add_argument("--duration", type=float, default=0.0, help="stop by itself after this many seconds (0 = never)")
    p.add_argument("--ready-timeout", type=float, default=120.0,
                   help="give up if not every service is alive after this many seconds")
    return p


class AliveWatch:
    """Which services have a liveliness token (``t2h/<robot>/alive/<service>/<instance>``), live."""

    def __init__(self, session, robot: str):
        from t2h.schemas import keys

        self._prefix = keys.alive_prefix(robot)
        self._lock = threading.Lock()
        self._tokens: set[str] = set()
        self._sub = session.liveliness().declare_subscriber(keys.alive_all(robot), self._on, history=True)

    def _on(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._tokens.discard(key)
            else:
                self._tokens.add(key)

    def services(self) -> set[str]:
        with self._lock:
            return {k[len(self._prefix):].split("/")[0] for k in self._tokens if k.startswith(self._prefix)}

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


class Status:
    """The newest feedback, robot state and autonomy state, for the one-line status."""

    def __init__(self, session, robot: str):
        from t2h.schemas import keys
        from t2h.schemas.messages import AutonomyState, HapticFeedback, RobotState
        from t2h.services.runtime.collect import Collector

        self._f = Collector(session, keys.haptic_feedback(robot), HapticFeedback, keep=1)
        self._robot = Collector(session, keys.robot_state(robot), RobotState, keep=1)
        self._autonomy = Collector(session, keys.autonomy_state(robot), AutonomyState, keep=1)

    def line(self) -> str:
        fb, rs, au = self._f.last(), self._robot.last(), self._autonomy.last()
        f = f"f={fb.amplitude:4.2f} ({fb.state})" if fb else "f=- (no haptics yet)"
        r = (f"gripper={rs.gripper_width_m * 1000:5.1f} mm mode={rs.mode}" if rs
             else "robot=- (no commander yet)")
        a = f"autonomy={au.state} slips={au.slip_count}" if au else "autonomy=-"
        return f"{f}  {r}  {a}"

    def close(self):
        for c in (self._f, self._robot, self._autonomy):
            c.close()


@dataclass
class UpHealth:
    """The health message of ``t2h up`` itself: its children, their restarts, which are down."""

    robot: str
    started_s: float

    def message(self, group: ProcessGroup, seq: int):
        from t2h.schemas.messages import Header, Health

        counters = {"children": len(group.children), "children_running": sum(c.alive() for c in group.children),
                    "restarts": sum(c.restarts for c in group.children)}
        counters.update({f"restarts_{c.name}": c.restarts for c in group.children if c.restarts})
        flags = [f"{c.name}:down" for c in group.down()] + [f"{c.name}:gave_up" for c in group.dead()]
        return Health(header=Header(seq=seq, stamp_ns=time.time_ns(), source=UP_NAME), service=UP_NAME,
                      instance=UP_NAME, state="degraded" if flags else "ok",
                      uptime_s=time.monotonic() - self.started_s, counters=counters, flags=flags)


def restarts_text(group: ProcessGroup) -> str:
    """What the supervisor did, for the status line ('' when nothing happened)."""
    parts = [f"{c.name} down, restarting" for c in group.down()]
    parts += [f"{c.name} restarted {c.restarts}x" for c in group.children if c.restarts and c.alive()]
    return ("  | " + ", ".join(parts)) if parts else ""


class Line:
    """A status line rewritten in place on a terminal, or printed every ``every_s`` otherwise."""

    def __init__(self, every_s: float = 5.0, stream=sys.stderr):
        self.stream, self.every_s = stream, every_s
        self.tty = stream.isatty()
        self._last = -1e9
        self._shown = ""

    def show(self, text: str, force: bool = False) -> None:
        if self.tty:
            self.stream.write("\r" + text[:150].ljust(max(len(self._shown), len(text[:150]))))
            self.stream.flush()
            self._shown = text[:150]
        elif force or time.monotonic() - self._last >= self.every_s:
            self._last = time.monotonic()
            print(text, file=self.stream, flush=True)

    def say(self, text: str, stream=None) -> None:
        """A line of its own (the status line is redrawn after it)."""
        if self.tty and self._shown:
            self.stream.write("\r" + " " * len(self._shown) + "\r")
            self._shown = ""
        print(text, file=stream or self.stream, flush=True)


def connect(zc, group: ProcessGroup, stop: threading.Event, timeout_s: float = 60.0):
    """A session to the router just started (None, said why, if it exited or never answered)."""
    from t2h.services.runtime.service import open_tool_session

    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        router = group.get("router")
        if router is not None and not router.alive() and router.returncode == 2:
            print(f"t2h up: the router could not start:\n{router.tail()}", file=sys.stderr)
            return None
        try:
            return open_tool_session(zc, 1.0)
        except Exception:  # zenoh's ZError (not a stable exported type): not listening yet
            if time.monotonic() > deadline:
                print(f"t2h up: no router answered at {', '.join(zc.connect)} within {timeout_s:g} s; its log:\n"
                      f"{router.tail() if router else ''}", file=sys.stderr)
                return None
            group.supervise()
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.sim:
        from t2h.services.sim import objects
        if args.object not in objects.NAMES:
            print(f"t2h up: unknown object {args.object}; one of {', '.join(objects.NAMES)}", file=sys.stderr)
            return 2
    host_port = args.router.split("/", 1)[-1]
    host, _, port_txt = host_port.rpartition(":")
    if not port_txt.isdigit() or not host:
        print(f"t2h up: --router {args.router}: expected tcp/<host>:<port>", file=sys.stderr)
        return 2
    try:
        children = plan(args, args.router)
        check_settings(children)
    except PlanError as exc:
        print(f"t2h up: {exc}", file=sys.stderr)
        return 2
    ports = [("the router", host, int(port_txt), "--router"), ("the Quest bridge", args.quest_host, args.quest_port,
                                                                  "--quest-port")]
    if console_enabled(args):
        ports.append(("the console", "127.0.0.1", args.console_port, "--console-port"))
    if webxr_enabled(args):
        ports.append(("the WebXR page", args.quest_host, args.webxr_port, "--webxr-port"))
    for what, h, port, option in ports:
        if port_in_use(h, port):  # a clear error instead of a child that dies on a busy port
            print(f"t2h up: cannot start {what}: something already listens on {h}:{port} "
                  f"(another t2h up? stop it, or use {option})", file=sys.stderr)
            return 2
    client_endpoint = args.router.replace("0.0.0.0", "127.0.0.1")
    t0 = time.monotonic()
    line = Line()
    line.say(f"t2h up: starting {len(children)} processes ({'simulated' if args.sim else 'configured'} hardware), "
             f"logs in {args.logs}")
    group = ProcessGroup(Path(args.logs), {"T2H_ZENOH__CONNECT": json.dumps([client_endpoint])})
    policy = RestartPolicy()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.set())
    session = status = alive = token = health_pub = None
    code = 0
    try:
        from t2h.schemas import keys
        from t2h.services.runtime.config import ZenohConfig
        for name, cmd in children:
            group.start(name, cmd, restart=policy)
            if name == "router":
                session = connect(ZenohConfig(mode="client", connect=[client_endpoint]), group, stop)
                if session is None:
                    return 1 if not stop.is_set() else 0
                alive = AliveWatch(session, args.robot)
                status = Status(session, args.robot)
                token = session.liveliness().declare_token(keys.alive(args.robot, UP_NAME, UP_NAME))
                health_pub = session.declare_publisher(keys.health(args.robot, UP_NAME, UP_NAME),
                                                       **keys.HEALTH.publisher_kwargs())
        wanted = [n for n, _ in children if n != "router"]
        health = UpHealth(args.robot, t0)
        seq = 0
        ready = False
        last_health = 0.0
        while not stop.wait(0.2):
            for event in group.supervise():
                line.say(f"t2h up: {event}")
            dead = group.dead()
            if dead:
                c = dead[0]
                line.say(f"t2h up: {c.name} exited with code {c.returncode} and is not restarted; stopping. "
                         f"Its log ends with:\n{c.tail()}", stream=sys.stderr)
                code = 1
                break
            now = time.monotonic() - t0
            if time.monotonic() - last_health >= 1.0:
                last_health = time.monotonic()
                health_pub.put(health.message(group, seq).encode())
                seq += 1
            if not ready:
                seen = alive.services()
                missing = [n for n in wanted if n not in seen]
                if missing:
                    line.show(f"starting: {len(wanted) - len(missing)}/{len(wanted)} services alive, waiting for "
                              f"{', '.join(missing)}  ({now:4.1f} s)", force=False)
                    if now > args.ready_timeout:
                        line.say(f"t2h up: not every service is alive after {args.ready_timeout:g} s (missing: "
                                 f"{', '.join(missing)}); see their logs in {args.logs}", stream=sys.stderr)
                        code = 1
                        break
                    continue
                ready = True
                hosts = local_addresses() if args.quest_host in ("0.0.0.0", "") else [args.quest_host]
                addrs = ", ".join(f"{a}:{args.quest_port}" for a in hosts)
                line.say(f"T2H is up: {len(wanted)} services alive after {now:.1f} s "
                         f"({'simulated' if args.sim else 'configured'} hardware, logs in {args.logs}).\n"
                         f"  Quest2ROS app: set the ROS IP / port to one of {addrs}  (same Wi-Fi as this machine)\n"
                         f"  A headset not on loopback is refused until paired: `t2h quest-bridge pair` lists it, "
                         f"`t2h quest-bridge pair ADDRESS` confirms it\n"
                         f"  Hold A and move the controller to drive the arm; back trigger closes the gripper, side "
                         f"trigger\n  opens it; B recalibrates the sensors (nothing touching them). Ctrl-C stops "
                         f"everything.", stream=sys.stdout)
                if args.console_port:
                    line.say(f"  Operator console: http://127.0.0.1:{args.console_port}/  (a browser on this machine)"
                             if console_enabled(args) else
                             "  Operator console: not installed (pip install 't2h[console]')", stream=sys.stdout)
                if args.webxr_port:
                    hosts = local_addresses() if args.quest_host in ("0.0.0.0", "::", "") else [args.quest_host]
                    line.say("  Quest Browser (no app): open " + ", ".join(f"https://{a}:{args.webxr_port}/" for a in hosts)
                             + ", accept the self-signed certificate (its SHA-256 is in the quest_bridge log), Enter VR"
                             if webxr_enabled(args) else "  WebXR page: not installed (pip install 't2h[webxr]')",
                             stream=sys.stdout)
            line.show(status.line() + restarts_text(group))
            if args.duration and now >= args.duration:
                break
    finally:
        for c in (status, alive):
            if c is not None:
                c.close()
        for d in (token, health_pub):
            if d is not None:
                try:
                    d.undeclare()
                except Exception:
                    pass
        if session is not None:
            session.close()
        codes = group.stop()
        line.say(f"stopped: {', '.join(f'{n}={c}' for n, c in codes.items())}")
    return code


if __name__ == "__main__":
    sys.exit(main())
