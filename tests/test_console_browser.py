"""The console page in a real browser (Debian's headless Chromium, driven by Playwright) against the
simulated system running as processes on a loopback router: sim sensors, haptics, autonomy, the
kinematic commander, the world (the plum between open fingers) and the console.

In order: the page loads and goes live; the tactile images update (two screenshots differ); the plot
moves when the test's operator squeezes the plum; the E-stop button latches the commander's E-stop
(robot state says so) and a confirmed reset releases it; a SIGKILLed haptics process shows as dead
within 2 s; a stalled and then a stopped console make the page say it lost its connection (the
E-stop button says it cannot reach the robot), and the page comes back by itself. Screenshots and
the measured figures land in out/console/.
"""
from __future__ import annotations

import json
import signal
import time

import pytest
from playwright.sync_api import sync_playwright

from t2h.schemas import keys
from t2h.schemas.messages import HapticFeedback, RobotState, VariationImage

from .util import (
    ROOT,
    Collector,
    Operator,
    SimStack,
    chromium,
    commander_has_stream,
    free_port,
    wait_until,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

OUT = ROOT / "out" / "console"
FIGURES: dict[str, float] = {}


def record(name: str, value: float) -> None:
    FIGURES[name] = round(value, 3)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "browser_figures.json").write_text(json.dumps(FIGURES, indent=2) + "\n")


class System(SimStack):
    """The simulated system with the autonomy and the console, as processes (each stopped by its own PID)."""

    def __init__(self, tmp):
        self.console_port = free_port()
        super().__init__(tmp, {"autonomy": ["autonomy"],
                               "console": ["console", "--set", f"console.port={self.console_port}"]})

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.console_port}/"


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    s = System(tmp_path_factory.mktemp("console_system"))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def page(system, tmp_path_factory):
    with sync_playwright() as p:
        ctx = chromium(p, tmp_path_factory.mktemp("chromium_profile"))
        try:
            pg = ctx.new_page()
            errors: list[str] = []
            pg.on("pageerror", lambda e: errors.append(str(e)))
            pg.on("console", lambda m: print(f"{time.monotonic():.3f} page console: {m.text}"))
            t0 = time.monotonic()
            wait_until(lambda: system.procs["console"].output().count("console at http"), timeout=30,
                       what="the console serving")
            pg.goto(system.url)
            wait_js(pg, "document.getElementById('conn').textContent === 'live'", timeout_ms=30_000)
            record("page_live_after_s", time.monotonic() - t0)
            yield pg
        finally:
            ctx.close()
    assert not errors, f"script errors on the page: {errors}"


def wait_js(page, expr: str, timeout_ms: float, what: str = ""):
    """Poll a JavaScript expression until it is truthy. (Playwright's wait_for_function polls with eval,
    which the page's Content-Security-Policy forbids, as it should.)"""
    return wait_until(lambda: page.evaluate(expr), timeout=timeout_ms / 1000, interval=0.02, what=what or expr)


def test_page_loads_and_shows_every_service_alive(page, system):
    expected = ("sensor", "haptics", "autonomy", "commander", "world", "console")
    for s in expected:
        page.wait_for_selector(f'#svc-{s}-{s}[data-status="alive"]', timeout=40_000)
    wait_js(page, "document.getElementById('cal-state').textContent === 'calibrated'", timeout_ms=40_000)
    assert page.inner_text("#robot-mode") in ("idle", "watchdog")
    assert float(page.inner_text("#robot-width")) == pytest.approx(1000 * system.start_width_m, abs=0.2)
    assert "E-STOP" in page.inner_text("#estop") and page.get_attribute("#estop", "data-state") == "armed"
    assert page.is_disabled("#estop-reset")  # nothing to reset
    # the latency figures the services measure are on the page
    wait_js(page, "document.querySelector('#svc-haptics-haptics td.lat').textContent"
                           ".includes('frame_to_feedback')", timeout_ms=10_000)


def test_the_page_updates_at_its_rates(page):
    n0, i0 = int(page.get_attribute("body", "data-states")), int(page.get_attribute("#img-left-frame", "data-updates"))
    time.sleep(3.0)
    n1, i1 = int(page.get_attribute("body", "data-states")), int(page.get_attribute("#img-left-frame", "data-updates"))
    record("state_rate_hz", (n1 - n0) / 3.0)
    record("image_rate_hz", (i1 - i0) / 3.0)
    assert (n1 - n0) / 3.0 >= 5.0  # 10 Hz asked; a loaded 2-core machine may lose some
    assert (i1 - i0) / 3.0 >= 2.0  # 4 Hz asked


def test_tactile_images_update(page):
    shots = []
    for _ in range(2):
        n = int(page.get_attribute("#img-left-frame", "data-updates"))
        wait_js(page, f"Number(document.getElementById('img-left-frame').dataset.updates) > {n}",
                               timeout_ms=5000)
        shots.append(page.locator("#img-left-frame img").screenshot())
    assert shots[0] != shots[1]  # the gel's sensor noise changes every frame
    assert page.is_visible("#img-right-frame img")


def test_variation_slots_show_what_the_haptics_service_publishes(page, system):
    """Algorithm 1's binary images come from the haptics service (on request: while a page is open);
    the page shows them when they are published, and says "not available" when they are not."""
    seen = Collector(system.session, keys.tactile_variation("panda", "*"), VariationImage, keep=4)
    try:
        time.sleep(2.0)
        published = seen.count() > 0
    finally:
        seen.close()
    available = page.get_attribute("#img-left-variation", "data-available")
    assert available == ("1" if published else "0")
    if not published:
        assert page.inner_text("#img-left-variation .na").startswith("not available")


def test_the_plot_moves_when_the_operator_squeezes_the_plum(page, system):
    robot = Collector(system.session, keys.robot_state("panda"), RobotState, keep=50)
    feedback = Collector(system.session, keys.haptic_feedback("panda"), HapticFeedback, keep=50)
    op = Operator(system.session)
    try:
        wait_js(page, "Number(document.getElementById('plot').dataset.fmax) < 0.05", timeout_ms=20_000)
        before = page.locator("#plot").screenshot()
        commander_has_stream(robot)
        op.set(index_trigger=1.0)
        t0 = time.monotonic()
        wait_js(page, "Number(document.getElementById('plot').dataset.fmax) > 0.2", timeout_ms=30_000)
        record("squeeze_to_plot_s", time.monotonic() - t0)
        after = page.locator("#plot").screenshot()
        assert before != after
        # what Zenoh carried, not just the page (the test's own subscriber may lag the page's stream)
        wait_until(lambda: any(m.amplitude > 0.2 for m in feedback.msgs()), timeout=10, what="the feedback on Zenoh")
        # the robot's width comes on a stream of its own, which may lag the feedback's
        wait_js(page, f"Number(document.getElementById('robot-width').textContent) < {1000 * system.start_width_m - 1.0}",
                timeout_ms=10_000)
        time.sleep(1.0)  # a second of the squeeze on the plot
        OUT.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(OUT / "console.png"), full_page=True)
        op.set(index_trigger=0.0)
    finally:
        op.close()
        robot.close()
        feedback.close()


def test_estop_latches_the_arm_and_a_confirmed_reset_releases_it(page, system):
    robot = Collector(system.session, keys.robot_state("panda"), RobotState, keep=200, clock=time.time)
    try:
        wait_until(lambda: (s := robot.last()) is not None and not s.estop, what="robot state without E-stop")
        page.click("#estop")
        wait_until(lambda: (s := robot.last()) is not None and s.estop and s.mode == "estop", timeout=10,
                   what="the commander's E-stop latched")
        # from the page sending the command (its click handler) to the first robot state saying E-stop
        sent_s = json.loads(page.get_attribute("body", "data-sent-at"))["estop"] / 1000
        latched_at = robot.first_since(sent_s, lambda s: s.estop)[0]
        record("estop_sent_to_robot_state_s", latched_at - sent_s)
        page.wait_for_selector('#estop[data-state="latched"]', timeout=5000)
        assert "E-STOP ENGAGED" in page.inner_text("#estop")
        wait_js(page, "document.getElementById('robot-mode').textContent === 'E-STOP'", timeout_ms=3000)
        page.screenshot(path=str(OUT / "console_estop.png"), full_page=True)
        # the reset is deliberate: the first click only asks for a confirmation
        page.click("#estop-reset")
        page.wait_for_selector("#reset-confirm", state="visible", timeout=10_000)
        time.sleep(0.5)
        assert robot.last().estop  # still latched: nothing was confirmed
        page.click("#reset-cancel")
        assert page.is_hidden("#reset-confirm")
        page.click("#estop-reset")
        page.click("#reset-confirm")
        wait_until(lambda: not robot.last().estop and robot.last().mode != "estop", timeout=10,
                   what="the E-stop released")
        page.wait_for_selector('#estop[data-state="armed"]', timeout=5000)
        assert page.is_disabled("#estop-reset")
    finally:
        robot.close()


def test_a_killed_haptics_process_shows_dead_within_2_s(page, system):
    page.wait_for_selector('#svc-haptics-haptics[data-status="alive"]', timeout=5000)
    t0 = time.monotonic()
    system.procs["haptics"].p.send_signal(signal.SIGKILL)
    page.wait_for_selector('#svc-haptics-haptics[data-status="dead"]', timeout=5000)
    dt = time.monotonic() - t0
    record("haptics_kill_to_dead_on_page_s", dt)
    page.screenshot(path=str(OUT / "console_haptics_dead.png"), full_page=True)
    assert dt < 2.0
    system.procs["haptics"].stop()
    # the feedback goes stale on the page too
    wait_js(page, "document.getElementById('f-state').textContent === 'stale'", timeout_ms=5000)


def test_a_page_that_lost_its_console_says_so_and_comes_back(page, system):
    console = system.procs["console"]
    # a stalled console (no close frame): the page notices the silence
    t0 = time.monotonic()
    console.p.send_signal(signal.SIGSTOP)
    try:
        wait_js(page, "document.getElementById('conn').textContent.startsWith('NO CONNECTION')",
                               timeout_ms=5000)
        record("stalled_console_to_offline_s", time.monotonic() - t0)
        assert "cannot reach the robot" in page.inner_text("#estop")
        assert page.get_attribute("#estop", "data-state") == "offline" and page.is_disabled("#estop")
    finally:
        console.p.send_signal(signal.SIGCONT)
    wait_js(page, "document.getElementById('conn').textContent === 'live'", timeout_ms=15_000)
    # a stopped console (the socket closes): at once
    t0 = time.monotonic()
    console.stop()
    wait_js(page, "document.getElementById('conn').textContent.startsWith('NO CONNECTION')", timeout_ms=3000)
    record("stopped_console_to_offline_s", time.monotonic() - t0)
    assert "cannot reach the robot" in page.inner_text("#estop") and page.is_disabled("#estop")
    page.screenshot(path=str(OUT / "console_offline.png"), full_page=True)
    t0 = time.monotonic()
    system.start("console")
    wait_js(page, "document.getElementById('conn').textContent === 'live'", timeout_ms=30_000)
    record("restarted_console_to_live_s", time.monotonic() - t0)
    page.wait_for_selector('#estop[data-state="armed"]', timeout=10_000)
