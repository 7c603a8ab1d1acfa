"""Fixtures: an in-process Zenoh router on a free loopback port, client sessions, settings builders."""
from __future__ import annotations

import os
import time

import pytest
import zenoh

from t2h.services.runtime.config import ZenohConfig, load_settings
from t2h.services.runtime.service import open_session
from t2h.services.tools.router import RouterConfig, router_config

from .util import free_port


@pytest.fixture(autouse=True, scope="session")
def _session_state_dir(tmp_path_factory):
    """The same for processes that module- or session-scoped fixtures start (before any test's own folder)."""
    old = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state"))
    yield
    if old is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = old


@pytest.fixture(autouse=True)
def _state_dir(tmp_path, monkeypatch):
    """Each test keeps service state (the stored calibration, paired headsets) in its own folder:
    nothing leaks between tests or into the user's ~/.local/state (services and their children
    resolve ``"auto"`` paths from XDG_STATE_HOME)."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))


@pytest.fixture(autouse=True)
def _scheduling_unchanged():
    """No test leaves the test's own thread (the one that starts the processes of later tests) on
    another scheduling policy than it found it: every process started from it afterwards would
    inherit it (libfranka's Robot() once left it at SCHED_FIFO 99, and the browsers of later tests
    spun at that priority). Put back, then failed. Threads of libraries that choose their own policy
    (Zenoh's shared-memory watchdogs run at SCHED_FIFO 1) pass nothing on to the processes we start."""
    def policy() -> tuple[int, int]:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    before = policy()
    yield
    after = policy()
    if after != before:
        os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
    assert after == before, f"the test left its thread on scheduling (policy, priority) {after}, not {before}"


@pytest.fixture
def router():
    """A Zenoh router listening on 127.0.0.1:<free port>; yields its endpoint string."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    session = zenoh.open(router_config(RouterConfig(listen=[endpoint])))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def zsession(router):
    """A client session connected to the test router (the test's own eyes and hands)."""
    s = open_session(ZenohConfig(mode="client", connect=[router]))
    try:
        yield s
    finally:
        s.close()


_EPOCH_NS = time.time_ns()  # one shared simulated-time start for every service a test builds


@pytest.fixture
def make_settings(router):
    """Build a service's settings connected to the test router: make_settings(Model, 'a.b=1', ...)."""
    def _make(model, *overrides: str, speed: float | None = None):
        extra = [f'zenoh.connect=["{router}"]']
        if speed is not None:
            extra += [f"clock.speed={speed}", f"clock.epoch_ns={_EPOCH_NS}"]
        return load_settings(model, overrides=extra + list(overrides), env={})
    return _make
