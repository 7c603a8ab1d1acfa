"""`t2h experiment`: a short run of the Section V protocol as real processes over Zenoh.

Two objects (the grape, which must be detached from its stem, and the plum), the experienced
simulated operator once without and once with the partial autonomy each: router, sensor (sim),
haptics, and per run autonomy, commander (kinematic), world and the operator, all separate
``t2h`` processes on the shared fast clock. Checks the outputs: the Table I rows in CSV and JSON,
the per-run records, the grape feedback figure, the simulation disclaimer, and that the values
are sane (durations > 0, minimum openings within the hand's 0..8 cm, slip counts >= 0, the grape
not dropped with PA on).
"""
from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, HapticFeedback, Header, ObjectState, RobotState, SlipEvent
from t2h.services.harness.experiment.protocol import PAPER_TABLE, ROBOT, build_protocol
from t2h.services.harness.experiment.recorder import STALL_S, Recorder, RunResult
from t2h.services.harness.experiment.report import aggregate, format_table

from .util import ROOT


def test_protocol_is_the_papers_90_runs_with_stable_seeds():
    specs = build_protocol(["bottle", "cup", "aux", "box", "nut", "lime", "plum", "grape", "tomato"])
    assert len(specs) == 90
    cells = {}
    for s in specs:
        cells[(s.profile, s.pa)] = cells.get((s.profile, s.pa), 0) + 1
    assert cells == {("experienced", False): 27, ("experienced", True): 27, ("novice_1", False): 18,
                     ("novice_2", True): 18}
    again = build_protocol(["grape"])
    assert [s.seed for s in again] == [s.seed for s in specs if s.object == "grape"]
    assert len({s.seed for s in specs}) == 90
    quick = build_protocol(["grape", "plum"], quick=True)
    assert [(s.object, s.profile, s.pa) for s in quick] == [
        ("grape", "experienced", False), ("grape", "experienced", True),
        ("plum", "experienced", False), ("plum", "experienced", True)]


def test_aggregation_gives_mean_and_sample_std_and_the_papers_numbers():
    specs = build_protocol(["plum"], runs=3)
    results = []
    for s, (d, w, n) in zip([s for s in specs if s.profile == "experienced" and s.pa],
                            [(20.0, 0.044, 1), (22.0, 0.046, 2), (30.0, 0.045, 0)]):
        r = RunResult(s, success=d < 30, duration_s=d, min_opening_m=w, slips=n, operator={"result": "placed"})
        results.append(r)
    rows = aggregate(results)
    assert len(rows) == 1
    row = rows[0]
    assert row["runs"] == 3 and row["successful"] == 2  # the failed run is counted, not averaged
    assert row["duration_s_mean"] == 21.0 and row["duration_s_std"] == pytest.approx(1.4, abs=0.05)
    assert row["min_opening_cm_mean"] == 4.5
    assert row["slips_mean"] == 1.5
    assert row["paper_duration_s_mean"] == PAPER_TABLE["plum"]["experienced"]["on"]["duration_s"][0] == 27.7
    text = format_table(rows)
    assert "SIMULATION" in text and "NOT the paper's measurements" in text
    assert "21.0 ± 1.4 (2/3)" in text and "27.7 ± 4.3" in text
    assert max(len(line) for line in text.splitlines()) <= 100, text
    assert "N.A." not in text


def test_table_fits_100_columns_and_a_single_run_has_no_spread():
    specs = build_protocol(["grape", "plum"])
    results = [RunResult(s, success=True, duration_s=30.0 + s.index, min_opening_m=0.016, slips=1 if s.pa else 0,
                         operator={"result": "placed"}) for s in specs if s.repeat == 0]
    text = format_table(aggregate(results))
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 100, text
    grape = next(line for line in lines if line.startswith("Grape (sim)"))
    assert "±" not in grape and "30.0" in grape  # one run per cell: its value, no "± 0.00"
    assert "Experienced user" in text and "Non-experienced users" in text
    assert "N.A." not in text


@pytest.mark.parametrize("args, says", [
    (["--runs", "0"], "argument --runs: must be >= 1"),
    (["--runs", "two"], "argument --runs: expected an integer"),
    (["--speed", "0"], "argument --speed: must be > 0"),
    (["--fps", "-5"], "argument --fps: must be > 0"),
    (["--variation", "3"], "argument --variation: must be >= 0 and <= 0.5"),
    (["--max-run-s", "0"], "argument --max-run-s: must be > 0"),
    (["--objects", "grape,pear"], "--objects: unknown pear"),
    (["--objects", ","], "--objects: name at least one"),
])
def test_bad_arguments_are_errors(args, says):
    r = subprocess.run([sys.executable, "-m", "t2h", "experiment", *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and says in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""


class FakeSession:
    """Stands in for a Zenoh session: keeps each subscriber's callback so the test can feed samples."""

    class Sample:
        def __init__(self, key: str, payload: bytes):
            self.key_expr = key
            self.payload = type("P", (), {"to_bytes": lambda _self: payload, "__len__": lambda _self: len(payload)})()

    def __init__(self):
        self.subs: dict[str, object] = {}

    def declare_subscriber(self, key, callback):
        self.subs[key] = callback
        return type("S", (), {"undeclare": lambda _self: None})()

    def put(self, key: str, msg) -> None:
        self.subs[key](self.Sample(key, msg.encode()))


def h(seq: int, t_s: float) -> Header:
    return Header(seq=seq, stamp_ns=int(t_s * 1e9), source="test")


def test_recorder_measures_on_message_stamps():
    """Duration, minimum opening while held, slips, drops and stalls, all from the stamps of the messages."""
    s = FakeSession()
    rec = Recorder(s)
    ctl, robot = keys.controller_state(ROBOT, "right"), keys.robot_state(ROBOT)
    obj, slip, fb = keys.sim_object(ROBOT), keys.slip_event(ROBOT), keys.haptic_feedback(ROBOT)

    def state(seq, t, width):
        s.put(robot, RobotState(header=h(seq, t), backend="kinematic", position_m=(0.4, 0.0, 0.1),
                                gripper_width_m=width))

    def thing(seq, t, **kw):
        s.put(obj, ObjectState(header=h(seq, t), object_id="plum", position_m=(0.4, 0.0, 0.1), **kw))

    state(0, 0.5, 0.07)  # before start(): not recorded
    rec.reset(keep_trace=True)
    rec.start()
    s.put(ctl, ControllerState(header=h(0, 10.0), hand="right", app="t"))
    s.put(ctl, ControllerState(header=h(1, 10.5), hand="right", app="t", button_a=True))  # the task starts
    state(1, 10.6, 0.05)
    thing(1, 10.6, held=True)
    state(2, 10.7, 0.045)
    state(3, 10.7 + STALL_S + 0.2, 0.044)  # the machine stalled the commander
    thing(2, 12.0, held=True, slipping=True)
    s.put(slip, SlipEvent(header=h(0, 12.05), sensor_id="left", slip_count=1, p_bar=0.03, zeta=0.01, grasp_id=1))
    s.put(fb, HapticFeedback(header=h(0, 12.1), amplitude=0.6))
    thing(3, 12.5, held=False, dropped=True)
    state(4, 12.6, 0.03)  # not held any more: not a compression
    thing(4, 20.0, held=False, in_bowl=True)
    thing(5, 21.0, held=False, in_bowl=True)  # the end is the first time in the bowl
    rec.stop()
    s.put(slip, SlipEvent(header=h(1, 22.0), sensor_id="left", slip_count=2, p_bar=0.03, zeta=0.02, grasp_id=1))  # after stop()
    res = RunResult(build_protocol(["plum"], quick=True)[0])
    rec.measure(res)
    assert res.duration_s == pytest.approx(20.0 - 10.5)
    assert res.min_opening_m == pytest.approx(0.044)
    assert (res.slips, res.slip_onsets, res.drops) == (1, 1, 1)
    assert res.stalls == 1 and res.max_gap_s == pytest.approx(STALL_S + 0.2)
    tr = rec.feedback_trace("plum")
    assert tr["t_s"] == [pytest.approx(2.1)] and tr["slip_events_s"] == [pytest.approx(2.05)]
    assert tr["t_start_s"] == pytest.approx(0.5) and tr["t_end_s"] == pytest.approx(10.0)
    s.subs[fb](FakeSession.Sample(fb, b"not msgpack"))  # counted, not raised
    assert rec.errors == 1
    rec.close()


def test_recorder_keeps_the_runs_time_series_and_counts_stale_feedback_while_held():
    from t2h.schemas.messages import GraspTighten

    s = FakeSession()
    rec = Recorder(s)
    ctl, robot, obj = keys.controller_state(ROBOT, "right"), keys.robot_state(ROBOT), keys.sim_object(ROBOT)
    fb, tighten = keys.haptic_feedback(ROBOT), keys.grasp_tighten(ROBOT)
    rec.reset(keep_trace=True)
    rec.start()
    s.put(ctl, ControllerState(header=h(0, 10.0), hand="right", app="t"))
    s.put(fb, HapticFeedback(header=h(0, 10.1), amplitude=0.0, stale_sensors=["left"]))  # not held yet: not counted
    s.put(fb, HapticFeedback(header=h(1, 10.2), amplitude=0.0))
    s.put(robot, RobotState(header=h(0, 10.5), backend="kinematic", position_m=(0.4, 0.0, 0.1), gripper_width_m=0.018))
    s.put(obj, ObjectState(header=h(0, 10.6), object_id="grape", position_m=(0.4, 0.0, 0.1), held=True,
                           grip_force_n=1.1, slip_m=0.002))
    s.put(tighten, GraspTighten(header=h(0, 10.7), delta_m=0.001, grasp_id=1, slip_count=1))
    for i, stale in enumerate((["left"], ["left"], [], ["right"])):  # two stale periods while held
        s.put(fb, HapticFeedback(header=h(2 + i, 11.0 + i * 0.1), amplitude=0.5, stale_sensors=stale))
    rec.stop()
    res = RunResult(build_protocol(["grape"], quick=True)[0])
    rec.measure(res)
    assert res.stale_feedback == 2 and res.tightens == 1
    tr = rec.feedback_trace("grape")
    assert tr["width_t_s"] == [pytest.approx(0.5)] and tr["width_m"] == [0.018]
    assert tr["grip_force_n"] == [1.1] and tr["slide_m"] == [0.002] and tr["held"] == [True]
    assert tr["tightens_s"] == [pytest.approx(0.7)]
    rec.close()


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_short_experiment_runs_as_processes_and_writes_table_i(tmp_path):
    out = tmp_path / "exp"
    r = subprocess.run([sys.executable, "-m", "t2h", "experiment", "--objects", "grape,plum", "--quick",
                        "--speed", "4", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=230)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    assert "SIMULATION" in r.stdout and "NOT the paper's measurements" in r.stdout
    assert "Grape (sim)" in r.stdout and "(paper)" in r.stdout
    assert "[  4/4]" in r.stderr  # progress, one line per finished run

    lines = (out / "table.csv").read_text().splitlines()
    assert lines[0].startswith("object,group,pa,")  # a plain CSV: the header first (the note is in the JSON)
    rows = list(csv.DictReader(lines))
    assert {(x["object"], x["group"], x["pa"]) for x in rows} == {
        ("grape", "experienced", "False"), ("grape", "experienced", "True"),
        ("plum", "experienced", "False"), ("plum", "experienced", "True")}
    for x in rows:
        assert x["paper_duration_s_mean"] and x["paper_min_opening_cm_mean"]

    table = json.loads((out / "table.json").read_text())
    assert "NOT the paper's measurements" in table["note"]
    assert "NOT the paper's measurements" in (out / "table.txt").read_text()
    assert max(len(line) for line in r.stdout.splitlines()) <= 100 or "table: " in r.stdout
    assert table["meta"]["runs"] == 4

    runs = json.loads((out / "runs.json").read_text())["runs"]
    assert len(runs) == 4
    done = [x for x in runs if x["success"]]
    assert len(done) >= 3, [(x["object"], x["pa"], x["error"]) for x in runs]
    for x in done:
        assert x["duration_s"] > 0
        assert 0.0 < x["min_opening_m"] < 0.08
        assert x["slips"] >= 0 and x["drops"] >= 0
        assert set(x["exit_codes"]) == {"autonomy", "commander", "world", "operator"}
        assert all(c == 0 for c in x["exit_codes"].values()), x["exit_codes"]
    for x in runs:
        if not x["pa"]:
            assert x["slips"] == 0  # the autonomy is off: no slip events
    grape_pa = next(x for x in runs if x["object"] == "grape" and x["pa"])
    assert grape_pa["success"] and grape_pa["drops"] == 0, grape_pa
    assert grape_pa["slips"] >= 1  # detaching it from its stem makes it slip: PA tightens

    png = (out / "feedback_grape.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    traces = json.loads((out / "traces.json").read_text())
    assert set(traces) == {"grape/off", "grape/on"}
    assert max(traces["grape/on"]["f"]) > 0.3 and traces["grape/on"]["slip_events_s"]
