"""The fault matrix: ``kill -9`` of each service in turn while a simulated grasp runs with the arm moving.

Every service of ``t2h up --sim`` runs as its own process on a loopback router (:class:`tests.util.SimLoop`);
the operator is a Quest app played through the bridge (:class:`tests.util.LoopOperator`: holds the plum,
moves the arm back and forth at 20 mm/s). For each service (sensor, haptics, autonomy, world, quest-bridge,
commander, router), the test kills it with SIGKILL and checks what its death must cause, measured on message
stamps (and on the kernel's receive stamps of the haptic frames at the app):

- commands stop (quest-bridge, router): the arm is stopped within 150 ms of the last command (the
  commander's watchdog; for the router, seen by nobody else, from the commander's own log and the
  distance the arm went);
- tactile data stops or loses its contact (sensor, haptics, world, router): the headset's vibration is 0
  within 500 ms (a dead bridge cannot send a zero: the Quest2ROS app's own 2 s auto-stop bounds it);
- the autonomy's inputs stop (sensor, haptics, commander): it says ``stale`` (no tightening) within 500 ms;
- restarting only that service restores the loop: grasp held, arm moving, vibration felt, autonomy active
  again; the restarted haptics resumes with the stored calibration (said in its status and health) instead
  of recalibrating on the pressed gel, and a calibration asked for mid-grasp is refused. A new world or a new (simulated) commander is a new trial: the
  operator grasps again.

The numbers are printed as a table (``pytest -s``) and written to ``fault-matrix.json`` in the test folder.
"""
from __future__ import annotations

import datetime
import json
import re
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import CalibrationStatus

from .util import SPEED, Collector, LoopOperator, LoopWatch, SimLoop, loop_running, stamped_since, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(1500)]
ROBOT = "panda"
MS = 1_000_000
ARM_STOP_MS = 150.0
VIBRATION_ZERO_MS = 500.0
AUTONOMY_STALE_MS = 500.0
RESTORE_TIMEOUT_S = 150.0  # a process start plus Zenoh's reconnect back-off on a loaded 2-core machine
#: what each death must cause (see the module docstring)
EFFECTS = {
    "sensor": {"vibration", "autonomy"},
    "haptics": {"vibration", "autonomy", "resume"},
    "autonomy": {"carries_on"},
    "world": {"vibration", "regrasp"},
    "quest_bridge": {"arm", "app_closed"},
    "commander": {"autonomy", "regrasp"},
    "router": {"arm_by_log", "vibration"},
}


def first_stamp(col: Collector, after_ns: int, pred) -> int | None:
    for m in col.msgs():
        if m.header.stamp_ns >= after_ns and pred(m):
            return m.header.stamp_ns
    return None


_LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


def log_times(text: str, needle: str) -> list[int]:
    """Wall-clock ns of the log lines containing ``needle`` (the services log in UTC here: time.localtime)."""
    out = []
    for line in text.splitlines():
        m = _LOG_TIME.match(line)
        if m and needle in line:
            dt = datetime.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f")
            out.append(int(time.mktime(dt.timetuple()) * 1e9) + dt.microsecond * 1000)
    return out


@pytest.fixture
def sim_loop(tmp_path):
    loop = SimLoop(tmp_path)
    loop.start_all()
    w = LoopWatch(loop.endpoint)
    op = None
    try:
        wait_until(lambda: (f := w.feedback.last()) is not None and f.state == "active", 120,
                   what="the haptics service calibrated itself (calibrate_on_start)")
        wait_until(lambda: w.cal.last() is not None and w.cal.last().state == "calibrated", 30, what="calibration")
        op = LoopOperator(loop.quest_port, w.robot, w.obj)
        yield loop, w, op
    finally:
        if op is not None:
            op.close()
        w.close()
        codes = loop.stop_all()
        print("exit codes:", codes)


def test_fault_matrix(sim_loop, tmp_path):
    loop, w, op = sim_loop
    t = time.time_ns()
    wait_until(lambda: loop_running(w, op, loop, t), RESTORE_TIMEOUT_S, what="the loop running (grasp, motion, feel)")
    rows: dict[str, dict] = {}
    for name in ("sensor", "haptics", "autonomy", "world", "quest_bridge", "commander", "router"):
        rows[name] = one_fault(name, loop, w, op)
        print(f"{name:12} " + ", ".join(f"{k}={v}" for k, v in rows[name].items()))
    (tmp_path / "fault-matrix.json").write_text(json.dumps(rows, indent=1))
    print(f"\n{'service':13}{'arm stop [ms]':>15}{'vibration 0 [ms]':>18}{'autonomy stale [ms]':>21}"
          f"{'restore [s]':>13}")
    for name, r in rows.items():
        print(f"{name:13}{_cell(r.get('arm_stop_ms')):>15}{_cell(r.get('vibration_zero_ms')):>18}"
              f"{_cell(r.get('autonomy_stale_ms')):>21}{_cell(r.get('restore_s')):>13}")
    print(f"(operator re-armed after watchdog stops {op.rearms} times, app reconnected {op.reconnects} times)")


def _cell(v) -> str:
    return "-" if v is None else f"{v:.0f}" if isinstance(v, float) and v >= 10 else f"{v}"


def one_fault(name: str, loop: SimLoop, w: LoopWatch, op: LoopOperator) -> dict:
    effects = EFFECTS[name]
    t = time.time_ns()
    wait_until(lambda: loop_running(w, op, loop, t), RESTORE_TIMEOUT_S, what=f"the loop running before killing {name}")
    row: dict = {}
    disconnects = op.disconnects
    t_kill = loop.kill(name)
    if "arm" in effects:
        # the last command the bridge published, then the first robot state at rest after it
        time.sleep(1.0)
        last_cmd = max(m.header.stamp_ns for m in w.ctl.msgs() if m.header.stamp_ns <= t_kill + 50 * MS)
        stop = wait_until(lambda: first_stamp(w.robot, last_cmd, lambda m: max(abs(v) for v in m.linear_mps) < 1e-4),
                          10, what="the arm at rest")
        row["arm_stop_ms"] = round((stop - last_cmd) / MS, 1)
        assert row["arm_stop_ms"] <= ARM_STOP_MS, row
    if "vibration" in effects:
        zero = wait_until(lambda: next((h.kernel_ns for h in op.app.haptics("right")
                                        if h.kernel_ns and h.kernel_ns >= t_kill and h.amplitude == 0.0), None),
                          10, what=f"vibration 0 at the app after killing {name}")
        row["vibration_zero_ms"] = round((zero - t_kill) / MS, 1)
        fb0 = first_stamp(w.feedback, t_kill, lambda m: m.amplitude == 0.0)  # the haptics' own decision, if seen
        if fb0 is not None and name != "router":
            row["feedback_zero_ms"] = round((fb0 - t_kill) / MS, 1)
        assert row["vibration_zero_ms"] <= VIBRATION_ZERO_MS, row
    if "app_closed" in effects:
        # nothing can send the zero: the app's own auto-stop, 2 s after the last command, is the bound
        wait_until(lambda: op.disconnects > disconnects, 10, what="the app sees its connection gone")
        row["vibration_zero_ms"] = "app:2s"
    if "autonomy" in effects:
        stale = wait_until(lambda: first_stamp(w.autonomy, t_kill, lambda m: m.state == "stale"), 10,
                           what=f"the autonomy stale after killing {name}")
        row["autonomy_stale_ms"] = round((stale - t_kill) / MS, 1)
        assert row["autonomy_stale_ms"] <= AUTONOMY_STALE_MS, row
    if "carries_on" in effects:
        # teleoperation and feel go on without the autonomy
        t1 = time.time_ns()
        after = stamped_since(w.robot, t1, span_ms=1000, timeout=20, what="robot states without the autonomy")
        assert after[-1].grasped, "the commander goes on without the autonomy"
        wait_until(lambda: any(h.amplitude > 0.2 for h in op.app.haptics("right") if h.kernel_ns and h.kernel_ns >= t1),
                   timeout=10, what="the feel going on without the autonomy")
    if "arm_by_log" in effects:
        time.sleep(1.0)
    before = [m for m in w.robot.msgs() if m.header.stamp_ns <= t_kill]
    if "autonomy" in effects:
        stale_at = t_kill + round(row["autonomy_stale_ms"] * MS)
        assert not [m for m in w.tighten.msgs() if m.header.stamp_ns > stale_at], "no tightening while stale"

    # ---- restart only that service ---------------------------------------------------------------------
    t_restart = time.time_ns()
    loop.start(name)
    if "regrasp" in effects:
        wait_until(lambda: (r := w.robot.last()) is not None and r.header.stamp_ns > t_restart and
                   (o := w.obj.last()) is not None and o.header.stamp_ns > t_restart, RESTORE_TIMEOUT_S,
                   what=f"the new {name} running")
        op.regrasp()
    wait_until(lambda: loop_running(w, op, loop, t_restart), RESTORE_TIMEOUT_S, what=f"the loop restored after {name}")
    row["restore_s"] = round((time.time_ns() - t_restart) / 1e9, 1)
    if name == "router":
        # nobody saw the arm while the router was gone: the commander's own log says when it stopped, and the
        # arm's position says it did not go on
        trips = [t for t in log_times(loop.output("commander"), "watchdog: no controller state") if t >= t_kill - 20 * MS]
        assert trips, "the commander's watchdog tripped"
        row["arm_stop_ms"] = round((trips[0] - t_kill) / MS, 1)
        after = next(m for m in w.robot.msgs() if m.header.stamp_ns > t_restart)
        moved = abs(after.position_m[1] - before[-1].position_m[1])
        row["arm_moved_mm"] = round(moved * 1000, 2)
        assert row["arm_stop_ms"] <= ARM_STOP_MS and moved <= SPEED * ARM_STOP_MS / 1000 + 0.001, row
    if "resume" in effects:
        resumed = [c for c in w.cal.msgs() if c.header.stamp_ns >= t_restart]
        assert resumed and "resumed the stored calibration" in resumed[0].message, [c.message for c in resumed[:3]]
        assert not [c for c in resumed if c.state == "calibrating"], "no recalibration on the pressed gel"
        h = wait_until(lambda: next((h for h in reversed(w.health.msgs())
                                     if h.service == "haptics" and h.header.stamp_ns >= t_restart), None), 10,
                       what="health of the new haptics service")
        assert "calibration:resumed" in h.flags, h.flags
        row["resumed"] = resumed[0].message.split(":")[0]
        # B pressed now, mid-grasp: refused (a reference on the pressed gel would read the grasp as nothing)
        replies = list(w.session.get(keys.calibrate(ROBOT), timeout=10.0))
        assert replies and replies[0].ok is not None
        st = decode(replies[0].ok.payload.to_bytes(), CalibrationStatus)
        assert st.state == "failed" and "calibration refused" in st.message and "grasp" in st.message, st
        t1 = time.time_ns()
        wait_until(lambda: loop_running(w, op, loop, t1), 30, what="the feel kept after the refused calibration")
        row["calibration_mid_grasp"] = "refused"
    return row
