"""A server speaking Unity's ROS-TCP-Endpoint protocol v0.7.0 (ROS1 mode), with no ROS behind it.

The Quest apps (the stock Quest2ROS app and the paper's Unity app) are built on Unity's
ROS-TCP-Connector: they connect to the PC (default port 10000) and keep one TCP connection for
both directions. Every frame is ``uint32 LE length | destination (UTF-8) | uint32 LE length |
payload``. A destination starting with ``__`` is a system command whose payload is UTF-8 JSON; any
other destination is a topic and the payload its ROS1-serialised message; an empty destination
with an empty payload is a keepalive.

What this server does, per connection:

- sends ``__handshake {"version": "v0.7.0", "metadata": "{\\"protocol\\": \\"ROS1\\"}"}`` first;
- keeps the app's registrations (``__publish``, ``__subscribe``, ``__ros_service``,
  ``__unity_service`` and their ``__remove_*``), answers ``__topic_list``, ignores keepalives,
  unknown commands and ``__handshake``; a ``__request``/``__response`` (ROS services, which we do
  not serve) makes it skip the frame that carries the service payload;
- decodes data frames on the topics the app registered with ``__publish`` (types from
  :mod:`.ros1`, size-checked) and hands them over as :class:`Data` events;
- sends frames to the app (``send``) through a bounded per-connection buffer.

Hostile or broken peers: a length prefix over its bound (checked before a single byte of the body
is buffered), a destination that is not UTF-8, malformed JSON in a command, a payload of the wrong
size for its registered type, too many registrations, a peer that stalls mid-frame for
``frame_timeout_s`` or stays silent for ``idle_timeout_s`` (the app sends keepalives when idle),
or one that does not read what we send: that connection is closed and logged (rate-limited), the
server keeps serving the others and accepting new connections.

Who gets in: an ``admit`` callback (the bridge's :class:`~.access.AccessPolicy`) decides by the
peer's address before anything else; a refused peer gets the handshake and an ``__error`` saying
why (shown in the app's log), then the connection is closed and holds no slot. At the connection
limit, a newcomer is admitted by closing the connection that looks least like a working app
(:func:`~.access.pick_eviction`: never one that streams data on a topic it registered, nor the
controller, which the bridge marks with :meth:`RosTcpServer.protect`), so sockets that only send
keepalives cannot lock the headset out. Memory is bounded: at most
``max_connections`` connections, each buffering at most one frame in and
``max_send_buffer_bytes`` out; when the consumer does not drain the events the server stops
reading sockets (TCP flow control pushes back on the apps) instead of growing a queue.

One I/O thread (``selectors``, non-blocking sockets) does all socket work; other threads only
call :meth:`RosTcpServer.send` and :meth:`RosTcpServer.events`. There is no Zenoh here: the
bridge service wires the events to Zenoh in its own loop. All timeouts are wall-clock seconds
(the service converts from its clock).
"""
from __future__ import annotations

import collections
import json
import logging
import selectors
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Union

from t2h.services.runtime.stats import Counters

from . import ros1
from .access import SlotView, pick_eviction

PROTOCOL_VERSION = "v0.7.0"
#: A keepalive: empty destination, empty payload.
KEEPALIVE = b"\x00" * 8

#: An I/O pass (everything but the wait in select) longer than this counts as slow [s].
SLOW_CYCLE_S = 0.05

_U32 = struct.Struct("<I")
_log = logging.getLogger("t2h.quest-bridge.rostcp")

#: Registration commands -> the table they fill.
_REGISTER = {"__publish": "publish", "__subscribe": "subscribe", "__ros_service": "ros_service",
             "__unity_service": "unity_service"}
_REMOVE = {"__remove_publisher": "publish", "__remove_subscriber": "subscribe",
           "__remove_ros_service": "ros_service", "__remove_unity_service": "unity_service"}


class ProtocolError(Exception):
    """The peer broke the protocol; the message says how. The connection is closed."""


# --------------------------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------------------------


def encode_frame(destination: str, payload: bytes) -> bytes:
    """One frame: ``u32 len | destination | u32 len | payload``."""
    dest = destination.encode("utf-8")
    return _U32.pack(len(dest)) + dest + _U32.pack(len(payload)) + bytes(payload)


def encode_command(name: str, body: dict) -> bytes:
    """A system command frame (``name`` starts with ``__``; the payload is JSON)."""
    return encode_frame(name, json.dumps(body).encode("utf-8"))


def handshake_frame(protocol: str = "ROS1", version: str = PROTOCOL_VERSION) -> bytes:
    """The first frame the server sends; ``metadata`` is a JSON string inside the JSON."""
    return encode_command("__handshake", {"version": version, "metadata": json.dumps({"protocol": protocol})})


class FrameParser:
    """Incremental frame parser; both length prefixes are checked as soon as their 4 bytes arrive."""

    def __init__(self, max_destination_bytes: int, max_payload_bytes: int):
        self.max_destination_bytes = max_destination_bytes
        self.max_payload_bytes = max_payload_bytes
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes buffered of a frame that is not complete yet."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[tuple[str, bytes]]:
        """Add received bytes; return the frames they complete. Raises :class:`ProtocolError`."""
        buf = self._buf
        buf += data
        out: list[tuple[str, bytes]] = []
        pos, n = 0, len(buf)
        try:
            while n - pos >= 4:
                (dlen,) = _U32.unpack_from(buf, pos)
                if dlen > self.max_destination_bytes:
                    raise ProtocolError(f"destination length {dlen} exceeds {self.max_destination_bytes} bytes")
                if n - pos < 8 + dlen:
                    break
                (plen,) = _U32.unpack_from(buf, pos + 4 + dlen)
                if plen > self.max_payload_bytes:
                    raise ProtocolError(f"payload length {plen} exceeds {self.max_payload_bytes} bytes")
                end = pos + 8 + dlen + plen
                if end > n:
                    break
                try:
                    dest = bytes(buf[pos + 4:pos + 4 + dlen]).decode("utf-8")
                except UnicodeDecodeError:
                    raise ProtocolError("destination is not valid UTF-8") from None
                out.append((dest, bytes(buf[pos + 8 + dlen:end])))
                pos = end
        finally:
            del buf[:pos]  # compact once per feed: a burst of tiny frames stays linear
        return out


# --------------------------------------------------------------------------------------------
# Events handed to the consumer
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Connected:
    conn: int
    peer: str
    stamp_ns: int


@dataclass(frozen=True, slots=True)
class Disconnected:
    conn: int
    peer: str
    reason: str
    error: bool  # True: closed by us because the peer broke the protocol or stalled


@dataclass(frozen=True, slots=True)
class Registered:
    conn: int
    kind: str  # "publish" | "subscribe" | "ros_service" | "unity_service"
    topic: str  # exactly as the app sent it
    message_name: str


@dataclass(frozen=True, slots=True)
class Unregistered:
    conn: int
    kind: str
    topic: str


@dataclass(frozen=True, slots=True)
class Data:
    """A decoded message the app published; ``stamp_ns`` = arrival time (server clock)."""

    conn: int
    topic: str
    message_name: str
    msg: Any
    stamp_ns: int
    recv_mono: float


Event = Union[Connected, Disconnected, Registered, Unregistered, Data]


@dataclass(frozen=True)
class ConnectionInfo:
    conn: int
    peer: str
    publishes: dict[str, str]
    subscribes: dict[str, str]


@dataclass(frozen=True)
class ServerConfig:
    host: str = "0.0.0.0"
    port: int = 10000  # 0 = any free port (see RosTcpServer.port)
    protocol: str = "ROS1"
    max_connections: int = 8
    max_destination_bytes: int = 1024
    max_payload_bytes: int = 64 * 1024
    max_registrations: int = 64  # per connection, all kinds together
    frame_timeout_s: float = 2.0  # a frame started must be complete within this [s]
    idle_timeout_s: float = 30.0  # nothing received for this long closes the connection [s]; 0 = never
    max_send_buffer_bytes: int = 256 * 1024  # per connection; over it the peer is not reading: close
    max_pending_events: int = 4096  # stop reading sockets while this many events wait for the consumer
    streaming_window_s: float = 1.0  # a data frame within this counts as streaming: its slot is safe [s]
    advertised: tuple[tuple[str, str], ...] = ()  # (topic, type) this side publishes, for __topic_list


class _RateLimitedLog:
    """At most ``per_s`` records a second; says how many were suppressed."""

    def __init__(self, logger: logging.Logger, per_s: float = 5.0):
        self.logger = logger
        self.per_s = per_s
        self._window = 0.0
        self._count = 0
        self._suppressed = 0

    def warning(self, msg: str, *args) -> None:
        now = time.monotonic()
        if now - self._window >= 1.0:
            if self._suppressed:
                self.logger.warning("(%d similar messages suppressed)", self._suppressed)
            self._window, self._count, self._suppressed = now, 0, 0
        if self._count < self.per_s:
            self._count += 1
            self.logger.warning(msg, *args)
        else:
            self._suppressed += 1


class _Conn:
    __slots__ = ("id", "sock", "peer", "parser", "outbuf", "mask", "last_rx", "frame_started", "tables",
                 "skip_next", "warned", "connected_mono", "frames", "last_data")

    def __init__(self, cid: int, sock: socket.socket, peer: str, parser: FrameParser, now: float):
        self.id = cid
        self.sock = sock
        self.peer = peer
        self.parser = parser
        self.outbuf = bytearray()
        self.mask = 0
        self.last_rx = now
        self.connected_mono = now
        self.frame_started: float | None = None
        self.tables: dict[str, dict[str, str]] = {k: {} for k in _REGISTER.values()}
        self.skip_next = False
        self.warned: set[str] = set()
        self.frames = 0  # complete frames received
        self.last_data: float | None = None  # newest data frame on a registered topic (time.monotonic())

    def registrations(self) -> int:
        return sum(len(t) for t in self.tables.values())


class RosTcpServer:
    """The ROS-TCP-Endpoint side of the Quest apps. ``start()`` binds and starts the I/O thread."""

    def __init__(self, cfg: ServerConfig, notify: Callable[[], None] | None = None,
                 now_ns: Callable[[], int] = time.time_ns,
                 decoder: Callable[[str], Any] = ros1.lookup, logger: logging.Logger | None = None,
                 admit: Callable[[str], str | None] | None = None):
        """``admit(host)``: None if a peer at that address may connect, else why not (default: all)."""
        self.cfg = cfg
        self._admit = admit or (lambda host: None)
        self._protected: frozenset[int] = frozenset()
        self.worst_cycle_s = 0.0  # the I/O thread's longest pass (select excluded) [wall s]
        self.slow_cycles = 0  # passes longer than SLOW_CYCLE_S
        self.log = logger or _log
        self._warn = _RateLimitedLog(self.log)
        self._notify = notify or (lambda: None)
        self._now_ns = now_ns
        self._decoder = decoder
        self.counters = Counters(
            "connections", "refused", "refused_address", "evicted", "disconnects", "protocol_errors", "stalled", "idle_closed", "frames_in",
            "bytes_in", "frames_out", "bytes_out", "keepalives", "commands", "unknown_commands",
            "unregistered_topic", "unknown_type", "send_overflow", "dropped_out", "service_frames_skipped")
        self._events: collections.deque[Event] = collections.deque()
        self._outq: collections.deque[tuple[int, bytes]] = collections.deque()
        self._conns: dict[int, _Conn] = {}
        self._lock = threading.Lock()  # guards _conns and the tables for snapshots from other threads
        self._next_id = 1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sel: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._paused = False
        self._port = cfg.port
        timeouts = [t for t in (cfg.frame_timeout_s, cfg.idle_timeout_s) if t > 0]
        self._tick_s = min([0.05] + [t / 4 for t in timeouts])

    # ---- public API (any thread) ------------------------------------------------------------
    @property
    def port(self) -> int:
        """The port actually bound (useful with ``port=0``)."""
        return self._port

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> "RosTcpServer":
        host, port = self.cfg.host, self.cfg.port
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            listener = socket.create_server((host, port), family=family, backlog=16)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot listen on {host}:{port}: {exc.strerror or exc} "
                                     "(is another quest-bridge or ROS-TCP-Endpoint running?)") from None
        listener.setblocking(False)
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(listener, selectors.EVENT_READ, "listener")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._run, name="quest-bridge-rostcp", daemon=True)
        self._thread.start()
        self.log.info("ROS-TCP-Endpoint %s (%s) listening on %s:%d", PROTOCOL_VERSION, self.cfg.protocol, host,
                      self._port)
        return self

    def stop(self, flush_timeout_s: float = 0.5) -> None:
        """Flush what is queued (best effort, ``flush_timeout_s`` per connection), close everything."""
        if self._thread is None:
            return
        self._flush_timeout_s = flush_timeout_s
        self._stop.set()
        self._wakeup()
        self._thread.join(5.0)
        self._thread = None

    def events(self) -> list[Event]:
        """Every event since the last call, in order."""
        out = []
        while True:
            try:
                out.append(self._events.popleft())
            except IndexError:
                return out

    def send(self, conn: int, topic: str, payload: bytes) -> bool:
        """Queue a data frame for one connection; False if the server is not running or overloaded."""
        return self._enqueue(conn, encode_frame(topic, payload))

    def send_command(self, conn: int, name: str, body: dict) -> bool:
        return self._enqueue(conn, encode_command(name, body))

    def close_connection(self, conn: int, reason: str) -> bool:
        """Close one connection from any thread (e.g. its address was unpaired)."""
        return self._enqueue(conn, reason)

    def protect(self, conns) -> None:
        """Connections that must keep their slot whatever they send (the controller)."""
        self._protected = frozenset(conns)

    def connections(self) -> list[ConnectionInfo]:
        with self._lock:
            return [ConnectionInfo(c.id, c.peer, dict(c.tables["publish"]), dict(c.tables["subscribe"]))
                    for c in self._conns.values()]

    def buffered_bytes(self) -> int:
        """Bytes currently buffered in and out over every connection (the memory bound, observable)."""
        with self._lock:
            return sum(c.parser.pending + len(c.outbuf) for c in self._conns.values())

    # ---- internals (I/O thread) -------------------------------------------------------------
    def _enqueue(self, conn: int, frame: bytes | str) -> bool:  # a str: close with that reason
        if not self.running or self._stop.is_set():
            return False
        if len(self._outq) >= self.cfg.max_pending_events:
            self.counters.inc("dropped_out")
            return False
        self._outq.append((conn, frame))
        self._wakeup()
        return True

    def _wakeup(self) -> None:
        w = self._wake_w
        if w is not None:
            try:
                w.send(b"\x00")
            except (BlockingIOError, OSError):
                pass  # already awake (buffer full) or shutting down

    def _push(self, ev: Event) -> None:
        self._events.append(ev)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._update_pause()
                events = self._sel.select(self._tick_s)
                t0 = time.monotonic()
                for key, mask in events:
                    if key.data == "listener":
                        self._accept()
                    elif key.data == "wake":
                        try:
                            while self._wake_r.recv(4096):
                                pass
                        except (BlockingIOError, InterruptedError):
                            pass
                    else:
                        c: _Conn = key.data
                        if c.id not in self._conns:
                            continue
                        if mask & selectors.EVENT_READ:
                            self._on_readable(c)
                        if mask & selectors.EVENT_WRITE and c.id in self._conns:
                            self._on_writable(c)
                self._drain_outgoing()
                self._check_timeouts()
                took = time.monotonic() - t0
                if took > self.worst_cycle_s:
                    self.worst_cycle_s = took
                if took > SLOW_CYCLE_S:
                    self.slow_cycles += 1
        except Exception:  # the I/O thread must never die silently
            self.log.exception("ROS-TCP server I/O thread failed")
        finally:
            self._shutdown()

    def _update_pause(self) -> None:
        paused = len(self._events) >= self.cfg.max_pending_events
        if paused == self._paused:
            return
        self._paused = paused
        now = time.monotonic()
        if paused:
            self.log.warning("consumer is behind (%d events pending): not reading sockets for now", len(self._events))
        for c in list(self._conns.values()):
            if not paused:  # time spent paused is ours, not the peer's
                c.last_rx = now
                if c.frame_started is not None:
                    c.frame_started = now
            self._set_interest(c)

    def _set_interest(self, c: _Conn) -> None:
        mask = 0 if self._paused else selectors.EVENT_READ
        if c.outbuf:
            mask |= selectors.EVENT_WRITE
        if mask == c.mask:
            return
        if c.mask == 0:
            self._sel.register(c.sock, mask, c)
        elif mask == 0:
            self._sel.unregister(c.sock)
        else:
            self._sel.modify(c.sock, mask, c)
        c.mask = mask

    def _accept(self) -> None:
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. out of file descriptors: keep serving the others
                self._warn.warning("accept failed: %s", exc)
                return
            host = addr[0]
            peer = f"[{host}]:{addr[1]}" if ":" in host else f"{host}:{addr[1]}"
            why = self._admit(host)
            if why is not None:
                self.counters.inc("refused_address")
                self._warn.warning("refused %s: %s", peer, why)
                self._refuse(sock, why)
                continue
            if len(self._conns) >= self.cfg.max_connections and not self._evict_for(peer):
                self.counters.inc("refused")
                self._warn.warning("refused %s: already %d connections (max_connections)", peer, len(self._conns))
                sock.close()
                continue
            sock.setblocking(False)
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # 8-byte haptic frames must not wait
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)  # detect a headset gone off Wi-Fi
            except OSError:
                pass
            cid = self._next_id
            self._next_id += 1
            c = _Conn(cid, sock, peer, FrameParser(self.cfg.max_destination_bytes, self.cfg.max_payload_bytes),
                      time.monotonic())
            with self._lock:
                self._conns[cid] = c
            self.counters.inc("connections")
            self.log.info("app connected from %s (connection %d)", peer, cid)
            self._push(Connected(cid, peer, self._now_ns()))
            self._queue_frame(c, handshake_frame(self.cfg.protocol))  # the handshake goes first
            self._notify()

    def _refuse(self, sock: socket.socket, why: str) -> None:
        """Tell a refused app why (its log shows ``__error``), without waiting for it, then close."""
        try:
            sock.setblocking(False)
            sock.send(handshake_frame(self.cfg.protocol) + encode_command("__error", {"text": f"T2H: {why}"}))
        except OSError:
            pass
        try:
            sock.close()
        except OSError:
            pass

    def _evict_for(self, newcomer: str) -> bool:
        """At the connection limit: close the connection that looks least like a working app
        (:func:`~.access.pick_eviction`) to admit ``newcomer``. False if every slot is an app that
        streams, or the controller."""
        now = time.monotonic()
        window_ns = int(self.cfg.streaming_window_s * 1e9)
        views = [SlotView(c.id, int(c.connected_mono * 1e9), bool(c.tables["publish"]),
                          None if c.last_data is None else int(c.last_data * 1e9), c.id in self._protected)
                 for c in self._conns.values()]
        victim = pick_eviction(views, int(now * 1e9), window_ns)
        if victim is None:
            return False
        c = self._conns[victim]
        what = "registered nothing" if not c.tables["publish"] else "sent no data lately"
        self.counters.inc("evicted")
        self._close(c, f"{what}; evicted to admit {newcomer} (max_connections)", error=True)
        return True

    def _on_readable(self, c: _Conn) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._close(c, f"read failed: {exc}", error=False)
            return
        if not data:
            self._close(c, "closed by the app", error=False)
            return
        now = time.monotonic()
        c.last_rx = now
        self.counters.inc("bytes_in", len(data))
        stamp_ns = self._now_ns()
        n_events = len(self._events)
        try:
            frames = c.parser.feed(data)
            for dest, payload in frames:
                if c.id not in self._conns:  # closed while handling an earlier frame (send overflow)
                    return
                self.counters.inc("frames_in")
                c.frames += 1
                self._handle(c, dest, payload, stamp_ns, now)
        except ProtocolError as exc:
            self.counters.inc("protocol_errors")
            self._close(c, str(exc), error=True)
        else:
            if c.parser.pending == 0:
                c.frame_started = None
            elif frames or c.frame_started is None:
                c.frame_started = now
        if len(self._events) != n_events:
            self._notify()

    def _handle(self, c: _Conn, dest: str, payload: bytes, stamp_ns: int, now: float) -> None:
        if dest == "":
            self.counters.inc("keepalives")
            return
        if c.skip_next:  # the body of a ROS service request/response: we serve no services
            c.skip_next = False
            self.counters.inc("service_frames_skipped")
            return
        if dest.startswith("__"):
            self._command(c, dest, payload)
            return
        mtype = c.tables["publish"].get(dest)
        if mtype is None:
            self.counters.inc("unregistered_topic")
            self._warn_once(c, "unreg:" + dest, "connection %d (%s) sent on %r without __publish: dropped",
                            c.id, c.peer, dest)
            return
        cls = self._decoder(mtype)
        if cls is None:
            self.counters.inc("unknown_type")
            self._warn_once(c, "type:" + dest, "connection %d (%s): type %r of %r is not supported: dropped",
                            c.id, c.peer, mtype, dest)
            return
        try:
            msg = cls.deserialize(payload)
        except ros1.Ros1Error as exc:
            raise ProtocolError(f"bad payload on {dest!r}: {exc}") from None
        c.last_data = now
        self._push(Data(c.id, dest, mtype, msg, stamp_ns, now))

    def _command(self, c: _Conn, name: str, payload: bytes) -> None:
        self.counters.inc("commands")
        try:
            body = json.loads(payload.decode("utf-8")) if payload else {}
        except (UnicodeDecodeError, ValueError):
            raise ProtocolError(f"malformed JSON in {name!r}") from None
        if not isinstance(body, dict):
            raise ProtocolError(f"{name!r}: JSON payload is not an object")
        if name in _REGISTER:
            kind = _REGISTER[name]
            topic = self._topic_of(name, body)
            mtype = body.get("message_name", "")
            if not isinstance(mtype, str) or len(mtype) > self.cfg.max_destination_bytes:
                raise ProtocolError(f"{name!r}: message_name must be a short string")
            table = c.tables[kind]
            if topic not in table and c.registrations() >= self.cfg.max_registrations:
                raise ProtocolError(f"more than {self.cfg.max_registrations} registrations")
            if table.get(topic) != mtype:
                with self._lock:
                    table[topic] = mtype
                self._push(Registered(c.id, kind, topic, mtype))
            self.log.debug("connection %d: %s %r (%s)", c.id, name, topic, mtype)
        elif name in _REMOVE:
            kind = _REMOVE[name]
            topic = self._topic_of(name, body)
            with self._lock:
                removed = c.tables[kind].pop(topic, None)
            if removed is not None:
                self._push(Unregistered(c.id, kind, topic))
        elif name == "__topic_list":
            self._queue_frame(c, encode_command("__topic_list", self._topic_list()))
        elif name in ("__request", "__response"):
            c.skip_next = True
            self._warn_once(c, name, "connection %d (%s) used ROS services (%s): not supported, ignored",
                            c.id, c.peer, name)
        elif name == "__handshake":
            pass  # the server sends it; an app echoing one is harmless
        else:
            self.counters.inc("unknown_commands")
            self.log.debug("connection %d: unknown command %r ignored", c.id, name)

    def _topic_of(self, name: str, body: dict) -> str:
        topic = body.get("topic")
        if not isinstance(topic, str) or not topic or len(topic.encode("utf-8")) > self.cfg.max_destination_bytes:
            raise ProtocolError(f"{name!r}: 'topic' must be a non-empty string")
        return topic

    def _topic_list(self) -> dict:
        topics: dict[str, str] = dict(self.cfg.advertised)
        for c in self._conns.values():
            for t, m in c.tables["publish"].items():
                topics.setdefault(t, m)
        names = sorted(topics)
        return {"topics": names, "types": [topics[t] for t in names]}

    def _warn_once(self, c: _Conn, tag: str, msg: str, *args) -> None:
        if tag not in c.warned and len(c.warned) < 64:
            c.warned.add(tag)
            self._warn.warning(msg, *args)

    def _queue_frame(self, c: _Conn, frame: bytes) -> None:
        if len(c.outbuf) + len(frame) > self.cfg.max_send_buffer_bytes:
            self.counters.inc("send_overflow")
            self._close(c, f"the app is not reading: send buffer over {self.cfg.max_send_buffer_bytes} bytes",
                        error=True)
            return
        c.outbuf += frame
        self.counters.inc("frames_out")
        self._on_writable(c)  # try at once: latency matters more than batching here

    def _on_writable(self, c: _Conn) -> None:
        if c.outbuf:
            try:
                n = c.sock.send(c.outbuf)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as exc:
                self._close(c, f"write failed: {exc}", error=False)
                return
            if n:
                del c.outbuf[:n]
                self.counters.inc("bytes_out", n)
        self._set_interest(c)

    def _drain_outgoing(self) -> None:
        while True:
            try:
                cid, frame = self._outq.popleft()
            except IndexError:
                return
            c = self._conns.get(cid)
            if c is None:  # a frame for a connection that just closed is dropped
                continue
            if isinstance(frame, str):
                self._close(c, frame, error=False)
            else:
                self._queue_frame(c, frame)

    def _check_timeouts(self) -> None:
        if self._paused:
            return
        now = time.monotonic()
        ft, it = self.cfg.frame_timeout_s, self.cfg.idle_timeout_s
        for c in list(self._conns.values()):
            if c.frame_started is not None and ft > 0 and now - c.frame_started > ft:
                self.counters.inc("stalled")
                self._close(c, f"stalled mid-frame for more than {ft:.3g} s ({c.parser.pending} bytes of an "
                               "incomplete frame)", error=True)
            elif it > 0 and now - c.last_rx > it:
                self.counters.inc("idle_closed")
                self._close(c, f"silent for more than {it:.3g} s (no keepalive)", error=True)

    def _close(self, c: _Conn, reason: str, error: bool) -> None:
        with self._lock:
            if self._conns.pop(c.id, None) is None:
                return
        if c.mask:
            try:
                self._sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
            c.mask = 0
        try:
            c.sock.close()
        except OSError:
            pass
        self.counters.inc("disconnects")
        if error:
            self._warn.warning("closed connection %d (%s): %s", c.id, c.peer, reason)
        else:
            self.log.info("connection %d (%s) ended: %s", c.id, c.peer, reason)
        self._push(Disconnected(c.id, c.peer, reason, error))
        self._notify()

    def _shutdown(self) -> None:
        try:
            self._drain_outgoing()
        except Exception:
            pass
        timeout = getattr(self, "_flush_timeout_s", 0.5)
        for c in list(self._conns.values()):
            if c.outbuf and timeout > 0:  # e.g. the final zero-vibration frames
                try:
                    c.sock.settimeout(timeout)
                    c.sock.sendall(c.outbuf)
                except OSError:
                    pass
            try:
                c.sock.close()
            except OSError:
                pass
        with self._lock:
            self._conns.clear()
        for s in (self._listener, self._wake_r, self._wake_w):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        if self._sel is not None:
            self._sel.close()
        self._listener = self._wake_r = self._wake_w = None
        self.log.info("ROS-TCP-Endpoint on port %d closed", self._port)
