"""Command output quoted in docs/ is what the commands print today.

A quoted output is marked in the Markdown by a comment naming the command (the arguments after
``t2h``); the fenced block right after it is that command's output::

    <!-- t2h-output: autonomy --help | autonomy. -->
    ```text
    ...
    ```

``| text``: only the output lines whose text (indentation stripped) starts with ``text`` (one
table of ``--help``); ``§ header``: from the line ``header`` to the next blank line (an argparse
section such as ``options:``). ``t2h sensor --list`` is run on a fake DIGIT tree (two DIGITs), so
no hardware is needed. ``--help`` is rendered at 100 columns.

Outputs that need running services (``<!-- t2h-output-live: calibrate -->``, ``autonomy disable``)
are checked against the real commands talking to real services started here, digits masked (the
noise thresholds and times differ from run to run).

``make docs`` rewrites every ``t2h-output`` block from the commands (``python -m tests.test_cli_docs
--write``); this test fails when a block differs from what the command prints.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from .util import ROOT, T2H, wait_until

DOCS = ROOT / "docs"
MARK = re.compile(r"<!-- t2h-output(?P<live>-live)?: (?P<spec>.*?) -->\n```(?P<lang>\w*)\n(?P<body>.*?)```", re.S)


def _fake_digits(root: Path) -> tuple[str, str]:
    """sysfs + udev (the udev way only) of two DIGITs, each a capture and a metadata node."""
    sys_cls, udev = root / "sys" / "class" / "video4linux", root / "udev" / "data"
    udev.mkdir(parents=True)
    for serial, first in (("D20001", 0), ("D20002", 2)):
        for n, index in ((first, 0), (first + 1, 1)):
            node = sys_cls / f"video{n}"
            node.mkdir(parents=True)
            (node / "name").write_text("DIGIT: DIGIT\n")
            (node / "index").write_text(f"{index}\n")
            (node / "uevent").write_text(f"MAJOR=81\nMINOR={n}\nDEVNAME=video{n}\n")
            caps = ":capture:" if index == 0 else ":"
            (udev / f"c81:{n}").write_text(f"E:ID_VENDOR_ID=2833\nE:ID_MODEL_ID=0209\nE:ID_MODEL=DIGIT\n"
                                           f"E:ID_SERIAL_SHORT={serial}\nE:ID_V4L_CAPABILITIES={caps}\n"
                                           f"S:v4l/by-id/usb-DIGIT_{serial}-video-index{index}\n")
    return str(root / "sys"), str(root / "udev")


def render(spec: str) -> str:
    """What ``t2h <spec>`` prints, filtered as the spec says (see the module docstring)."""
    cmd, _, filt = spec.partition(" | ")
    cmd, _, section = cmd.partition(" § ")
    argv = cmd.split()
    env = dict(os.environ, COLUMNS="100")
    with tempfile.TemporaryDirectory() as tmp:
        if argv[:2] == ["sensor", "--list"]:
            sysfs, udev = _fake_digits(Path(tmp))
            argv += ["--sysfs", sysfs, "--udev", udev]
        r = subprocess.run(T2H + argv, cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, (spec, r.stderr)
    lines = r.stdout.splitlines()
    if section:
        start = lines.index(section.strip())
        end = next((i for i in range(start, len(lines)) if not lines[i].strip()), len(lines))
        lines = lines[start:end]
    if filt:
        lines = [line for line in lines if line.strip().startswith(filt.strip())]
    return "\n".join(lines) + "\n"


def quoted() -> list[tuple[Path, re.Match]]:
    return [(p, m) for p in sorted(DOCS.glob("*.md")) for m in MARK.finditer(p.read_text())]


def write_docs() -> list[str]:
    """Rewrite every ``t2h-output`` block from its command; the blocks that changed."""
    changed = []
    for path in sorted(DOCS.glob("*.md")):
        text = path.read_text()

        def fresh(m: re.Match) -> str:
            if m.group("live"):
                return m.group(0)
            body = render(m.group("spec"))
            if body != m.group("body"):
                changed.append(f"{path.name}: t2h {m.group('spec')}")
            return f"<!-- t2h-output: {m.group('spec')} -->\n```{m.group('lang')}\n{body}```"

        new = MARK.sub(fresh, text)
        if new != text:
            path.write_text(new)
    return changed


def test_quoted_outputs_are_what_the_commands_print():
    blocks = [(p, m) for p, m in quoted() if not m.group("live")]
    assert len(blocks) >= 5, "docs/ should quote --help tables and t2h sensor --list"
    stale = [f"{p.name}: t2h {m.group('spec')}" for p, m in blocks if render(m.group("spec")) != m.group("body")]
    assert not stale, f"quoted outputs differ from the commands (run `make docs`): {stale}"


def mask(text: str) -> str:
    """Digits masked: what varies from run to run (noise thresholds, ids, counts)."""
    return re.sub(r"\d+(\.\d+)?", "#", text.strip())


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_quoted_live_outputs_are_what_the_commands_print(router, make_settings):
    from t2h.services.autonomy.config import AutonomySettings
    from t2h.services.autonomy.service import AutonomyService
    from t2h.services.haptics.config import HapticsSettings
    from t2h.services.haptics.service import HapticsService
    from t2h.services.sensor.config import SensorSettings
    from t2h.services.sensor.service import SensorService

    live = {m.group("spec"): m.group("body") for _, m in quoted() if m.group("live")}
    assert {"calibrate", "autonomy disable"} <= set(live), live
    services = [SensorService(make_settings(SensorSettings)).start(),
                HapticsService(make_settings(HapticsSettings)).start(),
                AutonomyService(make_settings(AutonomySettings)).start()]
    try:
        conn = f'zenoh.connect=["{router}"]'

        def run(*args: str) -> subprocess.CompletedProcess:
            return subprocess.run(T2H + [*args, "--set", conn], cwd=ROOT, capture_output=True, text=True, timeout=60)

        out = wait_until(lambda: (r := run("calibrate", "--quiet")).returncode == 0 and r, timeout=60,
                         what="a calibration")
        assert mask(out.stdout) == mask(live["calibrate"]), (out.stdout, live["calibrate"])
        out = run("autonomy", "disable")
        assert out.returncode == 0, out.stderr
        assert mask(out.stdout) == mask(live["autonomy disable"]), (out.stdout, live["autonomy disable"])
    finally:
        for s in reversed(services):
            s.stop()


if __name__ == "__main__":
    if "--write" in sys.argv[1:]:
        done = write_docs()
        print("\n".join(f"updated {c}" for c in done) or "docs: every quoted output is current")
    else:
        print("usage: python -m tests.test_cli_docs --write   (rewrites the quoted outputs in docs/)")
