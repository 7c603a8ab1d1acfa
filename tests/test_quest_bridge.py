"""``t2h quest-bridge`` as a real process, over a real Zenoh router, with the test client as the app.

The test plays both neighbours of the bridge: the Quest app (``tests.quest_client``, TCP) and the
haptics service (a Zenoh publisher on the feedback key plus its liveliness token).
"""
from __future__ import annotations

import math
import signal
import statistics
import threading
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import ControllerState, HapticFeedback, Header, Health
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.service import open_session

from .quest_client import QuestClient
from .util import Collector, Proc, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
ROBOT = "panda"
WAIT = 20.0  # generous waits for a loaded machine; behaviour is asserted separately
STARTUP = 60.0  # a process start (imports, Zenoh session) on a starved machine
F32 = 1e-6   # the apps carry float32


class HapticsStandIn:
    """Plays the haptics service: feedback on its key (new value at once, then at ``rate_hz``) and,
    in a session of its own, the liveliness token the bridge watches."""

    def __init__(self, router: str, rate_hz: float = 20.0, alive: bool = True):
        self.router = router
        self.session = open_session(ZenohConfig(mode="client", connect=[router]))
        self.pub = self.session.declare_publisher(keys.haptic_feedback(ROBOT), **keys.FEEDBACK.publisher_kwargs())
        self.token_session = None
        self.token = None
        if alive:
            self.declare_alive()
        self.rate_hz = rate_hz
        self.value: tuple[float, float, str] | None = None
        self.seq = 0
        self.last_put = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def declare_alive(self) -> None:
        self.token_session = open_session(ZenohConfig(mode="client", connect=[self.router]))
        self.token = self.token_session.liveliness().declare_token(keys.alive(ROBOT, "haptics", "haptics"))

    def die(self) -> None:
        """The haptics process goes away: its session (and so its token) vanishes."""
        self.token_session.close()  # no undeclare first: as if the process had died
        self.token_session = self.token = None

    def _put(self) -> None:
        amp, freq, hand = self.value
        msg = HapticFeedback(header=Header(seq=self.seq, stamp_ns=time.time_ns(), source="haptics"),
                             amplitude=amp, frequency=freq, hand=hand)
        self.seq += 1
        self.pub.put(msg.encode())
        self.last_put = time.monotonic()
        self.last_put_wall_ns = time.time_ns()

    def set(self, amplitude: float, frequency: float = 1.0, hand: str = "right") -> float:
        with self._lock:
            self.value = (amplitude, frequency, hand)
            self._paused.clear()
            self._put()
            return self.last_put

    def pause(self) -> float:
        """Stop publishing (the feedback goes stale); returns the time of the last put."""
        with self._lock:
            self._paused.set()
            return self.last_put

    def _run(self) -> None:
        while not self._stop.wait(1.0 / self.rate_hz):
            with self._lock:
                if self.value is not None and not self._paused.is_set():
                    self._put()

    def close(self) -> None:
        self._stop.set()
        self._t.join(5)
        self.pub.undeclare()
        self.session.close()
        if self.token_session is not None:
            self.token_session.close()


class Bridge:
    def __init__(self, router: str, tmp_path, *sets: str):
        self.port = free_port()
        args = ["quest-bridge", "--set", f'zenoh.connect=["{router}"]', "--set", 'quest_bridge.host="127.0.0.1"',
                "--set", f"quest_bridge.port={self.port}"]
        for s in sets:
            args += ["--set", s]
        self.proc = Proc(args, log_path=tmp_path / f"bridge-{self.port}.log")
        self.clients: list[QuestClient] = []

    def client(self, **kw) -> QuestClient:
        def attempt():
            if not self.proc.alive():
                raise AssertionError(f"quest-bridge exited early:\n{self.proc.output()}")
            try:
                return QuestClient("127.0.0.1", self.port, **kw).connect()
            except (OSError, EOFError):  # not listening yet, or too slow to send its handshake: again
                return None
        c = wait_until(attempt, STARTUP, interval=0.05, what="the bridge's TCP port")
        self.clients.append(c)
        return c

    def stop(self) -> int:
        for c in self.clients:
            c.close()
        return self.proc.stop()


@pytest.fixture
def bridges(router, tmp_path):
    made: list[Bridge] = []

    def start(*sets: str) -> Bridge:
        b = Bridge(router, tmp_path, *sets)
        made.append(b)
        return b
    yield start
    for b in made:
        b.stop()


@pytest.fixture
def haptics(router):
    made: list[HapticsStandIn] = []

    def start(**kw) -> HapticsStandIn:
        h = HapticsStandIn(router, **kw)
        made.append(h)
        return h
    yield start
    for h in made:
        h.close()


@pytest.fixture
def states(zsession):
    s = {h: Collector(zsession, keys.controller_state(ROBOT, h), ControllerState) for h in ("left", "right")}
    yield s
    for v in s.values():
        v.close()


def amps(client: QuestClient, hand: str, since: float = 0.0) -> list[float]:
    return [h.amplitude for h in client.haptics(hand) if h.t >= since]


# ------------------------------------------------------------------------------------------------
# controller state out
# ------------------------------------------------------------------------------------------------


def test_controller_state_per_hand_with_the_axis_map_at_the_apps_rate(bridges, states, zsession):
    health = []
    hsub = zsession.declare_subscriber(keys.health(ROBOT, "quest_bridge", "quest_bridge"),
                                       lambda s: health.append(decode(s.payload.to_bytes(), Health)))
    # claim_after_ms = 0: the app drives from its first sample, so every sample is published (the
    # claim rule itself: test_quest_access_logic, test_quest_access)
    b = bridges("health_rate_hz=10", "quest_bridge.claim_after_ms=0")
    c = b.client()
    c.set_inputs("right", lower=True, upper=False, stick=(0.5, -0.25), index=0.75, middle=0.0)
    c.set_twist("right", (0.01, 0.02, 0.03), (0.1, 0.2, 0.3))
    c.set_inputs("left", lower=False, upper=True, stick=(0.0, 1.0), index=0.0, middle=0.5)
    c.set_twist("left", (-0.04, 0.0, 0.05), (0.0, -0.6, 0.0))
    t0 = time.monotonic()
    c.start_stream(72.0)
    wait_until(lambda: c.ticks >= 72, WAIT, what="one second of app samples")
    c.stop_stream()
    ticks, t1 = c.ticks, time.monotonic()
    # one state per twist and per inputs message of each hand (poses are merged, not published):
    # the bridge publishes exactly at the app's rate ...
    wait_until(lambda: health and health[-1].counters.get("states_out") == 4 * ticks, WAIT,
               what=f"states_out == {4 * ticks} in the bridge's health")
    hsub.undeclare()
    # ... and they arrive. CONTROL samples may be dropped by Zenoh under congestion (deliberately: a
    # late command is worse than none) and the first ones may race the routing, so allow for loss here.
    wait_until(lambda: len(states["right"].items) >= ticks and len(states["left"].items) >= ticks, WAIT,
               what="states on both hands")
    right, left = [m for _, m in states["right"].items], [m for _, m in states["left"].items]
    assert len(right) <= 2 * ticks and len(left) <= 2 * ticks
    app_rate = ticks / (t1 - t0)
    r = right[-1]
    # authors' map: lin = (-x, -z, y), ang = (eul_y, -eul_z, -eul_x)
    assert r.hand == "right" and r.app == "quest2ros"
    assert r.linear_mps == pytest.approx((-0.01, -0.03, 0.02))
    assert r.angular_radps == pytest.approx((0.2, -0.3, -0.1))
    assert (r.button_a, r.button_b) == (True, False)
    assert r.index_trigger == pytest.approx(0.75) and r.grip_trigger == 0.0
    assert r.thumbstick == pytest.approx((0.5, -0.25))
    assert r.position_m == (0.0, 0.0, 0.0) and r.orientation_xyzw == pytest.approx((0.0, 0.0, 0.0, 1.0))
    lft = left[-1]
    assert lft.linear_mps == pytest.approx((0.04, -0.05, 0.0))
    assert lft.angular_radps == pytest.approx((-0.6, 0.0, 0.0))
    assert (lft.button_a, lft.button_b, lft.grip_trigger) == (False, True, pytest.approx(0.5))
    # headers: per-hand sequence numbers, arrival stamps in order and close to now
    seqs = [m.header.seq for m in right]
    assert all(b_ > a_ for a_, b_ in zip(seqs, seqs[1:])) and seqs[-1] < 2 * ticks
    stamps = [m.header.stamp_ns for m in right]
    assert stamps == sorted(stamps) and abs(stamps[-1] - time.time_ns()) < 5e9
    assert right[0].header.source == "quest_bridge"
    span = (stamps[-1] - stamps[0]) / 1e9
    print(f"app {app_rate:.1f} Hz; received per hand {(len(right) - 1) / span:.1f} Hz "
          f"({len(right)}/{2 * ticks} of the right hand's states)")


def test_bad_samples_are_dropped_and_the_bridge_carries_on(bridges, states, tmp_path):
    b = bridges()
    c = b.client(hands=("right",))
    wait_until(lambda: (c.send_inputs("right", index=0.25), states["right"].items)[1], WAIT, what="first state")
    t0 = time.monotonic()
    c.send_twist("right", (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0))
    c.send_twist("right", (math.inf, 0.0, 0.0), (0.0, 0.0, 0.0))
    c.send_twist("right", (0.05, 0.0, 0.0), (0.0, 0.0, 0.0))
    got = wait_until(lambda: [m for m in states["right"].since(t0) if m.linear_mps != (0.0, 0.0, 0.0)], WAIT,
                     what="the good twist")
    assert len(got) == 1 and got[0].linear_mps == pytest.approx((-0.05, 0.0, 0.0))
    assert all(all(math.isfinite(v) for v in m.linear_mps) for m in states["right"].since(t0))
    # a malformed frame closes that app's connection only; its reconnect is served
    c.send_frame("q2r_right_hand_inputs", b"\x00" * 3)
    assert c.wait_closed(WAIT)
    c.reconnect()
    t1 = time.monotonic()
    wait_until(lambda: (c.send_inputs("right", index=0.5), states["right"].since(t1))[1], WAIT,
               what="state after the reconnect")
    assert b.proc.alive()
    wait_until(lambda: "bad sample" in b.proc.output() and "closed connection" in b.proc.output(), WAIT,
               what="both logged")


def test_the_first_streaming_app_keeps_the_controls_until_it_leaves(bridges, states):
    b = bridges()
    first = b.client(hands=("right",))
    first.set_inputs("right", index=0.25)
    first.start_stream(72.0)
    wait_until(lambda: [m for _, m in states["right"].items if m.index_trigger == 0.25], WAIT, what="first app")
    newer = b.client(hands=("right",))
    newer.set_inputs("right", index=0.75)
    newer.start_stream(72.0)
    t = time.monotonic()
    wait_until(lambda: newer.ticks >= 144, WAIT, what="two seconds of the newer app's stream")
    window = states["right"].since(t)
    assert len(window) >= 60 and {m.index_trigger for m in window} == {0.25}, "the newer app never drives"
    first_session = {m.session for _, m in states["right"].items}
    assert len(first_session) == 1
    first.close()
    wait_until(lambda: [m for m in states["right"].since(time.monotonic() - 0.2) if m.index_trigger == 0.75], WAIT,
               what="the newer app takes over when the first leaves")
    t = time.monotonic()
    window = wait_until(lambda: len(states["right"].since(t)) >= 30 and states["right"].since(t), WAIT,
                        what="a window of states")
    assert {m.index_trigger for m in window} == {0.75}
    assert {m.session for m in window}.isdisjoint(first_session)  # a new session id: deadman again


def test_paper_app_first_ownership_custom_axis_map_and_haptic_hand_from_the_message(bridges, states, haptics):
    hs = haptics()
    b = bridges('quest_bridge.ownership="first"', 'quest_bridge.axis_map.linear=["x","y","z"]',
                'quest_bridge.hand="message"')
    paper = b.client(app="paper")
    q2r = b.client()
    paper.set_inputs("right", lower=True, index=0.5, stick=(0.25, 0.0))
    paper.set_inputs("left", upper=True, middle=1.0)
    paper.set_twist("right", (0.5, -0.25, 0.125), (1.0, 0.0, 0.0))
    paper.start_stream(72.0)
    q2r.set_inputs("right", index=0.125)
    q2r.start_stream(72.0)
    wait_until(lambda: len(states["right"].items) > 20 and len(states["left"].items) > 5, WAIT, what="states")
    t = time.monotonic()
    window = wait_until(lambda: len(states["right"].since(t)) >= 40 and states["right"].since(t), WAIT, what="window")
    assert {m.app for m in window} == {"paper_app"}, "the first app keeps the controls"
    r = window[-1]
    assert r.linear_mps == pytest.approx((0.5, -0.25, 0.125))      # identity, as configured
    assert r.angular_radps == pytest.approx((0.0, -0.0, -1.0))      # default angular map (eul_y, -eul_z, -eul_x)
    assert r.button_a and r.index_trigger == pytest.approx(0.5) and r.thumbstick == pytest.approx((0.25, 0.0))
    lft = states["left"].since(t)[-1]
    assert lft.button_b and lft.grip_trigger == pytest.approx(1.0) and lft.app == "paper_app"
    # haptics: the hand named in the feedback; the paper app gets its own message type with the hand id
    hs.set(0.5, 0.75, hand="left")
    wait_until(lambda: 0.5 in [round(h.amplitude, 6) for h in paper.haptics("left")], WAIT, what="paper app, left")
    wait_until(lambda: 0.5 in [round(a, 6) for a in amps(q2r, "left")], WAIT, what="quest2ros app, left sink")
    last = paper.haptics("left")[-1]
    assert last.topic == "haptic_feedback" and last.frequency == pytest.approx(0.75)
    t = time.monotonic()
    hs.set(0.25, 1.0, hand="right")
    wait_until(lambda: 0.25 in [round(a, 6) for a in amps(q2r, "right", t)], WAIT, what="switch to the right hand")
    wait_until(lambda: 0.0 in amps(q2r, "left", t), WAIT, what="the left hand is stopped")
    # the paper app's single topic: a zero for the old hand, then the new hand
    wait_until(lambda: 0.0 in amps(paper, "left", t) and 0.25 in [round(a, 6) for a in amps(paper, "right", t)],
               WAIT, what="paper app: left stopped, right vibrating")
    switch = [(h.hand, round(h.amplitude, 6)) for h in paper.haptics() if h.t >= t]
    assert switch.index(("left", 0.0)) < switch.index(("right", 0.25))
    assert paper.errors() == [] and q2r.errors() == []


# ------------------------------------------------------------------------------------------------
# haptics in
# ------------------------------------------------------------------------------------------------


def test_each_new_feedback_value_reaches_the_configured_hand(bridges, haptics):
    hs = haptics(rate_hz=5.0)
    b = bridges()
    c = b.client()
    hs.set(0.05)
    wait_until(lambda: any(abs(a - 0.05) < F32 for a in amps(c, "right")), WAIT, what="first value")
    latencies = []
    values = [0.1 * i for i in range(1, 11)]
    for v in values:
        t_put = hs.set(v)
        got = wait_until(lambda: [h for h in c.haptics("right") if h.t >= t_put and abs(h.amplitude - v) < F32],
                         WAIT, what=f"amplitude {v}")
        latencies.append((got[0].t - t_put) * 1000.0)
        assert got[0].frequency == pytest.approx(1.0)
    # the other hand is told to stop, never to vibrate
    assert amps(c, "left") and set(amps(c, "left")) == {0.0}
    assert c.errors() == []
    print(f"feedback -> headset latency p50 {statistics.median(latencies):.2f} ms, max {max(latencies):.2f} ms")


def test_left_hand_when_configured(bridges, haptics):
    hs = haptics()
    b = bridges('quest_bridge.hand="left"')
    c = b.client()
    hs.set(0.6, hand="right")  # the message's hand does not matter unless hand = "message"
    wait_until(lambda: any(abs(a - 0.6) < F32 for a in amps(c, "left")), WAIT, what="left vibrates")
    assert set(amps(c, "right")) == {0.0}


def test_steady_value_is_refreshed_at_least_every_half_second(bridges, haptics):
    hs = haptics(rate_hz=10.0)
    b = bridges("quest_bridge.feedback_max_age_ms=10000")
    c = b.client(hands=("right",))
    hs.set(0.5)  # repeated until it gets through (the first puts may race Zenoh's routing) ...
    wait_until(lambda: any(abs(a - 0.5) < F32 for a in amps(c, "right")), WAIT, what="the value")
    t_last = hs.pause()  # ... then never again: from here on only the bridge's refresh sends it
    frames = wait_until(
        lambda: (lambda fs: len(fs) >= 2 and fs[-1].t - fs[0].t >= 2.5 and fs)(
            [h for h in c.haptics("right") if h.t > t_last + 0.1]), WAIT, what="2.5 s of refreshes")
    assert all(abs(h.amplitude - 0.5) < F32 for h in frames)
    # kernel arrival times: the bridge's schedule, without this test process's own scheduling delays
    assert all(h.kernel_ns for h in frames)
    gaps = [(b_.kernel_ns - a_.kernel_ns) / 1e9 for a_, b_ in zip(frames, frames[1:])]
    # The schedule: every 0.8 x 500 ms (exactly so on a fake clock: test_quest_bridge_logic). On an
    # idle machine every gap is ~400 ms; on a starved one the bridge process itself can be
    # descheduled for a few hundred ms, so the hard bound asserted for each gap is the one that
    # matters to the operator: the headset's 2 s auto-stop never fires.
    assert statistics.median(gaps) <= 0.5, gaps
    assert max(gaps) < 2.0, gaps
    assert len(frames) <= 2.5 / 0.35 + 2, "a refresh, not a flood"
    print(f"refresh gaps: max {max(gaps) * 1000:.0f} ms, mean {statistics.mean(gaps) * 1000:.0f} ms")


def test_zero_when_feedback_goes_stale_and_back_when_it_returns(bridges, haptics):
    hs = haptics(rate_hz=20.0)
    b = bridges()
    c = b.client(hands=("right",))
    hs.set(0.7)
    wait_until(lambda: any(abs(a - 0.7) < F32 for a in amps(c, "right")), WAIT, what="vibration")
    t_last = hs.pause()
    t_last_wall_ns = hs.last_put_wall_ns

    def final_zero():
        hs_ = c.haptics("right")
        last_on = max(i for i, h in enumerate(hs_) if h.amplitude > 0)
        # the last value's own frame is in (or, should Zenoh have dropped that sample, a while passed)
        if hs_[last_on].t < t_last and time.monotonic() - t_last < 1.0:
            return []
        return [h for h in hs_[last_on + 1:] if h.t >= t_last and h.amplitude == 0.0]
    # the first zero after the last vibration (under load an early gap in delivery can zero it once
    # before the last value arrives; that is correct, but not the staleness measured here)
    zero = wait_until(final_zero, WAIT, what="amplitude 0 once stale")[0]
    delay = (zero.kernel_ns - t_last_wall_ns) / 1e9  # kernel arrival: free of this process's delays
    # stale = older than feedback_max_age_ms (250 ms): the bridge wakes at that instant (on an idle
    # machine ~252 ms; under load the last feedback can be dropped and go stale sooner, or the bridge
    # be descheduled for a while). The exact bound is held on a fake clock in test_quest_bridge_logic.
    assert delay <= 1.0, delay
    # it stays off (refreshed as 0) while nothing comes
    t = time.monotonic()
    wait_until(lambda: len(amps(c, "right", t)) >= 2, WAIT, what="zero refreshes")
    assert set(amps(c, "right", t)) == {0.0}
    hs.set(0.3)
    wait_until(lambda: any(abs(a - 0.3) < F32 for a in amps(c, "right", t)), WAIT, what="vibration again")
    print(f"stale -> zero after {delay * 1000:.0f} ms")


def test_zero_when_the_haptics_service_goes_away(bridges, haptics):
    hs = haptics(rate_hz=20.0, alive=False)
    b = bridges()
    c = b.client(hands=("right",))
    hs.set(0.8)
    # fresh feedback but no haptics liveliness: nothing vibrates
    t = time.monotonic()
    wait_until(lambda: len(amps(c, "right", t)) >= 2, WAIT, what="frames")
    assert set(amps(c, "right")) == {0.0}
    hs.declare_alive()
    wait_until(lambda: any(abs(a - 0.8) < F32 for a in amps(c, "right")), WAIT, what="vibration once alive")
    t_die = time.monotonic()
    hs.die()  # feedback keeps coming (a stale publisher), but the service's token is gone
    zero = wait_until(lambda: [h for h in c.haptics("right") if h.t >= t_die and h.amplitude == 0.0], WAIT,
                      what="zero once the service is gone")[0]
    # settled: the fresh feedback (20 Hz) keeps producing frames, all of them zeros
    wait_until(lambda: (lambda a: len(a) >= 5 and set(a[-5:]) == {0.0})(amps(c, "right", t_die)), WAIT,
               what="only zeros")
    t = time.monotonic()
    wait_until(lambda: len(amps(c, "right", t)) >= 3, WAIT, what="more frames")
    assert set(amps(c, "right", t)) == {0.0}
    print(f"liveliness lost -> zero after {(zero.t - t_die) * 1000:.0f} ms")


def test_sigterm_stops_the_vibration_and_the_process_cleanly(bridges, haptics, zsession):
    hs = haptics()
    b = bridges()
    c = b.client(hands=("right",))
    hs.set(0.9)
    wait_until(lambda: any(abs(a - 0.9) < F32 for a in amps(c, "right")), WAIT, what="vibration")
    alive_key = keys.alive_service(ROBOT, "quest_bridge")
    assert wait_until(lambda: list(zsession.liveliness().get(alive_key)), WAIT, what="bridge token")
    t_term = time.monotonic()
    assert b.proc.stop(signal.SIGTERM, timeout=WAIT) == 0  # (SIGKILL after WAIT would give -9)
    print(f"SIGTERM -> exit in {(time.monotonic() - t_term) * 1000:.0f} ms")
    assert c.wait_closed(WAIT)
    last = c.haptics("right")[-1]
    assert last.amplitude == 0.0, "the last command before closing stops the vibration"
    out = b.proc.output()
    assert "received SIGTERM" in out and "quest-bridge stopped" in out and "Traceback" not in out
    wait_until(lambda: not list(zsession.liveliness().get(alive_key)), WAIT, what="token gone")
    # the port is free again
    b2 = bridges(f"quest_bridge.port={b.port}")
    b2.port = b.port
    b2.client(hands=("right",))


def test_busy_port_exits_with_a_plain_error(bridges, tmp_path):
    a = bridges()
    a.client(hands=("right",))
    b2 = bridges(f"quest_bridge.port={a.port}")
    rc = b2.proc.p.wait(WAIT)
    assert rc == 2
    out = b2.proc.output()
    assert "cannot listen" in out and "Traceback" not in out


def test_liveliness_of_a_real_haptics_process(bridges, router, zsession, tmp_path):
    """The real ``t2h haptics`` process: its token makes the bridge's haptics present; SIGKILL removes it."""
    health = []
    sub = zsession.declare_subscriber(keys.health(ROBOT, "quest_bridge", "quest_bridge"),
                                      lambda s: health.append(decode(s.payload.to_bytes(), Health)))
    try:
        b = bridges("health_rate_hz=10")
        b.client(hands=("right",))
        wait_until(lambda: health and "haptics:absent" in health[-1].flags, STARTUP, what="haptics absent at first")
        h = Proc(["haptics", "--set", f'zenoh.connect=["{router}"]'], log_path=tmp_path / "haptics.log")
        try:
            wait_until(lambda: health and "haptics:absent" not in health[-1].flags, STARTUP,
                       what="the bridge sees the haptics service")
            h.stop(signal.SIGKILL)  # no goodbye: the token must vanish with the process
            t = time.monotonic()
            wait_until(lambda: health and "haptics:absent" in health[-1].flags, WAIT, what="haptics gone")
            print(f"SIGKILLed haptics seen gone by the bridge within {(time.monotonic() - t) * 1000:.0f} ms "
                  "(health at 10 Hz)")
        finally:
            h.stop()
    finally:
        sub.undeclare()
