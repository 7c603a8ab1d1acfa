"""CPU of the haptics service per frame, measured as a user would, and the autonomy's idle cost.

Two simulated DIGITs at QVGA 60 Hz, the haptics service running as it runs in ``t2h up``, the
autonomy idle beside it (frames flowing, nothing touching, robot state from a kinematic
commander). Haptics CPU per frame = the process's CPU time (user + system, from /proc: every
thread, Zenoh's included) over a window / the frames it processed in that window (its health
counters). Variants alternate in the same run, each a fresh haptics process:

- ``default``: the service's own settings (``opencv_threads = 1``, ``pairing = "pairs"``);
- ``opencv_pool``: ``opencv_threads = 0`` (OpenCV's default pool, one thread per core: the
  behaviour before issue 9);
- ``latest``: ``pairing = "latest"`` (one feedback per frame instead of per pair).
"""
from __future__ import annotations

import json
import time

from .common import cpu_seconds, loadavg, wait_for
from .rig import Rig, sensor_ids

TARGET_MS_PER_FRAME = 0.6
VARIANTS = {
    "default": [],
    "opencv_pool": ["--set", "haptics.opencv_threads=0"],
    "latest": ["--set", 'haptics.pairing="latest"'],
}


def _frames(counters: dict, ids: list[str]) -> int:
    return sum(counters.get(f"{s}_frames", 0) for s in ids)


def measure_haptics(rig: Rig, window_s: float) -> dict:
    name = rig.haptics[0].name
    ids = rig.haptics_sensors[name]
    up0, c0, cpu0 = rig.counters(name, time.monotonic())
    time.sleep(window_s)
    up1, c1, cpu1 = rig.counters(name, time.monotonic())
    frames = _frames(c1, ids) - _frames(c0, ids)
    cpu = cpu1 - cpu0
    fb = c1.get("feedback_out", 0) - c0.get("feedback_out", 0)
    return {"frames": frames, "cpu_s": round(cpu, 3), "window_s": round(up1 - up0, 2),
            "ms_per_frame": round(1000 * cpu / frames, 3) if frames else None,
            "cpu_pct": round(100 * cpu / (up1 - up0), 1), "feedback_per_s": round(fb / (up1 - up0), 1),
            "frames_per_s": round(frames / (up1 - up0), 1), "loadavg": loadavg()}


def run(quick: bool = False, log_dir: str = "out/bench/logs/cpu") -> dict:
    rounds, window_s = (1, 2.0) if quick else (2, 10.0)
    variants = ["default"] if quick else list(VARIANTS)
    res: dict = {"bench": "cpu", "sensors": "2 x QVGA 60 Hz", "window_s": window_s, "rounds": rounds,
                 "target_ms_per_frame": TARGET_MS_PER_FRAME, "variants": {v: [] for v in variants}, "autonomy": []}
    for r in range(rounds):
        for v in variants:
            extra = {"commander": ["commander", "--set", "commander.backend=kinematic"],
                     "autonomy": ["autonomy", "--set", f"autonomy.sensors={json.dumps(sensor_ids(2))}"]}
            with Rig(f"{log_dir}/{v}{r}", n_sensors=2, haptics_args=VARIANTS[v], extra=extra) as rig:
                auto = next(c for c in rig.procs.children if c.name == "autonomy")
                wait_for(lambda: (h := rig.health.get("autonomy")) is not None and h.state == "ok", 60,
                         "the autonomy idle with fresh inputs", rig.procs)
                a_cpu0, t0 = cpu_seconds(auto.pid), time.monotonic()
                res["variants"][v].append(measure_haptics(rig, window_s))
                a_cpu1, t1 = cpu_seconds(auto.pid), time.monotonic()
                h = rig.health.get("autonomy")
                if v == "default":
                    res["autonomy"].append({"state": "idle", "cpu_pct": round(100 * (a_cpu1 - a_cpu0) / (t1 - t0), 2),
                                            "frames_received": h.counters.get("frames_in") if h else None,
                                            "loadavg": loadavg()})
    summary = {}
    for v, runs in res["variants"].items():
        ms = [x["ms_per_frame"] for x in runs if x["ms_per_frame"] is not None]
        summary[v] = {"ms_per_frame": round(sum(ms) / len(ms), 3) if ms else None,
                      "cpu_pct": round(sum(x["cpu_pct"] for x in runs) / len(runs), 1),
                      "feedback_per_s": runs[-1]["feedback_per_s"], "frames_per_s": runs[-1]["frames_per_s"]}
    res["summary"] = summary
    d = summary["default"]["ms_per_frame"]
    res["meets_target"] = d is not None and d <= TARGET_MS_PER_FRAME
    if not quick and not res["meets_target"]:
        res["missed"] = (f"haptics {d} ms CPU per frame > {TARGET_MS_PER_FRAME} ms at load "
                         f"{res['variants']['default'][-1]['loadavg']}")
    return res


def rows(res: dict) -> list[tuple[str, str, str]]:
    out = []
    for v, s in res["summary"].items():
        out.append((f"haptics CPU ({v})", f"{s['ms_per_frame']} ms/frame, {s['cpu_pct']} % of a core",
                    f"{s['frames_per_s']} frames/s, {s['feedback_per_s']} feedback/s"))
    for a in res["autonomy"][:1]:
        out.append(("autonomy idle", f"{a['cpu_pct']} % of a core", f"frames received {a['frames_received']}"))
    return out
