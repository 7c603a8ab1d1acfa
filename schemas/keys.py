"""Every Zenoh key expression T2H uses, built only by the functions in this module.

Layout: ``t2h/<robot>/<branch>/...``. Data streams live under their producer's branch
(``tactile``, ``haptics``, ``operator``, ``robot``, ``autonomy``, ``sim``); requests that change
behaviour live under ``ctl/`` so a wildcard data subscriber (``t2h/panda/tactile/**``) never sees
control traffic. Robot, sensor, service and instance ids are single chunks (``[a-z0-9_]+``).
Sequence numbers and stamps are never in keys (they are in the message header).

Each key is declared once, as a :class:`KeySpec` (template, payload type, owner, QoS, note): the
builder functions below fill its template, and :data:`KEY_TABLE` (``t2h keys``, docs/keys.md, kept
in sync by a test) lists the same specs, so the table cannot drift from what the code builds.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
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


#: The commander reads controller state as a queue, not a latest value: the teleoperation
#: mapping's window mean (w = 5) needs every sample, in order.
CONTROL_FIFO = replace(CONTROL, buffer="fifo", depth=64)

QOS_NAMES = ("IMAGES", "CONTROL", "CONTROL_FIFO", "FEEDBACK", "STATE", "REQUEST", "EVENT", "HEALTH")


@dataclass(frozen=True)
class KeySpec:
    """One key: ``template`` below ``t2h/<robot>/`` with ``{placeholders}`` for single-chunk ids."""

    template: str
    payload: type[m.Message] | None
    owner: str
    qos: QoS
    note: str
    #: subscribers that buffer differently from ``qos`` (who -> QoS), e.g. the commander's FIFO
    readers: dict[str, QoS] = field(default_factory=dict)

    @property
    def pattern(self) -> str:
        """``t2h/<robot>/tactile/<sensor>/frame``: the template as the docs show it."""
        return f"{ROOT}/<robot>/" + re.sub(r"\{(\w+)\}", r"<\1>", self.template)

    def key(self, robot: str, **ids: str) -> str:
        """The concrete key: every placeholder filled with a checked id (or ``*`` / ``**``)."""
        names = re.findall(r"\{(\w+)\}", self.template)
        if set(ids) != set(names):
            raise ValueError(f"{self.template}: needs ids {names}, got {sorted(ids)}")
        vals = {n: v if v in ("*", "**") else check_id(v, n + " id") for n, v in ids.items()}
        return _k(robot, self.template.format(**vals))


TACTILE_FRAME = KeySpec("tactile/{sensor}/frame", m.TactileFrame, "sensor", IMAGES, "raw image, edge host")
TACTILE_JPEG = KeySpec("tactile/{sensor}/jpeg", m.TactileFrame, "sensor", IMAGES, "JPEG image, thin links (opt-in)")
TACTILE_CONTACT = KeySpec("tactile/{sensor}/contact", m.SensorContact, "haptics", STATE, "p per sensor, each frame")
TACTILE_VARIATION = KeySpec("tactile/{sensor}/variation", m.VariationImage, "haptics", IMAGES,
                            "Algorithm 1's binary image, a few Hz, computed only while subscribed (views)")
HAPTIC_FEEDBACK = KeySpec("haptics/feedback", m.HapticFeedback, "haptics", FEEDBACK, "f per frame, 20 Hz when idle")
CALIBRATION_STATUS = KeySpec("haptics/calibration", m.CalibrationStatus, "haptics", EVENT, "progress and result")
CALIBRATE = KeySpec("ctl/haptics/calibrate", m.CalibrationRequest, "any (commander: B button)", REQUEST,
                    "subscriber and queryable; the query replies with the final CalibrationStatus")
CONTROLLER_STATE = KeySpec("operator/{hand}/controller", m.ControllerState, "quest-bridge / script-operator / "
                           "sim-operator", CONTROL, "robot frame, at the app's rate",
                           readers={"commander": CONTROL_FIFO})
BRIDGE_ADMIN = KeySpec("ctl/quest_bridge/admin", m.BridgeRequest, "operator tools (`t2h quest-bridge pair`, "
                       "`takeover`, `status`), the console", REQUEST,
                       "subscriber and queryable; the query replies with a BridgeStatus")
ROBOT_STATE = KeySpec("robot/state", m.RobotState, "commander", STATE, ">= 100 Hz")
ROBOT_COMMAND = KeySpec("robot/command", m.OperatorCommand, "commander", STATE, "command actually applied")
GRASP_TIGHTEN = KeySpec("ctl/robot/tighten", m.GraspTighten, "autonomy", REQUEST, "one per slip")
ESTOP = KeySpec("ctl/robot/estop", m.EStop, "any", REQUEST, "latches until reset; subscriber and queryable")
AUTONOMY_ENABLE = KeySpec("ctl/autonomy/enable", m.AutonomyEnable, "commander (button) / any", REQUEST,
                          "subscriber and queryable")
AUTONOMY_STATE = KeySpec("autonomy/state", m.AutonomyState, "autonomy", STATE, "on change and at 10 Hz")
SLIP_EVENT = KeySpec("autonomy/slip", m.SlipEvent, "autonomy", EVENT, "one per detected slip")
SIM_CONTACT = KeySpec("sim/contact/{sensor}", m.SimContact, "world / press script", STATE,
                      "drives the sim sensor driver")
SIM_OBJECT = KeySpec("sim/object", m.ObjectState, "world", STATE, "simulated object")
HEALTH_KEY = KeySpec("health/{service}/{instance}", m.Health, "every service", HEALTH, "1 Hz")
ALIVE = KeySpec("alive/{service}/{instance}", None, "every service", HEALTH, "liveliness token")

KEY_TABLE: tuple[KeySpec, ...] = (
    TACTILE_FRAME, TACTILE_JPEG, TACTILE_CONTACT, TACTILE_VARIATION, HAPTIC_FEEDBACK, CALIBRATION_STATUS, CALIBRATE,
    CONTROLLER_STATE, BRIDGE_ADMIN, ROBOT_STATE, ROBOT_COMMAND, GRASP_TIGHTEN, ESTOP, AUTONOMY_ENABLE, AUTONOMY_STATE,
    SLIP_EVENT, SIM_CONTACT,
    SIM_OBJECT, HEALTH_KEY, ALIVE,
)


# ---- builders -----------------------------------------------------------------------------
def tactile_frame(robot: str, sensor: str) -> str:
    return TACTILE_FRAME.key(robot, sensor=sensor)


def tactile_jpeg(robot: str, sensor: str) -> str:
    return TACTILE_JPEG.key(robot, sensor=sensor)


def tactile_contact(robot: str, sensor: str) -> str:
    return TACTILE_CONTACT.key(robot, sensor=sensor)


def tactile_variation(robot: str, sensor: str) -> str:
    """Algorithm 1's binary images of one sensor (published only while someone subscribes)."""
    return TACTILE_VARIATION.key(robot, sensor=sensor)


def tactile_frames_all(robot: str) -> str:
    return TACTILE_FRAME.key(robot, sensor="*")


def haptic_feedback(robot: str) -> str:
    return HAPTIC_FEEDBACK.key(robot)


def calibration_status(robot: str) -> str:
    return CALIBRATION_STATUS.key(robot)


def calibrate(robot: str) -> str:
    """Calibration requests: a subscriber *and* a queryable on the same key."""
    return CALIBRATE.key(robot)


def controller_state(robot: str, hand: str) -> str:
    if hand not in ("left", "right"):
        raise ValueError(f"hand {hand!r} must be 'left' or 'right'")
    return CONTROLLER_STATE.key(robot, hand=hand)


def bridge_admin(robot: str) -> str:
    """The quest bridge's admin requests (pairing, takeover, status): a subscriber *and* a queryable."""
    return BRIDGE_ADMIN.key(robot)


def robot_state(robot: str) -> str:
    return ROBOT_STATE.key(robot)


def robot_command(robot: str) -> str:
    """The command the commander actually applied (after arbitration and limits)."""
    return ROBOT_COMMAND.key(robot)


def grasp_tighten(robot: str) -> str:
    return GRASP_TIGHTEN.key(robot)


def estop(robot: str) -> str:
    return ESTOP.key(robot)


def autonomy_enable(robot: str) -> str:
    return AUTONOMY_ENABLE.key(robot)


def autonomy_state(robot: str) -> str:
    return AUTONOMY_STATE.key(robot)


def slip_event(robot: str) -> str:
    return SLIP_EVENT.key(robot)


def sim_contact(robot: str, sensor: str) -> str:
    return SIM_CONTACT.key(robot, sensor=sensor)


def sim_object(robot: str) -> str:
    return SIM_OBJECT.key(robot)


def health(robot: str, service: str, instance: str) -> str:
    return HEALTH_KEY.key(robot, service=service, instance=instance)


def health_all(robot: str) -> str:
    return _k(robot, "health", "**")


def robot_all(robot: str) -> str:
    """``t2h/<robot>/**``: every stream of one robot (recorder, view)."""
    return _k(robot, "**")


def robot_prefix(robot: str) -> str:
    """``t2h/<robot>/``: what every key of one robot starts with."""
    return _k(robot) + "/"


def below(robot: str, pattern: str) -> str:
    """A key expression below ``t2h/<robot>/`` from a user's pattern (``tactile/**``, ``haptics/feedback``):
    each chunk an id, ``*`` or ``**``; raises ValueError otherwise."""
    chunks = pattern.strip("/").split("/")
    if not pattern.strip("/") or any(not (c in ("*", "**") or _ID.match(c)) for c in chunks):
        raise ValueError(f"key pattern {pattern!r}: chunks must be ids, * or ** (e.g. tactile/**)")
    return _k(robot, *chunks)


def spec_of(robot: str, key: str) -> KeySpec | None:
    """The :class:`KeySpec` a concrete key was built from (None for a key of no spec)."""
    prefix = robot_prefix(robot)
    if not key.startswith(prefix):
        return None
    rest = key[len(prefix):]
    for rx, spec in _spec_patterns():
        if rx.match(rest):
            return spec
    return None


_PATTERNS: list[tuple[re.Pattern, KeySpec]] = []


def _spec_patterns() -> list[tuple[re.Pattern, KeySpec]]:
    if not _PATTERNS:
        for spec in KEY_TABLE:
            rx = re.sub(r"\\\{(\w+)\\\}", "[a-z0-9_]{1,64}", re.escape(spec.template))
            _PATTERNS.append((re.compile(f"^{rx}$"), spec))
    return _PATTERNS


def alive(robot: str, service: str, instance: str) -> str:
    """Liveliness token of a running service instance."""
    return ALIVE.key(robot, service=service, instance=instance)


def alive_service(robot: str, service: str) -> str:
    return ALIVE.key(robot, service=service, instance="*")


def alive_all(robot: str) -> str:
    return _k(robot, "alive", "**")


def alive_prefix(robot: str) -> str:
    """``t2h/<robot>/alive/``: what a liveliness key starts with (the rest is service/instance)."""
    return _k(robot, "alive") + "/"


def qos_name(q: QoS) -> str:
    for name in QOS_NAMES:
        if globals()[name] == q:
            return name
    return "custom"


def _qos_cell(q: QoS) -> str:
    return (f"{qos_name(q)}: {str(q.priority).split('.')[-1]}, {'express, ' if q.express else ''}"
            f"{str(q.congestion).split('.')[-1]}, sub {q.buffer}{'' if q.buffer == 'latest' else f'({q.depth})'}")


def markdown_table() -> str:
    """The key table as Markdown (docs/keys.md embeds exactly this)."""
    rows = ["| key | payload | owner | QoS | note |", "|---|---|---|---|---|"]
    for k in KEY_TABLE:
        qos = _qos_cell(k.qos)
        for who, rq in k.readers.items():
            qos += f"; {who} reads it as sub {rq.buffer}({rq.depth})"
        payload = k.payload.__name__ if k.payload else "liveliness"
        rows.append(f"| `{k.pattern}` | {payload} | {k.owner} | {qos} | {k.note} |")
    return "\n".join(rows) + "\n"
