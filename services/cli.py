"""``t2h``: one console command, one subcommand per process.

Subcommands are imported lazily so ``t2h --help`` stays fast and a missing optional dependency
(franky) only matters to the subcommand that needs it.
"""
from __future__ import annotations

import importlib
import sys

#: name -> (module, one-line description). Each module has ``main(argv) -> int``.
COMMANDS: dict[str, tuple[str, str]] = {
    # the services (each its own process)
    "router": ("t2h.services.tools.router", "a Zenoh router the services connect to (clients)"),
    "sensor": ("t2h.services.sensor.service", "tactile sensor service: DIGIT / UVC / replay / sim drivers"),
    "haptics": ("t2h.services.haptics.service", "T2H haptics service: Algorithms 1-2, calibration"),
    "autonomy": ("t2h.services.autonomy.service", "slip-prevention partial autonomy (Algorithm 3)"),
    "quest-bridge": ("t2h.services.command.quest_bridge.service", "Quest app bridge (ROS-TCP-Endpoint v0.7.0, no ROS)"),
    "commander": ("t2h.services.command.commander.service", "robot commander: mapping, arbitration, safety, backends"),
    "script-operator": ("t2h.services.command.script_operator.service",
                        "plays a script (a timeline of controller states) as the operator"),
    "world": ("t2h.services.sim.service", "simulated object between the fingers"),
    "console": ("t2h.services.console.service", "the operator's web page: live view, calibrate, autonomy, E-stop"),
    "press": ("t2h.services.sim.press.service", "scripted press-and-release of a simulated object on the sim gels"),
    # the harness (starts and drives services)
    "up": ("t2h.services.harness.up", "start every service as separate processes"),
    "demo": ("t2h.services.harness.demo", "run the whole simulated loop, print a summary and plot feedback"),
    "experiment": ("t2h.services.harness.experiment", "the paper's Section V experiment in simulation"),
    "sim-operator": ("t2h.services.harness.sim_operator.service",
                     "a simulated human operator that acts on the vibration it feels (experiment)"),
    # tools
    "calibrate": ("t2h.services.tools.calibrate", "ask the haptics service to calibrate and wait for it"),
    "health": ("t2h.services.tools.health", "which services are alive, and their health messages"),
    "record": ("t2h.services.recorder.service", "record every stream (or a subset) into one MCAP file; --info FILE"),
    "inspect": ("t2h.services.tools.inspect", "what an MCAP recording holds: streams, counts, rates, gaps"),
    "replay": ("t2h.services.tools.replay", "republish a recording on Zenoh; through haptics/autonomy, compare f"),
    "sample-session": ("t2h.services.tools.sample_session", "record the small grasp-with-slip session of the replay test"),
    "view": ("t2h.services.tools.view", "live Foxglove WebSocket view of a running system (loopback by default)"),
    "certs": ("t2h.services.tools.certs", "make the lab CA, each site's certificate and the passwords (mTLS, ACL)"),
    "wan-proxy": ("t2h.services.tools.wanproxy", "user-space TCP proxy adding WAN delay, jitter, outages"),
    "keys": ("t2h.services.tools.keys", "print the key-expression table"),
    "bench": ("t2h.bench.__main__", "benchmarks (ratios against a baseline measured in the same run)"),
}


def usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: t2h <command> [options]   (t2h <command> --help for its options; t2h --version)", "",
             "commands:"]
    lines += [f"  {n.ljust(width)}  {d}" for n, (_, d) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    if argv[0] in ("-V", "--version", "version"):
        from t2h import __version__

        print(f"t2h {__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"t2h: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


def exit_now(rc: int) -> None:
    """End the process with ``rc`` once a command has returned: every service has closed its session
    and its files by then. The interpreter's own teardown is skipped on purpose: it was seen to
    block for seconds in the finalizers of Zenoh objects (garbage collection at exit, on a loaded
    machine), long enough for a launcher's stop timeout to SIGKILL a process that had stopped
    cleanly."""
    import logging
    import os

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more to say
            pass
    logging.shutdown()
    os._exit(rc)


def run() -> None:
    """The process entry point (the ``t2h`` console script and ``python -m t2h``)."""
    exit_now(main())


if __name__ == "__main__":
    run()
