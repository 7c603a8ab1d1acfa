"""CPU and memory of every service of ``t2h up --sim``, idle and during a grasp.

``t2h up --sim`` started as a user starts it (two simulated DIGITs at QVGA 60 Hz, the kinematic
robot, the world, the Quest bridge); each service's process found by PID. Idle: nothing touches
the gels, no app connected. Grasp: a stand-in Quest app connects, closes the gripper on the plum
until the vibration is felt and holds it (haptics active, autonomy monitoring the grasp). CPU is
the process's user + system time over the window (every thread), memory its resident set.
"""
from __future__ import annotations

import time

from .common import Usage, loadavg, peak_rss_mb
from .stack import Stack


def run(quick: bool = False, log_dir: str = "out/bench/logs/services") -> dict:
    window_s = 3.0 if quick else 10.0
    res: dict = {"bench": "services", "window_s": window_s}
    with Stack(log_dir) as st:
        time.sleep(1.0 if quick else 3.0)  # settle after calibration
        u = Usage(st.pids)
        u.start()
        time.sleep(window_s)
        res["idle"] = u.stop()
        res["idle_loadavg"] = loadavg()
        st.connect_app()
        res["grasp_felt_after_s"] = round(st.grasp(), 2)
        time.sleep(1.0)
        u.start()
        time.sleep(window_s)
        res["grasp"] = u.stop()
        res["grasp_loadavg"] = loadavg()
        a = st.health.get("autonomy")
        res["autonomy_during_grasp"] = None if a is None else {"flags": a.flags, "frames_in": a.counters.get("frames_in")}
        res["peak_rss_mb"] = {n: peak_rss_mb(p) for n, p in st.pids.items()}
    return res


def rows(res: dict) -> list[tuple[str, str, str]]:
    out = []
    for name in res["idle"]:
        i, g = res["idle"][name], res["grasp"][name]
        out.append((f"service {name}", f"idle {i['cpu_pct']} % CPU, {i['rss_mb']} MB",
                    f"grasp {g['cpu_pct']} % CPU, {g['rss_mb']} MB (peak {res['peak_rss_mb'].get(name)} MB)"))
    return out
