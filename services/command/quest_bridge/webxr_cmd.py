"""``t2h quest-webxr``: the Quest bridge with its WebXR page on (``quest_bridge.webxr.enabled = true``).

Not a second process: the page is a front end of the same bridge as the ROS-TCP apps, so one core
decides who drives whichever way a headset connects (a page and an app never both publish the
controller). Running it beside a ``t2h quest-bridge`` of the same robot fails on the ROS-TCP port,
as two bridges would.
"""
from __future__ import annotations

import sys

from .service import main as bridge_main


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("pair", "takeover", "status"):  # the operator's commands: the same bridge
        return bridge_main(argv)
    # first, so that a --set of the user's (e.g. quest_bridge.webxr.port) still applies after it
    return bridge_main(["--set", "quest_bridge.webxr.enabled=true", *argv], prog="t2h quest-webxr")
