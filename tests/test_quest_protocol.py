"""The ROS-TCP-Endpoint server alone (``services.command.rostcp``), over real loopback sockets.

The app side is :mod:`tests.quest_client` (written from the protocol description) or raw sockets
for the frames no well-behaved app would send.
"""
from __future__ import annotations

import json
import logging
import socket
import struct
import threading
import time

import pytest

from t2h.services.command.quest_bridge import ros1, rostcp
from t2h.services.command.quest_bridge.rostcp import (
    Connected,
    Data,
    Disconnected,
    Registered,
    RosTcpServer,
    ServerConfig,
    Unregistered,
)

from .quest_client import KEEPALIVE, QuestClient, command_frame, frame, pack_ovr2ros_inputs, pack_twist
from .util import wait_until

pytestmark = pytest.mark.timeout(120)
LOGGER = "t2h.quest-bridge.rostcp"
WAIT = 15.0  # generous: a loaded 2-core machine


class Events:
    """Accumulates the server's events (the consumer's side) and waits for them."""

    def __init__(self, server: RosTcpServer):
        self.server = server
        self.items: list = []

    def poll(self) -> list:
        self.items += self.server.events()
        return self.items

    def of(self, kind, conn: int | None = None) -> list:
        return [e for e in self.poll() if isinstance(e, kind) and (conn is None or e.conn == conn)]

    def wait(self, kind, n: int = 1, conn: int | None = None, what: str = "") -> list:
        return wait_until(lambda: len(self.of(kind, conn)) >= n and self.of(kind, conn), WAIT,
                          what=what or f"{n} {kind.__name__} event(s)")


def make_server(**kw) -> RosTcpServer:
    cfg = dict(host="127.0.0.1", port=0, frame_timeout_s=0.5, idle_timeout_s=30.0)
    cfg.update(kw)
    return RosTcpServer(ServerConfig(**cfg)).start()


@pytest.fixture
def server():
    s = make_server(advertised=(("q2r_right_hand_haptic_feedback", "quest2ros/OVR2ROSHapticFeedback"),))
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture
def events(server):
    return Events(server)


@pytest.fixture
def clients():
    made: list = []
    yield made
    for c in made:
        c.close()


def connect(server, clients, **kw) -> QuestClient:
    c = QuestClient("127.0.0.1", server.port, **kw).connect()
    clients.append(c)
    return c


def raw(server) -> socket.socket:
    """A raw connection whose handshake has been read (and checked)."""
    s = socket.create_connection(("127.0.0.1", server.port), timeout=WAIT)
    dest, payload = read_frame(s)
    assert dest == "__handshake"
    return s


def read_frame(s: socket.socket) -> tuple[str, bytes]:
    def exact(n):
        buf = b""
        while len(buf) < n:
            chunk = s.recv(n - len(buf))
            if not chunk:
                raise EOFError
            buf += chunk
        return buf
    (n,) = struct.unpack("<I", exact(4))
    dest = exact(n).decode()
    (m,) = struct.unpack("<I", exact(4))
    return dest, exact(m)


def closed_by_server(s: socket.socket, timeout: float = WAIT) -> bool:
    """True once the server closed ``s`` (EOF or reset); False if it stays open for ``timeout``."""
    s.settimeout(timeout)
    try:
        while True:
            if not s.recv(65536):
                return True
    except (ConnectionResetError, BrokenPipeError):
        return True
    except socket.timeout:
        return False


def served(server, clients, events) -> None:
    """A fresh app can still connect, register and publish: the server is healthy."""
    c = connect(server, clients, hands=("right",))
    conn = events.wait(Connected)[-1].conn
    c.send_inputs("right", lower=True, index=0.75)
    got = wait_until(lambda: [e for e in events.of(Data, conn) if e.topic == "q2r_right_hand_inputs"], WAIT,
                     what="data from a new app")
    assert got[-1].msg.press_index == 0.75 and got[-1].msg.button_lower is True


# ------------------------------------------------------------------------------------------------
# the normal conversation
# ------------------------------------------------------------------------------------------------


def test_handshake_comes_first_and_unprompted(server):
    s = socket.create_connection(("127.0.0.1", server.port), timeout=WAIT)
    try:
        dest, payload = read_frame(s)  # we have sent nothing yet
        assert dest == "__handshake"
        body = json.loads(payload)
        assert body["version"] == "v0.7.0"
        assert isinstance(body["metadata"], str)  # a JSON string inside the JSON
        assert json.loads(body["metadata"]) == {"protocol": "ROS1"}
    finally:
        s.close()


def test_registrations_and_decoded_data(server, events, clients):
    c = connect(server, clients)
    conn = events.wait(Connected)[0].conn
    want = len(c.publications()) + len(c.subscriptions())
    regs = events.wait(Registered, want, conn)
    assert {(r.kind, r.topic, r.message_name) for r in regs} == (
        {("publish", t, m) for t, m in c.publications()} | {("subscribe", t, m) for t, m in c.subscriptions()})
    info = {i.conn: i for i in server.connections()}[conn]
    assert info.publishes["q2r_left_hand_twist"] == "geometry_msgs/Twist"
    assert info.subscribes["q2r_right_hand_haptic_feedback"] == "quest2ros/OVR2ROSHapticFeedback"

    c.send_inputs("left", lower=True, upper=False, stick=(0.5, -1.0), index=0.25, middle=1.0)
    c.send_twist("right", (0.5, -1.0, 2.0), (0.0, 0.25, -0.5))
    c.send_pose("right", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), seq=4, frame_id="world")
    data = events.wait(Data, 3, conn)
    by_topic = {d.topic: d for d in data}
    assert by_topic["q2r_left_hand_inputs"].msg == ros1.OVR2ROSInputs(False, True, 0.5, -1.0, 0.25, 1.0)
    assert by_topic["q2r_right_hand_twist"].msg == ros1.Twist((0.5, -1.0, 2.0), (0.0, 0.25, -0.5))
    pose = by_topic["q2r_right_hand_pose"].msg
    assert pose.position == (1.0, 2.0, 3.0) and pose.header.seq == 4 and pose.header.frame_id == "world"
    assert all(d.message_name for d in data)
    assert abs(data[0].stamp_ns - time.time_ns()) < 5e9
    assert c.errors() == []


def test_paper_app_messages(server, events, clients):
    c = connect(server, clients, app="paper")
    conn = events.wait(Connected)[0].conn
    events.wait(Registered, 4, conn)
    c.send_buttons(rh_one_a=True, rh_st=0.5, lh_four_y=True, lh_lt=0.25)
    c.send_hand_vel("right", (0.5, 0.0, -0.25), (1.0, 0.0, 0.0))
    data = events.wait(Data, 2, conn)
    assert data[0].msg == ros1.OVRButtons(rh_one_a=True, rh_st=0.5, lh_four_y=True, lh_lt=0.25)
    assert data[1].msg == ros1.OVRHandPosRotVel(0.5, 0.0, -0.25, 1.0, 0.0, 0.0)
    server.send(conn, "haptic_feedback", ros1.HapticFeedback(0.5, 1.0, "right").serialize())
    got = wait_until(lambda: c.haptics(), WAIT, what="haptic frame")
    assert (got[0].hand, got[0].frequency, got[0].amplitude, got[0].topic) == ("right", 0.5, 1.0, "haptic_feedback")


def test_frames_to_the_app_use_its_exact_topic(server, events, clients):
    c = connect(server, clients, hands=("right",))
    conn = events.wait(Connected)[0].conn
    events.wait(Registered, 4, conn)
    for amp in (0.25, 0.5, 1.0, 0.0):
        assert server.send(conn, "q2r_right_hand_haptic_feedback", ros1.OVR2ROSHapticFeedback(1.0, amp).serialize())
    got = wait_until(lambda: len(c.haptics()) >= 4 and c.haptics(), WAIT, what="4 haptic frames")
    assert [h.amplitude for h in got] == [0.25, 0.5, 1.0, 0.0]
    assert all(h.hand == "right" and h.topic == "q2r_right_hand_haptic_feedback" for h in got)
    assert c.errors() == []
    assert server.send(999, "x", b"") is True  # unknown connection: queued, then dropped quietly
    served(server, clients, events)


def test_keepalives_unknown_commands_and_services_are_ignored(server, events, clients, caplog):
    c = connect(server, clients, hands=("right",))
    conn = events.wait(Connected)[0].conn
    events.wait(Registered, 4, conn)
    for _ in range(50):
        c.send_keepalive()
    c.send_command("__no_such_command", {"x": 1})
    c.send_command("__handshake", {"version": "v0.7.0", "metadata": "{}"})
    c.send_command("__ros_service", {"topic": "some_srv", "message_name": "std_srvs/Trigger"})
    c.send_command("__unity_service", {"topic": "unity_srv", "message_name": "std_srvs/Trigger"})
    c.send_command("__request", {"srv_id": 1})
    c.send_frame("some_srv", b"\x01\x02\x03")  # the service request body: skipped, not decoded
    c.send_command("__response", {"srv_id": 2})
    c.send_frame("unity_srv", b"\xff" * 5)
    c.send_inputs("right", index=0.5)
    d = wait_until(lambda: events.of(Data, conn), WAIT, what="data after the noise")
    assert len(d) == 1 and d[0].msg.press_index == 0.5
    assert not events.of(Disconnected)
    counters = server.counters.snapshot()
    assert counters["keepalives"] >= 50
    assert counters["unknown_commands"] == 1
    assert counters["service_frames_skipped"] == 2
    assert counters["protocol_errors"] == 0


def test_topic_list_and_removals(server, events, clients):
    c = connect(server, clients, hands=("left",))
    conn = events.wait(Connected)[0].conn
    events.wait(Registered, 4, conn)
    tl = c.topic_list()
    pairs = dict(zip(tl["topics"], tl["types"]))
    assert len(tl["topics"]) == len(tl["types"])
    assert pairs["q2r_right_hand_haptic_feedback"] == "quest2ros/OVR2ROSHapticFeedback"  # advertised
    assert pairs["q2r_left_hand_twist"] == "geometry_msgs/Twist"                        # the app's own
    assert pairs["q2r_left_hand_inputs"] == "quest2ros/OVR2ROSInputs"
    c.send_command("__remove_subscriber", {"topic": "q2r_left_hand_haptic_feedback"})
    c.send_command("__remove_publisher", {"topic": "q2r_left_hand_twist"})
    un = events.wait(Unregistered, 2, conn)
    assert {(u.kind, u.topic) for u in un} == {("subscribe", "q2r_left_hand_haptic_feedback"),
                                             ("publish", "q2r_left_hand_twist")}
    assert "q2r_left_hand_twist" not in c.topic_list()["topics"]
    # data on a topic no longer published: dropped, the connection stays
    c.send_twist("left", (1.0, 0.0, 0.0))
    c.send_inputs("left", index=1.0)
    d = wait_until(lambda: events.of(Data, conn), WAIT, what="inputs")
    assert [e.topic for e in d] == ["q2r_left_hand_inputs"]
    assert server.counters.get("unregistered_topic") == 1


def test_data_without_publish_is_dropped_and_logged_once(server, events, clients, caplog):
    caplog.set_level(logging.WARNING, LOGGER)
    c = connect(server, clients, register=False)
    conn = events.wait(Connected)[0].conn
    for _ in range(20):
        c.send_inputs("right", lower=True)
    c.send_command("__publish", {"topic": "q2r_right_hand_inputs", "message_name": "quest2ros/OVR2ROSInputs",
                                 "queue_size": 10, "latch": False})
    c.send_inputs("right", index=0.5)
    d = wait_until(lambda: events.of(Data, conn), WAIT, what="data once registered")
    assert d[0].msg.press_index == 0.5
    assert server.counters.get("unregistered_topic") == 20
    assert sum("without __publish" in r.getMessage() for r in caplog.records) == 1


def test_reregistration_with_a_new_type_is_reported(server, events, clients):
    c = connect(server, clients, register=False)
    conn = events.wait(Connected)[0].conn
    body = {"topic": "q2r_right_hand_inputs", "message_name": "quest2ros/OVR2ROSInputs"}
    c.send_command("__publish", body)
    c.send_command("__publish", body)  # the same again: no new event
    c.send_command("__publish", dict(body, message_name="geometry_msgs/Twist"))
    c.send_frame("q2r_right_hand_inputs", pack_twist((1, 2, 3), (4, 5, 6)))
    d = events.wait(Data, 1, conn)
    assert [r.message_name for r in events.of(Registered, conn)] == ["quest2ros/OVR2ROSInputs", "geometry_msgs/Twist"]
    assert isinstance(d[0].msg, ros1.Twist)


def test_unsupported_message_type_is_dropped_not_fatal(server, events, clients):
    c = connect(server, clients, register=False)
    conn = events.wait(Connected)[0].conn
    c.send_command("__publish", {"topic": "chatter", "message_name": "std_msgs/String"})
    c.send_frame("chatter", b"\x02\x00\x00\x00hi")
    c.send_command("__publish", {"topic": "q2r_right_hand_inputs", "message_name": "quest2ros/OVR2ROSInputs"})
    c.send_inputs("right")
    d = events.wait(Data, 1, conn)
    assert [e.topic for e in d] == ["q2r_right_hand_inputs"]
    assert server.counters.get("unknown_type") == 1


def test_app_stream_at_72_hz(server, events, clients):
    """The app's loop: pose + twist + inputs per hand at 72 Hz; everything arrives, in order."""
    c = connect(server, clients)
    conn = events.wait(Connected)[0].conn
    events.wait(Registered, 8, conn)
    c.set_inputs("right", lower=True, index=0.5)
    c.set_twist("right", (0.125, 0.0, 0.0))
    t0 = time.monotonic()
    c.start_stream(72.0)
    wait_until(lambda: c.ticks >= 72, WAIT, what="72 ticks")
    c.stop_stream()
    elapsed = time.monotonic() - t0
    ticks = c.ticks
    data = wait_until(lambda: len(events.of(Data, conn)) >= ticks * 6 and events.of(Data, conn), WAIT,
                      what="every streamed frame")
    assert len(data) == ticks * 6
    inputs = [d for d in data if d.topic == "q2r_right_hand_inputs"]
    assert len(inputs) == ticks and all(d.msg.press_index == 0.5 for d in inputs)
    stamps = [d.stamp_ns for d in data]
    assert stamps == sorted(stamps)
    rate = ticks / elapsed
    assert 20 < rate < 100, rate  # the client paces itself; the server keeps up (loaded machine: lenient)


# ------------------------------------------------------------------------------------------------
# reconnects and several apps
# ------------------------------------------------------------------------------------------------


def test_reconnects_are_accepted(server, events, clients):
    c = connect(server, clients, hands=("right",))
    first = events.wait(Connected)[0].conn
    events.wait(Registered, 4, first)
    for i in range(3):
        c.reconnect()
        conns = events.wait(Connected, i + 2)
        new = conns[-1].conn
        assert new != first
        events.wait(Registered, 4, new)
        c.send_inputs("right", index=0.25 * (i + 1))
        d = wait_until(lambda: events.of(Data, new), WAIT, what="data after reconnect")
        assert d[-1].msg.press_index == 0.25 * (i + 1)
    gone = events.wait(Disconnected, 3)
    assert all(not g.error for g in gone)
    assert len(server.connections()) == 1
    # an abrupt reset (the headset dropping off Wi-Fi) is just another disconnect
    s = raw(server)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()
    wait_until(lambda: len(events.of(Disconnected)) >= 4, WAIT, what="reset noticed")
    served(server, clients, events)


def test_several_apps_at_once(server, events, clients):
    a = connect(server, clients, hands=("right",))
    b = connect(server, clients, app="paper")
    c = connect(server, clients, hands=("left",))
    conns = [e.conn for e in events.wait(Connected, 3)]
    assert len(set(conns)) == 3
    wait_until(lambda: len(events.of(Registered)) >= 4 + 4 + 4, WAIT, what="all registrations")
    by_peer = {}
    for e in events.of(Registered):
        by_peer.setdefault(e.conn, set()).add(e.topic)
    conn_a = next(k for k, v in by_peer.items() if "q2r_right_hand_inputs" in v)
    conn_b = next(k for k, v in by_peer.items() if "ovr_inputs" in v)
    conn_c = next(k for k, v in by_peer.items() if "q2r_left_hand_inputs" in v)
    a.send_inputs("right", index=0.25)
    b.send_buttons(rh_st=0.5)
    c.send_inputs("left", index=1.0)
    wait_until(lambda: len(events.of(Data)) >= 3, WAIT, what="data from the three apps")
    assert [d.msg.press_index for d in events.of(Data, conn_a)] == [0.25]
    assert [d.msg.rh_st for d in events.of(Data, conn_b)] == [0.5]
    assert [d.msg.press_index for d in events.of(Data, conn_c)] == [1.0]
    # each app gets only what is sent to it
    server.send(conn_a, "q2r_right_hand_haptic_feedback", ros1.OVR2ROSHapticFeedback(1.0, 0.5).serialize())
    server.send(conn_c, "q2r_left_hand_haptic_feedback", ros1.OVR2ROSHapticFeedback(1.0, 0.25).serialize())
    wait_until(lambda: a.haptics() and c.haptics(), WAIT, what="haptics to a and c")
    assert [h.amplitude for h in a.haptics()] == [0.5] and [h.amplitude for h in c.haptics()] == [0.25]
    assert b.haptics() == []
    # one leaving does not disturb the others
    b.close()
    wait_until(lambda: events.of(Disconnected, conn_b), WAIT, what="b gone")
    a.send_inputs("right", index=0.75)
    wait_until(lambda: len(events.of(Data, conn_a)) == 2, WAIT, what="a still served")
    assert {i.conn for i in server.connections()} == {conn_a, conn_c}


def test_connections_over_the_limit_are_refused_others_unaffected(clients):
    server = make_server(max_connections=2)
    try:
        events = Events(server)
        a = connect(server, clients, hands=("right",))
        b = connect(server, clients, hands=("right",))
        events.wait(Connected, 2)
        events.wait(Registered, 8)
        a.send_inputs("right", index=0.5)
        b.send_inputs("right", index=0.5)
        events.wait(Data, 2)  # both stream: neither can be evicted
        s = socket.create_connection(("127.0.0.1", server.port), timeout=WAIT)
        try:
            assert closed_by_server(s)
        finally:
            s.close()
        assert server.counters.get("refused") == 1
        conn_a = events.of(Connected)[0].conn
        a.send_inputs("right", index=1.0)
        events.wait(Data, 1, conn_a)
    finally:
        server.stop()


def test_mute_connections_are_evicted_for_a_new_app(clients, caplog):
    """Sockets that never sent a frame cannot lock the headset out at the connection limit."""
    caplog.set_level(logging.WARNING, LOGGER)
    server = make_server(max_connections=2)
    mute = []
    try:
        events = Events(server)
        mute = [raw(server), raw(server)]  # connected, handshake read, nothing sent
        events.wait(Connected, 2)
        app = connect(server, clients, hands=("right",))
        assert closed_by_server(mute[0]), "the oldest mute connection makes room"
        conn = events.wait(Connected, 3)[-1].conn
        events.wait(Registered, 4, conn)
        app.send_inputs("right", index=0.5)
        events.wait(Data, 1, conn)
        assert server.counters.get("evicted") == 1 and server.counters.get("refused") == 0
        assert not closed_by_server(mute[1], timeout=0.2)  # the other one is left alone
        wait_until(lambda: any("evicted" in r.getMessage() for r in caplog.records), WAIT, what="eviction logged")
    finally:
        for s in mute:
            s.close()
        server.stop()


# ------------------------------------------------------------------------------------------------
# hostile input: that connection is closed and logged, everyone else is still served
# ------------------------------------------------------------------------------------------------


INPUTS_PUB = command_frame("__publish", {"topic": "q2r_right_hand_inputs", "message_name": "quest2ros/OVR2ROSInputs"})

HOSTILE = {
    "destination-length-over-bound": struct.pack("<I", 1025) + b"x" * 16,
    "destination-length-4GB": b"\xff\xff\xff\xff",
    "payload-length-over-bound": struct.pack("<I", 5) + b"topic" + struct.pack("<I", 64 * 1024 + 1),
    "payload-length-4GB": struct.pack("<I", 5) + b"topic" + b"\xff\xff\xff\xff",
    "malformed-json": frame("__subscribe", b'{"topic": "q2r_right_hand_haptic_feedback", '),
    "json-not-an-object": frame("__publish", b'["q2r_right_hand_inputs"]'),
    "json-not-utf8": frame("__publish", b"\xff\xfe{}"),
    "registration-without-topic": command_frame("__subscribe", {"message_name": "quest2ros/OVR2ROSInputs"}),
    "registration-topic-not-a-string": command_frame("__publish", {"topic": 5, "message_name": "x"}),
    "destination-not-utf8": frame("", b"") + struct.pack("<I", 2) + b"\xc3\x28" + struct.pack("<I", 0),
    "payload-too-short": INPUTS_PUB + frame("q2r_right_hand_inputs", pack_ovr2ros_inputs()[:-1]),
    "payload-too-long": INPUTS_PUB + frame("q2r_right_hand_inputs", pack_ovr2ros_inputs() + b"\x00"),
    "twist-as-inputs": INPUTS_PUB + frame("q2r_right_hand_inputs", pack_twist((0, 0, 0), (0, 0, 0))),
    "too-many-registrations": b"".join(
        command_frame("__publish", {"topic": f"t{i}", "message_name": "geometry_msgs/Twist"}) for i in range(65)),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_hostile_frame_closes_only_that_connection(name, server, events, clients, caplog):
    caplog.set_level(logging.WARNING, LOGGER)
    good = connect(server, clients, hands=("right",))
    good_conn = events.wait(Connected)[0].conn
    events.wait(Registered, 4, good_conn)
    bad = raw(server)
    try:
        bad.sendall(HOSTILE[name])
        assert closed_by_server(bad), "the server kept a hostile connection open"
    finally:
        bad.close()
    gone = wait_until(lambda: events.of(Disconnected), WAIT, what="Disconnected event")
    assert len(gone) == 1 and gone[0].error and gone[0].conn != good_conn
    assert any("closed connection" in r.getMessage() for r in caplog.records), [r.getMessage() for r in caplog.records]
    assert server.counters.get("protocol_errors") == 1
    assert not events.of(Data, gone[0].conn)  # nothing from the bad frame leaked out
    # the good app is still served, and new apps can connect
    good.send_inputs("right", index=0.5)
    wait_until(lambda: events.of(Data, good_conn), WAIT, what="the good app still served")
    assert not good.closed
    served(server, clients, events)
    assert server.buffered_bytes() < 1024


def test_client_stalling_mid_frame_is_closed(server, events, clients, caplog):
    caplog.set_level(logging.WARNING, LOGGER)
    good = connect(server, clients, hands=("right",), keepalive_s=0.2)
    good_conn = events.wait(Connected)[0].conn
    stalls = []
    t0 = time.monotonic()
    for cut in (2, 6, 30):  # inside the first prefix, inside the destination, inside the payload
        s = raw(server)
        whole = frame("q2r_right_hand_inputs", b"\x00" * 18)
        s.sendall(whole[:cut])
        stalls.append(s)
    # a trickler: a byte now and then never completes the frame, so it does not reset the timer
    trick = raw(server)
    stop = threading.Event()

    def trickle():
        big = frame("q2r_right_hand_inputs", b"\x00" * 18)
        for i in range(len(big)):
            if stop.wait(0.1):
                return
            try:
                trick.send(big[i:i + 1])
            except OSError:
                return
    t = threading.Thread(target=trickle, daemon=True)
    t.start()
    try:
        for s in stalls + [trick]:
            assert closed_by_server(s)
        elapsed = time.monotonic() - t0
        assert elapsed < 10
        # the log line comes right after the close: wait for it rather than race it
        wait_until(lambda: sum("stalled mid-frame" in r.getMessage() for r in caplog.records) == 4, WAIT,
                   what="4 stall warnings")
        assert server.counters.get("stalled") == 4
    finally:
        stop.set()
        t.join(5)
        for s in stalls + [trick]:
            s.close()
    assert not good.closed and good_conn not in {e.conn for e in events.of(Disconnected)}
    served(server, clients, events)


def test_silent_connection_is_closed_but_keepalives_keep_it_open(clients, caplog):
    caplog.set_level(logging.WARNING, LOGGER)
    server = make_server(idle_timeout_s=2.0)
    try:
        events = Events(server)
        alive = connect(server, clients, hands=("right",), keepalive_s=0.2)
        silent = raw(server)
        t0 = time.monotonic()
        assert closed_by_server(silent)
        waited = time.monotonic() - t0
        silent.close()
        assert waited >= 1.9
        wait_until(lambda: any("no keepalive" in r.getMessage() for r in caplog.records), WAIT, what="idle warning")
        assert server.counters.get("idle_closed") == 1
        time.sleep(0.3)  # a little past the idle timeout of the app that connected first (a negative check)
        assert not alive.closed
        assert len(events.of(Disconnected)) == 1
    finally:
        server.stop()


def test_memory_stays_bounded_with_many_stalled_frames(clients):
    max_payload = 64 * 1024
    # the frame timeout leaves time to open all eight on a loaded machine before the first is closed
    server = make_server(max_connections=8, max_payload_bytes=max_payload, frame_timeout_s=3.0)
    socks = []
    try:
        events = Events(server)
        peak = 0
        for _ in range(8):
            s = raw(server)
            # announce the largest payload allowed, send most of it, stall
            s.sendall(struct.pack("<I", 5) + b"topic" + struct.pack("<I", max_payload) + b"\x00" * (max_payload - 10))
            socks.append(s)
        wait_until(lambda: server.buffered_bytes() >= 8 * (max_payload - 10), WAIT, what="partial frames buffered")
        peak = server.buffered_bytes()
        assert peak <= 8 * (max_payload + 1024 + 8)
        for s in socks:
            assert closed_by_server(s)
        wait_until(lambda: server.buffered_bytes() == 0 and not server.connections(), WAIT, what="buffers released")
        served(server, clients, events)
    finally:
        for s in socks:
            s.close()
        server.stop()


def test_app_that_does_not_read_is_closed_at_the_send_bound(clients, caplog):
    caplog.set_level(logging.WARNING, LOGGER)
    server = make_server(max_send_buffer_bytes=64 * 1024)
    s = raw(server)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        events = Events(server)
        conn = events.wait(Connected)[0].conn
        payload = b"\x00" * 1000
        peak = 0
        deadline = time.monotonic() + WAIT
        while not events.of(Disconnected) and time.monotonic() < deadline:
            server.send(conn, "q2r_right_hand_haptic_feedback", payload)
            peak = max(peak, server.buffered_bytes())
            time.sleep(0.0005)
        assert events.of(Disconnected) and events.of(Disconnected)[0].error
        assert server.counters.get("send_overflow") == 1
        assert peak <= 64 * 1024 + 2000
        assert any("not reading" in r.getMessage() for r in caplog.records)  # logged before the event
        served(server, clients, events)
    finally:
        s.close()
        server.stop()


def test_slow_consumer_pushes_back_instead_of_queueing(clients):
    """When the events are not drained the server stops reading; nothing is lost once drained."""
    # a long frame timeout: the 520 kB burst is cut into arbitrary chunks, and on a loaded machine the
    # sending thread may not run for a while with half a frame on the wire
    server = make_server(max_pending_events=200, frame_timeout_s=30.0)
    try:
        c = connect(server, clients, hands=("right",), register=False)
        c.send_command("__publish", {"topic": "q2r_right_hand_inputs", "message_name": "quest2ros/OVR2ROSInputs"})
        n = 20000
        one = frame("q2r_right_hand_inputs", pack_ovr2ros_inputs(index=1.0))
        sender = threading.Thread(target=lambda: c.send_raw(one * n), daemon=True)
        sender.start()
        wait_until(lambda: len(server._events) >= 200, WAIT, what="events pile up")
        time.sleep(0.3)  # the consumer is busy elsewhere
        pending = len(server._events)
        # bounded by the limit plus what one read can carry
        assert pending <= 200 + 65536 // len(one) + 10, pending
        got = 0
        deadline = time.monotonic() + 60
        while got < n and time.monotonic() < deadline:
            got += sum(isinstance(e, Data) for e in server.events())
            time.sleep(0.005)
        sender.join(10)
        assert got == n
        assert not c.closed
    finally:
        server.stop()


# ------------------------------------------------------------------------------------------------
# lifecycle
# ------------------------------------------------------------------------------------------------


def test_stop_flushes_and_closes_every_connection(clients):
    server = make_server()
    events = Events(server)
    c = connect(server, clients, hands=("right",))
    conn = events.wait(Connected)[0].conn
    events.wait(Registered, 4, conn)
    server.send(conn, "q2r_right_hand_haptic_feedback", ros1.OVR2ROSHapticFeedback(0.0, 0.0).serialize())
    server.stop()
    assert not server.running
    assert c.wait_closed(WAIT)
    assert [h.amplitude for h in c.haptics()] == [0.0]
    assert server.send(conn, "x", b"") is False
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", server.port), timeout=2).close()
    server.stop()  # idempotent


def test_busy_port_is_a_plain_error():
    a = make_server()
    try:
        with pytest.raises(OSError, match="cannot listen"):
            RosTcpServer(ServerConfig(host="127.0.0.1", port=a.port)).start()
    finally:
        a.stop()


def test_frame_parser_checks_prefixes_before_buffering():
    p = rostcp.FrameParser(max_destination_bytes=16, max_payload_bytes=32)
    whole = frame("abc", b"x" * 32) + KEEPALIVE
    out = []
    for i in range(len(whole)):  # byte by byte
        out += p.feed(whole[i:i + 1])
    assert out == [("abc", b"x" * 32), ("", b"")]
    assert p.pending == 0
    with pytest.raises(rostcp.ProtocolError, match="payload length 33"):
        rostcp.FrameParser(16, 32).feed(struct.pack("<I", 3) + b"abc" + struct.pack("<I", 33))
    with pytest.raises(rostcp.ProtocolError, match="destination length 17"):
        rostcp.FrameParser(16, 32).feed(struct.pack("<I", 17))
