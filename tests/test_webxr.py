"""``t2h quest-webxr`` as a real process over a real Zenoh router, the page played by a WebSocket client
(aiohttp, TLS verified against the bridge's own certificate) and the Quest app by ``tests.quest_client``.

- HTTPS only, with the certificate the bridge made on first run (the fingerprint it prints is the
  file's, and the page's hello carries it); plain HTTP gets nothing;
- a page's frames become the same ``ControllerState`` s as an app's (xr-standard mapping, WebXR axis
  map), one per frame and hand, once it has streamed for claim_after_ms;
- another origin (or none, or plain http, or a foreign Host) cannot open the WebSocket; an address
  that is not allowed is refused until the operator pairs it, and unpairing closes its page;
- messages are bounded: over-size, binary and garbage close the socket, a flood is rate-limited,
  the pages' places go to streaming pages first;
- one core for both front ends: an app that drives keeps the controls against a page, and the page
  takes over once the app is gone;
- the vibration reaches the page as 200 ms pulses renewed every 100 ms while feedback is fresh, a
  stop when it goes stale; a killed bridge leaves at most the last pulse to run out.
"""
from __future__ import annotations

import asyncio
import http.client
import json
import re
import signal
import socket
import ssl
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import aiohttp
import pytest
import zenoh

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, HapticFeedback, Header, Health
from t2h.services.command.quest_bridge.tls import fingerprint_sha256
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.service import open_session
from t2h.services.tools.router import RouterConfig, router_config

from .quest_client import QuestClient
from .util import ROOT, Collector, Proc, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]
ROBOT = "panda"
STARTUP = 60.0  # a process start on a starved machine
WAIT = 20.0


# ---- the page, played by a client -------------------------------------------------------------------
def tls_context(cafile: Path, check_hostname: bool = True) -> ssl.SSLContext:
    """Trusts exactly the bridge's certificate (and checks it names the address, unless told not to)."""
    ctx = ssl.create_default_context(cafile=str(cafile))
    ctx.check_hostname = check_hostname
    return ctx


def get(url: str, ctx: ssl.SSLContext, source: str | None = None, headers: dict | None = None) -> tuple[int, str, dict]:
    m = re.match(r"https://([\d.]+):(\d+)(/.*)", url)
    c = http.client.HTTPSConnection(m.group(1), int(m.group(2)), context=ctx, timeout=10,
                                    source_address=(source, 0) if source else None)
    try:
        c.request("GET", m.group(3), headers=headers or {})
        r = c.getresponse()
        return r.status, r.read().decode(errors="replace"), dict(r.getheaders())
    finally:
        c.close()


def hand(**kw) -> dict:
    h = {"hand": "right", "pos": [0.0, 1.2, -0.3], "quat": [0.0, 0.0, 0.0, 1.0], "lin": [0.0, 0.0, 0.0],
         "ang": [0.0, 0.0, 0.0], "emu": False, "buttons": [[0, 0.0]] * 7, "axes": [0.0] * 4}
    h.update(kw)
    return h


def pressed(trigger: float = 0.0, a: bool = False) -> list:
    b = [[0, 0.0]] * 7
    b[0] = [int(trigger >= 0.5), trigger]
    b[4] = [int(a), float(a)]
    return b


class PageClient:
    """One page: a WebSocket on its own event loop thread; ``start_stream`` sends frames at a rate."""

    def __init__(self, base: str, ctx: ssl.SSLContext, origin: str | None = "same", source: str | None = None):
        self.base, self.ctx, self.source = base, ctx, source
        self.origin = base.rstrip("/") if origin == "same" else origin
        self.msgs: list[tuple[float, dict]] = []
        self.hand = hand()
        self.sent = 0
        self.close_code: int | None = None
        self.closed = threading.Event()
        self._lock = threading.Lock()
        self.loop = asyncio.new_event_loop()
        self._t = threading.Thread(target=self.loop.run_forever, daemon=True)
        self._t.start()
        self._stream: asyncio.Task | None = None
        self.ws = self.http = None
        self._socks: list[socket.socket] = []  # every socket this client opened (see close)

    def _socket(self, addr_info) -> socket.socket:
        family, type_, proto, _, _ = addr_info
        s = socket.socket(family, type_, proto)
        self._socks.append(s)
        return s

    def _run(self, coro, timeout: float = 30.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def connect(self) -> "PageClient":
        self._run(self._connect())
        return self

    async def _connect(self) -> None:
        conn = aiohttp.TCPConnector(ssl=self.ctx, local_addr=(self.source, 0) if self.source else None,
                                    socket_factory=self._socket)
        self.http = aiohttp.ClientSession(connector=conn)
        headers = {"Origin": self.origin} if self.origin else {}
        try:
            self.ws = await self.http.ws_connect(self.base + "ws", headers=headers, autoping=True)
        except BaseException:
            await self.http.close()
            raise
        self.loop.create_task(self._reader())

    async def _reader(self) -> None:
        try:
            async for m in self.ws:
                if m.type == aiohttp.WSMsgType.TEXT:
                    with self._lock:
                        self.msgs.append((time.monotonic(), json.loads(m.data)))
        finally:
            self.close_code = self.ws.close_code
            self.closed.set()

    def of(self, kind: str) -> list[tuple[float, dict]]:
        with self._lock:
            return [(t, m) for t, m in self.msgs if m["type"] == kind]

    def control(self) -> str | None:
        st = self.of("status")
        return st[-1][1]["control"] if st else None

    def send_text(self, text: str) -> None:
        self._run(self.ws.send_str(text))

    def send_bytes(self, data: bytes) -> None:
        self._run(self.ws.send_bytes(data))

    def frame(self, seq: int) -> str:
        return json.dumps({"type": "frame", "seq": seq, "t": round(time.monotonic() * 1000, 3), "hands": [self.hand]})

    def start_stream(self, rate_hz: float = 72.0) -> None:
        async def loop() -> None:
            seq, period = 0, 1.0 / rate_hz
            nxt = time.monotonic()
            while not self.ws.closed:
                await self.ws.send_str(self.frame(seq))
                seq += 1
                self.sent += 1
                nxt += period
                await asyncio.sleep(max(0.0, nxt - time.monotonic()))
        self._stream = asyncio.run_coroutine_threadsafe(self._start(loop()), self.loop).result(10)

    async def _start(self, coro):
        return asyncio.get_running_loop().create_task(coro)

    def stop_stream(self) -> None:
        if self._stream is not None:
            self.loop.call_soon_threadsafe(self._stream.cancel)
            self._stream = None

    def close(self) -> None:
        async def shut():
            if self.ws is not None and not self.ws.closed:
                await self.ws.close()
            if self.http is not None:
                await self.http.close()
            # a closed WebSocket's (or refused handshake's) TLS transport finishes its shutdown on this loop:
            # it must have closed its socket (fileno -1) before the loop ends, or it is left unclosed
            deadline = time.monotonic() + 10.0
            while any(s.fileno() != -1 for s in self._socks) and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
        self.stop_stream()
        try:
            self._run(shut(), 10)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._t.join(5)
            self.loop.close()


# ---- the bridge and its neighbours ----------------------------------------------------------------------
class Bridge:
    def __init__(self, router: str, tmp: Path, *sets: str):
        self.router = router
        self.port, self.webxr_port = free_port(), free_port()
        self.cert = tmp / f"webxr-{self.webxr_port}.crt"
        args = ["quest-webxr", "--set", f'zenoh.connect=["{router}"]', "--set", 'quest_bridge.host="127.0.0.1"',
                "--set", f"quest_bridge.port={self.port}", "--set", f"quest_bridge.webxr.port={self.webxr_port}",
                "--set", f'quest_bridge.webxr.certificate="{self.cert}"', "--set", 'quest_bridge.pairing_store=""',
                "--set", "health_rate_hz=5"]
        for s in sets:
            args += ["--set", s]
        self.proc = Proc(args, log_path=tmp / f"bridge-{self.webxr_port}.log")
        self.base = f"https://127.0.0.1:{self.webxr_port}/"
        self.pages: list[PageClient] = []
        self.apps: list[QuestClient] = []
        line = wait_until(lambda: self._serving(), STARTUP, interval=0.1, what="the WebXR page served")
        self.printed_fingerprint = line.group(1)
        self.ctx = tls_context(self.cert)

    def _serving(self):
        if not self.proc.alive():
            raise AssertionError(f"quest-webxr exited early:\n{self.proc.output()}")
        return re.search(r"WebXR page on https://127\.0\.0\.1:\d+/ \(HTTPS; certificate SHA-256 ([0-9A-F:]{95})\)",
                         self.proc.output())

    def page(self, **kw) -> PageClient:
        p = PageClient(self.base, kw.pop("ctx", self.ctx), **kw)
        self.pages.append(p)
        return p.connect()

    def app(self, index: float) -> QuestClient:
        c = wait_until(lambda: _try_app(self.port), STARTUP, what="the ROS-TCP port")
        self.apps.append(c)
        c.set_inputs("right", index=index)
        c.start_stream(72.0)
        return c

    def cli(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "t2h", "quest-webxr", *args, "--set",
                               f'zenoh.connect=["{self.router}"]', "--timeout-s", "10"],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)

    def stop(self) -> int:
        for p in self.pages:
            try:
                p.close()
            except Exception:
                pass
        for a in self.apps:
            a.close()
        return self.proc.stop()


def _try_app(port: int):
    try:
        return QuestClient("127.0.0.1", port, hands=("right",)).connect()
    except (OSError, EOFError):
        return None


class Feedback:
    """Plays the haptics service: its liveliness token, and feedback at ``rate_hz`` while set."""

    def __init__(self, session: zenoh.Session, router: str, rate_hz: float = 20.0):
        self.pub = session.declare_publisher(keys.haptic_feedback(ROBOT), **keys.FEEDBACK.publisher_kwargs())
        self.token_session = open_session(ZenohConfig(mode="client", connect=[router]))
        self.token = self.token_session.liveliness().declare_token(keys.alive(ROBOT, "haptics", "haptics"))
        self.value: float | None = None
        self.seq = 0
        self.last_put = 0.0
        self.last_stamp_ns = 0  # the newest sample's header stamp (epoch ns)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, args=(1.0 / rate_hz,), daemon=True)
        self._t.start()

    def _put(self) -> None:
        stamp = time.time_ns()
        self.pub.put(HapticFeedback(header=Header(seq=self.seq, stamp_ns=stamp, source="haptics"),
                                    amplitude=self.value, frequency=1.0, hand="right").encode())
        self.seq += 1
        self.last_put = time.monotonic()
        self.last_stamp_ns = stamp

    def set(self, amplitude: float | None) -> float:
        with self._lock:
            self.value = amplitude
            if amplitude is not None:
                self._put()
            return self.last_put

    def _run(self, period: float) -> None:
        while not self._stop.wait(period):
            with self._lock:
                if self.value is not None:
                    self._put()

    def close(self) -> None:
        self._stop.set()
        self._t.join(5)
        self.pub.undeclare()
        self.token_session.close()


@pytest.fixture(scope="module")
def zrouter():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(router_config(RouterConfig(listen=[endpoint])))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture(scope="module")
def zs(zrouter):
    s = open_session(ZenohConfig(mode="client", connect=[zrouter]))
    yield s
    s.close()


@pytest.fixture(scope="module")
def bridge(zrouter, tmp_path_factory):
    b = Bridge(zrouter, tmp_path_factory.mktemp("webxr"), "quest_bridge.webxr.max_pages=3")
    yield b
    b.stop()


@pytest.fixture
def right(zs):
    col = Collector(zs, keys.controller_state(ROBOT, "right"), ControllerState, keep=20000)
    yield col
    col.close()


def health_counters_after(b: Bridge) -> dict:
    """The counters of a health message the bridge published after this call."""
    s = open_session(ZenohConfig(mode="client", connect=[b.router]))
    col = Collector(s, keys.health(ROBOT, "quest_bridge", "quest_bridge"), Health)
    try:
        t = time.monotonic()
        wait_until(lambda: col.since(t), WAIT, what="the bridge's health")
        return col.last().counters
    finally:
        col.close()
        s.close()


def close_all_pages(b: Bridge) -> None:
    """Close this test's pages and apps; wait until the bridge has let them all go."""
    for p in b.pages:
        p.close()
    b.pages.clear()
    for a in b.apps:
        a.close()
    b.apps.clear()
    wait_until(lambda: (c := health_counters_after(b))["webxr_pages_open"] == 0 and c["apps"] == 0, WAIT,
               interval=0.2, what="no page or app left")


# ---- tests ------------------------------------------------------------------------------------------------
def test_https_only_with_the_certificate_made_on_first_run(bridge):
    assert bridge.cert.exists() and bridge.cert.with_suffix(".key").exists()
    fp = fingerprint_sha256(bridge.cert.read_bytes())
    assert bridge.printed_fingerprint == fp
    status, body, headers = get(bridge.base, bridge.ctx)  # verified: the certificate names 127.0.0.1
    assert status == 200 and "T2H controller (WebXR)" in body and '<script src="/static/webxr.js">' in body
    assert "connect-src 'self'" in headers["Content-Security-Policy"] and headers["X-Frame-Options"] == "DENY"
    assert get(bridge.base + "static/webxr.js", bridge.ctx)[0] == 200
    assert get(bridge.base + "static/../config.py", bridge.ctx)[0] == 404
    with pytest.raises((http.client.HTTPException, ConnectionError, OSError)):
        c = http.client.HTTPConnection("127.0.0.1", bridge.webxr_port, timeout=5)  # plain HTTP
        c.request("GET", "/")
        c.getresponse().read()
    page = bridge.page()
    hello = wait_until(lambda: page.of("hello"), WAIT, what="the hello")[0][1]
    assert hello["fingerprint"] == fp and hello["pulse_ms"] == 200.0 and hello["pulse_renew_ms"] == 100.0
    assert hello["robot"] == ROBOT and hello["connection"] > 0
    close_all_pages(bridge)


def test_frames_become_controller_states_once_the_page_has_streamed(bridge, right):
    page = bridge.page()
    page.hand = hand(lin=[0.05, 0.0, -0.02], ang=[0.0, 0.3, 0.0], buttons=pressed(trigger=0.75, a=True),
                     axes=[0.0, 0.0, 0.5, -0.5], pos=[0.1, 1.2, -0.3])
    t0 = time.monotonic()
    page.start_stream(72.0)
    wait_until(lambda: page.control() == "drives", WAIT, what="the page driving")
    first = wait_until(lambda: right.since(t0), WAIT, what="a controller state from the page")[0]
    assert first.app == "webxr" and first.session == wait_until(lambda: page.of("hello"), 5)[0][1]["connection"]
    told = [m["control"] for _, m in page.of("status")]
    assert told[-2:] == ["claiming", "drives"] and set(told[:-2]) <= {"idle"}, told
    # claim-then-drive: the page drives claim_after_ms (500 ms) after its stream began, not before
    claimed = page.of("status")[-1][0]
    assert claimed - t0 >= 0.45
    st = right.last()
    assert st.linear_mps == pytest.approx((-0.05, -0.02, 0.0))  # (-x, z, y) of WebXR
    assert st.angular_radps == pytest.approx((0.0, 0.0, 0.3))  # a turn about up: about the robot's z
    assert st.button_a and not st.button_b and st.index_trigger == 0.75 and st.thumbstick == (0.5, 0.5)
    assert st.position_m == pytest.approx((-0.1, -0.3, 1.2))
    # one state per frame: the page's rate
    t1 = time.monotonic()
    sent1 = page.sent
    time.sleep(3.0)
    rate_states = len(right.since(t1)) / (time.monotonic() - t1)
    rate_sent = (page.sent - sent1) / (time.monotonic() - t1)
    print(f"page sent {rate_sent:.1f} frames/s, bridge published {rate_states:.1f} states/s")
    assert rate_states == pytest.approx(rate_sent, rel=0.15) and rate_states > 40
    close_all_pages(bridge)


def test_velocity_by_finite_differences_when_the_browser_has_none(bridge, right):
    page = bridge.page()

    async def moving():
        # the pose moves at +0.04 m/s along WebXR x; XRPose gives no velocity
        seq, t0 = 0, time.monotonic()
        while not page.ws.closed and seq < 400:
            t = time.monotonic()
            h = hand(lin=None, ang=None, pos=[0.04 * (t - t0), 1.2, -0.3], buttons=pressed(a=True))
            await page.ws.send_str(json.dumps({"type": "frame", "seq": seq, "t": round(t * 1000, 3), "hands": [h]}))
            seq += 1
            await asyncio.sleep(1 / 72)
    fut = asyncio.run_coroutine_threadsafe(moving(), page.loop)
    wait_until(lambda: page.control() == "drives", WAIT, what="the page driving")
    t = time.monotonic()
    states = wait_until(lambda: (s := right.since(t)) and len(s) > 50 and s, WAIT, what="states")
    xs = [s.linear_mps[0] for s in states]
    assert statistics.median(xs) == pytest.approx(-0.04, rel=0.25)  # WebXR +x -> robot -x
    fut.result(30)
    close_all_pages(bridge)


def test_another_origin_cannot_drive_the_websocket(bridge, right):
    t = time.monotonic()
    for origin in ("https://evil.example", None, bridge.base.rstrip("/").replace("https", "http"), "null"):
        with pytest.raises(aiohttp.WSServerHandshakeError) as e:
            bridge.page(origin=origin)
        assert e.value.status == 403
    # a foreign Host (DNS rebinding) is refused for the page itself
    status, body, _ = get(bridge.base, bridge.ctx, headers={"Host": "evil.example:8443"})
    assert status == 403 and "is not one the page is served under" in body
    time.sleep(0.5)
    assert right.since(t) == []
    h = health_counters_after(bridge)
    assert h["webxr_refused_origin"] >= 4 and h["webxr_refused_host"] >= 1
    close_all_pages(bridge)


def test_bounded_messages(bridge, right):
    before = health_counters_after(bridge)
    big = bridge.page()
    big.send_text(json.dumps({"type": "frame", "seq": 0, "t": 1.0, "hands": [], "pad": "x" * 5000}))
    # 1009 (too big), or 1006 when the bridge's close met the rest of the message still in flight
    assert big.closed.wait(WAIT) and big.close_code in (1009, 1006)
    wait_until(lambda: health_counters_after(bridge).get("webxr_too_big", 0) == before.get("webxr_too_big", 0) + 1,
               WAIT, interval=0.2, what="the bridge counting a message over max_message_bytes")
    binary = bridge.page()
    binary.send_bytes(b"\x00" * 16)
    assert binary.closed.wait(WAIT) and binary.close_code == 1003
    garbage = bridge.page()
    sent = 0
    for i in range(40):  # closed after 20 bad messages in a row
        try:
            garbage.send_text("{not json" if i % 2 else json.dumps({"type": "frame", "seq": 0, "t": "NaN", "hands": []}))
        except aiohttp.ClientConnectionResetError:
            break
        sent += 1
        time.sleep(0.01)
    assert garbage.closed.wait(WAIT) and garbage.close_code == 1008 and sent >= 21
    # a flood: sent as fast as the socket takes it, rate-limited (200/s, burst 40), the socket kept
    flood = bridge.page()
    t = time.monotonic()
    before = health_counters_after(bridge)
    text = flood.frame(0)

    async def burst():
        for _ in range(3000):
            await flood.ws.send_str(text)
    asyncio.run_coroutine_threadsafe(burst(), flood.loop).result(60)
    elapsed = time.monotonic() - t
    wait_until(lambda: health_counters_after(bridge)["webxr_rate_limited"] > before.get("webxr_rate_limited", 0),
               WAIT, interval=0.2, what="frames rate-limited")
    after = health_counters_after(bridge)
    accepted = after["webxr_frames_in"] - before["webxr_frames_in"]
    print(f"flood: 3000 frames in {elapsed:.2f} s, {accepted} accepted")
    assert accepted <= 40 + 200 * (time.monotonic() - t) + 5
    assert not flood.closed.is_set()
    close_all_pages(bridge)


def test_a_page_that_streams_keeps_its_place(bridge):
    """max_pages = 3 here: two idle pages and a streaming one; a newcomer takes an idle page's place;
    once every page streams, the newcomer is refused (503)."""
    idle1, idle2 = bridge.page(), bridge.page()
    streaming = bridge.page()
    streaming.start_stream(30.0)
    time.sleep(1.0)
    newcomer = bridge.page()
    assert wait_until(lambda: idle1.closed.is_set() or idle2.closed.is_set(), WAIT, what="an idle page evicted")
    assert not streaming.closed.is_set()
    newcomer.start_stream(30.0)
    other = idle2 if idle1.closed.is_set() else idle1
    other.start_stream(30.0)
    time.sleep(1.5)
    with pytest.raises(aiohttp.WSServerHandshakeError) as e:
        bridge.page()
    assert e.value.status == 503
    assert not streaming.closed.is_set() and not newcomer.closed.is_set()
    close_all_pages(bridge)


def test_one_core_for_both_front_ends(bridge, right):
    bridge.app(0.25)
    wait_until(lambda: (s := right.last()) is not None and s.index_trigger == 0.25, WAIT, what="the app drives")
    page = bridge.page()
    page.hand = hand(buttons=pressed(trigger=0.75))
    page.start_stream(72.0)
    wait_until(lambda: page.control() == "other", WAIT, what="the page told another controller drives")
    t = time.monotonic()
    time.sleep(1.5)  # well past claim_after_ms: the app keeps the controls
    assert {m.index_trigger for m in right.since(t)} == {0.25}
    st = bridge.cli("status")
    assert st.returncode == 0 and "webxr" in st.stdout and "quest2ros" in st.stdout, st.stdout + st.stderr
    assert re.search(r"quest2ros .*DRIVES", st.stdout) and not re.search(r"webxr .*DRIVES", st.stdout)
    # the app is gone: the page has streamed for long enough and takes over
    app_session = right.last().session
    bridge.apps[0].close()
    bridge.apps.clear()
    wait_until(lambda: page.control() == "drives", WAIT, what="the page driving")
    s = wait_until(lambda: (s := right.last()) is not None and s.index_trigger == 0.75 and s, WAIT, what="page states")
    assert s.app == "webxr" and s.session != app_session  # a new session: the commander re-arms
    close_all_pages(bridge)


def test_pulses_follow_the_feedback_and_end_by_themselves(bridge, zs, zrouter):
    fb = Feedback(zs, zrouter, rate_hz=20.0)
    page = bridge.page()
    try:
        wait_until(lambda: page.of("hello"), WAIT, what="the hello")
        t0 = fb.set(0.4)
        wait_until(lambda: [m for t, m in page.of("haptic") if t >= t0 and m["amplitude"] == 0.4], WAIT,
                   what="a pulse at 0.4")
        time.sleep(2.0)
        steady = [(t, m) for t, m in page.of("haptic") if t >= t0]
        assert {m["amplitude"] for _, m in steady} == {0.4} and {m["duration_ms"] for _, m in steady} == {200.0}
        assert [m["seq"] for _, m in steady] == list(range(steady[0][1]["seq"], steady[0][1]["seq"] + len(steady)))
        # the schedule on the bridge's clock (its send stamps): this process's own delays (its reader thread
        # shares the interpreter with the Zenoh and feedback threads) are not the bridge's
        gaps = [(b["t"] - a["t"]) / 1000 for (_, a), (_, b) in zip(steady, steady[1:])]
        arrival = [b[0] - a[0] for a, b in zip(steady, steady[1:])]
        print(f"renewal gaps at the bridge: median {statistics.median(gaps) * 1000:.1f} ms, "
              f"max {max(gaps) * 1000:.1f} ms; at the page: max {max(arrival) * 1000:.1f} ms")
        assert statistics.median(gaps) == pytest.approx(0.1, abs=0.03)  # renewed every 100 ms ...
        assert max(gaps) < 0.2  # ... so the 200 ms pulses never ran out
        # a new value goes out at once
        t1 = fb.set(0.7)
        got = wait_until(lambda: [t for t, m in page.of("haptic") if t >= t1 and m["amplitude"] == 0.7], WAIT,
                         what="a pulse at 0.7")
        print(f"new value to the page in {(got[0] - t1) * 1000:.1f} ms")
        # the feedback stops: one stop once it is stale (250 ms), then nothing
        t2 = fb.set(None)
        last_fb_s = fb.last_stamp_ns / 1e9
        stop_t, stop = wait_until(lambda: [(t, m) for t, m in page.of("haptic") if t >= t2 and m["amplitude"] == 0.0],
                                  WAIT, what="the stop")[0]
        # stale = 250 ms after the last feedback arrived: the stop's send stamp against that feedback's stamp
        delay = stop["t"] / 1000 - last_fb_s
        print(f"feedback stale -> stop sent {delay * 1000:.1f} ms after the last feedback, "
              f"at the page {(stop_t - t2) * 1000:.1f} ms")
        assert stop["duration_ms"] == 0.0 and 0.2 <= delay <= 0.6
        time.sleep(0.5)
        assert [m for t, m in page.of("haptic") if t > stop_t] == []
    finally:
        fb.close()
        close_all_pages(bridge)


def test_a_killed_bridge_leaves_only_the_last_pulse(router, zsession, tmp_path):
    b = Bridge(router, tmp_path)  # a router of its own: the module's bridge must not answer for it
    fb = Feedback(zsession, router, rate_hz=20.0)
    try:
        page = b.page()
        fb.set(0.5)
        wait_until(lambda: len(page.of("haptic")) >= 5, WAIT, what="pulses")
        b.proc.p.send_signal(signal.SIGKILL)
        t_kill, t_kill_wall = time.monotonic(), time.time()
        assert page.closed.wait(WAIT)  # the kernel closes the socket: the real page stops at once on that
        last_t, last = page.of("haptic")[-1]
        print(f"killed bridge: the last pulse was sent {(t_kill_wall - last['t'] / 1000) * 1000:.1f} ms before the "
              f"kill and ends {(last_t + last['duration_ms'] / 1000 - t_kill) * 1000:.1f} ms after it at the page")
        # the last thing the page got is a pulse, and it ends by itself: at most its 200 ms (2 renewal periods)
        assert last["amplitude"] == 0.5 and last["duration_ms"] == 200.0
        seqs = [m["seq"] for _, m in page.of("haptic")]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # none lost on the way
    finally:
        fb.close()
        b.stop()


def test_an_address_not_allowed_is_refused_until_paired(router, tmp_path):
    b = Bridge(router, tmp_path, "quest_bridge.allow_loopback=false", 'quest_bridge.allow=["127.0.0.1"]')
    try:
        ctx = tls_context(b.cert, check_hostname=False)  # 127.0.0.2 is not in the certificate: the key is pinned
        assert get(b.base, ctx)[0] == 200  # 127.0.0.1 is allowed
        status, body, _ = get(b.base, ctx, source="127.0.0.2")
        assert status == 403 and "127.0.0.2 is not paired" in body and "t2h quest-bridge pair 127.0.0.2" in body
        assert b.printed_fingerprint in body
        with pytest.raises(aiohttp.WSServerHandshakeError) as e:
            b.page(ctx=ctx, source="127.0.0.2")
        assert e.value.status == 403
        st = b.cli("pair")
        assert st.returncode == 0 and "127.0.0.2" in st.stdout and "pending pairing requests" in st.stdout, st.stdout
        st = b.cli("pair", "127.0.0.2")
        assert st.returncode == 0 and "paired 127.0.0.2 (it had asked)" in st.stdout, st.stdout + st.stderr
        assert get(b.base, ctx, source="127.0.0.2")[0] == 200
        page = b.page(ctx=ctx, source="127.0.0.2")
        page.hand = hand(buttons=pressed(trigger=0.5))
        page.start_stream(30.0)
        wait_until(lambda: page.control() == "drives", WAIT, what="the paired page driving")
        st = b.cli("pair", "--remove", "127.0.0.2")
        assert st.returncode == 0 and "unpaired 127.0.0.2" in st.stdout
        assert page.closed.wait(WAIT)
        wait_until(lambda: re.search(r"WebXR page \d+ from 127\.0\.0\.2:\d+ gone: its address was unpaired",
                                     b.proc.output()), WAIT, what="the page closed for its unpairing")
    finally:
        b.stop()


def test_up_sim_serves_the_webxr_page(tmp_path):
    """``t2h up --sim`` starts the bridge with its WebXR page (one process for both front ends), prints its
    address, and stops it with the rest."""
    import os

    zport, qport, wport = free_port(), free_port(), free_port()
    out = tmp_path / "up.out"
    log = open(out, "w+")
    p = subprocess.Popen([sys.executable, "-m", "t2h", "up", "--sim", "--no-autonomy", "--router",
                          f"tcp/127.0.0.1:{zport}", "--quest-host", "127.0.0.1", "--quest-port", str(qport),
                          "--console-port", "0", "--webxr-port", str(wport), "--logs", str(tmp_path / "logs")],
                         cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        line = wait_until(lambda: re.search(r"Quest Browser \(no app\): open (https://127\.0\.0\.1:\d+/)", out.read_text())
                          or p.poll() is not None, STARTUP, what="the WebXR page's address")
        assert p.poll() is None, out.read_text()
        assert line.group(1) == f"https://127.0.0.1:{wport}/"
        cert = Path(os.environ["XDG_STATE_HOME"]) / "t2h" / "quest-webxr-panda-quest_bridge.crt"
        wait_until(lambda: cert.exists(), STARTUP, what="the bridge's certificate")

        def served():
            try:
                return get(line.group(1), tls_context(cert))[0] == 200
            except OSError:
                return False
        wait_until(served, STARTUP, interval=0.3, what="the page served")
        bridge_log = (tmp_path / "logs").glob("quest_bridge*.log")
        assert any(fingerprint_sha256(cert.read_bytes()) in f.read_text() for f in bridge_log)
        p.send_signal(signal.SIGINT)
        assert p.wait(60) == 0
        stopped = [ln for ln in out.read_text().splitlines() if ln.startswith("stopped:")]
        assert stopped and "quest_bridge=0" in stopped[0], out.read_text()
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        log.close()
