"""Scaling: 2..32 simulated DIGITs at QVGA 60 Hz (and 2 at VGA 30 Hz) through the haptics service.

For each configuration, every process of the rig is started fresh (:mod:`.rig`), calibrated, and
measured over a window: per sensor, the frames published (the sensor processes' health) and the
frames the haptics service processed (its health): the achieved rate and the drops
(``1 - processed / published``); the frame -> feedback latency at this process (arrival - the
newest frame stamp in the feedback); the CPU share of every process. With 32 sensors the split
configuration runs too: two haptics processes with 16 sensors each (``haptics.sensors``).

The saturation point is the first configuration with more than 1 % of the frames dropped.
"""
from __future__ import annotations

import time

from .common import cpu_seconds, loadavg, stats
from .rig import Rig

DROP_LIMIT = 0.01
QVGA_COUNTS = [2, 4, 8, 16, 24, 32]


def measure(rig: Rig, window_s: float) -> dict:
    names = [c.name for c in rig.sensors] + [c.name for c in rig.haptics]
    t_start = time.monotonic()
    before = {n: rig.counters(n, t_start) for n in names}
    others = {c.name: (c.pid, cpu_seconds(c.pid)) for c in rig.procs.children if c.name not in names}
    t_other0 = time.monotonic()
    t0 = time.time_ns()
    time.sleep(window_s)
    t1 = time.time_ns()
    after = {n: rig.counters(n, time.monotonic()) for n in names}
    t_other1 = time.monotonic()
    published = processed = dropped_in = 0
    cpu = {}
    for c in rig.sensors:
        (u0, c0, k0), (u1, c1, k1) = before[c.name], after[c.name]
        published += sum(c1.get(f"{s}_frames", 0) - c0.get(f"{s}_frames", 0) for s in rig.ids)
        cpu[c.name] = round(100 * (k1 - k0) / (u1 - u0), 1)
    span = 0.0
    for c in rig.haptics:
        (u0, c0, k0), (u1, c1, k1) = before[c.name], after[c.name]
        ids = rig.haptics_sensors[c.name]
        processed += sum(c1.get(f"{s}_frames", 0) - c0.get(f"{s}_frames", 0) for s in ids)
        dropped_in += c1.get("dropped_in", 0) - c0.get("dropped_in", 0)
        cpu[c.name] = round(100 * (k1 - k0) / (u1 - u0), 1)
        span = max(span, u1 - u0)
    for name, (pid, k0) in others.items():
        k1 = cpu_seconds(pid)
        if k0 is not None and k1 is not None:
            cpu[name] = round(100 * (k1 - k0) / (t_other1 - t_other0), 1)
    lat = [(t - max(m.frame_stamps_ns.values())) / 1e6 for t, m in rig.feedback.window(t0, t1)
           if m.state == "active" and m.frame_stamps_ns]
    late = sum(1 for _, m in rig.feedback.window(t0, t1) if m.late_sensors)
    n_fb = len(rig.feedback.window(t0, t1))
    drops = 1.0 - processed / published if published else None
    return {"sensors": len(rig.ids), "published": published, "processed": processed,
            "drops": None if drops is None else round(max(0.0, drops), 4), "dropped_in_buffer": dropped_in,
            "rate_hz_per_sensor": round(processed / len(rig.ids) / span, 1) if span else None,
            "feedback_per_s": round(n_fb / window_s, 1), "late_pairs_pct": round(100 * late / n_fb, 1) if n_fb else None,
            "latency_ms": stats(lat), "cpu_pct": cpu, "loadavg": loadavg()}


def run(quick: bool = False, log_dir: str = "out/bench/logs/scaling") -> dict:
    window_s = 3.0 if quick else 10.0
    configs: list[tuple[str, dict]] = []
    for n in ([2] if quick else QVGA_COUNTS):
        configs.append((f"{n} QVGA 60 Hz", {"n_sensors": n}))
    if not quick:
        configs.append(("32 QVGA 60 Hz, 2 haptics", {"n_sensors": 32, "haptics_split": 2}))
    configs.append(("2 VGA 30 Hz", {"n_sensors": 2, "resolution": "VGA", "fps": 30.0}))
    res: dict = {"bench": "scaling", "window_s": window_s, "drop_limit": DROP_LIMIT, "configs": {}}
    for label, kw in configs:
        try:
            with Rig(f"{log_dir}/{label.replace(' ', '_').replace(',', '')}", **kw) as rig:
                res["configs"][label] = measure(rig, window_s)
        except RuntimeError as exc:  # a configuration that does not even start is saturated too
            res["configs"][label] = {"sensors": kw["n_sensors"], "error": str(exc)[:500], "loadavg": loadavg()}
    sat = None
    for label, r in res["configs"].items():
        if "QVGA" in label and "haptics" not in label and (r.get("error") or (r.get("drops") or 0) > DROP_LIMIT):
            sat = r["sensors"]
            break
    res["saturation_sensors"] = sat
    one32 = res["configs"].get("32 QVGA 60 Hz", {})
    split32 = res["configs"].get("32 QVGA 60 Hz, 2 haptics", {})
    ok = [x for x in (one32, split32) if x and not x.get("error") and (x.get("drops") or 0) <= DROP_LIMIT]
    res["meets_target"] = bool(ok) if not quick else None
    if not quick and not ok:
        res["missed"] = (f"32 QVGA sensors at 60 Hz drop {one32.get('drops')} (one haptics process) / "
                         f"{split32.get('drops')} (two): the machine's two cores are saturated "
                         f"(load {one32.get('loadavg')})")
    return res


def rows(res: dict) -> list[tuple[str, str, str]]:
    out = []
    for label, r in res["configs"].items():
        if r.get("error"):
            out.append((f"scaling {label}", "did not run", r["error"][:80]))
            continue
        lat = r["latency_ms"]
        out.append((f"scaling {label}", f"{r['rate_hz_per_sensor']} Hz/sensor, drops {100 * (r['drops'] or 0):.2f} %",
                    f"latency p50 {lat.get('p50')} / p99 {lat.get('p99')} ms; CPU % {r['cpu_pct']}"))
    return out
