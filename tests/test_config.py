"""Configuration: TOML file < environment < --set, unknown keys rejected, --help documents every option."""
from __future__ import annotations

import subprocess
import sys

import pytest

from t2h.services.haptics.config import HapticsSettings
from t2h.services.runtime.config import ConfigError, load_settings, parse_value
from t2h.services.sensor.config import SensorSettings

from .util import ROOT


def test_defaults_are_the_papers_parameters():
    s = load_settings(HapticsSettings, env={})
    h = s.haptics
    assert (h.alpha, h.n_reference, h.k_noise, h.c) == (1000.0, 10, 100, 2)
    assert s.zenoh.multicast is False


def test_precedence_file_env_set(tmp_path):
    f = tmp_path / "t2h.toml"
    f.write_text('robot = "fr3"\n[zenoh]\nmode = "client"\n[haptics]\nalpha = 10\nc = 3\n[sensor.default]\nfps = 30\n')
    s = load_settings(HapticsSettings, f, env={})
    assert (s.robot, s.zenoh.mode, s.haptics.alpha, s.haptics.c) == ("fr3", "client", 10.0, 3)
    s = load_settings(HapticsSettings, f, env={"T2H_HAPTICS__ALPHA": "20", "T2H_SENSOR__DEFAULT__FPS": "15"})
    assert s.haptics.alpha == 20.0
    s = load_settings(HapticsSettings, f, ["haptics.alpha=30", 'zenoh.connect=["tcp/10.0.0.2:7447"]'],
                      env={"T2H_HAPTICS__ALPHA": "20"})
    assert s.haptics.alpha == 30.0 and s.zenoh.connect == ["tcp/10.0.0.2:7447"]
    # the [sensor] table belongs to another service and is ignored here, but read by the sensor service
    assert load_settings(SensorSettings, f, env={}).sensor.for_sensor("left").fps == 30


@pytest.mark.parametrize("override", [
    "haptics.alpha=-1",          # out of range
    "haptics.c=0",
    "haptics.compat=fancy",     # not a choice
    "haptics.nope=1",           # unknown key
    "nope=1",
    "haptics.sensors=[]",
    'haptics.sensors=["a/b"]',
    "robot=Bad/Id",
    "missing_equals",
])
def test_bad_values_raise_config_error(override):
    with pytest.raises(ConfigError):
        load_settings(HapticsSettings, overrides=[override], env={})


def test_bad_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("this is = = not toml")
    with pytest.raises(ConfigError):
        load_settings(HapticsSettings, f, env={})
    f.write_text("unknown_top = 1\n")
    with pytest.raises(ConfigError, match="unknown key"):
        load_settings(HapticsSettings, f, env={})
    with pytest.raises(ConfigError, match="not found"):
        load_settings(HapticsSettings, tmp_path / "missing.toml", env={})


def test_parse_value():
    assert parse_value("3") == 3 and parse_value("true") is True and parse_value("[1, 2]") == [1, 2]
    assert parse_value("client") == "client" and parse_value('"x"') == "x"


@pytest.mark.parametrize("cmd, must", [
    ("haptics", ["haptics.alpha = 1000.0", "paper: 1000", "haptics.n_reference = 10", "haptics.k_noise = 100",
                 "haptics.c = 2", "[ms]", "zenoh.mode"]),
    ("sensor", ["sensor.default.fps = 60.0", "[Hz]", "sensor.default.driver", "sensor.default.crop_left_px",
                "sensor.per_sensor.<id>"]),
])
def test_help_documents_every_option(cmd, must):
    out = subprocess.run([sys.executable, "-m", "t2h", cmd, "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for text in must:
        assert text in out.stdout, text


def test_bad_option_exits_2_with_a_clear_message():
    out = subprocess.run([sys.executable, "-m", "t2h", "haptics", "--set", "haptics.alpha=-5"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "haptics.alpha" in out.stderr and "Traceback" not in out.stderr


def test_speed_without_shared_epoch_is_refused():
    from t2h.services.runtime.config import ClockConfig
    with pytest.raises(ValueError, match="epoch_ns"):
        ClockConfig(speed=4.0)
    assert ClockConfig(speed=4.0, epoch_ns=1_700_000_000_000_000_000).speed == 4.0
    assert ClockConfig().speed == 1.0


@pytest.mark.parametrize("cmd", ["router", "sensor", "haptics", "autonomy", "commander", "quest-bridge", "world",
                                 "script-operator", "sim-operator", "press"])
def test_every_option_of_every_service_is_described(cmd):
    from t2h.services.cli import COMMANDS
    assert cmd in COMMANDS
    out = subprocess.run([sys.executable, "-m", "t2h", cmd, "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    options = [line for line in out.stdout.splitlines() if line.startswith("  ") and ("  (" in line)
               and (" = " in line or "(table per id)" in line)]
    assert len(options) >= 10, out.stdout  # the shared options alone are more
    bare = [line.strip() for line in options if line.endswith(")  ")]  # "(type)" with an empty description
    assert not bare, f"{cmd}: options without a description: {bare}"


def test_help_shows_the_papers_value_in_a_column_of_its_own():
    from typing import Annotated, Literal

    from pydantic import Field

    from t2h.services.runtime.config import Frozen, _type_name, describe, paper_value

    assert paper_value("gain alpha [-] (paper: 1000)") == ("gain alpha [-]", "1000")
    assert paper_value("frames [frames] (paper: N=10)") == ("frames [frames]", "N=10")
    assert paper_value("no value here (authors: 1)") == ("no value here (authors: 1)", None)

    class Table(Frozen):
        alpha: float = Field(1000.0, description="gain alpha [-] (paper: 1000)")
        mode: Literal["a", "b"] = Field("a", description="a mode")
        corner: tuple[Annotated[float, Field(allow_inf_nan=False)], float] = Field((0.0, 1.0), description="a corner [m]")

    lines = describe(Table, prefix="t.")
    alpha = next(x for x in lines if x.strip().startswith("t.alpha"))
    mode = next(x for x in lines if x.strip().startswith("t.mode"))
    assert "paper: 1000" in alpha and "(paper" not in alpha
    assert alpha.index("(float)") == mode.index("('a'|'b')")  # the paper column keeps the rest aligned
    assert _type_name(Table.model_fields["corner"].annotation) == "tuple[float, float]"  # no FieldInfo reprs
    assert _type_name(float | None) == "float | None"
