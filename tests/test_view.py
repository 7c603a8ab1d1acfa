"""``t2h view`` tested with an independent client: a plain WebSocket client (the ``websockets``
package, no Foxglove code) speaks the Foxglove WebSocket protocol (subprotocol
``foxglove.sdk.v1``) to a running view of a simulated system (router, sim sensor, haptics),
subscribes to the left tactile image channel and the feedback channel, and decodes what arrives: the
images are the frames published on Zenoh (same stamp, same pixels) and the feedback messages are the
ones on Zenoh (same header, same values); the variation images arrive once (and only once) a client
asks for them. The view binds to loopback and offers no client publish."""
from __future__ import annotations

import asyncio
import json
import struct

import pytest
import websockets

from t2h.schemas import keys
from t2h.schemas.messages import HapticFeedback, TactileFrame
from t2h.services.recorder import protowire
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.service import open_session

from .util import Collector, Proc, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


async def watch(port: int, topics: list[str], want: int, timeout_s: float = 40.0) -> tuple[dict, dict]:
    """Subscribe to ``topics``; return (advertised channels by topic, topic -> [(log_time, payload)])."""
    got: dict[str, list] = {t: [] for t in topics}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=16 * 1024 * 1024, open_timeout=10) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        chans: dict[str, dict] = {}
        subs: dict[int, str] = {}
        server_info = None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while loop.time() < deadline and not all(len(v) >= want for v in got.values()):
            raw = await asyncio.wait_for(ws.recv(), max(0.1, deadline - loop.time()))
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] == "serverInfo":
                    server_info = msg
                elif msg["op"] == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        chans[ch["topic"]] = ch
                        if ch["topic"] in topics:
                            sid = len(subs) + 1
                            subs[sid] = ch["topic"]
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            assert raw[0] == 0x01  # message data: opcode, subscription id, log time, payload
            sid, log_time = struct.unpack_from("<IQ", raw, 1)
            got[subs[sid]].append((log_time, bytes(raw[13:])))
    assert server_info is not None and not set(server_info.get("capabilities", [])) & {"clientPublish", "services",
                                                                                       "parameters"}
    return chans, got


def test_a_plain_websocket_client_sees_what_zenoh_carries(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {"T2H_ZENOH__CONNECT": json.dumps([endpoint])}
    port = free_port()
    procs = [Proc(["router", "--set", f'router.listen=["{endpoint}"]'], env, tmp_path / "router.log")]
    session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
    frames = Collector(session, keys.tactile_frame("panda", "left"), TactileFrame, keep=600)
    feedback = Collector(session, keys.haptic_feedback("panda"), HapticFeedback, keep=2000)
    try:
        procs += [Proc(["sensor", "--set", "sensor.default.driver=sim", "--set", "sensor.default.fps=30"], env,
                       tmp_path / "sensor.log"),
                  Proc(["haptics", "--set", "haptics.calibrate_on_start=true"], env, tmp_path / "haptics.log"),
                  Proc(["view", "--set", f"view.port={port}"], env, tmp_path / "view.log")]
        wait_until(lambda: "Foxglove WebSocket server on ws://127.0.0.1" in procs[-1].output(), timeout=60,
                   what="the view's server")
        wait_until(lambda: feedback.count() > 0 and frames.count() > 0, timeout=60, what="frames and feedback")
        img_topic, fb_topic = "/" + keys.tactile_frame("panda", "left"), "/" + keys.haptic_feedback("panda")
        var_topic = "/" + keys.tactile_variation("panda", "left")
        wait_until(lambda: any(m.state == "active" for m in feedback.msgs()), timeout=60, what="calibrated")
        assert "variation images" not in procs[-1].output()  # nobody looked yet: not even subscribed on Zenoh
        chans, got = asyncio.run(watch(port, [img_topic, fb_topic, var_topic], want=3))
        assert f"variation images {var_topic[1:]}: subscribed" in procs[-1].output()
        for _, payload in got[var_topic]:  # Algorithm 1's binary image, computed on request
            var = protowire.read_raw_image(payload)
            assert (var["encoding"], var["frame_id"], len(var["data"])) == ("mono8", "left", var["width"] * var["height"])
            assert set(var["data"]) <= {0, 255}
        assert chans[img_topic]["schemaName"] == "foxglove.RawImage" and chans[img_topic]["encoding"] == "protobuf"
        assert chans[fb_topic]["schemaName"] == "t2h.HapticFeedback" and chans[fb_topic]["encoding"] == "json"
        assert json.loads(chans[fb_topic]["schema"])["properties"]["amplitude"]
        by_stamp = {m.header.stamp_ns: m for m in frames.msgs()}
        for _, payload in got[img_topic]:
            img = protowire.read_raw_image(payload)
            sent = by_stamp[img["stamp_ns"]]
            assert (img["frame_id"], img["width"], img["height"], img["encoding"]) == ("left", sent.width, sent.height,
                                                                                        "bgr8")
            assert img["data"] == sent.data
        by_seq = {m.header.seq: m for m in feedback.msgs()}
        for _, payload in got[fb_topic]:
            fb = HapticFeedback.model_validate(json.loads(payload))
            assert fb == by_seq[fb.header.seq]
    finally:
        frames.close()
        feedback.close()
        session.close()
        codes = [p.stop() for p in reversed(procs)]
    assert codes[0] == 0, procs[-1].output()[-3000:]
