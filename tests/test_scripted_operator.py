"""``t2h script-operator``: the scripted operator, as a real process over a real Zenoh router."""
from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState
from t2h.services.command.script_operator import service as scripted
from t2h.services.command.script_operator.logic import DEFAULT_SCRIPT, load_script

from .util import ROOT, T2H, Collector, Proc, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
ROBOT = "panda"
WAIT = 20.0
RUN = 60.0  # a whole short run, process start included, on a loaded machine

SCRIPT = {"segments": [
    {"label": "idle", "duration_s": 0.4},
    {"label": "move", "duration_s": 0.6, "button_a": True, "linear_mps": [0.05, 0.0, -0.02],
     "angular_radps": [0.0, 0.0, 0.5]},
    {"label": "close", "duration_s": 0.5, "index_trigger": 1.0},
    {"label": "left", "duration_s": 0.5, "hand": "left", "button_b": True, "grip_trigger": 0.5,
     "thumbstick": [0.25, -0.5]},
]}
TOML_SCRIPT = """
[[segment]]
label = "down"
duration_s = 0.5
button_a = true
linear_mps = [0.0, 0.0, -0.03]

[[segment]]
duration_s = 0.5
grip_trigger = 1.0
"""


@pytest.fixture
def states(zsession):
    s = {h: Collector(zsession, keys.controller_state(ROBOT, h), ControllerState) for h in ("left", "right")}
    yield s
    for v in s.values():
        v.close()


def operator(router, tmp_path, *sets, script=None, name="script_operator"):
    args = ["script-operator", "--set", f'zenoh.connect=["{router}"]']
    if script is not None:
        args += ["--script", str(script)]
    for s in sets:
        args += ["--set", s]
    return Proc(args, log_path=tmp_path / f"{name}.log")


def by_label(msgs, **match):
    return [m for m in msgs if all(getattr(m, k) == v for k, v in match.items())]


def test_script_runs_at_the_rate_then_exits_0_with_a_neutral_state(router, zsession, states, tmp_path):
    path = tmp_path / "script.json"
    path.write_text(json.dumps(SCRIPT))
    t0 = time.monotonic()
    p = operator(router, tmp_path, "script_operator.rate_hz=50", script=path)
    try:
        rc = p.p.wait(RUN)
    finally:
        p.stop()
    wall = time.monotonic() - t0
    assert rc == 0, p.output()
    right, left = states["right"].msgs(), states["left"].msgs()
    # the segments, in order, on the right hand
    moving = by_label(right, button_a=True)
    assert moving and all(m.linear_mps == (0.05, 0.0, -0.02) and m.angular_radps == (0.0, 0.0, 0.5) for m in moving)
    closing = by_label(right, index_trigger=1.0)
    assert closing and closing[0].header.seq > moving[-1].header.seq
    assert all(m.app == "scripted" and m.header.source == "script_operator" for m in right)
    # the left segment: the left hand acts while the right is neutral
    acting = by_label(left, button_b=True)
    assert acting and acting[0].grip_trigger == 0.5 and acting[0].thumbstick == (0.25, -0.5)
    assert not by_label(left, button_a=True) and not by_label(left[: len(left) // 2], button_b=True)
    # both hands end neutral
    for msgs in (right, left):
        last = msgs[-1]
        assert (last.button_a, last.button_b, last.index_trigger, last.grip_trigger) == (False, False, 0.0, 0.0)
        assert last.linear_mps == (0.0, 0.0, 0.0) and last.angular_radps == (0.0, 0.0, 0.0)
    # rate and duration on the (real-time) clock: 2.0 s of script at 50 Hz per hand
    stamps = [m.header.stamp_ns for m in right]
    span = (stamps[-1] - stamps[0]) / 1e9
    assert 1.8 <= span <= 2.6, span
    rate = (len(right) - 1) / span
    # never faster than asked; slower only if the process is starved (the ticker skips missed ticks)
    assert 30 <= rate <= 52, rate
    seconds_moving = (moving[-1].header.stamp_ns - moving[0].header.stamp_ns) / 1e9
    assert 0.45 <= seconds_moving <= 0.9, seconds_moving
    out = p.output()
    assert "script finished" in out and "Traceback" not in out
    print(f"rate {rate:.1f} Hz over {span:.2f} s of script; process {wall:.2f} s")


def test_speed_factor_scales_rate_and_durations(router, zsession, states, tmp_path):
    path = tmp_path / "script.toml"
    path.write_text(TOML_SCRIPT)
    t0 = time.monotonic()
    p = operator(router, tmp_path, "clock.speed=4", f"clock.epoch_ns={time.time_ns()}", "script_operator.rate_hz=20",
                 script=path)
    try:
        rc = p.p.wait(RUN)
    finally:
        p.stop()
    assert rc == 0, p.output()
    right = states["right"].msgs()
    assert not states["left"].msgs(), "a hand the script never names is not published"
    down = by_label(right, button_a=True)
    assert down and down[0].linear_mps == (0.0, 0.0, -0.03)
    assert by_label(right, grip_trigger=1.0)
    # measured on the operator's own (simulated) stamps, not on arrival: the final neutral state
    # (published on exit) is left out
    loop_states = right[:-1]
    sim_span = (loop_states[-1].header.stamp_ns - loop_states[0].header.stamp_ns) / 1e9
    sim_rate = (len(loop_states) - 1) / sim_span
    # 1 s of script at 20 Hz simulated = 0.25 s of wall time at 80 Hz
    assert 0.85 <= sim_span <= 1.3, sim_span
    assert 12 <= sim_rate <= 22, sim_rate
    wall_s = time.monotonic() - t0
    print(f"speed 4: script 1 s simulated in {sim_span / 4:.3f} s of wall time at {sim_rate * 4:.1f} Hz (wall); "
          f"process {wall_s:.2f} s")


def test_sigterm_stops_cleanly_with_everything_released(router, zsession, states, tmp_path):
    path = tmp_path / "long.json"
    path.write_text(json.dumps([{"duration_s": 60.0, "button_a": True, "linear_mps": [0.1, 0.0, 0.0]}]))
    p = operator(router, tmp_path, script=path)
    try:
        wait_until(lambda: len(states["right"].items) >= 20, RUN, what="states")
        alive = keys.alive_service(ROBOT, "script_operator")
        assert list(zsession.liveliness().get(alive))
        assert p.stop(signal.SIGTERM, timeout=RUN) == 0
    finally:
        p.stop()
    last = wait_until(lambda: (lambda m: m if not m.button_a else None)(states["right"].msgs()[-1]), WAIT,
                      what="a neutral state after SIGTERM")
    assert last.linear_mps == (0.0, 0.0, 0.0)
    assert all(m.button_a for m in states["right"].msgs()[:-1])
    out = p.output()
    assert "received SIGTERM" in out and "script finished" not in out and "Traceback" not in out
    wait_until(lambda: not list(zsession.liveliness().get(keys.alive_service(ROBOT, "script_operator"))), WAIT,
               what="token gone")


def test_builtin_script_and_loop(router, zsession, states, tmp_path):
    p = operator(router, tmp_path, "clock.speed=20", f"clock.epoch_ns={time.time_ns()}", "script_operator.loop=true")
    try:
        total = DEFAULT_SCRIPT.duration_s
        # at speed 20 one pass takes total/20 s of wall time; wait for two passes worth of states
        wait_until(lambda: len([m for m in states["right"].msgs() if m.grip_trigger == 1.0]) >= 2
                   and (states["right"].msgs()[-1].header.stamp_ns - states["right"].msgs()[0].header.stamp_ns) / 1e9
                   > 2 * total, RUN, what="two passes of the built-in script")
        assert p.alive(), "loop=true keeps going"
    finally:
        assert p.stop(timeout=RUN) == 0
    right = states["right"].msgs()
    assert by_label(right, index_trigger=1.0) and by_label(right, button_a=True)
    assert any(m.linear_mps[2] < 0 for m in right) and any(m.linear_mps[2] > 0 for m in right)


def test_bad_scripts_exit_2_with_a_plain_message(tmp_path, capsys):
    # in-process through the real command-line entry point; one of them also as a process below
    cases = [
        ('{"segments": [{"duration_s": -1}]}', ".json", "duration_s"),
        ('{"segments": [{"duration_s": 1, "hnad": "left"}]}', ".json", "hnad"),
        ('{"segments": [{"duration_s": 1, "hand": "middle"}]}', ".json", "hand"),
        ('{"segments": [{"duration_s": 1, "index_trigger": 2}]}', ".json", "index_trigger"),
        ('{"segments": []}', ".json", "segments"),
        ('{"segments": [', ".json", "not valid JSON"),
        ("[[segment]]\nduration_s = 'x'\n", ".toml", "duration_s"),
        ("speed = 3\n", ".toml", "unknown top-level"),
        ("[[segment]\n", ".toml", "not valid TOML"),
    ]
    for i, (text, suffix, err) in enumerate(cases):
        path = tmp_path / f"bad{i}{suffix}"
        path.write_text(text)
        with pytest.raises(SystemExit) as exc:
            scripted.main(["--script", str(path)])
        assert exc.value.code == 2, text
        stderr = capsys.readouterr().err
        assert err in stderr and str(path) in stderr, (text, stderr)
    with pytest.raises(SystemExit) as exc:
        scripted.main(["--set", f'script_operator.script="{tmp_path / "nope.toml"}"'])
    assert exc.value.code == 2 and "nope.toml" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        scripted.main(["--set", "clock.speed=4"])
    assert exc.value.code == 2 and "epoch_ns" in capsys.readouterr().err


def test_bad_script_as_a_process(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"segments": [{"duration_s": 1, "hnad": "left"}]}')
    r = subprocess.run(T2H + ["script-operator", "--script", str(path)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "hnad" in r.stderr and "Traceback" not in r.stderr


def test_print_script_round_trips(tmp_path, capsys):
    assert scripted.main(["--print-script"]) == 0
    path = tmp_path / "default.json"
    path.write_text(capsys.readouterr().out)
    assert load_script(path) == DEFAULT_SCRIPT
    assert load_script(None) is DEFAULT_SCRIPT
