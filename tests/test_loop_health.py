"""Loops report overload while they run: a deliberately overloaded loop shows its overruns and its
worst cycle in health before it ends (a ticking loop and a loop that waits for its inputs), and
the real services' loops report theirs (the bridge's and the haptics' wait-driven loops included).
"""
from __future__ import annotations

import time

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import Health
from t2h.services.command.quest_bridge.config import QuestBridgeSettings
from t2h.services.command.quest_bridge.service import QuestBridgeService
from t2h.services.haptics.config import HapticsSettings
from t2h.services.haptics.service import HapticsService
from t2h.services.runtime.clock import Clock, CycleMeter
from t2h.services.runtime.config import ServiceSettings
from t2h.services.runtime.service import Service

from .util import Collector, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]
ROBOT = "panda"


class Overloaded(Service):
    """A loop whose every pass does 30 ms of work: at 100 Hz (ticker) or woken every 10 ms (wait)."""

    name = "overloaded"
    kind = "wait"

    def loop(self) -> None:
        self.passes = 0
        if self.kind == "ticker":
            tick = self.ticker(100.0)
            while not tick.wait():
                time.sleep(0.03)
                self.passes += 1
        else:
            while not self.wait(0.01):
                time.sleep(0.03)
                self.passes += 1


@pytest.mark.parametrize("kind, worst_key", [("ticker", "loop_worst_late_ms"), ("wait", "loop_worst_cycle_ms")])
def test_an_overloaded_loop_shows_overruns_in_health_while_it_runs(make_settings, zsession, kind, worst_key):
    health = Collector(zsession, keys.health(ROBOT, "overloaded", kind), Health)
    svc = Overloaded(make_settings(ServiceSettings, "health_rate_hz=10", f"instance={kind}"))
    svc.kind = kind
    svc.start()
    try:
        h = wait_until(lambda: (m := health.last()) is not None and m.counters.get("loop_overruns", 0) >= 5 and m,
                       15, what="overruns in health")
        assert svc._threads[0].is_alive() and not svc.stopping()  # reported while the loop runs
        assert h.latency_ms[worst_key] >= 19.0  # each pass is >= 30 ms against a 10 ms period
        n1 = h.counters["loop_overruns"]
        wait_until(lambda: health.last().counters["loop_overruns"] > n1, 15, what="overruns growing live")
        print(f"{kind}: {health.last().counters['loop_overruns']} overruns, {worst_key} "
              f"{health.last().latency_ms[worst_key]:.1f} ms after {svc.passes} passes")
    finally:
        svc.stop()
        health.close()


def test_a_loop_within_its_period_reports_no_overrun(make_settings, zsession):
    class Light(Service):
        name = "light"

        def loop(self) -> None:
            while not self.wait(0.05):
                pass
    health = Collector(zsession, keys.health(ROBOT, "light", "light"), Health)
    svc = Light(make_settings(ServiceSettings, "health_rate_hz=10")).start()
    try:
        h = wait_until(lambda: (m := health.last()) is not None and "loop_worst_cycle_ms" in m.latency_ms and m, 15,
                       what="cycle figures in health")
        assert h.counters["loop_overruns"] == 0 and h.latency_ms["loop_worst_cycle_ms"] < 50.0
    finally:
        svc.stop()
        health.close()


def test_a_budget_longer_than_the_wait_is_the_bound(make_settings, zsession):
    """The bridge wakes for what is due (a few ms at times) but its bound is 50 ms: short waits are not overruns."""
    class ShortWaits(Service):
        name = "short_waits"

        def loop(self) -> None:
            self.passes = 0
            while not self.wait(0.001, budget_s=1.0):
                time.sleep(0.01)
                self.passes += 1
    health = Collector(zsession, keys.health(ROBOT, "short_waits", "short_waits"), Health)
    svc = ShortWaits(make_settings(ServiceSettings, "health_rate_hz=10")).start()
    try:
        h = wait_until(lambda: (m := health.last()) is not None and svc.passes > 20 and m, 15, what="passes")
        assert h.counters["loop_overruns"] == 0 and h.latency_ms["loop_worst_cycle_ms"] >= 9.0
    finally:
        svc.stop()
        health.close()


def test_cycle_meter_counts_passes_over_their_bound():
    m = CycleMeter(Clock())
    m.end(0.01)  # no pass started yet: nothing
    assert m.cycles == 0
    m.begin()
    time.sleep(0.02)
    m.end(0.01)
    m.begin()
    m.end(1.0)
    assert (m.cycles, m.overruns) == (2, 1) and m.worst_s >= 0.02


@pytest.mark.parametrize("model, cls, sets", [
    (HapticsSettings, HapticsService, ()),
    (QuestBridgeSettings, QuestBridgeService, ('quest_bridge.host="127.0.0.1"',)),
])
def test_the_wait_driven_services_report_their_worst_cycle(make_settings, zsession, model, cls, sets):
    name = cls.name.replace("-", "_")
    health = Collector(zsession, keys.health(ROBOT, name, name), Health)
    extra = [f"quest_bridge.port={free_port()}"] if model is QuestBridgeSettings else []
    svc = cls(make_settings(model, "health_rate_hz=10", *sets, *extra)).start()
    try:
        h = wait_until(lambda: (m := health.last()) is not None and "loop_worst_cycle_ms" in m.latency_ms and m, 15,
                       what=f"{name}'s cycle figures in health")
        assert "loop_overruns" in h.counters
        if cls is QuestBridgeService:
            assert "tcp_worst_cycle_ms" in h.latency_ms and "tcp_slow_cycles" in h.counters
    finally:
        svc.stop()
        health.close()
