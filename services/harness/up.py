"""``t2h up --sim``: every T2H service as its own process on this machine, ready for a real Quest.

Starts a Zenoh router, the sensor service (sim driver, two DIGIT-like gels), haptics (calibrates
itself on start, with nothing touching the gels), autonomy, the commander (kinematic robot), the
simulated world (the gripper starts open around an object, the plum by default, so closing the
gripper is felt within a second or two) and the Quest bridge listening for the headset app
(ROS-TCP-Endpoint, port 10000). It prints the address to type into the Quest2ROS app, then shows a
one-line status (feedback, gripper width, autonomy) until SIGINT/SIGTERM, and stops every child it
started, by PID.

The operator's console (``t2h console``, a web page on 127.0.0.1:8090) starts with them and its
address is printed (``--console-port 0``: none).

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
from pathlib import Path

from t2h.schemas import keys
from t2h.schemas.messages import AutonomyState, HapticFeedback, RobotState
from t2h.services.runtime.collect import Collector
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import ProcessGroup
from t2h.services.runtime.service import open_session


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


def plan(args: argparse.Namespace, endpoint: str) -> list[tuple[str, list[str]]]:
    """(name, t2h argv) per child, in start order."""
    common = ["--set", f"robot={args.robot}"] + (["--config", args.config] if args.config else [])
    extra = {name: [] for name in ("sensor", "haptics", "autonomy", "commander", "world", "quest_bridge", "console")}
    for item in args.overrides:
        extra.setdefault("all", []).extend(["--set", item])
    children: list[tuple[str, list[str]]] = [
        ("router", ["router", "--set", f'router.listen=["{endpoint}"]']),
    ]
    if args.sim:
        extra["sensor"] += ["--set", "sensor.default.driver=sim"]
        extra["commander"] += ["--set", "commander.backend=kinematic"]
    extra["haptics"] += ["--set", "haptics.calibrate_on_start=true"]
    extra["quest_bridge"] += ["--set", f"quest_bridge.port={args.quest_port}",
                              "--set", f'quest_bridge.host="{args.quest_host}"']
    world = args.sim
    if world:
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
    order = ["sensor", "haptics"] + ([] if args.no_autonomy else ["autonomy"]) + ["commander"]
    order += (["world"] if world else []) + ["quest_bridge"]
    if console_enabled(args):
        extra["console"] += ["--set", f"console.port={args.console_port}"]
        order.append("console")
    for name in order:
        cmd = name.replace("_", "-")
        children.append((name, [cmd, *common, *extra[name], *extra.get("all", [])]))
    return children


def console_enabled(args: argparse.Namespace) -> bool:
    """The operator's console runs when asked for (a port) and installed (the console extra)."""
    import importlib.util

    return bool(args.console_port) and importlib.util.find_spec("aiohttp") is not None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t2h up", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sim", action="store_true", help="simulated sensors, kinematic robot, simulated object")
    p.add_argument("--config", help="TOML configuration file passed to every service")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override passed to every service (each ignores other services' sections)")
    p.add_argument("--robot", default="panda", help="robot id (key prefix t2h/<robot>/)")
    p.add_argument("--object", default="plum", help="simulated object between the fingers (with --sim)")
    p.add_argument("--router", default="tcp/127.0.0.1:7447",
                   help="endpoint of the Zenoh router to start (use tcp/0.0.0.0:7447 to let other machines in)")
    p.add_argument("--quest-host", default="0.0.0.0", help="address the Quest bridge listens on")
    p.add_argument("--quest-port", type=int, default=10000, help="port the Quest bridge listens on")
    p.add_argument("--console-port", type=int, default=8090,
                   help="port of the operator's console page on 127.0.0.1 (0 = no console)")
    p.add_argument("--no-autonomy", action="store_true", help="do not start the slip-prevention autonomy")
    p.add_argument("--logs", default="out/up/logs", help="folder for the services' logs")
    p.add_argument("--duration", type=float, default=0.0, help="stop by itself after this many seconds (0 = never)")
    return p


class Status:
    """The newest feedback, robot state and autonomy state, for the one-line status."""

    def __init__(self, session, robot: str):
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.object and args.sim:
        from t2h.services.sim import objects
        if args.object not in objects.NAMES:
            print(f"t2h up: unknown object {args.object!r}; one of {', '.join(objects.NAMES)}", file=sys.stderr)
            return 2
    host_port = args.router.split("/", 1)[-1]
    client_endpoint = args.router.replace("0.0.0.0", "127.0.0.1")
    try:
        with socket.socket() as s:  # clear error instead of a router that dies on a busy port
            s.bind((host_port.rsplit(":", 1)[0], int(host_port.rsplit(":", 1)[1])))
    except (OSError, ValueError) as exc:
        print(f"t2h up: cannot listen on {args.router}: {exc} (another router running? use --router)", file=sys.stderr)
        return 2
    group = ProcessGroup(Path(args.logs), {"T2H_ZENOH__CONNECT": json.dumps([client_endpoint])})
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = status = None
    code = 0
    try:
        for name, cmd in plan(args, args.router):
            group.start(name, cmd)
            if name == "router":
                time.sleep(0.5)
                session = open_session(ZenohConfig(mode="client", connect=[client_endpoint]))
                status = Status(session, args.robot)
        addrs = ", ".join(f"{a}:{args.quest_port}" for a in local_addresses())
        print(f"T2H is up ({'simulated' if args.sim else 'configured'} hardware, {len(group.children)} processes, "
              f"logs in {args.logs}).\n"
              f"  Quest2ROS app: set the ROS IP / port to one of {addrs}  (same Wi-Fi as this machine)\n"
              f"  A headset not on loopback is refused until paired: `t2h quest-bridge pair` lists it, "
              f"`t2h quest-bridge pair ADDRESS` confirms it\n"
              f"  Hold A and move the controller to drive the arm; back trigger closes the gripper, side trigger\n"
              f"  opens it; B recalibrates the sensors (nothing touching them). Ctrl-C stops everything.",
              flush=True)
        if args.console_port:
            print(f"  Operator console: http://127.0.0.1:{args.console_port}/  (a browser on this machine)"
                  if console_enabled(args) else "  Operator console: not installed (pip install 't2h[console]')",
                  flush=True)
        t0 = time.monotonic()
        tty = sys.stderr.isatty()
        last_print = 0.0
        while not stop.wait(0.2):
            dead = group.dead()
            if dead:
                c = dead[0]
                print(f"\nt2h up: {c.name} exited (code {c.proc.returncode}); stopping. Its log ends with:\n{c.tail()}",
                      file=sys.stderr)
                code = 1
                break
            now = time.monotonic() - t0
            if tty:
                print("\r" + status.line().ljust(100), end="", file=sys.stderr, flush=True)
            elif now - last_print >= 5.0:
                last_print = now
                print(status.line(), file=sys.stderr, flush=True)
            if args.duration and now >= args.duration:
                break
    finally:
        if status is not None:
            status.close()
        if session is not None:
            session.close()
        codes = group.stop()
        print(f"\nstopped: {', '.join(f'{n}={c}' for n, c in codes.items())}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
