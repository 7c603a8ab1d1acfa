"""The regression test of Algorithms 1-3: the small recorded session in tests/data (both sensors, a
grasp of the grape, the lift that makes it slip; `t2h sample-session` made it from the simulator)
is replayed through fresh ``t2h haptics`` and ``t2h autonomy`` processes (`t2h replay --services`, in
lockstep: every frame group waits for its feedback), and what they publish must be exactly the
expectation: f of every frame group and every slip event (sensor, frame stamp, #slip, p_bar, zeta).

The expectation is what the services published for this input when it was written, and the session
generator checked then that it equals what the live services published during the recording (see
docs/recording.md). A change to the detector or the mappings that changes any value fails here; a
deliberate one regenerates the expectation with one command (the docstring of the test below).
"""
from __future__ import annotations

import json
import subprocess

import pytest

from t2h.schemas import keys
from t2h.services.recorder import mcapfile
from t2h.services.tools.replay import check, recorded_results

from .util import ROOT, T2H

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]
DATA = ROOT / "tests" / "data"
SESSION = DATA / "grasp_slip.mcap"
EXPECTED = DATA / "grasp_slip.expected.json"


def test_the_sample_session_is_small_complete_and_has_a_slip():
    assert SESSION.stat().st_size < 4_000_000
    res = mcapfile.Scan()
    topics = {r.topic for r in mcapfile.scan(SESSION, res)}
    assert res.finalised
    for s in ("left", "right"):
        assert "/" + keys.tactile_jpeg("panda", s) in topics
    for k in (keys.robot_state("panda"), keys.calibrate("panda"), keys.slip_event("panda"), keys.haptic_feedback("panda")):
        assert "/" + k in topics
    exp = json.loads(EXPECTED.read_text())
    assert exp["slips"] and len(exp["feedback"]) > 100 and all(r["f"] is not None for r in exp["feedback"])
    # the expectation is what the live services published during the recording
    live = recorded_results(str(SESSION), "panda", [r["stamps"] for r in exp["feedback"]])
    assert check(exp, live) == []


def test_replaying_the_session_reproduces_feedback_and_slips_exactly(tmp_path):
    """Regenerate after a deliberate change:
    ``t2h replay tests/data/grasp_slip.mcap --services haptics,autonomy --write-expected tests/data/grasp_slip.expected.json``
    """
    out = tmp_path / "replay.json"
    r = subprocess.run(T2H + ["replay", str(SESSION), "--services", "haptics,autonomy", "--out", str(out),
                              "--check", str(EXPECTED), "--logs", str(tmp_path / "logs")],
                       cwd=ROOT, capture_output=True, text=True, timeout=200)
    result = json.loads(out.read_text()) if out.exists() else {}
    assert r.returncode == 0, r.stderr[-4000:]
    assert result["unacked"] == 0
    assert len(result["slips"]) == len(json.loads(EXPECTED.read_text())["slips"])
