// T2H console page: renders what the console pushes over its WebSocket, sends the operator's commands.
// Plain JavaScript, no library. Everything shown comes from the server; every text goes in through
// textContent (never as HTML). A page without a live connection says so at once and disables its
// controls: the E-stop button then says it cannot reach the robot instead of looking pressed.
"use strict";

const $ = (id) => document.getElementById(id);
const STALE_MS = 2000;        // no message for this long: the page says it has no connection (the state
                              // pushes come at 10 Hz)
const DEAD_MS = 6000;         // ... and after this long it drops the socket and connects anew
const COLORS = { f: "#1d4ed8", p: ["#ea580c", "#059669", "#7c3aed", "#db2777"], slip: "#dc2626" };

let ws = null;
let live = false;             // hello received and messages arriving
let lastMsgAt = 0;
let greeted = false;          // the current socket has had its hello
let hello = null;
let state = null;
let resetToken = null, resetExpires = 0;
const sentAt = {};
let nStates = 0;              // state messages rendered (body data-states: what the tests count)
const images = {};            // "left:frame" -> {img, na, cap}

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

function log(text, ok = true) {
  const li = el("li", { class: ok ? "ok" : "bad" }, new Date().toLocaleTimeString() + "  " + text);
  const ul = $("log");
  ul.prepend(li);
  while (ul.children.length > 8) ul.lastChild.remove();
}

function send(obj) {
  if (!live || ws === null || ws.readyState !== WebSocket.OPEN) { log("not sent: no connection to the console", false); return; }
  ws.send(JSON.stringify(obj));
  sentAt[obj.op] = Date.now();  // when each command last left the page (epoch ms), in body data-sent-at
  document.body.dataset.sentAt = JSON.stringify(sentAt);
}

// ---- connection ---------------------------------------------------------------------------
function setLive(on, why) {
  if (live !== on) console.log(on ? "console connection live" : "console connection lost: " + why);
  live = on;
  document.body.classList.toggle("offline", !on);
  const c = $("conn");
  c.className = "conn " + (on ? "up" : "down");
  c.textContent = on ? "live" : "NO CONNECTION to the console" + (why ? " (" + why + ")" : "") + ": reconnecting\u2026";
  renderControls();
}

function connect() {
  const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
  const sock = new WebSocket(url);
  ws = sock;
  greeted = false;
  sock.onmessage = (ev) => {
    if (sock !== ws) return;
    lastMsgAt = performance.now();
    if (greeted && !live) setLive(true);  // data flows again after a silence
    let msg;
    try { msg = JSON.parse(ev.data); } catch (e) { return; }
    handle(msg);
  };
  sock.onclose = (ev) => {
    if (sock !== ws) return;
    ws = null;
    setLive(false, ev.reason || "closed");
    setTimeout(connect, 1000);
  };
}

let lastTick = performance.now();
setInterval(() => {
  const now = performance.now();
  // A timer that fires late means this page itself was not running (a busy machine, a hidden tab):
  // the messages that came meanwhile are still queued behind this callback, so do not blame the console yet.
  if (now - lastTick > 1000) lastMsgAt = Math.max(lastMsgAt, now - STALE_MS / 2);
  lastTick = now;
  if (greeted && now - lastMsgAt > STALE_MS) {
    if (live) setLive(false, "no data for " + (STALE_MS / 1000) + " s");
    if (now - lastMsgAt > DEAD_MS && ws !== null) { const s = ws; ws = null; s.close(); setTimeout(connect, 500); }
  }
  if (resetToken !== null) {
    const left = Math.max(0, (resetExpires - performance.now()) / 1000);
    $("reset-countdown").textContent = left.toFixed(0) + " s";
    if (left <= 0) cancelReset();
  }
}, 200);

function handle(msg) {
  switch (msg.type) {
    case "hello": onHello(msg); break;
    case "state":
      state = msg; renderState();
      document.body.dataset.states = String(++nStates); break;
    case "image": renderImage(msg); break;
    case "result": log(msg.op + ": " + msg.text, msg.ok); break;
    case "reset_armed":
      resetToken = msg.token; resetExpires = performance.now() + msg.expires_s * 1000;
      $("reset-confirm-box").hidden = false; break;
  }
}

function onHello(msg) {
  greeted = true;
  const same = hello !== null && JSON.stringify(hello.sensors) === JSON.stringify(msg.sensors);
  hello = msg;
  document.body.dataset.hellos = String(Number(document.body.dataset.hellos || 0) + 1);
  $("robot-id").textContent = "\u2014 robot " + msg.robot;
  $("plot-window").textContent = msg.plot_window_s;
  if (same) { setLive(true); return; }  // a reconnect: keep the image slots as they are
  const box = $("images");
  box.textContent = "";
  for (const kind of ["frame", "variation"]) {
    for (const s of msg.sensors) {
      const slot = el("div", { class: "slot", id: "img-" + s + "-" + kind });
      const img = el("img", { alt: s + " " + kind });
      img.hidden = true;
      const na = el("div", { class: "na" }, "waiting for images\u2026");
      const cap = el("div", { class: "cap" }, s + (kind === "frame" ? " tactile image" : " variation image"));
      slot.append(img, na, cap);
      box.append(slot);
      images[s + ":" + kind] = { img, na, cap, label: cap.textContent };
    }
  }
  const legend = $("legend");
  legend.textContent = "";
  const f = el("span", {}, "\u25A0 f"); f.style.color = COLORS.f; legend.append(f);
  msg.sensors.forEach((s, i) => { const e = el("span", {}, "\u25A0 p " + s); e.style.color = COLORS.p[i % 4]; legend.append(e); });
  const sl = el("span", {}, "| slip"); sl.style.color = COLORS.slip; legend.append(sl);
  setLive(true);
}

// ---- rendering ----------------------------------------------------------------------------
function pill(id, text, cls) {
  const e = $(id);
  e.textContent = text;
  e.className = "pill " + (cls || "");
}

function renderState() {
  const s = state, r = s.robot, a = s.autonomy, c = s.calibration, f = s.feedback;
  if (r) {
    pill("robot-mode", r.estop ? "E-STOP" : r.mode + (r.stale ? " (stale)" : ""),
         r.estop || r.stale ? "bad" : r.mode === "teleop" ? "ok" : r.mode === "watchdog" ? "warn" : "");
    $("robot-width").textContent = r.gripper_width_mm.toFixed(1);
    $("robot-speed").textContent = r.ee_speed_mps.toFixed(3);
    $("robot-grasp").textContent = r.grasped ? "grasped (#" + r.grasp_id + ")" : "none";
    $("robot-age").textContent = r.age_ms.toFixed(0) + " ms";
    $("robot-msg").textContent = r.message;
  } else {
    pill("robot-mode", "no robot state", "bad");
  }
  if (a) {
    pill("au-state", (a.enabled ? "on: " : "off: ") + a.state + (a.stale ? " (stale)" : ""),
         a.stale ? "bad" : a.state === "monitoring" ? "ok" : a.state === "stale" ? "warn" : "");
    $("au-slips").textContent = a.slip_count;
    $("au-zeta").textContent = a.zeta.toFixed(3);
    $("au-msg").textContent = a.message;
  } else {
    pill("au-state", "no autonomy service", "warn");
  }
  if (c) {
    pill("cal-state", c.state, c.state === "calibrated" ? "ok" : c.state === "failed" ? "bad" : "warn");
    $("cal-id").textContent = "#" + c.calibration_id + " " + c.message;
    $("cal-progress").value = c.progress;
    $("cal-sensors").textContent = Object.entries(c.sensors)
      .map(([k, v]) => k + ": " + v.state + (v.eta !== null ? " \u03b7=" + v.eta.toFixed(4) : "") +
           (v.state === "calibrating" ? " (" + v.frames + " frames)" : "")).join("  ");
  }
  if (f) {
    $("f-now").textContent = f.f.toFixed(2);
    pill("f-state", f.stale ? "stale" : f.state + (f.pattern === "slip" ? " (slip)" : ""),
         f.stale ? "bad" : f.state === "active" ? "ok" : "warn");
    $("f-stale").textContent = f.stale ? "no feedback for " + (f.age_ms / 1000).toFixed(1) + " s" :
      f.stale_sensors.length ? "stale sensors: " + f.stale_sensors.join(", ") : "";
  } else {
    $("f-now").textContent = "-";
    pill("f-state", "no haptics feedback", "bad");
  }
  $("p-now").textContent = Object.entries(s.contact)
    .map(([k, v]) => "p " + k + " = " + (v ? v.p.toFixed(4) + (v.stale ? " (stale)" : "") : "-")).join("   ");
  renderServices(s.services);
  renderPlot(s.plot);
  renderControls();
}

// Set a property only when it changes: the controls are re-rendered at every state message, and a
// button whose content is replaced under the pointer ten times a second is a poor thing to click.
function put(e, prop, value) { if (e[prop] !== value) e[prop] = value; }

function renderControls() {
  const b = $("estop");
  const r = state && state.robot, busy = (state && state.busy) || [];
  let text = "E-STOP", sub, cls = "estop", mode;
  if (!live) {
    cls += " unreachable"; sub = "cannot reach the robot: no connection to the console"; mode = "offline";
  } else if (r && r.estop && !r.stale) {
    text = "E-STOP ENGAGED"; cls += " latched"; sub = "latched by the commander; reset below"; mode = "latched";
  } else if (!state || !state.commander_alive || !r || r.stale) {
    cls += " unreachable"; sub = "commander not reachable: the request may not arrive"; mode = "unreachable";
  } else {
    sub = busy.includes("estop") ? "sending\u2026" : "stops the arm, latched until reset"; mode = "armed";
  }
  put(b, "className", cls);
  put(b, "disabled", !live);
  put(b.firstChild, "nodeValue", text);
  put(b.querySelector("small"), "textContent", sub);
  if (b.dataset.state !== mode) b.dataset.state = mode;
  put($("estop-reset"), "disabled", !live || !(r && r.estop));
  for (const id of ["calibrate", "autonomy-on", "autonomy-off"]) put($(id), "disabled", !live);
  if (resetToken !== null && (!live || !(r && r.estop))) cancelReset();
}

function renderImage(m) {
  const slot = images[m.sensor + ":" + m.kind];
  if (!slot) return;
  if (m.data === null) {
    slot.img.hidden = true; slot.na.hidden = false; slot.na.textContent = m.note;
    slot.cap.textContent = slot.label;
    slot.img.parentElement.dataset.available = "0";
    return;
  }
  slot.img.src = "data:" + m.mime + ";base64," + m.data;
  slot.img.hidden = false; slot.na.hidden = true;
  slot.cap.textContent = slot.label + (m.p !== null ? "  p=" + m.p.toFixed(4) : "") + "  " + m.age_ms.toFixed(0) + " ms";
  const n = Number(slot.img.parentElement.dataset.updates || 0) + 1;
  slot.img.parentElement.dataset.updates = String(n);
  slot.img.parentElement.dataset.available = "1";
}

function renderServices(rows) {
  const tb = $("services").tBodies[0];
  tb.textContent = "";
  for (const r of rows) {
    const tr = el("tr", { id: "svc-" + r.service + "-" + r.instance, "data-status": r.status });
    const lat = Object.entries(r.latency_ms).map(([k, v]) => k + " " + v).join(", ");
    const st = el("td");
    st.append(el("span", { class: "pill " + (r.status === "alive" ? "ok" : r.status === "dead" ? "bad" : "warn") },
                 r.status + (r.status !== "alive" ? " " + r.since_s.toFixed(0) + " s" : "")));
    tr.append(el("td", {}, r.service + (r.instance !== r.service ? "/" + r.instance : "")), st,
              el("td", {}, r.health === null ? "-" : r.status === "dead" ? "last: " + r.health : r.health), el("td", {}, r.uptime_s !== null ? r.uptime_s.toFixed(0) + " s" : "-"),
              el("td", { class: "lat" }, lat || "-"), el("td", { class: "small" }, r.flags.join(" ")));
    tb.append(tr);
  }
}

function renderPlot(p) {
  const cv = $("plot"), dpr = window.devicePixelRatio || 1;
  const W = cv.clientWidth, H = cv.clientHeight;
  if (cv.width !== Math.round(W * dpr) || cv.height !== Math.round(H * dpr)) {
    cv.width = Math.round(W * dpr); cv.height = Math.round(H * dpr);
  }
  const g = cv.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, W, H);
  const L = 44, R = 8, gap = 22, ph = (H - 20 - gap) / 2, win = p.window_s;
  const x = (t) => L + (W - L - R) * (1 + t / win);
  let pmax = 0.01;
  for (const pts of Object.values(p.p)) for (const [, v] of pts) pmax = Math.max(pmax, v * 1.15);
  const panels = [{ top: 4, max: 1, label: "f", series: [[p.f, COLORS.f]] },
                  { top: 4 + ph + gap, max: pmax, label: "p",
                    series: Object.values(p.p).map((pts, i) => [pts, COLORS.p[i % 4]]) }];
  g.font = "11px system-ui, sans-serif";
  for (const pn of panels) {
    const y = (v) => pn.top + ph * (1 - Math.min(v, pn.max) / pn.max);
    g.strokeStyle = "#e5e7eb"; g.fillStyle = "#6b7280"; g.lineWidth = 1;
    for (let k = 0; k <= 4; k++) {
      const v = pn.max * k / 4;
      g.beginPath(); g.moveTo(L, y(v)); g.lineTo(W - R, y(v)); g.stroke();
      g.fillText(v < 0.1 && v > 0 ? v.toFixed(3) : v.toFixed(2), 2, y(v) + 4);
    }
    g.fillText(pn.label, L + 4, pn.top + 12);
    for (const [pts, color] of pn.series) {
      g.strokeStyle = color; g.lineWidth = 2; g.beginPath();
      pts.forEach(([t, v], i) => (i ? g.lineTo(x(t), y(v)) : g.moveTo(x(t), y(v))));
      g.stroke();
    }
  }
  g.fillStyle = "#6b7280";
  for (let t = -Math.floor(win); t <= 0; t += Math.max(1, Math.round(win / 10))) g.fillText(t + " s", x(t) - 10, H - 4);
  g.strokeStyle = COLORS.slip; g.fillStyle = COLORS.slip; g.lineWidth = 2; g.setLineDash([5, 3]);
  for (const [t, sensor, n] of p.slips) {
    g.beginPath(); g.moveTo(x(t), 4); g.lineTo(x(t), H - 20); g.stroke();
    const label = "slip " + n + " (" + sensor + ")";
    const lw = g.measureText(label).width;
    g.fillText(label, x(t) + 3 + lw > W - R ? x(t) - 3 - lw : x(t) + 3, 16);  // stays inside the plot
  }
  g.setLineDash([]);
  let fmax = 0;
  for (const [, v] of p.f) fmax = Math.max(fmax, v);
  cv.dataset.fmax = fmax.toFixed(3);
  cv.dataset.points = String(p.f.length);
  cv.dataset.slips = String(p.slips.length);
}

// ---- controls -----------------------------------------------------------------------------
function cancelReset() {
  resetToken = null;
  $("reset-confirm-box").hidden = true;
}

$("estop").addEventListener("click", () => send({ op: "estop" }));
$("estop-reset").addEventListener("click", () => send({ op: "estop_reset_arm" }));
$("reset-confirm").addEventListener("click", () => {
  if (resetToken !== null) send({ op: "estop_reset", token: resetToken });
  cancelReset();
});
$("reset-cancel").addEventListener("click", cancelReset);
$("calibrate").addEventListener("click", () => send({ op: "calibrate" }));
$("autonomy-on").addEventListener("click", () => send({ op: "autonomy", enable: true }));
$("autonomy-off").addEventListener("click", () => send({ op: "autonomy", enable: false }));

setLive(false, "starting");
connect();
