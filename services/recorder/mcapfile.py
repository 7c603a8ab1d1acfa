"""MCAP files of T2H sessions: the writer the recorder uses and the readers of ``t2h record --info``,
``t2h replay`` and the tests. File I/O only (no Zenoh).

Writer: the ``mcap`` package (the format's reference Python library). Chosen over foxglove-sdk's MCAP
writer because a recording needs each message's *publish time* (the acquisition stamp) beside its log
time (the arrival), and the MCAP sequence number, both of which the SDK's ``log()`` does not take; the
same package reads the files back. Chunks are zstd-compressed (default) and closed when they reach
``chunk_size`` or, at the latest, ``chunk_max_age_s`` after their first message, so a recorder that
dies loses at most that much: everything before the last closed chunk stays readable by
:func:`scan` (a sequential read, which needs no summary). A clean stop writes the summary
(statistics, chunk and message indexes) and the footer.

Reader: :func:`scan` walks the records in file order (schemas, channels, messages, metadata), stops
quietly at a truncated end and says whether the file was finalised.
"""
from __future__ import annotations

import json
import os
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.exceptions import McapError
from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from t2h.schemas.codec import Message as T2HMessage

from . import channels

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
PROFILE = "t2h"  # the MCAP header's profile: the channels follow t2h.services.recorder.channels


class SessionWriter:
    """An MCAP file being written: one channel per key, registered at its first message."""

    def __init__(self, path: str | os.PathLike, compression: str = "zstd", chunk_size: int = 4 << 20,
                 chunk_max_age_s: float = 1.0, overwrite: bool = False, library: str = ""):
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path} exists (choose another name, or overwrite)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=COMPRESSION[compression])
        self._writer.start(profile=PROFILE, library=library or "t2h")
        self._schemas: dict[tuple[str, bytes], int] = {}
        self.channels: dict[str, int] = {}
        self.chunk_max_age_s = chunk_max_age_s
        self._chunk_since: float | None = None
        self.messages = 0
        self.closed = False

    def _channel(self, key: str, msg: T2HMessage | None) -> int:
        cid = self.channels.get(key)
        if cid is None:
            spec = channels.channel_for(key, msg)
            sk = (spec.schema_name, spec.schema_data)
            sid = self._schemas.get(sk)
            if sid is None:
                sid = self._schemas[sk] = self._writer.register_schema(spec.schema_name, spec.schema_encoding,
                                                                       spec.schema_data)
            cid = self.channels[key] = self._writer.register_channel(spec.topic, spec.message_encoding, sid,
                                                                     spec.metadata)
        return cid

    def add(self, key: str, msg: T2HMessage, log_time_ns: int) -> int:
        """Write one message received on ``key`` at ``log_time_ns``; returns its size in bytes."""
        data, publish_ns, seq = channels.to_record(msg)
        self._add(self._channel(key, msg), log_time_ns, data, publish_ns, seq)
        return len(data)

    def add_liveliness(self, key: str, alive: bool, robot: str, log_time_ns: int) -> int:
        data = channels.liveliness_record(key, alive, robot)
        self._add(self._channel(key, None), log_time_ns, data, log_time_ns, 0)
        return len(data)

    def _add(self, cid: int, log_ns: int, data: bytes, publish_ns: int, seq: int) -> None:
        if self._chunk_since is None:
            self._chunk_since = time.monotonic()
        self._writer.add_message(cid, log_time=log_ns, data=data, publish_time=publish_ns, sequence=seq)
        self.messages += 1

    def metadata(self, name: str, values: dict) -> None:
        """A metadata record; values that are not strings are written as JSON."""
        self._writer.add_metadata(name, {str(k): v if isinstance(v, str) else json.dumps(v, sort_keys=True)
                                         for k, v in values.items()})

    def tick(self) -> None:
        """Close the open chunk once it is ``chunk_max_age_s`` old (call it regularly)."""
        if self._chunk_since is not None and time.monotonic() - self._chunk_since >= self.chunk_max_age_s:
            self.flush_chunk()

    def flush_chunk(self) -> None:
        # The mcap Writer closes a chunk only when it is full; a slow stream would then sit in memory
        # for minutes and be lost with a crash. Its chunk-closing method is private, hence the lookup
        # (mcap is pinned to its major version in pyproject.toml).
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is not None:
            finalize()
        self._file.flush()
        self._chunk_since = None

    @property
    def bytes_written(self) -> int:
        return self._file.tell()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._file.close()


# ---- reading --------------------------------------------------------------------------------------------
@dataclass
class Record:
    """One message as read back: its channel's topic/schema/metadata and the MCAP message fields."""

    topic: str
    schema_name: str
    metadata: dict[str, str]
    log_time: int
    publish_time: int
    sequence: int
    data: bytes

    @property
    def key(self) -> str:
        return channels.key_of(self.topic)

    def decode(self) -> T2HMessage | None:
        return channels.from_record(self.schema_name, self.metadata, self.data, self.sequence, self.publish_time)


@dataclass
class Scan:
    """What a sequential read found besides the messages."""

    finalised: bool = False
    truncated: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    library: str = ""
    profile: str = ""


def scan(path: str | os.PathLike, result: Scan | None = None, topics: set[str] | None = None) -> Iterator[Record]:
    """Every message in file order (``topics``: only these). ``result`` is filled as the read goes:
    metadata records, whether the footer was reached, and why the read stopped early (a file whose
    writer died: everything up to its last complete chunk is read)."""
    res = result if result is not None else Scan()
    schemas: dict[int, Schema] = {}
    chans: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, record_size_limit=1 << 30)
        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except (McapError, struct.error, ValueError, EOFError) as exc:
                res.truncated = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                break
            if isinstance(rec, Message):
                ch = chans.get(rec.channel_id)
                if ch is None or (topics is not None and ch.topic not in topics):
                    continue
                sch = schemas.get(ch.schema_id)
                yield Record(ch.topic, sch.name if sch else "", dict(ch.metadata), rec.log_time, rec.publish_time,
                             rec.sequence, rec.data)
            elif isinstance(rec, Channel):
                chans[rec.id] = rec
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Metadata):
                res.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, (DataEnd, Footer)):
                res.finalised = True
            elif type(rec).__name__ == "Header":
                res.library, res.profile = getattr(rec, "library", ""), getattr(rec, "profile", "")


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """The metadata records: from the summary's index of a finalised file, else by a full read (the
    recorder writes them at the start and at the end)."""
    try:
        from mcap.reader import make_reader

        with open(path, "rb") as f:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    except (McapError, struct.error, ValueError, EOFError, OSError):
        pass
    res = Scan()
    for _ in scan(path, res, topics=set()):
        pass
    return res.metadata


def metadata_json(meta: dict[str, str]) -> dict:
    """A metadata record written by :meth:`SessionWriter.metadata` back as values (JSON decoded)."""
    out = {}
    for k, v in meta.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out
