"""``t2h record``: every stream of a robot (or a chosen subset) from Zenoh into one MCAP file.

The Zenoh wiring: a subscriber per key pattern below ``t2h/<robot>/`` (default ``**``) whose callback
only copies the payload, the key and the arrival time (the service clock, ns) into one bounded queue
(``record.queue_mb``; beyond it samples are dropped and counted per stream), and a liveliness
subscriber (with history: who was alive at the start, who came and went). The loop decodes each
sample with its key's payload type and writes it through :class:`.mcapfile.SessionWriter`: one
channel per key, the encodings of :mod:`.channels`; log time = arrival, publish time = the message's
stamp. Metadata records: ``t2h`` (software versions, host, robot, command line), ``config/<section>``
(each service's effective configuration, as ``t2h <service> --print-config`` gives it for the same
TOML file, environment and overrides), and at the end ``summary`` (counts, drops, losses) and
``health/<service>/<instance>`` (each service's last health message).

A progress line on stderr (duration, messages, bytes, drops, losses, the busiest streams); a summary
table at the end. SIGINT/SIGTERM stop cleanly: what has arrived is written, then the summary and
index, so the file is complete; a killed recorder leaves a file readable up to its last chunk.

Usage::

    t2h record session.mcap                          # everything, until Ctrl-C
    t2h record session.mcap --duration 30 --keys 'tactile/**,haptics/**'
    t2h record --info session.mcap                   # streams, counts, rates, gaps (= t2h inspect)
    t2h record --convert recordings/press1 press1.mcap   # an old PNG + index.csv folder

Exit status: 0 with at least one message recorded, 1 if nothing arrived, 2 on bad settings.
"""
from __future__ import annotations

import collections
import json
import os
import platform
import sys
import threading
import time
from pathlib import Path

import zenoh

from t2h.schemas import keys
from t2h.schemas.codec import DecodeError, decode
from t2h.schemas.messages import Health
from t2h.services.runtime.cli import settings_parser, setup_logging
from t2h.services.runtime.config import ConfigError, known_sections, load_settings, settings_model
from t2h.services.runtime.service import Service

from . import info, mcapfile
from .channels import payload_type
from .config import RecordSettings
from .logic import Tally, human_bytes, progress_line, table


def default_file() -> str:
    return str(Path("recordings") / (time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + ".mcap"))


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for dist in ("t2h", "eclipse-zenoh", "mcap", "foxglove-sdk", "pydantic", "numpy", "opencv-python-headless"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            pass
    return out


def service_configs(config_file: str | None, overrides: list[str]) -> dict[str, dict]:
    """Each registered service's effective settings, as its ``--print-config`` would print them with
    this TOML file, this environment and these ``--set`` overrides (each applied to the services
    whose settings have its first key: ``haptics.alpha=500`` to haptics, ``clock.speed=2`` to all)."""
    out: dict[str, dict] = {}
    for section in sorted(known_sections()):
        if section == RecordSettings.section:
            continue
        try:
            model = settings_model(section)
            mine = [o for o in overrides if o.split("=", 1)[0].strip().split(".")[0] in model.model_fields]
            out[section] = load_settings(model, config_file, mine).model_dump(mode="json")
        except (ConfigError, ImportError, AttributeError) as exc:
            out[section] = {"error": str(exc)[:500]}
    return out


class RecordService(Service):
    name = "record"

    def setup(self) -> None:
        cfg = self.cfg = self.settings.record
        self.path = cfg.out or default_file()
        from t2h import __version__

        self.writer = mcapfile.SessionWriter(self.path, cfg.compression, cfg.chunk_size_kb * 1024, cfg.chunk_max_age_s,
                                             cfg.overwrite, library=f"t2h {__version__} (mcap-python)")
        self.prefix = keys.robot_prefix(self.robot)
        self.tally = Tally()
        self.health: dict[str, Health] = {}
        self._queue: collections.deque = collections.deque()
        self._queued_bytes = 0
        self._budget = cfg.queue_mb * 1024 * 1024
        self._qlock = threading.Lock()
        self._dropped: collections.Counter = collections.Counter()  # key -> samples dropped by the callback
        self.writer.metadata("t2h", {"version": __version__, "robot": self.robot, "host": platform.node(),
                                     "python": platform.python_version(), "versions": versions(),
                                     "argv": getattr(self, "argv", []), "keys": cfg.keys,
                                     "clock_speed": self.settings.clock.speed,
                                     "clock_epoch_ns": self.settings.clock.epoch_ns,
                                     "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                     "channels": "t2h.services.recorder.channels (see docs/recording.md)"})
        config_file = cfg.services_config or getattr(self, "config_file", None)
        for section, values in service_configs(config_file, list(cfg.service_overrides)).items():
            self.writer.metadata(f"config/{section}", values)
        self.writer.metadata("config/record", self.settings.model_dump(mode="json"))
        self._subs = [self.session.declare_subscriber(keys.below(self.robot, p), self._on_sample) for p in cfg.keys]
        if cfg.liveliness:
            self._subs.append(self.session.liveliness().declare_subscriber(
                keys.alive_all(self.robot), self._on_token, history=True))
        self._progress_tty = sys.stderr.isatty()
        self._progress_len = 0

    # ---- Zenoh callbacks: copy and wake, nothing else -------------------------------------------------
    def _push(self, item: tuple, size: int) -> None:
        with self._qlock:
            if self._queued_bytes + size > self._budget:
                self._dropped[item[1]] += 1
                return
            self._queue.append(item)
            self._queued_bytes += size
        self._wake.set()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        self._push(("msg", str(sample.key_expr), data, self.clock.now_ns()), len(data))

    def _on_token(self, sample: zenoh.Sample) -> None:
        self._push(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, self.clock.now_ns()), 64)

    # ---- the loop ---------------------------------------------------------------------------------------
    def _drain(self, budget_s: float | None = 0.25) -> None:
        """Write what is queued; at most ``budget_s`` of wall time (None: everything), so a writer that
        falls behind still sees its stop conditions and shows its progress."""
        until = None if budget_s is None else time.monotonic() + budget_s
        while until is None or time.monotonic() < until:
            with self._qlock:
                if not self._queue:
                    break
                item = self._queue.popleft()
                self._queued_bytes -= len(item[2]) if item[0] == "msg" else 64
            kind, key, payload, log_ns = item
            if kind == "alive":
                size = self.writer.add_liveliness(key, payload, self.robot, log_ns)
                self.tally.add(key, log_ns, size)
                continue
            model = payload_type(self.robot, key)
            if model is None:
                self.tally.decode_error(key)  # a key of no spec: nothing tells how to decode it
                continue
            try:
                msg = decode(payload, model)
            except DecodeError as exc:
                self.tally.decode_error(key)
                self.decode_error(key, exc)
                continue
            size = self.writer.add(key, msg, log_ns)
            self.tally.add(key, log_ns, size, msg.header.seq)
            if isinstance(msg, Health):
                self.health[key] = msg
        with self._qlock:
            dropped, self._dropped = self._dropped, collections.Counter()
        for key, n in dropped.items():
            self.tally.drop(key, n)
        self.writer.tick()

    def _progress(self, elapsed_s: float, final: bool = False) -> None:
        line = progress_line(self.tally, elapsed_s, self.writer.bytes_written, self.prefix)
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
            if stopping or (self.cfg.duration_s and elapsed >= self.cfg.duration_s):
                break
            if time.monotonic() >= next_progress:
                next_progress += self.cfg.progress_interval_s
                self._progress(elapsed)
        self.elapsed_s = self.clock.monotonic() - t0
        self._progress(self.elapsed_s, final=True)

    def teardown(self) -> None:
        for sub in getattr(self, "_subs", []):
            try:
                sub.undeclare()
            except Exception:
                pass
        writer = getattr(self, "writer", None)
        if writer is None or writer.closed:
            return
        # A writer far behind must still finish within a launcher's stop timeout: write what it can in
        # stop_drain_s, count the rest as dropped, then the summary and index.
        self._drain(budget_s=self.cfg.stop_drain_s)
        with self._qlock:
            for item in self._queue:
                self.tally.drop(item[1])
            self._queue.clear()
        writer.metadata("summary", self.tally.as_dict())
        for key, h in sorted(self.health.items()):
            writer.metadata(f"health/{key[len(self.prefix) + len('health/'):]}", h.model_dump(mode="json"))
        writer.close()

    def health_extra(self):
        return {"written": self.tally.messages, "dropped": self.tally.dropped, "lost": self.tally.lost,
                "bytes": self.writer.bytes_written}, {}


def convert_main(folder: str, out: str, overwrite: bool) -> int:
    """``t2h record --convert FOLDER OUT.mcap``: an old tactile recording (PNG + index.csv) as MCAP."""
    import cv2

    from t2h.schemas.messages import Header, TactileFrame
    from t2h.services.tactile.recording import RecordingError, read_index

    try:
        rows = read_index(folder)
    except RecordingError as exc:
        print(f"t2h record --convert: {exc}", file=sys.stderr)
        return 2
    meta_path = Path(folder) / "recording.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    robot = meta.get("robot", "panda")
    writer = mcapfile.SessionWriter(out, overwrite=overwrite, library="t2h record --convert")
    from t2h import __version__

    writer.metadata("t2h", {"version": __version__, "robot": robot, "converted_from": str(folder),
                            "folder_metadata": meta})
    tally = Tally()
    for row in rows:
        img = cv2.imread(str(Path(folder) / row.file), cv2.IMREAD_UNCHANGED)
        if img is None:
            print(f"t2h record --convert: cannot read {row.file}; skipped", file=sys.stderr)
            continue
        fmt = "gray8" if img.ndim == 2 else "bgr8"
        h, w = img.shape[:2]
        key = keys.tactile_frame(robot, row.sensor_id)
        msg = TactileFrame(header=Header(seq=row.seq, stamp_ns=row.stamp_ns, source="recording"),
                           sensor_id=row.sensor_id, height=h, width=w, pixel_format=fmt, encoding="raw",
                           frame_index=row.frame_index, data=img.tobytes())
        tally.add(key, row.stamp_ns, writer.add(key, msg, row.stamp_ns), row.seq)
    writer.metadata("summary", tally.as_dict())
    writer.close()
    print(f"{out}: {tally.messages} frames of {len(tally.streams)} sensors from {folder}")
    return 0 if tally.messages else 1


def main(argv: list[str] | None = None) -> int:
    parser = settings_parser("t2h record", "Record every stream of a robot (or a subset) into one MCAP file "
                             "(Foxglove, Lichtblick, `t2h replay`).", RecordSettings, "record")
    parser.add_argument("out", nargs="?", help="output file (= --set record.out=...)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (= record.duration_s)")
    parser.add_argument("--keys", metavar="A,B", help="key patterns below t2h/<robot>/ (= record.keys), "
                        "e.g. 'tactile/**,haptics/**'")
    parser.add_argument("--service-set", action="append", default=[], metavar="KEY=VALUE",
                        help="an override the services were started with, for the metadata (repeatable)")
    parser.add_argument("--info", metavar="FILE", help="print what FILE holds (streams, counts, rates, gaps) and exit")
    parser.add_argument("--json", action="store_true", help="with --info: as JSON")
    parser.add_argument("--convert", nargs=2, metavar=("FOLDER", "OUT"),
                        help="convert an old tactile recording folder (index.csv + PNGs) into an MCAP file")
    args = parser.parse_args(argv)
    if args.info:
        return info.report(args.info, as_json=args.json)
    if args.convert:
        return convert_main(args.convert[0], args.convert[1], overwrite="record.overwrite=true" in args.overrides)
    overrides = []
    if args.out:
        overrides.append(f"record.out={json.dumps(args.out)}")
    if args.duration is not None:
        overrides.append(f"record.duration_s={args.duration}")
    if args.keys:
        overrides.append("record.keys=" + json.dumps([k.strip() for k in args.keys.split(",") if k.strip()]))
    if args.service_set:
        overrides.append("record.service_overrides=" + json.dumps(args.service_set))
    try:
        settings = load_settings(RecordSettings, args.config, overrides + args.overrides)  # --set wins
    except ConfigError as exc:
        parser.exit(2, f"{parser.prog}: {exc}\n")
    if args.print_config:
        print(settings.model_dump_json(indent=2))
        return 0
    setup_logging(settings.log_level)
    service = RecordService(settings)
    service.argv = ["t2h", "record", *(sys.argv[2:] if argv is None else argv)]
    service.config_file = args.config or os.environ.get("T2H_CONFIG")
    try:
        rc = service.run_forever()
    except FileExistsError as exc:
        service.log.error("%s", exc)
        return 2
    tally = getattr(service, "tally", None)
    if tally is None:
        return rc or 2
    print(f"\n{service.path}: {human_bytes(os.path.getsize(service.path))}, {tally.messages} messages in "
          f"{len(tally.streams)} streams, {getattr(service, 'elapsed_s', 0.0):.1f} s; dropped {tally.dropped}, "
          f"lost before arrival {tally.lost}", file=sys.stderr)
    for line in table(tally, service.prefix):
        print("  " + line, file=sys.stderr)
    if rc == 0 and tally.messages == 0:
        service.log.error("nothing arrived on %s (is the system running, on the same router and robot?)",
                          ", ".join(keys.below(settings.robot, p) for p in settings.record.keys))
        rc = 1
    return rc

