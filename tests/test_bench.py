"""``t2h bench --quick``: every benchmark runs end to end (a smoke run: no figure is asserted)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from t2h.bench.__main__ import BENCHES

from .util import ROOT

pytestmark = [pytest.mark.integration, pytest.mark.timeout(1200)]


def test_quick_bench_runs_every_benchmark_and_writes_results_and_plots(tmp_path):
    out = subprocess.run([sys.executable, "-m", "t2h", "bench", "--quick", "--out", str(tmp_path),
                          "--img", str(tmp_path / "img")], cwd=ROOT, capture_output=True, text=True, timeout=1100)
    assert out.returncode == 0, out.stderr[-4000:]
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["quick"] and set(res["results"]) == set(BENCHES)
    assert not [n for n, r in res["results"].items() if "error" in r], res["results"]
    assert res["machine"]["cores"] and len(res["machine"]["loadavg"]) == 3
    for name in ("latency", "scaling", "hostile"):
        assert (tmp_path / f"{name}.png").stat().st_size > 1000
        assert (tmp_path / "img" / f"bench_{name}.png").exists()
    # the table names every benchmark's rows
    for row in ("kernel QVGA", "frame_to_feedback", "haptics CPU", "scaling 2 QVGA", "service haptics", "JPEG bomb"):
        assert row in out.stdout, out.stdout
    # the figures a reader looks for are there (their values are not asserted)
    k = res["results"]["kernel"]["sizes"]["QVGA"]
    assert k["bit_exact"] and k["ours_us"]["best"] > 0 and k["memory_floor_us"] > 0
    lat = res["results"]["latency"]["summary"]["frame_to_feedback"]
    assert lat["ours"]["n"] > 0 and lat["floor"]["n"] > 0
    assert res["results"]["hostile"]["bomb"]["sent"] > 0
