"""``t2h sensor`` over Zenoh with the sim driver (and test-only drivers that misbehave), the
``t2h sensor`` process, the MCAP record -> replay round trip, and old folder recordings."""
from __future__ import annotations

import json
import signal
import threading
import time

import numpy as np
import pytest

from t2h.schemas import keys
from t2h.schemas.messages import Health, TactileFrame
from t2h.services.runtime.images import frame_to_array
from t2h.services.sensor.config import SensorSettings
from t2h.services.sensor.drivers.base import RawFrame, TactileDriver
from t2h.services.sensor.service import SensorService
from t2h.services.tactile.recording import RecordingWriter, read_index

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
    """Sim frames -> ``t2h record`` (a process, MCAP) -> ``t2h replay`` (a process): the replayed frames
    are the published ones, bit for bit, with their stamps."""
    out = tmp_path / "rec.mcap"
    col = Collector(zsession, keys.tactile_frames_all(ROBOT), TactileFrame)
    env = {"T2H_CONFIG": "", "T2H_ZENOH__CONNECT": json.dumps([router])}
    with running(SensorService(sim_settings(make_settings))):
        wait_until(lambda: col.count() > 0, timeout=30, what="sim frames")
        rec = Proc(["record", str(out), "--keys", "tactile/**", "--duration", "2"], env=env,
                   log_path=tmp_path / "record.log")
        try:
            wait_until(lambda: not rec.alive(), timeout=40, what="t2h record to record 2 s and stop")
        finally:
            rc = rec.stop()
    col.close()
    assert rc == 0, rec.output()
    published = {(m.sensor_id, m.header.stamp_ns): frame_to_array(m) for m in col.msgs()}

    replayed = Collector(zsession, keys.tactile_frames_all(ROBOT), TactileFrame)
    rp = Proc(["replay", str(out), "--keys", "tactile/**", "--speed", "0"], env=env, log_path=tmp_path / "replay.log")
    try:
        wait_until(lambda: not rp.alive(), timeout=60, what="t2h replay to finish")
    finally:
        assert rp.stop() == 0, rp.output()
    replayed.close()
    got = replayed.msgs()
    assert len(got) >= 20, rp.output()
    matched = 0
    for m in got:
        want = published.get((m.sensor_id, m.header.stamp_ns))
        if want is not None:  # the test's own subscriber may have missed a few of the originals
            assert np.array_equal(frame_to_array(m), want)
            matched += 1
    assert matched >= len(got) - 4


def test_an_old_folder_recording_still_plays_through_the_replay_driver(router, zsession, make_settings, tmp_path):
    """DIGIT recordings made before MCAP (index.csv + PNGs) are not lost: the sensor's replay driver
    publishes them, bit for bit, and in recorded order."""
    out = tmp_path / "rec"
    n = 12
    rng = np.random.default_rng(3)
    frames = {s: [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(n)] for s in ("left", "right")}
    writer = RecordingWriter(out, meta={"robot": ROBOT})
    for i in range(n):
        for s in ("left", "right"):
            writer.add(s, frames[s][i], 1_000_000_000 + i * 16_666_667, frame_index=i, seq=i)
    writer.close()
    rows = read_index(out)
    assert len(rows) == 2 * n
    replayed = Collector(zsession, keys.tactile_frames_all(ROBOT), TactileFrame)
    settings = make_settings(SensorSettings, "sensor.default.driver=replay", "sensor.default.loop=false",
                             f'sensor.default.path="{out}"', "instance=replay")
    svc = SensorService(settings)
    with running(svc):
        wait_until(lambda: svc.stopping(), timeout=20, what="the replay to finish (loop off)")
    # the last frames may still be on their way through the router when the service has finished
    counts = lambda: {s: len(replayed.for_key(frame_key(s))) for s in ("left", "right")}  # noqa: E731
    wait_until(lambda: min(counts().values()) >= n - 1, timeout=10,
               what=lambda: f"the replayed frames received (of {n} each: {counts()})")
    replayed.close()
    for s in ("left", "right"):
        got = replayed.for_key(frame_key(s))
        assert len(got) >= n - 1
        assert [m.frame_index for m in got] == sorted(m.frame_index for m in got)
        for m in got:
            assert np.array_equal(frame_to_array(m), frames[s][m.frame_index])
