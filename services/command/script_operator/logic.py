"""The scripted operator's script: the segment model, parsing (TOML / JSON) and the timeline.

Pure (no Zenoh, no clock): :class:`Playback` says which segment runs a given number of (simulated)
seconds into the script, and :meth:`Script.controls` what each hand publishes then.

A script is a TOML or JSON file::

    # TOML                                  // JSON
    [[segment]]                             {"segments": [
    label = "approach"                        {"label": "approach", "duration_s": 1.0,
    duration_s = 1.0                           "button_a": true, "linear_mps": [0, 0, -0.03]},
    button_a = true                           {"duration_s": 1.5, "index_trigger": 1.0}
    linear_mps = [0.0, 0.0, -0.03]          ]}

    [[segment]]                             (a bare JSON list of segments works too)
    duration_s = 1.5
    index_trigger = 1.0

Segment fields: ``duration_s`` (> 0, simulated seconds; required), ``hand`` (``right``),
``button_a`` / ``button_b`` (A/X and B/Y), ``index_trigger`` / ``grip_trigger`` (0..1),
``thumbstick`` ([x, y] in -1..1), ``linear_mps`` / ``angular_radps`` ([x, y, z], robot frame),
``label``. Segments run one after the other; every hand named anywhere in the script is published
on every tick (neutral while the current segment is for the other hand). Unknown fields are errors.
"""
from __future__ import annotations

import bisect
import json
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import pydantic
from pydantic import Field

from t2h.schemas.types import Finite, Unit
from t2h.services.runtime.config import ConfigError, Frozen

Stick = Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)]
APP = "scripted"


class Segment(Frozen):
    """One stretch of the timeline: what one hand does for ``duration_s`` simulated seconds."""

    duration_s: Annotated[float, Field(gt=0.0, le=3600.0, allow_inf_nan=False)]
    hand: Literal["left", "right"] = "right"
    label: str = Field("", max_length=64)
    button_a: bool = False
    button_b: bool = False
    index_trigger: Unit = 0.0
    grip_trigger: Unit = 0.0
    thumbstick: tuple[Stick, Stick] = (0.0, 0.0)
    linear_mps: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)
    angular_radps: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)

    def fields(self) -> dict:
        """Keyword arguments of a ``ControllerState`` (all but the header)."""
        return {"hand": self.hand, "linear_mps": self.linear_mps, "angular_radps": self.angular_radps,
                "button_a": self.button_a, "button_b": self.button_b, "index_trigger": self.index_trigger,
                "grip_trigger": self.grip_trigger, "thumbstick": self.thumbstick, "app": APP}


def neutral(hand: str) -> dict:
    """Everything released, zero twist."""
    return Segment(duration_s=1.0, hand=hand).fields()


class Script(Frozen):
    segments: list[Segment] = Field(min_length=1, max_length=10000)

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)

    @property
    def hands(self) -> tuple[str, ...]:
        return tuple(h for h in ("left", "right") if any(s.hand == h for s in self.segments))

    def ends(self) -> list[float]:
        out, t = [], 0.0
        for s in self.segments:
            t += s.duration_s
            out.append(t)
        return out

    def index_at(self, t_s: float, ends: list[float] | None = None) -> int | None:
        """Index of the segment running ``t_s`` seconds into the script; None once it is over."""
        ends = self.ends() if ends is None else ends
        i = bisect.bisect_right(ends, t_s)
        return i if i < len(self.segments) else None

    def controls(self, index: int | None) -> dict[str, dict]:
        """What every hand of the script publishes while segment ``index`` runs (None: all neutral):
        hand -> ``ControllerState`` keyword arguments (all but the header)."""
        seg = None if index is None else self.segments[index]
        return {h: seg.fields() if seg is not None and seg.hand == h else neutral(h) for h in self.hands}


#: The built-in script (robot frame): approach with A held, close the gripper, lift, put down, open.
DEFAULT_SCRIPT = Script(segments=[
    Segment(label="settle", duration_s=0.5),
    Segment(label="approach", duration_s=1.0, button_a=True, linear_mps=(0.0, 0.0, -0.03)),
    Segment(label="stop", duration_s=0.3),
    Segment(label="close", duration_s=1.5, index_trigger=1.0),
    Segment(label="hold", duration_s=0.3),
    Segment(label="lift", duration_s=1.0, button_a=True, linear_mps=(0.0, 0.0, 0.03)),
    Segment(label="move", duration_s=1.0, button_a=True, linear_mps=(0.03, 0.0, 0.0), angular_radps=(0.0, 0.0, 0.2)),
    Segment(label="lower", duration_s=1.0, button_a=True, linear_mps=(0.0, 0.0, -0.03)),
    Segment(label="open", duration_s=1.0, grip_trigger=1.0),
    Segment(label="retreat", duration_s=0.8, button_a=True, linear_mps=(0.0, 0.0, 0.03)),
    Segment(label="rest", duration_s=0.3),
])


def parse_script(text: str, fmt: Literal["toml", "json"], where: str = "script") -> Script:
    """A script from TOML (``[[segment]]`` tables) or JSON (``{"segments": [...]}`` or a list)."""
    try:
        if fmt == "toml":
            raw = tomllib.loads(text)
            if set(raw) - {"segment", "segments"}:
                raise ConfigError(f"{where}: unknown top-level keys {sorted(set(raw) - {'segment', 'segments'})}")
            data = {"segments": raw.get("segment", raw.get("segments", []))}
        else:
            raw = json.loads(text)
            data = {"segments": raw} if isinstance(raw, list) else raw
    except (tomllib.TOMLDecodeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{where}: not valid {fmt.upper()}: {exc}") from None
    try:
        return Script.model_validate(data)
    except pydantic.ValidationError as exc:
        lines = [f"  {'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()[:10]]
        raise ConfigError(f"{where}: invalid script:\n" + "\n".join(lines)) from None


def load_script(path: str | Path | None) -> Script:
    """The script in ``path`` (``.toml`` or ``.json``; other names are tried as TOML), or the built-in one."""
    if not path:
        return DEFAULT_SCRIPT
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"script {p}: {exc.strerror or exc}") from None
    return parse_script(text, "json" if p.suffix.lower() == ".json" else "toml", where=f"script {p}")


class Playback:
    """Where a script is, a number of simulated seconds after it started (once, or looping)."""

    def __init__(self, script: Script, loop: bool = False):
        self.script = script
        self.loop = loop
        self._ends = script.ends()
        self.duration_s = self._ends[-1]

    def at(self, elapsed_s: float) -> int | None:
        """The segment running ``elapsed_s`` into the playback; None once a single pass is over."""
        if elapsed_s >= self.duration_s:
            if not self.loop:
                return None
            elapsed_s -= self.duration_s * int(elapsed_s // self.duration_s)
        i = self.script.index_at(elapsed_s, self._ends)
        return len(self._ends) - 1 if i is None else i  # None here: a float edge at the very end
