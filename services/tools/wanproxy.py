"""``t2h wan-proxy``: a user-space TCP proxy that makes a LAN link behave like a WAN.

Put it between two Zenoh routers (or a client and its router) to rehearse remote teleoperation
before leaving the lab: every byte is delayed by ``delay_ms`` plus up to ``jitter_ms`` (order kept,
as TCP would), optionally throttled to ``rate_kbps``, and the link can be cut and restored at run
time (SIGUSR1 cuts every connection and refuses new ones, SIGUSR2 restores). The kernel's netem
would do this below TCP; this proxy needs no privileges and works in containers.

    t2h wan-proxy --listen 127.0.0.1:7448 --target 10.0.0.2:7448 --delay-ms 40 --jitter-ms 10

Works with TLS links too (it forwards bytes; the routers' mTLS runs end to end through it).

Bounded: at most ``max_connections`` at once (more are refused and counted), at most
``max_queue_bytes`` waiting per direction (the reader then stops reading, so the sender's TCP
window closes as a slow link's would), and a finished connection's sockets are closed and forgotten.
"""
from __future__ import annotations

import argparse
import collections
import logging
import random
import signal
import socket
import sys
import threading
import time

log = logging.getLogger("t2h.wan_proxy")


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected host:port, got {text!r}")
    return host, int(port)


class _Pipe:
    """One direction of one connection: read from src, release each chunk at its due time to dst."""

    def __init__(self, proxy: "WanProxy", conn: "_Conn", src: socket.socket, dst: socket.socket, name: str):
        self.proxy, self.conn, self.src, self.dst, self.name = proxy, conn, src, dst, name
        self.queue: collections.deque[tuple[float, bytes]] = collections.deque()
        self.queued_bytes = 0
        self.cv = threading.Condition()
        self.closed = False
        self.last_due = 0.0
        self.reader = threading.Thread(target=self._read, name=f"{name}-r", daemon=True)
        self.writer = threading.Thread(target=self._write, name=f"{name}-w", daemon=True)

    def start(self) -> None:
        self.reader.start()
        self.writer.start()

    def _read(self) -> None:
        p = self.proxy
        try:
            while not self.closed:
                data = self.src.recv(65536)
                if not data:
                    break
                now = time.monotonic()
                delay = (p.delay_ms + (p.rng.uniform(0, p.jitter_ms) if p.jitter_ms else 0.0)) / 1000.0
                due = max(now + delay, self.last_due)  # TCP keeps order: jitter never reorders bytes
                if p.rate_bps:
                    due = max(due, self.last_due + len(data) * 8 / p.rate_bps)
                self.last_due = due
                with self.cv:
                    self.queue.append((due, data))
                    self.queued_bytes += len(data)
                    self.cv.notify_all()
                    # backpressure: stop reading while the link holds this much (TCP's window closes)
                    while self.queued_bytes > p.max_queue_bytes and not self.closed:
                        self.cv.wait(0.5)
                p.count("bytes", len(data))
        except OSError:
            pass
        finally:
            with self.cv:
                self.queue.append((0.0, b""))  # end marker, after the data already queued
                self.cv.notify()

    def _write(self) -> None:
        try:
            while True:
                with self.cv:
                    while not self.queue and not self.closed:
                        self.cv.wait(0.5)
                    if self.closed:
                        return
                    due, data = self.queue[0]
                    wait = due - time.monotonic()
                    if data and wait > 0:
                        self.cv.wait(min(wait, 0.5))
                        continue
                    self.queue.popleft()
                    self.queued_bytes -= len(data)
                    self.cv.notify_all()
                if not data:
                    try:
                        self.dst.shutdown(socket.SHUT_WR)
                    except OSError:
                        pass
                    self.conn.pipe_done(clean=True)
                    return
                self.dst.sendall(data)
        except OSError:
            pass
        self.conn.pipe_done(clean=False)  # the peer is gone: the whole connection ends

    def close(self) -> None:
        with self.cv:
            self.closed = True
            self.cv.notify_all()


class _Conn:
    """One proxied connection: two sockets, a pipe each way. Closed (both sockets, both pipes) once
    both directions have ended, or at once when a write fails (the peer is gone)."""

    def __init__(self, proxy: "WanProxy", client: socket.socket, upstream: socket.socket):
        self.proxy, self.client, self.upstream = proxy, client, upstream
        self.up = _Pipe(proxy, self, client, upstream, "up")
        self.down = _Pipe(proxy, self, upstream, client, "down")
        self.lock = threading.Lock()
        self.ended = 0
        self.is_closed = False

    def start(self) -> None:
        self.up.start()
        self.down.start()

    def pipe_done(self, clean: bool) -> None:
        with self.lock:
            self.ended += 1
            last = self.ended >= 2
        if last or not clean:
            self.close()

    def close(self) -> None:
        with self.lock:
            if self.is_closed:
                return
            self.is_closed = True
        self.up.close()
        self.down.close()
        for s in (self.client, self.upstream):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()
        self.proxy._forget(self)


class WanProxy:
    def __init__(self, listen: tuple[str, int], target: tuple[str, int], delay_ms: float = 0.0,
                 jitter_ms: float = 0.0, rate_kbps: float = 0.0, seed: int = 0, max_connections: int = 64,
                 max_queue_bytes: int = 8 << 20):
        if delay_ms < 0 or jitter_ms < 0 or rate_kbps < 0:
            raise ValueError("delay, jitter and rate must be >= 0")
        if max_connections < 1 or max_queue_bytes < 65536:
            raise ValueError("max_connections must be >= 1 and max_queue_bytes >= 65536")
        self.max_connections, self.max_queue_bytes = int(max_connections), int(max_queue_bytes)
        self.target = target
        self.delay_ms, self.jitter_ms = float(delay_ms), float(jitter_ms)
        self.rate_bps = float(rate_kbps) * 1000.0
        self.rng = random.Random(seed)
        self.lsock = socket.create_server(listen, reuse_port=False)
        self.lsock.settimeout(0.2)
        self.address = self.lsock.getsockname()[:2]
        self.stop_event = threading.Event()
        self.cut_event = threading.Event()
        self.lock = threading.Lock()
        self.conns: list[_Conn] = []
        self.counters = collections.Counter()
        self.thread = threading.Thread(target=self._accept, name="wan-proxy", daemon=True)

    def count(self, name: str, n: int = 1) -> None:
        with self.lock:
            self.counters[name] += n

    def start(self) -> "WanProxy":
        self.thread.start()
        log.info("wan-proxy %s:%d -> %s:%d delay %.0f ms jitter %.0f ms rate %s", *self.address, *self.target,
                 self.delay_ms, self.jitter_ms, f"{self.rate_bps / 1000:.0f} kbit/s" if self.rate_bps else "unlimited")
        return self

    def _accept(self) -> None:
        while not self.stop_event.is_set():
            try:
                client, _ = self.lsock.accept()
            except socket.timeout:
                continue
            except OSError:
                break
            with self.lock:
                full = len(self.conns) >= self.max_connections
            if self.cut_event.is_set() or full:
                client.close()
                self.count("refused")
                if full:
                    log.warning("refused a connection: %d open (--max-connections)", self.max_connections)
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=5)
                upstream.settimeout(None)
            except OSError as exc:
                log.warning("cannot reach %s:%d: %s", *self.target, exc)
                client.close()
                self.count("upstream_errors")
                continue
            client.settimeout(None)
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Conn(self, client, upstream)
            with self.lock:
                self.conns.append(conn)
                self.counters["connections"] += 1
            conn.start()

    @property
    def open_connections(self) -> int:
        with self.lock:
            return len(self.conns)

    def _forget(self, conn: _Conn) -> None:
        with self.lock:
            if conn in self.conns:
                self.conns.remove(conn)

    def _close_all(self) -> None:
        with self.lock:
            conns = list(self.conns)
        for conn in conns:
            conn.close()

    def cut(self) -> None:
        """Drop every connection and refuse new ones (a link outage)."""
        self.cut_event.set()
        self._close_all()
        log.warning("link cut")

    def restore(self) -> None:
        self.cut_event.clear()
        log.warning("link restored")

    def stop(self) -> None:
        self.stop_event.set()
        self._close_all()
        self.lsock.close()
        if self.thread.is_alive():
            self.thread.join(2)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h wan-proxy", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="SIGUSR1 cuts the link (drops and refuses connections), SIGUSR2 restores it.")
    p.add_argument("--listen", type=_addr, required=True, help="host:port to accept on")
    p.add_argument("--target", type=_addr, required=True, help="host:port to forward to")
    p.add_argument("--delay-ms", type=float, default=0.0, help="one-way delay added to every byte [ms]")
    p.add_argument("--jitter-ms", type=float, default=0.0, help="extra uniform random delay 0..J [ms]")
    p.add_argument("--rate-kbps", type=float, default=0.0, help="bandwidth limit per direction [kbit/s], 0 = none")
    p.add_argument("--seed", type=int, default=0, help="seed of the jitter")
    p.add_argument("--max-connections", type=int, default=64, help="connections open at once; more are refused")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    try:
        proxy = WanProxy(args.listen, args.target, args.delay_ms, args.jitter_ms, args.rate_kbps, args.seed,
                         max_connections=args.max_connections).start()
    except (OSError, ValueError) as exc:
        print(f"t2h wan-proxy: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGUSR1, lambda *_: proxy.cut())
    signal.signal(signal.SIGUSR2, lambda *_: proxy.restore())
    print(f"wan-proxy listening on {proxy.address[0]}:{proxy.address[1]}", flush=True)
    stop.wait()
    proxy.stop()
    log.info("stopped after %s", dict(proxy.counters))
    return 0


if __name__ == "__main__":
    sys.exit(main())
