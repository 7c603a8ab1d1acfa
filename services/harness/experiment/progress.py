"""The experiment's progress on the terminal: a live line per run (tty) or a line every 10 s, and one per finished run."""
from __future__ import annotations

import sys
import time

from .protocol import RunSpec
from .recorder import RunResult


class Progress:
    def __init__(self, total_runs: int, stream=sys.stderr):
        self.total = total_runs
        self.stream = stream
        self.tty = stream.isatty()
        self.t0 = time.monotonic()
        self._last = 0.0
        self.done_runs = 0
        self.done_wall = 0.0

    def eta(self) -> str:
        """Time left, from the runs done so far ('' before the first one ends: nothing to go on)."""
        if not self.done_runs:
            return ""
        per = self.done_wall / self.done_runs
        left = per * (self.total - self.done_runs)
        return f"  eta {left / 60:4.1f} min"

    def show(self, spec: RunSpec, sim_s: float, f: float, width: float | None):
        el = time.monotonic() - self.t0
        w = f"{width * 1000:5.1f} mm" if width is not None else "  -   "
        line = (f"[{self.done_runs:3d}/{self.total}] {spec.label:<34} t_sim={sim_s:6.1f} s  f={f:4.2f} "
                f"{'|' * int(f * 15):<15} grip={w}  elapsed {el / 60:4.1f} min{self.eta()}")
        if self.tty:
            self.stream.write("\r" + line[:160].ljust(160))
            self.stream.flush()
        elif el - self._last >= 10.0:
            self._last = el
            print(line, file=self.stream, flush=True)

    def finished(self, r: RunResult):
        self.done_runs += 1
        self.done_wall += r.wall_s
        d = f"{r.duration_s:6.1f} s" if r.duration_s is not None else "   -    "
        mo = f"{r.min_opening_m * 100:5.2f} cm" if r.min_opening_m is not None else "   -    "
        status = "ok" if r.success else f"FAILED ({r.error or r.operator.get('result', '?')})"
        line = (f"[{self.done_runs:3d}/{self.total}] {r.spec.label:<34} duration {d}  min opening {mo}  "
                f"#slip {r.slips if r.spec.pa else '-':>2}  drops {r.drops}  {status}  ({r.wall_s:4.1f} s wall)")
        if self.tty:
            self.stream.write("\r" + " " * 160 + "\r")
        print(line, file=self.stream, flush=True)
