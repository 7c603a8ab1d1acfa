"""The recorder's bookkeeping as pure code: per-stream counts, bytes, sequence gaps (messages the
publisher sent that never arrived), drops (arrived but not written: the queue was full), the
progress line, the summary, and the same statistics of a file read back (``t2h record --info``).

Times are integer ns passed in (log times: the service clock at arrival), so the rates and gaps
are computed, and tested, without a bus or a clock.
"""
from __future__ import annotations

from dataclasses import dataclass, field

SEQ_MOD = 2**32


@dataclass
class Stream:
    """One key's statistics. ``gaps``: messages missing from the written ones by sequence number;
    ``dropped``: received but not written (the recorder's queue was full), so ``lost`` = gaps - dropped
    are the ones that never arrived; ``gap_ns``: the longest time between two consecutive messages
    (log time)."""

    key: str
    messages: int = 0
    bytes: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    gap_ns: int = 0
    gaps: int = 0
    dropped: int = 0
    decode_errors: int = 0
    _last_seq: int | None = None

    def add(self, log_ns: int, size: int, seq: int | None = None) -> None:
        if self.last_ns is not None:
            self.gap_ns = max(self.gap_ns, log_ns - self.last_ns)
        if self.first_ns is None:
            self.first_ns = log_ns
        self.last_ns = log_ns if self.last_ns is None else max(self.last_ns, log_ns)
        self.messages += 1
        self.bytes += size
        if seq is not None:
            seq %= SEQ_MOD
            if self._last_seq is not None:
                step = (seq - self._last_seq) % SEQ_MOD
                # a step back or a huge jump is a restarted publisher (seq from 0 again), not a loss
                if 1 < step < SEQ_MOD // 2:
                    self.gaps += step - 1
            self._last_seq = seq

    @property
    def lost(self) -> int:
        return max(0, self.gaps - self.dropped)

    @property
    def span_s(self) -> float:
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / 1e9

    @property
    def rate_hz(self) -> float:
        return (self.messages - 1) / self.span_s if self.messages > 1 and self.span_s > 0 else 0.0


@dataclass
class Tally:
    """Every stream of a recording (live, or read back from a file)."""

    streams: dict[str, Stream] = field(default_factory=dict)

    def stream(self, key: str) -> Stream:
        s = self.streams.get(key)
        if s is None:
            s = self.streams[key] = Stream(key)
        return s

    def add(self, key: str, log_ns: int, size: int, seq: int | None = None) -> None:
        self.stream(key).add(log_ns, size, seq)

    def drop(self, key: str, n: int = 1) -> None:
        self.stream(key).dropped += n

    def decode_error(self, key: str) -> None:
        self.stream(key).decode_errors += 1

    @property
    def messages(self) -> int:
        return sum(s.messages for s in self.streams.values())

    @property
    def bytes(self) -> int:
        return sum(s.bytes for s in self.streams.values())

    @property
    def dropped(self) -> int:
        return sum(s.dropped for s in self.streams.values())

    @property
    def lost(self) -> int:
        return sum(s.lost for s in self.streams.values())

    @property
    def span_s(self) -> float:
        firsts = [s.first_ns for s in self.streams.values() if s.first_ns is not None]
        lasts = [s.last_ns for s in self.streams.values() if s.last_ns is not None]
        return (max(lasts) - min(firsts)) / 1e9 if firsts else 0.0

    def as_dict(self) -> dict:
        """The summary written into the file's metadata (``summary``) and printed at the end."""
        return {"messages": self.messages, "bytes": self.bytes, "dropped": self.dropped, "lost": self.lost,
                "duration_s": round(self.span_s, 3),
                "streams": {k: {"messages": s.messages, "bytes": s.bytes, "rate_hz": round(s.rate_hz, 2),
                                "max_gap_ms": round(s.gap_ns / 1e6, 1), "lost": s.lost, "dropped": s.dropped,
                                "decode_errors": s.decode_errors}
                            for k, s in sorted(self.streams.items())}}


def short_key(key: str, prefix: str) -> str:
    return key[len(prefix):] if key.startswith(prefix) else key


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def progress_line(tally: Tally, elapsed_s: float, file_bytes: int, prefix: str, top: int = 4) -> str:
    """``record  12.0 s  3456 msgs  41.2 MiB  drops 0  lost 0  | tactile/left/frame 720 ...``"""
    busiest = sorted(tally.streams.values(), key=lambda s: -s.messages)[:top]
    per = "  ".join(f"{short_key(s.key, prefix)} {s.messages}" for s in busiest)
    return (f"record {elapsed_s:7.1f} s  {tally.messages} msgs  {human_bytes(file_bytes)}  "
            f"drops {tally.dropped}  lost {tally.lost}  | {per}")


def table(tally: Tally, prefix: str) -> list[str]:
    """One line per stream: key, messages, rate, longest gap, lost, dropped, bytes (before compression)."""
    rows = [("stream", "msgs", "rate Hz", "max gap ms", "lost", "dropped", "data")]
    for k, s in sorted(tally.streams.items()):
        rows.append((short_key(k, prefix), str(s.messages), f"{s.rate_hz:.1f}", f"{s.gap_ns / 1e6:.0f}",
                     str(s.lost), str(s.dropped), human_bytes(s.bytes)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in rows]
