"""``t2h script-operator``: a scripted operator that publishes the same controller state as the Quest bridge.

For the demo, the autonomy experiment and tests: instead of a person with a headset, a timeline of
segments drives ``t2h/<robot>/operator/<hand>/controller`` (:class:`~schemas.messages.ControllerState`,
robot frame, i.e. what the bridge publishes *after* its axis map) at ``script_operator.rate_hz`` on the
shared clock (``clock.speed`` scales the rate and every duration). The process exits 0 when the
script ends (after one neutral state per hand: buttons released, triggers at 0, zero twist), and
publishes that same neutral state when stopped by SIGINT/SIGTERM.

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
import logging
import tomllib
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import pydantic
from pydantic import Field

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState
from t2h.schemas.types import Finite, Unit
from t2h.services.runtime.cli import settings_parser, setup_logging
from t2h.services.runtime.config import ConfigError, Frozen, ServiceSettings, load_settings
from t2h.services.runtime.service import Service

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


class OperatorConfig(Frozen):
    script: str | None = Field(None, description="TOML or JSON timeline of segments; none = the built-in script")
    rate_hz: float = Field(72.0, gt=0.0, le=1000.0, description="controller state rate [Hz] (the Quest app: 72)")
    loop: bool = Field(False, description="start over when the script ends instead of exiting")


class OperatorSettings(ServiceSettings):
    section: ClassVar[str] = "script_operator"
    script_operator: OperatorConfig = Field(default_factory=OperatorConfig)


class ScriptedOperator(Service):
    name = "script-operator"

    def __init__(self, settings: OperatorSettings, session=None, script: Script | None = None):
        super().__init__(settings, session)
        self.cfg: OperatorConfig = settings.script_operator
        self.script = script if script is not None else load_script(self.cfg.script)
        self.ticks = 0
        self.segment_index: int | None = None
        self.finished = False

    def setup(self) -> None:
        self.outs = {h: self.publisher(keys.controller_state(self.robot, h), keys.CONTROL) for h in self.script.hands}
        self.log.info("script: %d segments, %.2f s (simulated), hands %s, %.1f Hz%s", len(self.script.segments),
                      self.script.duration_s, "+".join(self.script.hands), self.cfg.rate_hz,
                      ", looping" if self.cfg.loop else "")

    def publish(self, seg: Segment | None) -> None:
        for hand, out in self.outs.items():
            f = seg.fields() if seg is not None and seg.hand == hand else neutral(hand)
            out.put(ControllerState(header=out.header(), **f))

    def loop(self) -> None:
        ends = self.script.ends()
        total = ends[-1]
        ticker = self.ticker(self.cfg.rate_hz)
        t0 = self.clock.monotonic()
        while not self.stopping():
            t = self.clock.monotonic() - t0
            if t >= total:
                if not self.cfg.loop:
                    self.finished = True
                    break
                t0 += total * int(t // total)
                t = self.clock.monotonic() - t0
            i = self.script.index_at(t, ends)
            if i is None:  # float edge at the very end
                i = len(ends) - 1
            if i != self.segment_index:
                self.segment_index = i
                seg = self.script.segments[i]
                self.log.info("segment %d/%d %s(%s, %.2f s)", i + 1, len(ends), f"{seg.label!r} " if seg.label else "",
                              seg.hand, seg.duration_s)
            self.publish(self.script.segments[i])
            self.ticks += 1
            if ticker.wait():
                break
        if self.finished:
            self.log.info("script finished after %d ticks", self.ticks)

    def teardown(self) -> None:
        if getattr(self, "outs", None):
            try:
                self.publish(None)  # release everything: the robot must not keep the last twist
            except Exception:
                self.log.exception("final neutral state not published")

    def health_extra(self):
        return {"ticks": self.ticks, "segment": -1 if self.segment_index is None else self.segment_index}, {}


def main(argv: list[str] | None = None) -> int:
    parser = settings_parser("t2h script-operator", "Scripted operator: publishes controller state from a timeline of "
                             "segments (TOML or JSON), then exits 0.", OperatorSettings, "script_operator")
    parser.add_argument("--script", help="script file (.toml or .json); same as --set script_operator.script=PATH")
    parser.add_argument("--print-script", action="store_true", help="print the script that would run (JSON) and exit")
    args = parser.parse_args(argv)
    overrides = list(args.overrides)
    if args.script:
        overrides.append(f"script_operator.script={json.dumps(args.script)}")
    try:
        settings = load_settings(OperatorSettings, args.config, overrides)
        script = load_script(settings.script_operator.script)
    except ConfigError as exc:
        parser.exit(2, f"{parser.prog}: {exc}\n")
    if settings.clock.speed != 1.0 and settings.clock.epoch_ns == 0:
        # Simulated stamps are epoch + (wall - epoch) * speed: from epoch 0 they would run off int64
        # (and disagree with every other process); the launcher gives all processes one epoch.
        parser.exit(2, f"{parser.prog}: clock.speed={settings.clock.speed:g} needs clock.epoch_ns (the shared start "
                       "of simulated time, e.g. T2H_CLOCK__EPOCH_NS=$(date +%s%N))\n")
    if args.print_config:
        print(settings.model_dump_json(indent=2))
        return 0
    if args.print_script:
        print(script.model_dump_json(indent=2))
        return 0
    setup_logging(settings.log_level)
    logging.getLogger("t2h").debug("script %s", settings.script_operator.script or "(built in)")
    return ScriptedOperator(settings, script=script).run_forever()


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
