"""End to end over real processes on loopback, each path beside its bare-transport floor.

Paths (ours):

- **frame -> feedback**: ``t2h sensor`` (one simulated DIGIT, QVGA 60 Hz) -> router -> ``t2h
  haptics`` -> router -> this process; latency = arrival of the feedback - acquisition stamp of
  the newest frame in it;
- **frame -> haptic frame**: the same, on through ``t2h quest-bridge`` -> its TCP socket -> a
  stand-in Quest app (:mod:`.quest`); latency = arrival of the haptic frame - the frame's stamp
  (matched through the amplitude it carries, the gel being pressed so amplitudes differ);
- **controller -> command**: the stand-in app's samples -> bridge (stamp = arrival there) ->
  router -> ``t2h commander`` (kinematic backend); latency = the commander's own figure
  (``controller_to_command`` in its health: sample stamp -> the control cycle that issues the
  velocity command).

Floors (:mod:`.floor`): the same hops with the same payload sizes and nothing else: a source, a
relay, a TCP writer, a TCP reader and a sink, all bare Zenoh clients of the same router.

Ours and the floor alternate in rounds (the other side paused with SIGSTOP), so both see the same
load; every round's figures are kept, and the summary is over all rounds.
"""
from __future__ import annotations

import json
import struct
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import ControllerState, HapticFeedback, Header, SimContact
from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.launcher import free_port
from t2h.services.runtime.service import open_session
from t2h.services.sensor.logic import PIXELS_OFFSET

from .common import HealthWatch, Procs, loadavg, ratio, stats, wait_for
from .quest import FakeQuest

ROBOT = "panda"
FLOOR = "floor"  # the floor's keys: the same key shapes under another robot id
TARGET_P50_RATIO = 1.4
TARGET_P99_RATIO = 2.0
_STAMP = struct.Struct("<q")


def payload_sizes() -> dict[str, int]:
    """The payload sizes of the T2H messages on each hop (the floor sends the same sizes)."""
    h = Header(seq=123456, stamp_ns=time.time_ns(), source="haptics")
    fb = HapticFeedback(header=h, amplitude=0.4321, p=0.0123, frame_stamps_ns={"left": time.time_ns()})
    cs = ControllerState(header=Header(seq=123456, stamp_ns=time.time_ns(), source="quest_bridge"), hand="right",
                         linear_mps=(0.01, 0.02, 0.03), angular_radps=(0.1, 0.2, 0.3), button_a=True,
                         app="quest2ros", session=1)
    return {"frame": PIXELS_OFFSET + 320 * 240 * 3, "feedback": len(fb.encode()), "controller": len(cs.encode())}


class Recorder:
    """This process's subscribers: our feedback and the floor's, with arrival times."""

    def __init__(self, session):
        self.fb: list[tuple[int, HapticFeedback]] = []
        self.floor_fb: list[tuple[int, int]] = []  # (arrival ns, latency ns)
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber(keys.haptic_feedback(ROBOT), self._on_fb),
                      session.declare_subscriber(keys.haptic_feedback(FLOOR), self._on_floor)]

    def _on_fb(self, sample) -> None:
        t = time.time_ns()
        msg = decode(sample.payload.to_bytes(), HapticFeedback)
        with self._lock:
            self.fb.append((t, msg))

    def _on_floor(self, sample) -> None:
        t = time.time_ns()
        stamp = _STAMP.unpack_from(sample.payload.to_bytes())[0]
        with self._lock:
            self.floor_fb.append((t, t - stamp))

    def feedback(self, t0: int, t1: int) -> list[tuple[int, HapticFeedback]]:
        with self._lock:
            return [(t, m) for t, m in self.fb if t0 <= t < t1 and m.state == "active" and m.frame_stamps_ns]

    def floor(self, t0: int, t1: int) -> list[float]:
        with self._lock:
            return [lat / 1e6 for t, lat in self.floor_fb if t0 <= t < t1]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def bridge_latencies(fb: list[tuple[int, HapticFeedback]], haptic: list[tuple[int, bytes]]) -> list[float]:
    """Frame stamp -> haptic frame at the app [ms], matching frames by the amplitude they carry
    (float32 on the wire); amplitudes seen more than once in the window are left out."""
    by_amp: dict[float, list[int]] = {}
    for _, m in fb:
        a = float(np.float32(m.amplitude))
        by_amp.setdefault(a, []).append(max(m.frame_stamps_ns.values()))
    out = []
    for t, payload in haptic:
        if len(payload) < 8:
            continue
        _freq, amp = struct.unpack_from("<ff", payload)
        stamps = by_amp.get(float(np.float32(amp)))
        if stamps is not None and len(stamps) == 1 and amp > 0:
            out.append((t - stamps[0]) / 1e6)
    return out


def run(quick: bool = False, log_dir: str = "out/bench/logs/latency") -> dict:
    rounds, seg_s, warm_s = (1, 1.5, 0.5) if quick else (4, 5.0, 0.8)
    sizes = payload_sizes()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bridge_port, floor_out_port, floor_in_port = free_port(), free_port(), free_port()
    sink_log = Path(tempfile.mkdtemp(prefix="t2h-bench-")) / "sink.log"
    env = {"T2H_ZENOH__CONNECT": json.dumps([endpoint])}
    res: dict = {"bench": "latency", "sizes_bytes": sizes, "rounds": rounds, "segment_s": seg_s, "loadavg_start": loadavg()}
    quests: list[FakeQuest] = []
    procs = Procs(log_dir, env)
    session = rec = health = None
    stop_press = threading.Event()
    try:
        procs.t2h("router", ["router", "--set", f'router.listen=["{endpoint}"]'])
        session = open_session(ZenohConfig(mode="client", connect=[endpoint]))
        rec = Recorder(session)
        health = HealthWatch(session, ROBOT)
        sensor = procs.t2h("sensor", ["sensor", "--set", 'sensor.ids=["left"]'])
        procs.t2h("haptics", ["haptics", "--set", 'haptics.sensors=["left"]', "--set", "haptics.calibrate_on_start=true"])
        procs.t2h("quest_bridge", ["quest-bridge", "--set", f"quest_bridge.port={bridge_port}",
                                   "--set", 'quest_bridge.host="127.0.0.1"'])
        procs.t2h("commander", ["commander", "--set", "commander.backend=kinematic"])
        floor = "t2h.bench.floor"
        fsrc = procs.module("floor_source", floor, ["source", "--connect", endpoint, "--keys",
                                                    keys.tactile_frame(FLOOR, "left"), "--size", str(sizes["frame"])])
        procs.module("floor_relay", floor, ["relay", "--connect", endpoint, "--in", keys.tactile_frame(FLOOR, "left"),
                                            "--out", keys.haptic_feedback(FLOOR), "--size", str(sizes["feedback"])])
        procs.module("floor_tcp_out", floor, ["tcp-out", "--connect", endpoint, "--in", keys.haptic_feedback(FLOOR),
                                              "--port", str(floor_out_port)])
        procs.module("floor_tcp_in", floor, ["tcp-in", "--connect", endpoint, "--port", str(floor_in_port),
                                             "--out", keys.controller_state(FLOOR, "right"), "--qos", "CONTROL",
                                             "--size", str(sizes["controller"])])
        procs.module("floor_sink", floor, ["sink", "--connect", endpoint, "--in", keys.controller_state(FLOOR, "right"),
                                           "--log", str(sink_log)])
        app = FakeQuest("127.0.0.1", bridge_port, rate_hz=72.0)
        floor_app_out = FakeQuest("127.0.0.1", floor_out_port, rate_hz=0, register=False)
        floor_app_in = FakeQuest("127.0.0.1", floor_in_port, rate_hz=72.0, register=False)
        quests += [app, floor_app_out, floor_app_in]

        # Press the gel gently and keep changing the depth: amplitudes differ frame to frame.
        press_pub = session.declare_publisher(keys.sim_contact(ROBOT, "left"))

        def press() -> None:
            i = 0
            while not stop_press.wait(0.02):
                depth = 0.0005 + 0.0003 * np.sin(i / 25)
                press_pub.put(SimContact(header=Header(seq=i, stamp_ns=time.time_ns(), source="bench"),
                                         sensor_id="left", depth_m=float(depth), radius_m=0.008).encode())
                i += 1

        threading.Thread(target=press, daemon=True).start()
        wait_for(lambda: rec.feedback(0, 2**63), 90, "active feedback (calibrated haptics)", procs)

        rounds_out = []
        for r in range(rounds):
            # -- the floor: our sensor paused, the floor source running
            sensor.pause()
            app.paused = True
            fsrc.resume()
            floor_app_in.paused = False
            time.sleep(warm_s)
            t0 = time.time_ns()
            time.sleep(seg_s)
            t1 = time.time_ns()
            floor_fb = rec.floor(t0, t1)
            floor_bridge = [(t - _STAMP.unpack_from(p)[0]) / 1e6 for t, p in floor_app_out.haptics(t0) if t < t1]
            floor_ctl = [int(line.split()[1]) / 1e6 for line in sink_log.read_text().splitlines()
                         if t0 <= int(line.split()[0]) < t1]
            # -- ours: the floor paused, our sensor running; the app arms the deadman again
            fsrc.pause()
            floor_app_in.paused = True
            sensor.resume()
            app.button_a = False
            app.paused = False
            time.sleep(0.2)
            app.button_a = True
            time.sleep(warm_s)
            t0 = time.time_ns()
            time.sleep(seg_s)
            t1 = time.time_ns()
            fb = rec.feedback(t0, t1)
            ours_fb = [(t - max(m.frame_stamps_ns.values())) / 1e6 for t, m in fb]
            ours_bridge = bridge_latencies(fb, [(t, p) for t, p in app.haptics(t0) if t < t1])
            h = health.after("commander", time.monotonic())
            ctl = {k.removeprefix("controller_to_command_"): v for k, v in h.latency_ms.items()
                   if k.startswith("controller_to_command_")}
            rounds_out.append({
                "frame_to_feedback": {"ours": stats(ours_fb), "floor": stats(floor_fb)},
                "frame_to_bridge": {"ours": stats(ours_bridge), "floor": stats(floor_bridge)},
                "controller_to_command": {"ours": ctl, "floor": stats(floor_ctl)},
                "loadavg": loadavg(),
            })
            res.setdefault("_samples", {}).setdefault("ours_fb", []).extend(ours_fb)
            res["_samples"].setdefault("floor_fb", []).extend(floor_fb)
            res["_samples"].setdefault("ours_bridge", []).extend(ours_bridge)
            res["_samples"].setdefault("floor_bridge", []).extend(floor_bridge)
            res["_samples"].setdefault("floor_ctl", []).extend(floor_ctl)
            procs.check()
        res["per_round"] = rounds_out
    finally:
        stop_press.set()
        for q in quests:
            q.close()
        if rec is not None:
            rec.close()
        if health is not None:
            health.close()
        if session is not None:
            session.close()
        procs.stop()
    s = res.pop("_samples", {})
    summary = {}
    for path, ours_key, floor_key in (("frame_to_feedback", "ours_fb", "floor_fb"),
                                      ("frame_to_bridge", "ours_bridge", "floor_bridge")):
        o, f = stats(s.get(ours_key, [])), stats(s.get(floor_key, []))
        summary[path] = {"ours": o, "floor": f, "ratio_p50": ratio(o.get("p50"), f.get("p50")),
                         "ratio_p99": ratio(o.get("p99"), f.get("p99"))}
    ctl_rounds = [r["controller_to_command"]["ours"] for r in res.get("per_round", []) if r["controller_to_command"]["ours"]]
    ctl = {k: round(float(np.median([c[k] for c in ctl_rounds])), 3) for k in ("p50", "p99", "max")
           if ctl_rounds and all(k in c for c in ctl_rounds)}
    fctl = stats(s.get("floor_ctl", []))
    summary["controller_to_command"] = {"ours": ctl, "floor": fctl, "ratio_p50": ratio(ctl.get("p50"), fctl.get("p50")),
                                        "ratio_p99": ratio(ctl.get("p99"), fctl.get("p99")),
                                        "note": "ours: the commander's own window (median over rounds); includes the "
                                                "wait for its next control cycle (200 Hz)"}
    res["summary"] = summary
    res["loadavg_end"] = loadavg()
    for v in summary.values():
        o, f = v["ours"].get("p50"), v["floor"].get("p50")
        v["added_p50_ms"] = None if o is None or f is None else round(o - f, 3)
    ff = summary["frame_to_feedback"]
    res["targets"] = {"p50_ratio": TARGET_P50_RATIO, "p99_ratio": TARGET_P99_RATIO,
                      "p50_met": ff["ratio_p50"] is not None and ff["ratio_p50"] <= TARGET_P50_RATIO,
                      "p99_met": ff["ratio_p99"] is not None and ff["ratio_p99"] <= TARGET_P99_RATIO}
    if not quick and not (res["targets"]["p50_met"] and res["targets"]["p99_met"]):
        res["missed"] = (f"frame -> feedback p50 {ff['ours'].get('p50')} ms = {ff['ratio_p50']}x the floor "
                         f"(target {TARGET_P50_RATIO}x), p99 {ff['ratio_p99']}x (target {TARGET_P99_RATIO}x): the "
                         f"service adds {ff['added_p50_ms']} ms at p50 (Algorithm 1, decoding, composing and "
                         f"publishing), at load {res['loadavg_end']}")
    return res


def rows(res: dict) -> list[tuple[str, str, str]]:
    out = []
    for path, v in res["summary"].items():
        o, f = v["ours"], v["floor"]
        out.append((path, f"p50 {o.get('p50')} ms, p99 {o.get('p99')} ms",
                    f"floor p50 {f.get('p50')} / p99 {f.get('p99')} ms; ratio {v['ratio_p50']} / {v['ratio_p99']}"))
    return out
