"""``t2h console``: the operator's page, served over HTTP with a WebSocket, fed from Zenoh.

The wiring only: :mod:`.logic` decides what is shown, what a page may send and who may connect.

Zenoh inputs: haptic feedback, per-sensor contact, slip events, robot state, autonomy state,
calibration status, every service's health and liveliness token; and, only while a page is
open, the tactile frames and the haptics service's variation images (subscribing is what asks
the haptics service to compute those, so nobody pays for them when no page watches).

Web side (aiohttp: one small, maintained package with its HTTP server and WebSocket server built
in): ``GET /`` (the page), ``GET /static/<file>`` (its script and style, from the package: nothing
is fetched from the internet), ``GET /ws`` (the WebSocket). Every request needs an allowed Host
(DNS-rebinding guard), the WebSocket upgrade an allowed Origin; pages send small JSON commands,
size- and rate-bounded, which become the same Zenoh requests every other client sends (E-stop,
E-stop reset, calibration, autonomy on/off) through this process's own session and so obey the
router's access rules. A slow page gets the newest state only (one slot per channel).

The listening socket is bound in :meth:`setup`, so a busy port or a refused address ends the start
with a clear message (exit 2).
"""
from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from dataclasses import replace
from importlib import resources
from typing import Any, Callable

import zenoh

try:
    from aiohttp import WSMsgType, web
except ModuleNotFoundError:  # the console extra is not installed: main() says how to get it
    WSMsgType = web = None

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, Message, decode
from t2h.schemas.messages import (
    AutonomyEnable,
    AutonomyState,
    CalibrationRequest,
    CalibrationStatus,
    EStop,
    HapticFeedback,
    Header,
    Health,
    RobotState,
    SensorContact,
    SlipEvent,
    TactileFrame,
    VariationImage,
)
from t2h.services.runtime.cli import run_service
from t2h.services.runtime.service import Service

from .config import ConsoleConfig, ConsoleSettings
from .logic import (
    Command,
    CommandError,
    ConsoleState,
    ResetGuard,
    TokenBucket,
    frame_jpeg,
    image_message,
    parse_command,
    refusal,
    variation_png,
)

#: the page's files, read once from the package at start (served from memory: no path from a URL
#: ever reaches the file system)
STATIC = {"index.html": "text/html", "app.js": "text/javascript", "style.css": "text/css"}
#: commands sent at once: one of each kind (a second click while one waits is answered "busy")
FIFO = replace(keys.EVENT, depth=256)
#: a page that keeps sending invalid or refused commands is disconnected
MAX_BAD_COMMANDS = 20


def load_static() -> dict[str, bytes]:
    root = resources.files(__package__) / "static"
    return {name: (root / name).read_bytes() for name in STATIC}


class _Slot:
    """The newest payload of one image key; the callback only stores (runs on a Zenoh thread)."""

    def __init__(self, key: str):
        self.key = key
        self.raw: tuple[bytes, float] | None = None
        self.used: float = 0.0
        self.sub: Any = None

    def on_sample(self, sample: zenoh.Sample) -> None:
        self.raw = (sample.payload.to_bytes(), time.monotonic())


class Page:
    """One connected page: its WebSocket, a newest-value slot per channel, its command budget."""

    def __init__(self, ws: web.WebSocketResponse, peer: str, cfg: ConsoleConfig, now_ns: int):
        self.ws = ws
        self.peer = peer
        self.slots: dict[str, str] = {}
        self.wake = asyncio.Event()
        self.bucket = TokenBucket(cfg.commands_per_s, cfg.command_burst, now_ns)
        self.guard = ResetGuard(int(cfg.reset_confirm_s * 1e9))
        self.bad = 0

    def push(self, channel: str, body: dict | str) -> None:
        self.slots[channel] = body if isinstance(body, str) else json.dumps(body)
        self.wake.set()

    async def sender(self) -> None:
        try:
            while not self.ws.closed:
                await self.wake.wait()
                self.wake.clear()
                while self.slots and not self.ws.closed:
                    channel = next(iter(self.slots))
                    await self.ws.send_str(self.slots.pop(channel))
        except (ConnectionError, RuntimeError):  # the page went away mid-send: its handler cleans up
            pass


class ConsoleService(Service):
    name = "console"

    # ---- setup ------------------------------------------------------------------------------
    def setup(self) -> None:
        cfg = self.cfg = self.settings.console
        r = self.robot
        self.view = ConsoleState(cfg, keys.alive_prefix(r))
        self.in_feedback = self.subscribe(keys.haptic_feedback(r), HapticFeedback, FIFO)
        self.in_contact = [self.subscribe(keys.tactile_contact(r, s), SensorContact, FIFO) for s in cfg.sensors]
        self.in_slip = self.subscribe(keys.slip_event(r), SlipEvent, keys.EVENT)
        self.in_robot = self.subscribe(keys.robot_state(r), RobotState, keys.STATE)
        self.in_autonomy = self.subscribe(keys.autonomy_state(r), AutonomyState, keys.STATE)
        self.in_calibration = self.subscribe(keys.calibration_status(r), CalibrationStatus, keys.EVENT)
        self.in_health = self.subscribe(keys.health_all(r), Health, FIFO)
        self._tokens: list[tuple[str, bool, float]] = []
        self._tokens_lock = threading.Lock()
        self._decls.append(self.session.liveliness().declare_subscriber(keys.alive_all(r), self._on_token,
                                                                         history=True))
        frame_key = keys.tactile_frame if cfg.image_input == "raw" else keys.tactile_jpeg
        self.frames = {s: _Slot(frame_key(r, s)) for s in cfg.sensors}
        self.variations = {s: _Slot(keys.tactile_variation(r, s)) for s in cfg.sensors}
        self.static = load_static()
        self.pages: set[Page] = set()
        self.last_images: dict[str, str] = {}  # channel -> newest image message (for a page that joins)
        self.inflight: set[str] = set()
        self.stats = {"pages_opened": 0, "refused": 0, "commands": 0, "bad_commands": 0, "rate_limited": 0,
                      "state_pushes": 0, "image_pushes": 0}
        self.lat = self.latency_window("state_build")
        # bound now: a busy port or an address we may not use fails the start, not the loop
        family = socket.AF_INET6 if ":" in cfg.host else socket.AF_INET
        self.sock = socket.create_server((cfg.host, cfg.port), family=family, backlog=16)
        self.port = self.sock.getsockname()[1]
        self.url = f"http://{'[' + cfg.host + ']' if ':' in cfg.host else cfg.host}:{self.port}/"
        self.ready = threading.Event()
        self.log.info("console at %s%s", self.url, " (open to the network: console.allow_lan)" if cfg.allow_lan else "")

    def _on_token(self, sample: zenoh.Sample) -> None:  # Zenoh thread: record only
        with self._tokens_lock:
            if len(self._tokens) < 4096:
                self._tokens.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.monotonic()))

    def health_extra(self):
        c = dict(self.stats)
        c["pages"] = len(self.pages)
        return c, {}

    # ---- Zenoh -> view ----------------------------------------------------------------------
    def ingest(self) -> None:
        v, ns = self.view, self.clock.monotonic_ns
        with self._tokens_lock:
            tokens, self._tokens = self._tokens, []
        for key, alive, t in tokens:
            v.on_token(key, alive, ns(t))
        for inp, fn in ((self.in_feedback, v.on_feedback), (self.in_slip, v.on_slip), (self.in_robot, v.on_robot),
                        (self.in_autonomy, v.on_autonomy), (self.in_calibration, v.on_calibration),
                        (self.in_health, v.on_health), *((c, v.on_contact) for c in self.in_contact)):
            for rec in inp.take():
                fn(rec.msg, ns(rec.recv_wall))

    def _watch_images(self, on: bool) -> None:
        """Subscribe to the images while a page is open (and so ask for the variation images)."""
        for slot in (*self.frames.values(), *self.variations.values()):
            if on and slot.sub is None:
                slot.sub = self.session.declare_subscriber(slot.key, slot.on_sample)
            elif not on and slot.sub is not None:
                slot.sub.undeclare()
                slot.sub, slot.raw, slot.used = None, None, 0.0
        if not on:
            self.last_images.clear()

    def image_messages(self) -> list[tuple[str, dict]]:
        """The image slots that changed since the last call (encoded once for every page)."""
        out = []
        now = time.monotonic()
        max_age = self.cfg.image_max_age_ms / 1000.0
        for kind, slots, model in (("frame", self.frames, TactileFrame), ("variation", self.variations, VariationImage)):
            for sensor, slot in slots.items():
                channel = f"img:{sensor}:{kind}"
                raw = slot.raw
                if raw is None or now - raw[1] > max_age:
                    if slot.used >= 0:  # say it once, not at every tick
                        slot.used = -1.0
                        note = ("not available: no variation images (the haptics service publishes them on "
                                f"{keys.tactile_variation(self.robot, sensor)})" if kind == "variation"
                                else "no frames" if raw is None else "stale")
                        out.append((channel, image_message(sensor, kind, None, "", None, note=note)))
                    continue
                if raw[1] == slot.used:
                    continue
                slot.used = raw[1]
                try:
                    msg = decode(raw[0], model)
                    if kind == "frame":
                        data, mime, p = frame_jpeg(msg, self.cfg.jpeg_quality), "image/jpeg", None
                    else:
                        data, mime, p = variation_png(msg), "image/png", msg.p
                except (DecodeError, ValueError) as exc:
                    self.decode_error(slot.key, exc)
                    continue
                out.append((channel, image_message(sensor, kind, data, mime, round((now - raw[1]) * 1000, 1), p)))
        return out

    # ---- requests over Zenoh (the same keys and replies as every other client) ----------------
    def _query(self, key: str, msg: Message, model: type[Message], timeout_s: float, who: str):
        """Blocking: one Zenoh query, the first valid reply or the reason there is none."""
        try:
            replies = self.session.get(key, payload=msg.encode(), timeout=timeout_s)
            for r in replies:
                if r.ok is not None:
                    try:
                        return decode(r.ok.payload.to_bytes(), model), ""
                    except DecodeError as exc:
                        return None, f"undecodable reply from the {who}: {exc}"
                return None, "error reply: " + r.err.payload.to_string()[:200]
        except zenoh.ZError as exc:
            return None, f"request failed: {exc}"
        return None, f"no {who} answered within {timeout_s:g} s (is it running?)"

    async def _in_thread(self, fn: Callable, *args):
        """Run a blocking call on a daemon thread (a stopping console does not wait for a pending answer)."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()

        def settle(value) -> None:
            if not fut.done():
                fut.set_result(value)

        def run() -> None:
            try:
                value = fn(*args)
            except Exception as exc:  # handed to the page as the request's outcome
                value = (None, f"request failed: {exc}")
            try:
                loop.call_soon_threadsafe(settle, value)
            except RuntimeError:  # the loop has closed: the console is stopping
                pass

        threading.Thread(target=run, name="console-request", daemon=True).start()
        return await fut

    def _header(self) -> Header:
        return Header(seq=0, stamp_ns=self.clock.now_ns(), source=self.instance)

    async def _request(self, page: Page, op: str, cmd: Command) -> None:
        r, cfg = self.robot, self.cfg
        why = f"console: {page.peer}"[:200]
        if op == "estop":
            res, err = await self._in_thread(self._query, keys.estop(r), EStop(header=self._header(), engage=True,
                                             reason=why), RobotState, cfg.request_timeout_s, "commander")
            ok = res is not None and res.estop
            text = err or ("E-stop engaged" if ok else "the commander did not latch the E-stop")
        elif op == "estop_reset":
            res, err = await self._in_thread(self._query, keys.estop(r), EStop(header=self._header(), engage=False,
                                             reason=why), RobotState, cfg.request_timeout_s, "commander")
            ok = res is not None and not res.estop
            text = err or ("E-stop reset" if ok else "the commander kept the E-stop latched")
        elif op == "calibrate":
            res, err = await self._in_thread(self._query, keys.calibrate(r), CalibrationRequest(
                header=self._header(), reason=why), CalibrationStatus, cfg.calibrate_timeout_s, "haptics service")
            ok = res is not None and res.state == "calibrated"
            text = err or f"calibration {res.calibration_id}: {res.state} {res.message}".strip()
        else:  # autonomy
            action = "enable" if cmd.enable else "disable"
            res, err = await self._in_thread(self._query, keys.autonomy_enable(r), AutonomyEnable(
                header=self._header(), action=action), AutonomyState, cfg.request_timeout_s, "autonomy service")
            ok = res is not None and res.enabled == cmd.enable
            text = err or f"autonomy {'on' if res.enabled else 'off'} ({res.state})"
        self.log.info("%s from %s: %s", op, page.peer, text)
        page.push(f"result:{op}", {"type": "result", "op": op, "ok": ok, "text": text[:300]})

    async def _run(self, page: Page, op: str, cmd: Command) -> None:
        try:
            await self._request(page, op, cmd)
        finally:
            self.inflight.discard(op)

    async def on_command(self, page: Page, data: str) -> None:
        cfg = self.cfg
        now = self.clock.monotonic_ns()
        try:
            cmd = parse_command(data, cfg.max_message_bytes)
        except CommandError as exc:
            page.bad += 1
            self.stats["bad_commands"] += 1
            page.push("result:invalid", {"type": "result", "op": "invalid", "ok": False, "text": str(exc)})
            return
        # Engaging the E-stop is never rate-limited (it is the safe direction; one at a time anyway).
        if cmd.op != "estop" and not page.bucket.take(now):
            page.bad += 1
            self.stats["rate_limited"] += 1
            page.push(f"result:{cmd.op}", {"type": "result", "op": cmd.op, "ok": False,
                                           "text": "too many commands: slow down"})
            return
        self.stats["commands"] += 1
        page.bad = 0
        op = cmd.op
        if op == "estop_reset_arm":
            token = page.guard.arm(now)
            page.push("reset", {"type": "reset_armed", "token": token, "expires_s": cfg.reset_confirm_s})
            return
        if op == "estop_reset" and not page.guard.confirm(cmd.token or "", now):
            page.push("result:estop_reset", {"type": "result", "op": op, "ok": False,
                                             "text": "reset not confirmed in time: ask for it again"})
            return
        if op in self.inflight:
            page.push(f"result:{op}", {"type": "result", "op": op, "ok": False,
                                       "text": f"a {op} request is already waiting for its answer"})
            return
        self.inflight.add(op)
        asyncio.get_running_loop().create_task(self._run(page, op, cmd))

    # ---- web -------------------------------------------------------------------------------
    async def guard(self, request: web.Request, handler):
        ws = request.headers.get("Upgrade", "").lower() == "websocket"
        why = refusal(request.headers.get("Host"), request.headers.get("Origin"), ws, self.cfg)
        if why is not None:
            self.stats["refused"] += 1
            self.log.warning("refused %s %s from %s: %s", request.method, request.path, request.remote, why)
            return web.Response(status=403, text=why + "\n")
        resp = await handler(request)
        if not ws:
            resp.headers["Cache-Control"] = "no-store"
            resp.headers["X-Content-Type-Options"] = "nosniff"
            resp.headers["X-Frame-Options"] = "DENY"  # not embeddable: no clickjacking of the E-stop
            resp.headers["Content-Security-Policy"] = ("default-src 'self'; img-src 'self' data:; "
                                                       "connect-src 'self'; frame-ancestors 'none'")
        return resp

    async def index(self, _request: web.Request) -> web.Response:
        return web.Response(body=self.static["index.html"], content_type="text/html", charset="utf-8")

    async def static_file(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in self.static:
            raise web.HTTPNotFound()
        return web.Response(body=self.static[name], content_type=STATIC[name], charset="utf-8")

    def hello(self) -> dict:
        cfg = self.cfg
        return {"type": "hello", "robot": self.robot, "sensors": list(cfg.sensors), "instance": self.instance,
                "state_rate_hz": cfg.state_rate_hz, "image_rate_hz": cfg.image_rate_hz,
                "plot_window_s": cfg.plot_window_s, "reset_confirm_s": cfg.reset_confirm_s}

    async def websocket(self, request: web.Request) -> web.StreamResponse:
        cfg = self.cfg
        if len(self.pages) >= cfg.max_clients:
            self.stats["refused"] += 1
            return web.Response(status=503, text=f"{cfg.max_clients} consoles are open already\n")
        # the heartbeat frees the slot of a page that vanished without closing (pong awaited for 5 s: a busy
        # browser is slow to answer, and dropping it for that would only make it reconnect)
        # (timeout: the wait for a page's close handshake, so a stopping console is not held up by one)
        ws = web.WebSocketResponse(max_msg_size=cfg.max_message_bytes, heartbeat=10.0, timeout=2.0)
        await ws.prepare(request)
        page = Page(ws, str(request.remote), cfg, self.clock.monotonic_ns())
        self.pages.add(page)
        self.stats["pages_opened"] += 1
        self._watch_images(True)
        page.push("hello", self.hello())
        for channel, text in self.last_images.items():
            page.push(channel, text)
        self.log.info("page connected from %s (%d open)", page.peer, len(self.pages))
        sender = asyncio.get_running_loop().create_task(page.sender())
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    await self.on_command(page, msg.data)
                    if page.bad > MAX_BAD_COMMANDS:
                        await ws.close(code=1008, message=b"too many invalid or refused commands")
                        break
                elif msg.type == WSMsgType.BINARY:
                    await ws.close(code=1003, message=b"text messages only")
                    break
        finally:
            sender.cancel()
            self.pages.discard(page)
            if not self.pages:
                self._watch_images(False)
            self.log.info("page from %s closed (%d open)", page.peer, len(self.pages))
        return ws

    async def serve(self) -> None:
        cfg = self.cfg
        async def guard(request, handler):  # a plain function: what web.middleware can mark
            return await self.guard(request, handler)

        app = web.Application(middlewares=[web.middleware(guard)], client_max_size=cfg.max_message_bytes)
        app.router.add_get("/", self.index)
        app.router.add_get("/static/{name}", self.static_file)
        app.router.add_get("/ws", self.websocket)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        await web.SockSite(runner, self.sock).start()
        self.ready.set()
        state_dt, image_dt = 1.0 / cfg.state_rate_hz, 1.0 / cfg.image_rate_hz
        next_state = next_image = time.monotonic()
        try:
            while not self.stopping():
                await asyncio.sleep(max(0.0, min(next_state, next_image) - time.monotonic()))
                now = time.monotonic()
                if now >= next_state:
                    # behind schedule (a busy machine): start again from now, no burst to catch up
                    next_state = next_state + state_dt if next_state + state_dt > now else now + state_dt
                    t0 = time.perf_counter()
                    self.ingest()
                    snap = self.view.snapshot(self.clock.monotonic_ns())
                    snap["busy"] = sorted(self.inflight)
                    text = json.dumps(snap)
                    self.lat.add((time.perf_counter() - t0) * 1000.0)
                    for page in self.pages:
                        page.push("state", text)
                    self.stats["state_pushes"] += bool(self.pages)
                if now >= next_image:
                    next_image = next_image + image_dt if next_image + image_dt > now else now + image_dt
                    if self.pages:
                        for channel, body in self.image_messages():
                            text = self.last_images[channel] = json.dumps(body)
                            for page in self.pages:
                                page.push(channel, text)
                        self.stats["image_pushes"] += 1
        finally:
            for page in list(self.pages):
                await page.ws.close(code=1001, message=b"console stopping")
            await runner.cleanup()

    def loop(self) -> None:
        asyncio.run(self.serve())

    def teardown(self) -> None:
        self._watch_images(False)
        self.sock.close()


def main(argv: list[str] | None = None) -> int:
    if web is None:
        import sys

        print("t2h console needs aiohttp: pip install 't2h[console]'", file=sys.stderr)
        return 2
    return run_service("t2h console", "The operator's console: a web page (live tactile images, f/p plot, robot, "
                       "autonomy, services) with calibrate, autonomy and E-stop controls.", ConsoleSettings,
                       ConsoleService, "console", argv)
