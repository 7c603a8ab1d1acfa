"""The scripted operator's pure part (:mod:`t2h.services.command.script_operator.logic`): the script
format, its parsing, and the timeline (which segment runs when, what each hand publishes)."""
from __future__ import annotations

import json

import pytest

from t2h.services.command.script_operator.logic import (
    APP,
    DEFAULT_SCRIPT,
    Playback,
    Script,
    Segment,
    neutral,
    parse_script,
)
from t2h.services.runtime.config import ConfigError

SEGMENTS = [
    {"label": "idle", "duration_s": 0.4},
    {"label": "move", "duration_s": 0.6, "button_a": True, "linear_mps": [0.05, 0.0, -0.02]},
    {"label": "close", "duration_s": 0.5, "index_trigger": 1.0},
    {"label": "left", "duration_s": 0.5, "hand": "left", "button_b": True, "grip_trigger": 0.5,
     "thumbstick": [0.25, -0.5]},
]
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


def test_parsing_both_formats():
    s = parse_script(json.dumps(SEGMENTS), "json")  # a bare list works too
    assert s == parse_script(json.dumps({"segments": SEGMENTS}), "json")
    assert s.duration_s == pytest.approx(2.0)
    assert s.hands == ("left", "right")
    t = parse_script(TOML_SCRIPT, "toml")
    assert t.segments[0] == Segment(label="down", duration_s=0.5, button_a=True, linear_mps=(0.0, 0.0, -0.03))
    assert t.hands == ("right",)


BAD = [
    ('{"segments": [{"duration_s": 1, "linear_mps": [1, 2]}]}', "json", "linear_mps"),
    ('{"segments": [{"duration_s": 1, "linear_mps": [NaN, 0, 0]}]}', "json", "linear_mps"),
    ('{"segments": [{"duration_s": 0}]}', "json", "duration_s"),
    ('{"segments": [{"duration_s": 4000}]}', "json", "duration_s"),
    ('{"segments": [{"duration_s": 1, "thumbstick": [2, 0]}]}', "json", "thumbstick"),
    ('{"segments": []}', "json", "segments"),
    ("speed = 3\n", "toml", "unknown top-level"),
    ("[[segment]\n", "toml", "not valid TOML"),
]


@pytest.mark.parametrize("text,fmt,err", BAD)
def test_bad_scripts_are_config_errors(text, fmt, err):
    with pytest.raises(ConfigError, match=err):
        parse_script(text, fmt)


# (seconds into the script, segment running): the boundaries belong to the next segment.
TIMELINE = [(0.0, 0), (0.39, 0), (0.4, 1), (0.99, 1), (1.0, 2), (1.49, 2), (1.5, 3), (1.99, 3), (2.0, None),
            (5.0, None)]


@pytest.mark.parametrize("t,index", TIMELINE)
def test_timeline_once(t, index):
    s = Script.model_validate({"segments": SEGMENTS})
    assert s.index_at(t) == index
    assert Playback(s).at(t) == index


# Looping: the same timeline, again and again (away from the boundaries: 2.4 - 2.0 is not 0.4 in floats).
@pytest.mark.parametrize("t,index", [(2.0, 0), (2.39, 0), (2.45, 1), (3.5, 3), (4.0, 0), (101.1, 2)])
def test_timeline_looping(t, index):
    assert Playback(Script.model_validate({"segments": SEGMENTS}), loop=True).at(t) == index


def test_controls_per_hand():
    s = Script.model_validate({"segments": SEGMENTS})
    move = s.controls(1)
    assert set(move) == {"left", "right"}
    assert move["right"]["button_a"] and move["right"]["linear_mps"] == (0.05, 0.0, -0.02)
    assert move["left"] == neutral("left")  # the other hand is neutral meanwhile
    left = s.controls(3)
    assert left["right"] == neutral("right") and left["left"]["grip_trigger"] == 0.5
    assert s.controls(None) == {"left": neutral("left"), "right": neutral("right")}
    n = neutral("right")
    assert (n["button_a"], n["button_b"], n["index_trigger"], n["grip_trigger"]) == (False, False, 0.0, 0.0)
    assert n["linear_mps"] == n["angular_radps"] == (0.0, 0.0, 0.0) and n["app"] == APP


def test_builtin_script():
    labels = [seg.label for seg in DEFAULT_SCRIPT.segments]
    assert labels[0] == "settle" and "close" in labels and labels[-1] == "rest"
    assert DEFAULT_SCRIPT.hands == ("right",)
    assert DEFAULT_SCRIPT.duration_s == pytest.approx(8.7)
