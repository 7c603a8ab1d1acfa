"""The operator console without a browser: its pure rules on a fake clock, its bind rule, and the
running service spoken to by a WebSocket client (origin and host checks, input bounds, the Zenoh
requests its commands become, the variation images asked for only while a page is open).

The browser tests (tests/test_console_browser.py) drive the page itself against the simulated system.
"""
from __future__ import annotations

import asyncio
import base64
import json
import subprocess
import sys
import threading
import time

import aiohttp
import pytest

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import (
    AutonomyEnable,
    AutonomyState,
    CalibrationStatus,
    EStop,
    HapticFeedback,
    Health,
    RobotState,
    SensorContact,
    SlipEvent,
    VariationImage,
)
from t2h.services.console.config import ConsoleConfig, ConsoleSettings, is_loopback
from t2h.services.console.logic import (
    MAX_SERVICES,
    CommandError,
    ConsoleState,
    ResetGuard,
    Series,
    TokenBucket,
    parse_command,
    refusal,
    split_host,
)
from t2h.services.runtime.config import ConfigError, load_settings

from .util import ROOT, FakeClock, header, wait_until

MS = 1_000_000
S = 1_000_000_000
PREFIX = "t2h/panda/alive/"  # what keys.alive_prefix("panda") returns (checked below)


def test_alive_prefix_is_the_keys_one():
    assert keys.alive_prefix("panda") == PREFIX


# ---- the plot series ------------------------------------------------------------------------------
def test_series_keeps_the_maximum_of_each_bucket_within_the_window():
    s = Series(window_ns=1 * S, bucket_ns=100 * MS)
    t0 = 10 * S
    for i, v in enumerate([0.1, 0.9, 0.2]):  # one bucket: the peak survives
        s.add(t0 + i * 10 * MS, v)
    s.add(t0 + 150 * MS, 0.3)
    assert s.points(t0 + 200 * MS) == [[-0.2, 0.9], [-0.1, 0.3]]
    s.add(t0 + 50 * MS, 1.0)  # arrived late, behind the newest bucket: not re-plotted
    assert s.points(t0 + 200 * MS)[0] == [-0.2, 0.9]
    # 1 s later the first bucket has left the window, the second is about to
    pts = s.points(t0 + 1200 * MS)
    assert pts == [[-1.1, 0.3]]
    assert s.points(t0 + 1300 * MS + 1) == []


def test_series_is_bounded_by_window_over_bucket():
    s = Series(window_ns=1 * S, bucket_ns=50 * MS)
    for i in range(10_000):
        s.add(i * 10 * MS, 0.5)
    assert len(s._b) <= 1 * S // (50 * MS) + 2


# ---- services: liveliness and health --------------------------------------------------------------
def health(service: str, state: str = "ok", latency: dict | None = None, flags: list | None = None) -> Health:
    return Health(header=header(), service=service, instance=service, state=state, uptime_s=1.0,
                  latency_ms=latency or {}, flags=flags or [])


def status_of(view: ConsoleState, now_ns: int, service: str) -> dict:
    return next(r for r in view.snapshot(now_ns)["services"] if r["service"] == service)


def test_a_service_is_alive_while_its_token_exists_silent_without_health_and_dead_without_token():
    clock = FakeClock()
    view = ConsoleState(ConsoleConfig(health_silent_s=3.0), PREFIX)
    view.on_token(PREFIX + "haptics/haptics", True, clock())
    view.on_health(health("haptics", latency={"frame_to_feedback_p50": 4.5}), clock())
    assert status_of(view, clock(), "haptics")["status"] == "alive"
    assert status_of(view, clock(), "haptics")["latency_ms"] == {"frame_to_feedback_p50": 4.5}
    clock.advance_ms(3000)
    assert status_of(view, clock(), "haptics")["status"] == "alive"  # exactly 3 s: still alive
    clock.advance_ns(1)
    assert status_of(view, clock(), "haptics")["status"] == "silent"
    view.on_health(health("haptics", state="degraded", flags=["left:stale"]), clock())
    row = status_of(view, clock(), "haptics")
    assert (row["status"], row["health"], row["flags"]) == ("alive", "degraded", ["left:stale"])
    view.on_token(PREFIX + "haptics/haptics", False, clock())
    assert status_of(view, clock(), "haptics")["status"] == "dead"
    assert view.snapshot(clock())["commander_alive"] is False
    view.on_token(PREFIX + "commander/commander", True, clock())
    assert view.snapshot(clock())["commander_alive"] is True


def test_the_service_table_is_bounded_and_ignores_foreign_keys():
    view = ConsoleState(ConsoleConfig(), PREFIX)
    view.on_token("t2h/other/alive/x/y", True, 0)
    view.on_token(PREFIX + "too/many/chunks", True, 0)
    for i in range(MAX_SERVICES + 20):
        view.on_token(PREFIX + f"svc{i}/i", True, 0)
    rows = view.snapshot(0)["services"]
    assert len(rows) == MAX_SERVICES and not any(r["service"] in ("x", "too") for r in rows)


# ---- the state the page shows -------------------------------------------------------------------
def robot(**kw) -> RobotState:
    base = dict(header=header(), backend="kinematic", position_m=(0.5, 0, 0.2), gripper_width_m=0.054,
                linear_mps=(0.03, 0.04, 0.0), mode="teleop")
    base.update(kw)
    return RobotState(**base)


def test_snapshot_reports_robot_autonomy_calibration_feedback_and_their_staleness():
    clock = FakeClock()
    view = ConsoleState(ConsoleConfig(state_max_age_ms=1000), PREFIX)
    assert view.snapshot(clock())["robot"] is None  # nothing yet: the page says "no robot state"
    view.on_robot(robot(estop=True, mode="estop"), clock())
    view.on_autonomy(AutonomyState(header=header(), enabled=True, state="monitoring", slip_count=2, zeta=0.04),
                     clock())
    view.on_calibration(CalibrationStatus(header=header(), state="calibrating", progress=0.25), clock())
    view.on_feedback(HapticFeedback(header=header(), amplitude=0.4, p=0.02), clock())
    view.on_contact(SensorContact(header=header(), sensor_id="left", p=0.02, calibrated=True, eta=0.03), clock())
    view.on_contact(SensorContact(header=header(), sensor_id="elsewhere", p=0.5, calibrated=True), clock())
    clock.advance_ms(1000)
    snap = view.snapshot(clock())
    r = snap["robot"]
    assert (r["mode"], r["estop"], r["gripper_width_mm"], r["stale"]) == ("estop", True, 54.0, False)
    assert r["ee_speed_mps"] == pytest.approx(0.05)
    assert snap["autonomy"]["slip_count"] == 2 and snap["autonomy"]["state"] == "monitoring"
    assert snap["calibration"]["progress"] == 0.25 and snap["calibration"]["state"] == "calibrating"
    assert snap["feedback"]["f"] == 0.4 and snap["contact"]["left"]["p"] == 0.02
    assert snap["contact"]["right"] is None and "elsewhere" not in snap["contact"]
    clock.advance_ns(1)
    snap = view.snapshot(clock())
    assert snap["robot"]["stale"] and snap["feedback"]["stale"] and snap["autonomy"]["stale"]
    json.dumps(snap)  # what is pushed must be JSON


def test_plot_carries_f_p_and_the_slip_events_of_the_window_as_ages():
    clock = FakeClock()
    view = ConsoleState(ConsoleConfig(plot_window_s=10, plot_bucket_ms=50), PREFIX)
    view.on_slip(SlipEvent(header=header(), sensor_id="left", p_bar=0.05, zeta=0.01, slip_count=1), clock())
    for i in range(40):
        view.on_feedback(HapticFeedback(header=header(), amplitude=min(1.0, i / 20)), clock.advance_ms(50))
        view.on_contact(SensorContact(header=header(), sensor_id="right", p=i / 400, calibrated=True), clock())
    plot = view.snapshot(clock())["plot"]
    assert len(plot["f"]) == 40 and plot["f"][-1] == [0.0, 1.0] and all(t <= 0 for t, _ in plot["f"])
    assert plot["p"]["right"][-1][1] == pytest.approx(39 / 400) and plot["p"]["left"] == []
    assert plot["slips"] == [[-2.0, "left", 1]]
    clock.advance_ms(8000)
    assert view.snapshot(clock())["plot"]["slips"] == [[-10.0, "left", 1]]  # exactly at the window's edge
    clock.advance_ns(1)
    assert view.snapshot(clock())["plot"]["slips"] == []


# ---- the page's commands ---------------------------------------------------------------------------
GOOD = [
    ('{"op": "estop"}', ("estop", None, None)),
    ('{"op": "calibrate"}', ("calibrate", None, None)),
    ('{"op": "autonomy", "enable": true}', ("autonomy", True, None)),
    ('{"op": "autonomy", "enable": false}', ("autonomy", False, None)),
    ('{"op": "estop_reset_arm"}', ("estop_reset_arm", None, None)),
    ('{"op": "estop_reset", "token": "abc"}', ("estop_reset", None, "abc")),
]
BAD = [
    "", "not json", "[]", '"estop"', '{"op": 1}', '{"op": "launch"}', '{"op": "estop", "engage": false}',
    '{"op": "autonomy"}', '{"op": "autonomy", "enable": "yes"}', '{"op": "autonomy", "enable": 1}',
    '{"op": "estop_reset"}', '{"op": "estop_reset", "token": ""}', '{"op": "estop_reset", "token": "' + "x" * 65 + '"}',
    '{"op": "calibrate", "pad": "' + "x" * 2000 + '"}',
]


@pytest.mark.parametrize("raw,want", GOOD)
def test_parse_command_accepts(raw, want):
    cmd = parse_command(raw, 1024)
    assert (cmd.op, cmd.enable, cmd.token) == want


@pytest.mark.parametrize("raw", BAD)
def test_parse_command_refuses(raw):
    with pytest.raises(CommandError):
        parse_command(raw, 1024)


def test_token_bucket_allows_a_burst_then_the_sustained_rate():
    clock = FakeClock()
    b = TokenBucket(rate_per_s=5.0, burst=3, now_ns=clock())
    assert [b.take(clock()) for _ in range(4)] == [True, True, True, False]
    clock.advance_ms(199)
    assert not b.take(clock())
    clock.advance_ms(1)  # refilled continuously at 5/s: one token 200 ms after the bucket ran dry
    assert b.take(clock())
    clock.advance_ms(10_000)
    assert sum(b.take(clock()) for _ in range(10)) == 3  # never more than the burst
    assert b.refused == 2 + 7


def test_reset_needs_the_armed_token_within_the_window_and_only_once():
    clock = FakeClock()
    g = ResetGuard(window_ns=10 * S)
    assert not g.confirm("anything", clock())  # nothing armed
    tok = g.arm(clock())
    assert not g.confirm("wrong", clock())  # a wrong token disarms
    assert not g.confirm(tok, clock())
    tok = g.arm(clock())
    clock.advance_ms(10_000)
    assert g.confirm(tok, clock())  # exactly at the end of the window
    assert not g.confirm(tok, clock())  # used
    tok = g.arm(clock())
    clock.advance_ms(10_000)
    clock.advance_ns(1)
    assert not g.confirm(tok, clock())


# ---- who may connect ------------------------------------------------------------------------------
LOCAL = ConsoleConfig(port=8090)
LAN = ConsoleConfig(host="0.0.0.0", allow_lan=True, allowed_hosts=["lab-pc.local"],
                    allowed_origins=["http://tablet.local:9000"])
ORIGIN_CASES = [
    # (config, Host, Origin, websocket, allowed)
    (LOCAL, "127.0.0.1:8090", "http://127.0.0.1:8090", True, True),
    (LOCAL, "localhost:8090", "http://localhost:8090", True, True),
    (LOCAL, "[::1]:8090", "http://[::1]:8090", True, True),
    (LOCAL, "127.0.0.1:8090", None, False, True),  # a plain page load has no Origin
    (LOCAL, "127.0.0.1:8090", None, True, False),  # a WebSocket without Origin
    (LOCAL, "127.0.0.1:8090", "http://evil.example", True, False),  # another site's page
    (LOCAL, "127.0.0.1:8090", "http://127.0.0.1:9999", True, False),  # another port is another origin
    (LOCAL, "127.0.0.1:8090", "https://127.0.0.1:8090", True, False),
    (LOCAL, "127.0.0.1:8090", "null", True, False),  # a sandboxed frame or a file:// page
    (LOCAL, "evil.example:8090", "http://evil.example:8090", True, False),  # DNS rebinding
    (LOCAL, "evil.example:8090", None, False, False),
    (LOCAL, "192.168.1.5:8090", "http://192.168.1.5:8090", True, False),  # not opened to the LAN
    (LOCAL, "", None, False, False),
    (LOCAL, "127.0.0.1:80:80", None, False, False),
    (LOCAL, "user@127.0.0.1", None, False, False),
    (LAN, "192.168.1.5:8090", "http://192.168.1.5:8090", True, True),
    (LAN, "lab-pc.local:8090", "http://lab-pc.local:8090", True, True),
    (LAN, "lab-pc.local:8090", "http://tablet.local:9000", True, True),
    (LAN, "rebind.example:8090", "http://rebind.example:8090", True, False),
]


@pytest.mark.parametrize("cfg,host,origin,websocket,ok", ORIGIN_CASES)
def test_refusal(cfg, host, origin, websocket, ok):
    assert (refusal(host, origin, websocket, cfg) is None) == ok


def test_split_host():
    assert split_host("LocalHost:8090") == ("localhost", "8090")
    assert split_host("[::1]:80") == ("::1", "80")
    assert split_host("[::1]") == ("::1", "")
    assert split_host("[::1]x") is None and split_host("a:b") is None and split_host("") is None


def test_the_console_binds_to_loopback_unless_the_lan_is_asked_for():
    assert is_loopback("127.0.0.1") and is_loopback("127.0.0.2") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5") and not is_loopback("lab-pc")
    for host in ("0.0.0.0", "192.168.1.5", "::", "lab-pc"):
        with pytest.raises(ConfigError, match="allow_lan"):
            load_settings(ConsoleSettings, overrides=[f'console.host="{host}"'], env={})
        s = load_settings(ConsoleSettings, overrides=[f'console.host="{host}"', "console.allow_lan=true"], env={})
        assert s.console.host == host


@pytest.mark.parametrize("override", [
    "console.sensors=[]", 'console.sensors=["a", "a"]', 'console.sensors=["Left"]',
    "console.sensors=" + str([f"s{i}" for i in range(9)]).replace("'", '"'),
    'console.allowed_hosts=["lab-pc:8090"]', 'console.allowed_origins=["lab-pc:8090"]',
    'console.allowed_origins=["http://lab-pc:8090/"]', "console.max_message_bytes=100000",
])
def test_console_settings_refuse(override):
    with pytest.raises(ConfigError):
        load_settings(ConsoleSettings, overrides=[override], env={})


def test_the_command_refuses_a_non_loopback_address():
    out = subprocess.run([sys.executable, "-m", "t2h", "console", "--set", 'console.host="0.0.0.0"'], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "allow_lan" in out.stderr and "not a loopback address" in out.stderr


# ---- the running service, spoken to by a WebSocket client -----------------------------------------

class Console:
    """A ConsoleService on a free port of the test router, with an asyncio WebSocket client helper."""

    def __init__(self, make_settings, *overrides: str):
        from t2h.services.console.service import ConsoleService

        self.svc = ConsoleService(make_settings(ConsoleSettings, "console.port=0", *overrides)).start()
        assert self.svc.ready.wait(10), "the console's web server did not start"
        self.base = f"127.0.0.1:{self.svc.port}"

    def close(self) -> None:
        self.svc.stop()

    def origin(self) -> str:
        return "http://" + self.base


async def recv_until(ws, pred, timeout: float = 10.0):
    """Read messages until ``pred(msg)`` holds; return that message."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError("timed out waiting for a message")
        m = await ws.receive(timeout=left)
        if m.type != aiohttp.WSMsgType.TEXT:
            return m
        msg = json.loads(m.data)
        if pred(msg):
            return msg


@pytest.fixture
def console(make_settings):
    c = Console(make_settings)
    try:
        yield c
    finally:
        c.close()


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_page_and_websocket_need_an_allowed_host_and_origin(console):
    async def main():
        async with aiohttp.ClientSession() as http:
            url = f"http://{console.base}"
            async with http.get(url + "/") as r:
                assert r.status == 200 and "T2H console" in await r.text()
                assert r.headers["X-Frame-Options"] == "DENY" and "frame-ancestors 'none'" in r.headers[
                    "Content-Security-Policy"]
            async with http.get(url + "/static/app.js") as r:
                assert r.status == 200
            async with http.get(url + "/static/../config.py") as r:
                assert r.status in (403, 404)
            async with http.get(url + "/", headers={"Host": "evil.example"}) as r:
                assert r.status == 403
            for origin in ("http://evil.example", None, "null"):
                hdr = {"Origin": origin} if origin else {}
                with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                    await http.ws_connect(url + "/ws", headers=hdr)
                assert e.value.status == 403
            # the page's own origin is let in and greeted
            async with http.ws_connect(url + "/ws", headers={"Origin": console.origin()}) as ws:
                hello = await recv_until(ws, lambda m: m["type"] == "hello")
                assert hello["robot"] == "panda" and hello["sensors"] == ["left", "right"]
                state = await recv_until(ws, lambda m: m["type"] == "state")
                assert state["robot"] is None  # no commander on this router
    asyncio.run(main())
    assert console.svc.stats["refused"] >= 4


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_input_from_a_page_is_bounded(make_settings):
    c = Console(make_settings, "console.commands_per_s=1", "console.command_burst=2", "console.max_clients=2")

    async def main():
        async with aiohttp.ClientSession() as http:
            url, hdr = f"http://{c.base}/ws", {"Origin": c.origin()}
            async with http.ws_connect(url, headers=hdr) as ws:
                await ws.send_str('{"op": "launch"}')
                bad = await recv_until(ws, lambda m: m["type"] == "result")
                assert not bad["ok"] and "unknown op" in bad["text"]
                for _ in range(3):  # burst of 2, then refused
                    await ws.send_str('{"op": "estop_reset_arm"}')
                refused = await recv_until(ws, lambda m: m["type"] == "result" and m["op"] == "estop_reset_arm")
                assert "too many commands" in refused["text"]
                # more pages than max_clients are refused
                async with http.ws_connect(url, headers=hdr):
                    with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                        await http.ws_connect(url, headers=hdr)
                    assert e.value.status == 503
            async with http.ws_connect(url, headers=hdr) as ws:  # an oversized message closes the socket
                await ws.send_str('{"op": "calibrate", "pad": "' + "x" * 5000 + '"}')
                m = await recv_until(ws, lambda m: False)
                assert m.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING)
                assert ws.close_code == 1009
            async with http.ws_connect(url, headers=hdr) as ws:  # binary frames are not commands
                await ws.send_bytes(b"\x00" * 10)
                await recv_until(ws, lambda m: False)
                assert ws.close_code == 1003
            async with http.ws_connect(url, headers=hdr) as ws:  # a page that keeps sending junk is dropped
                for _ in range(30):
                    await ws.send_str("junk")
                await recv_until(ws, lambda m: False)
                assert ws.close_code == 1008
    try:
        asyncio.run(main())
    finally:
        c.close()


class Responder:
    """A test-side queryable on one request key: records each request, answers with ``answer(msg)``."""

    def __init__(self, session, key: str, model, answer):
        self.got = []
        self._answer = answer
        self._model = model
        self._key = key
        self._q = session.declare_queryable(key, self._on)

    def _on(self, query) -> None:  # a test stand-in: answering in the callback is fine here
        msg = decode(query.payload.to_bytes(), self._model)
        self.got.append(msg)
        query.reply(self._key, self._answer(msg).encode())

    def close(self) -> None:
        self._q.undeclare()


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_commands_become_the_same_zenoh_requests_as_every_other_client(console, zsession):
    estop = Responder(zsession, keys.estop("panda"), EStop, lambda m: robot(estop=m.engage))
    autonomy = Responder(zsession, keys.autonomy_enable("panda"), AutonomyEnable,
                         lambda m: AutonomyState(header=header(), enabled=m.action == "enable", state="idle"))
    cal_key = keys.calibrate("panda")
    cal_got: list = []

    def on_cal(query):
        cal_got.append(query.payload.to_bytes())
        query.reply(cal_key, CalibrationStatus(header=header(), state="calibrated", progress=1.0,
                                               calibration_id=7).encode())
    cal = zsession.declare_queryable(cal_key, on_cal)

    async def main():
        async with aiohttp.ClientSession() as http:
            async with http.ws_connect(f"http://{console.base}/ws", headers={"Origin": console.origin()}) as ws:
                async def result(op):
                    return await recv_until(ws, lambda m: m["type"] == "result" and m["op"] == op)
                await ws.send_str('{"op": "estop"}')
                assert (await result("estop"))["ok"]
                # a reset is two steps: a token first, then the confirmation with it
                await ws.send_str('{"op": "estop_reset", "token": "guessed"}')
                r = await result("estop_reset")
                assert not r["ok"] and "not confirmed" in r["text"]
                await ws.send_str('{"op": "estop_reset_arm"}')
                armed = await recv_until(ws, lambda m: m["type"] == "reset_armed")
                await ws.send_str(json.dumps({"op": "estop_reset", "token": armed["token"]}))
                assert (await result("estop_reset"))["ok"]
                await ws.send_str('{"op": "autonomy", "enable": false}')
                assert (await result("autonomy"))["text"].startswith("autonomy off")
                await ws.send_str('{"op": "calibrate"}')
                r = await result("calibrate")
                assert r["ok"] and "calibration 7: calibrated" in r["text"]
    try:
        asyncio.run(main())
    finally:
        estop.close()
        autonomy.close()
        cal.undeclare()
    assert [m.engage for m in estop.got] == [True, False]
    assert all(m.header.source == "console" and m.reason.startswith("console: ") for m in estop.got)
    assert [m.action for m in autonomy.got] == ["disable"]
    assert len(cal_got) == 1


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_a_command_nobody_answers_says_so(make_settings):
    c = Console(make_settings, "console.request_timeout_s=0.5")

    async def main():
        async with aiohttp.ClientSession() as http:
            async with http.ws_connect(f"http://{c.base}/ws", headers={"Origin": c.origin()}) as ws:
                await ws.send_str('{"op": "estop"}')
                await ws.send_str('{"op": "estop"}')  # a second click while the first waits
                first = await recv_until(ws, lambda m: m["type"] == "result")
                assert "already waiting" in first["text"]
                r = await recv_until(ws, lambda m: m["type"] == "result" and "no commander" in m["text"])
                assert not r["ok"]
    try:
        asyncio.run(main())
    finally:
        c.close()


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_variation_images_are_asked_for_only_while_a_page_is_open(console, zsession):
    pub = zsession.declare_publisher(keys.tactile_variation("panda", "left"), **keys.IMAGES.publisher_kwargs())
    stop = threading.Event()
    img = bytes([0, 255] * 8 * 3)  # 8x6 binary image

    def publish():
        seq = 0
        while not stop.wait(0.05):
            pub.put(VariationImage(header=header(seq), sensor_id="left", height=6, width=8, p=0.5, data=img).encode())
            seq += 1

    try:
        time.sleep(0.5)
        assert not pub.matching_status.matching  # no page, no subscriber: the haptics computes nothing

        async def main():
            async with aiohttp.ClientSession() as http:
                async with http.ws_connect(f"http://{console.base}/ws", headers={"Origin": console.origin()}) as ws:
                    wait_until(lambda: pub.matching_status.matching, timeout=5, what="the console subscribing")
                    t = threading.Thread(target=publish, daemon=True)
                    t.start()
                    m = await recv_until(ws, lambda m: m["type"] == "image" and m["kind"] == "variation"
                                         and m["sensor"] == "left" and m["data"])
                    assert m["mime"] == "image/png" and base64.b64decode(m["data"])[:4] == b"\x89PNG"
                    assert m["p"] == 0.5
                    na = await recv_until(ws, lambda m: m["type"] == "image" and m["kind"] == "variation"
                                          and m["sensor"] == "right")
                    assert na["data"] is None and na["note"].startswith("not available")
        asyncio.run(main())
        wait_until(lambda: not pub.matching_status.matching, timeout=5, what="the console unsubscribing")
    finally:
        stop.set()
        pub.undeclare()


# ---- images for the page --------------------------------------------------------------------------
def test_images_are_encoded_for_the_page_in_their_own_colours():
    import cv2
    import numpy as np

    from t2h.schemas.messages import TactileFrame
    from t2h.services.console.logic import frame_jpeg, image_message, variation_png

    red_rgb = np.zeros((24, 32, 3), np.uint8)
    red_rgb[:, :, 0] = 255
    for fmt, data in (("rgb8", red_rgb), ("bgr8", red_rgb[:, :, ::-1].copy())):
        msg = TactileFrame(header=header(), sensor_id="left", height=24, width=32, pixel_format=fmt,
                           data=data.tobytes())
        back = cv2.imdecode(np.frombuffer(frame_jpeg(msg, 90), np.uint8), cv2.IMREAD_COLOR)  # BGR
        assert back[12, 16, 2] > 200 and back[12, 16, 0] < 60, fmt  # red either way
    jpeg = TactileFrame(header=header(), sensor_id="left", height=24, width=32, encoding="jpeg",
                        data=frame_jpeg(msg, 90))
    assert frame_jpeg(jpeg, 90) == jpeg.data  # a JPEG stream is passed on as it is
    binary = np.zeros((6, 8), np.uint8)
    binary[2:4, 3:6] = 255
    v = VariationImage(header=header(), sensor_id="left", height=6, width=8, p=6 / 48, data=binary.tobytes())
    png = variation_png(v)
    assert (cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE) == binary).all()  # lossless
    m = image_message("left", "variation", png, "image/png", 12.0, p=v.p)
    assert base64.b64decode(m["data"]) == png and m["p"] == 0.125
    assert image_message("left", "frame", None, "", None, note="no frames")["data"] is None
