"""``t2h quest-bridge``: the headset side of T2H, speaking the Quest apps' own protocol (no ROS).

The stock Quest2ROS app and the paper's Unity app both connect to a ROS-TCP-Endpoint v0.7.0 (ROS1
mode); this service *is* that endpoint (:mod:`.rostcp`), so both connect to it unchanged. It

- publishes each hand's controller state (``t2h/<robot>/operator/<hand>/controller``,
  :class:`~schemas.messages.ControllerState`, robot frame via the configured axis map, stamp =
  arrival time at the bridge) whenever the owning app sends a velocity or inputs message;
- sends the haptic feedback (``t2h/<robot>/haptics/feedback``) to the configured hand of every
  app that subscribed to a haptic topic, on the exact topic string it subscribed with: on every
  new value, again every ``haptic_refresh_ms`` (the headset stops by itself 2 s after the last
  command), and amplitude 0 when the feedback is older than ``feedback_max_age_ms`` or the haptics
  service's liveliness token is gone.

The app-specific part (which topic means what, which ROS message carries it) is the small
adapter below; ownership, merging, the axis map and the haptic schedule are in
:mod:`.logic`, which a WebXR transport can reuse. Socket threads only hand data over: the
service loop drains the server's events, publishes on Zenoh and queues the haptic frames.
"""
from __future__ import annotations

import collections
import re
import time
from dataclasses import dataclass
from typing import ClassVar, Literal

import pydantic
import zenoh
from pydantic import Field, field_validator

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, HapticFeedback
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.config import Frozen, ServiceSettings
from t2h.services.runtime.service import Service

from . import ros1, rostcp
from .logic import (
    AUTHORS_ANGULAR,
    AUTHORS_LINEAR,
    HANDS,
    AxisMap,
    BridgeCore,
    HandUpdate,
    HapticSend,
    HapticSink,
    SampleError,
    parse_axes,
)

QUEST2ROS = "quest2ros"
#: The refresh is scheduled this fraction of ``haptic_refresh_ms`` after the last send, so that
#: scheduling and network jitter never stretch a gap past the configured bound.
REFRESH_MARGIN = 0.8
PAPER_APP = "paper_app"


# --------------------------------------------------------------------------------------------
# Configuration ([quest_bridge])
# --------------------------------------------------------------------------------------------


class AxisMapConfig(Frozen):
    linear: tuple[str, str, str] = Field(
        AUTHORS_LINEAR, description="robot (x, y, z) velocity from the app's axes, e.g. ['-x','-z','y'] (authors)")
    angular: tuple[str, str, str] = Field(
        AUTHORS_ANGULAR, description="robot angular (x, y, z) from the app's, e.g. ['y','-z','-x'] (authors)")

    @field_validator("linear", "angular")
    @classmethod
    def _valid(cls, v: tuple[str, str, str]) -> tuple[str, str, str]:
        parse_axes(v)
        return v

    def axis_map(self) -> AxisMap:
        return AxisMap(tuple(self.linear), tuple(self.angular))


class QuestBridgeConfig(Frozen):
    host: str = Field("0.0.0.0", description="address to listen on (0.0.0.0 = every interface)")
    port: int = Field(10000, ge=0, le=65535, description="ROS-TCP-Endpoint port the apps connect to (0 = any free)")
    hand: Literal["left", "right", "message"] = Field(
        "right", description="controller that vibrates; 'message' = the hand named in each feedback (paper: right)")
    axis_map: AxisMapConfig = Field(default_factory=AxisMapConfig,
                                    description="paper app (ovr_*): Unity world frame -> robot frame")
    q2r_axis_map: AxisMapConfig = Field(default_factory=AxisMapConfig,
                                        description="Quest2ROS app (q2r_*): app frame -> robot frame")
    ownership: Literal["newest", "first", "all"] = Field(
        "newest", description="which connected app drives the robot: newest, first, or all of them")
    haptics_to: Literal["all", "owner"] = Field(
        "all", description="apps that get the vibration: every subscribed app, or only the owner(s)")
    feedback_max_age_ms: float = Field(250.0, gt=0, le=10000,
                                       description="older feedback counts as missing: amplitude 0 [ms]")
    haptic_refresh_ms: float = Field(500.0, gt=0, le=1900,
                                     description="re-send the vibration at least this often (headset stops after 2 s) [ms]")
    require_haptics_alive: bool = Field(True, description="amplitude 0 while no haptics service liveliness token exists")
    max_connections: int = Field(8, ge=1, le=256, description="simultaneous app connections")
    max_payload_bytes: int = Field(65536, ge=64, le=16 * 1024 * 1024, description="largest frame payload accepted [bytes]")
    frame_timeout_ms: float = Field(2000.0, gt=0, description="a frame must complete within this, else close [ms]")
    idle_timeout_ms: float = Field(30000.0, ge=0, description="close a connection silent for this long; 0 = never [ms]")
    max_send_buffer_bytes: int = Field(262144, ge=1024, description="unsent bytes per app before it counts as stalled")


class QuestBridgeSettings(ServiceSettings):
    section: ClassVar[str] = "quest_bridge"
    quest_bridge: QuestBridgeConfig = Field(default_factory=QuestBridgeConfig)


# --------------------------------------------------------------------------------------------
# The Quest apps: topic -> meaning (the only app-specific part)
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# The service
# --------------------------------------------------------------------------------------------


class QuestBridgeService(Service):
    name = "quest-bridge"

    def setup(self) -> None:
        cfg: QuestBridgeConfig = self.settings.quest_bridge
        self.cfg = cfg
        self.core = BridgeCore(
            axis_maps={QUEST2ROS: cfg.q2r_axis_map.axis_map(), PAPER_APP: cfg.axis_map.axis_map()},
            default_axis_map=cfg.axis_map.axis_map(), ownership=cfg.ownership, haptic_hand=cfg.hand,
            haptics_to=cfg.haptics_to, refresh_period_s=REFRESH_MARGIN * cfg.haptic_refresh_ms / 1000.0)
        self.outs = {h: self.publisher(keys.controller_state(self.robot, h), keys.CONTROL) for h in HANDS}
        self.feedback = self.subscribe(keys.haptic_feedback(self.robot), HapticFeedback, keys.FEEDBACK,
                                       max_age_s=cfg.feedback_max_age_ms / 1000.0)
        # Liveliness: the callback only records the change; the loop applies it.
        self._alive_changes: collections.deque[tuple[bool, str]] = collections.deque()
        self._alive_tokens: set[str] = set()
        self._decls.append(self.session.liveliness().declare_subscriber(
            keys.alive_service(self.robot, "haptics"), self._on_alive, history=True))
        self.lat = self.latency_window("arrival_to_publish")
        self.stats = {"states_out": 0, "haptic_out": 0, "bad_samples": 0, "ignored_topics": 0, "wrong_type": 0}
        self._owners: tuple = ()
        self._last_bad_log = 0.0
        self.server = rostcp.RosTcpServer(
            rostcp.ServerConfig(
                host=cfg.host, port=cfg.port, max_connections=cfg.max_connections,
                max_payload_bytes=cfg.max_payload_bytes, frame_timeout_s=self.clock.to_wall(cfg.frame_timeout_ms / 1e3),
                idle_timeout_s=self.clock.to_wall(cfg.idle_timeout_ms / 1e3),
                max_send_buffer_bytes=cfg.max_send_buffer_bytes, advertised=ADVERTISED),
            notify=self._wake.set, now_ns=self.clock.now_ns, logger=self.log)
        self.server.start()  # a busy port raises OSError with a plain message: exit code 2, no traceback

    @property
    def port(self) -> int:
        return self.server.port

    # Runs on a Zenoh thread: record and wake, nothing else.
    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._alive_changes.append((sample.kind == zenoh.SampleKind.PUT, str(sample.key_expr)))
        self._wake.set()

    def feedback_fresh(self) -> bool:
        """The newest feedback taken so far is younger than ``feedback_max_age_ms`` (consumes nothing)."""
        rec = self.feedback.last
        return rec is not None and self.clock.age_s(rec.recv_wall) <= self.feedback.max_age_s

    def haptics_alive(self) -> bool:
        return bool(self._alive_tokens) or not self.cfg.require_haptics_alive

    # ---- the loop ---------------------------------------------------------------------------
    def loop(self) -> None:
        while not self.stopping():
            self._wake.clear()  # before the step, so nothing that arrives during it is missed
            self.step()
            # Wake for the next refresh, and often enough to zero stale feedback within ~50 ms.
            sim_wait = min(0.05, self.core.seconds_to_refresh(self.clock.monotonic()))
            self._wake.wait(self.clock.to_wall(max(sim_wait, 0.002)))

    def step(self) -> None:
        while self._alive_changes:
            put, key = self._alive_changes.popleft()
            (self._alive_tokens.add if put else self._alive_tokens.discard)(key)
        alive = self.haptics_alive()
        sends: list[HapticSend] = []
        # Only take() consumes feedback samples (Input.fresh() would take and drop them as "new" values).
        new_feedback = self.feedback.take()
        fresh = self.feedback_fresh()
        for ev in self.server.events():
            sends += self.handle_event(ev, fresh, alive)
        for rec in new_feedback:
            fb: HapticFeedback = rec.msg
            sends += self.core.set_feedback(fb.amplitude, fb.frequency, fb.hand, self.clock.monotonic(), alive)
        sends += self.core.poll(self.clock.monotonic(), fresh, alive)
        self.deliver(sends)
        if self.core.owners != self._owners:
            self._owners = self.core.owners
            if self._owners:
                self.log.info("controls owned by %s", ", ".join(f"connection {o} {self.core.label(o)}"
                                                                  for o in self._owners))
            else:
                self.log.info("no app owns the controls")
        flags = []
        if not self.core.clients:
            flags.append("no_app")
        if self.cfg.require_haptics_alive and not self._alive_tokens:
            flags.append("haptics:absent")
        elif not fresh:
            flags.append("feedback:stale")
        self.flags = flags

    def handle_event(self, ev, fresh: bool, alive: bool) -> list[HapticSend]:
        if isinstance(ev, rostcp.Data):
            self.handle_data(ev)
        elif isinstance(ev, rostcp.Connected):
            self.core.add_client(ev.conn, ev.peer)
        elif isinstance(ev, rostcp.Disconnected):
            self.core.remove_client(ev.conn)
        elif isinstance(ev, rostcp.Registered):
            r = route(ev.topic)
            if r is None or ev.kind not in ("publish", "subscribe"):
                self.log.info("connection %d: %s %r (%s) is not used by the bridge", ev.conn, ev.kind, ev.topic,
                              ev.message_name)
                return []
            if ros1.lookup(ev.message_name) is not r.cls:
                self.log.warning("connection %d: %r registered as %r, expected %r: ignored", ev.conn, ev.topic,
                                 ev.message_name, r.cls.ROS_TYPE)
                return []
            if ev.kind == "subscribe" and r.kind == "haptic":
                self.log.info("connection %d subscribed to haptics on %r", ev.conn, ev.topic)
                return self.core.add_sink(ev.conn, HapticSink(ev.topic, r.hand, r.app), self.clock.monotonic(),
                                          fresh, alive)
            if ev.kind == "publish" and r.kind != "haptic":
                self.core.set_controller(ev.conn, r.app)
        elif isinstance(ev, rostcp.Unregistered):
            if ev.kind == "subscribe":
                self.core.remove_sink(ev.conn, ev.topic)
        return []

    def handle_data(self, ev: rostcp.Data) -> None:
        r = route(ev.topic)
        if r is None or r.kind == "haptic":
            self.stats["ignored_topics"] += 1
            return
        if not isinstance(ev.msg, r.cls):
            self.stats["wrong_type"] += 1
            return
        try:
            states = self.core.update(ev.conn, r.app, updates_from(r, ev.msg))
            for f in states:
                out = self.outs[f["hand"]]
                out.put(ControllerState(header=out.header(ev.stamp_ns), **f))
                self.stats["states_out"] += 1
        except (SampleError, pydantic.ValidationError) as exc:
            self.stats["bad_samples"] += 1
            now = time.monotonic()
            if now - self._last_bad_log > 1.0:  # rate-limited
                self._last_bad_log = now
                self.log.warning("connection %d: bad sample on %r dropped: %s (%d so far)", ev.conn, ev.topic,
                                 str(exc).splitlines()[0], self.stats["bad_samples"])
            return
        if states:
            self.lat.add((time.monotonic() - ev.recv_mono) * 1000.0)

    def deliver(self, sends: list[HapticSend]) -> None:
        for s in sends:
            if self.server.send(s.client, s.sink.key, haptic_payload(s)):
                self.stats["haptic_out"] += 1

    def teardown(self) -> None:
        server = getattr(self, "server", None)
        if server is None:
            return
        if server.running:
            self.deliver(self.core.stop_all())  # stop the vibration now rather than 2 s later
        server.stop(flush_timeout_s=0.5)

    def health_extra(self):
        c = dict(self.stats)
        for k, v in self.server.counters.snapshot().items():
            c[f"tcp_{k}"] = v
        c["apps"] = len(self.core.clients)
        return c, {}


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h quest-bridge",
                       "Quest app bridge: a ROS-TCP-Endpoint v0.7.0 (ROS1) server for Quest2ROS and the paper's app, "
                       "controller state out on Zenoh, haptic feedback back to the controller.",
                       QuestBridgeSettings, QuestBridgeService, "quest_bridge", argv)
