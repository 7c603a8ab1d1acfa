"""`t2h demo`: the grape task twice (partial autonomy off and on) and the tactile loop, as separate processes."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from t2h.services.harness.demo_story import Step, outcome, step_at, task_steps

from .util import ROOT


def test_task_steps_merge_the_operators_phases_into_the_papers_steps():
    events = [{"t": 0.2, "what": "calibrate"}, {"t": 3.0, "what": "approach"}, {"t": 9.0, "what": "descend"},
              {"t": 10.0, "what": "close"}, {"t": 12.0, "what": "settle"}, {"t": 12.6, "what": "detach"},
              {"t": 13.5, "what": "lift"}, {"t": 15.0, "what": "carry"}, {"t": 16.0, "what": "close"},
              {"t": 16.4, "what": "settle"}, {"t": 16.8, "what": "carry"}, {"t": 22.0, "what": "lower"},
              {"t": 24.0, "what": "release"}, {"t": 25.0, "what": "retreat"}, {"t": 26.0, "what": "done"}]
    steps = task_steps(events, 27.0)
    assert [s.name for s in steps] == ["calibrate", "approach", "close", "detach", "lift", "carry", "close", "carry",
                                       "place", "retreat"]
    assert steps[1] == Step("approach", 3.0, 10.0) and steps[8] == Step("place", 22.0, 25.0)
    assert step_at(steps, 12.7) == "detach" and step_at(steps, 16.1) == "close" and step_at(steps, 30.0) is None


def test_outcome_says_what_happened_to_the_object():
    run = {"drops": 1, "result": "placed", "slips": 0, "tightens": 0}
    assert outcome(False, run) == "slipped out of the fingers once, re-grasped harder, placed"
    run = {"drops": 0, "result": "placed", "slips": 2, "tightens": 2}
    assert outcome(True, run) == "held all the way, placed; 2 slips detected"
    assert outcome(False, {"drops": 2, "result": "gave_up"}).startswith("slipped out of the fingers 2 times, not placed")


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_quick_demo_shows_the_grape_slip_out_without_pa_and_held_with_it(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "t2h", "demo", "--quick", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=230)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    # progress from the start, on stderr: stage lines with the time since the start
    assert r.stderr.startswith("t2h demo: the grape task twice"), r.stderr[:500]
    assert "[  0.0 s] starting the Zenoh router" in r.stderr
    assert "T2H demo summary. SIMULATION" in r.stdout
    assert "partial autonomy OFF: slipped out of the fingers" in r.stdout, r.stdout
    assert "partial autonomy ON:  held all the way, placed" in r.stdout, r.stdout
    assert "{" not in r.stdout  # no raw dicts
    s = json.loads((out / "summary.json").read_text())
    off, on = s["runs"]["off"], s["runs"]["on"]
    # the same operator and seed; without PA no slip detection or tightening, the grape slips out
    assert off["slips"] == 0 and off["tightens"] == 0 and off["drops"] >= 1
    # with PA: detected, tightened, held, placed sooner
    assert on["slips"] >= 1 and on["tightens"] >= 1 and on["drops"] == 0 and on["result"] == "placed"
    assert on["duration_s"] < (off["duration_s"] or 1e9)
    for r in (off, on):  # a run the machine disturbed (and the demo says so) measures the machine, not the task
        assert r["damaged"] is False or r["disturbed"], r
    assert s["latency_frame_to_feedback_ms"]["samples"] > 100
    assert set(s["exit_codes"].values()) == {0}
    png = (out / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000
    tr = json.loads((out / "trace.json").read_text())
    for k in ("off", "on"):
        assert {"t_s", "f", "width_m", "grip_force_n", "slide_m", "steps", "slip_events_s", "tightens_s"} <= set(tr[k])
        assert {"approach", "close", "detach", "lift", "carry", "place"} <= {st["name"] for st in tr[k]["steps"]}
    assert max(tr["off"]["slide_m"]) >= 0.0055  # slid about its slip limit (6 mm) before it slipped out


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_quick_tactile_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "t2h", "demo", "--tactile", "--quick", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=170)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "T2H demo summary" in r.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["calibration"]["state"] == "calibrated"
    assert s["peak_f"] > 0.4
    assert all(v > 100 for v in s["frames"].values())
    assert s["latency_frame_to_feedback_ms"]["samples"] > 100
    assert set(s["exit_codes"].values()) == {0}
    png = (out / "feedback.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert (out / "logs" / "haptics.log").exists()
