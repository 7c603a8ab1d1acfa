"""``t2h``: one console command, one subcommand per process.

Subcommands are imported lazily so ``t2h --help`` stays fast and a missing optional dependency
(franky) only matters to the subcommand that needs it.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys

#: name -> (module, one-line description). Each module has ``main(argv) -> int``.
COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("services.runtime.router", "a Zenoh router the services connect to (clients)"),
    "sensor": ("services.sensor.service", "tactile sensor service: DIGIT / UVC / replay / sim drivers"),
    "haptics": ("services.haptics.service", "T2H haptics service: Algorithms 1-2, calibration"),
    "press": ("services.sim.press", "scripted press-and-release of a simulated object on the sim gels"),
    "calibrate": ("services.haptics.calibrate_cli", "ask the haptics service to calibrate and wait for it"),
    "demo": ("services.demo", "run the whole simulated loop, print a summary and plot feedback"),
    "bench": ("bench.__main__", "benchmarks (ratios against a baseline measured in the same run)"),
    "health": ("services.runtime.health_cli", "which services are alive, and their health messages"),
    "wan-proxy": ("services.runtime.wanproxy", "user-space TCP proxy adding WAN delay, jitter, outages"),
    "keys": ("schemas.keys_cli", "print the key-expression table"),
    "record": ("services.sensor.record", "record tactile frames from Zenoh into a folder for the replay driver"),
}


def _optional(name: str, module: str, doc: str) -> None:
    COMMANDS[name] = (module, doc)


# Command path, autonomy and world (present once their modules exist).
for _name, _mod, _doc in (
    ("quest-bridge", "services.command.quest_bridge", "Quest app bridge (ROS-TCP-Endpoint v0.7.0, no ROS)"),
    ("operator", "services.command.scripted", "scripted operator publishing controller state"),
    ("commander", "services.command.commander", "robot commander: mapping, arbitration, safety, backends"),
    ("autonomy", "services.autonomy.service", "slip-prevention partial autonomy (Algorithm 3)"),
    ("world", "services.sim.world", "simulated object between the fingers"),
    ("experiment", "services.sim.experiment", "the paper's Section V experiment in simulation"),
    ("up", "services.up", "start every service as separate processes"),
):
    if importlib.util.find_spec(_mod) is not None:
        _optional(_name, _mod, _doc)


def usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: t2h <command> [options]   (t2h <command> --help for its options)", "", "commands:"]
    lines += [f"  {n.ljust(width)}  {d}" for n, (_, d) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"t2h: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
