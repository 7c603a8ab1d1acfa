"""``t2h record``: record tactile frames from Zenoh into a folder the ``replay`` driver plays.

Subscribes to ``t2h/<robot>/tactile/<sensor>/frame`` (or ``.../jpeg`` with ``record.stream=jpeg``)
for each sensor in ``record.sensors`` and writes every frame it receives as a PNG plus one row of
``index.csv`` (sensor id, frame index, seq, acquisition stamp ns, file); the format is described in
:mod:`t2h.services.tactile.recording`. It stops after ``record.duration_s`` (simulated seconds), once
every sensor has ``record.frames`` frames, or on SIGINT/SIGTERM, and always leaves a valid
recording (rows are written after their PNG, the metadata on exit). Progress goes to stderr.

Usage::

    t2h record recordings/press1 --duration 10
    t2h record recordings/left60 --frames 60 --sensors left
    t2h sensor --set sensor.default.driver=replay --set 'sensor.default.path="recordings/press1"'  # play it

Exit status: 0 with at least one frame recorded, 1 if nothing arrived, 2 on bad settings.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import ClassVar, Literal

import cv2
from pydantic import Field, field_validator

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError
from t2h.schemas.messages import TactileFrame
from t2h.services.runtime.cli import settings_parser, setup_logging
from t2h.services.runtime.config import ConfigError, Frozen, ServiceSettings, load_settings
from t2h.services.runtime.images import frame_to_array
from t2h.services.runtime.service import MAX_ZENOH_MESSAGE_BYTES, Service
from t2h.services.tactile.recording import RecordingWriter


class RecordConfig(Frozen):
    sensors: list[str] = Field(default_factory=lambda: ["left", "right"], description="sensor ids to record")
    out: str = Field("", description="output folder; empty = recordings/<UTC date-time>")
    duration_s: float = Field(0.0, ge=0, description="stop after this long [simulated s]; 0 = until stopped")
    frames: int = Field(0, ge=0, description="stop once every sensor has this many frames; 0 = no limit")
    stream: Literal["frame", "jpeg"] = Field("frame", description="record the raw stream or the JPEG one")
    overwrite: bool = Field(False, description="replace a recording already in the folder")
    buffer_frames: int = Field(256, ge=1, le=100000, description="frames buffered per sensor while writing")
    progress_interval_s: float = Field(1.0, gt=0, description="progress line period on stderr [wall s]")

    @field_validator("sensors")
    @classmethod
    def _sensors(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("at least one sensor id")
        if len(set(v)) != len(v):
            raise ValueError("sensor ids must be unique")
        return [keys.check_id(s, "sensor id") for s in v]


class RecordSettings(ServiceSettings):
    section: ClassVar[str] = "record"
    record: RecordConfig = Field(default_factory=RecordConfig)


def default_folder() -> str:
    return str(Path("recordings") / time.strftime("%Y%m%d-%H%M%S", time.gmtime()))


class RecordService(Service):
    name = "record"
    max_message_bytes = MAX_ZENOH_MESSAGE_BYTES  # it takes tactile frames (the default is 2 MiB)

    def setup(self) -> None:
        cfg = self.settings.record
        self.cfg = cfg
        self.folder = cfg.out or default_folder()
        self.writer = RecordingWriter(self.folder, overwrite=cfg.overwrite,
                                      meta={"robot": self.robot, "stream": cfg.stream,
                                            "clock_speed": self.settings.clock.speed,
                                            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        # Every frame matters here (unlike the haptics loop, which wants the newest only): buffer a queue.
        qos = dataclasses.replace(keys.IMAGES, buffer="fifo", depth=cfg.buffer_frames)
        key_of = keys.tactile_frame if cfg.stream == "frame" else keys.tactile_jpeg
        self.inputs = {s: self.subscribe(key_of(self.robot, s), TactileFrame, qos) for s in cfg.sensors}
        self.lost = {s: 0 for s in cfg.sensors}
        self._last_seq: dict[tuple[str, str], int] = {}
        self._progress_tty = sys.stderr.isatty()
        self._progress_len = 0

    # ---- work ------------------------------------------------------------------------------
    def _store(self, sensor: str, msg: TactileFrame, key: str) -> None:
        try:
            img = frame_to_array(msg)
        except DecodeError as exc:
            self.decode_error(key, exc)
            return
        if msg.pixel_format == "rgb8":
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        src = (sensor, msg.header.source)
        last = self._last_seq.get(src)
        if last is not None and msg.header.seq > last + 1:
            self.lost[sensor] += msg.header.seq - last - 1
        self._last_seq[src] = msg.header.seq
        self.writer.add(sensor, img, msg.header.stamp_ns, frame_index=msg.frame_index, seq=msg.header.seq)

    def _drain(self) -> None:
        limit = self.cfg.frames
        for sensor, inp in self.inputs.items():
            for rec in inp.take():
                if limit and self.writer.counts.get(sensor, 0) >= limit:
                    continue  # this sensor is complete; the others are still recording
                self._store(sensor, rec.msg, rec.key)
        self.writer.flush()

    def _done(self, elapsed_s: float) -> bool:
        cfg = self.cfg
        if cfg.duration_s and elapsed_s >= cfg.duration_s:
            return True
        return bool(cfg.frames) and all(self.writer.counts.get(s, 0) >= cfg.frames for s in cfg.sensors)

    def _progress(self, elapsed_s: float, final: bool = False) -> None:
        parts = [f"{s} {self.writer.counts.get(s, 0)}" for s in self.cfg.sensors]
        lost = sum(self.lost.values()) + self.counters.get("dropped_in")
        line = f"record: {elapsed_s:6.1f} s  " + "  ".join(parts) + f"  (lost {lost})  -> {self.folder}"
        if self._progress_tty:
            pad = max(0, self._progress_len - len(line))
            sys.stderr.write("\r" + line + " " * pad + ("\n" if final else ""))
            self._progress_len = len(line)
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    def loop(self) -> None:
        t0 = self.clock.monotonic()
        next_progress = time.monotonic() + self.cfg.progress_interval_s
        while True:
            stopping = self.wait(0.05)
            self._drain()  # on stop too: what has arrived is kept
            elapsed = self.clock.monotonic() - t0
            if stopping or self._done(elapsed):
                break
            if time.monotonic() >= next_progress:
                next_progress += self.cfg.progress_interval_s
                self._progress(elapsed)
        self._progress(self.clock.monotonic() - t0, final=True)

    def teardown(self) -> None:
        writer = getattr(self, "writer", None)
        if writer is not None:
            writer.close()

    def health_extra(self):
        c = {f"{s}_frames": self.writer.counts.get(s, 0) for s in self.cfg.sensors}
        c.update({f"{s}_lost": n for s, n in self.lost.items()})
        return c, {}


def main(argv: list[str] | None = None) -> int:
    parser = settings_parser("t2h record", "Record tactile frames from Zenoh into a folder (PNG + index.csv) "
                             "for the replay driver.", RecordSettings, "record")
    parser.add_argument("out", nargs="?", help="output folder (= --set record.out=...)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (= record.duration_s)")
    parser.add_argument("--frames", type=int, metavar="N", help="stop at N frames per sensor (= record.frames)")
    parser.add_argument("--sensors", metavar="A,B", help="comma-separated sensor ids (= record.sensors)")
    args = parser.parse_args(argv)
    overrides = []
    if args.out:
        overrides.append(f"record.out={_toml_str(args.out)}")
    if args.duration is not None:
        overrides.append(f"record.duration_s={args.duration}")
    if args.frames is not None:
        overrides.append(f"record.frames={args.frames}")
    if args.sensors:
        ids = [s.strip() for s in args.sensors.split(",") if s.strip()]
        overrides.append("record.sensors=[" + ",".join(_toml_str(s) for s in ids) + "]")
    try:
        settings = load_settings(RecordSettings, args.config, overrides + args.overrides)  # --set wins
    except ConfigError as exc:
        parser.exit(2, f"{parser.prog}: {exc}\n")
    if args.print_config:
        print(settings.model_dump_json(indent=2))
        return 0
    setup_logging(settings.log_level)
    service = RecordService(settings)
    rc = service.run_forever()
    writer = getattr(service, "writer", None)
    if rc == 0 and (writer is None or writer.total == 0):
        service.log.error("no frames received on %s (is `t2h sensor` running, on the same router and robot?)",
                          ", ".join(i.key for i in getattr(service, "inputs", {}).values()) or "any key")
        return 1
    if writer is not None and writer.total:
        service.log.info("recorded %d frames (%s) in %s", writer.total,
                         ", ".join(f"{s}: {n}" for s, n in writer.counts.items()), service.folder)
    return rc


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


if __name__ == "__main__":
    sys.exit(main())
