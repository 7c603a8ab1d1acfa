"""``t2h quest-bridge pair | takeover | status``: the operator's say over the headset port.

One-shot clients of a running bridge's admin key (``t2h/<robot>/ctl/quest_bridge/admin``, a
queryable; the console can use the same key):

- ``t2h quest-bridge status``: the app connections (which one drives), pending pairing requests
  (unknown addresses that tried to connect), paired and allowed addresses;
- ``t2h quest-bridge pair``: the same, and how to confirm a pending headset;
  ``t2h quest-bridge pair ADDRESS``: confirm that headset (it gets in on its next retry, about a
  second later); ``--remove ADDRESS``: unpair it (its open connections are closed);
- ``t2h quest-bridge takeover CONNECTION|ADDRESS``: hand the controls to that connection (or the
  newest streaming connection from that address) now; the commander then waits for the deadman to
  be pressed again.

Exit status: 0 done, 1 refused or no bridge answered, 2 bad arguments.
"""
from __future__ import annotations

from t2h.schemas import keys
from t2h.schemas.messages import BridgeRequest, BridgeStatus
from t2h.services.runtime.cli import ask, parse_settings, settings_parser, setup_logging, tool_header

from .config import QuestBridgeSettings

DESCRIPTIONS = {
    "status": "Show the Quest apps connected to a running bridge, who drives, and pending pairing requests.",
    "pair": "List pending headset pairing requests, or confirm one (ADDRESS), or --remove a paired headset.",
    "takeover": "Hand the controls to one app connection (its id, or the address of the headset).",
}


def describe(st: BridgeStatus) -> str:
    lines = []
    if st.connections:
        lines.append("connections:")
        for c in st.connections:
            what = f"streaming for {c.streamed_ms / 1000:.1f} s" if c.streaming else \
                ("registered, not streaming" if c.registered else "not an app yet (no registration)")
            lines.append(f"  #{c.connection:<4} {c.peer:24} {c.app or '-':10} {what}{'   DRIVES' if c.owner else ''}")
    else:
        lines.append("connections: none")
    if st.pending:
        lines.append("pending pairing requests (unknown headsets that tried to connect):")
        for p in st.pending:
            lines.append(f"  {p.address:24} {p.attempts} attempts, last {p.last_seen_s_ago:.1f} s ago: "
                         f"confirm with `t2h quest-bridge pair {p.address}`")
    lines.append("paired: " + (", ".join(st.paired) or "none"))
    lines.append("allowed without pairing: " + (", ".join(st.allow) or "none"))
    return "\n".join(lines)


def main(command: str, argv: list[str]) -> int:
    prog = f"t2h quest-bridge {command}"
    parser = settings_parser(prog, DESCRIPTIONS[command], QuestBridgeSettings, "quest_bridge")
    if command == "pair":
        parser.add_argument("address", nargs="?", default="", help="the headset's IP address to pair")
        parser.add_argument("--remove", action="store_true", help="unpair ADDRESS instead")
    elif command == "takeover":
        parser.add_argument("target", help="a connection id (from `t2h quest-bridge status`) or a headset address")
    parser.add_argument("--timeout-s", type=float, default=3.0, help="how long to wait for the bridge's reply")
    args, settings = parse_settings(parser, QuestBridgeSettings, argv)
    setup_logging(settings.log_level)
    h = tool_header("quest_bridge_cli")
    if command == "pair" and args.address:
        req = BridgeRequest(header=h, action="unpair" if args.remove else "pair", address=args.address[:64])
    elif command == "pair" and args.remove:
        parser.exit(2, f"{prog}: --remove needs the ADDRESS to unpair\n")
    elif command == "takeover":
        t = args.target.strip()
        req = BridgeRequest(header=h, action="takeover", connection=int(t)) if t.isdigit() else \
            BridgeRequest(header=h, action="takeover", address=t[:64])
    else:
        req = BridgeRequest(header=h, action="status")
    st = ask(prog, settings, keys.bridge_admin(settings.robot), req, BridgeStatus, args.timeout_s, who="quest-bridge")
    if st is None:
        return 1
    if st.message:
        print(("" if st.ok else "refused: ") + st.message)
    print(describe(st))
    return 0 if st.ok else 1
