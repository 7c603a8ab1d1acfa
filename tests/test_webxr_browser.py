"""The WebXR controller page in a real browser (Debian's headless Chromium, driven by Playwright) against the
simulated system as processes on a loopback router: sim sensors, haptics, the kinematic commander, the
world (the plum between open fingers) and ``t2h quest-webxr``.

There is no headset here: an init script replaces ``navigator.xr`` by a scripted stand-in (an XR session
whose frames come at 72 Hz, one right controller whose pose, velocity, xr-standard buttons and axes the
test sets, and a haptic actuator that records every ``pulse(value, duration)`` call). The page itself is
the shipped one, served over HTTPS by the bridge; Chromium trusts exactly the bridge's certificate (its
public key pinned with --ignore-certificate-errors-spki-list).

In order: the page loads over HTTPS and shows the certificate's fingerprint; entering VR streams the
controller and the page gets the controls; pressing the index trigger closes the gripper on the plum and
the page plays pulses whose amplitude follows the haptics service's feedback, renewed before they run out;
holding the deadman and moving the controller moves the arm (with XRPose's velocity, then with finite
differences of the pose); a stalled bridge leaves the controller vibrating at most one pulse (200 ms);
closing the page stops the arm within the commander's watchdog. Figures and a screenshot in out/webxr/.
"""
from __future__ import annotations

import base64
import hashlib
import json
import signal
import statistics
import time

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from playwright.sync_api import sync_playwright

from t2h.schemas import keys
from t2h.schemas.messages import ControllerState, HapticFeedback, Health, RobotState
from t2h.services.command.quest_bridge.tls import fingerprint_sha256

from .util import CHROMIUM, CHROMIUM_ARGS, LOADED_WATCHDOG_MS, ROOT, Collector, SimStack, free_port, sigstop, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

OUT = ROOT / "out" / "webxr"
FIGURES: dict[str, float] = {}
T_MODULE = time.monotonic()

# A scripted stand-in for the WebXR Device API: one session, frames every 1/hz s, one right controller.
# window.__fakeXR is the test's handle: it sets pos/lin/ang/buttons/axes/velocity and reads calls.
FAKE_XR = r"""
(() => {
  const fake = {
    hz: 72, velocity: true, tracked: true,
    pos: [0.0, 1.2, -0.3], quat: [0, 0, 0, 1], lin: [0, 0, 0], ang: [0, 0, 0],
    buttons: Array.from({ length: 7 }, () => ({ pressed: false, touched: false, value: 0 })),
    axes: [0, 0, 0, 0],
    calls: [],            // [epoch ms, value, duration ms] of every pulse()
    actuator: "pulse",    // "pulse": hapticActuators[0].pulse; "vibration": only the Gamepad API's vibrationActuator
    effects: [],          // [epoch ms, effect, magnitude, duration ms] of vibrationActuator calls
    frames: 0, requested: [], session: null,
  };
  window.__fakeXR = fake;
  fake.press = (i, value) => { fake.buttons[i] = { pressed: value >= 0.5, touched: value > 0, value }; };
  const epochMs = () => performance.timeOrigin + performance.now();
  const actuator = { type: "vibration",
                     pulse(value, duration) { fake.calls.push([epochMs(), value, duration]); return Promise.resolve(true); } };
  const vibration = {
    playEffect(type, p) { fake.effects.push([epochMs(), type, p.strongMagnitude, p.duration]); return Promise.resolve("complete"); },
    reset() { fake.effects.push([epochMs(), "reset", 0, 0]); return Promise.resolve("complete"); },
  };
  const gamepad = { id: "fake-touch-plus", index: -1, connected: true, mapping: "xr-standard", timestamp: 0,
                    get buttons() { return fake.buttons; }, get axes() { return fake.axes; },
                    get hapticActuators() { return fake.actuator === "pulse" ? [actuator] : []; },
                    get vibrationActuator() { return fake.actuator === "vibration" ? vibration : null; } };
  const gripSpace = { space: "grip" };
  const source = { handedness: "right", targetRayMode: "tracked-pointer", gripSpace, targetRaySpace: { space: "ray" },
                   gamepad, profiles: ["oculus-touch-v3"] };
  const point = (a) => ({ x: a[0], y: a[1], z: a[2], w: a.length > 3 ? a[3] : 1 });
  class FakeSession extends EventTarget {
    constructor(mode) { super(); this.mode = mode; this.inputSources = [source]; this.visibilityState = "visible";
                        this.renderState = {}; this.ended = false; this.last = null; }
    updateRenderState(s) { Object.assign(this.renderState, s); }
    requestReferenceSpace(type) { return Promise.resolve({ type, addEventListener() {} }); }
    requestAnimationFrame(cb) {
      setTimeout(() => {
        if (this.ended) return;
        const now = performance.now();
        if (this.last !== null) for (let i = 0; i < 3; i++) fake.pos[i] += fake.lin[i] * (now - this.last) / 1000;
        this.last = now;
        fake.frames += 1;
        cb(now, frameOf(this));
      }, 1000 / fake.hz);
      return 1;
    }
    cancelAnimationFrame() {}
    end() { if (!this.ended) { this.ended = true; this.dispatchEvent(new Event("end")); } return Promise.resolve(); }
  }
  function frameOf(session) {
    return {
      session,
      getPose(space, ref) {
        if (space !== gripSpace || !fake.tracked) return null;
        return { transform: { position: point(fake.pos), orientation: point(fake.quat) }, emulatedPosition: false,
                 linearVelocity: fake.velocity ? point(fake.lin) : undefined,
                 angularVelocity: fake.velocity ? point(fake.ang) : undefined };
      },
      getViewerPose(ref) { return { transform: {}, views: [{ eye: "left" }, { eye: "right" }] }; },
    };
  }
  class FakeLayer {
    constructor(session, gl) { this.framebuffer = null; this.framebufferWidth = 200; this.framebufferHeight = 100; }
    getViewport(view) { return { x: view.eye === "left" ? 0 : 100, y: 0, width: 100, height: 100 }; }
  }
  const xr = {
    isSessionSupported: (mode) => Promise.resolve(mode === "immersive-vr"),
    requestSession: (mode, opts) => { fake.requested.push(mode); fake.session = new FakeSession(mode);
                                      return Promise.resolve(fake.session); },
  };
  Object.defineProperty(Navigator.prototype, "xr", { get() { return xr; }, configurable: true });
  window.XRWebGLLayer = FakeLayer;
})();
"""


def record(name: str, value: float) -> None:
    FIGURES[name] = round(value, 4)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "browser_figures.json").write_text(json.dumps(FIGURES, indent=2) + "\n")


def spki_sha256_b64(cert_pem: bytes) -> str:
    """What --ignore-certificate-errors-spki-list takes: base64 of the SHA-256 of the public key (SPKI)."""
    spki = x509.load_pem_x509_certificate(cert_pem).public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return base64.b64encode(hashlib.sha256(spki).digest()).decode()


class System(SimStack):
    """The simulated system with the Quest bridge serving its WebXR page, as processes (each stopped by its
    own PID)."""

    def __init__(self, tmp):
        self.webxr_port = free_port()
        self.cert = tmp / "webxr.crt"
        self.url = f"https://127.0.0.1:{self.webxr_port}/"
        super().__init__(tmp, {"bridge": [
            "quest-webxr", "--set", 'quest_bridge.host="127.0.0.1"', "--set", f"quest_bridge.port={free_port()}",
            "--set", f"quest_bridge.webxr.port={self.webxr_port}", "--set", "health_rate_hz=5",
            "--set", f'quest_bridge.webxr.certificate="{self.cert}"', "--set", 'quest_bridge.pairing_store=""']})


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    s = System(tmp_path_factory.mktemp("webxr_system"))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def browser(system, tmp_path_factory):
    wait_until(lambda: "WebXR page on https://" in system.procs["bridge"].output() or
               not system.procs["bridge"].alive(), timeout=60, what="the bridge serving its page")
    assert system.procs["bridge"].alive(), system.procs["bridge"].output()
    pin = spki_sha256_b64(system.cert.read_bytes())
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium_profile")), executable_path=CHROMIUM, headless=True,
            args=[*CHROMIUM_ARGS, f"--ignore-certificate-errors-spki-list={pin}"], viewport={"width": 900, "height": 900})
        ctx.add_init_script(script=FAKE_XR)
        try:
            yield ctx
        finally:
            ctx.close()


@pytest.fixture(scope="module")
def page(browser, system):
    pg = browser.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    t0 = time.monotonic()
    pg.goto(system.url)
    wait_js(pg, "document.getElementById('conn').textContent === 'connected'", 30)
    record("page_connected_after_s", time.monotonic() - t0)
    yield pg
    if not pg.is_closed():
        pg.close()
    assert not errors, f"script errors on the page: {errors}"


def wait_js(page, expr: str, timeout_s: float, what: str = ""):
    """Poll a JavaScript expression until it is truthy (the page's CSP forbids wait_for_function's eval)."""
    return wait_until(lambda: page.evaluate(expr), timeout=timeout_s, interval=0.02, what=what or expr)


def fake(page, js: str) -> None:
    page.evaluate(f"(() => {{ const f = window.__fakeXR; {js}; }})()")


@pytest.fixture
def robot(system):
    col = Collector(system.session, keys.robot_state("panda"), RobotState, keep=5000, clock=time.time)
    yield col
    col.close()


def moving(robot: Collector, axis: int, since: float, what: str) -> float:
    """Wait for 0.5 s of robot states in teleop after ``since`` (epoch s); their mean velocity on ``axis``."""
    def window():
        items = [(t, m) for t, m in robot.items if t >= since and m.mode == "teleop"]
        return items if items and items[-1][0] - items[0][0] >= 0.5 else None
    try:
        items = wait_until(window, 20, what=what)
    except AssertionError:
        raise AssertionError(f"{what}: not seen; the newest robot state: {robot.last()}") from None
    a, b = items[0][1], items[-1][1]
    return (b.position_m[axis] - a.position_m[axis]) / ((b.header.stamp_ns - a.header.stamp_ns) / 1e9)


# ---- tests -------------------------------------------------------------------------------------------------
def test_the_page_is_served_over_https_and_shows_the_certificate(page, system):
    fp = fingerprint_sha256(system.cert.read_bytes())
    assert page.url.startswith("https://") and page.evaluate("window.isSecureContext")
    assert page.inner_text("#fingerprint") == fp
    assert fp in system.procs["bridge"].output()  # printed at start, the same
    wait_js(page, "!document.getElementById('enter-vr').disabled", 10)
    assert "WebXR ready" in page.inner_text("#xr-support")
    assert page.is_hidden("#enter-ar")  # the stand-in has no passthrough
    OUT.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(OUT / "webxr_page.png"), full_page=True)


def test_entering_vr_streams_the_controller_and_takes_the_controls(page, system):
    ctl = Collector(system.session, keys.controller_state("panda", "right"), ControllerState, keep=5000)
    try:
        t0 = time.monotonic()
        page.click("#enter-vr")
        wait_js(page, "window.__fakeXR.requested.length === 1 && window.t2hWebxr.state().inSession", 10)
        page.wait_for_selector('#control[data-state="drives"]', timeout=20_000)
        record("enter_vr_to_drives_s", time.monotonic() - t0)
        assert page.is_visible("#exit-xr") and page.is_disabled("#enter-vr")
        first = wait_until(lambda: ctl.msgs(), 10, what="controller states from the page")[0]
        assert first.app == "webxr" and not first.button_a
        t1, n1, f1 = time.monotonic(), ctl.received, page.evaluate("window.__fakeXR.frames")
        time.sleep(3.0)
        dt = time.monotonic() - t1
        states_hz, frames_hz = (ctl.received - n1) / dt, (page.evaluate("window.__fakeXR.frames") - f1) / dt
        record("controller_states_per_s", states_hz)
        record("xr_frames_per_s", frames_hz)
        assert states_hz == pytest.approx(frames_hz, rel=0.2) and states_hz > 20  # one state per XR frame
        page.screenshot(path=str(OUT / "webxr_page_in_session.png"), full_page=True)
    finally:
        ctl.close()


def test_the_index_trigger_closes_the_gripper_and_the_page_plays_the_feedback(page, system, robot):
    fb = Collector(system.session, keys.haptic_feedback("panda"), HapticFeedback, keep=20000, clock=time.time)
    try:
        wait_until(lambda: (s := robot.last()) is not None and s.last_command_age_ms is not None, 20,
                   what="the commander receiving the page's stream")
        wait_until(lambda: (f := fb.last()) is not None and f.state == "active", 60,
                   what="the haptics service calibrated and active")
        t0 = time.time()
        fake(page, "f.press(0, 1.0)")  # the index (back) trigger
        grasped = wait_until(lambda: next((m for t, m in robot.items if t >= t0 and m.grasped), None), 30,
                             what="the gripper closed on the plum")
        record("trigger_to_grasped_s", time.time() - t0)
        assert grasped.gripper_width_m < system.start_width_m - 0.002
        t_felt = wait_until(lambda: next((t for t, m in fb.items if t >= t0 and m.amplitude > 0.2), None), 30,
                            what="feedback above 0.2")
        time.sleep(2.0)  # two seconds of the grasp felt
        calls, received = page.evaluate("[window.__fakeXR.calls.slice(), window.t2hWebxr.received.slice()]")
        rx = [r for r in received if r[0] / 1000 >= t0]  # what the page got since the trigger, and its calls:
        felt = calls[len(calls) - len(rx):]  # one each (asserted below), the call just after its message
        pulses = [c for c in felt if c[1] > 0]
        assert max(v for _, v, _ in pulses) > 0.2
        assert len([c for c in pulses if t_felt <= c[0] / 1000 <= t_felt + 2.0]) >= 15  # at least every ~100 ms
        assert {d for _, _, d in pulses} == {200}
        # every amplitude sent is one the haptics service published (its stamp) within the second before the
        # bridge sent it (its stamp: the browser's delivery delay is not the bridge's)
        published = [(m.header.stamp_ns / 1e9, round(m.amplitude, 6)) for _, m in fb.items]
        for _, _, v, tb in (r for r in rx if r[2] > 0):
            assert any(abs(p - v) < 1e-6 and tb / 1000 - 1.0 <= t <= tb / 1000 + 0.01 for t, p in published), (tb, v)
        assert len({round(v, 3) for _, v, _ in pulses}) > 3  # it changes as the squeeze goes on
        # the page plays every message of the bridge, in order: one actuator call each, the same amplitude
        assert [round(v, 6) for _, v, _ in felt] == [round(a, 6) for _, _, a, _ in rx]
        assert all(0 <= c[0] - r[0] < 50 for c, r in zip(felt, rx))  # in the same task as its message's arrival
        assert [q for _, q, _, _ in rx] == list(range(rx[0][1], rx[0][1] + len(rx)))  # none lost or reordered
        # renewed before it runs out, on the bridge's clock (the send stamps of what it sent): each pulse is
        # followed, before its 200 ms are over, by the next one (a new value, or the 100 ms renewal) or by a stop
        # (the feedback touching 0 is the service's value, not a gap). The page adds only its delivery delay,
        # which a loaded browser stretches: that is recorded, not asserted (the page plays each message as it
        # arrives, asserted above). The exact schedule is held on a fake clock in tests/test_webxr_logic.py.
        gaps = [b[3] - a[3] for a, b in zip(rx, rx[1:]) if a[2] > 0]
        at_page = [b[0] - a[0] for a, b in zip(felt, felt[1:]) if a[1] > 0]
        record("pulse_gap_median_ms", statistics.median(gaps))
        record("pulse_gap_max_ms", max(gaps))
        record("pulse_gap_at_page_max_ms", max(at_page))
        record("vibration_coverage_at_page", sum(min(g, 200) for g in at_page) / sum(at_page))
        assert max(gaps) < 200, sorted(gaps)[-5:]
        page.wait_for_selector("#pulses", timeout=1000)
        assert int(page.inner_text("#pulses")) >= len(pulses) - 5
        page.screenshot(path=str(OUT / "webxr_page_vibrating.png"), full_page=True)
    finally:
        fb.close()


def test_the_deadman_and_the_controller_move_the_arm(page, system, robot):
    # the deadman (A) is seen released first (the page streams it), then held
    time.sleep(0.3)
    t0 = time.time()
    fake(page, "f.lin = [0, 0, 0.02]; f.press(4, 1.0)")  # WebXR +z (towards the user) -> robot +y
    vy = moving(robot, 1, t0 + 0.3, "the arm moving along +y")
    record("teleop_vy_with_xrpose_velocity_mps", vy)
    assert vy == pytest.approx(0.02, rel=0.3)
    # the same, the browser giving no velocity: the bridge differentiates the pose
    t1 = time.time()
    fake(page, "f.velocity = false; f.lin = [0, 0, -0.02]")
    vy = moving(robot, 1, t1 + 0.3, "the arm moving along -y")
    record("teleop_vy_by_finite_differences_mps", vy)
    assert vy == pytest.approx(-0.02, rel=0.3)
    hc = Collector(system.session, keys.health("panda", "quest_bridge", "quest_bridge"), Health)
    try:
        h = wait_until(lambda: hc.last(), 10, what="the bridge's health")
        assert h.counters["webxr_velocity_from_differences"] > 10
    finally:
        hc.close()
    fake(page, "f.velocity = true; f.lin = [0, 0, 0]")


def test_a_stalled_bridge_leaves_the_controller_vibrating_one_pulse_at_most(page, system, robot):
    """SIGSTOP: the socket stays open, nothing more comes (a dead link, a hung bridge): the page cannot know,
    and the last pulse ends by itself."""
    bridge = system.procs["bridge"]
    # the wait below may match a pulse played up to 30 ms before it starts: what the page received from
    # then on counts (the message behind that pulse included)
    t_begin = time.time() - 0.1
    # stop it right after a pulse reached the page (so that it stops mid-vibration)
    wait_until(lambda: (c := page.evaluate("window.__fakeXR.calls")) and c[-1][1] > 0 and
               time.time() - c[-1][0] / 1000 < 0.03, 20, interval=0.005, what="the controller vibrating")
    t_stop = sigstop(bridge.pid)  # it runs no more code from here on
    try:
        time.sleep(1.0)
        calls, received = page.evaluate("[window.__fakeXR.calls.slice(), window.t2hWebxr.received.slice()]")
    finally:
        bridge.p.send_signal(signal.SIGCONT)
    assert any(v > 0 and t / 1000 <= t_stop <= (t + d) / 1000 for t, v, d in calls)  # it was vibrating then
    # what arrived after the stop (a busy browser takes a while) was sent before it: the stall is real
    late = [r for r in received if r[0] / 1000 > t_stop]
    assert all(r[3] / 1000 <= t_stop for r in late), late
    # the page plays what the bridge sent and nothing of its own: one actuator call per message, the last
    # call is a 200 ms pulse (or a stop) that ends by itself, 2x the 100 ms renewal after it started
    rx = [r for r in received if r[0] / 1000 >= t_begin]
    assert rx and [round(c[1], 6) for c in calls[len(calls) - len(rx):]] == [round(r[2], 6) for r in rx]
    last_t, last_v, last_d = calls[-1]
    quiet_at = (last_t + (last_d if last_v > 0 else 0)) / 1000
    record("stalled_bridge_last_pulse_arrived_after_stop_ms", (last_t / 1000 - t_stop) * 1000)
    record("stalled_bridge_vibration_after_stop_ms", (quiet_at - t_stop) * 1000)
    assert last_v == 0 or last_d == 200
    # the bridge resumes; the page still streams and vibrates again
    t1 = time.time()
    wait_until(lambda: any(c[0] / 1000 > t1 and c[1] > 0 for c in page.evaluate("window.__fakeXR.calls")), 20,
               what="pulses again after the bridge resumed")


def test_closing_the_page_stops_the_arm_within_the_watchdog(page, system, robot):
    ctl = Collector(system.session, keys.controller_state("panda", "right"), ControllerState, keep=5000, clock=time.time)
    try:
        # after the stall the bridge gave the controls back to the page once it had streamed for 500 ms again,
        # and the commander wants the deadman seen released (from the driving page) and pressed again
        page.wait_for_selector('#control[data-state="drives"]', timeout=20_000)
        t_rel = time.time()
        fake(page, "f.press(4, 0.0)")
        wait_until(lambda: any(t > t_rel and not m.button_a for t, m in ctl.items), 10, what="A seen released")
        time.sleep(0.1)
        t0 = time.time()
        fake(page, "f.lin = [0, 0, 0.02]; f.press(4, 1.0)")
        moving(robot, 1, t0 + 0.3, "the arm moving before the page closes")
        t_close = time.time()
        page.close()
        stopped = wait_until(lambda: next((t for t, m in robot.items if t > t_close and
                                           (m.mode != "teleop" or max(abs(v) for v in m.linear_mps) < 1e-6)), None),
                             10, what="the arm stopped")
        time.sleep(0.3)
        last_state = max(t for t, _ in ctl.items)
        record("page_close_to_last_controller_state_ms", (last_state - t_close) * 1000)
        record("page_close_to_arm_stopped_ms", (stopped - t_close) * 1000)
        record("watchdog_ms", LOADED_WATCHDOG_MS)
        # the bridge stops publishing once the page is gone: its stream ended before the commander's
        # watchdog fired (the page's last frames still in flight may arrive after the close; a loaded
        # machine delivers them late), and nothing comes after it
        assert last_state < stopped
        n = len(ctl.items)
        time.sleep(0.5)
        assert len(ctl.items) == n
        assert stopped - t_close <= LOADED_WATCHDOG_MS / 1000 + 0.3
        assert robot.last().mode == "watchdog" and max(abs(v) for v in robot.last().linear_mps) < 1e-6
    finally:
        ctl.close()


def test_a_browser_with_only_the_vibration_actuator_plays_the_same_pulses(browser, system):
    """No hapticActuators (a browser with only the Gamepad API's vibrationActuator): playEffect with the same
    amplitude and duration; closing the session resets it."""
    fb = Collector(system.session, keys.haptic_feedback("panda"), HapticFeedback, keep=2000)
    pg = browser.new_page()
    try:
        wait_until(lambda: (f := fb.last()) is not None and f.amplitude > 0.05, 20, what="the plum still felt")
        pg.goto(system.url)
        wait_js(pg, "document.getElementById('conn').textContent === 'connected'", 30)
        fake(pg, "f.actuator = 'vibration'")
        wait_js(pg, "!document.getElementById('enter-vr').disabled", 10)
        pg.click("#enter-vr")
        wait_js(pg, "window.__fakeXR.effects.filter(e => e[1] === 'dual-rumble').length >= 10", 20)
        effects = pg.evaluate("window.__fakeXR.effects")
        rumble = [e for e in effects if e[1] == "dual-rumble"]
        assert all(0 < m <= 1 and d == 200 for _, _, m, d in rumble)
        assert pg.evaluate("window.__fakeXR.calls.length") == 0  # no pulse(): there is none
        assert pg.evaluate("window.t2hWebxr.stats.actuator") == "vibrationActuator"
        pg.click("#exit-xr")
        wait_js(pg, "window.__fakeXR.effects.some(e => e[1] === 'reset')", 10)
    finally:
        pg.close()
        fb.close()
    record("browser_module_runtime_s", time.monotonic() - T_MODULE)
