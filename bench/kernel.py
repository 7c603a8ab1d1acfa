"""Per-frame cost of Algorithm 1 on a 320x240 DIGIT frame: the vectorised kernel vs the float baseline.

Both run in the same process on the same frames, so the ratio is meaningful on a shared, noisy
machine; the absolute figure is checked against the issue's target (150 us per frame per sensor).
"""
from __future__ import annotations

import json
import time

import cv2

from t2h.schemas.messages import Header, SimContact
from t2h.services.tactile import reference as ref
from t2h.services.tactile.detector import Calibration
from t2h.services.tactile.gel import SimGel

TARGET_US = 150.0


def _frames(width, height, count, seed=0):
    gel = SimGel(width, height, seed=seed)
    h = Header(seq=0, stamp_ns=0, source="bench")
    frames = []
    for i in range(count):
        depth = 0.0012 * (i % 10) / 10
        frames.append(gel.render(SimContact(header=h, sensor_id="left", depth_m=depth, radius_m=0.008) if depth else None))
    return gel, frames


def _time(fn, frames, repeats):
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for f in frames:
            fn(f)
        best = min(best, (time.perf_counter() - t0) / len(frames))
    return best * 1e6


def run(width=320, height=240, frames=200, repeats=7, compat="paper", threads=1) -> dict:
    cv2.setNumThreads(threads)
    gel, test_frames = _frames(width, height, frames)
    cal = Calibration(compat=compat)
    cal_frames = []
    while True:
        f = gel.render(None)
        cal_frames.append(f)
        if cal.add(f):
            break
    det = cal.detector
    R = ref.reference_image(cal_frames[: cal.n])
    history: list = []

    def baseline(f):
        nonlocal history
        _, b = ref.variation_ratio(f, history, R, det.eta, compat)
        history = [b]

    for f in test_frames[:20]:  # warm-up
        det.step(f)
        baseline(f)
    kernel_us = _time(det.step, test_frames, repeats)
    base_us = _time(baseline, test_frames[: max(20, frames // 5)], max(2, repeats // 2))
    return {
        "bench": "kernel",
        "frame": f"{width}x{height}x3",
        "compat": compat,
        "opencv_threads": threads,
        "kernel_us_per_frame": round(kernel_us, 1),
        "float_baseline_us_per_frame": round(base_us, 1),
        "speedup_vs_float": round(base_us / kernel_us, 1),
        "target_us": TARGET_US,
        "meets_target": kernel_us < TARGET_US,
    }


def main(argv=None) -> dict:
    res = run()
    print(json.dumps(res, indent=2))
    return res
