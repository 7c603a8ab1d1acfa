"""`t2h demo`: the tactile loop (--tactile) and the whole teleoperation loop, as separate processes."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from .util import ROOT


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


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_quick_loop_demo_picks_the_grape(tmp_path):
    out = tmp_path / "loop"
    r = subprocess.run([sys.executable, "-m", "t2h", "demo", "--quick", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=290)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    assert "T2H demo summary: grape" in r.stdout and "SIMULATION" in r.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["success"] and s["result"] == "placed"
    assert not s["damaged"] and s["drops"] == 0
    assert 0.0 < s["min_opening_cm"] < 2.0 and s["duration_s"] > 5
    assert s["latency_frame_to_feedback_ms"]["samples"] > 100
    assert set(s["exit_codes"].values()) == {0}
    assert (out / "feedback.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
