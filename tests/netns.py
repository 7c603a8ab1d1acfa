"""Real network boundaries for the two-site tests: Linux network namespaces and a Toxiproxy between them.

Three namespaces, named uniquely per run (``t2h-<tag>-robot``, ``-wan``, ``-op``), joined by two
veth pairs created directly inside them (the root namespace's interfaces are never touched):

    robot 10.77.1.2 <-veth-> 10.77.1.1  wan  10.77.2.1 <-veth-> 10.77.2.2 operator

The wan namespace forwards nothing (ip_forward=0): the operator site reaches the robot site only
through a TCP proxy listening in the wan namespace, here Toxiproxy (latency, bandwidth, a dead
link, resets). Processes run inside a namespace with ``ip netns exec``; the test process itself
reaches into one with :meth:`NetLab.call_in` (a helper thread that enters the namespace, so sockets
it opens live there). :meth:`NetLab.down` stops every process this lab started (by PID), then any
process left inside its own namespaces, then deletes the namespaces (and with them the veths).
"""
from __future__ import annotations

import ctypes
import http.client
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Callable

CLONE_NEWNET = 0x40000000
ROBOT_IP, WAN_ROBOT_IP, WAN_OP_IP, OP_IP = "10.77.1.2", "10.77.1.1", "10.77.2.1", "10.77.2.2"
TOXIPROXY_VERSION = "v2.11.0"
TOXIPROXY_MODULE = "github.com/Shopify/toxiproxy/v2/cmd/server"


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


def netns_available() -> str | None:
    """None if namespaces can be made here, else why not."""
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    return None


def toxiproxy_server() -> str | None:
    """Path of Toxiproxy's server binary (``go install``'s ``server``), or None."""
    env = os.environ.get("TOXIPROXY_SERVER")
    if env:
        return env if os.access(env, os.X_OK) else None
    gopath = os.environ.get("GOPATH")
    if not gopath and shutil.which("go"):
        gopath = subprocess.run(["go", "env", "GOPATH"], capture_output=True, text=True, timeout=30).stdout.strip()
    candidate = Path(gopath or Path.home() / "go") / "bin" / "server"
    if not os.access(candidate, os.X_OK):
        return None
    # `server` is a generic name: make sure this one is Toxiproxy's
    r = subprocess.run([str(candidate), "-version"], capture_output=True, text=True, timeout=10)
    return str(candidate) if "toxiproxy" in (r.stdout + r.stderr) else None


class NetLab:
    """The three namespaces of one test run and the processes started in them."""

    def __init__(self, tag: str | None = None):
        self.tag = tag or f"{os.getpid() % 10000:04d}{secrets.token_hex(2)}"
        self.robot, self.wan, self.op = (f"t2h-{self.tag}-{n}" for n in ("robot", "wan", "op"))
        self.procs: list[subprocess.Popen] = []
        self._made: list[str] = []
        self._logs: list = []

    # ---- namespaces ------------------------------------------------------------------------
    def up(self) -> "NetLab":
        for ns in (self.robot, self.wan, self.op):
            _ip("netns", "add", ns)
            self._made.append(ns)
        t = self.tag
        # interface names are at most 15 characters: 3 + 8 (tag) + 1
        _ip("link", "add", f"t2r{t}a", "netns", self.robot, "type", "veth", "peer", "name", f"t2r{t}b",
            "netns", self.wan)
        _ip("link", "add", f"t2o{t}a", "netns", self.op, "type", "veth", "peer", "name", f"t2o{t}b",
            "netns", self.wan)
        for ns, dev, addr in ((self.robot, f"t2r{t}a", ROBOT_IP), (self.wan, f"t2r{t}b", WAN_ROBOT_IP),
                              (self.wan, f"t2o{t}b", WAN_OP_IP), (self.op, f"t2o{t}a", OP_IP)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
        for ns in (self.robot, self.wan, self.op):
            _ip("-n", ns, "link", "set", "lo", "up")
        # the proxy is the only way across: no routing in the middle
        subprocess.run(["ip", "netns", "exec", self.wan, "sysctl", "-qw", "net.ipv4.ip_forward=0"], check=True,
                       capture_output=True, timeout=20)
        return self

    def down(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in reversed(self.procs):
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        for ns in self._made:
            # anything still inside one of our namespaces was started there by this lab
            r = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True, timeout=20)
            for pid in r.stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
        for ns in reversed(self._made):
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True, timeout=20)
        self._made.clear()
        for f in self._logs:
            f.close()
        self._logs.clear()

    def __enter__(self) -> "NetLab":
        try:
            return self.up()
        except BaseException:
            self.down()
            raise

    def __exit__(self, *exc) -> None:
        self.down()

    # ---- processes -------------------------------------------------------------------------
    def popen(self, ns: str, argv: list[str], log_path: Path | None = None, cwd: Path | None = None,
              env: dict | None = None, **kw) -> subprocess.Popen:
        """Start ``argv`` inside namespace ``ns`` (``ip netns exec`` execs it: the PID is the process's)."""
        out = kw.pop("stdout", None)
        if out is None:
            f = open(log_path, "wb") if log_path else subprocess.DEVNULL
            if log_path:
                self._logs.append(f)
            out = f
        full_env = dict(os.environ)
        full_env.update(env or {})
        p = subprocess.Popen(["ip", "netns", "exec", ns, *argv], cwd=cwd, env=full_env, stdout=out,
                             stderr=kw.pop("stderr", subprocess.STDOUT), **kw)
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen, timeout: float = 10.0) -> int:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        return p.returncode

    # ---- the test process inside a namespace -----------------------------------------------
    def call_in(self, ns: str, fn: Callable[[], object]) -> object:
        """Run ``fn`` on a thread that has entered ``ns``: sockets it opens belong to that namespace
        (and stay usable from any thread). Threads it starts inherit the namespace."""
        box: dict = {}

        def run() -> None:
            libc = ctypes.CDLL(None, use_errno=True)
            fd = os.open(f"/run/netns/{ns}", os.O_RDONLY)
            try:
                if libc.setns(fd, CLONE_NEWNET) != 0:
                    box["error"] = OSError(ctypes.get_errno(), f"setns({ns})")
                    return
            finally:
                os.close(fd)
            try:
                box["value"] = fn()
            except BaseException as exc:
                box["error"] = exc

        t = threading.Thread(target=run, name=f"in-{ns}", daemon=True)
        t.start()
        t.join()
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def connect_in(self, ns: str, addr: tuple[str, int], timeout: float = 5.0) -> socket.socket:
        return self.call_in(ns, lambda: socket.create_connection(addr, timeout=timeout))


class Toxiproxy:
    """Toxiproxy's HTTP API (v2), reached inside the namespace the server runs in."""

    def __init__(self, lab: NetLab, ns: str, api: tuple[str, int]):
        self.lab, self.ns, self.api = lab, ns, api

    def _request(self, method: str, path: str, body: dict | None = None) -> dict | list | None:
        sock = self.lab.connect_in(self.ns, self.api)
        conn = http.client.HTTPConnection(*self.api, timeout=10)
        conn.sock = sock
        try:
            conn.request(method, path, body=json.dumps(body) if body is not None else None,
                         headers={"Content-Type": "application/json"})
            resp = conn.getresponse()
            data = resp.read()
            if resp.status >= 300:
                raise RuntimeError(f"toxiproxy {method} {path}: {resp.status} {data[:300]!r}")
            return json.loads(data) if data else None
        finally:
            conn.close()

    def wait_ready(self, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                self._request("GET", "/version")
                return
            except (OSError, RuntimeError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def proxy(self, name: str, listen: str, upstream: str) -> None:
        self._request("POST", "/proxies", {"name": name, "listen": listen, "upstream": upstream, "enabled": True})

    def add(self, proxy: str, name: str, kind: str, stream: str, **attributes) -> None:
        """A toxic on one direction (``upstream``: client -> server, ``downstream``: back)."""
        self._request("POST", f"/proxies/{proxy}/toxics",
                      {"name": name, "type": kind, "stream": stream, "toxicity": 1.0, "attributes": attributes})

    def remove(self, proxy: str, name: str) -> None:
        self._request("DELETE", f"/proxies/{proxy}/toxics/{name}")

    def toxics(self, proxy: str) -> list:
        return self._request("GET", f"/proxies/{proxy}/toxics") or []

    def clear(self, proxy: str) -> None:
        for t in self.toxics(proxy):
            self.remove(proxy, t["name"])


class Probe:
    """Test-side handle of one ``tests.site_probe`` process: its events, its puts and queries."""

    def __init__(self, lab: NetLab, ns: str, root: Path, connect: str, subs: list[str] = (), user: str | None = None,
                 password_file: Path | None = None, config_file: Path | None = None, timeout_s: float = 0.0,
                 log_path: Path | None = None, python: str = "python3"):
        argv = [python, "-m", "tests.site_probe", "--connect", connect, "--timeout-s", str(timeout_s)]
        if user:
            argv += ["--user", user, "--password-file", str(password_file)]
        if config_file:
            argv += ["--config-file", str(config_file)]
        for k in subs:
            argv += ["--sub", k]
        self.lab = lab
        self.lock = threading.Lock()
        self.samples: list[tuple[str, int, bytes]] = []  # (key, recv wall ns, payload)
        self.replies: dict[int, dict] = {}
        self.state: str | None = None  # "connected" / "refused"
        self.error = ""
        self._next_id = 0
        self._err = open(log_path, "wb") if log_path else subprocess.DEVNULL
        self.p = lab.popen(ns, argv, cwd=root, stdout=subprocess.PIPE, stderr=self._err, stdin=subprocess.PIPE)
        self._t = threading.Thread(target=self._read, daemon=True, name="probe-reader")
        self._t.start()

    def _read(self) -> None:
        import base64

        for line in self.p.stdout:
            ev = json.loads(line)
            kind = ev["ev"]
            with self.lock:
                if kind == "sample":
                    self.samples.append((ev["k"], ev["t"], base64.b64decode(ev["p"])))
                elif kind == "reply":
                    self.replies[ev["id"]] = ev
                else:
                    self.state = kind
                    self.error = ev.get("error", "")

    def wait_state(self, timeout: float = 30.0) -> str:
        deadline = time.monotonic() + timeout
        while self.state is None:
            if time.monotonic() > deadline or self.p.poll() is not None and self.state is None:
                time.sleep(0.2)  # the last line may still be in the pipe
                return self.state or f"exited {self.p.poll()}"
            time.sleep(0.02)
        return self.state

    def _send(self, req: dict) -> None:
        self.p.stdin.write((json.dumps(req) + "\n").encode())
        self.p.stdin.flush()

    def put(self, key: str, payload: bytes) -> None:
        import base64

        self._send({"op": "put", "k": key, "p": base64.b64encode(payload).decode()})

    def get(self, key: str, payload: bytes = b"", timeout: float = 1.0) -> int:
        """Send a query; returns its id (the reply lands in ``replies[id]``)."""
        import base64

        self._next_id += 1
        self._send({"op": "get", "id": self._next_id, "k": key, "p": base64.b64encode(payload).decode(),
                    "timeout": timeout})
        return self._next_id

    def of(self, key: str, since_ns: int = 0) -> list[tuple[int, bytes]]:
        """(recv ns, payload) of the samples on ``key`` received at or after ``since_ns``."""
        with self.lock:
            return [(t, p) for k, t, p in self.samples if k == key and t >= since_ns]

    def trim(self, keep: int = 20000) -> None:
        with self.lock:
            if len(self.samples) > keep:
                del self.samples[:-keep]

    def close(self) -> None:
        if self.p.poll() is None:
            try:
                self._send({"op": "quit"})
                self.p.stdin.close()
            except (BrokenPipeError, OSError):
                pass
        self.lab.stop(self.p, timeout=10)
        self._t.join(5)  # the reader ends at the pipe's end
        for f in (self.p.stdout, self.p.stdin):
            try:
                f.close()
            except OSError:
                pass
        if self._err is not subprocess.DEVNULL:
            self._err.close()
