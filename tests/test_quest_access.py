"""The headset port is not an open door: ``t2h quest-bridge`` as a real process, apps played by
``tests.quest_client`` over TCP, the operator's commands run as ``t2h quest-bridge pair | takeover |
status`` processes through a real Zenoh router.

- a second headset that streams cannot take the controls from the one driving;
- sockets that only send keepalives (8 of them: every slot) cannot lock the real app out;
- a connection that only registers a control topic does not interrupt the controller stream;
- an address that is not allowed is refused (the app is told why) until the operator pairs it;
  the pairing survives a restart of the bridge; unpairing closes its connection;
- the operator's explicit takeover hands the controls over (a new session id).

Other headsets on this machine connect from other loopback addresses (127.0.0.2...); the tests
that need an unknown address turn ``allow_loopback`` off and allow 127.0.0.1 only.
"""
from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState

from .quest_client import KEEPALIVE, QuestClient, command_frame
from .util import ROOT, Collector, Proc, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]
ROBOT = "panda"
WAIT = 20.0
STARTUP = 60.0
ONLY_127_0_0_1 = ("quest_bridge.allow_loopback=false", 'quest_bridge.allow=["127.0.0.1"]')


class Bridge:
    def __init__(self, router: str, tmp_path, *sets: str, port: int | None = None):
        self.router, self.port = router, port or free_port()
        args = ["quest-bridge", "--set", f'zenoh.connect=["{router}"]', "--set", f"quest_bridge.port={self.port}",
                "--set", 'quest_bridge.host="127.0.0.1"']
        for s in sets:
            args += ["--set", s]
        self.log = tmp_path / f"bridge-{self.port}-{time.monotonic_ns()}.log"
        self.proc = Proc(args, log_path=self.log)
        self.clients: list[QuestClient] = []

    def client(self, **kw) -> QuestClient:
        def attempt():
            if not self.proc.alive():
                raise AssertionError(f"quest-bridge exited early:\n{self.proc.output()}")
            try:
                return QuestClient("127.0.0.1", self.port, **kw).connect()
            except (OSError, EOFError):
                return None
        c = wait_until(attempt, STARTUP, interval=0.05, what="the bridge's TCP port")
        self.clients.append(c)
        return c

    def cli(self, *args: str) -> subprocess.CompletedProcess:
        """``t2h quest-bridge <args>`` against this bridge's router."""
        return subprocess.run([sys.executable, "-m", "t2h", "quest-bridge", *args, "--set",
                               f'zenoh.connect=["{self.router}"]', "--timeout-s", "10"],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)

    def stop(self) -> int:
        for c in self.clients:
            c.close()
        return self.proc.stop()


@pytest.fixture
def bridges(router, tmp_path):
    made: list[Bridge] = []

    def start(*sets: str, port: int | None = None) -> Bridge:
        b = Bridge(router, tmp_path, *sets, port=port)
        made.append(b)
        return b
    yield start
    for b in made:
        b.stop()


@pytest.fixture
def right(zsession):
    col = Collector(zsession, keys.controller_state(ROBOT, "right"), ControllerState)
    yield col
    col.close()


def drives(col: Collector, index: float, what: str) -> ControllerState:
    """Wait for a published state with this index trigger (that app drives); return it."""
    return wait_until(lambda: next((m for _, m in reversed(col.items) if m.index_trigger == index), None), WAIT,
                      what=what)


def streaming_app(b: Bridge, index: float, **kw) -> QuestClient:
    c = b.client(hands=("right",), **kw)
    c.set_inputs("right", index=index)
    c.start_stream(72.0)
    return c


class KeepaliveSocket:
    """A socket that reads the handshake and then sends an 8-byte keepalive every ``every_s``: no app."""

    def __init__(self, port: int, every_s: float = 5.0, source: str = "127.0.0.1"):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT, source_address=(source, 0))
        self.sock.recv(4096)  # the handshake
        self.sock.sendall(KEEPALIVE)
        self.closed = threading.Event()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, args=(every_s,), daemon=True)
        self._t.start()

    def _run(self, every_s: float) -> None:
        self.sock.settimeout(0.1)
        next_ka = time.monotonic() + every_s
        while not self._stop.is_set():
            try:
                if not self.sock.recv(4096):
                    break
            except socket.timeout:
                pass
            except OSError:
                break
            if time.monotonic() >= next_ka:
                try:
                    self.sock.sendall(KEEPALIVE)
                except OSError:
                    break
                next_ka += every_s
        self.closed.set()

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.sock.close()


def read_refusal(port: int, source: str) -> list[tuple[str, bytes]]:
    """Connect from ``source`` and read every frame until the server closes (a refused app's view)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=WAIT, source_address=(source, 0))
    buf = b""
    try:
        while True:
            try:
                chunk = s.recv(4096)
            except ConnectionResetError:
                break
            if not chunk:
                break
            buf += chunk
    finally:
        s.close()
    frames = []
    while len(buf) >= 8:
        (n,) = struct.unpack_from("<I", buf)
        (m,) = struct.unpack_from("<I", buf, 4 + n)
        frames.append((buf[4:4 + n].decode(), buf[8 + n:8 + n + m]))
        buf = buf[8 + n + m:]
    return frames


# ------------------------------------------------------------------------------------------------


def test_a_second_headset_cannot_take_the_controls(bridges, right):
    b = bridges()
    first = streaming_app(b, 0.25)
    drives(right, 0.25, "the first app drives")
    session = right.last().session
    second = streaming_app(b, 0.75, source="127.0.0.2")  # another headset, streaming valid input too
    t = time.monotonic()
    wait_until(lambda: second.ticks >= 216, WAIT, what="three seconds of the second headset's stream")
    window = right.since(t)
    assert len(window) >= 100
    assert {(m.index_trigger, m.session) for m in window} == {(0.25, session)}, "only the first app drives"
    st = b.cli("status")
    assert st.returncode == 0, st.stderr
    assert "DRIVES" in st.stdout and st.stdout.count("streaming for") == 2
    first.close()


def test_keepalive_sockets_cannot_lock_the_real_app_out(bridges, right):
    """Every slot (max_connections = 8) held by a socket sending a keepalive every 5 s: the app gets in."""
    b = bridges()
    wait_until(lambda: b.proc.alive() and b.cli("status").returncode == 0, STARTUP, what="the bridge answers")
    holders = [KeepaliveSocket(b.port) for _ in range(8)]
    try:
        time.sleep(0.5)
        assert not any(h.closed.is_set() for h in holders)  # all eight hold a slot
        app = streaming_app(b, 0.5)
        drives(right, 0.5, "the real app drives")
        assert sum(h.closed.is_set() for h in holders) == 1  # one keepalive-only socket gave its slot up
        # the app's connection drops (Wi-Fi) while seven keepalive sockets hold on; it comes back
        app.close()
        t = time.monotonic()
        app2 = streaming_app(b, 0.625)
        drives(right, 0.625, "the app drives again after its reconnect")
        print(f"reconnect -> driving again in {(time.monotonic() - t) * 1000:.0f} ms")
        # a new keepalive socket now takes the slot of another keepalive socket, never the app's
        extra = KeepaliveSocket(b.port)
        holders.append(extra)
        t = time.monotonic()
        wait_until(lambda: len(right.since(t)) >= 50, WAIT, what="the app keeps driving")
        assert not app2.closed and {m.index_trigger for m in right.since(t)} == {0.625}
    finally:
        for h in holders:
            h.close()


def test_a_register_only_connection_does_not_stop_the_controller_stream(bridges, right):
    b = bridges()
    app = streaming_app(b, 0.25)
    drives(right, 0.25, "the app drives")
    session = right.last().session
    t0_ns, ticks0 = time.time_ns(), app.ticks
    squatter = socket.create_connection(("127.0.0.1", b.port), timeout=WAIT)
    try:
        squatter.recv(4096)
        squatter.sendall(KEEPALIVE + command_frame("__publish", {
            "topic": "q2r_right_hand_inputs", "message_name": "quest2ros/OVR2ROSInputs", "queue_size": 10,
            "latch": False}))
        time.sleep(3.0)  # it says nothing more
        ticks = app.ticks - ticks0
        time.sleep(0.2)  # the last samples in flight
        states = [m for _, m in right.items if m.header.stamp_ns >= t0_ns]
        stamps = [m.header.stamp_ns for m in states]
        gaps_ms = [(b_ - a_) / 1e6 for a_, b_ in zip(stamps, stamps[1:])]
        assert {m.session for m in states} == {session}
        # every sample the app sent meanwhile drove the robot (two states per tick: twist and inputs;
        # the first and last ticks of the window may fall outside it)
        assert len(states) >= 2 * ticks - 4, (len(states), ticks)
        print(f"controller stream while a connection only registered: {len(states)} states for {ticks} app ticks "
              f"in 3 s, largest gap {max(gaps_ms):.1f} ms")
    finally:
        squatter.close()


def test_an_unknown_address_is_refused_until_paired(bridges, right):
    b = bridges(*ONLY_127_0_0_1)
    drive_ok = streaming_app(b, 0.125)  # 127.0.0.1 is allowed
    drives(right, 0.125, "the allowed app drives")
    frames = read_refusal(b.port, "127.0.0.2")
    assert [d for d, _ in frames] == ["__handshake", "__error"]
    text = json.loads(frames[1][1])["text"]
    assert "127.0.0.2 is not paired" in text and "t2h quest-bridge pair 127.0.0.2" in text
    st = b.cli("pair")
    assert st.returncode == 0 and "127.0.0.2" in st.stdout and "pending pairing requests" in st.stdout, st.stdout
    assert "127.0.0.1" in st.stdout and "paired: none" in st.stdout
    wait_until(lambda: "refused 127.0.0.2" in b.proc.output(), WAIT, what="the refusal logged")
    # the operator confirms on the robot side; the headset's next attempt gets in
    st = b.cli("pair", "127.0.0.2")
    assert st.returncode == 0 and "paired 127.0.0.2 (it had asked)" in st.stdout, st.stdout + st.stderr
    paired = b.client(hands=("right",), source="127.0.0.2")
    paired.send_inputs("right", index=0.0)
    assert not paired.wait_closed(1.0)
    # kept across a restart of the bridge
    drive_ok.close()
    paired.close()
    b.stop()
    b2 = bridges(*ONLY_127_0_0_1, port=b.port)
    again = b2.client(hands=("right",), source="127.0.0.2")
    assert not again.wait_closed(1.0)
    assert read_refusal(b2.port, "127.0.0.3")[-1][0] == "__error"  # still nobody else
    # unpairing closes its connection
    st = b2.cli("pair", "--remove", "127.0.0.2")
    assert st.returncode == 0 and "unpaired 127.0.0.2" in st.stdout, st.stdout + st.stderr
    assert again.wait_closed(WAIT)
    assert read_refusal(b2.port, "127.0.0.2")[-1][0] == "__error"


def test_explicit_takeover(bridges, right):
    b = bridges()
    streaming_app(b, 0.25)
    first = drives(right, 0.25, "the first app drives")
    streaming_app(b, 0.75, source="127.0.0.2")
    time.sleep(1.0)
    assert right.last().index_trigger == 0.25
    st = b.cli("takeover", "127.0.0.2")
    assert st.returncode == 0 and "took the controls from connection" in st.stdout, st.stdout + st.stderr
    second = drives(right, 0.75, "the second app drives after the takeover")
    assert second.session != first.session  # the commander re-arms: deadman again
    t = time.monotonic()
    wait_until(lambda: len(right.since(t)) >= 50, WAIT, what="a window of states")
    assert {m.index_trigger for m in right.since(t)} == {0.75}
    bad = b.cli("takeover", "999")
    assert bad.returncode == 1 and "refused: no connection 999" in bad.stdout
