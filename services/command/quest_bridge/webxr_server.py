"""The WebXR page's transport: HTTPS and a WebSocket (aiohttp), on a thread and event loop of its own.

The bridge service owns one :class:`WebXRServer` beside its ROS-TCP server, and both feed the same
core: a page is one more client (its connection id comes from the same counter as the apps'). Like
:mod:`.rostcp` this module has no Zenoh: the service loop drains :meth:`WebXRServer.events` and
calls :meth:`WebXRServer.send`; the socket work stays on this module's thread.

Served: ``GET /`` (the page), ``GET /static/<file>`` (its script and style, read from the package at
start: nothing is fetched from the internet, no URL reaches the file system), ``GET /ws`` (the
WebSocket). Every request passes, in order:

1. the peer's address (``admit``: the bridge's :class:`~.access.AccessPolicy`, the same loopback /
   ``allow`` / pairing rules as the ROS-TCP port; an unknown address gets a 403 that says how to pair
   it, and becomes a pending pairing request);
2. the Host header (IP literals, ``localhost``, ``allowed_hosts``) and, for the WebSocket, the Origin
   (the page's own ``https://<Host>`` only): :func:`~.webxr.refusal`.

Bounds: ``max_pages`` sockets (at the limit, a newcomer takes the place of a page that sends no
controller frames, never of the controller or of a streaming page; else 503), messages of at most
``max_message_bytes`` (aiohttp closes the socket with 1009 beyond it; the page may see 1006 when the
rest of the message was still in flight), text only, a token bucket of
``max_frames_per_s`` / ``frame_burst`` per page (frames over it are dropped and counted), 20 bad
messages in a row close the socket (1008), at most 256 messages queued towards a page (a page that
does not read is closed), at most 4096 frames waiting for the service loop (more are dropped).
"""
from __future__ import annotations

import asyncio
import collections
import json
import logging
import socket
import ssl
import threading
import time
from dataclasses import dataclass
from typing import Callable

from aiohttp import WSMsgType, web

from t2h.services.runtime.stats import Counters

from .access import SlotView, pick_eviction
from .webxr import PageError, PageFrame, TokenBucket, parse_message, refusal

#: consecutive bad or over-rate messages that close a page's socket
MAX_BAD = 20
#: messages queued towards one page before it counts as not reading
MAX_QUEUED = 256
#: frames waiting for the service loop, over every page
MAX_PENDING_FRAMES = 4096
#: a page whose newest frame is this recent streams: it keeps its slot [ns]
STREAMING_WINDOW_NS = 1_000_000_000

_log = logging.getLogger("t2h.quest-bridge.webxr")


@dataclass(frozen=True, slots=True)
class PageOpened:
    conn: int
    peer: str
    stamp_ns: int


@dataclass(frozen=True, slots=True)
class PageClosed:
    conn: int
    peer: str
    reason: str


@dataclass(frozen=True, slots=True)
class PageData:
    """A valid frame; ``stamp_ns`` = arrival (server clock), ``recv_mono`` = arrival (time.monotonic)."""

    conn: int
    frame: PageFrame
    stamp_ns: int
    recv_mono: float


PageEvent = PageOpened | PageClosed | PageData


class _Page:
    __slots__ = ("conn", "ws", "peer", "bucket", "queue", "bad", "connected_ns", "last_frame_ns", "sender",
                 "close_reason")

    def __init__(self, conn: int, ws: web.WebSocketResponse, peer: str, bucket: TokenBucket, now_ns: int):
        self.conn, self.ws, self.peer, self.bucket = conn, ws, peer, bucket
        self.queue: asyncio.Queue[str | None] = asyncio.Queue(MAX_QUEUED)
        self.bad = 0
        self.connected_ns = now_ns
        self.last_frame_ns: int | None = None
        self.sender: asyncio.Task | None = None
        self.close_reason = ""  # why the bridge closes it, when it does


class WebXRServer:
    """The page's HTTPS server. ``start()`` binds (errors raise OSError there) and starts the thread."""

    def __init__(self, cfg, host: str, ssl_context: ssl.SSLContext, static: dict[str, tuple[bytes, str]], *,
                 admit: Callable[[str], str | None], next_id: Callable[[], int], fingerprint: str,
                 notify: Callable[[], None] | None = None, now_ns: Callable[[], int] = time.time_ns,
                 logger: logging.Logger | None = None):
        """``cfg``: the ``[quest_bridge.webxr]`` settings; ``static``: file name -> (bytes, content type)
        (``index.html`` is ``/``); ``admit(address)``: None if that peer may connect, else why not."""
        self.cfg = cfg
        self.host = host
        self._ssl = ssl_context
        self._static = static
        self._admit = admit
        self._next_id = next_id
        self.fingerprint = fingerprint
        self._notify = notify or (lambda: None)
        self._now_ns = now_ns
        self.log = logger or _log
        self.counters = Counters("pages", "refused_address", "refused_host", "refused_origin", "refused_full",
                                 "evicted", "frames_in", "bad_messages", "rate_limited", "dropped_in", "messages_out",
                                 "send_overflow", "closed_bad", "binary", "too_big", "ws_errors")
        self._events: collections.deque[PageEvent] = collections.deque()
        self._pages: dict[int, _Page] = {}
        self._lock = threading.Lock()
        self._protected: frozenset[int] = frozenset()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stopping: asyncio.Event | None = None
        self._sock: socket.socket | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._last_warn = 0.0
        self.port = cfg.port

    # ---- public API (any thread) ------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def url(self, host: str | None = None) -> str:
        h = host or ("127.0.0.1" if self.host in ("0.0.0.0", "") else "::1" if self.host == "::" else self.host)
        return f"https://{'[' + h + ']' if ':' in h else h}:{self.port}/"

    def start(self) -> "WebXRServer":
        host, port = self.host, self.cfg.port
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            self._sock = socket.create_server((host, port), family=family, backlog=16)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot serve the WebXR page on {host}:{port}: {exc.strerror or exc} "
                                     "(another quest-bridge running? quest_bridge.webxr.port)") from None
        self.port = self._sock.getsockname()[1]
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name="quest-bridge-webxr", daemon=True)
        self._thread.start()
        if not self._ready.wait(10.0) or self._error is not None:
            self.stop()
            raise RuntimeError(f"the WebXR page's server did not start: {self._error}")
        self.log.info("WebXR page on %s (HTTPS; certificate SHA-256 %s)", self.url(self.host or None), self.fingerprint)
        return self

    def stop(self, flush_timeout_s: float = 0.5) -> None:
        """Send what is queued (at most ``flush_timeout_s``), close every page (1001) and the server."""
        if self._thread is None:
            return
        self._flush_s = flush_timeout_s
        try:
            self._loop.call_soon_threadsafe(self._begin_stop)
        except RuntimeError:  # the loop has ended already
            pass
        self._thread.join(5.0)
        self._thread = None
        if self._sock is not None:
            self._sock.close()

    def events(self) -> list[PageEvent]:
        out = []
        while True:
            try:
                out.append(self._events.popleft())
            except IndexError:
                return out

    def send(self, conn: int, obj: dict) -> bool:
        """Queue one JSON message for a page; False if the server is not running."""
        if not self.running:
            return False
        text = json.dumps(obj, separators=(",", ":"))
        try:
            self._loop.call_soon_threadsafe(self._enqueue, conn, text)
        except RuntimeError:
            return False
        return True

    def close_connection(self, conn: int, reason: str) -> bool:
        if not self.running:
            return False
        try:
            self._loop.call_soon_threadsafe(self._close_soon, conn, 1008, reason)
        except RuntimeError:
            return False
        return True

    def protect(self, conns) -> None:
        """Pages that keep their slot whatever they send (the controller)."""
        self._protected = frozenset(conns)

    def connections(self) -> list[tuple[int, str]]:
        with self._lock:
            return [(p.conn, p.peer) for p in self._pages.values()]

    # ---- the loop's side ----------------------------------------------------------------------
    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._serve())
        except BaseException as exc:  # reported by start() or seen as a stopped server
            self._error = exc
            self.log.exception("WebXR server failed")
        finally:
            self._ready.set()
            self._loop.close()

    def _begin_stop(self) -> None:
        if self._stopping is not None:
            self._stopping.set()

    async def _serve(self) -> None:
        self._stopping = asyncio.Event()

        async def guard(request, handler):  # a plain coroutine function: what web.middleware marks
            return await self._guard(request, handler)

        app = web.Application(middlewares=[web.middleware(guard)], client_max_size=4096)
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static_file)
        app.router.add_get("/ws", self._websocket)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        await web.SockSite(runner, self._sock, ssl_context=self._ssl, shutdown_timeout=1.0).start()
        self._ready.set()
        try:
            await self._stopping.wait()
        finally:
            pages = list(self._pages.values())
            for p in pages:  # what the service queued last (the vibration's stop) goes out first
                try:
                    p.queue.put_nowait(None)
                except asyncio.QueueFull:
                    pass
            senders = [p.sender for p in pages if p.sender is not None]
            if senders:
                await asyncio.wait(senders, timeout=getattr(self, "_flush_s", 0.5))
            for p in pages:
                await p.ws.close(code=1001, message=b"bridge stopping")
            await runner.cleanup()

    def _warn(self, msg: str, *args) -> None:
        now = time.monotonic()
        if now - self._last_warn >= 0.2:  # a flood of refusals must not flood the log
            self._last_warn = now
            self.log.warning(msg, *args)

    def _enqueue(self, conn: int, text: str) -> None:
        p = self._pages.get(conn)
        if p is None or p.ws.closed:
            return
        try:
            p.queue.put_nowait(text)
        except asyncio.QueueFull:
            self.counters.inc("send_overflow")
            self._close_soon(conn, 1008, "the page does not read what the bridge sends")

    def _close_soon(self, conn: int, code: int, reason: str) -> None:
        p = self._pages.get(conn)
        if p is not None and not p.ws.closed:
            p.close_reason = p.close_reason or reason
            asyncio.get_running_loop().create_task(p.ws.close(code=code, message=reason.encode()[:120]))

    async def _guard(self, request: web.Request, handler):
        remote = request.remote or ""
        why = self._admit(remote)
        if why is not None:
            self.counters.inc("refused_address")
            self._warn("WebXR page refused for %s: %s", remote, why)
            return web.Response(status=403, text=f"T2H: {why}, then reload this page.\n\n"
                                f"(The bridge's certificate: SHA-256 {self.fingerprint})\n")
        ws = request.headers.get("Upgrade", "").lower() == "websocket"
        why = refusal(request.headers.get("Host"), request.headers.get("Origin"), ws, self.cfg.allowed_hosts)
        if why is not None:
            self.counters.inc("refused_origin" if why.startswith("origin") else "refused_host")
            self._warn("WebXR %s %s refused for %s: %s", request.method, request.path, remote, why)
            return web.Response(status=403, text=f"T2H: {why}\n")
        resp = await handler(request)
        if not ws:
            h = resp.headers
            h["Cache-Control"] = "no-store"
            h["X-Content-Type-Options"] = "nosniff"
            h["X-Frame-Options"] = "DENY"
            h["Referrer-Policy"] = "no-referrer"
            h["Permissions-Policy"] = "xr-spatial-tracking=(self)"
            h["Content-Security-Policy"] = ("default-src 'self'; connect-src 'self'; img-src 'self' data:; "
                                            "frame-ancestors 'none'; base-uri 'none'; form-action 'none'")
        return resp

    async def _index(self, _request: web.Request) -> web.Response:
        body, ctype = self._static["index.html"]
        return web.Response(body=body, content_type=ctype, charset="utf-8")

    async def _static_file(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in self._static or name == "index.html":
            raise web.HTTPNotFound()
        body, ctype = self._static[name]
        return web.Response(body=body, content_type=ctype, charset="utf-8")

    def _make_room(self, now_ns: int) -> bool:
        """At ``max_pages``: close the page least like a working controller; False if none may go."""
        if len(self._pages) < self.cfg.max_pages:
            return True
        views = [SlotView(p.conn, p.connected_ns, True, p.last_frame_ns, p.conn in self._protected)
                 for p in self._pages.values()]
        victim = pick_eviction(views, now_ns, STREAMING_WINDOW_NS)
        if victim is None:
            return False
        self.counters.inc("evicted")
        self.log.info("WebXR page %d gives its place to a newcomer (it sends no controller frames)", victim)
        self._close_soon(victim, 1008, "another page took this place (this one sent no controller frames)")
        return True  # its handler cleans up once the close is done

    async def _sender(self, p: _Page) -> None:
        try:
            while True:
                text = await p.queue.get()
                if text is None:
                    return
                await p.ws.send_str(text)
                self.counters.inc("messages_out")
        except (ConnectionError, RuntimeError):  # the page went away mid-send: its handler cleans up
            pass

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        cfg = self.cfg
        now = time.monotonic_ns()
        if not self._make_room(now):
            self.counters.inc("refused_full")
            self._warn("WebXR page from %s refused: %d pages stream already (max_pages)", request.remote, len(self._pages))
            return web.Response(status=503, text=f"T2H: {cfg.max_pages} controller pages are open and streaming\n")
        # heartbeat: frees the place of a page that vanished without closing (pong awaited 5 s)
        ws = web.WebSocketResponse(max_msg_size=cfg.max_message_bytes, heartbeat=10.0, timeout=2.0, compress=False)
        await ws.prepare(request)
        conn = self._next_id()
        peer = request.remote or "?"
        transport = request.transport
        if transport is not None and (pn := transport.get_extra_info("peername")):
            peer = f"[{pn[0]}]:{pn[1]}" if ":" in pn[0] else f"{pn[0]}:{pn[1]}"
        p = _Page(conn, ws, peer, TokenBucket(cfg.max_frames_per_s, cfg.frame_burst, now), now)
        with self._lock:
            self._pages[conn] = p
        self.counters.inc("pages")
        self.log.info("WebXR page connected from %s (connection %d)", peer, conn)
        self._events.append(PageOpened(conn, peer, self._now_ns()))
        self._notify()
        p.sender = asyncio.get_running_loop().create_task(self._sender(p))
        reason = "closed by the page"
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    if not self._on_text(p, msg.data):
                        reason = "too many bad or over-rate messages"
                        self.counters.inc("closed_bad")
                        await ws.close(code=1008, message=b"too many bad or over-rate messages")
                        break
                elif msg.type == WSMsgType.BINARY:
                    self.counters.inc("binary")
                    reason = "sent a binary message"
                    await ws.close(code=1003, message=b"text messages only")
                    break
                elif msg.type == WSMsgType.ERROR:  # aiohttp has closed it (1009: over max_message_bytes)
                    code = getattr(msg.data, "code", None)
                    self.counters.inc("too_big" if code == 1009 else "ws_errors")
                    reason = f"closed by the bridge (code {code}): {msg.data}"
                    break
            if p.close_reason:
                reason = p.close_reason
            elif ws.close_code not in (None, 1000, 1001) and reason == "closed by the page":
                reason = f"closed (code {ws.close_code})"
        finally:
            p.sender.cancel()
            with self._lock:
                self._pages.pop(conn, None)
            self.log.info("WebXR page %d from %s gone: %s", conn, peer, reason)
            self._events.append(PageClosed(conn, peer, reason))
            self._notify()
        return ws

    def _on_text(self, p: _Page, data: str) -> bool:
        """One message from a page; False when the page should be closed."""
        now = time.monotonic_ns()
        if not p.bucket.take(now):  # dropped unread: a flood costs no parsing
            self.counters.inc("rate_limited")
            return True
        try:
            frame = parse_message(data, self.cfg.max_message_bytes)
        except PageError as exc:
            self.counters.inc("bad_messages")
            p.bad += 1
            self._warn("WebXR page %d: message dropped: %s", p.conn, exc)
            return p.bad <= MAX_BAD
        p.bad = 0
        p.last_frame_ns = now
        self.counters.inc("frames_in")
        if len(self._events) >= MAX_PENDING_FRAMES:  # the service loop is behind: a controller frame is state
            self.counters.inc("dropped_in")
            return True
        self._events.append(PageData(p.conn, frame, self._now_ns(), time.monotonic()))
        self._notify()
        return True
