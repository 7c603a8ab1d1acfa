"""The service runtime as a process: waiting for a router, start order, signals while waiting."""
from __future__ import annotations

import signal

import pytest

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import Health
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.service import open_session

from .util import Proc, free_port, wait_until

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
        got: list[Health] = []
        sub = session.declare_subscriber(keys.health("panda", "haptics", "haptics"),
                                         lambda s: got.append(decode(s.payload.to_bytes(), Health)))
        wait_until(lambda: got, timeout=60, what="health from the late-connected service")
        sub.undeclare()
        assert "connected after" in svc.output()
    finally:
        if session is not None:
            session.close()
        assert svc.stop() == 0, svc.output()
        if router is not None:
            assert router.stop() == 0
