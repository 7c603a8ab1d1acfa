"""The launcher (services/runtime/launcher.py): restart decisions on a fake clock, supervision of real
child processes (restart with back-off, logs kept, exit 2 and 0 not restarted), children in sessions
of their own, the TIME-WAIT-aware port check."""
from __future__ import annotations

import os
import socket
import time

import pytest

from t2h.services.runtime.launcher import NS, ProcessGroup, RestartPolicy, RestartState, port_in_use

from .util import free_port, wait_until


def test_back_off_doubles_to_its_cap_and_resets_after_a_stable_run():
    st = RestartState(RestartPolicy(first_s=1.0, factor=2.0, max_s=5.0, stable_s=30.0))
    t = 100 * NS
    st.started(t)
    delays = []
    for _ in range(5):
        t += NS  # dies after a second, every time
        delays.append(st.exited(1, t))
        assert not st.due(t + round(delays[-1] * NS) - 1) and st.due(t + round(delays[-1] * NS))
        t += round(delays[-1] * NS)
        st.restarts += 1
        st.started(t)
    assert delays == [1.0, 2.0, 4.0, 5.0, 5.0]
    t += 30 * NS  # ran 30 s: stable, the next exit starts from the first delay again
    assert st.exited(-9, t) == 1.0
    assert st.restart_at_ns == t + NS


@pytest.mark.parametrize("code", [0, 2])
def test_finished_and_misconfigured_children_are_not_restarted(code):
    st = RestartState(RestartPolicy())
    st.started(0)
    assert st.exited(code, NS) is None and st.gave_up and not st.due(10**15)


def test_supervised_child_is_restarted_with_its_log_kept(tmp_path):
    group = ProcessGroup(tmp_path / "logs")
    dead_port = free_port()
    # `t2h health --router` against nobody exits 1 after its timeout: a failure worth a restart
    fails = ["health", "--router", "--timeout", "0.3", "--set", f'zenoh.connect=["tcp/127.0.0.1:{dead_port}"]']
    try:
        c = group.start("flaky", fails, restart=RestartPolicy(first_s=0.2, factor=1.0, max_s=0.2))
        bad = group.start("bad", ["no-such-command"], restart=RestartPolicy(first_s=0.2))
        events: list[str] = []
        wait_until(lambda: events.extend(group.supervise()) or c.restarts >= 2, timeout=60,
                   what=f"two restarts (events so far: {events})")
        assert any("flaky exited with code 1; restarting in 0.2 s" in e for e in events), events
        assert any(e.startswith("flaky restarted (restart 1, pid ") for e in events), events
        assert any("bad exited with code 2 (bad configuration): not restarted" in e for e in events), events
        assert [x.name for x in group.dead()] == ["bad"] and bad.restarts == 0
        log = c.log_path.read_text()
        assert log.count("cannot reach a router") >= 2 and "--- restarted by the launcher (restart 1" in log
    finally:
        codes = group.stop()
    assert set(codes) == {"flaky", "bad"}


def test_children_run_in_sessions_of_their_own(tmp_path):
    group = ProcessGroup(tmp_path / "logs")
    try:
        c = group.start("router", ["router", "--set", f'router.listen=["tcp/127.0.0.1:{free_port()}"]'])
        # a Ctrl-C at the terminal goes to the terminal's process group: not to this child's
        assert os.getsid(c.pid) == c.pid and os.getpgid(c.pid) != os.getpgid(0)
        assert c.alive()
    finally:
        assert group.stop() == {"router": 0}


def test_port_check_tells_a_listener_from_time_wait_leftovers():
    port = free_port()
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers (and Zenoh's router) do
    srv.bind(("127.0.0.1", port))
    srv.listen()
    assert port_in_use("127.0.0.1", port)
    client = socket.create_connection(("127.0.0.1", port))
    conn, _ = srv.accept()
    conn.close()  # the server closes first: its side of the connection stays in TIME-WAIT
    time.sleep(0.1)
    client.close()
    srv.close()
    with socket.socket() as plain:  # a bind without SO_REUSEADDR still trips over the leftover ...
        with pytest.raises(OSError):
            plain.bind(("127.0.0.1", port))
    assert not port_in_use("127.0.0.1", port)  # ... which is not a listener


def test_children_stop_when_their_launcher_is_killed(tmp_path):
    import signal
    import subprocess
    import sys

    # a launcher of its own (a child Python with a ProcessGroup), then SIGKILL it: nothing cleans up
    script = ("import sys, time; from pathlib import Path; from t2h.services.runtime.launcher import ProcessGroup; "
              f"g = ProcessGroup(Path({str(tmp_path / 'logs')!r})); "
              f"c = g.start('router', ['router', '--set', 'router.listen=[\"tcp/127.0.0.1:{free_port()}\"]']); "
              "print(c.pid, flush=True); time.sleep(600)")
    launcher = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child = int(launcher.stdout.readline())
    wait_until(lambda: "listening on" in (tmp_path / "logs" / "router.log").read_text(), timeout=60,
               what="the router up")
    launcher.send_signal(signal.SIGKILL)
    launcher.wait(10)
    launcher.stdout.close()

    def gone() -> bool:
        try:
            with open(f"/proc/{child}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] == "Z"  # exited, waiting for init to reap it
        except FileNotFoundError:
            return True

    try:
        wait_until(gone, timeout=30, what="the orphaned child to stop")
    finally:
        if not gone():  # this test's own child, by its PID
            os.kill(child, signal.SIGKILL)
    assert "router stopped" in (tmp_path / "logs" / "router.log").read_text()  # by its own SIGTERM handler
