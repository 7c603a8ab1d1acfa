"""Who drives and who gets in, as pure logic on a fake clock: the bridge core's ownership rules,
the address policy (allow-list, pairing) and the slot rule (:mod:`...quest_bridge.access`).

Exact bounds at the defaults: an app owns the controls after streaming valid input for 500 ms
(``claim_after_ms``; at 499.999999 ms it does not), a gap over 250 ms restarts the stream, the
controller keeps the controls until it has been silent for more than 1000 ms
(``owner_timeout_ms``) or disconnects; registering a topic never gives the controls.
"""
from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from t2h.services.command.quest_bridge.access import (
    MAX_PENDING,
    PENDING_TTL_NS,
    AccessPolicy,
    SlotView,
    host_of,
    pick_eviction,
)
from t2h.services.command.quest_bridge.apps import make_core
from t2h.services.command.quest_bridge.config import QuestBridgeConfig
from t2h.services.command.quest_bridge.logic import HandUpdate, SampleError

MS = 1_000_000
PERIOD = 13_888_889  # 72 Hz


def inputs(index: float = 0.0) -> list[HandUpdate]:
    return [HandUpdate("right", index_trigger=index, button_a=True)]


def core(**cfg):
    c = make_core(QuestBridgeConfig(**cfg))
    for cid in (1, 2, 3):
        c.add_client(cid, f"127.0.0.1:{5000 + cid}", 0)
    return c


def stream(c, client: int, t0: int, t1: int, index: float = 0.5, period: int = PERIOD) -> list[dict]:
    """Samples from ``client`` every ``period`` from t0 to t1 (inclusive); what was published."""
    out = []
    t = t0
    while t <= t1:
        out += c.update(client, "quest2ros", inputs(index), t)
        t += period
    return out


def test_defaults():
    cfg = QuestBridgeConfig()
    assert (cfg.ownership, cfg.claim_after_ms, cfg.stream_gap_ms, cfg.owner_timeout_ms) == ("first", 500, 250, 1000)
    assert cfg.allow_loopback and cfg.allow == [] and cfg.pairing and cfg.pairing_store == "auto"
    with pytest.raises(ValidationError):
        QuestBridgeConfig(ownership="newest")  # gone: the newest connection never takes the controls


@pytest.mark.parametrize("last_ms, owner", [(499.999999, False), (500, True)])
def test_the_controls_after_exactly_claim_after_ms_of_valid_input(last_ms, owner):
    c = core()
    c.set_controller(1, "quest2ros")  # registered a controller topic: not yet a controller
    assert c.owners == ()
    assert c.update(1, "quest2ros", inputs(), 0) == []
    for t in range(10 * MS, 490 * MS + 1, 10 * MS):  # gaps of 10 ms: one unbroken stream
        assert c.update(1, "quest2ros", inputs(), t) == []
    got = c.update(1, "quest2ros", inputs(0.25), round(last_ms * MS))
    assert c.owners == ((1,) if owner else ())
    assert bool(got) == owner
    if owner:
        assert got[0]["index_trigger"] == 0.25 and got[0]["session"] == 1


def test_registering_keepalives_and_poses_never_give_the_controls():
    c = core()
    c.set_controller(2, "quest2ros")
    for t in range(0, 3000 * MS, 20 * MS):
        c.update(3, "quest2ros", [HandUpdate("right", position=(0.1, 0, 0), publish=False)], t)
        c.poll(t)
    assert c.owners == ()
    st = {d["connection"]: d for d in c.connections(3000 * MS)}
    assert st[2]["registered"] and not st[2]["streaming"] and not st[2]["owner"]
    assert not st[3]["streaming"]


@pytest.mark.parametrize("gap_ms, restarted", [(250, False), (250.000001, True)])
def test_a_gap_over_stream_gap_ms_restarts_the_stream(gap_ms, restarted):
    c = core()
    stream(c, 1, 0, 300 * MS, period=10 * MS)
    t = 300 * MS + round(gap_ms * MS)
    c.update(1, "quest2ros", inputs(), t)
    stream(c, 1, t + 10 * MS, 500 * MS + round(gap_ms * MS), period=10 * MS)
    assert (c.owners == ()) == restarted


def test_a_bad_sample_restarts_the_stream():
    c = core()
    stream(c, 1, 0, 400 * MS, period=10 * MS)
    with pytest.raises(SampleError):
        c.update(1, "quest2ros", [HandUpdate("right", linear=(math.nan, 0, 0))], 405 * MS)
    stream(c, 1, 410 * MS, 900 * MS, period=10 * MS)
    assert c.owners == ()  # 490 ms since the restart
    stream(c, 1, 910 * MS, 910 * MS)
    assert c.owners == (1,)


def test_a_second_headset_cannot_take_the_controls_while_the_first_streams():
    c = core()
    stream(c, 1, 0, 600 * MS, index=0.25)
    assert c.owners == (1,)
    t = 600 * MS
    published = []
    while t < 10_000 * MS:  # both stream for 10 s
        t += PERIOD
        published += c.update(1, "quest2ros", inputs(0.25), t)
        published += c.update(2, "quest2ros", inputs(0.75), t + 1)
        c.poll(t + 2)
    assert c.owners == (1,)
    assert {(p["index_trigger"], p["session"]) for p in published} == {(0.25, 1)}


@pytest.mark.parametrize("silent_ms, taken", [(1000, False), (1000.000001, True)])
def test_another_app_takes_over_only_when_the_controller_is_gone(silent_ms, taken):
    c = core()
    stream(c, 1, 0, 600 * MS)
    last = 600 * MS - (600 * MS % PERIOD)  # the controller's last sample
    assert c.owners == (1,)
    assert c.next_due_ns(last + 1) <= last + 1000 * MS + 1  # the loop wakes when the owner times out
    stream(c, 2, 0, last + 1000 * MS, period=10 * MS)  # the second app streams meanwhile
    assert c.owners == (1,)
    c.poll(last + round(silent_ms * MS))
    assert c.owners == ((2,) if taken else (1,))


def test_a_disconnected_controller_hands_over_at_once():
    c = core()
    stream(c, 1, 0, 600 * MS)
    stream(c, 2, 0, 700 * MS, period=10 * MS)
    assert c.owners == (1,)
    c.remove_client(1, 700 * MS)
    assert c.owners == (2,)
    got = c.update(2, "quest2ros", inputs(0.75), 710 * MS)
    assert got[0]["session"] == 2  # a new session: the commander wants the deadman pressed again


def test_explicit_takeover():
    c = core()
    stream(c, 1, 0, 600 * MS)
    ok, text = c.takeover(2, 600 * MS)
    assert not ok and "is not streaming valid input" in text
    assert c.takeover(9, 600 * MS) == (False, "no connection 9")
    c.update(2, "quest2ros", inputs(0.75), 610 * MS)  # one sample: streaming, not for 500 ms yet
    ok, text = c.takeover(2, 615 * MS)
    assert ok and "took the controls from connection 1" in text and c.owners == (2,)
    assert c.update(1, "quest2ros", inputs(0.25), 620 * MS) == []  # the old controller is out
    assert c.update(2, "quest2ros", inputs(0.75), 625 * MS)[0]["session"] == 2
    assert c.takeover(2, 630 * MS)[0]


def test_ownership_all_drives_with_every_streaming_app():
    c = core(ownership="all")
    stream(c, 1, 0, 600 * MS)
    stream(c, 2, 0, 600 * MS)
    assert c.owners == (1, 2)
    assert not c.takeover(1, 600 * MS)[0]


# ---- addresses ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("host, allowed", [
    ("127.0.0.1", True), ("127.0.0.2", True), ("::1", True), ("::ffff:127.0.0.1", True),
    ("192.168.1.37", False), ("10.0.0.5", False), ("not-an-address", False),
])
def test_loopback_is_allowed_by_default_and_nothing_else(host, allowed):
    assert (AccessPolicy().check(host, 0) is None) == allowed


def test_allow_list_of_addresses_and_networks():
    p = AccessPolicy(allow_loopback=False, allow=["192.168.1.37", "10.0.0.0/24"], pairing=False)
    assert p.check("192.168.1.37", 0) is None and p.check("10.0.0.200", 0) is None
    assert p.check("10.0.1.1", 0) == "10.0.1.1 is not in quest_bridge.allow"
    assert p.check("127.0.0.1", 0) is not None
    assert p.pending(0) == []  # pairing off: refused, nobody asks
    with pytest.raises(ValidationError, match="is not an IP address or network"):
        QuestBridgeConfig(allow=["headset.local"])


def test_an_unknown_address_asks_to_pair_and_gets_in_once_paired():
    p = AccessPolicy()
    why = p.check("192.168.1.37", 0)
    assert "not paired: confirm it on the robot side with `t2h quest-bridge pair 192.168.1.37`" in why
    p.check("192.168.1.37", 1000 * MS)
    (req,) = p.pending(1000 * MS)
    assert (req.address, req.attempts, req.first_ns, req.last_ns) == ("192.168.1.37", 2, 0, 1000 * MS)
    ok, text = p.pair("192.168.1.37", 2000 * MS)
    assert ok and "it had asked" in text and p.pending(2000 * MS) == []
    assert p.check("192.168.1.37", 2000 * MS) is None and p.paired() == ["192.168.1.37"]
    assert p.check("192.168.1.38", 2000 * MS) is not None  # only that address
    assert p.unpair("192.168.1.37")[0] and p.check("192.168.1.37", 3000 * MS) is not None
    assert not p.pair("nonsense", 0)[0] and not p.unpair("192.168.1.99")[0]
    # kept across restarts: a policy built from the stored list
    assert AccessPolicy(paired=["10.1.1.1", "garbage"]).check("10.1.1.1", 0) is None


def test_pending_requests_are_bounded_and_expire():
    p = AccessPolicy()
    for i in range(MAX_PENDING + 5):
        p.check(f"10.0.0.{i + 1}", i)
    pend = p.pending(MAX_PENDING + 5)
    assert len(pend) == MAX_PENDING and pend[0].address == "10.0.0.6"  # the oldest were forgotten
    assert p.pending(MAX_PENDING + 5 + PENDING_TTL_NS + 1) == []


def test_host_of_peer():
    assert host_of("10.0.0.5:51234") == "10.0.0.5" and host_of("[::1]:5000") == "::1"


# ---- slots -------------------------------------------------------------------------------------------
S = 1_000_000_000


def test_keepalive_sockets_give_up_their_slot_streaming_apps_and_the_controller_never():
    now = 100 * S
    keepalive = [SlotView(i, i * S, registered=False, last_data_ns=None) for i in range(1, 8)]
    app = SlotView(8, 50 * S, registered=True, last_data_ns=now - 10 * MS)
    assert pick_eviction(keepalive + [app], now, S) == 1  # the oldest keepalive-only socket
    registered_only = SlotView(9, 99 * S, registered=True, last_data_ns=None)
    assert pick_eviction([registered_only, app], now, S) == 9
    assert pick_eviction([app], now, S) is None  # every slot streams: the newcomer is refused
    silent_owner = SlotView(10, 0, registered=True, last_data_ns=now - 5 * S, protected=True)
    assert pick_eviction([silent_owner, app], now, S) is None
    went_quiet = SlotView(11, 0, registered=True, last_data_ns=now - S - 1)
    assert pick_eviction([went_quiet, app], now, S) == 11
