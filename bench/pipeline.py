"""Frame-to-feedback latency over Zenoh, separate processes on loopback, against the frame transport.

Baseline: the one-way latency of a raw 320x240 frame from the sensor process to a receiver
(acquisition stamp -> arrival). Measured: acquisition stamp of the newest frame used -> arrival of
the haptic feedback computed from it (frame hop + Algorithm 1-2 + feedback hop). Same processes,
same run, so the ratio and the difference (the haptics service's own cost) mean something on a
shared machine.
"""
from __future__ import annotations

import json
import threading
import time

import numpy as np

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import HapticFeedback, TactileFrame
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import ProcessGroup, free_port
from t2h.services.runtime.service import open_session


def _stats(a):
    a = np.asarray(a)
    return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "n": int(a.size)}


def run(seconds: float = 10.0, log_dir: str = "out/bench/logs") -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    group = ProcessGroup(log_dir, {"T2H_ZENOH__CONNECT": json.dumps([endpoint])})
    frame_lat, fb_lat = [], []
    measuring = threading.Event()
    session = None
    subs = []
    try:
        group.start("router", ["router", "--set", f'router.listen=["{endpoint}"]'])
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))

        def on_frame(s):
            now = time.time_ns()
            if measuring.is_set():
                frame_lat.append((now - decode(s.payload.to_bytes(), TactileFrame).header.stamp_ns) / 1e6)

        def on_fb(s):
            now = time.time_ns()
            m = decode(s.payload.to_bytes(), HapticFeedback)
            if measuring.is_set() and m.state == "active" and m.frame_stamps_ns:
                fb_lat.append((now - max(m.frame_stamps_ns.values())) / 1e6)

        subs = [session.declare_subscriber(keys.tactile_frame("panda", "left"), on_frame),
                session.declare_subscriber(keys.haptic_feedback("panda"), on_fb)]
        group.start("sensor", ["sensor"])
        group.start("haptics", ["haptics", "--set", "haptics.calibrate_on_start=true"])
        deadline = time.monotonic() + 60
        while True:
            measuring.set()
            time.sleep(0.5)
            if fb_lat:
                break
            measuring.clear()
            frame_lat.clear()
            if time.monotonic() > deadline or group.dead():
                raise RuntimeError("pipeline did not start (see out/bench/logs)")
        frame_lat.clear()
        fb_lat.clear()
        time.sleep(seconds)
        measuring.clear()
    finally:
        for s in subs:
            s.undeclare()
        if session is not None:
            session.close()
        group.stop()
    base, pipe = _stats(frame_lat), _stats(fb_lat)
    return {
        "bench": "pipeline",
        "seconds": seconds,
        "baseline_frame_transport_ms": base,
        "frame_to_feedback_ms": pipe,
        "ratio_p50": round(pipe["p50"] / base["p50"], 2),
        "haptics_overhead_p50_ms": round(pipe["p50"] - base["p50"], 3),
    }


def main(argv=None) -> dict:
    res = run()
    print(json.dumps(res, indent=2))
    return res
