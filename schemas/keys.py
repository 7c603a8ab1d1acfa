"""Every Zenoh key expression T2H uses, built only by the functions in this module.

Layout: ``t2h/<robot>/<branch>/...``. Data streams live under their producer's branch
(``tactile``, ``haptics``, ``operator``, ``robot``, ``autonomy``, ``sim``); requests that change
behaviour live under ``ctl/`` so a wildcard data subscriber (``t2h/panda/tactile/**``) never sees
control traffic. Robot, sensor, service and instance ids are single chunks (``[a-z0-9_]+``).
Sequence numbers and stamps are never in keys (they are in the message header).

The table in ``docs/keys.md`` is generated from :data:`KEY_TABLE` (``t2h keys``); a test keeps the
two in sync.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

import zenoh

from . import messages as m

_ID = re.compile(r"^[a-z0-9_]{1,64}$")
ROOT = "t2h"


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid single-chunk id, else raise ``ValueError``."""
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"{what} {value!r} must match [a-z0-9_]{{1,64}} (one key chunk)")
    return value


def _k(robot: str, *chunks: str) -> str:
    return "/".join((ROOT, check_id(robot, "robot id"), *chunks))


# ---- tactile ------------------------------------------------------------------------------
def tactile_frame(robot: str, sensor: str) -> str:
    return _k(robot, "tactile", check_id(sensor, "sensor id"), "frame")


def tactile_jpeg(robot: str, sensor: str) -> str:
    return _k(robot, "tactile", check_id(sensor, "sensor id"), "jpeg")


def tactile_contact(robot: str, sensor: str) -> str:
    return _k(robot, "tactile", check_id(sensor, "sensor id"), "contact")


def tactile_frames_all(robot: str) -> str:
    return _k(robot, "tactile", "*", "frame")


# ---- haptics ------------------------------------------------------------------------------
def haptic_feedback(robot: str) -> str:
    return _k(robot, "haptics", "feedback")


def calibration_status(robot: str) -> str:
    return _k(robot, "haptics", "calibration")


def calibrate(robot: str) -> str:
    """Calibration requests: a subscriber *and* a queryable on the same key."""
    return _k(robot, "ctl", "haptics", "calibrate")


# ---- operator / robot ---------------------------------------------------------------------
def controller_state(robot: str, hand: str) -> str:
    if hand not in ("left", "right"):
        raise ValueError(f"hand {hand!r} must be 'left' or 'right'")
    return _k(robot, "operator", hand, "controller")


def robot_state(robot: str) -> str:
    return _k(robot, "robot", "state")


def robot_command(robot: str) -> str:
    """The command the commander actually applied (after arbitration and limits)."""
    return _k(robot, "robot", "command")


def grasp_tighten(robot: str) -> str:
    return _k(robot, "ctl", "robot", "tighten")


def estop(robot: str) -> str:
    return _k(robot, "ctl", "robot", "estop")


# ---- autonomy -----------------------------------------------------------------------------
def autonomy_enable(robot: str) -> str:
    return _k(robot, "ctl", "autonomy", "enable")


def autonomy_state(robot: str) -> str:
    return _k(robot, "autonomy", "state")


def slip_event(robot: str) -> str:
    return _k(robot, "autonomy", "slip")


# ---- simulation ---------------------------------------------------------------------------
def sim_contact(robot: str, sensor: str) -> str:
    return _k(robot, "sim", "contact", check_id(sensor, "sensor id"))


def sim_object(robot: str) -> str:
    return _k(robot, "sim", "object")


# ---- runtime ------------------------------------------------------------------------------
def health(robot: str, service: str, instance: str) -> str:
    return _k(robot, "health", check_id(service, "service"), check_id(instance, "instance"))


def health_all(robot: str) -> str:
    return _k(robot, "health", "**")


def alive(robot: str, service: str, instance: str) -> str:
    """Liveliness token of a running service instance."""
    return _k(robot, "alive", check_id(service, "service"), check_id(instance, "instance"))


def alive_service(robot: str, service: str) -> str:
    return _k(robot, "alive", check_id(service, "service"), "*")


# ---- QoS ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class QoS:
    """How a key is published and how its subscribers buffer it.

    ``latest``: subscribers keep only the newest sample (images, state); ``fifo``: they keep every
    sample up to ``depth`` (requests and events, which must not be lost).
    """

    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    express: bool
    buffer: Literal["latest", "fifo"]
    depth: int = 1

    def publisher_kwargs(self) -> dict:
        return {"priority": self.priority, "congestion_control": self.congestion, "express": self.express}


P, C = zenoh.Priority, zenoh.CongestionControl
#: Images: bulk data, dropped under congestion, newest value wins.
IMAGES = QoS(P.DATA, C.DROP, express=False, buffer="latest")
#: Operator control and haptic feedback: sent at once (express), top priority, newest wins. Dropping
#: under congestion is deliberate: a late sample is worse than none and the watchdogs cover loss.
CONTROL = QoS(P.REAL_TIME, C.DROP, express=True, buffer="latest")
FEEDBACK = QoS(P.INTERACTIVE_HIGH, C.DROP, express=True, buffer="latest")
#: Per-sensor results and robot state: frequent, newest wins.
STATE = QoS(P.DATA_HIGH, C.DROP, express=True, buffer="latest")
#: Requests and events: never dropped by Zenoh, every one delivered in order.
REQUEST = QoS(P.INTERACTIVE_HIGH, C.BLOCK, express=True, buffer="fifo", depth=64)
EVENT = QoS(P.DATA_HIGH, C.BLOCK, express=True, buffer="fifo", depth=256)
#: Health: 1 Hz, lowest priority.
HEALTH = QoS(P.DATA_LOW, C.DROP, express=False, buffer="latest")


@dataclass(frozen=True)
class KeyInfo:
    pattern: str
    payload: type[m.Message] | None
    owner: str
    qos: QoS
    note: str


KEY_TABLE: tuple[KeyInfo, ...] = (
    KeyInfo("t2h/<robot>/tactile/<sensor>/frame", m.TactileFrame, "sensor", IMAGES, "raw image, edge host"),
    KeyInfo("t2h/<robot>/tactile/<sensor>/jpeg", m.TactileFrame, "sensor", IMAGES, "JPEG image, thin links (opt-in)"),
    KeyInfo("t2h/<robot>/tactile/<sensor>/contact", m.SensorContact, "haptics", STATE, "p per sensor, each frame"),
    KeyInfo("t2h/<robot>/haptics/feedback", m.HapticFeedback, "haptics", FEEDBACK, "f per frame, 20 Hz when idle"),
    KeyInfo("t2h/<robot>/haptics/calibration", m.CalibrationStatus, "haptics", EVENT, "progress and result"),
    KeyInfo("t2h/<robot>/ctl/haptics/calibrate", m.CalibrationRequest, "any (commander: B button)", REQUEST,
            "subscriber and queryable; the query replies with the final CalibrationStatus"),
    KeyInfo("t2h/<robot>/operator/<hand>/controller", m.ControllerState, "quest-bridge / scripted operator",
            CONTROL, "robot frame, at the app's rate"),
    KeyInfo("t2h/<robot>/robot/state", m.RobotState, "commander", STATE, ">= 100 Hz"),
    KeyInfo("t2h/<robot>/robot/command", m.OperatorCommand, "commander", STATE, "command actually applied"),
    KeyInfo("t2h/<robot>/ctl/robot/tighten", m.GraspTighten, "autonomy", REQUEST, "one per slip"),
    KeyInfo("t2h/<robot>/ctl/robot/estop", m.EStop, "any", REQUEST, "latches until reset"),
    KeyInfo("t2h/<robot>/ctl/autonomy/enable", m.AutonomyEnable, "commander (button) / any", REQUEST,
            "subscriber and queryable"),
    KeyInfo("t2h/<robot>/autonomy/state", m.AutonomyState, "autonomy", STATE, "on change and at 10 Hz"),
    KeyInfo("t2h/<robot>/autonomy/slip", m.SlipEvent, "autonomy", EVENT, "one per detected slip"),
    KeyInfo("t2h/<robot>/sim/contact/<sensor>", m.SimContact, "world / press script", STATE,
            "drives the sim sensor driver"),
    KeyInfo("t2h/<robot>/sim/object", m.ObjectState, "world", STATE, "simulated object"),
    KeyInfo("t2h/<robot>/health/<service>/<instance>", m.Health, "every service", HEALTH, "1 Hz"),
    KeyInfo("t2h/<robot>/alive/<service>/<instance>", None, "every service", HEALTH, "liveliness token"),
)


def qos_name(q: QoS) -> str:
    for name in ("IMAGES", "CONTROL", "FEEDBACK", "STATE", "REQUEST", "EVENT", "HEALTH"):
        if globals()[name] == q:
            return name
    return "custom"


def markdown_table() -> str:
    """The key table as Markdown (docs/keys.md embeds exactly this)."""
    rows = ["| key | payload | owner | QoS | note |", "|---|---|---|---|---|"]
    for k in KEY_TABLE:
        q = k.qos
        qos = (
            f"{qos_name(q)}: {str(q.priority).split('.')[-1]}, {'express, ' if q.express else ''}"
            f"{str(q.congestion).split('.')[-1]}, sub {q.buffer}{'' if q.buffer == 'latest' else f'({q.depth})'}"
        )
        payload = k.payload.__name__ if k.payload else "liveliness"
        rows.append(f"| `{k.pattern}` | {payload} | {k.owner} | {qos} | {k.note} |")
    return "\n".join(rows) + "\n"
