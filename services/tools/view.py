"""``t2h view``: a live Foxglove WebSocket view of a running system, fed from Zenoh on the operator's side.

A foxglove-sdk WebSocket server (``ws://127.0.0.1:8765`` by default: loopback only; ``view.host`` to
serve a LAN, at your own risk: the protocol has no authentication) with one channel per T2H key,
exactly the channels and schemas of a ``t2h record`` file (:mod:`t2h.services.recorder.channels`), so
one Foxglove/Lichtblick layout (docs/foxglove-layout.json) serves both: the tactile images, f and
per-sensor p, slip events, calibration and autonomy state, gripper width, end-effector twist, each
service's health and liveliness.

Read-only: the server advertises no client-publish, parameter or service capability, so nothing a
Foxglove client does reaches Zenoh. The variation (binary) images of Algorithm 1 cost the edge box
nothing while nobody looks: the view subscribes to ``tactile/<sensor>/variation`` only while a
Foxglove client subscribes to that channel, and the haptics service computes them only while someone
subscribes on Zenoh (at ``haptics.variation_rate_hz``).

The Zenoh callbacks copy the payload into a queue (images: the newest per key); the loop decodes and
logs a message only when a Foxglove client is subscribed to its channel (a channel is advertised at
its key's first message).
"""
from __future__ import annotations

import collections
import re
import threading
import time
from typing import ClassVar

import zenoh
from pydantic import Field

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, decode
from t2h.schemas.messages import Header, VariationImage
from t2h.services.recorder import channels
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.config import Frozen, ServiceSettings
from t2h.services.runtime.service import Service

IMAGE_KEYS = (keys.TACTILE_FRAME, keys.TACTILE_JPEG, keys.TACTILE_VARIATION)


class ViewConfig(Frozen):
    host: str = Field("127.0.0.1", description="address the WebSocket server binds to (loopback by default)")
    port: int = Field(8765, ge=0, le=65535, description="WebSocket port (Foxglove's default 8765; 0 = any free)")
    sensors: list[str] = Field(default_factory=lambda: ["left", "right"],
                               description="sensors whose variation-image channels are offered from the start")
    queue: int = Field(4096, ge=16, le=1_000_000, description="bound of the non-image message queue [messages]")


class ViewSettings(ServiceSettings):
    section: ClassVar[str] = "view"
    view: ViewConfig = Field(default_factory=ViewConfig)


def data_keys(robot: str) -> list[str]:
    """One key expression per data key of the table, the variation images left out (on demand)."""
    out = []
    for spec in keys.KEY_TABLE:
        if spec.payload is None or spec is keys.TACTILE_VARIATION:
            continue
        names = re.findall(r"\{(\w+)\}", spec.template)
        out.append(spec.key(robot, **{n: "*" for n in names}))
    return out


class ViewService(Service):
    name = "view"

    def setup(self) -> None:
        import foxglove

        cfg = self.cfg = self.settings.view
        self.ctx = foxglove.Context()
        self.channels: dict[str, object] = {}
        self._lock = threading.Lock()
        self._images: dict[str, tuple] = {}  # key -> newest (payload, log_ns)
        self._queue: collections.deque = collections.deque(maxlen=cfg.queue)
        self._variation_subs: dict[str, object] = {}
        self._pending_variation: list[tuple[str, bool]] = []
        self.logged = 0
        view = self

        class Listener:  # runs on the server's thread: only note what to do
            def on_subscribe(self, client, channel) -> None:
                view._on_fox_subscription(channel.topic, True)

            def on_unsubscribe(self, client, channel) -> None:
                view._on_fox_subscription(channel.topic, False)

        self.server = foxglove.start_server(name=f"t2h {self.robot}", host=cfg.host, port=cfg.port, context=self.ctx,
                                            capabilities=[], server_listener=Listener())
        self.port = self.server.port
        self._subs = [self.session.declare_subscriber(k, self._on_sample) for k in data_keys(self.robot)]
        self._subs.append(self.session.liveliness().declare_subscriber(keys.alive_all(self.robot), self._on_token,
                                                                       history=True))
        blank = VariationImage(header=Header(seq=0, stamp_ns=0, source="view"), sensor_id=cfg.sensors[0],
                               height=1, width=1, p=0.0, data=b"\x00")
        for s in cfg.sensors:  # offered from the start, so a layout can subscribe before any image exists
            self._channel(keys.tactile_variation(self.robot, s), blank)
        self.log.info("Foxglove WebSocket server on ws://%s:%d (open it in Foxglove or Lichtblick: "
                      "Open connection -> Foxglove WebSocket)", cfg.host, self.port)

    # ---- callbacks: copy and wake ----------------------------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        item = (sample.payload.to_bytes(), self.clock.now_ns())
        with self._lock:
            if keys.spec_of(self.robot, key) in IMAGE_KEYS:
                self._images[key] = item  # a view wants the newest image, never a backlog
            else:
                self._queue.append((key, *item))
        self._wake.set()

    def _on_token(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._queue.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, self.clock.now_ns()))
        self._wake.set()

    def _on_fox_subscription(self, topic: str, subscribed: bool) -> None:
        key = channels.key_of(topic)
        if keys.spec_of(self.robot, key) is keys.TACTILE_VARIATION:
            with self._lock:
                self._pending_variation.append((key, subscribed))
            self._wake.set()

    # ---- the loop ----------------------------------------------------------------------------------------
    def _channel(self, key: str, msg):
        import foxglove

        ch = self.channels.get(key)
        if ch is None:
            spec = channels.channel_for(key, msg)
            ch = self.channels[key] = foxglove.Channel(
                spec.topic, schema=foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding,
                                                   data=spec.schema_data),
                message_encoding=spec.message_encoding, context=self.ctx, metadata=spec.metadata)
        return ch

    def _show(self, key: str, payload, log_ns: int) -> None:
        if isinstance(payload, bool):  # a liveliness change
            ch = self._channel(key, None)
            ch.log(channels.liveliness_record(key, payload, self.robot), log_time=log_ns)
            return
        ch = self.channels.get(key)
        if ch is not None and not ch.has_sinks():
            return  # nobody looks at it: not even decoded
        model = channels.payload_type(self.robot, key)
        if model is None:
            return
        try:
            msg = decode(payload, model)
        except DecodeError as exc:
            self.decode_error(key, exc)
            return
        data, _, _ = channels.to_record(msg)
        self._channel(key, msg).log(data, log_time=log_ns)
        self.logged += 1

    def _variation(self, key: str, on: bool) -> None:
        sub = self._variation_subs.pop(key, None)
        if sub is not None:
            sub.undeclare()
        if on:
            self._variation_subs[key] = self.session.declare_subscriber(key, self._on_sample)
        self.log.info("variation images %s: %s", key, "subscribed" if on else "unsubscribed")

    def loop(self) -> None:
        while not self.wait(0.5):
            with self._lock:
                images, self._images = self._images, {}
                queued = list(self._queue)
                self._queue.clear()
                pending, self._pending_variation = self._pending_variation, []
            for key, on in pending:
                self._variation(key, on)
            for key, payload, log_ns in queued:
                self._show(key, payload, log_ns)
            for key, (payload, log_ns) in images.items():
                self._show(key, payload, log_ns)

    def teardown(self) -> None:
        for sub in list(getattr(self, "_subs", [])) + list(getattr(self, "_variation_subs", {}).values()):
            try:
                sub.undeclare()
            except Exception:
                pass
        server = getattr(self, "server", None)
        if server is not None:
            server.stop()
            time.sleep(0.05)

    def health_extra(self):
        return {"logged": self.logged, "channels": len(self.channels)}, {}


def main(argv: list[str] | None = None) -> int:
    return run_service("t2h view", "Live Foxglove WebSocket view of a running T2H system (read-only; loopback "
                       "by default). Open ws://127.0.0.1:8765 in Foxglove or Lichtblick.", ViewSettings, ViewService,
                       "view", argv)
