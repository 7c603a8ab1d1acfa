"""``t2h record --info FILE`` (also ``t2h inspect FILE``): what a recording holds, read back.

Streams with their message counts, rates, longest gap and messages lost by sequence number; the
session's duration, whether the file was finalised (a recorder that died leaves a file readable up
to its last chunk: said so here), the recorder's own summary (drops) and the metadata records
(software version, each service's configuration).
"""
from __future__ import annotations

import json
import os
import sys

from t2h.schemas import keys

from . import mcapfile
from .logic import Tally, human_bytes, table


def tally_of(path: str | os.PathLike) -> tuple[Tally, mcapfile.Scan]:
    res = mcapfile.Scan()
    tally = Tally()
    for rec in mcapfile.scan(path, res):
        # JSON and image channels both carry the header's seq as the MCAP sequence; liveliness has none
        seq = None if rec.schema_name == "t2h.Liveliness" else rec.sequence
        tally.add(rec.key, rec.log_time, len(rec.data), seq)
    summary = mcapfile.metadata_json(res.metadata.get("summary", {})).get("streams", {})
    for key, s in tally.streams.items():  # what the recorder itself dropped is not "lost before arrival"
        s.dropped = int(summary.get(key, {}).get("dropped", 0))
    return tally, res


def report(path: str | os.PathLike, as_json: bool = False, out=sys.stdout) -> int:
    try:
        return _report(path, as_json, out)
    except BrokenPipeError:  # `t2h record --info FILE | head`
        sys.stderr.close()
        return 0


def _report(path: str | os.PathLike, as_json: bool, out) -> int:
    try:
        tally, res = tally_of(path)
    except OSError as exc:
        print(f"t2h record --info: {exc}", file=sys.stderr)
        return 2
    meta = {name: mcapfile.metadata_json(m) for name, m in res.metadata.items()}
    robot = meta.get("t2h", {}).get("robot", "")
    prefix = keys.robot_prefix(robot) if robot else ""
    summary = meta.get("summary", {})
    if as_json:
        print(json.dumps({"file": str(path), "finalised": res.finalised, "truncated": res.truncated,
                          "bytes": os.path.getsize(path), **tally.as_dict(), "recorder_summary": summary,
                          "metadata": sorted(meta)}, indent=2), file=out)
        return 0 if tally.messages else 1
    size = os.path.getsize(path)
    info = meta.get("t2h", {})
    print(f"{path}: {human_bytes(size)}, {tally.messages} messages in {len(tally.streams)} streams, "
          f"{tally.span_s:.1f} s", file=out)
    if info:
        print(f"  recorded by t2h {info.get('version', '?')} on {info.get('host', '?')}, robot {robot!r}, "
              f"started {info.get('started_utc', '?')}", file=out)
    state = "finalised (summary and index written)" if res.finalised else \
        f"NOT finalised (the recorder did not stop cleanly; read up to the last complete chunk: {res.truncated})"
    print(f"  file: {state}", file=out)
    if summary:
        print(f"  recorder: {summary.get('messages', '?')} messages written, {summary.get('dropped', 0)} dropped "
              f"(queue full), {summary.get('lost', 0)} lost before arrival (sequence gaps)", file=out)
    configs = sorted(n.split("/", 1)[1] for n in meta if n.startswith("config/"))
    if configs:
        print(f"  configuration of: {', '.join(configs)}", file=out)
    print("", file=out)
    for line in table(tally, prefix):
        print("  " + line, file=out)
    return 0 if tally.messages else 1
