"""MCAP recording: the channel encodings (checked against foxglove-sdk's own encoder), the writer and the
sequential reader (also on a file whose writer died), the recorder's bookkeeping, the conversion of
an old folder, and ``t2h record`` as a process on a live simulated sensor (SIGINT -> a finalised
file that the mcap package's indexed reader opens, every stream listed by ``--info``)."""
from __future__ import annotations

import json
import os
import signal
import subprocess

import foxglove.messages as fm
import numpy as np
import pytest
from mcap.reader import make_reader

from t2h.schemas import keys
from t2h.schemas.messages import HapticFeedback, Header, RobotState, TactileFrame, VariationImage
from t2h.services.recorder import channels, info, mcapfile, protowire
from t2h.services.recorder.logic import Stream, Tally, progress_line
from t2h.services.tactile.recording import RecordingWriter

from .util import ROOT, T2H, Proc, free_port, wait_until

H = Header(seq=7, stamp_ns=1_765_000_000_123_456_789, source="sensor")


def frame(sensor="left", seq=0, stamp=1_000, w=4, h=3, fmt="bgr8", rng=None):
    ch = 1 if fmt == "gray8" else 3
    data = (rng or np.random.default_rng(seq)).integers(0, 256, h * w * ch, dtype=np.uint8).tobytes()
    return TactileFrame(header=Header(seq=seq, stamp_ns=stamp, source="sensor"), sensor_id=sensor, height=h,
                        width=w, pixel_format=fmt, data=data)


@pytest.mark.parametrize("sec,nsec", [(0, 0), (1, 5), (1_765_000_000, 999_999_999)])
def test_image_bytes_are_the_sdks(sec, nsec):
    a = fm.RawImage(timestamp=fm.Timestamp(sec=sec, nsec=nsec), frame_id="left", width=320, height=240,
                    encoding="bgr8", step=960, data=bytes(range(256))).encode()
    assert protowire.raw_image((sec, nsec), "left", 320, 240, "bgr8", 960, bytes(range(256))) == a
    b = fm.CompressedImage(timestamp=fm.Timestamp(sec=sec, nsec=nsec), frame_id="r", data=b"\xff\xd8xy",
                           format="jpeg").encode()
    assert protowire.compressed_image((sec, nsec), "r", b"\xff\xd8xy", "jpeg") == b
    assert protowire.read_compressed_image(b)["stamp_ns"] == sec * 10**9 + nsec


@pytest.mark.parametrize("bad", [b"\x0a\x05\x08", b"\x15\x01", b"\x0b", b"\x32\x80"])
def test_bad_protobuf_is_a_decode_error(bad):
    from t2h.schemas.codec import DecodeError

    with pytest.raises(DecodeError):
        protowire.fields(bad)


@pytest.mark.parametrize("msg", [
    frame(fmt="bgr8"), frame(fmt="rgb8", seq=3), frame(fmt="gray8", seq=2),
    TactileFrame(header=H, sensor_id="right", height=240, width=320, encoding="jpeg", data=b"\xff\xd8\xff\xe0xx"),
    HapticFeedback(header=H, amplitude=0.25, p=0.01, frame_stamps_ns={"left": 1, "right": 2}),
    RobotState(header=H, backend="kinematic", position_m=(0.4, 0.0, 0.3), gripper_width_m=0.03),
], ids=lambda m: f"{type(m).__name__}")
def test_a_message_comes_back_as_it_was(msg):
    key = "t2h/panda/x"
    spec = channels.channel_for(key, msg)
    data, publish, seq = channels.to_record(msg)
    assert publish == msg.header.stamp_ns and seq == msg.header.seq
    back = channels.from_record(spec.schema_name, spec.metadata, data, seq, publish)
    want = msg.model_copy(update={"frame_index": 0}) if isinstance(msg, TactileFrame) else msg
    assert back == want and back.encode() == want.encode()


def test_channel_schemas_decode_without_plugins():
    fb = channels.channel_for("t2h/panda/haptics/feedback", HapticFeedback(header=H, amplitude=0.1))
    assert (fb.topic, fb.message_encoding, fb.schema_encoding, fb.schema_name) == \
        ("/t2h/panda/haptics/feedback", "json", "jsonschema", "t2h.HapticFeedback")
    schema = json.loads(fb.schema_data)
    assert "$ref" not in fb.schema_data.decode() and schema["properties"]["amplitude"]["type"] == "number"
    img = channels.channel_for("t2h/panda/tactile/left/frame", frame())
    assert (img.schema_name, img.schema_encoding, img.message_encoding) == ("foxglove.RawImage", "protobuf", "protobuf")
    var = VariationImage(header=H, sensor_id="left", height=1, width=2, p=0.5, data=b"\x00\xff")
    assert channels.channel_for("t2h/panda/tactile/left/variation", var).schema_name == "foxglove.RawImage"
    assert protowire.read_raw_image(channels.to_record(var)[0])["encoding"] == "mono8"


def test_stream_counts_losses_by_sequence_and_the_longest_gap():
    s = Stream("k")
    for t_ms, seq in [(0, 0), (10, 1), (20, 2), (50, 5), (60, 6), (70, 0)]:  # 3, 4 lost; 0 = publisher restarted
        s.add(t_ms * 1_000_000, 10, seq)
    assert (s.messages, s.lost, s.gap_ns, s.bytes) == (6, 2, 30_000_000, 60)
    s.dropped = 1  # one of the two missing arrived but the recorder's queue was full
    assert (s.gaps, s.lost) == (2, 1)
    assert s.rate_hz == pytest.approx(5 / 0.07)
    t = Tally()
    t.add("t2h/panda/a", 0, 5, 0)
    t.drop("t2h/panda/a", 3)
    line = progress_line(t, 1.0, 2048, "t2h/panda/")
    assert "drops 3" in line and "a 1" in line and "2.0 KiB" in line


def write_session(path, n=50, chunk_max_age_s=60.0):
    w = mcapfile.SessionWriter(path, chunk_size=64 * 1024, chunk_max_age_s=chunk_max_age_s)
    w.metadata("t2h", {"robot": "panda", "version": "test"})
    rng = np.random.default_rng(0)
    sent = []
    for i in range(n):
        f = frame("left", seq=i, stamp=1_000_000_000 + i * 16_666_667, w=32, h=24, rng=rng)
        w.add(keys.tactile_frame("panda", "left"), f, f.header.stamp_ns + 1000)
        fb = HapticFeedback(header=Header(seq=i, stamp_ns=f.header.stamp_ns + 2000, source="haptics"),
                            amplitude=i / n, frame_stamps_ns={"left": f.header.stamp_ns})
        w.add(keys.haptic_feedback("panda"), fb, fb.header.stamp_ns + 500)
        w.add_liveliness(keys.alive("panda", "haptics", "haptics"), True, "panda", 1) if i == 0 else None
        sent += [f, fb]
    return w, sent


def test_a_finalised_file_reads_back_with_both_readers(tmp_path):
    path = tmp_path / "s.mcap"
    w, sent = write_session(path)
    w.close()
    res = mcapfile.Scan()
    got = [r.decode() for r in mcapfile.scan(path, res)]
    assert res.finalised and not res.truncated and res.metadata["t2h"]["robot"] == "panda"
    assert [g for g in got if g is not None] == [m.model_copy(update={"frame_index": 0}) if isinstance(m, TactileFrame)
                                                  else m for m in sent]
    with open(path, "rb") as f:  # the indexed reader (summary, chunk indexes) of the mcap package
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 101
        topics = {c.topic for c in summary.channels.values()}
        assert "/" + keys.haptic_feedback("panda") in topics
        first = next(reader.iter_messages(topics=["/" + keys.tactile_frame("panda", "left")]))
        assert first[2].publish_time == sent[0].header.stamp_ns and first[2].log_time == sent[0].header.stamp_ns + 1000


def test_a_file_whose_writer_died_is_readable_up_to_its_last_chunk(tmp_path):
    path = tmp_path / "crashed.mcap"
    w, sent = write_session(path, n=200)
    w.flush_chunk()  # what a chunk closed by age or size leaves on disk
    written = os.path.getsize(path)
    w._file.close()  # no summary, no footer: the process died here
    with open(path, "ab") as f:
        f.write(b"\x06\x10\x00")  # and a torn record after the last complete chunk
    res = mcapfile.Scan()
    got = list(mcapfile.scan(path, res))
    assert not res.finalised and res.truncated
    assert len(got) == 401 and written > 0
    tally, res2 = info.tally_of(path)
    assert tally.streams["t2h/panda/tactile/left/frame"].messages == 200 and not res2.finalised


def test_old_folders_convert_and_replay_sources_read_both(tmp_path):
    folder = tmp_path / "old"
    rec = RecordingWriter(folder, meta={"robot": "panda"})
    rng = np.random.default_rng(1)
    imgs = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(5)]
    for i, img in enumerate(imgs):
        rec.add("left", img, 1_000 + i * 33_000_000, frame_index=i, seq=i)
    rec.close()
    out = tmp_path / "old.mcap"
    r = subprocess.run(T2H + ["record", "--convert", str(folder), str(out)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    frames = [x.decode() for x in mcapfile.scan(out)]
    assert [f.data for f in frames] == [i.tobytes() for i in imgs] and [f.header.seq for f in frames] == list(range(5))
    from t2h.services.tools.replay import open_source

    for src in (folder, out):
        items = list(open_source(str(src)).items)
        assert [it.msg.data for it in items] == [i.tobytes() for i in imgs], src


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_record_a_live_sensor_stop_with_sigint_and_inspect(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {"T2H_ZENOH__CONNECT": json.dumps([endpoint])}
    procs = [Proc(["router", "--set", f'router.listen=["{endpoint}"]'], env, tmp_path / "router.log"),
             Proc(["sensor", "--set", "sensor.default.driver=sim", "--set", "sensor.default.fps=30"], env,
                  tmp_path / "sensor.log")]
    out = tmp_path / "live.mcap"
    rec = Proc(["record", str(out), "--set", "record.progress_interval_s=0.5", "--service-set", "haptics.alpha=500"],
               env, tmp_path / "record.log")
    try:
        # two seconds of recording (its own progress lines say so): a health message of each service is in
        wait_until(lambda: any(float(line.split()[1]) >= 2.0 for line in rec.output().splitlines()
                               if line.startswith("record ") and "msgs" in line), timeout=60, what="2 s recorded")
        assert rec.stop(signal.SIGINT) == 0, rec.output()
    finally:
        for p in reversed(procs):
            p.stop()
    assert "record " in rec.output() and "drops" in rec.output()  # the progress line
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()  # finalised: the indexed reader needs the summary
    topics = {c.topic for c in summary.channels.values()}
    for s in ("left", "right"):
        assert "/" + keys.tactile_frame("panda", s) in topics
    assert "/" + keys.health("panda", "sensor", "sensor") in topics
    assert "/" + keys.alive("panda", "sensor", "sensor") in topics
    meta = mcapfile.read_metadata(out)
    assert json.loads(meta["config/haptics"]["haptics"])["alpha"] == 500.0
    assert json.loads(meta["config/sensor"]["sensor"])["default"]["driver"] == "sim"
    assert "summary" in meta and json.loads(meta["t2h"]["versions"])["mcap"]
    r = subprocess.run(T2H + ["inspect", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "finalised" in r.stdout and "tactile/left/frame" in r.stdout, r.stdout + r.stderr


def test_every_key_of_the_table_is_recognised_and_patterns_are_checked():
    import re

    for spec in keys.KEY_TABLE:
        ids = {n: "left" for n in re.findall(r"\{(\w+)\}", spec.template)}
        assert keys.spec_of("panda", spec.key("panda", **ids)) is spec
    assert keys.spec_of("panda", "t2h/panda/nothing/here") is None
    assert keys.spec_of("panda", keys.robot_state("other")) is None
    assert keys.below("panda", "tactile/**") == keys.robot_prefix("panda") + "tactile/**"
    for bad in ("", "/", "Tactile/**", "tactile/$*", "a//b"):
        with pytest.raises(ValueError):
            keys.below("panda", bad)


def test_the_layout_names_only_channels_that_recordings_and_the_view_have():
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    topics = set()
    for panel, cfg in layout["configById"].items():
        if "imageMode" in cfg:
            topics.add(cfg["imageMode"]["imageTopic"])
        for p in cfg.get("paths", []):
            topics.add(p["value"].split(".")[0])
        if "topicPath" in cfg:
            topics.add(cfg["topicPath"])
    assert len(topics) >= 12
    for t in topics:
        assert keys.spec_of("panda", channels.key_of(t)) is not None, t

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])

    assert sorted(panels(layout["layout"])) == sorted(layout["configById"])


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_a_killed_recorder_leaves_a_file_readable_up_to_its_last_chunk(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {"T2H_ZENOH__CONNECT": json.dumps([endpoint])}
    procs = [Proc(["router", "--set", f'router.listen=["{endpoint}"]'], env, tmp_path / "router.log"),
             Proc(["sensor", "--set", "sensor.default.driver=sim", "--set", "sensor.default.fps=10"], env,
                  tmp_path / "sensor.log")]
    out = tmp_path / "killed.mcap"
    rec = Proc(["record", str(out), "--set", "record.chunk_max_age_s=0.5", "--set", "record.progress_interval_s=0.5"],
               env, tmp_path / "record.log")
    try:
        wait_until(lambda: any(float(line.split()[1]) >= 2.0 for line in rec.output().splitlines()
                               if line.startswith("record ") and "msgs" in line), timeout=60, what="2 s recorded")
        assert rec.stop(signal.SIGKILL) == -signal.SIGKILL
    finally:
        for p in reversed(procs):
            p.stop()
    res = mcapfile.Scan()
    frames = [r for r in mcapfile.scan(out, res) if r.key == keys.tactile_frame("panda", "left")]
    assert not res.finalised and frames, res  # no summary, but the closed chunks are there
    assert all(f.decode().sensor_id == "left" for f in frames)
    r = subprocess.run(T2H + ["record", "--info", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "NOT finalised" in r.stdout, r.stdout + r.stderr
