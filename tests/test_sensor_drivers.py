"""Tactile drivers without Zenoh: DIGIT discovery on a fake sysfs/udev tree, the threaded OpenCV
capture on real video files, and the replay driver's timing and end-of-recording behaviour."""
from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from t2h.services.runtime.clock import Clock
from t2h.services.sensor.drivers.base import DriverError
from t2h.services.sensor.drivers.digit import DigitDriver, find_digits, list_main, list_video_nodes
from t2h.services.sensor.drivers.replay import ReplayDriver
from t2h.services.sensor.drivers.uvc import UvcDriver
from t2h.services.tactile.recording import RecordingError, RecordingWriter, read_index

# --------------------------------------------------------------------------------------------
# A fake sysfs + udev tree, laid out like the kernel's (class links into devices/, device -> the
# USB interface, whose parent holds idVendor/idProduct/serial)
# --------------------------------------------------------------------------------------------


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")


def add_camera(root: Path, port: str, vid: str, pid: str, serial: str | None, product: str,
               nodes: list[tuple[int, int]], udev: bool = True, sysfs_serial: bool = True,
               udev_caps: bool = True) -> None:
    """A USB camera at usb1/<port> with video nodes [(N, index)] (index 0 = capture, 1 = metadata)."""
    sys_root, udev_root = root / "sys", root / "udev"
    usb = sys_root / "devices" / "pci0000:00" / "0000:00:14.0" / "usb1" / port
    _write(usb / "idVendor", vid)
    _write(usb / "idProduct", pid)
    _write(usb / "product", product)
    if serial and sysfs_serial:
        _write(usb / "serial", serial)
    intf = usb / f"{port}:1.0"
    intf.mkdir(parents=True, exist_ok=True)
    cls = sys_root / "class" / "video4linux"
    cls.mkdir(parents=True, exist_ok=True)
    for n, index in nodes:
        node = intf / "video4linux" / f"video{n}"
        _write(node / "name", f"{product}: {product}")
        _write(node / "index", str(index))
        _write(node / "dev", f"81:{n}")
        _write(node / "uevent", f"MAJOR=81\nMINOR={n}\nDEVNAME=video{n}")
        os.symlink(os.path.relpath(intf, node), node / "device")
        os.symlink(os.path.relpath(node, cls), cls / f"video{n}")
        if udev:
            lines = [f"E:ID_VENDOR_ID={vid}", f"E:ID_MODEL_ID={pid}", f"E:ID_MODEL={product}"]
            if serial:
                lines.append(f"E:ID_SERIAL_SHORT={serial}")
                lines.append(f"S:v4l/by-id/usb-{product}_{serial}-video-index{index}")
            if udev_caps:
                lines.append("E:ID_V4L_CAPABILITIES=" + (":capture:" if index == 0 else ":"))
            _write(udev_root / "data" / f"c81:{n}", "\n".join(lines))


@pytest.fixture
def tree(tmp_path):
    """Two DIGITs (each a capture + a metadata node) and a webcam; returns (sysfs_root, udev_root)."""
    add_camera(tmp_path, "1-1", "2833", "0209", "D20001", "DIGIT", [(0, 0), (1, 1)])
    add_camera(tmp_path, "1-2", "2833", "0209", "D20002", "DIGIT", [(2, 0), (3, 1)])
    add_camera(tmp_path, "1-3", "046d", "085b", "ABC123", "C925e", [(4, 0), (5, 1)])
    (tmp_path / "udev" / "data").mkdir(parents=True, exist_ok=True)
    return str(tmp_path / "sys"), str(tmp_path / "udev")


def digit(tree, **kw) -> DigitDriver:
    sysfs, udev = tree
    return DigitDriver("left", Clock(), sysfs_root=sysfs, udev_root=udev, **kw)


def test_digits_found_by_serial(tree):
    found = find_digits(*tree)
    assert [(d.serial, d.device) for d in found] == [("D20001", "/dev/video0"), ("D20002", "/dev/video2")]
    assert digit(tree, serial="D20002").find_device() == "/dev/video2"
    assert digit(tree, serial="D20001").find_device() == "/dev/video0"
    assert "/dev/v4l/by-id/usb-DIGIT_D20001-video-index0" in found[0].links


def test_serial_not_found_lists_what_exists(tree):
    with pytest.raises(DriverError) as err:
        digit(tree, serial="D99999").find_device()
    msg = str(err.value)
    assert "D99999" in msg
    assert "D20001 at /dev/video0" in msg and "D20002 at /dev/video2" in msg
    assert "video1" not in msg and "video3" not in msg  # metadata nodes are not sensors
    assert "ABC123" not in msg  # nor is the webcam


def test_non_capture_nodes_ignored(tree):
    nodes = {n.device: n for n in list_video_nodes(*tree)}
    assert set(nodes) == {f"/dev/video{i}" for i in range(6)}
    assert [d for d, n in nodes.items() if n.capture] == ["/dev/video0", "/dev/video2", "/dev/video4"]
    assert nodes["/dev/video1"].is_digit and not nodes["/dev/video1"].capture
    assert not nodes["/dev/video4"].is_digit


def test_udev_or_sysfs_alone_is_enough(tmp_path):
    # udev database only (sysfs has no serial attribute) / sysfs only (no udev data at all, and
    # therefore no capabilities: the node index decides)
    add_camera(tmp_path, "2-1", "2833", "0209", "D30001", "DIGIT", [(0, 0), (1, 1)], sysfs_serial=False)
    add_camera(tmp_path, "2-2", "2833", "0209", "D30002", "DIGIT", [(6, 0), (7, 1)], udev=False)
    # caps from udev but no index file: a metadata node is still recognised
    add_camera(tmp_path, "2-3", "2833", "0209", "D30003", "DIGIT", [(8, 0), (9, 1)])
    for n in (8, 9):
        (tmp_path / "sys" / "class" / "video4linux" / f"video{n}" / "index").unlink()
    found = find_digits(str(tmp_path / "sys"), str(tmp_path / "udev"))
    assert [(d.serial, d.device) for d in found] == [
        ("D30001", "/dev/video0"), ("D30002", "/dev/video6"), ("D30003", "/dev/video8")]


def test_without_serial_one_digit_is_taken_several_are_ambiguous(tmp_path, tree):
    with pytest.raises(DriverError, match="2 DIGITs connected.*D20001 at /dev/video0.*D20002"):
        digit(tree).find_device()
    add_camera(tmp_path / "one", "1-1", "2833", "0209", "D40001", "DIGIT", [(3, 0), (4, 1)])
    one = (str(tmp_path / "one" / "sys"), str(tmp_path / "one" / "udev"))
    assert digit(one).find_device() == "/dev/video3"
    empty = (str(tmp_path / "none" / "sys"), str(tmp_path / "none" / "udev"))
    with pytest.raises(DriverError, match="no DIGIT found"):
        digit(empty).find_device()
    with pytest.raises(DriverError, match="no DIGIT with serial D20001; DIGITs found: none"):
        digit(empty, serial="D20001").find_device()


def test_device_path_checked_against_serial(tree):
    assert digit(tree, device="/dev/video2").find_device() == "/dev/video2"
    assert digit(tree, device="/dev/video2", serial="D20002").find_device() == "/dev/video2"
    with pytest.raises(DriverError, match="/dev/video2 is DIGIT D20002, not D20001"):
        digit(tree, device="/dev/video2", serial="D20001").find_device()


@pytest.mark.parametrize("resolution,fps,ok", [
    ("QVGA", 60, True), ("QVGA", 30, True), ("VGA", 30, True), ("VGA", 15, True), ("QVGA", None, True),
    ("VGA", 60, False), ("QVGA", 15, False), ("QVGA", 45, False), ("VGA", 25, False),
])
def test_digit_modes(tree, resolution, fps, ok):
    if ok:
        d = digit(tree, serial="D20001", resolution=resolution, fps=fps)
        assert d.size == {"QVGA": (320, 240), "VGA": (640, 480)}[resolution]
        assert d.fps == (fps or 60)
    else:
        with pytest.raises(ValueError, match=r"runs at (60 or 30|30 or 15) fps"):
            digit(tree, serial="D20001", resolution=resolution, fps=fps)


def test_digit_open_names_the_missing_device(tree):
    # The fake tree points at /dev/video2, which does not exist here: open must say so plainly.
    d = digit(tree, serial="D20002")
    with pytest.raises(DriverError, match="/dev/video2 does not exist"):
        d.open()
    d.close()
    d.close()  # idempotent


def test_list_devices(tree, capsys):
    sysfs, udev = tree
    assert list_main(["--sysfs", sysfs, "--udev", udev]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and "D20001" in out[0] and "/dev/video2" in out[1]
    assert list_main(["--all", "--sysfs", sysfs, "--udev", udev]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 6


# --------------------------------------------------------------------------------------------
# The threaded capture (uvc driver) on real video files, through OpenCV's own capture path
# --------------------------------------------------------------------------------------------


def make_frames(n: int, width: int = 160, height: int = 120, seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 255, (height // 8, width // 8, 3), dtype=np.uint8), (width, height))
    return [np.clip(base.astype(np.int16) + 20 * i - 60, 0, 255).astype(np.uint8) for i in range(n)]


def write_video(path: Path, frames: list[np.ndarray], fps: float = 25.0) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h))  # lossless
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def test_uvc_file_frames_resized_in_order_then_timeout(tmp_path):
    frames = make_frames(8)
    video = write_video(tmp_path / "gel.avi", frames)
    drv = UvcDriver("left", Clock(), device=str(video), fps=25.0, resize=(80, 60))
    drv.open()
    try:
        got = []
        for _ in range(len(frames)):
            f = drv.read(2.0)
            assert f is not None
            got.append(f)
        assert [f.index for f in got] == list(range(len(frames)))
        for f, want in zip(got, frames):
            assert f.image.shape == (60, 80, 3) and f.image.dtype == np.uint8
            assert np.array_equal(f.image, cv2.resize(want, (80, 60), interpolation=cv2.INTER_AREA))
        stamps = [f.stamp_ns for f in got]
        assert stamps == sorted(stamps)
        # Delivered at the camera's rate (25 fps = 40 ms), not as fast as the file decodes.
        assert (stamps[-1] - stamps[0]) / 1e9 > 0.6 * 7 * 0.04
        # Each frame is handed out once: the stream is over, so the next read times out.
        t0 = time.monotonic()
        assert drv.read(0.3) is None
        assert 0.25 <= time.monotonic() - t0 < 2.0
        assert drv.status.flags == ["eof"]
        assert drv.status.counters["frames"] == len(frames) and drv.status.counters["dropped"] == 0
        assert len({id(f.image) for f in got}) == len(got)
        assert not any(np.may_share_memory(a.image, b.image) for a, b in zip(got, got[1:]))
    finally:
        drv.close()
        drv.close()


def test_read_timeout_is_in_simulated_seconds(tmp_path):
    video = write_video(tmp_path / "one.avi", make_frames(1))
    drv = UvcDriver("left", Clock(speed=4.0), device=str(video), fps=25.0)
    drv.open()
    try:
        first = drv.read(2.0)
        assert first is not None and first.image.shape == (120, 160, 3)
        t0 = time.monotonic()
        assert drv.read(0.8) is None  # 0.8 simulated s = 0.2 wall s at speed 4
        assert 0.15 <= time.monotonic() - t0 < 0.6
    finally:
        drv.close()


def test_negotiated_size_is_checked(tmp_path):
    video = write_video(tmp_path / "small.avi", make_frames(2))
    drv = UvcDriver("left", Clock(), device=str(video), fps=25.0, size=(320, 240))
    with pytest.raises(DriverError, match="asked for size 320x240, the camera gave 160x120"):
        drv.open()
    drv.close()


def test_uvc_bad_sources(tmp_path):
    with pytest.raises(ValueError, match="needs a device"):
        UvcDriver("left", Clock(), device=None)
    with pytest.raises(DriverError, match="no such device or video file"):
        UvcDriver("left", Clock(), device=str(tmp_path / "missing.avi")).open()
    with pytest.raises(DriverError, match="/dev/video77 does not exist"):
        UvcDriver("left", Clock(), device="/dev/video77").open()
    assert UvcDriver("left", Clock(), device="3").source == 3


# --------------------------------------------------------------------------------------------
# Replay: the recording format and the recorded timing
# --------------------------------------------------------------------------------------------

OFFSETS_MS = [0, 100, 300, 400, 600]


def make_recording(folder: Path, sensors=("left",), offsets_ms=OFFSETS_MS, seed: int = 7) -> dict:
    rng = np.random.default_rng(seed)
    w = RecordingWriter(folder, meta={"robot": "panda"})
    images: dict[str, list[np.ndarray]] = {s: [] for s in sensors}
    t0 = 1_700_000_000_000_000_000
    for i, off in enumerate(offsets_ms):
        for s in sensors:
            img = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
            images[s].append(img)
            w.add(s, img, t0 + off * 1_000_000, frame_index=i, seq=i)
    w.close()
    return images


def play(drv: ReplayDriver, n: int) -> tuple[list, list[float]]:
    frames, walls = [], []
    for _ in range(n):
        f = drv.read(2.0)
        assert f is not None
        walls.append(time.monotonic())
        frames.append(f)
    return frames, walls


def test_recording_index(tmp_path):
    make_recording(tmp_path / "rec", sensors=("left", "right"))
    rows = read_index(tmp_path / "rec")
    assert len(rows) == 10
    assert rows[0].sensor_id == "left" and rows[1].sensor_id == "right"
    assert rows[2].file == "left/000001.png" and rows[2].frame_index == 1
    assert rows[2].stamp_ns - rows[0].stamp_ns == 100_000_000
    with pytest.raises(FileExistsError):
        RecordingWriter(tmp_path / "rec")
    with pytest.raises(RecordingError, match="not a recording"):
        read_index(tmp_path)


@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_replay_follows_recorded_timing(tmp_path, speed):
    images = make_recording(tmp_path / "rec")["left"]
    drv = ReplayDriver("left", Clock(speed=speed), path=tmp_path / "rec", loop=False)
    drv.open()
    frames, walls = play(drv, len(images))
    want = np.diff(OFFSETS_MS) / 1000.0
    wall_steps = np.diff(walls)
    assert np.allclose(wall_steps, want / speed, atol=0.04), wall_steps
    sim_steps = np.diff([f.stamp_ns for f in frames]) / 1e9  # stamps are simulated time
    assert np.allclose(sim_steps, want, atol=0.04 * speed), sim_steps
    for f, img in zip(frames, images):
        assert np.array_equal(f.image, img)  # PNG round trip: bit for bit
    assert drv.finished
    t0 = time.monotonic()
    assert drv.read(1.0) is None and time.monotonic() - t0 < 0.05  # once finished: at once
    drv.close()


def test_replay_loop_and_once(tmp_path):
    images = make_recording(tmp_path / "rec")["left"]
    n = len(images)
    drv = ReplayDriver("left", Clock(speed=4.0), path=tmp_path / "rec", loop=True)
    drv.open()
    frames, walls = play(drv, 2 * n + 1)
    assert not drv.finished and drv.status.counters["loops"] == 2
    for i, f in enumerate(frames):
        assert np.array_equal(f.image, images[i % n])
    assert [f.index for f in frames] == list(range(2 * n + 1))
    # Over the wrap: one median interval (150 ms recorded, 37.5 ms at speed 4).
    assert abs((walls[n] - walls[n - 1]) - 0.150 / 4) < 0.03
    drv.close()

    once = ReplayDriver("left", Clock(speed=4.0), path=tmp_path / "rec", loop=False)
    once.open()
    play(once, n - 1)
    assert not once.finished
    play(once, 1)
    assert once.finished and once.read(1.0) is None
    once.open()  # reopening starts a new pass
    assert not once.finished and once.read(1.0) is not None
    once.close()


def test_replay_read_timeout_before_next_frame(tmp_path):
    make_recording(tmp_path / "rec", offsets_ms=[0, 300])
    drv = ReplayDriver("left", Clock(), path=tmp_path / "rec", loop=False)
    drv.open()
    t_first = time.monotonic()
    assert drv.read(1.0) is not None
    assert drv.read(0.05) is None  # the next one is due in 300 ms
    f = drv.read(1.0)
    assert f is not None and abs(time.monotonic() - t_first - 0.3) < 0.05
    drv.close()


def test_replay_picks_its_sensor(tmp_path):
    both = make_recording(tmp_path / "both", sensors=("left", "right"))
    drv = ReplayDriver("right", Clock(speed=10.0), path=tmp_path / "both", loop=False)
    drv.open()
    frames, _ = play(drv, len(OFFSETS_MS))
    assert all(np.array_equal(f.image, img) for f, img in zip(frames, both["right"]))
    with pytest.raises(DriverError, match="no frames of sensor 'middle'.*left, right"):
        ReplayDriver("middle", Clock(), path=tmp_path / "both").open()
    # A single-sensor recording plays under any id.
    single = make_recording(tmp_path / "single", sensors=("left",))
    other = ReplayDriver("right", Clock(speed=10.0), path=tmp_path / "single", loop=False)
    other.open()
    assert np.array_equal(other.read(1.0).image, single["left"][0])


def test_sim_gel_renders_an_imprint_slid_to_any_position_including_the_edges():
    """An object sliding off the gel ends as a 1-px sliver at the border: it must render, not raise."""
    from t2h.schemas.messages import Header, SimContact
    from t2h.services.tactile.gel import SimGel
    gel = SimGel(320, 240, seed=3)
    base = gel.render(None)
    h = Header(seq=0, stamp_ns=0, source="test")
    seen_imprint = 0
    for shape in ("sphere", "cylinder", "box"):
        for sx in [i * 0.0001 for i in range(-300, 301)]:  # -30 mm .. +30 mm, 0.1 mm steps (sub-pixel)
            c = SimContact(header=h, sensor_id="left", depth_m=0.001, radius_m=0.006, shape=shape, shift_m=(sx, sx / 2))
            img = gel.render(c)
            assert img.shape == (240, 320, 3) and img.dtype == base.dtype
            seen_imprint += int(np.abs(img.astype(int) - base.astype(int)).max() > 30)
    assert seen_imprint > 300  # where it is on the gel, the imprint shows
