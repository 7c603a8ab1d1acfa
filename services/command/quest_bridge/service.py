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

This module is the wiring only: settings in :mod:`.config`, what each app topic means in
:mod:`.apps`, ownership, merging, the axis map and the haptic schedule in :mod:`.logic` (pure, a
WebXR transport can reuse it). Socket and Zenoh threads only hand data over: the service loop
drains the server's events, publishes on Zenoh and queues the haptic frames.
"""
from __future__ import annotations

import collections
import time

import pydantic
import zenoh

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, HapticFeedback
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.service import Service

from . import ros1, rostcp
from .apps import ADVERTISED, haptic_payload, make_core, route, updates_from
from .config import QuestBridgeConfig, QuestBridgeSettings
from .logic import HANDS, HapticSend, HapticSink, SampleError

#: Wake at least this often (simulated seconds) whatever the core says: a bound, not the schedule.
MAX_WAIT_S = 0.05


class QuestBridgeService(Service):
    name = "quest-bridge"

    def setup(self) -> None:
        cfg: QuestBridgeConfig = self.settings.quest_bridge
        self.cfg = cfg
        self.core = make_core(cfg)
        self.outs = {h: self.publisher(keys.controller_state(self.robot, h), keys.CONTROL) for h in HANDS}
        self.feedback = self.subscribe(keys.haptic_feedback(self.robot), HapticFeedback, keys.FEEDBACK)
        # Liveliness: the callback only records the change; the loop applies it.
        self._alive_changes: collections.deque[tuple[bool, str]] = collections.deque()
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

    def sim_ns(self, wall_monotonic: float | None = None) -> int:
        """The core's time base (:meth:`Clock.monotonic_ns`)."""
        return self.clock.monotonic_ns(wall_monotonic)

    # Runs on a Zenoh thread: record and wake, nothing else.
    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._alive_changes.append((sample.kind == zenoh.SampleKind.PUT, str(sample.key_expr)))
        self._wake.set()

    # ---- the loop ---------------------------------------------------------------------------
    def loop(self) -> None:
        while not self.stopping():
            self._wake.clear()  # before the step, so nothing that arrives during it is missed
            self.step()
            # Wake when the core has something due (a refresh, feedback going stale), at least every 50 ms.
            now = self.sim_ns()
            sim_wait = min(MAX_WAIT_S, (self.core.next_due_ns(now) - now) / 1e9)
            self._wake.wait(self.clock.to_wall(max(sim_wait, 0.002)))

    def step(self) -> None:
        core = self.core
        sends: list[HapticSend] = []
        while self._alive_changes:
            put, key = self._alive_changes.popleft()
            sends += core.set_haptics_alive(key, put, self.sim_ns())
        for ev in self.server.events():
            sends += self.handle_event(ev)
        for rec in self.feedback.take():
            fb: HapticFeedback = rec.msg
            sends += core.set_feedback(fb.amplitude, fb.frequency, fb.hand, self.sim_ns(rec.recv_wall), self.sim_ns())
        now = self.sim_ns()
        sends += core.poll(now)
        self.deliver(sends)
        if core.owners != self._owners:
            self._owners = core.owners
            if self._owners:
                self.log.info("controls owned by %s", ", ".join(f"connection {o} {core.label(o)}"
                                                                  for o in self._owners))
            else:
                self.log.info("no app owns the controls")
        flags = []
        if not core.clients:
            flags.append("no_app")
        if not core.haptics_alive:
            flags.append("haptics:absent")
        elif not core.feedback_fresh(now):
            flags.append("feedback:stale")
        self.flags = flags

    def handle_event(self, ev) -> list[HapticSend]:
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
                return self.core.add_sink(ev.conn, HapticSink(ev.topic, r.hand, r.app), self.sim_ns())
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
