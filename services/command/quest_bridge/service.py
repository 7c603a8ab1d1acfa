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

Who may connect (loopback, ``allow``, paired addresses) is :mod:`.access`; the operator pairs a
headset, hands over the controls or asks who is connected through the admin key
(``t2h/<robot>/ctl/quest_bridge/admin``, :mod:`.admin` is the ``t2h quest-bridge pair | takeover |
status`` client); paired addresses are kept in ``pairing_store`` across restarts.

This module is the wiring only: settings in :mod:`.config`, what each app topic means in
:mod:`.apps`, ownership, merging, the axis map and the haptic schedule in :mod:`.logic` (pure, a
WebXR transport can reuse it). Socket and Zenoh threads only hand data over: the service loop
drains the server's events, publishes on Zenoh and queues the haptic frames.
"""
from __future__ import annotations

import collections
import sys
import time

import pydantic
import zenoh

from t2h.schemas import keys
from t2h.schemas.messages import (
    BridgeConnection,
    BridgeRequest,
    BridgeStatus,
    ControllerState,
    HapticFeedback,
    Header,
    PairingRequest,
)
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.service import Service
from t2h.services.runtime.state import atomic_write_json, read_json, state_path

from . import ros1, rostcp
from .access import AccessPolicy, host_of, parse_address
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
        self.stats = {"states_out": 0, "haptic_out": 0, "bad_samples": 0, "ignored_topics": 0, "wrong_type": 0,
                      "admin_requests": 0}
        self._owners: tuple = ()
        self._last_bad_log = 0.0
        self._admin_seq = 0
        self._peers: dict[int, str] = {}  # connection -> "address:port"
        self.pairing_path = state_path(cfg.pairing_store, f"quest-pairings-{self.robot}-{self.instance}.json")
        self.policy = AccessPolicy(cfg.allow_loopback, cfg.allow, cfg.pairing, self._load_pairings())
        self.admin = self.requests(keys.bridge_admin(self.robot), BridgeRequest)
        self.server = rostcp.RosTcpServer(
            rostcp.ServerConfig(
                host=cfg.host, port=cfg.port, max_connections=cfg.max_connections,
                max_payload_bytes=cfg.max_payload_bytes, frame_timeout_s=self.clock.to_wall(cfg.frame_timeout_ms / 1e3),
                idle_timeout_s=self.clock.to_wall(cfg.idle_timeout_ms / 1e3),
                max_send_buffer_bytes=cfg.max_send_buffer_bytes, advertised=ADVERTISED),
            notify=self._wake.set, now_ns=self.clock.now_ns, logger=self.log,
            admit=lambda host: self.policy.check(host, self.sim_ns()))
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
            self.step()
            # Wake when the core has something due (a refresh, feedback going stale, an owner timing
            # out), at least every 50 ms; self.wait() also measures each pass for health.
            now = self.sim_ns()
            sim_wait = min(MAX_WAIT_S, (self.core.next_due_ns(now) - now) / 1e9)
            if self.wait(max(sim_wait, 0.002), budget_s=MAX_WAIT_S):  # a pass is due within 50 ms at most
                break

    def step(self) -> None:
        core = self.core
        sends: list[HapticSend] = []
        while self._alive_changes:
            put, key = self._alive_changes.popleft()
            sends += core.set_haptics_alive(key, put, self.sim_ns())
        for ev in self.server.events():
            sends += self.handle_event(ev)
        self.handle_admin()
        for rec in self.feedback.take():
            fb: HapticFeedback = rec.msg
            sends += core.set_feedback(fb.amplitude, fb.frequency, fb.hand, self.sim_ns(rec.recv_wall), self.sim_ns())
        now = self.sim_ns()
        sends += core.poll(now)
        self.deliver(sends)
        if core.owners != self._owners:
            self._owners = core.owners
            self.server.protect(self._owners)  # the controller keeps its slot whatever it sends
            if self._owners:
                self.log.info("controls owned by %s", ", ".join(f"connection {o} {core.label(o)}"
                                                                  for o in self._owners))
            else:
                self.log.info("no app owns the controls")
        flags = []
        if not core.clients:
            flags.append("no_app")
        elif not core.owners:
            flags.append("no_controller")
        if self.policy.pending(now):
            flags.append("pairing:pending")
        if not core.haptics_alive:
            flags.append("haptics:absent")
        elif not core.feedback_fresh(now):
            flags.append("feedback:stale")
        self.flags = flags

    def handle_event(self, ev) -> list[HapticSend]:
        if isinstance(ev, rostcp.Data):
            self.handle_data(ev)
        elif isinstance(ev, rostcp.Connected):
            self._peers[ev.conn] = ev.peer
            self.core.add_client(ev.conn, ev.peer, self.sim_ns())
        elif isinstance(ev, rostcp.Disconnected):
            self._peers.pop(ev.conn, None)
            self.core.remove_client(ev.conn, self.sim_ns())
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
            states = self.core.update(ev.conn, r.app, updates_from(r, ev.msg), self.sim_ns(ev.recv_mono))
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

    # ---- the operator's admin requests (pairing, takeover, status) ------------------------------
    def _load_pairings(self) -> list[str]:
        if self.pairing_path is None:
            return []
        try:
            data = read_json(self.pairing_path, 64 * 1024)
        except FileNotFoundError:
            return []
        except (OSError, ValueError) as exc:
            self.log.error("paired headsets in %s not used: %s", self.pairing_path, exc)
            return []
        if not isinstance(data, dict) or data.get("format") != "t2h.quest-pairings" or data.get("robot") != self.robot \
                or not isinstance(data.get("paired"), list):
            self.log.error("paired headsets in %s not used: not a t2h.quest-pairings file of robot %r",
                           self.pairing_path, self.robot)
            return []
        paired = [str(a) for a in data["paired"]][:256]
        if paired:
            self.log.info("paired headsets (from %s): %s", self.pairing_path, ", ".join(paired))
        return paired

    def _save_pairings(self) -> None:
        if self.pairing_path is None:
            return
        try:
            atomic_write_json(self.pairing_path, {"format": "t2h.quest-pairings", "version": 1, "robot": self.robot,
                                                  "paired": self.policy.paired()})
        except OSError as exc:
            self.log.error("could not store the paired headsets in %s: %s", self.pairing_path, exc)

    def handle_admin(self) -> None:
        for req in self.admin.take():
            self.stats["admin_requests"] += 1
            ok, text = self.admin_request(req.msg)
            req.reply(self.status_message(ok, text))

    def admin_request(self, msg: BridgeRequest | None) -> tuple[bool, str]:
        now = self.sim_ns()
        if msg is None or msg.action == "status":
            return True, ""
        who = msg.header.source
        if msg.action == "pair":
            ok, text = self.policy.pair(msg.address, now)
            if ok:
                self._save_pairings()
                self.log.warning("headset %s: %s (asked by %s)", msg.address, text, who)
            return ok, text
        if msg.action == "unpair":
            ok, text = self.policy.unpair(msg.address)
            if ok:
                self._save_pairings()
                for info in self.server.connections():
                    if not self.policy.is_allowed(host_of(info.peer)):
                        self.server.close_connection(info.conn, "its address was unpaired")
                self.log.warning("headset %s: %s (asked by %s)", msg.address, text, who)
            return ok, text
        target = msg.connection or self._newest_streaming_from(msg.address, now)
        if target is None:
            return False, f"no connection from {msg.address or '(no address given)'} streams valid input"
        ok, text = self.core.takeover(target, now)
        (self.log.warning if ok else self.log.info)("takeover asked by %s: %s", who, text)
        return ok, text

    def _newest_streaming_from(self, address: str, now: int) -> int | None:
        try:
            want = parse_address(address)
        except ValueError:
            return None
        found = [c for c, peer in self._peers.items() if self.core.streaming(c, now)
                 and parse_address(host_of(peer)) == want]
        return max(found) if found else None

    def status_message(self, ok: bool = True, text: str = "") -> BridgeStatus:
        now = self.sim_ns()
        pending = [PairingRequest(address=p.address, attempts=p.attempts, first_seen_s_ago=max(0.0, (now - p.first_ns) / 1e9),
                                  last_seen_s_ago=max(0.0, (now - p.last_ns) / 1e9)) for p in self.policy.pending(now)]
        allow = (["127.0.0.0/8", "::1"] if self.cfg.allow_loopback else []) + list(self.cfg.allow)
        self._admin_seq += 1
        return BridgeStatus(header=Header(seq=self._admin_seq, stamp_ns=self.clock.now_ns(), source=self.instance),
                            ok=ok, message=text[:500], connections=[BridgeConnection(**d) for d in
                                                                    self.core.connections(now)][:256],
                            pending=pending[:64], paired=self.policy.paired()[:256], allow=allow[:258])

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
        c["pending_pairings"] = len(self.policy.pending(self.sim_ns()))
        c["tcp_slow_cycles"] = self.server.slow_cycles
        return c, {"tcp_worst_cycle_ms": round(self.server.worst_cycle_s * 1000.0, 3)}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("pair", "takeover", "status"):
        from .admin import main as admin_main

        return admin_main(argv[0], argv[1:])
    return run_service("t2h quest-bridge",
                       "Quest app bridge: a ROS-TCP-Endpoint v0.7.0 (ROS1) server for Quest2ROS and the paper's app, "
                       "controller state out on Zenoh, haptic feedback back to the controller "
                       "(`t2h quest-bridge pair [ADDRESS] | takeover CONNECTION|ADDRESS | status`: the operator's "
                       "say over who connects and who drives).",
                       QuestBridgeSettings, QuestBridgeService, "quest_bridge", argv)
