// T2H WebXR controller page: the Quest controller as a browser sees it, streamed to the bridge at the
// XR frame rate; the bridge's vibration commands played as short pulses. Plain JavaScript, no library,
// nothing fetched from anywhere but this page's own server.
//
// Out (one JSON message per XR frame, only while the session is visible): each controller's grip pose
// in the "local" reference space, XRPose's velocities where the browser has them (null otherwise: the
// bridge then differentiates the pose), the xr-standard gamepad's buttons and axes. The bridge maps
// them (services/command/quest_bridge/webxr.py).
// In: "hello" (the bridge's parameters), "status" (who drives), "haptic" (play this amplitude for
// duration_ms; 0 = stop; seq numbers this page's haptic messages, t is when the bridge sent it). A pulse
// ends by itself: when the bridge stops renewing it (bridge gone, link dead), the controller is quiet
// within duration_ms. A closed socket stops every controller at once.
"use strict";

const $ = (id) => document.getElementById(id);
const MAX_BUFFERED = 16384;   // bytes unsent on the socket: skip frames rather than queue stale ones
const RECONNECT_MS = 1000;

let ws = null;
let hello = null;
let live = false;
let session = null, xrMode = null, refSpace = null, gl = null, layer = null;
let seq = 0;
let control = "idle";
const stats = { framesSent: 0, framesSkipped: 0, pulsesPlayed: 0, stops: 0, hapticsIgnored: 0, rateHz: 0,
                actuator: "none", lastError: "" };
const played = { left: { amplitude: 0, until: 0 }, right: { amplitude: 0, until: 0 } };
let rateCount = 0, rateT0 = performance.now();
const received = [];        // [epoch ms here, seq, amplitude, epoch ms at the bridge] of the newest haptic messages
window.t2hWebxr = { stats, played, received, state: () => ({ live, control, inSession: session !== null, hello }) };

// ---- connection to the bridge -----------------------------------------------------------------------
function setLive(on, why) {
  live = on;
  document.body.classList.toggle("offline", !on);
  const c = $("conn");
  c.className = "conn " + (on ? "up" : "down");
  c.textContent = on ? "connected" : "NO CONNECTION to the bridge" + (why ? " (" + why + ")" : "") + ": reconnecting\u2026";
  render();
}

async function explainRefusal() {
  // a refused socket says nothing to a script; the page's own URL says why (e.g. not paired yet)
  try {
    const r = await fetch("/", { cache: "no-store" });
    if (r.status === 403 || r.status === 503) {
      const text = await r.text();
      $("conn").textContent = text.split("\n")[0];
    }
  } catch (e) { /* the bridge is not there at all */ }
}

function connect() {
  const sock = new WebSocket("wss://" + location.host + "/ws");
  ws = sock;
  sock.onopen = () => setLive(true, "");
  sock.onmessage = (ev) => {
    let m;
    try { m = JSON.parse(ev.data); } catch (e) { return; }
    onMessage(m);
  };
  sock.onclose = (ev) => {
    if (ws !== sock) return;
    ws = null;
    hello = null;
    stopAllHaptics();  // nobody renews them now: stop at once rather than at the end of the pulse
    setLive(false, ev.reason || "code " + ev.code);
    explainRefusal();
    setTimeout(connect, RECONNECT_MS);
  };
}

function onMessage(m) {
  if (m.type === "hello") {
    hello = m;
    $("robot-id").textContent = m.robot || "";
    $("fingerprint").textContent = m.fingerprint || "-";
    $("connection").textContent = "#" + m.connection + " (" + (m.peer || "") + ")";
  } else if (m.type === "status") {
    control = m.control;
  } else if (m.type === "haptic") {
    play(m);
  }
  render();
}

// ---- vibration --------------------------------------------------------------------------------------
function sourceFor(hand) {
  if (!session) return null;
  for (const src of session.inputSources) if (src.handedness === hand && src.gamepad) return src;
  return null;
}

function actuate(gamepad, amplitude, ms) {
  // WebXR gamepads: hapticActuators[0].pulse (Quest Browser); else the Gamepad API's vibrationActuator
  try {
    const act = gamepad.hapticActuators && gamepad.hapticActuators[0];
    let p = null;
    if (act && typeof act.pulse === "function") {
      stats.actuator = "pulse";
      p = act.pulse(amplitude, amplitude > 0 ? ms : 1);  // a 1 ms zero pulse replaces the running one
    } else if (gamepad.vibrationActuator) {
      const v = gamepad.vibrationActuator;
      stats.actuator = "vibrationActuator";
      p = amplitude > 0 ? v.playEffect("dual-rumble", { duration: ms, strongMagnitude: amplitude, weakMagnitude: amplitude })
                        : v.reset();
    } else {
      return false;
    }
    if (p && typeof p.catch === "function") p.catch(() => {});
    return true;
  } catch (e) {
    stats.lastError = String(e);
    return false;
  }
}

function play(m) {
  const hand = m.hand === "left" ? "left" : "right";
  const amplitude = Math.max(0, Math.min(1, Number(m.amplitude) || 0));
  const ms = Math.max(0, Math.min(5000, Number(m.duration_ms) || 0));
  played[hand] = { amplitude, until: amplitude > 0 ? performance.now() + ms : 0 };
  received.push([performance.timeOrigin + performance.now(), m.seq, amplitude, Number(m.t) || 0]);  // diagnostics
  if (received.length > 2000) received.splice(0, 1000);
  const src = sourceFor(hand);
  if (src === null || !actuate(src.gamepad, amplitude, ms)) { stats.hapticsIgnored += 1; return; }
  if (amplitude > 0) stats.pulsesPlayed += 1; else stats.stops += 1;
}

function stopAllHaptics() {
  for (const hand of ["left", "right"]) {
    const was = played[hand].until > performance.now();
    played[hand] = { amplitude: 0, until: 0 };
    const src = sourceFor(hand);
    if (was && src !== null && actuate(src.gamepad, 0, 0)) stats.stops += 1;
  }
}

// ---- the XR session -----------------------------------------------------------------------------------
const finite = (a) => a.every((x) => Number.isFinite(x));
const round = (x, d) => Math.round(x * d) / d;

function handSample(src, pose) {
  const gp = src.gamepad;
  const h = { hand: src.handedness, pos: null, quat: null, lin: null, ang: null, emu: false,
              buttons: Array.from(gp.buttons).slice(0, 16).map((b) => [b.pressed ? 1 : 0, round(Math.min(1, Math.max(0, b.value || 0)), 1e4)]),
              axes: Array.from(gp.axes).slice(0, 8).map((a) => (Number.isFinite(a) ? round(Math.min(1, Math.max(-1, a)), 1e4) : 0)) };
  if (pose) {
    const p = pose.transform.position, o = pose.transform.orientation;
    const pos = [p.x, p.y, p.z], quat = [o.x, o.y, o.z, o.w];
    if (finite(pos) && finite(quat)) {  // a NaN from the tracker: sent as "not tracked" (nothing moves)
      h.pos = pos.map((x) => round(x, 1e6));
      h.quat = quat.map((x) => round(x, 1e7));
      h.emu = !!pose.emulatedPosition;
      const lv = pose.linearVelocity, av = pose.angularVelocity;
      if (lv && finite([lv.x, lv.y, lv.z])) h.lin = [lv.x, lv.y, lv.z].map((x) => round(x, 1e5));
      if (av && finite([av.x, av.y, av.z])) h.ang = [av.x, av.y, av.z].map((x) => round(x, 1e5));
    }
  }
  return h;
}

function statusColor() {
  if (!live) return [0.8, 0.1, 0.1, 1];
  const lit = 0.6 + 0.4 * Math.max(played.right.amplitude, played.left.amplitude);
  if (control === "drives") return [0.1, lit, 0.2, 1];
  if (control === "claiming") return [lit, lit * 0.8, 0.1, 1];
  if (control === "other") return [0.1, 0.3, lit, 1];
  return [0.5, 0.5, 0.5, 1];
}

function draw(frame) {
  // no text in VR: the whole view is dark (transparent in passthrough), with a small square ahead whose
  // colour says the state: green drives, yellow about to, blue someone else drives, grey idle, red no bridge
  if (gl === null || layer === null) return;
  gl.bindFramebuffer(gl.FRAMEBUFFER, layer.framebuffer);
  gl.disable(gl.SCISSOR_TEST);
  if (xrMode === "immersive-ar") gl.clearColor(0, 0, 0, 0); else gl.clearColor(0.06, 0.06, 0.08, 1);
  gl.clear(gl.COLOR_BUFFER_BIT);
  const viewer = frame.getViewerPose(refSpace);
  if (!viewer) return;
  const c = statusColor();
  gl.enable(gl.SCISSOR_TEST);
  for (const view of viewer.views) {
    const vp = layer.getViewport(view);
    if (!vp) continue;
    const w = Math.max(4, Math.round(vp.width * 0.05));
    gl.scissor(vp.x + Math.round((vp.width - w) / 2), vp.y + Math.round(vp.height * 0.3), w, w);
    gl.clearColor(c[0], c[1], c[2], c[3]);
    gl.clear(gl.COLOR_BUFFER_BIT);
  }
  gl.disable(gl.SCISSOR_TEST);
}

function onFrame(time, frame) {
  const s = frame.session;
  if (s !== session) return;
  s.requestAnimationFrame(onFrame);
  try { draw(frame); } catch (e) { stats.lastError = String(e); }
  // the system menu or the headset taken off: no input goes out (the commander's watchdog stops the arm)
  if (s.visibilityState && s.visibilityState !== "visible") return;
  if (ws === null || ws.readyState !== WebSocket.OPEN || hello === null) return;
  if (ws.bufferedAmount > MAX_BUFFERED) { stats.framesSkipped += 1; return; }
  const hands = [];
  for (const src of s.inputSources) {
    if (!src.gamepad || (src.handedness !== "left" && src.handedness !== "right")) continue;
    if (hands.some((h) => h.hand === src.handedness)) continue;
    const pose = src.gripSpace ? frame.getPose(src.gripSpace, refSpace) : null;
    hands.push(handSample(src, pose));
  }
  ws.send(JSON.stringify({ type: "frame", seq: seq++, t: round(time, 1e3), hands }));
  stats.framesSent += 1;
  rateCount += 1;
  const now = performance.now();
  if (now - rateT0 >= 1000) {
    stats.rateHz = Math.round((rateCount * 1000) / (now - rateT0));
    rateCount = 0;
    rateT0 = now;
    render();
  }
}

function onSessionEnd() {
  stopAllHaptics();
  session = null;
  xrMode = refSpace = gl = layer = null;
  render();
}

async function enterXR(mode) {
  if (session !== null) return;
  $("xr-error").hidden = true;
  let s = null;
  try {
    s = await navigator.xr.requestSession(mode, { requiredFeatures: ["local"] });
    const canvas = document.createElement("canvas");
    const ctx = canvas.getContext("webgl", { xrCompatible: true, alpha: mode === "immersive-ar", antialias: false });
    if (!ctx) throw new Error("WebGL is not available in this browser");
    const lay = new XRWebGLLayer(s, ctx);
    s.updateRenderState({ baseLayer: lay });
    const space = await s.requestReferenceSpace("local");
    session = s; xrMode = mode; gl = ctx; layer = lay; refSpace = space;
    s.addEventListener("end", onSessionEnd);
    s.addEventListener("visibilitychange", () => { if (s.visibilityState !== "visible") stopAllHaptics(); });
    s.requestAnimationFrame(onFrame);
  } catch (e) {
    $("xr-error").textContent = "could not enter " + mode + ": " + e;
    $("xr-error").hidden = false;
    if (s !== null && session === null) { try { s.end(); } catch (e2) { /* already ended */ } }
  }
  render();
}

// ---- the flat page ------------------------------------------------------------------------------------
const CONTROL_TEXT = {
  drives: "this controller drives (the arm moves while you hold A)",
  claiming: "streaming: this controller takes the controls after half a second",
  other: "another controller has the controls (the operator can hand them over: t2h quest-bridge takeover)",
  idle: "enter VR to stream the controller",
};

function render() {
  const c = $("control");
  c.dataset.state = control;
  c.textContent = control;
  $("control-text").textContent = CONTROL_TEXT[control] || "";
  $("rate").textContent = String(stats.rateHz);
  const now = performance.now();
  const amp = Math.max(...["left", "right"].map((h) => (played[h].until > now ? played[h].amplitude : 0)));
  $("amplitude").textContent = amp.toFixed(2);
  $("pulses").textContent = String(stats.pulsesPlayed);
  const inSession = session !== null;
  $("enter-vr").disabled = inSession || !live || !xrSupport.vr;
  $("enter-ar").hidden = !xrSupport.ar;
  $("enter-ar").disabled = inSession || !live;
  $("exit-xr").hidden = !inSession;
}

const xrSupport = { vr: false, ar: false };

async function checkXR() {
  const el = $("xr-support");
  if (!window.isSecureContext) { el.textContent = "WebXR needs a secure page (https://): open this page by its https:// address"; return; }
  if (!navigator.xr) { el.textContent = "WebXR is not available in this browser: open this page in the Quest Browser"; return; }
  try {
    xrSupport.vr = await navigator.xr.isSessionSupported("immersive-vr");
    xrSupport.ar = await navigator.xr.isSessionSupported("immersive-ar");
  } catch (e) { /* not allowed here (permissions policy): both stay false */ }
  el.textContent = xrSupport.vr ? "WebXR ready: press Enter VR, then use the right controller"
                                : "this browser has no immersive VR (is the headset connected?)";
  render();
}

$("enter-vr").addEventListener("click", () => enterXR("immersive-vr"));
$("enter-ar").addEventListener("click", () => enterXR("immersive-ar"));
$("exit-xr").addEventListener("click", () => { if (session !== null) session.end(); });
setInterval(render, 250);
checkXR();
connect();
