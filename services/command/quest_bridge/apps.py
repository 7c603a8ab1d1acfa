"""The Quest apps as the bridge sees them: which topic means what, and which ROS1 message carries it.

The only app-specific part of the bridge (pure: no sockets, no Zenoh). Two apps speak to the
ROS-TCP endpoint: the stock Quest2ROS app (``q2r_<hand>_hand_*`` topics) and the paper's Unity app
(``ovr_*`` and ``haptic_feedback``). :func:`route` names a topic's meaning, :func:`updates_from`
turns one app message into the core's :class:`~.logic.HandUpdate` s, :func:`haptic_payload` encodes
one vibration command for the app that asked for it, and :func:`make_core` builds the
transport-independent core (:mod:`.logic`) from the settings, with each app's axis map.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from . import ros1
from .config import QuestBridgeConfig
from .logic import BridgeCore, HandUpdate, HapticSend

QUEST2ROS = "quest2ros"
PAPER_APP = "paper_app"


@dataclass(frozen=True)
class Route:
    app: str
    kind: Literal["twist", "pose", "inputs", "buttons", "vel", "haptic"]
    hand: str | None  # None: the message covers both hands / names the hand itself
    cls: type


_Q2R = re.compile(r"^q2r_(left|right)_hand_(twist|pose|inputs|haptic_feedback)$")
_OVR_VEL = re.compile(r"^ovr_(left|right)_hand_vel$")
_Q2R_KINDS = {"twist": ros1.Twist, "pose": ros1.PoseStamped, "inputs": ros1.OVR2ROSInputs,
              "haptic_feedback": ros1.OVR2ROSHapticFeedback}

#: What the bridge offers to subscribe to (answered in __topic_list).
ADVERTISED: tuple[tuple[str, str], ...] = (
    ("q2r_left_hand_haptic_feedback", ros1.OVR2ROSHapticFeedback.ROS_TYPE),
    ("q2r_right_hand_haptic_feedback", ros1.OVR2ROSHapticFeedback.ROS_TYPE),
    ("haptic_feedback", ros1.HapticFeedback.ROS_TYPE),
)


def route(topic: str) -> Route | None:
    """What a topic of either app means (a leading ``/`` is tolerated), or None if we do not use it."""
    t = topic[1:] if topic.startswith("/") else topic
    m = _Q2R.match(t)
    if m:
        kind = m.group(2)
        return Route(QUEST2ROS, "haptic" if kind == "haptic_feedback" else kind, m.group(1), _Q2R_KINDS[kind])
    if t == "ovr_inputs":
        return Route(PAPER_APP, "buttons", None, ros1.OVRButtons)
    m = _OVR_VEL.match(t)
    if m:
        return Route(PAPER_APP, "vel", m.group(1), ros1.OVRHandPosRotVel)
    if t == "haptic_feedback":
        return Route(PAPER_APP, "haptic", None, ros1.HapticFeedback)
    return None


def updates_from(r: Route, msg) -> list[HandUpdate]:
    """The hand updates one app message carries (app frame)."""
    if isinstance(msg, ros1.Twist):
        return [HandUpdate(r.hand, linear=msg.linear, angular=msg.angular)]
    if isinstance(msg, ros1.PoseStamped):
        return [HandUpdate(r.hand, position=msg.position, orientation=msg.orientation, publish=False)]
    if isinstance(msg, ros1.OVR2ROSInputs):
        return [HandUpdate(r.hand, button_a=msg.button_lower, button_b=msg.button_upper, index_trigger=msg.press_index,
                           grip_trigger=msg.press_middle,
                           thumbstick=(msg.thumb_stick_horizontal, msg.thumb_stick_vertical))]
    if isinstance(msg, ros1.OVRHandPosRotVel):
        return [HandUpdate(r.hand, linear=(msg.vel_x, msg.vel_y, msg.vel_z),
                           angular=(msg.vel_eul_x, msg.vel_eul_y, msg.vel_eul_z))]
    if isinstance(msg, ros1.OVRButtons):
        return [HandUpdate("right", button_a=msg.rh_one_a, button_b=msg.rh_two_b, index_trigger=msg.rh_st,
                           grip_trigger=msg.rh_lt, thumbstick=(msg.rh_asx, msg.rh_asy)),
                HandUpdate("left", button_a=msg.lh_three_x, button_b=msg.lh_four_y, index_trigger=msg.lh_st,
                           grip_trigger=msg.lh_lt, thumbstick=(msg.lh_asx, msg.lh_asy))]
    return []


def haptic_payload(send: HapticSend) -> bytes:
    """The ROS1 message a sink's app expects for one vibration command."""
    if send.sink.kind == PAPER_APP:
        return ros1.HapticFeedback(send.frequency, send.amplitude, send.hand).serialize()
    return ros1.OVR2ROSHapticFeedback(send.frequency, send.amplitude).serialize()


def make_core(cfg: QuestBridgeConfig) -> BridgeCore:
    """The bridge core for these settings: each app's axis map, ownership, the haptic schedule."""
    return BridgeCore(
        axis_maps={QUEST2ROS: cfg.q2r_axis_map.axis_map(), PAPER_APP: cfg.axis_map.axis_map()},
        default_axis_map=cfg.axis_map.axis_map(), ownership=cfg.ownership, haptic_hand=cfg.hand,
        haptics_to=cfg.haptics_to, refresh_period_ms=cfg.refresh_period_ms,
        feedback_max_age_ms=cfg.feedback_max_age_ms, require_haptics_alive=cfg.require_haptics_alive,
        claim_after_ms=cfg.claim_after_ms, stream_gap_ms=cfg.stream_gap_ms, owner_timeout_ms=cfg.owner_timeout_ms)
