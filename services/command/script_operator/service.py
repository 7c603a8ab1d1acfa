"""``t2h script-operator``: a scripted operator that publishes the same controller state as the Quest bridge.

For the demo, the autonomy experiment and tests: instead of a person with a headset, a timeline of
segments (:mod:`.logic`: the script format, parsing, the timeline) drives
``t2h/<robot>/operator/<hand>/controller`` (:class:`~schemas.messages.ControllerState`, robot frame,
i.e. what the bridge publishes *after* its axis map) at ``script_operator.rate_hz`` on the shared
clock (``clock.speed`` scales the rate and every duration). The process exits 0 when the script
ends (after one neutral state per hand: buttons released, triggers at 0, zero twist), and publishes
that same neutral state when stopped by SIGINT/SIGTERM. This module is the Zenoh wiring and the
command line.
"""
from __future__ import annotations

import json
import logging

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState
from t2h.services.runtime.cli import settings_parser, setup_logging
from t2h.services.runtime.config import ConfigError, load_settings
from t2h.services.runtime.service import Service

from .config import ScriptOperatorConfig, ScriptOperatorSettings
from .logic import Playback, Script, load_script


class ScriptedOperator(Service):
    name = "script-operator"

    def __init__(self, settings: ScriptOperatorSettings, session=None, script: Script | None = None):
        super().__init__(settings, session)
        self.cfg: ScriptOperatorConfig = settings.script_operator
        self.script = script if script is not None else load_script(self.cfg.script)
        self.ticks = 0
        self.segment_index: int | None = None
        self.finished = False

    def setup(self) -> None:
        self.outs = {h: self.publisher(keys.controller_state(self.robot, h), keys.CONTROL) for h in self.script.hands}
        self.log.info("script: %d segments, %.2f s (simulated), hands %s, %.1f Hz%s", len(self.script.segments),
                      self.script.duration_s, "+".join(self.script.hands), self.cfg.rate_hz,
                      ", looping" if self.cfg.loop else "")

    def publish(self, index: int | None) -> None:
        for hand, fields in self.script.controls(index).items():
            out = self.outs[hand]
            out.put(ControllerState(header=out.header(), **fields))

    def loop(self) -> None:
        playback = Playback(self.script, self.cfg.loop)
        n = len(self.script.segments)
        ticker = self.ticker(self.cfg.rate_hz)
        t0 = self.clock.monotonic()
        while not self.stopping():
            i = playback.at(self.clock.monotonic() - t0)
            if i is None:
                self.finished = True
                break
            if i != self.segment_index:
                self.segment_index = i
                seg = self.script.segments[i]
                self.log.info("segment %d/%d %s(%s, %.2f s)", i + 1, n, f"{seg.label!r} " if seg.label else "",
                              seg.hand, seg.duration_s)
            self.publish(i)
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
                             "segments (TOML or JSON), then exits 0.", ScriptOperatorSettings, "script_operator")
    parser.add_argument("--script", help="script file (.toml or .json); same as --set script_operator.script=PATH")
    parser.add_argument("--print-script", action="store_true", help="print the script that would run (JSON) and exit")
    args = parser.parse_args(argv)
    overrides = list(args.overrides)
    if args.script:
        overrides.append(f"script_operator.script={json.dumps(args.script)}")
    try:
        settings = load_settings(ScriptOperatorSettings, args.config, overrides)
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
