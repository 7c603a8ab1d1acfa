"""The ``t2h`` command as a user meets it, run as real subprocesses: ``--help`` of every command, ``--version``,
errors a user can act on (one line, no Rust source paths, no Python reprs, bad static configuration
exits 2 before connecting to anything), ``t2h sensor --list``, the paper's values in ``--help``."""
from __future__ import annotations

import os
import re
import subprocess
import time
from pathlib import Path

import pytest

from t2h.services.cli import COMMANDS

from .util import ROOT, T2H, free_port

#: A port nothing listens on: a command that tried to connect would wait or fail on it.
NOWHERE = f'zenoh.connect=["tcp/127.0.0.1:{free_port()}"]'


def t2h(*args: str, timeout: float = 60.0, env: dict | None = None) -> subprocess.CompletedProcess:
    full = dict(os.environ)
    full.update(env or {})
    return subprocess.run(T2H + list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=full)


def assert_plain(text: str) -> None:
    """What a user reads: no traceback, no Rust source location, no Python object reprs."""
    assert "Traceback" not in text, text
    assert not re.search(r"\.rs:\d+", text), text
    assert not re.search(r"\b[A-Z][A-Za-z]+\([a-z_]+=", text), text  # e.g. RobotState(header=...)
    assert "{'" not in text, text  # a raw dict


def run_all(argvs: dict[str, list[str]], timeout: float = 120.0) -> dict[str, tuple[int, str, str]]:
    """Run several ``t2h`` commands at once: name -> (exit code, stdout, stderr)."""
    procs = {n: subprocess.Popen(T2H + a, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for n, a in argvs.items()}
    out = {}
    for n, p in procs.items():
        o, e = p.communicate(timeout=timeout)
        out[n] = (p.returncode, o, e)
    return out


@pytest.fixture(scope="module")
def helps() -> dict[str, tuple[int, str, str]]:
    """``t2h <command> --help`` of every command of services/cli.py."""
    return run_all({name: [name, "--help"] for name in COMMANDS})


def test_every_command_has_help(helps):
    assert set(helps) == set(COMMANDS)
    for name, (code, out, err) in helps.items():
        assert code == 0, (name, err)
        assert out.startswith(f"usage: t2h {name}"), (name, out[:200])
        assert_plain(out + err)


def test_help_examples_are_accepted_and_show_the_papers_values(helps):
    examples = {}
    for name, (_, out, _) in helps.items():
        if "--print-config" not in out:
            continue  # not a settings-driven command
        m = re.search(r"e\.g\.\s+--set\s+(\S+)", out)
        assert m, (name, out[:600])
        examples[name] = [name, "--print-config", "--set", m.group(1)]
    assert {"sensor", "haptics", "autonomy", "commander", "router", "health"} <= set(examples)
    for name, (code, _, err) in run_all(examples).items():
        assert code == 0, (name, examples[name], err)  # its own example is valid
    haptics = helps["haptics"][1]
    assert "the paper's value where it gives one" in haptics
    alpha = next(line for line in haptics.splitlines() if line.strip().startswith("haptics.alpha ="))
    assert "paper: 1000" in alpha and "(paper" not in alpha  # a column of its own, not buried in the text
    autonomy = helps["autonomy"][1]
    assert re.search(r"autonomy\.eps_t = 0\.01\s+paper: 0\.01", autonomy), autonomy
    assert re.search(r"autonomy\.delta_s_m = 0\.001\s+paper: 0\.001", autonomy), autonomy
    commander = helps["commander"][1]
    assert re.search(r"close_speed_mps = 0\.005\s+paper: 0\.005", commander), commander
    assert "paper: 3 experienced, 2 non-experienced" in " ".join(helps["experiment"][1].split())


def test_version_and_unknown_command():
    from t2h import __version__

    r = t2h("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"t2h {__version__}"
    bad = t2h("frobnicate")
    assert bad.returncode == 2 and "unknown command" in bad.stderr and "commands:" in bad.stderr
    keys_help = t2h("keys", "--help")
    assert keys_help.returncode == 0 and "| key |" not in keys_help.stdout  # help, not the table


@pytest.mark.parametrize("sets, says", [
    (["sensor.default.driver=replay", 'sensor.default.path="/nonexistent/recording"'],
     "the replay folder /nonexistent/recording does not exist"),
    (["sensor.default.driver=digit", 'sensor.default.device="video2"'], "expected a device path such as /dev/video2"),
    (["sensor.default.driver=uvc", 'sensor.default.device="no_such_clip.mp4"'],
     "neither a device (/dev/videoN, a /dev/v4l/by-id/... link, an index) nor an existing video file"),
])
def test_bad_static_sensor_configuration_exits_2_with_one_line_before_connecting(sets, says):
    t0 = time.monotonic()
    r = t2h("sensor", "--set", NOWHERE, *[a for s in sets for a in ("--set", s)], timeout=60)
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and says in lines[0] and lines[0].startswith("t2h sensor: "), r.stderr
    assert "waiting for a Zenoh router" not in r.stderr  # it never got that far
    assert time.monotonic() - t0 < 30
    assert_plain(r.stderr)


def test_a_recording_folder_without_an_index_is_a_static_error(tmp_path):
    (tmp_path / "frames").mkdir()
    r = t2h("sensor", "--set", NOWHERE, "--set", "sensor.default.driver=replay",
            "--set", f'sensor.default.path="{tmp_path / "frames"}"')
    assert r.returncode == 2 and "not a recording (no index.csv)" in r.stderr, r.stderr


def test_a_digit_not_plugged_in_is_reported_at_once_and_retried():
    p = subprocess.Popen(T2H + ["sensor", "--set", NOWHERE, "--set", "sensor.default.driver=digit",
                                "--set", 'sensor.per_sensor.left.serial="D99991"',
                                "--set", 'sensor.per_sensor.right.serial="D99992"'],
                         cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        first = p.stderr.readline()
        second = p.stderr.readline()
        assert "no DIGIT with serial D99991 connected (DIGITs found: none); waiting for it to be plugged in" in first
        assert "D99992" in second
        assert p.poll() is None  # it keeps running (and retrying) rather than exiting
    finally:
        p.terminate()
        p.communicate(timeout=20)  # drains and closes the pipe


def _fake_digit_tree(root: Path) -> tuple[str, str]:
    """sysfs + udev of one DIGIT (capture node video0, metadata node video1), the udev way only."""
    sys_cls, udev = root / "sys" / "class" / "video4linux", root / "udev" / "data"
    for n, index in ((0, 0), (1, 1)):
        node = sys_cls / f"video{n}"
        node.mkdir(parents=True)
        (node / "name").write_text("DIGIT: DIGIT\n")
        (node / "index").write_text(f"{index}\n")
        (node / "uevent").write_text(f"MAJOR=81\nMINOR={n}\nDEVNAME=video{n}\n")
        udev.mkdir(parents=True, exist_ok=True)
        caps = ":capture:" if index == 0 else ":"
        (udev / f"c81:{n}").write_text(f"E:ID_VENDOR_ID=2833\nE:ID_MODEL_ID=0209\nE:ID_MODEL=DIGIT\n"
                                       f"E:ID_SERIAL_SHORT=D20577\nE:ID_V4L_CAPABILITIES={caps}\n"
                                       f"S:v4l/by-id/usb-DIGIT_D20577-video-index{index}\n")
    return str(root / "sys"), str(root / "udev")


def test_sensor_list_shows_connected_digits(tmp_path):
    sysfs, udev = _fake_digit_tree(tmp_path)
    r = t2h("sensor", "--list", "--sysfs", sysfs, "--udev", udev)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 1, r.stdout  # the metadata node is not a sensor
    assert "serial=D20577" in lines[0] and "/dev/video0" in lines[0]
    assert "QVGA 320x240 at 60/30 fps" in lines[0] and "VGA 640x480 at 30/15 fps" in lines[0]
    none = t2h("sensor", "--list", "--sysfs", str(tmp_path / "empty"), "--udev", str(tmp_path / "empty"))
    assert none.returncode == 1 and "no DIGIT found" in none.stderr
    assert "--list" in t2h("sensor", "--help").stdout  # and says so in its help


def test_one_shot_commands_say_plainly_that_no_router_answers():
    for args in (["health", "--timeout", "1"], ["calibrate", "--timeout", "1"], ["autonomy", "status"],
                 ["commander", "estop", "--timeout-s", "1"]):
        r = t2h(*args, "--set", NOWHERE)
        assert r.returncode == 1, (args, r.stderr)
        assert "cannot reach a router at tcp/127.0.0.1:" in r.stderr and "no answer within" in r.stderr, r.stderr
        assert_plain(r.stderr)


def test_bad_values_are_said_without_python_reprs():
    r = t2h("haptics", "--set", "haptics.alpha=abc")
    assert r.returncode == 2 and 'haptics.alpha: Input should be a valid number' in r.stderr, r.stderr
    assert '(got "abc")' in r.stderr
    r = t2h("haptics", "--set", "nope.x=1")
    assert r.returncode == 2 and "unknown key" in r.stderr
    assert_plain(r.stderr)


def test_broken_pipe_is_not_an_error():
    p = subprocess.Popen(T2H + ["keys"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader went away before anything was written
    _, err = p.communicate(timeout=60)
    assert b"Traceback" not in err and p.returncode == 0

