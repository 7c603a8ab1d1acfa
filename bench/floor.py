"""The bare-transport floor: the same hops and payload sizes as the T2H paths, with nothing else.

Each role is a process of its own (``python -m t2h.bench.floor <role> ...``), a Zenoh client of the
benchmark's router, doing the least a Python process can do on that hop:

- ``source``: publishes payloads of ``--size`` bytes at ``--rate`` Hz on each of ``--keys``, the
  publication time (``time.time_ns()``) in the first 8 bytes (a sensor without a camera);
- ``relay``: for every sample on ``--in`` (read out of Zenoh: the one copy any consumer makes),
  publishes ``--size`` bytes carrying the same stamp on ``--out`` (a haptics service without work);
- ``tcp-out``: for every sample on ``--in``, writes one ROS-TCP frame (a topic of the same length
  as the Quest's haptic topic, an 8-byte payload: the stamp) to the TCP client (a bridge without work);
- ``tcp-in``: for every ROS-TCP frame from its client, publishes ``--size`` bytes on ``--out``
  carrying the arrival time (a bridge's inbound side);
- ``sink``: appends ``arrival_ns latency_ns`` for every sample on ``--in`` to ``--log`` (a commander
  without work, measuring like the commander does: on arrival, against the sample's stamp).

Handlers follow the T2H rule: a callback only hands the sample over, a thread of the process
does the rest.
"""
from __future__ import annotations

import argparse
import json
import queue
import signal
import socket
import struct
import sys
import threading
import time

import zenoh

_STAMP = struct.Struct("<q")
_U32 = struct.Struct("<I")
HAPTIC_TOPIC = "q2r_right_hand_haptic_feedback"


def _session(connect: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _stop_event() -> threading.Event:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    return stop


def _pub_kwargs(qos: str) -> dict:
    from t2h.schemas import keys

    return getattr(keys, qos).publisher_kwargs()


def source(args, session, stop) -> None:
    pubs = [session.declare_publisher(k, **_pub_kwargs("IMAGES")) for k in args.keys.split(",")]
    buf = bytearray(args.size)
    period = 1.0 / args.rate
    nxt = time.monotonic()
    while not stop.is_set():
        nxt += period
        delay = nxt - time.monotonic()
        if delay > 0 and stop.wait(delay):
            break
        nxt = max(nxt, time.monotonic() - period)  # never burst to catch up
        for p in pubs:
            _STAMP.pack_into(buf, 0, time.time_ns())
            p.put(buf)


def _consume(session, keys_csv: str, stop, handle) -> None:
    """Samples of every key in ``keys_csv`` to ``handle(stamp_ns, arrival_ns)`` on this thread."""
    q: queue.SimpleQueue = queue.SimpleQueue()

    def on_sample(sample):
        q.put((sample.payload, time.time_ns()))

    subs = [session.declare_subscriber(k, on_sample) for k in keys_csv.split(",")]
    try:
        while not stop.is_set():
            try:
                payload, arrival = q.get(timeout=0.2)
            except queue.Empty:
                continue
            data = payload.to_bytes()
            handle(_STAMP.unpack_from(data)[0], arrival)
    finally:
        for s in subs:
            s.undeclare()


def relay(args, session, stop) -> None:
    pub = session.declare_publisher(args.out, **_pub_kwargs(args.qos))
    buf = bytearray(args.size)

    def handle(stamp_ns: int, _arrival: int) -> None:
        _STAMP.pack_into(buf, 0, stamp_ns)
        pub.put(buf)

    _consume(session, args.inp, stop, handle)


def _accept(port: int, stop) -> socket.socket | None:
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", port))
    srv.listen(1)
    srv.settimeout(0.2)
    try:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except socket.timeout:
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return conn
    finally:
        srv.close()
    return None


def tcp_out(args, session, stop) -> None:
    conn = _accept(args.port, stop)
    if conn is None:
        return
    topic = HAPTIC_TOPIC.encode()
    head = _U32.pack(len(topic)) + topic + _U32.pack(8)

    def handle(stamp_ns: int, _arrival: int) -> None:
        try:
            conn.sendall(head + _STAMP.pack(stamp_ns))
        except OSError:
            stop.set()

    try:
        _consume(session, args.inp, stop, handle)
    finally:
        conn.close()


def tcp_in(args, session, stop) -> None:
    pub = session.declare_publisher(args.out, **_pub_kwargs(args.qos))
    conn = _accept(args.port, stop)
    if conn is None:
        return
    conn.settimeout(0.2)
    buf = bytearray()
    out = bytearray(args.size)
    try:
        while not stop.is_set():
            try:
                data = conn.recv(65536)
            except socket.timeout:
                continue
            if not data:
                break
            arrival = time.time_ns()
            buf += data
            while len(buf) >= 8:
                dlen = _U32.unpack_from(buf, 0)[0]
                if len(buf) < 8 + dlen:
                    break
                plen = _U32.unpack_from(buf, 4 + dlen)[0]
                if len(buf) < 8 + dlen + plen:
                    break
                data_frame = dlen > 0 and buf[4:6] != b"__"  # not a keepalive, not a system command
                del buf[:8 + dlen + plen]
                if data_frame:  # one state out per data frame, as the bridge does
                    _STAMP.pack_into(out, 0, arrival)
                    pub.put(out)
    finally:
        conn.close()


def sink(args, session, stop) -> None:
    with open(args.log, "a", buffering=1) as f:
        def handle(stamp_ns: int, arrival: int) -> None:
            f.write(f"{arrival} {arrival - stamp_ns}\n")

        _consume(session, args.inp, stop, handle)


ROLES = {"source": source, "relay": relay, "tcp-out": tcp_out, "tcp-in": tcp_in, "sink": sink}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m t2h.bench.floor", description=__doc__.split("\n\n")[0])
    p.add_argument("role", choices=list(ROLES))
    p.add_argument("--connect", required=True, help="the router's endpoint")
    p.add_argument("--keys", default="", help="source: keys to publish on (comma-separated)")
    p.add_argument("--in", dest="inp", default="", help="keys to subscribe to (comma-separated)")
    p.add_argument("--out", default="", help="key to publish on")
    p.add_argument("--size", type=int, default=64, help="payload size [bytes]")
    p.add_argument("--rate", type=float, default=60.0, help="source rate [Hz]")
    p.add_argument("--qos", default="FEEDBACK", help="QoS class of the output (t2h.schemas.keys)")
    p.add_argument("--port", type=int, default=0, help="TCP port (tcp-out, tcp-in)")
    p.add_argument("--log", default="", help="sink: file of 'arrival_ns latency_ns' lines")
    args = p.parse_args(argv)
    stop = _stop_event()
    with _session(args.connect) as session:
        ROLES[args.role](args, session, stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
