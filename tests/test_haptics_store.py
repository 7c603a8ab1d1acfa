"""The stored calibration and the calibration guard, as pure logic on a fake clock (no Zenoh).

A stored calibration gives back exactly the detector it was made from (same p on the same frames);
a file made for another robot, other sensors, another device serial, other parameters, or that is
damaged, is refused with a message; a sensor whose first frame has another size refuses its stored
calibration; ``calibrate_on_start`` keeps a stored calibration instead of recalibrating; a
calibration while the robot reports a grasp (fresh state) or while a sensor's p is over
``guard_contact_p`` is refused, or run and flagged with ``calibration_guard = "flag"``.
"""
from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest

from t2h.schemas.messages import Header, SimContact
from t2h.services.haptics import store
from t2h.services.haptics.config import HapticsConfig
from t2h.services.haptics.logic import HapticsLogic
from t2h.services.runtime.state import state_path
from t2h.services.tactile.gel import SimGel

from .util import FakeClock

SENSORS = ("left", "right")
PERIOD_NS = 16_666_667
MS = 1_000_000
H0 = Header(seq=0, stamp_ns=0, source="t")


class Gels:
    """Two seeded simulated gels at a given size; ``frames(logic, clock, n)`` feeds ``n`` frame periods."""

    def __init__(self, w: int = 80, h: int = 60):
        self.gels = {s: SimGel(w, h, seed=i) for i, s in enumerate(SENSORS)}
        self.contact: SimContact | None = None
        self.stamp = 1_700_000_000_000_000_000

    def press(self, depth_m: float) -> None:
        self.contact = SimContact(header=H0, sensor_id="left", depth_m=depth_m, radius_m=0.008) if depth_m else None

    def feed(self, logic: HapticsLogic, clock: FakeClock, n: int = 1, keep: list | None = None):
        ev = None
        for _ in range(n):
            clock.advance_ns(PERIOD_NS)
            for s in SENSORS:
                img = self.gels[s].render(self.contact)
                if keep is not None:
                    keep.append((s, img))
                self.stamp += PERIOD_NS
                logic.on_frame(s, img, self.stamp, clock())
            ev = logic.calibrator.step(clock()) or ev
        return ev


def calibrated(cfg: HapticsConfig | None = None, gels: Gels | None = None):
    cfg = cfg or HapticsConfig(sensor_serials={"left": "D20001", "right": "D20002"})
    logic, clock, gels = HapticsLogic(cfg), FakeClock(), gels or Gels()
    assert logic.start_calibration([], "test", clock()).kind == "started"
    for _ in range(200):
        ev = gels.feed(logic, clock)
        if ev is not None and ev.finished:
            break
    assert logic.calibrator.state == "calibrated"
    return cfg, logic, clock, gels


def stored_bytes(cfg, logic, robot="panda") -> bytes:
    return store.encode(cfg, robot, logic.calibrator.calibration_id, logic.stored_sensors(), saved_unix_s=1.0)


def test_a_stored_calibration_gives_back_the_same_detector():
    cfg, logic, clock, gels = calibrated()
    data = stored_bytes(cfg, logic)
    back = store.decode(data, cfg, "panda")
    assert set(back.sensors) == set(SENSORS) and back.calibration_id == 1
    assert back.sensors["left"].serial == "D20001" and back.sensors["left"].shape == (60, 80, 3)
    fresh, fclock = HapticsLogic(cfg), FakeClock()
    msg = fresh.restore(back, "/some/where.npz")
    assert "resumed the stored calibration 1 from /some/where.npz" in msg
    assert fresh.calibrator.state == "calibrated" and fresh.calibrator.message == msg
    assert {s: t.eta for s, t in fresh.tracks.items()} == {s: t.eta for s, t in logic.tracks.items()}
    # the same pressed frames give the same p in both, bit for bit
    gels.press(0.0008)
    frames: list = []
    gels.feed(logic, clock, n=6, keep=frames)
    for s, img in frames:
        fclock.advance_ns(PERIOD_NS // 2)
        fresh.on_frame(s, img, 1, fclock())
    assert {s: t.p for s, t in fresh.tracks.items()} == {s: t.p for s, t in logic.tracks.items()}
    assert all(t.p > 0.02 for t in fresh.tracks.values())
    fb = fresh.feedback(fclock())
    assert fb.state == "active" and fb.amplitude > 0.3
    assert "calibration:resumed" in fresh.flags(fclock())


def test_a_new_calibration_replaces_the_resumed_one_and_clears_the_flag():
    cfg, logic, clock, gels = calibrated()
    fresh, fclock = HapticsLogic(cfg), FakeClock()
    fresh.restore(store.decode(stored_bytes(cfg, logic), cfg, "panda"), "x")
    gels.feed(fresh, fclock, n=2)
    assert "calibration:resumed" in fresh.flags(fclock())
    assert fresh.start_calibration([], "B", fclock()).kind == "started"
    assert fresh.calibrator.calibration_id == 2  # numbering goes on from the stored one
    for _ in range(200):
        ev = gels.feed(fresh, fclock)
        if ev is not None and ev.finished:
            break
    assert fresh.calibrator.state == "calibrated" and fresh.flags(fclock()) == []
    assert not any(t.stored for t in fresh.tracks.values())


def _rewrite(data: bytes, meta_edit=None, arrays_edit=None) -> bytes:
    """The stored bytes with their metadata / arrays changed (a file made elsewhere, or damaged)."""
    import json

    z = np.load(io.BytesIO(data))
    meta = json.loads(z["meta"].tobytes())
    arrays = {k: z[k] for k in z.files if k != "meta"}
    if meta_edit:
        meta_edit(meta)
    if arrays_edit:
        arrays_edit(arrays)
    buf = io.BytesIO()
    np.savez_compressed(buf, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
    return buf.getvalue()


def _other_sensors(m):
    m["sensors"]["middle"] = m["sensors"].pop("right")


def _other_shape(m):
    m["sensors"]["left"]["shape"] = [120, 160, 3]


BAD = [
    ("another robot", dict(robot="fr3"), "made for robot 'panda', this is 'fr3'"),
    ("other sensors", dict(meta_edit=_other_sensors), "made for sensors ['left', 'middle']"),
    ("another device", dict(cfg=HapticsConfig(sensor_serials={"left": "D29999", "right": "D20002"})),
     "sensor left: made with device D20001, configured D29999"),
    ("no serial configured", dict(cfg=HapticsConfig()), "made with device D20001, configured (no serial)"),
    ("other parameters", dict(cfg=HapticsConfig(c=3, sensor_serials={"left": "D20001", "right": "D20002"})),
     "made with {"),
    ("other format version", dict(meta_edit=lambda m: m.update(version=99)), "not a t2h.calibration v1 file"),
    ("eta out of range", dict(meta_edit=lambda m: m["sensors"]["left"].update(eta=1.5)), "eta=1.5 out of range"),
    ("shape does not match the array", dict(meta_edit=_other_shape), "sensor left: reference image missing"),
    ("array of another type", dict(arrays_edit=lambda a: a.update(rsum_left=a["rsum_left"].astype(np.int64))),
     "sensor left: reference image missing"),
    ("sum over N frames of 8 bits", dict(arrays_edit=lambda a: a["rsum_left"].__setitem__((0, 0, 0), 60000)),
     "reference sum exceeds"),
    ("array missing", dict(arrays_edit=lambda a: a.pop("rsum_right")), "sensor right: reference image missing"),
]


@pytest.mark.parametrize("case, how, why", BAD, ids=[b[0] for b in BAD])
def test_a_stored_calibration_that_does_not_fit_is_refused_with_a_message(case, how, why):
    cfg, logic, _, _ = calibrated()
    how = dict(how)
    data = _rewrite(stored_bytes(cfg, logic), how.pop("meta_edit", None), how.pop("arrays_edit", None))
    with pytest.raises(store.StoreError) as err:
        store.decode(data, how.pop("cfg", cfg), how.pop("robot", "panda"))
    assert why in str(err.value)


@pytest.mark.parametrize("data", [b"", b"not a zip", b"PK\x03\x04" + b"\x00" * 40])
def test_damaged_files_are_refused(data):
    with pytest.raises(store.StoreError, match="not a calibration file"):
        store.decode(data, HapticsConfig(), "panda")


def test_an_array_that_would_inflate_past_its_declared_size_is_not_read():
    cfg, logic, _, _ = calibrated()
    data = stored_bytes(cfg, logic)
    src = zipfile.ZipFile(io.BytesIO(data))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as out:
        for info in src.infolist():
            body = src.read(info)
            if info.filename == "rsum_left.npy":
                body += b"\x00" * 50_000_000  # 50 MB of zeros, a few kB compressed
            out.writestr(info.filename, body)
    assert len(buf.getvalue()) < 1_000_000
    with pytest.raises(store.StoreError, match="sensor left: reference image missing"):
        store.decode(buf.getvalue(), cfg, "panda")


def test_first_frame_of_another_size_refuses_the_stored_calibration():
    cfg, logic, _, _ = calibrated()
    fresh, clock = HapticsLogic(cfg), FakeClock()
    fresh.restore(store.decode(stored_bytes(cfg, logic), cfg, "panda"), "x")
    big = Gels(160, 120)
    big.feed(fresh, clock, n=3)
    assert fresh.calibrator.state == "uncalibrated"
    assert "stored calibration of right refused: made on (60, 80, 3) frames, the sensor sends (120, 160, 3)" \
        in fresh.calibrator.message
    assert all(t.detector is None and not t.stored for t in fresh.tracks.values())
    assert fresh.feedback(clock()).state == "uncalibrated"
    assert all(t.shape_rejects == 0 for t in fresh.tracks.values())  # the frames are taken, uncalibrated


def test_calibrate_on_start_keeps_a_stored_calibration():
    cfg, logic, _, gels = calibrated()
    cfg2 = cfg.model_copy(update={"calibrate_on_start": True})
    fresh, clock = HapticsLogic(cfg2), FakeClock()
    fresh.restore(store.decode(stored_bytes(cfg, logic), cfg2, "panda"), "x")
    gels.press(0.0008)  # restarted mid-grasp: the gel is pressed
    gels.feed(fresh, clock, n=2)
    assert fresh.start_if_wanted(clock()) is None
    assert fresh.calibrator.state == "calibrated" and "kept the stored calibration 1" in fresh.calibrator.message
    gels.feed(fresh, clock, n=3)
    fb = fresh.feedback(clock())
    assert fb.state == "active" and fb.amplitude > 0.3  # the feel is kept
    # without a stored calibration it calibrates as before
    plain, pclock = HapticsLogic(cfg2), FakeClock()
    Gels().feed(plain, pclock, n=1)
    assert plain.start_if_wanted(pclock()).kind == "started"


# ---- the guard -------------------------------------------------------------------------------------


@pytest.mark.parametrize("age_ms, grasped, refused", [
    (0, True, True),
    (500, True, True),           # exactly robot_state_max_age_ms old: still counts
    (500.000001, True, False),   # 1 ns older: not used (nothing known)
    (0, False, False),
])
def test_calibration_refused_while_the_robot_reports_a_grasp(age_ms, grasped, refused):
    logic, clock = HapticsLogic(HapticsConfig()), FakeClock()
    logic.on_robot_state(grasped, 4, clock())
    clock.advance_ns(round(age_ms * MS))
    ev = logic.start_calibration([], "B", clock())
    if refused:
        assert (ev.kind, ev.state, ev.finished) == ("rejected", "failed", True)
        assert "calibration refused (B): the robot reports a grasp (grasp 4)" in logic.calibrator.message
        assert logic.calibrator.state == "uncalibrated" and logic.calibrator.calibration_id == 0
    else:
        assert ev.kind == "started"


def test_calibration_refused_while_a_sensor_is_pressed_and_the_old_one_kept():
    cfg, logic, clock, gels = calibrated(HapticsConfig())
    etas = {s: t.eta for s, t in logic.tracks.items()}
    gels.press(0.0008)
    gels.feed(logic, clock, n=5)
    ev = logic.start_calibration([], "B", clock())
    assert ev.kind == "rejected"
    assert "contact on left p=" in logic.calibrator.message and "(over 0.02)" in logic.calibrator.message
    assert logic.calibrator.state == "calibrated" and {s: t.eta for s, t in logic.tracks.items()} == etas
    gels.press(0.0)
    gels.feed(logic, clock, n=5)
    assert logic.start_calibration([], "B", clock()).kind == "started"  # released: allowed


def test_guard_flag_runs_the_calibration_and_says_so():
    cfg = HapticsConfig(calibration_guard="flag")
    logic, clock, gels = HapticsLogic(cfg), FakeClock(), Gels()
    logic.on_robot_state(True, 2, clock())
    assert logic.start_calibration([], "B", clock()).kind == "started"
    assert "WARNING: started while the robot reports a grasp" in logic.calibrator.message
    assert "calibration:under_load" in logic.flags(clock())
    for _ in range(200):
        logic.on_robot_state(True, 2, clock())
        ev = gels.feed(logic, clock)
        if ev is not None and ev.finished:
            break
    assert logic.calibrator.state == "calibrated" and "WARNING: made while" in logic.calibrator.message
    assert "calibration:under_load" in logic.flags(clock())


def test_guard_off_ignores_the_grasp():
    logic, clock = HapticsLogic(HapticsConfig(calibration_guard="off")), FakeClock()
    logic.on_robot_state(True, 1, clock())
    assert logic.holding(clock()) is None
    assert logic.start_calibration([], "B", clock()).kind == "started"


# ---- the file ------------------------------------------------------------------------------------


def test_save_and_load_through_the_file(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    cfg, logic, _, _ = calibrated()
    path = store.store_path(cfg, "panda", "haptics")
    assert path == tmp_path / "xdg" / "t2h" / "calibration-panda-haptics.npz"
    assert store.load(path, cfg, "panda") is None  # nothing stored yet
    store.save(path, stored_bytes(cfg, logic))
    store.save(path, stored_bytes(cfg, logic))  # over the old one
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left behind
    assert set(store.load(path, cfg, "panda").sensors) == set(SENSORS)
    path.write_bytes(b"garbage")
    with pytest.raises(store.StoreError):
        store.load(path, cfg, "panda")
    assert store.store_path(cfg.model_copy(update={"calibration_store": ""}), "panda", "haptics") is None
    assert state_path("/tmp/x.npz", "y") is not None
