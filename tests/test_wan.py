"""Remote teleoperation over a WAN, rehearsed on loopback with ``t2h wan-proxy`` (no root needed).

Two sites, each with its own ``t2h router`` configured by deploy/zenoh-robot.json5 and
deploy/zenoh-operator.json5 (mutual TLS, user/password, access control; certificates and
passwords from ``t2h certs``), linked through ``t2h wan-proxy`` adding a one-way delay with jitter.
The robot site runs the commander (kinematic); the operator site plays the Quest bridge
(controller state out) and watches the robot state. Checked: commands cross the link and move the
arm; robot state comes back one delay later; cutting the link stops the arm by the commander's
watchdog; the routers reconnect when the link is restored. tests/test_sites.py does the same
across real network namespaces through Toxiproxy, with every service of both sites.
"""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, Header, RobotState
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.service import open_session
from t2h.services.tools import certs
from t2h.services.tools.wanproxy import WanProxy

from .util import ROOT, Collector, Proc, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]
DELAY_MS, JITTER_MS = 40.0, 10.0
WATCHDOG_MS = 300


def site_configs(tmp: Path) -> tuple[Path, Path, Path]:
    """Certificates and passwords from ``t2h certs``, and the two deploy/ router files pointing at them."""
    d = tmp / "certs"
    certs.make_all(d, ["localhost", "127.0.0.1"])
    out = []
    for site in ("robot", "operator"):
        f = tmp / f"zenoh-{site}.json5"
        f.write_text((ROOT / "deploy" / f"zenoh-{site}.json5").read_text().replace("/etc/t2h/certs", str(d)))
        out.append(f)
    return d, out[0], out[1]


class Operator:
    """Publishes the right hand's controller state at 72 Hz, like the bridge does."""

    def __init__(self, session, robot="panda"):
        self.pub = session.declare_publisher(keys.controller_state(robot, "right"), **keys.CONTROL.publisher_kwargs())
        self.a, self.lin = False, (0.0, 0.0, 0.0)
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        seq = 0
        while not self.stop.wait(1 / 72):
            msg = ControllerState(header=Header(seq=seq, stamp_ns=time.time_ns(), source="wan_test"), hand="right",
                                  linear_mps=self.lin, button_a=self.a)
            self.pub.put(msg.encode())
            seq += 1

    def close(self):
        self.stop.set()
        self.t.join(2)
        self.pub.undeclare()


def test_teleoperation_across_two_routers_over_mtls_with_delay(tmp_path):
    d, robot_cfg, op_cfg = site_configs(tmp_path)
    robot_tcp, robot_tls, op_tcp = free_port(), free_port(), free_port()
    procs: list[Proc] = []
    sessions = []
    proxy = op = None
    robot_env = {"T2H_ZENOH__USER": "robot", "T2H_ZENOH__PASSWORD_FILE": str(d / "robot.password")}
    try:
        procs.append(Proc(["router", "--set", f'router.listen=["tcp/127.0.0.1:{robot_tcp}","tls/127.0.0.1:{robot_tls}"]',
                           "--set", f'router.config_file="{robot_cfg}"'], log_path=tmp_path / "robot-router.log"))
        proxy = WanProxy(("127.0.0.1", 0), ("127.0.0.1", robot_tls), DELAY_MS, JITTER_MS, seed=1).start()
        procs.append(Proc(["router", "--set", f'router.listen=["tcp/127.0.0.1:{op_tcp}"]',
                           "--set", f'router.connect=["tls/localhost:{proxy.address[1]}"]',
                           "--set", f'router.config_file="{op_cfg}"', "--set", "router.user=operator",
                           "--set", f'router.password_file="{d / "operator.password"}"'],
                          log_path=tmp_path / "operator-router.log"))
        # Over a WAN the watchdog must exceed the worst one-way delay plus jitter (docs/deployment.md);
        # 300 ms also keeps a loaded CI machine's scheduling hiccups from tripping it.
        procs.append(Proc(["commander", "--set", f'zenoh.connect=["tcp/127.0.0.1:{robot_tcp}"]',
                           "--set", f"commander.safety.watchdog_timeout_ms={WATCHDOG_MS}"],
                          env=robot_env, log_path=tmp_path / "commander.log"))
        robot_side = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{robot_tcp}"], user="robot",
                                              password_file=str(d / "robot.password")))
        operator_side = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{op_tcp}"], user="operator",
                                                 password_file=str(d / "operator.password")))
        sessions += [robot_side, operator_side]
        at_robot = Collector(robot_side, keys.robot_state("panda"), RobotState, clock=time.time_ns)
        at_operator = Collector(operator_side, keys.robot_state("panda"), RobotState, clock=time.time_ns)
        # robot state crosses the TLS link through the proxy
        wait_until(lambda: at_operator.count(), timeout=40, what="robot state at the operator site")
        assert proxy.counters["connections"] >= 1 and proxy.counters["bytes"] > 0
        # the operator router says which router it is linked to (the robot site's, by its id)
        # (a router routes before zenoh.open has returned to it: its "listening" line may come later)
        robot_zid = wait_until(lambda: re.search(r"router (\w+) listening on", procs[0].output()), timeout=10,
                               what="the robot router's listening line").group(1)
        wait_until(lambda: f"linked to router {robot_zid}" in procs[1].output(), timeout=10,
                   what="the operator router logging its link")
        time.sleep(1.0)
        lat_ms = sorted((rx - st.header.stamp_ns) / 1e6 for rx, st in list(at_operator.items)[-50:])
        assert lat_ms[len(lat_ms) // 2] >= DELAY_MS  # one link delay at least
        assert lat_ms[len(lat_ms) // 2] < DELAY_MS + JITTER_MS + 150
        # the operator drives the arm from across the link
        op = Operator(operator_side)
        wait_until(lambda: at_robot.last().last_command_age_ms is not None and at_robot.last().last_command_age_ms < 100,
                   timeout=20, what="controller state reaching the commander")  # A released first (mapping rule)
        x0 = at_robot.last().position_m[0]
        op.a, op.lin = True, (0.05, 0.0, 0.0)
        wait_until(lambda: at_robot.last().position_m[0] > x0 + 0.01, timeout=20,
                   what=f"arm moving along +x (last state: {at_robot.last()})")
        assert at_robot.last().mode == "teleop"
        # link outage while the deadman is held: the commander's watchdog stops the arm
        proxy.cut()
        t_cut = time.monotonic()
        wait_until(lambda: at_robot.last().mode == "watchdog", timeout=10, what="watchdog after the cut")
        stopped_after = time.monotonic() - t_cut
        wait_until(lambda: all(abs(v) < 1e-9 for v in at_robot.last().linear_mps), timeout=5, what="zero twist")
        assert stopped_after < WATCHDOG_MS / 1000 + 1.0  # watchdog + deceleration, on a loaded machine
        x_stop = at_robot.last().position_m[0]
        wait_until(lambda: f"link to router {robot_zid} lost" in procs[1].output(), timeout=30,
                   what="the operator router logging the lost link")
        time.sleep(0.5)
        assert abs(at_robot.last().position_m[0] - x_stop) < 1e-6  # stays stopped
        # the link comes back: routers reconnect and teleoperation resumes
        proxy.restore()
        n = at_operator.count()
        wait_until(lambda: at_operator.count() > n + 10, timeout=40, what="robot state across the restored link")
        wait_until(lambda: procs[1].output().count(f"linked to router {robot_zid}") == 2, timeout=10,
                   what="the operator router logging the link again")
        op.a = False  # after a watchdog stop the deadman must be pressed again (mapping rule)
        wait_until(lambda: at_robot.last().last_command_age_ms is not None and at_robot.last().last_command_age_ms < 100,
                   timeout=20, what="controller state reaching the commander again")
        time.sleep(0.3)
        op.a = True
        wait_until(lambda: at_robot.last().mode == "teleop", timeout=20, what="teleop after the link is restored")
        wait_until(lambda: at_robot.last().position_m[0] > x_stop + 0.005, timeout=20, what="arm moving again")
        assert all(p.alive() for p in procs)
    finally:
        if op is not None:
            op.close()
        for s in sessions:
            s.close()
        codes = [p.stop() for p in reversed(procs)]
        if proxy is not None:
            proxy.stop()
    assert codes[0] == 0  # commander exited cleanly on SIGTERM


def test_wan_proxy_cli_delays_and_stops_on_sigterm(tmp_path):
    import socket
    echo = socket.create_server(("127.0.0.1", 0))
    port = echo.getsockname()[1]

    def serve():
        conn, _ = echo.accept()
        with conn:
            while data := conn.recv(1024):
                conn.sendall(data)

    threading.Thread(target=serve, daemon=True).start()
    listen = free_port()
    p = subprocess.Popen([sys.executable, "-m", "t2h", "wan-proxy", "--listen", f"127.0.0.1:{listen}",
                          "--target", f"127.0.0.1:{port}", "--delay-ms", "50"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        wait_until(lambda: "wan-proxy listening on" in p.stdout.readline(), timeout=20, what="the proxy's ready line")
        with socket.create_connection(("127.0.0.1", listen), timeout=5) as c:
            t0 = time.monotonic()
            c.sendall(b"ping")
            assert c.recv(16) == b"ping"
            rtt = time.monotonic() - t0
        assert rtt >= 0.1  # 50 ms each way
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
        p.stdout.close()
        echo.close()


def test_wan_proxy_forgets_ended_connections_and_refuses_beyond_its_bound():
    """A connection whose two sides have ended is closed and forgotten (no sockets kept for the
    proxy's lifetime); more than ``max_connections`` at once are refused; a slow reader's queue
    stays bounded (the reader stops reading, the sender blocks)."""
    import socket
    echo = socket.create_server(("127.0.0.1", 0))
    echo.settimeout(5)
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            try:
                conn, _ = echo.accept()
            except OSError:
                return
            threading.Thread(target=_echo, args=(conn,), daemon=True).start()

    def _echo(conn):
        with conn:
            try:
                while data := conn.recv(65536):
                    conn.sendall(data)
            except OSError:
                pass

    threading.Thread(target=serve, daemon=True).start()
    proxy = WanProxy(("127.0.0.1", 0), echo.getsockname()[:2], max_connections=3, max_queue_bytes=65536).start()
    try:
        clients = [socket.create_connection(proxy.address, timeout=5) for _ in range(3)]
        for c in clients:
            c.sendall(b"x")
            assert c.recv(1) == b"x"
        assert proxy.open_connections == 3
        # the fourth is accepted by the kernel, then closed by the proxy without a byte
        extra = socket.create_connection(proxy.address, timeout=5)
        assert extra.recv(1) == b""
        extra.close()
        wait_until(lambda: proxy.counters["refused"] == 1, timeout=5, what="the refusal counted")
        for c in clients:
            c.close()
        wait_until(lambda: proxy.open_connections == 0, timeout=10, what="ended connections forgotten")
        # a client that sends and never reads: the echo's answers fill the proxy's bounded queue,
        # the proxy stops reading from the echo, the echo stops reading from the proxy, and the
        # client's own send blocks (TCP backpressure, not an unbounded buffer in the proxy)
        slow = socket.create_connection(proxy.address, timeout=5)
        slow.settimeout(3)
        sent = 0
        with pytest.raises(socket.timeout):
            while sent < 512 << 20:
                sent += slow.send(b"y" * 65536)
        assert sent < 256 << 20, f"{sent} bytes accepted: nothing pushed back"
        with proxy.lock:
            queued = [p.queued_bytes for conn in proxy.conns for p in (conn.up, conn.down)]
        assert max(queued) <= 65536 + 65536, queued  # the bound plus one read
        slow.close()
        wait_until(lambda: proxy.open_connections == 0, timeout=10, what="the slow connection forgotten")
    finally:
        stop.set()
        proxy.stop()
        echo.close()
