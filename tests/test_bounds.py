"""Bounded work before trust (issue 8): sizes checked before copying, images before decoding.

- an input drops a payload over its key's bound on the transport's length: counted, never copied;
- a JPEG frame is refused on the raw key, and on the jpeg key its own dimensions (SOF) must match
  the declared ones before it is decoded;
- the JPEG bomb (a TactileFrame of ~800 bytes whose JPEG declares 16000x16000 pixels), sent to
  running ``t2h haptics`` (raw and jpeg inputs) and a monitoring ``t2h autonomy``: their peak
  resident memory grows by less than BOMB_BOUND_MB and the feedback keeps coming (no gap over
  STALL_BOUND_S);
- a garbage flood on every service key (random payloads of every size up to 24 MB, in rounds):
  every service's private resident memory (RssAnon: what it allocates; the senders' Zenoh
  shared-memory pools it maps are bounded by their size and not counted) stays within
  FLOOD_BOUND_MB of its level before the flood, and is flat from round to round (FLAT_BOUND_MB
  between the first and the last round).
"""
from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from t2h.bench.common import peak_rss_mb, private_mb
from t2h.bench.hostile import bomb_frame, flood_keys, garbage_pool
from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, decode
from t2h.schemas.messages import (
    HapticFeedback,
    Header,
    Health,
    RobotState,
    SensorContact,
    SimContact,
    TactileFrame,
)
from t2h.services.runtime.images import frame_to_array, jpeg_shape
from t2h.services.tactile.detector import Calibration
from t2h.services.tactile.gel import SimGel

from .util import Collector, Proc, wait_until

ROBOT = "panda"
SENSORS = ("left", "right")
H0 = Header(seq=0, stamp_ns=0, source="test")
#: the bounds this file holds the services to
BOMB_BOUND_MB = 50
STALL_BOUND_S = 1.0
FLOOD_BOUND_MB = 30
FLAT_BOUND_MB = 15


# ---- unit: the checks themselves -----------------------------------------------------------------
def jpeg(h=60, w=80) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), 120, np.uint8))
    return buf.tobytes()


def test_jpeg_shape_reads_the_frame_header_without_decoding():
    assert jpeg_shape(jpeg(60, 80)) == (60, 80, 3)
    bomb = decode(bomb_frame(), TactileFrame)
    assert len(bomb_frame()) < 1024 and jpeg_shape(bomb.data) == (16000, 16000, 3)
    for bad in (b"", b"\xff\xd8", b"\xff\xd8\xff\xda\x00\x02", b"\x00\x01\x02\x03", b"\xff\xd8\xff\xe0\x00\x01"):
        with pytest.raises(DecodeError):
            jpeg_shape(bad)


def test_jpeg_is_refused_on_the_raw_key_and_checked_before_decoding(monkeypatch):
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: decoded.append(1) or real(*a))
    good = TactileFrame(header=H0, sensor_id="left", height=60, width=80, encoding="jpeg", data=jpeg())
    with pytest.raises(DecodeError, match="carries raw frames"):
        frame_to_array(good, "raw")
    assert frame_to_array(good, "jpeg").shape == (60, 80, 3) and decoded == [1]
    decoded.clear()
    lying = TactileFrame(header=H0, sensor_id="left", height=240, width=320, encoding="jpeg", data=jpeg())
    for frame in (lying, decode(bomb_frame(), TactileFrame)):
        with pytest.raises(DecodeError, match="not decoded"):
            frame_to_array(frame, "jpeg")
    big = TactileFrame(header=H0, sensor_id="left", height=4096, width=4096, encoding="jpeg", data=jpeg())
    with pytest.raises(DecodeError, match="exceeds"):
        frame_to_array(big, "jpeg")
    assert decoded == []  # none of them reached the decoder


def test_an_oversize_payload_is_counted_and_never_copied(make_settings):
    from t2h.services.haptics.config import HapticsSettings
    from t2h.services.haptics.service import HapticsService

    svc = HapticsService(make_settings(HapticsSettings)).start()
    try:
        inp = svc.frames["left"]

        class Sample:
            key_expr = keys.tactile_frame(ROBOT, "left")

            class payload:  # noqa: N801  (a ZBytes: a length, and a copy only on request)
                copies = 0

                def __len__(self):
                    return TactileFrame.MAX_BYTES + 1

                def to_bytes(self):
                    type(self).copies += 1
                    return b""

            payload = payload()

        before = svc.counters.get("oversize_in")
        inp._on_sample(Sample())
        assert svc.counters.get("oversize_in") == before + 1 and inp.pending() == 0
        assert type(Sample.payload).copies == 0
        assert svc.frames["left"].max_bytes == TactileFrame.MAX_BYTES
        assert svc.cal_requests._sub.max_bytes == 64 * 1024
    finally:
        svc.stop()


# ---- processes under attack ----------------------------------------------------------------------
class Source:
    """Both sensors' frames (raw and JPEG), their haptics contact and a robot state that allows the
    autonomy, at 60 Hz from a thread: what the services under attack live on."""

    def __init__(self, session, press_m: float = 0.0006):
        self.gels = {s: SimGel(80, 60, seed=i) for i, s in enumerate(SENSORS)}
        self.eta = {}
        for s, g in self.gels.items():
            cal = Calibration()
            while not cal.add(g.render(None)):
                pass
            self.eta[s] = cal.detector.eta
        kw = keys.IMAGES.publisher_kwargs()
        self.raw = {s: session.declare_publisher(keys.tactile_frame(ROBOT, s), **kw) for s in SENSORS}
        self.jpg = {s: session.declare_publisher(keys.tactile_jpeg(ROBOT, s), **kw) for s in SENSORS}
        self.contact = {s: session.declare_publisher(keys.tactile_contact(ROBOT, s)) for s in SENSORS}
        self.robot = session.declare_publisher(keys.robot_state(ROBOT))
        self.press = SimContact(header=H0, sensor_id="left", depth_m=press_m, radius_m=0.006)
        self.pressed = False
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(1 / 60):
            h = Header(seq=seq, stamp_ns=time.time_ns(), source="test")
            for s in SENSORS:
                img = self.gels[s].render(self.press if self.pressed else None)
                self.raw[s].put(TactileFrame(header=h, sensor_id=s, height=60, width=80, data=img).encode())
                ok, buf = cv2.imencode(".jpg", img)
                self.jpg[s].put(TactileFrame(header=h, sensor_id=s, height=60, width=80, encoding="jpeg",
                                             data=buf).encode())
                self.contact[s].put(SensorContact(header=h, sensor_id=s, p=0.2 if self.pressed else 0.0,
                                                  calibrated=True, eta=self.eta[s]).encode())
            # the gripper holds the object while it touches the gels (haptics calibrates before that: its
            # guard refuses a calibration during a grasp)
            self.robot.put(RobotState(header=h, backend="kinematic", position_m=(0.5, -0.2, 0.06),
                                      gripper_width_m=0.017 if self.pressed else 0.08, grasped=self.pressed, grasp_id=1,
                                      autonomy_allowed=True).encode())
            seq += 1

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        for p in (*self.raw.values(), *self.jpg.values(), *self.contact.values(), self.robot):
            p.undeclare()


def services(router, tmp_path, *names: str) -> dict[str, Proc]:
    conn = f'zenoh.connect=["{router}"]'
    cmds = {
        "haptics": ["haptics", "--set", conn, "--set", "haptics.calibrate_on_start=true"],
        "haptics_jpeg": ["haptics", "--set", conn, "--set", "instance=haptics_jpeg", "--set", 'haptics.input="jpeg"',
                         "--set", "haptics.calibrate_on_start=true", "--set", "haptics.publish_contact=false"],
        "autonomy": ["autonomy", "--set", conn, "--set", "autonomy.frame_max_age_ms=500",
                     "--set", "autonomy.contact_max_age_ms=500", "--set", "autonomy.robot_max_age_ms=500"],
        "commander": ["commander", "--set", conn, "--set", "commander.backend=kinematic"],
        "quest_bridge": ["quest-bridge", "--set", conn, "--set", "quest_bridge.port=0",
                         "--set", 'quest_bridge.host="127.0.0.1"'],
        "sensor": ["sensor", "--set", conn, "--set", 'sensor.ids=["sim_a"]'],
    }
    return {n: Proc(cmds[n], log_path=tmp_path / f"{n}.log") for n in names}


def stop_all(procs: dict[str, Proc]) -> None:
    codes = {n: p.stop() for n, p in procs.items()}
    assert all(c == 0 for c in codes.values()), {n: procs[n].output()[-1500:] for n, c in codes.items() if c}


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_the_jpeg_bomb_costs_neither_memory_nor_feedback(router, zsession, tmp_path):
    src = Source(zsession)
    procs = services(router, tmp_path, "haptics", "haptics_jpeg", "autonomy")
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback, keep=5000, clock=time.monotonic)
    health = Collector(zsession, keys.health_all(ROBOT), Health, keep=200)
    try:
        for inst in ("haptics", "haptics_jpeg"):
            wait_until(lambda inst=inst: any(m.state == "active" and m.header.source == inst for m in fb.msgs()[-50:]),
                       timeout=90, what=f"{inst} calibrated")
        src.pressed = True  # touch on both: the autonomy takes references and monitors (it now takes frames)
        wait_until(lambda: any(h.instance == "autonomy" and h.counters.get("frames_in", 0) > 30 for h in health.msgs()),
                   timeout=60, what="the autonomy receiving frames")
        pids = {n: p.pid for n, p in procs.items()}
        peak0 = {n: peak_rss_mb(pid) for n, pid in pids.items()}
        bombs = {s: bomb_frame(s) for s in SENSORS}
        pubs = [(zsession.declare_publisher(k(ROBOT, s)), s) for k in (keys.tactile_frame, keys.tactile_jpeg)
                for s in SENSORS]
        t0 = time.monotonic()
        for _ in range(100):
            for p, s in pubs:
                p.put(bombs[s])
            time.sleep(0.01)
        time.sleep(1.0)
        t1 = time.monotonic()
        for p, _ in pubs:
            p.undeclare()
        growth = {n: peak_rss_mb(pid) - peak0[n] for n, pid in pids.items()}
        assert all(g < BOMB_BOUND_MB for g in growth.values()), growth
        for inst in ("haptics", "haptics_jpeg"):
            arrivals = [t for t, m in list(fb.items) if t0 <= t <= t1 and m.header.source == inst]
            gaps = np.diff(arrivals)
            assert len(arrivals) > 20 and gaps.max() < STALL_BOUND_S, (inst, len(arrivals), gaps.max())
        wait_until(lambda: any(h.instance == "haptics" and h.counters.get("decode_errors", 0) >= 1
                               for h in health.msgs()[-20:]), what="the bombs counted as bad payloads")
        assert all(p.alive() for p in procs.values())
    finally:
        fb.close(), health.close()
        src.close()
        stop_all(procs)


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_memory_stays_flat_under_a_garbage_flood(router, zsession, tmp_path):
    src = Source(zsession)
    procs = services(router, tmp_path, "sensor", "haptics", "autonomy", "commander", "quest_bridge")
    fb = Collector(zsession, keys.haptic_feedback(ROBOT), HapticFeedback, keep=200)
    try:
        wait_until(lambda: any(m.state == "active" for m in fb.msgs()[-20:]), timeout=90, what="haptics calibrated")
        time.sleep(2.0)
        pids = {n: p.pid for n, p in procs.items()}
        before = {n: private_mb(pid) for n, pid in pids.items()}
        rng = np.random.default_rng(1)
        pool = garbage_pool(rng)
        pubs = [zsession.declare_publisher(k) for k in flood_keys()]
        ends = []
        for _ in range(4):
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                payload = pool[int(rng.integers(len(pool)))]
                pubs[int(rng.integers(len(pubs)))].put(payload)
                time.sleep(0.002 if len(payload) < 100_000 else 0.05)
            time.sleep(1.0)
            ends.append({n: private_mb(pid) for n, pid in pids.items()})
        for p in pubs:
            p.undeclare()
        growth = {n: ends[-1][n] - before[n] for n in pids}
        drift = {n: ends[-1][n] - ends[0][n] for n in pids}
        assert all(g < FLOOD_BOUND_MB for g in growth.values()), (growth, before, ends)
        assert all(d < FLAT_BOUND_MB for d in drift.values()), (drift, ends)
        assert all(p.alive() for p in procs.values())
        n = len(fb.items)
        wait_until(lambda: len(fb.items) > n + 20, what="feedback after the flood")
    finally:
        fb.close()
        src.close()
        stop_all(procs)
