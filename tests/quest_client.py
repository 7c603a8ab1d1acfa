"""A test client that plays a Quest app against a ROS-TCP-Endpoint v0.7.0 server (ROS1 mode).

Written from the protocol description (notes/original-system.md section 2), independently of the
server code in ``services/command/``: it has its own framing and its own ROS1 packing, so that a
mistake in the server's codec cannot hide behind the same mistake in the test.

Wire format: every frame is ``uint32 LE len | destination (UTF-8) | uint32 LE len | payload``; a
destination starting with ``__`` carries UTF-8 JSON (a system command), any other destination is a
topic carrying a ROS1-serialised message, and 8 zero bytes are a keepalive. The server speaks
first with ``__handshake``.

Two apps are modelled:

- ``app="quest2ros"`` (the stock Quest2ROS app): per hand, publishes ``q2r_<hand>_hand_pose``
  (geometry_msgs/PoseStamped), ``q2r_<hand>_hand_twist`` (geometry_msgs/Twist),
  ``q2r_<hand>_hand_inputs`` (quest2ros/OVR2ROSInputs); subscribes
  ``q2r_<hand>_hand_haptic_feedback`` (quest2ros/OVR2ROSHapticFeedback).
- ``app="paper"`` (the paper's Unity app): publishes ``ovr_inputs`` (quest2_ros_msg/OVRbuttons),
  ``ovr_right_hand_vel`` / ``ovr_left_hand_vel`` (quest2_ros_msg/OVRHandPosRotVel); subscribes
  ``haptic_feedback`` (quest2_ros_msg/HapticFeedback).

Usage::

    c = QuestClient("127.0.0.1", port).connect()      # handshake checked, registrations sent
    c.send_inputs("right", lower=True, index=0.5)      # one frame now
    c.send_twist("right", (0.1, 0, 0), (0, 0, 0))
    c.set_inputs("right", lower=True); c.start_stream(72.0)   # the app's 72 Hz loop
    wait_until(lambda: c.haptics())                    # decoded haptic frames, oldest first
    c.close()
"""
from __future__ import annotations

import json
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

PROTOCOL_VERSION = "v0.7.0"
HANDS = ("left", "right")

_U32 = struct.Struct("<I")
#: Linux: kernel receive timestamps (struct timespec) on recvmsg; not exported by Python's socket module.
SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")


# ------------------------------------------------------------------------------------------------
# framing and ROS1 packing (independent of services/command)
# ------------------------------------------------------------------------------------------------


def frame(destination: str, payload: bytes = b"") -> bytes:
    """One wire frame."""
    d = destination.encode("utf-8")
    return _U32.pack(len(d)) + d + _U32.pack(len(payload)) + payload


def command_frame(name: str, body: dict) -> bytes:
    return frame(name, json.dumps(body).encode("utf-8"))


KEEPALIVE = frame("", b"")
assert KEEPALIVE == b"\x00" * 8


def ros_string(s: str) -> bytes:
    raw = s.encode("utf-8")
    return _U32.pack(len(raw)) + raw


def pack_twist(linear, angular) -> bytes:
    return struct.pack("<6d", *linear, *angular)


def pack_pose_stamped(position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0), seq: int = 0,
                      stamp: tuple[int, int] = (0, 0), frame_id: str = "") -> bytes:
    return struct.pack("<III", seq, *stamp) + ros_string(frame_id) + struct.pack("<7d", *position, *orientation)


def pack_ovr2ros_inputs(upper=False, lower=False, stick_h=0.0, stick_v=0.0, index=0.0, middle=0.0) -> bytes:
    return struct.pack("<??ffff", bool(upper), bool(lower), stick_h, stick_v, index, middle)


def pack_ovr_buttons(rh_one_a=False, rh_two_b=False, rh_asx=0.0, rh_asy=0.0, rh_st=0.0, rh_lt=0.0,
                     lh_three_x=False, lh_four_y=False, lh_asx=0.0, lh_asy=0.0, lh_st=0.0, lh_lt=0.0) -> bytes:
    return struct.pack("<??ffff??ffff", bool(rh_one_a), bool(rh_two_b), rh_asx, rh_asy, rh_st, rh_lt,
                       bool(lh_three_x), bool(lh_four_y), lh_asx, lh_asy, lh_st, lh_lt)


def pack_hand_vel(linear, angular) -> bytes:
    return struct.pack("<6f", *linear, *angular)


def unpack_ovr2ros_haptic(payload: bytes) -> tuple[float, float]:
    if len(payload) != 8:
        raise ValueError(f"OVR2ROSHapticFeedback must be 8 bytes, got {len(payload)}")
    return struct.unpack("<ff", payload)


def unpack_haptic_feedback(payload: bytes) -> tuple[float, float, str]:
    if len(payload) < 12:
        raise ValueError(f"HapticFeedback must be at least 12 bytes, got {len(payload)}")
    f, a, n = struct.unpack_from("<ffI", payload)
    if len(payload) != 12 + n:
        raise ValueError(f"HapticFeedback handid of {n} bytes does not match a {len(payload)}-byte payload")
    return f, a, payload[12:].decode("utf-8")


# ------------------------------------------------------------------------------------------------
# the client
# ------------------------------------------------------------------------------------------------


class QuestClientError(AssertionError):
    """The server broke the protocol as the app sees it (bad handshake, undecodable frame...)."""


@dataclass(frozen=True)
class Haptic:
    """One haptic frame received from the server."""
    t: float            # time.monotonic() at reception (when the client's reader thread got it)
    hand: str           # "left" / "right" (from the topic, or the paper app's handid)
    frequency: float
    amplitude: float
    topic: str
    kernel_ns: int | None = None  # wall-clock ns the kernel received the bytes (SO_TIMESTAMPNS), if known:
                                  # free of the client's own scheduling delays


@dataclass
class _HandState:
    upper: bool = False        # B / Y
    lower: bool = False        # A / X
    stick: tuple[float, float] = (0.0, 0.0)
    index: float = 0.0
    middle: float = 0.0
    linear: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


@dataclass
class _Received:
    handshake: dict | None = None
    commands: list[tuple[str, dict]] = field(default_factory=list)
    frames: list[tuple[str, bytes]] = field(default_factory=list)   # non-command frames, raw
    haptics: list[Haptic] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


class QuestClient:
    """Plays one Quest app over one TCP connection. Thread-safe sends; a reader thread decodes replies."""

    def __init__(self, host: str, port: int, app: str = "quest2ros", hands=HANDS, timeout: float = 10.0,
                 register: bool = True, keepalive_s: float = 1.0, max_kept: int = 100_000, source: str | None = None):
        """``source``: the local address to connect from (e.g. ``127.0.0.2``: another headset on loopback)."""
        if app not in ("quest2ros", "paper"):
            raise ValueError(f"unknown app {app!r}")
        self.host, self.port, self.app = host, port, app
        self.hands = tuple(hands)
        self.timeout = timeout
        self.register = register
        self.keepalive_s = keepalive_s
        self.max_kept = max_kept
        self.source = source
        self.sock: socket.socket | None = None
        self.state = {h: _HandState() for h in HANDS}
        self.sent_frames = 0
        self._rx = _Received()
        self._lock = threading.Lock()          # guards _rx and state
        self._send_lock = threading.Lock()
        self._closed = threading.Event()       # the connection is gone (either side)
        self._stop = threading.Event()         # close() was called
        self._last_tx = 0.0
        self._threads: list[threading.Thread] = []
        self._stream_thread: threading.Thread | None = None
        self._stream_stop = threading.Event()

    # ---- topics -----------------------------------------------------------------------------
    def publications(self) -> list[tuple[str, str]]:
        if self.app == "quest2ros":
            out = []
            for h in self.hands:
                out += [(f"q2r_{h}_hand_pose", "geometry_msgs/PoseStamped"),
                        (f"q2r_{h}_hand_twist", "geometry_msgs/Twist"),
                        (f"q2r_{h}_hand_inputs", "quest2ros/OVR2ROSInputs")]
            return out
        return [("ovr_inputs", "quest2_ros_msg/OVRbuttons")] + [
            (f"ovr_{h}_hand_vel", "quest2_ros_msg/OVRHandPosRotVel") for h in self.hands]

    def subscriptions(self) -> list[tuple[str, str]]:
        if self.app == "quest2ros":
            return [(f"q2r_{h}_hand_haptic_feedback", "quest2ros/OVR2ROSHapticFeedback") for h in self.hands]
        return [("haptic_feedback", "quest2_ros_msg/HapticFeedback")]

    # ---- connection -------------------------------------------------------------------------
    def connect(self) -> "QuestClient":
        """Connect, check the handshake (the server's first frame), send a keepalive and the registrations."""
        self._closed.clear()
        self._stop.clear()
        self.sock = socket.create_connection((self.host, self.port), timeout=self.timeout,
                                             source_address=(self.source, 0) if self.source else None)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        dest, payload = self._read_frame_blocking()
        if dest != "__handshake":
            raise QuestClientError(f"first frame from the server is {dest!r}, not __handshake")
        try:
            body = json.loads(payload.decode("utf-8"))
            meta = json.loads(body["metadata"])
        except (ValueError, KeyError, TypeError) as exc:
            raise QuestClientError(f"bad handshake payload {payload!r}: {exc}") from None
        if body.get("version") != PROTOCOL_VERSION:
            raise QuestClientError(f"handshake version {body.get('version')!r}, expected {PROTOCOL_VERSION}")
        if meta.get("protocol") != "ROS1":
            raise QuestClientError(f"handshake protocol {meta.get('protocol')!r}, expected ROS1")
        with self._lock:
            self._rx.handshake = body
        self.sock.settimeout(None)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        except OSError:
            pass  # not Linux: Haptic.kernel_ns stays None
        self.send_raw(KEEPALIVE)          # the app sends one on connect
        if self.register:
            self.send_registrations()
        reader = threading.Thread(target=self._reader, name="quest-client-rx", daemon=True)
        keeper = threading.Thread(target=self._keepalive, name="quest-client-keepalive", daemon=True)
        self._threads = [reader, keeper]
        reader.start()
        keeper.start()
        return self

    def send_registrations(self) -> None:
        for topic, mtype in self.subscriptions():
            self.send_command("__subscribe", {"topic": topic, "message_name": mtype})
        for topic, mtype in self.publications():
            self.send_command("__publish", {"topic": topic, "message_name": mtype, "queue_size": 10, "latch": False})

    def reconnect(self, pause_s: float = 0.0) -> "QuestClient":
        """What the app does after a failed write: drop the socket, wait, connect again, re-register."""
        streaming = self._stream_thread is not None
        rate = getattr(self, "_stream_rate", 72.0)
        self.close()
        if pause_s:
            time.sleep(pause_s)
        with self._lock:
            self._rx.handshake = None
        self.connect()
        if streaming:
            self.start_stream(rate)
        return self

    def close(self) -> None:
        self.stop_stream()
        self._stop.set()
        s = self.sock
        if s is not None:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
        for t in self._threads:
            t.join(5)
        self._threads = []
        self._closed.set()

    def __enter__(self) -> "QuestClient":
        return self.connect() if self.sock is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once the server closed the connection (or close() was called)."""
        return self._closed.is_set()

    def wait_closed(self, timeout: float = 10.0) -> bool:
        return self._closed.wait(timeout)

    # ---- sending ----------------------------------------------------------------------------
    def send_raw(self, data: bytes) -> None:
        """Bytes as they are (for malformed frames); raises OSError if the connection is gone."""
        if self.sock is None:
            raise OSError("not connected")
        with self._send_lock:
            self.sock.sendall(data)
            self._last_tx = time.monotonic()
            self.sent_frames += 1

    def send_frame(self, destination: str, payload: bytes) -> None:
        self.send_raw(frame(destination, payload))

    def send_command(self, name: str, body: dict) -> None:
        self.send_raw(command_frame(name, body))

    def send_keepalive(self) -> None:
        self.send_raw(KEEPALIVE)

    def send_inputs(self, hand: str, lower: bool = False, upper: bool = False, stick=(0.0, 0.0),
                    index: float = 0.0, middle: float = 0.0) -> None:
        """quest2ros/OVR2ROSInputs for one hand (lower = A/X, upper = B/Y, index = trigger, middle = grip)."""
        self._check_hand(hand)
        self.send_frame(f"q2r_{hand}_hand_inputs", pack_ovr2ros_inputs(upper, lower, stick[0], stick[1], index, middle))

    def send_twist(self, hand: str, linear=(0.0, 0.0, 0.0), angular=(0.0, 0.0, 0.0)) -> None:
        """geometry_msgs/Twist for one hand (the Quest2ROS app: ``q2r_<hand>_hand_twist``)."""
        self._check_hand(hand)
        if self.app == "quest2ros":
            self.send_frame(f"q2r_{hand}_hand_twist", pack_twist(linear, angular))
        else:
            self.send_hand_vel(hand, linear, angular)

    def send_pose(self, hand: str, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0), seq: int = 0,
                  frame_id: str = "") -> None:
        self._check_hand(hand)
        now = time.time()
        self.send_frame(f"q2r_{hand}_hand_pose", pack_pose_stamped(
            position, orientation, seq, (int(now), int((now % 1) * 1e9)), frame_id))

    def send_buttons(self, **fields) -> None:
        """The paper app's quest2_ros_msg/OVRbuttons on ``ovr_inputs`` (both hands in one message)."""
        self.send_frame("ovr_inputs", pack_ovr_buttons(**fields))

    def send_hand_vel(self, hand: str, linear=(0.0, 0.0, 0.0), angular=(0.0, 0.0, 0.0)) -> None:
        """The paper app's quest2_ros_msg/OVRHandPosRotVel on ``ovr_<hand>_hand_vel``."""
        self._check_hand(hand)
        self.send_frame(f"ovr_{hand}_hand_vel", pack_hand_vel(linear, angular))

    # ---- the app's periodic loop ------------------------------------------------------------
    def set_inputs(self, hand: str, lower: bool | None = None, upper: bool | None = None, stick=None,
                   index: float | None = None, middle: float | None = None) -> None:
        """Change what the streaming loop sends for ``hand`` (fields left None keep their value)."""
        self._check_hand(hand)
        with self._lock:
            s = self.state[hand]
            if lower is not None:
                s.lower = lower
            if upper is not None:
                s.upper = upper
            if stick is not None:
                s.stick = tuple(stick)
            if index is not None:
                s.index = index
            if middle is not None:
                s.middle = middle

    def set_twist(self, hand: str, linear=(0.0, 0.0, 0.0), angular=(0.0, 0.0, 0.0)) -> None:
        self._check_hand(hand)
        with self._lock:
            self.state[hand].linear = tuple(linear)
            self.state[hand].angular = tuple(angular)

    def send_state_once(self) -> None:
        """One tick of the app: every message type it publishes, for every hand, from the current state."""
        with self._lock:
            snap = {h: _HandState(**vars(self.state[h])) for h in HANDS}
        if self.app == "quest2ros":
            for h in self.hands:
                s = snap[h]
                self.send_pose(h, s.position, s.orientation)
                self.send_twist(h, s.linear, s.angular)
                self.send_inputs(h, s.lower, s.upper, s.stick, s.index, s.middle)
        else:
            rh, lh = snap["right"], snap["left"]
            self.send_buttons(rh_one_a=rh.lower, rh_two_b=rh.upper, rh_asx=rh.stick[0], rh_asy=rh.stick[1],
                              rh_st=rh.index, rh_lt=rh.middle, lh_three_x=lh.lower, lh_four_y=lh.upper,
                              lh_asx=lh.stick[0], lh_asy=lh.stick[1], lh_st=lh.index, lh_lt=lh.middle)
            for h in self.hands:
                self.send_hand_vel(h, snap[h].linear, snap[h].angular)

    def start_stream(self, rate_hz: float = 72.0) -> None:
        """Send the current state at ``rate_hz`` from a thread (the headset's frame loop) until stop_stream()."""
        self.stop_stream()
        self._stream_rate = rate_hz
        self._stream_stop.clear()
        self.ticks = 0

        def loop() -> None:
            period = 1.0 / rate_hz
            nxt = time.monotonic()
            while not self._stream_stop.is_set():
                try:
                    self.send_state_once()
                except OSError:
                    return
                self.ticks += 1
                nxt += period
                delay = nxt - time.monotonic()
                if delay < -0.5:       # fell far behind (loaded machine): do not burst to catch up
                    nxt = time.monotonic()
                    delay = 0
                self._stream_stop.wait(max(0.0, delay))

        self._stream_thread = threading.Thread(target=loop, name="quest-client-stream", daemon=True)
        self._stream_thread.start()

    def stop_stream(self) -> None:
        t = self._stream_thread
        if t is not None:
            self._stream_stop.set()
            t.join(5)
            self._stream_thread = None

    # ---- receiving --------------------------------------------------------------------------
    @property
    def handshake(self) -> dict | None:
        with self._lock:
            return self._rx.handshake

    def haptics(self, hand: str | None = None) -> list[Haptic]:
        """Every haptic frame received so far (oldest first), optionally for one hand."""
        with self._lock:
            out = list(self._rx.haptics)
        return [h for h in out if hand is None or h.hand == hand]

    def clear_haptics(self) -> None:
        with self._lock:
            self._rx.haptics.clear()

    def commands(self, name: str | None = None) -> list[tuple[str, dict]]:
        """System commands received after the handshake (``__topic_list``, ``__log``, ...)."""
        with self._lock:
            out = list(self._rx.commands)
        return [c for c in out if name is None or c[0] == name]

    def frames(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self._rx.frames)

    def errors(self) -> list[str]:
        """Protocol violations seen from the server (undecodable frames, data on a topic never subscribed)."""
        with self._lock:
            return list(self._rx.errors)

    def topic_list(self, timeout: float = 10.0) -> dict:
        """Send ``__topic_list`` and return the server's answer ``{"topics": [...], "types": [...]}``."""
        before = len(self.commands("__topic_list"))
        self.send_command("__topic_list", {})
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.commands("__topic_list")
            if len(got) > before:
                return got[-1][1]
            if self.closed:
                break
            time.sleep(0.01)
        raise QuestClientError("no __topic_list answer")

    # ---- internals --------------------------------------------------------------------------
    def _check_hand(self, hand: str) -> None:
        if hand not in HANDS:
            raise ValueError(f"hand must be one of {HANDS}, not {hand!r}")

    def _recv_exact(self, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise EOFError("connection closed by the server")
            buf += chunk
        return bytes(buf)

    def _read_frame_blocking(self) -> tuple[str, bytes]:
        (n,) = _U32.unpack(self._recv_exact(4))
        if n > 1 << 16:
            raise QuestClientError(f"destination length {n} is absurd")
        dest = self._recv_exact(n).decode("utf-8")
        (m,) = _U32.unpack(self._recv_exact(4))
        if m > 1 << 24:
            raise QuestClientError(f"payload length {m} is absurd")
        return dest, self._recv_exact(m)

    def _reader(self) -> None:
        subscribed = {t for t, _ in self.subscriptions()}
        buf = bytearray()
        try:
            while not self._stop.is_set():
                try:
                    data, anc, _flags, _addr = self.sock.recvmsg(65536, 256)
                except OSError:
                    return
                if not data:
                    return
                now = time.monotonic()
                kernel_ns = None
                for level, kind, cdata in anc:
                    if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(cdata) >= _TIMESPEC.size:
                        sec, nsec = _TIMESPEC.unpack_from(cdata)
                        kernel_ns = sec * 1_000_000_000 + nsec
                buf += data
                while True:
                    try:
                        got = self._split_frame(buf)
                    except QuestClientError as exc:
                        self._error(str(exc))
                        return
                    if got is None:
                        break
                    self._handle(*got, now, subscribed, kernel_ns)
        finally:
            self._closed.set()

    @staticmethod
    def _split_frame(buf: bytearray) -> tuple[str, bytes] | None:
        """Take one complete frame off the front of ``buf``; None if it is not all there yet."""
        if len(buf) < 4:
            return None
        (n,) = _U32.unpack_from(buf)
        if n > 1 << 16:
            raise QuestClientError(f"destination length {n} is absurd")
        if len(buf) < 8 + n:
            return None
        (m,) = _U32.unpack_from(buf, 4 + n)
        if m > 1 << 24:
            raise QuestClientError(f"payload length {m} is absurd")
        if len(buf) < 8 + n + m:
            return None
        try:
            dest = bytes(buf[4:4 + n]).decode("utf-8")
        except UnicodeDecodeError:
            raise QuestClientError("destination is not UTF-8") from None
        payload = bytes(buf[8 + n:8 + n + m])
        del buf[:8 + n + m]
        return dest, payload

    def _handle(self, dest: str, payload: bytes, now: float, subscribed: set[str], kernel_ns: int | None) -> None:
        if dest == "" and payload == b"":
            return  # a keepalive from the server, if it sends any
        if dest.startswith("__"):
            try:
                body = json.loads(payload.decode("utf-8")) if payload else {}
            except ValueError as exc:
                self._error(f"malformed JSON in {dest!r}: {exc}")
                return
            with self._lock:
                if len(self._rx.commands) < self.max_kept:
                    self._rx.commands.append((dest, body))
            return
        with self._lock:
            if len(self._rx.frames) < self.max_kept:
                self._rx.frames.append((dest, payload))
        if dest not in subscribed:
            self._error(f"data on {dest!r}, which this app never subscribed to")
            return
        try:
            if self.app == "quest2ros":
                f, a = unpack_ovr2ros_haptic(payload)
                hand = dest[len("q2r_"):].split("_", 1)[0]
            else:
                f, a, hand = unpack_haptic_feedback(payload)
        except (ValueError, UnicodeDecodeError) as exc:
            self._error(f"bad haptic payload on {dest!r}: {exc}")
            return
        with self._lock:
            if len(self._rx.haptics) < self.max_kept:
                self._rx.haptics.append(Haptic(now, hand, f, a, dest, kernel_ns))

    def _error(self, text: str) -> None:
        with self._lock:
            if len(self._rx.errors) < 1000:
                self._rx.errors.append(text)

    def _keepalive(self) -> None:
        """After ``keepalive_s`` of silence on our side, send a keepalive (as the app does)."""
        while not self._stop.wait(min(0.1, self.keepalive_s / 4)):
            if self._closed.is_set():
                return
            if time.monotonic() - self._last_tx >= self.keepalive_s:
                try:
                    self.send_keepalive()
                except OSError:
                    return
