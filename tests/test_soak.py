"""Soak: the whole simulated loop runs for a while (grasp held, arm moving back and forth, vibration
felt at the app, autonomy on) and the memory of every process stays flat.

Every service of ``t2h up --sim`` is its own process (:class:`tests.util.SimLoop`), the operator a Quest
app through the bridge (:class:`tests.util.LoopOperator`). CI runs a short soak (90 s); a longer one is
``T2H_SOAK_S=600 pytest tests/test_soak.py -s`` (any number of seconds).

Flat means: after a warm-up (``WARMUP_S``: imports done, buffers and caches filled), the resident memory
of each process at the end (median of its last three samples) exceeds its level after the warm-up
(median of the first three) by at most ``GROWTH_BOUND_KB`` plus ``GROWTH_BOUND_PER_MIN_KB`` per minute
soaked (8 MB + 0.5 MB/min: a leak of one QVGA frame, 230 kB, a second would exceed it within the short
soak; the processes grow by 0-2 MB in 90 s on this machine). The figures are printed (``-s``) and written to ``soak.json`` in the test folder.
"""
from __future__ import annotations

import json
import os
import statistics
import time

import pytest

from .util import SPEED, LoopOperator, LoopWatch, SimLoop, loop_running, wait_until

SOAK_S = float(os.environ.get("T2H_SOAK_S", "90"))
WARMUP_S = 20.0
SAMPLE_S = 2.0
GROWTH_BOUND_KB = 8 * 1024
GROWTH_BOUND_PER_MIN_KB = 512
WINDOW_S = 10.0  # the loop must have run (grasp, motion, feel) in every window of this length

pytestmark = [pytest.mark.integration, pytest.mark.timeout(int(SOAK_S + WARMUP_S) + 600)]


def test_soak_the_loop_runs_and_memory_stays_flat(tmp_path):
    loop = SimLoop(tmp_path)
    loop.start_all()
    w = LoopWatch(loop.endpoint)
    op = None
    samples: dict[str, list[int]] = {n: [] for n in loop.names}
    windows: list[dict] = []
    try:
        wait_until(lambda: (f := w.feedback.last()) is not None and f.state == "active", 120,
                   what="the haptics service calibrated itself")
        op = LoopOperator(loop.quest_port, w.robot, w.obj)
        t = time.time_ns()
        wait_until(lambda: loop_running(w, op, loop, t), 150, what="the loop running")
        t_start = time.monotonic()
        end = t_start + WARMUP_S + SOAK_S
        win_start, win = time.time_ns(), {"moving": 0, "felt": 0, "autonomy": 0, "checks": 0}
        next_sample = t_start + WARMUP_S
        while time.monotonic() < end:
            time.sleep(0.5)
            assert not loop.dead(), f"died during the soak: {loop.dead()}"
            now_ns = time.time_ns()
            r, a = w.robot.last(), w.autonomy.last()
            win["checks"] += 1
            win["moving"] += bool(r and r.grasped and max(abs(v) for v in r.linear_mps) > 0.8 * SPEED)
            felt = [h.amplitude for h in op.app.haptics("right")[-50:] if h.kernel_ns and h.kernel_ns > now_ns - 10**9]
            win["felt"] += bool(felt and max(felt) > 0.2)
            win["autonomy"] += bool(a and a.enabled and a.state in ("referencing", "monitoring"))
            if now_ns - win_start >= WINDOW_S * 1e9:
                windows.append(win)
                win_start, win = now_ns, {"moving": 0, "felt": 0, "autonomy": 0, "checks": 0}
            if time.monotonic() >= next_sample:
                next_sample += SAMPLE_S
                for n, kb in loop.rss_kb().items():
                    if kb is not None:
                        samples[n].append(kb)
    finally:
        if op is not None:
            op.close()
        w.close()
        codes = loop.stop_all()
    minutes = SOAK_S / 60.0
    bound = GROWTH_BOUND_KB + GROWTH_BOUND_PER_MIN_KB * minutes
    report = {"soak_s": SOAK_S, "bound_kb": round(bound), "windows": windows, "exit_codes": codes, "rss_kb": {}}
    print(f"\nsoak {SOAK_S:.0f} s after a {WARMUP_S:.0f} s warm-up; growth bound {bound / 1024:.1f} MB per process")
    print(f"{'process':14}{'start [MB]':>12}{'end [MB]':>10}{'growth [MB]':>13}{'max [MB]':>10}")
    grown = {}
    for n, xs in samples.items():
        assert len(xs) >= 6, f"{n}: only {len(xs)} memory samples"
        start, last = statistics.median(xs[:3]), statistics.median(xs[-3:])
        grown[n] = last - start
        report["rss_kb"][n] = {"start": start, "end": last, "max": max(xs), "samples": xs}
        print(f"{n:14}{start / 1024:12.1f}{last / 1024:10.1f}{(last - start) / 1024:13.2f}{max(xs) / 1024:10.1f}")
    print(f"operator: {op.rearms} re-arms after watchdog stops; windows (moving/felt/autonomy of checks): "
          + " ".join(f"{x['moving']}/{x['felt']}/{x['autonomy']}of{x['checks']}" for x in windows))
    (tmp_path / "soak.json").write_text(json.dumps(report, indent=1))
    assert all(c == 0 for c in codes.values()), codes  # every process stopped cleanly at the end
    # the loop ran the whole time: in every window the arm moved holding the object, the operator felt it
    # and the autonomy watched (a watchdog stop on a loaded machine pauses a check or two, not a window)
    for x in windows:
        assert x["moving"] > 0 and x["felt"] > 0 and x["autonomy"] > 0, windows
    assert sum(x["moving"] for x in windows) >= 0.5 * sum(x["checks"] for x in windows), windows
    for n, g in grown.items():
        assert g <= bound, f"{n}: resident memory grew {g / 1024:.1f} MB over the soak (bound {bound / 1024:.1f} MB)"
