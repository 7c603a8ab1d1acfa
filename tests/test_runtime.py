"""The service runtime as a process: waiting for a router, start order, signals while waiting; the launcher."""
from __future__ import annotations

import signal

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import Health
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import ProcessGroup
from t2h.services.runtime.service import open_session

from .util import Collector, Proc, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def test_service_waiting_for_its_router_says_so_and_stops_on_sigterm(tmp_path):
    port = free_port()  # nothing listens there
    p = Proc(["haptics", "--set", f'zenoh.connect=["tcp/127.0.0.1:{port}"]'], log_path=tmp_path / "haptics.log")
    try:
        wait_until(lambda: "waiting for a Zenoh router at tcp/127.0.0.1:" in p.output(), timeout=30,
                   what="the waiting message")
        assert p.alive()
    finally:
        code = p.stop(signal.SIGTERM, timeout=10)
    assert code == 0, p.output()
    assert "stopped while waiting for a Zenoh router" in p.output()


def test_service_started_before_its_router_connects_when_the_router_comes(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    svc = Proc(["haptics", "--set", f'zenoh.connect=["{endpoint}"]'], log_path=tmp_path / "haptics.log")
    router = session = None
    try:
        wait_until(lambda: "waiting for a Zenoh router" in svc.output(), timeout=30, what="the waiting message")
        router = Proc(["router", "--set", f'router.listen=["{endpoint}"]'], log_path=tmp_path / "router.log")
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        with Collector(session, keys.health("panda", "haptics", "haptics"), Health) as got:
            wait_until(lambda: got.last(), timeout=60, what="health from the late-connected service")
        assert "connected after" in svc.output()
    finally:
        if session is not None:
            session.close()
        assert svc.stop() == 0, svc.output()
        if router is not None:
            assert router.stop() == 0


def test_process_group_stops_a_named_subset_and_reports_exit_codes(tmp_path):
    """What the experiment does per run: stop its own children by name (by PID), keep the others."""
    group = ProcessGroup(tmp_path / "logs")
    try:
        names = ["keep", "run_a", "run_b"]
        for n in names:
            group.start(n, ["router", "--set", f'router.listen=["tcp/127.0.0.1:{free_port()}"]'])
        wait_until(lambda: all("listening" in (tmp_path / "logs" / f"{n}.log").read_text().lower() or
                               group.get(n).returncode is not None for n in names), timeout=60, what="routers up")
        codes = group.stop(["run_b", "run_a"], timeout_s=10.0)
        assert codes == {"run_b": 0, "run_a": 0}  # newest first, clean SIGTERM exits
        assert group.get("run_a") is None and group.get("run_b") is None
        keep = group.get("keep")
        assert keep is not None and keep.alive() and keep.returncode is None
        assert group.stop(["nobody"]) == {}
    finally:
        rest = group.stop()
    assert rest == {"keep": 0} and group.children == []
