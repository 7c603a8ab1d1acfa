"""The sensor channel's pure rules (frozen frames, crop, reopen back-off), the driver tables of
``[sensor]`` (one model per driver, chosen by ``driver``) and the driver factory, without Zenoh."""
from __future__ import annotations

import numpy as np
import pytest

from t2h.services.runtime.clock import Clock
from t2h.services.runtime.config import ConfigError, load_settings
from t2h.services.sensor.config import (
    DRIVER_MODELS,
    DigitConfig,
    ReplayConfig,
    SensorConfig,
    SensorSettings,
    SimConfig,
    UvcConfig,
)
from t2h.services.sensor.drivers import BUILDERS, DriverContext, make_driver
from t2h.services.sensor.logic import Backoff, FrozenFrames, crop_left

# ---- frozen frames ---------------------------------------------------------------------------------

# frames by content id, and what the detector says for each: (repeat?, change)
FROZEN_CASES = {
    "all different": ("abcdef", [(False, None)] * 6),
    "one repeat is no freeze": ("aab", [(False, None), (True, None), (False, None)]),
    "frozen at the 4th identical frame": ("aaaaab", [(False, None), (True, None), (True, None), (True, "frozen"),
                                                     (True, None), (False, "moving")]),
    "a run shorter than 4 again": ("aaab" "ccc", [(False, None), (True, None), (True, None), (False, None),
                                                  (False, None), (True, None), (True, None)]),
}


@pytest.mark.parametrize("frames, want", FROZEN_CASES.values(), ids=FROZEN_CASES.keys())
def test_frozen_frames(frames, want):
    rng = np.random.default_rng(7)
    content = {c: rng.integers(0, 256, (6, 8, 3), dtype=np.uint8) for c in set(frames)}
    ff = FrozenFrames(frozen_after=4)
    got = [ff.check(content[c].copy()) for c in frames]  # new arrays, same content: a stuck camera
    assert got == want
    assert ff.repeats == sum(1 for r, _ in want if r)


def test_frozen_state_and_shape_change():
    ff = FrozenFrames(frozen_after=2)
    img = np.zeros((4, 4, 3), np.uint8)
    assert ff.check(img) == (False, None)
    assert ff.check(img.copy()) == (True, "frozen") and ff.frozen
    assert ff.check(np.zeros((4, 5, 3), np.uint8)) == (False, "moving") and not ff.frozen  # another size
    with pytest.raises(ValueError):
        FrozenFrames(frozen_after=1)


@pytest.mark.parametrize("px, width", [(0, 320), (1, 319), (100, 220), (319, 1)])
def test_crop_left(px, width):
    img = np.random.default_rng(px).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    out = crop_left(img, px)
    assert out.shape == (240, width, 3) and out.flags.c_contiguous
    assert np.array_equal(out, img[:, px:])


@pytest.mark.parametrize("px", [320, 1000])
def test_crop_that_leaves_nothing_is_an_error(px):
    with pytest.raises(ValueError, match="leaves nothing"):
        crop_left(np.zeros((240, 320, 3), np.uint8), px)


def test_backoff_doubles_to_five_seconds_and_resets():
    b = Backoff()
    assert [b.failed() for _ in range(6)] == [0.5, 1.0, 2.0, 4.0, 5.0, 5.0]
    b.reset()
    assert b.failed() == 0.5


# ---- the driver tables -------------------------------------------------------------------------


def sensor(*overrides: str) -> SensorConfig:
    return load_settings(SensorSettings, overrides=list(overrides), env={}).sensor


GOOD = {
    "defaults: two simulated gels": (
        [], {"left": SimConfig(seed=0), "right": SimConfig(seed=1)}),
    "sim seed: each next sensor adds 1": (
        ["sensor.default.seed=7"], {"left": SimConfig(seed=7), "right": SimConfig(seed=8)}),
    "a per-sensor seed is its own": (
        ["sensor.default.seed=7", "sensor.per_sensor.right.seed=3"],
        {"left": SimConfig(seed=7), "right": SimConfig(seed=3)}),
    "digits by serial, shared resolution and crop": (
        ["sensor.default.driver=digit", 'sensor.default.resolution="VGA"', "sensor.default.crop_left_px=100",
         "sensor.per_sensor.left.serial=D20001", "sensor.per_sensor.right.serial=D20002"],
        {"left": DigitConfig(serial="D20001", resolution="VGA", crop_left_px=100),
         "right": DigitConfig(serial="D20002", resolution="VGA", crop_left_px=100)}),
    "one sensor on another driver keeps the shared fields it has": (
        ["sensor.default.driver=digit", "sensor.default.crop_left_px=20", "sensor.default.fps=30",
         "sensor.per_sensor.right.driver=replay", 'sensor.per_sensor.right.path="rec"'],
        {"left": DigitConfig(crop_left_px=20, fps=30), "right": ReplayConfig(path="rec", crop_left_px=20)}),
    "one recording for every sensor": (
        ["sensor.default.driver=replay", 'sensor.default.path="rec"', "sensor.default.loop=false"],
        {"left": ReplayConfig(path="rec", loop=False), "right": ReplayConfig(path="rec", loop=False)}),
    "uvc cameras resized": (
        ["sensor.default.driver=uvc", "sensor.default.resize=[320, 240]", "sensor.default.fps=25",
         "sensor.per_sensor.left.device=/dev/video2", "sensor.per_sensor.right.device=/dev/video4"],
        {"left": UvcConfig(device="/dev/video2", resize=(320, 240), fps=25),
         "right": UvcConfig(device="/dev/video4", resize=(320, 240), fps=25)}),
    "switching the driver ignores another driver's fields": (
        ["sensor.default.driver=sim", "sensor.per_sensor.left.serial=D20001"],
        {"left": SimConfig(seed=0), "right": SimConfig(seed=1)}),
    "one sensor served": (
        ['sensor.ids=["left"]', "sensor.default.fps=30"], {"left": SimConfig(fps=30)}),
}


@pytest.mark.parametrize("overrides, want", GOOD.values(), ids=GOOD.keys())
def test_driver_tables(overrides, want):
    cfg = sensor(*overrides)
    assert {s: cfg.for_sensor(s) for s in cfg.ids} == want


BAD = {
    "unknown driver": (["sensor.default.driver=gopro"], "does not match any of the expected tags"),
    "unknown driver for one sensor": (["sensor.per_sensor.left.driver=gopro"], "does not match"),
    "a field no driver has": (["sensor.per_sensor.left.seriall=D1"], "sensor.per_sensor.left.sim.seriall"),
    "a DIGIT mode that does not exist": (["sensor.default.driver=digit", 'sensor.default.resolution="4K"'],
                                         "sensor.default.digit.resolution"),
    "replay without a recording": (["sensor.default.driver=replay"], "sensor.per_sensor.left.path"),
    "replay: one sensor without a recording": (
        ["sensor.default.driver=replay", 'sensor.per_sensor.left.path="rec"'], "sensor right"),
    "uvc without a device": (["sensor.default.driver=uvc"], "needs a device"),
    "fourcc of 3 characters": (["sensor.default.driver=uvc", "sensor.default.device=0", "sensor.default.fourcc=MJP"],
                               "fourcc"),
    "negative crop": (["sensor.default.crop_left_px=-1"], "crop_left_px"),
    "fps out of range": (["sensor.default.fps=0"], "fps"),
    "no sensor": (["sensor.ids=[]"], "at least one sensor"),
    "the old flat key": (["sensor.driver=sim"], "sensor.driver"),
}


@pytest.mark.parametrize("overrides, match", BAD.values(), ids=BAD.keys())
def test_bad_driver_tables(overrides, match):
    with pytest.raises(ConfigError, match=match):
        sensor(*overrides)


def test_a_file_with_default_and_per_sensor_tables(tmp_path):
    f = tmp_path / "lab.toml"
    f.write_text('[sensor]\nids = ["left", "right"]\n\n[sensor.default]\ndriver = "digit"\nresolution = "QVGA"\n\n'
                 '[sensor.per_sensor.left]\nserial = "D20001"\n[sensor.per_sensor.right]\nserial = "D20002"\n')
    cfg = load_settings(SensorSettings, f, env={}).sensor
    assert cfg.for_sensor("left") == DigitConfig(serial="D20001")
    assert cfg.for_sensor("right") == DigitConfig(serial="D20002")
    env = {"T2H_SENSOR__DEFAULT__DRIVER": "sim"}  # one switch turns the DIGIT file into a simulated rig
    assert load_settings(SensorSettings, f, env=env).sensor.for_sensor("right") == SimConfig(seed=1)


def test_the_effective_config_reloads_to_itself():
    cfg = sensor("sensor.default.seed=4", "sensor.per_sensor.right.noise_sigma=0.5")
    again = SensorConfig.model_validate(cfg.model_dump())
    assert again == cfg and again.for_sensor("right") == SimConfig(seed=5, noise_sigma=0.5)


# ---- the driver factory --------------------------------------------------------------------------


def test_every_driver_has_a_builder():
    assert set(BUILDERS) == set(DRIVER_MODELS)


def test_drivers_are_built_from_their_tables_without_zenoh(tmp_path):
    asked = []

    def contact(sensor_id, max_age_s):
        asked.append((sensor_id, max_age_s))
        return lambda: None

    ctx = DriverContext(Clock(), contact)
    built = {
        "digit": make_driver("left", DigitConfig(serial="D20001", resolution="VGA"), ctx),
        "uvc": make_driver("left", UvcConfig(device="/dev/video2", resize=(320, 240), fourcc="MJPG"), ctx),
        "replay": make_driver("left", ReplayConfig(path=str(tmp_path), loop=False), ctx),
        "sim": make_driver("right", SimConfig(seed=3, resolution="VGA", contact_max_age_ms=400), ctx),
    }
    assert {k: d.kind for k, d in built.items()} == {k: k for k in built}
    assert all(d.finished is False for d in built.values())  # part of the interface, before any read
    assert built["digit"].serial == "D20001" and built["digit"].size == (640, 480) and built["digit"].fps == 30
    assert built["uvc"].resize == (320, 240) and built["uvc"].fourcc == "MJPG"
    assert built["replay"].loop is False
    assert (built["sim"].gel.width, built["sim"].gel.height) == (640, 480)
    assert asked == [("right", 0.4)]  # only the simulator subscribes to the world's contact
    frame = built["sim"].read(1.0)
    assert frame is not None and frame.image.shape == (480, 640, 3)
    built["sim"].close()


def test_repeat_check_is_exact_even_off_the_sample():
    """The sparse sample only short-cuts 'different': frames equal on it are compared in full."""
    rng = np.random.default_rng(3)
    a = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    ff = FrozenFrames(frozen_after=30)
    ff.check(a)
    b = a.copy()
    b.reshape(-1)[1] ^= 1  # one byte that the sample (every 56th of 230400) does not look at
    assert ff.check(b) == (False, None)
    assert ff.check(b.copy()) == (True, None)
    c = b.copy()
    c.reshape(-1)[0] ^= 1  # one byte the sample does look at
    assert ff.check(c) == (False, None)
