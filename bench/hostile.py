"""Memory of every service under hostile input: a sustained garbage flood and the JPEG bomb.

``t2h up --sim`` runs a grasp (the gripper closed on the plum: haptics active, the autonomy
monitoring, so both take frames), and this process attacks it on every key of the key table
(every sensor, hand and service id the stack uses): random bytes of every size up to and beyond
each key's bound, framed-looking payloads with hostile lengths, for ``rounds`` rounds of
``flood_s`` seconds with rests between. The private resident memory of every service (RssAnon:
what the process allocated) is sampled throughout (the plot); the shared memory it maps is
reported apart (RssShmem: the senders' Zenoh shared-memory pools, the attacker's included,
bounded by their sizes: 16 MiB each by default). Then the JPEG bomb: a TactileFrame of about 800 bytes whose JPEG declares
16000x16000 pixels, on the raw and the jpeg keys of both sensors; the peak resident memory of
haptics and autonomy and the longest gap between two feedback messages are reported.
"""
from __future__ import annotations

import struct
import threading
import time

import cv2
import numpy as np

from t2h.schemas import keys
from t2h.schemas.messages import Header, TactileFrame

from .common import loadavg, peak_rss_mb, private_mb, rss_mb, shared_mb
from .stack import Stack

SENSORS = ("left", "right")
BOMB_SIDE = 16000
#: the flood's pace: payloads per second, and bytes per second at most
FLOOD_RATE_HZ = 400
FLOOD_BYTES_PER_S = 60e6


def bomb_frame(sensor: str = "left", side: int = BOMB_SIDE) -> bytes:
    """A TactileFrame (JPEG) declaring 320x240 whose JPEG data says ``side`` x ``side`` pixels."""
    ok, buf = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    data = bytearray(buf.tobytes())
    i = 2
    while i < len(data):  # patch the SOF0 height and width
        marker, length = data[i + 1], (data[i + 2] << 8) | data[i + 3]
        if marker == 0xC0:
            struct.pack_into(">HH", data, i + 5, side, side)
            break
        i += 2 + length
    return TactileFrame(header=Header(seq=0, stamp_ns=time.time_ns(), source="attacker"), sensor_id=sensor,
                        height=240, width=320, encoding="jpeg", data=bytes(data)).encode()


def flood_keys(robot: str = "panda") -> list[str]:
    """Every key of the key table with the stack's ids filled in (liveliness excluded)."""
    ids = {"sensor": SENSORS, "hand": ("left", "right"),
           "service": ("haptics", "autonomy", "commander", "sensor", "world", "quest_bridge"), "instance": ("x",)}
    out = []
    for spec in keys.KEY_TABLE:
        if spec.payload is None:
            continue
        names = [n for n in ("sensor", "hand", "service", "instance") if "{" + n + "}" in spec.template]
        combos = [{}]
        for n in names:
            combos = [dict(c, **{n: v}) for c in combos for v in ids[n]]
        out += [spec.key(robot, **c) for c in combos]
    return out


def garbage_pool(rng: np.random.Generator) -> list[bytes]:
    """Payloads an attacker would try: random bytes from 1 B to 24 MB, and framed-looking ones."""
    sizes = [1, 7, 64, 500, 4_000, 60_000, 70_000, 300_000, 1_000_000, 4_000_000, 16_000_000, 24_000_000]
    pool = [rng.bytes(n) for n in sizes]
    pool.append(struct.pack("<BII", 0xC1, 2**32 - 1, 2**32 - 1) + rng.bytes(64))  # hostile framing
    pool.append(struct.pack("<BII", 0xC1, 8, 17) + b"\xdf\xff\xff\xff\xff" + rng.bytes(300))  # hostile map length
    pool.append(b"\xc6\xff\xff\xff\xff" + rng.bytes(32))  # hostile bin length
    return pool


class Flood:
    """Publishes garbage from a thread while :attr:`on` is set."""

    def __init__(self, session, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.pool = garbage_pool(rng)
        self.pubs = [session.declare_publisher(k) for k in flood_keys()]
        self.on = threading.Event()
        self.sent = 0
        self.sent_bytes = 0
        self._stop = threading.Event()
        self._rng = rng
        self._t = threading.Thread(target=self._run, daemon=True, name="flood")
        self._t.start()

    def _run(self) -> None:
        period = 1.0 / FLOOD_RATE_HZ
        budget = 0.0
        last = time.monotonic()
        while not self._stop.wait(period):
            if not self.on.is_set():
                continue
            now = time.monotonic()
            budget = min(FLOOD_BYTES_PER_S, budget + (now - last) * FLOOD_BYTES_PER_S)
            last = now
            payload = self.pool[int(self._rng.integers(len(self.pool)))]
            if len(payload) > budget:
                payload = self.pool[int(self._rng.integers(6))]  # a small one instead
            budget -= len(payload)
            self.pubs[int(self._rng.integers(len(self.pubs)))].put(payload)
            self.sent += 1
            self.sent_bytes += len(payload)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        for p in self.pubs:
            p.undeclare()


def run(quick: bool = False, log_dir: str = "out/bench/logs/hostile") -> dict:
    rounds, flood_s, rest_s = (1, 2.0, 1.0) if quick else (4, 15.0, 5.0)
    res: dict = {"bench": "hostile", "rounds": rounds, "flood_s": flood_s, "rest_s": rest_s,
                 "flood_rate_hz": FLOOD_RATE_HZ, "flood_mb_per_s": FLOOD_BYTES_PER_S / 1e6, "loadavg_start": loadavg()}
    samples: list[dict] = []
    shared: list[dict] = []
    phases: list[tuple[float, float, str]] = []
    with Stack(log_dir) as st:
        st.connect_app()
        st.grasp()
        time.sleep(2.0)  # the autonomy takes its references and monitors: it now receives frames
        t_base = time.monotonic()
        stop = threading.Event()

        def sample() -> None:
            while not stop.wait(0.25):
                samples.append({"t": round(time.monotonic() - t_base, 2),
                                **{n: private_mb(p) for n, p in st.pids.items()}})
                shared.append({n: shared_mb(p) for n, p in st.pids.items()})

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        flood = Flood(st.session)
        try:
            time.sleep(rest_s)
            for _ in range(rounds):
                t0 = time.monotonic() - t_base
                flood.on.set()
                time.sleep(flood_s)
                flood.on.clear()
                phases.append((t0, time.monotonic() - t_base, "flood"))
                time.sleep(rest_s)
            # the JPEG bomb, on the raw and jpeg keys of both sensors
            bombs = {s: bomb_frame(s) for s in SENSORS}
            res["bomb_bytes"] = len(bombs["left"])
            peak0 = {n: peak_rss_mb(st.pids[n]) for n in ("haptics", "autonomy")}
            rss0 = {n: rss_mb(st.pids[n]) for n in ("haptics", "autonomy")}
            pubs = [(st.session.declare_publisher(k("panda", s)), s)
                    for k in (keys.tactile_frame, keys.tactile_jpeg) for s in SENSORS]
            t0 = time.monotonic() - t_base
            tb0 = time.time_ns()
            for _ in range(20 if quick else 200):
                for p, s in pubs:
                    p.put(bombs[s])
                time.sleep(0.01)
            time.sleep(1.0)
            tb1 = time.time_ns()
            phases.append((t0, time.monotonic() - t_base, "bomb"))
            for p, _ in pubs:
                p.undeclare()
            fb = [t for t, m in st.feedback.window(tb0, tb1)]
            gaps = np.diff(fb) / 1e6 if len(fb) > 1 else np.array([])
            res["bomb"] = {
                "sent": (20 if quick else 200) * len(pubs),
                "peak_rss_growth_mb": {n: round((peak_rss_mb(st.pids[n]) or 0) - (peak0[n] or 0), 1) for n in peak0},
                "rss_growth_mb": {n: round((rss_mb(st.pids[n]) or 0) - (rss0[n] or 0), 1) for n in rss0},
                "feedback_max_gap_ms": round(float(gaps.max()), 1) if gaps.size else None,
                "feedback_messages": len(fb),
            }
            time.sleep(rest_s)
        finally:
            stop.set()
            sampler.join(2)
            flood.close()
        res["flood_sent"] = {"payloads": flood.sent, "mb": round(flood.sent_bytes / 1e6, 1)}
        h = {n: st.health.get(n) for n in ("haptics", "autonomy", "commander", "quest_bridge", "world", "sensor")}
        res["dropped"] = {n: {"oversize_in": m.counters.get("oversize_in"), "decode_errors": m.counters.get("decode_errors")}
                          for n, m in h.items() if m is not None}
    services = [k for k in samples[0] if k != "t"] if samples else []
    base = {n: np.median([s[n] for s in samples if s["t"] < rest_s and s[n] is not None] or [0]) for n in services}
    res["private_mb"] = {n: {"before": round(float(base[n]), 1),
                             "max": max(s[n] for s in samples if s[n] is not None),
                             "end": samples[-1][n]} for n in services}
    res["private_growth_mb"] = {n: round(res["private_mb"][n]["end"] - res["private_mb"][n]["before"], 1)
                                for n in services}
    res["shared_max_mb"] = {n: max((x[n] or 0) for x in shared) for n in services} if shared else {}
    res["samples"] = samples
    res["phases"] = phases
    res["loadavg_end"] = loadavg()
    return res


def rows(res: dict) -> list[tuple[str, str, str]]:
    out = []
    for n, r in res["private_mb"].items():
        out.append((f"flood {n}", f"private {r['before']} -> {r['end']} MB (max {r['max']})",
                    f"growth {res['private_growth_mb'][n]} MB; shared pools mapped <= {res['shared_max_mb'].get(n)} MB"))
    b = res.get("bomb")
    if b:
        out.append(("JPEG bomb", f"peak RSS growth {b['peak_rss_growth_mb']} MB",
                    f"feedback max gap {b['feedback_max_gap_ms']} ms"))
    return out
