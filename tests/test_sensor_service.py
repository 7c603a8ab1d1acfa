"""``t2h sensor`` over Zenoh with the sim driver (and test-only drivers that misbehave), the
``t2h sensor`` process, and the record -> replay round trip."""
from __future__ import annotations

import json
import signal
import threading
import time

import cv2
import numpy as np
import pytest

from t2h.schemas import keys
from t2h.schemas.messages import Health, TactileFrame
from t2h.services.runtime.images import frame_to_array
from t2h.services.sensor.config import SensorSettings
from t2h.services.sensor.drivers.base import RawFrame, TactileDriver
from t2h.services.sensor.service import SensorService
from t2h.services.tactile.recording import read_index

from .util import Collector, Proc, wait_until

ROBOT = "panda"
pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


def frame_key(sensor: str) -> str:
    return keys.tactile_frame(ROBOT, sensor)


def latest_health(col: Collector, instance: str = "sensor") -> Health | None:
    got = col.for_key(keys.health(ROBOT, "sensor", instance))
    return got[-1] if got else None


class running:
    """Start a service, stop it on exit (the test's own sessions stay open)."""

    def __init__(self, service):
        self.service = service

    def __enter__(self):
        return self.service.start()

    def __exit__(self, *exc):
        self.service.stop()


def sim_settings(make_settings, *extra: str):
    return make_settings(SensorSettings, "sensor.default.fps=30", "health_rate_hz=20", *extra)


def test_frames_on_both_sensors(zsession, make_settings):
    """Sim driver: both sensor keys carry QVGA BGR frames with increasing seq and stamps."""
    col = Collector(zsession, keys.tactile_frames_all(ROBOT), TactileFrame)
    with running(SensorService(sim_settings(make_settings))):
        wait_until(lambda: min(col.count(frame_key("left")), col.count(frame_key("right"))) >= 6,
                   what="frames from both sensors")
    col.close()
    for sensor in ("left", "right"):
        msgs = col.for_key(frame_key(sensor))
        assert all(m.sensor_id == sensor and (m.height, m.width) == (240, 320) for m in msgs)
        assert all(m.encoding == "raw" and m.pixel_format == "bgr8" for m in msgs)
        seqs = [m.header.seq for m in msgs]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        stamps = [m.header.stamp_ns for m in msgs]
        assert stamps == sorted(stamps)
        img = frame_to_array(msgs[-1])
        assert img.shape == (240, 320, 3) and img.std() > 1  # an image, not a blank buffer
        assert [m.frame_index for m in msgs] == sorted(m.frame_index for m in msgs)


def test_crop_left_px(zsession, make_settings):
    col = Collector(zsession, frame_key("left"), TactileFrame)
    with running(SensorService(sim_settings(make_settings, 'sensor.ids=["left"]', "sensor.default.crop_left_px=100"))):
        wait_until(lambda: col.count(frame_key("left")) >= 3, what="cropped frames")
    col.close()
    m = col.for_key(frame_key("left"))[-1]
    assert (m.height, m.width) == (240, 220)
    assert frame_to_array(m).shape == (240, 220, 3)


def test_jpeg_stream(zsession, make_settings):
    jkey = keys.tactile_jpeg(ROBOT, "left")
    jpeg = Collector(zsession, jkey, TactileFrame)
    raw = Collector(zsession, frame_key("left"), TactileFrame)
    with running(SensorService(sim_settings(make_settings, 'sensor.ids=["left"]', "sensor.publish_jpeg=true"))):
        wait_until(lambda: jpeg.count(jkey) >= 3 and raw.count(frame_key("left")) >= 3, what="jpeg and raw frames")
    jpeg.close()
    raw.close()
    by_seq = {m.header.stamp_ns: m for m in raw.for_key(frame_key("left"))}
    for m in jpeg.for_key(jkey):
        assert m.encoding == "jpeg" and len(m.data) < 240 * 320 * 3
        img = frame_to_array(m)
        assert img.shape == (240, 320, 3)
        twin = by_seq.get(m.header.stamp_ns)  # the same acquisition, published both ways
        if twin is not None:
            err = np.abs(img.astype(int) - frame_to_array(twin).astype(int)).mean()
            assert err < 4.0


# ---- misbehaving drivers (test-only) ----------------------------------------------------------


class FrozenDriver(TactileDriver):
    """A camera stuck on one image: new arrays, identical content, at 100 Hz."""

    kind = "test_frozen"

    def __init__(self, sensor_id: str):
        super().__init__(sensor_id)
        self._stop = threading.Event()
        self.reads = 0

    def open(self) -> None:
        self._stop.clear()

    def read(self, timeout_s: float) -> RawFrame | None:
        if self._stop.wait(0.01):
            return None
        self.reads += 1
        return RawFrame(np.full((240, 320, 3), 90, np.uint8), time.time_ns(), self.reads)

    def close(self) -> None:
        self._stop.set()


class SilentDriver(FrozenDriver):
    """A camera that never delivers: every read times out."""

    kind = "test_silent"

    def read(self, timeout_s: float) -> RawFrame | None:
        self.reads += 1
        self._stop.wait(timeout_s)
        return None


class PatchedSensorService(SensorService):
    """The real service with the left channel's driver replaced before the loop starts."""

    def __init__(self, settings, driver_cls):
        super().__init__(settings)
        self.driver_cls = driver_cls

    def setup(self) -> None:
        super().setup()
        self.channels[0].driver = self.driver_cls(self.channels[0].sensor_id)


def test_frozen_frames_not_published(zsession, make_settings):
    """Identical frames are dropped as repeats; health says left:frozen; the sim sensor is unaffected."""
    col = Collector(zsession, keys.tactile_frames_all(ROBOT), TactileFrame)
    health = Collector(zsession, keys.health_all(ROBOT), Health)
    settings = sim_settings(make_settings, "sensor.frozen_after_frames=10")
    svc = PatchedSensorService(settings, FrozenDriver)
    with running(svc):
        h = wait_until(lambda: (x := latest_health(health)) and "left:frozen" in x.flags and x,
                       what="left:frozen in health")
        wait_until(lambda: svc.channels[0].driver.reads >= 40 and col.count(frame_key("right")) >= 5,
                   what="more frozen reads and right frames")
        h = latest_health(health)
    col.close()
    health.close()
    assert col.count(frame_key("left")) <= 1  # only the very first (nothing to compare it with)
    assert "left:frozen" in h.flags and "right:frozen" not in h.flags
    assert h.state == "degraded"
    assert h.counters["left_repeats"] >= 9 and h.counters["left_frames"] <= 1
    assert h.counters["right_frames"] >= 1


def test_timeout_reported(zsession, make_settings):
    health = Collector(zsession, keys.health_all(ROBOT), Health)
    settings = sim_settings(make_settings, 'sensor.ids=["left"]', "sensor.read_timeout_ms=50")
    with running(PatchedSensorService(settings, SilentDriver)):
        h = wait_until(lambda: (x := latest_health(health)) and "left:timeout" in x.flags
                       and x.counters.get("left_timeouts", 0) >= 3 and x, what="left:timeout in health")
    health.close()
    assert h.counters["left_frames"] == 0 and h.state == "degraded"


def test_garbage_on_sim_contact_is_counted_not_fatal(zsession, make_settings):
    health = Collector(zsession, keys.health_all(ROBOT), Health)
    col = Collector(zsession, frame_key("left"), TactileFrame)
    with running(SensorService(sim_settings(make_settings, 'sensor.ids=["left"]'))) as svc:
        wait_until(lambda: col.count(frame_key("left")) >= 2, what="first frames")
        pub = zsession.declare_publisher(keys.sim_contact(ROBOT, "left"))
        # The contact input keeps the newest sample only: send one bad payload at a time.
        for i, payload in enumerate((b"garbage", b"\x81\xa6schema\xa3bad", b"\xff" * 64), start=1):
            pub.put(payload)
            wait_until(lambda i=i: svc.counters.get("decode_errors") >= i, what=f"decode error {i} counted")
        before = col.count(frame_key("left"))
        wait_until(lambda: col.count(frame_key("left")) >= before + 5, what="frames after the garbage")
        h = wait_until(lambda: (x := latest_health(health)) and x.counters.get("decode_errors", 0) >= 3 and x,
                       what="decode_errors in health")
        pub.undeclare()
        assert svc.error is None and not svc.stopping()
    health.close()
    col.close()
    assert h.state == "ok"


# ---- processes ----------------------------------------------------------------------------------


def test_sensor_process_publishes_and_stops_on_sigterm(router, zsession, tmp_path):
    col = Collector(zsession, keys.tactile_frames_all(ROBOT), TactileFrame)
    proc = Proc(["sensor", "--set", f'zenoh.connect=["{router}"]', "--set", "sensor.default.fps=30"],
                env={"T2H_CONFIG": ""}, log_path=tmp_path / "sensor.log")
    try:
        wait_until(lambda: col.count(frame_key("left")) >= 3 and col.count(frame_key("right")) >= 3,
                   timeout=30, what="frames from the t2h sensor process")
    finally:
        t0 = time.monotonic()
        rc = proc.stop(signal.SIGTERM)
        took = time.monotonic() - t0
        col.close()
    assert rc == 0, proc.output()
    assert took < 5.0, f"took {took:.1f} s to stop"


def test_record_then_replay_bit_for_bit(router, zsession, make_settings, tmp_path):
    """Sim frames -> ``t2h record`` (a process) -> folder -> replay driver in the sensor service."""
    out = tmp_path / "rec"
    col = Collector(zsession, keys.tactile_frames_all(ROBOT), TactileFrame)
    n = 12
    with running(SensorService(sim_settings(make_settings))):
        rec = Proc(["record", str(out), "--frames", str(n), "--set", f'zenoh.connect=["{router}"]'],
                   env={"T2H_CONFIG": ""}, log_path=tmp_path / "record.log")
        try:
            wait_until(lambda: not rec.alive(), timeout=30, what="t2h record to finish")
        finally:
            rc = rec.stop()
    col.close()
    assert rc == 0, rec.output()
    assert "record:" in rec.output()  # progress on stderr
    rows = read_index(out)
    published = {s: {m.header.seq: frame_to_array(m) for m in col.for_key(frame_key(s))} for s in ("left", "right")}
    for s in ("left", "right"):
        mine = [r for r in rows if r.sensor_id == s]
        assert len(mine) == n
        seen = [r for r in mine if r.seq in published[s]]
        assert len(seen) >= n - 2  # the test's own subscriber saw (nearly) all of them
        for r in seen:
            assert np.array_equal(cv2.imread(str(out / r.file), cv2.IMREAD_COLOR), published[s][r.seq])

    # Replay them through the service: the published frames are the recorded ones, bit for bit.
    replayed = Collector(zsession, keys.tactile_frames_all(ROBOT), TactileFrame)
    settings = make_settings(SensorSettings, "sensor.default.driver=replay", "sensor.default.loop=false",
                             f'sensor.default.path="{out}"', "instance=replay")
    svc = SensorService(settings)
    with running(svc):
        wait_until(lambda: svc.stopping(), timeout=20, what="the replay to finish (loop off)")
    replayed.close()
    for s in ("left", "right"):
        got = replayed.for_key(frame_key(s))
        want = [r for r in rows if r.sensor_id == s]
        assert len(got) >= n - 1
        assert len(want) == n
        for m in got:
            ref = want[m.frame_index]
            assert np.array_equal(frame_to_array(m), cv2.imread(str(out / ref.file), cv2.IMREAD_COLOR))
            if ref.seq in published[s]:
                assert np.array_equal(frame_to_array(m), published[s][ref.seq])


def test_record_stops_on_sigterm_with_a_valid_folder(router, zsession, make_settings, tmp_path):
    out = tmp_path / "rec"
    with running(SensorService(sim_settings(make_settings, 'sensor.ids=["left"]'))):
        rec = Proc(["record", str(out), "--sensors", "left", "--set", f'zenoh.connect=["{router}"]'],
                   env={"T2H_CONFIG": ""}, log_path=tmp_path / "record.log")
        try:
            wait_until(lambda: (out / "index.csv").exists() and len(read_index(out)) >= 5, timeout=30,
                       what="frames in the recording")
        finally:
            rc = rec.stop(signal.SIGTERM)
    assert rc == 0, rec.output()
    rows = read_index(out)
    assert len(rows) >= 5 and all((out / r.file).exists() for r in rows)
    meta = json.loads((out / "recording.json").read_text())
    assert meta["sensors"]["left"]["frames"] == len(rows)
    assert (meta["sensors"]["left"]["width"], meta["sensors"]["left"]["height"]) == (320, 240)
