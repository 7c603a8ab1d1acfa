"""A stand-in for the Quest2ROS app on the headset: a ROS-TCP-Endpoint v0.7.0 client (ROS1 mode).

It registers what the app registers (publishes its right hand's inputs and twist, subscribes to
the right hand's haptic feedback), streams controller samples at the app's rate from a thread,
and records every frame it receives with its arrival time (``time.time_ns()``), as the headset
would see it leave the bridge's socket.
"""
from __future__ import annotations

import json
import socket
import struct
import threading
import time

_U32 = struct.Struct("<I")
INPUTS = ("q2r_right_hand_inputs", "quest2ros/OVR2ROSInputs")
TWIST = ("q2r_right_hand_twist", "geometry_msgs/Twist")
HAPTIC = ("q2r_right_hand_haptic_feedback", "quest2ros/OVR2ROSHapticFeedback")


def frame(dest: str, payload: bytes) -> bytes:
    d = dest.encode()
    return _U32.pack(len(d)) + d + _U32.pack(len(payload)) + payload


def command(name: str, body: dict) -> bytes:
    return frame(name, json.dumps(body).encode())


class FakeQuest:
    """Connects to ``host:port``; ``rate_hz`` > 0 streams inputs + twist (A held: the deadman)."""

    def __init__(self, host: str, port: int, rate_hz: float = 72.0, register: bool = True, timeout_s: float = 90.0):
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = socket.create_connection((host, port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(0.2)
        self.received: list[tuple[int, str, bytes]] = []  # (arrival ns, destination, payload)
        self.sent = 0
        self.linear = [0.0, 0.0, 0.0]
        self.button_a = False
        self.index = 0.0  # index trigger travel [0, 1]: closes the gripper
        self.paused = False  # streaming on hold (the connection stays)
        self.rate_hz = rate_hz
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._buf = bytearray()
        if register:
            self._send(command("__publish", {"topic": INPUTS[0], "message_name": INPUTS[1], "queue_size": 10,
                                            "latch": False}))
            self._send(command("__publish", {"topic": TWIST[0], "message_name": TWIST[1], "queue_size": 10,
                                            "latch": False}))
            self._send(command("__subscribe", {"topic": HAPTIC[0], "message_name": HAPTIC[1]}))
        self._threads = [threading.Thread(target=self._read, daemon=True, name="fake-quest-read")]
        if rate_hz > 0:
            self._threads.append(threading.Thread(target=self._stream, daemon=True, name="fake-quest-send"))
        for t in self._threads:
            t.start()

    def _send(self, data: bytes) -> None:
        with self._lock:
            self.sock.sendall(data)

    def sample(self) -> None:
        """One controller sample (inputs, then twist), as the app sends it."""
        inputs = struct.pack("<??ffff", False, self.button_a, 0.0, 0.0, self.index, 0.0)
        twist = struct.pack("<6d", *self.linear, 0.0, 0.0, 0.0)
        self._send(frame(INPUTS[0], inputs) + frame(TWIST[0], twist))
        self.sent += 1

    def _stream(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            nxt = max(nxt, time.monotonic() - period)
            if self.paused:
                continue
            try:
                self.sample()
            except OSError:
                break

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                break
            if not data:
                break
            now = time.time_ns()
            buf = self._buf
            buf += data
            while len(buf) >= 8:
                dlen = _U32.unpack_from(buf, 0)[0]
                if len(buf) < 8 + dlen:
                    break
                plen = _U32.unpack_from(buf, 4 + dlen)[0]
                if len(buf) < 8 + dlen + plen:
                    break
                dest = bytes(buf[4:4 + dlen]).decode(errors="replace")
                payload = bytes(buf[8 + dlen:8 + dlen + plen])
                del buf[:8 + dlen + plen]
                self.received.append((now, dest, payload))

    def haptics(self, since_ns: int = 0) -> list[tuple[int, bytes]]:
        """(arrival ns, payload) of every haptic frame received since ``since_ns``."""
        return [(t, p) for t, d, p in list(self.received) if d == HAPTIC[0] and t >= since_ns]

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2)
        try:
            self.sock.close()
        except OSError:
            pass
