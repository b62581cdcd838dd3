// Assent console page: plain JS, no framework, nothing fetched from outside this origin.
// Live state comes over the websocket /api/v1/live (JSON state ~10 Hz + JPEG frames);
// keys (keydown AND keyup, also inside the same-origin viser iframe) become pedal/ack/estop.
"use strict";

const $ = (id) => document.getElementById(id);
const KEYS_DEFAULT = { hold0: "Space", hold1: "KeyB", stop: "Escape" };
const keys = Object.assign({}, KEYS_DEFAULT, JSON.parse(localStorage.getItem("assent.keys") || "{}"));
const S = { ws: null, clientId: null, control: { you: false, holder: null }, state: null, held: new Set(),
  frame: null, masks: {}, lastSession: null, binding: null, pressedStep: null, scenes: {} };

// ---------------------------------------------------------------- websocket
function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/v1/live`);
  ws.binaryType = "blob";
  S.ws = ws;
  ws.onopen = () => { setConn(true); };
  ws.onclose = () => { setConn(false); S.control = { you: false, holder: null }; renderControl(); setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") { showFrame(ev.data); return; }
    const m = JSON.parse(ev.data);
    if (m.type === "welcome") { S.clientId = m.client_id; S.control = m.control; renderControl(); }
    else if (m.type === "state") { S.state = m; S.control = m.control; render(); }
    else if (m.type === "refused") { flash(m.reason, true); }
    else if (m.type === "control") { if (m.you !== undefined) S.control.you = m.you; }
    else if (m.type === "event" && m.kind === "ack_refused") { flash(`acknowledgement refused: ${m.data.reason}`, true); }
    else if (m.type === "input_result") { if (m.result === "refused") flash(`${m.kind || "input"} refused: ${m.reason}`, true); else flash("plan ready", false); }
    else if (m.type === "session_ended") { loadSessions(); }
  };
}
function send(msg) { if (S.ws && S.ws.readyState === 1) S.ws.send(JSON.stringify(msg)); }
function setConn(on) { const c = $("conn"); c.textContent = on ? "connected" : "offline"; c.className = "pill " + (on ? "on" : "off"); }
// heartbeats every 100 ms while holding control; the largest gap between two sends is kept for diagnosis
S.hb = { last: null, maxGapMs: 0 };
setInterval(() => {
  if (!S.control.you) { S.hb.last = null; return; }
  const now = performance.now();
  if (S.hb.last !== null) S.hb.maxGapMs = Math.max(S.hb.maxGapMs, now - S.hb.last);
  S.hb.last = now;
  send({ type: "heartbeat" });
}, 100);
window.assentDiagnostics = () => ({ heartbeatMaxGapMs: S.hb.maxGapMs });

// ---------------------------------------------------------------- commands
function currentStep() {
  const snap = S.state && S.state.snapshot; if (!snap || !snap.steps) return null;
  return snap.steps.find((s) => s.id === snap.current_step) || null;
}
function pedal(pressed, source) {
  const st = currentStep();
  const msg = { type: "pedal", pressed, source };
  if (pressed && st && st.state === "awaiting_ack") { msg.step_id = st.id; msg.digest = st.digest; }
  if (!S.control.you) { if (pressed) flash("take control first: this page is watching", true); return; }
  if (pressed) send({ type: "heartbeat" });  // a press proves the page is alive: the heartbeat it carries is fresh
  send(msg);
}
function estop(source) { send({ type: "estop", source }); }

function holdKeys() { return [keys.hold0, keys.hold1].filter(Boolean); }
function onKeyDown(e) {
  if (S.binding) { e.preventDefault(); keys[S.binding] = e.code; localStorage.setItem("assent.keys", JSON.stringify(keys)); S.binding = null; renderKeys(); return; }
  if (e.target && (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") && e.code !== keys.stop) return;
  if (e.code === keys.stop) { e.preventDefault(); estop(`key:${e.code}`); return; }
  if (holdKeys().includes(e.code)) {
    e.preventDefault();
    if (e.repeat || S.held.has(e.code)) return;
    S.held.add(e.code);
    if (S.held.size === 1) pedal(true, `key:${e.code}`);
  }
}
function onKeyUp(e) {
  if (holdKeys().includes(e.code)) {
    e.preventDefault();
    if (!S.held.delete(e.code)) return;
    if (S.held.size === 0) pedal(false, `key:${e.code}`);
  }
}
function releaseAll(why) { if (S.held.size) { S.held.clear(); pedal(false, why); } }
function listen(win) {
  win.addEventListener("keydown", onKeyDown, true);
  win.addEventListener("keyup", onKeyUp, true);
  win.addEventListener("blur", () => releaseAll("focus-lost"));
}
listen(window);
// the viser iframe is same-origin (served by the console), so its key events are ours too
$("viser").addEventListener("load", () => { try { listen($("viser").contentWindow); } catch (err) { console.warn(err); } });
// focus moving between the page and the iframe blurs one window; keep a held key held then
window.addEventListener("blur", () => {});

$("estop").addEventListener("click", () => estop("button"));
$("take-control").addEventListener("click", () => send({ type: S.control.you ? "release_control" : "take_control" }));
$("ack").addEventListener("click", () => {
  const st = currentStep(); if (!st) return;
  if (!S.control.you) { flash("take control first: this page is watching", true); return; }
  send({ type: "ack", step_id: st.id, digest: st.digest, source: "button" });
});
const hold = $("hold");
hold.addEventListener("pointerdown", (e) => { hold.setPointerCapture(e.pointerId); hold.classList.add("active"); pedal(true, "button"); });
const holdUp = () => { if (hold.classList.contains("active")) { hold.classList.remove("active"); pedal(false, "button"); } };
hold.addEventListener("pointerup", holdUp); hold.addEventListener("pointercancel", holdUp); hold.addEventListener("lostpointercapture", holdUp);

$("start").addEventListener("click", async () => {
  $("start-error").textContent = ""; $("start").disabled = true;
  const scene = $("scene").value, task = S.scenes[scene];
  setBanner("busy", "Starting", `building the scene, perceiving, planning (${task || "?"})…`);
  try {
    const r = await fetch("/api/v1/sessions", { method: "POST", headers: { "content-type": "application/json" },
      body: JSON.stringify({ task, scene, seed: Number($("seed").value) }) });
    const body = await r.json();
    if (!r.ok) $("start-error").textContent = typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail);
    else if (!S.control.you) send({ type: "take_control" });
  } catch (err) { $("start-error").textContent = String(err); }
  $("start").disabled = false;
});

document.querySelectorAll(".key").forEach((b) => b.addEventListener("click", () => {
  S.binding = b.dataset.bind; renderKeys(); b.blur();
}));

// the page offers each scene with the task it is built for; Start runs that task
async function loadScenes() {
  const r = await fetch("/api/v1/scenes"); const body = await r.json();
  S.scenes = Object.fromEntries(body.data.map((s) => [s.name, s.task]));
  $("scene").innerHTML = body.data.map((s) => `<option value="${esc(s.name)}">${esc(s.name)} · ${esc(s.task || "?")}</option>`).join("");
  if (body.data.length) $("scene").value = body.data[0].name;
}
const esc = (x) => String(x).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
async function loadSessions() {
  const r = await fetch("/api/v1/sessions?limit=5"); const body = await r.json();
  $("sessions").innerHTML = body.data.length ? body.data.map((s) => {
    const replay = s.recording_path ? ` · <a href="/viser/?playbackPath=/api/v1/sessions/${s.id}/recording" target="_blank">replay</a>` : "";
    return `<li><span class="mono">${s.id}</span> ${s.scene} · seed ${s.seed} · <b>${s.outcome || s.status}</b><br>` +
      `<a href="/api/v1/sessions/${s.id}" target="_blank">review</a> · <a href="/api/v1/sessions/${s.id}/events" target="_blank">events</a>${replay}</li>`;
  }).join("") : `<li class="muted">none yet</li>`;
  const last = body.data.find((s) => s.recording_path);
  if (last) { const a = $("replay-link"); a.hidden = false; a.href = `/viser/?playbackPath=/api/v1/sessions/${last.id}/recording`; }
}
setInterval(loadSessions, 5000);

// ---------------------------------------------------------------- rendering
function flash(text, bad) { const m = $("message"); m.textContent = text; m.style.color = bad ? "var(--bad)" : ""; }
function setBanner(cls, title, detail) { const b = $("banner"); b.className = "banner " + cls; $("banner-title").textContent = title; $("banner-detail").textContent = detail || ""; }
const keyName = (code) => code === "Space" ? "Space" : code.replace(/^Key/, "").replace(/^Digit/, "");
function renderKeys() {
  for (const k of ["hold0", "hold1", "stop"]) { const b = $("key-" + k); b.textContent = S.binding === k ? "press…" : keyName(keys[k] || ""); b.classList.toggle("listening", S.binding === k); }
  $("estop-key").textContent = keyName(keys.stop);
}
function renderControl() {
  const c = $("control-status"), you = S.control.you;
  c.textContent = you ? "you hold control" : S.control.holder ? "watching (another console holds control)" : "watching";
  c.className = "pill " + (you ? "ctrl" : "watch");
  $("take-control").textContent = you ? "Release control" : "Take control";
}
function render() {
  renderControl();
  const st = S.state, snap = st.snapshot, sess = st.session;
  if (!sess || !snap) { return; }
  $("session-info").textContent = `session ${sess.id} · ${sess.task} · ${sess.scene} · seed ${sess.seed}` + (sess.running ? "" : ` · ended (${sess.outcome})`);
  // steps
  const steps = snap.steps || [];
  $("steps").innerHTML = steps.length ? steps.map((s) =>
    `<li class="${s.state}" data-step="${esc(s.id)}"><span><span class="nm">${esc(s.name)}</span><span class="kd">${KIND[s.kind] || s.kind}</span></span><span class="state">${s.state.replace("_", " ")}</span></li>`).join("")
    : `<li class="muted">${snap.message || "no plan yet"}</li>`;
  const cur = currentStep();
  $("ack").disabled = !(cur && cur.state === "awaiting_ack" && cur.kind === "acknowledge");
  $("hold").disabled = !(cur && cur.kind === "hold_to_run" && !snap.finished);
  // tool
  const ts = $("tool-state");
  const moving = !!snap.moving;
  const runs = cur && cur.state === "executing" && cur.kind !== "hold_to_run";  // runs to completion
  ts.textContent = snap.estopped ? "emergency stop" : moving ? "moving" : (cur && cur.state === "executing" ? (cur.kind === "hold_to_run" ? "halted — hold to run" : `moving (${cur.name})`) : "holding");
  ts.className = moving || runs ? "moving" : "halted";
  const T = snap.tool && (snap.tool.T_cam_tool_estimate || null);
  $("tool-pos").textContent = T ? `cam [${[T[0][3], T[1][3], T[2][3]].map((v) => (1000 * v).toFixed(1)).join(", ")}] mm` : "—";
  // banner
  const faults = Object.entries(snap.faults || {});
  if (snap.estopped) setBanner("stopped", "Emergency stop", snap.message);
  else if (faults.length) setBanner("fault", `Fault: ${faults.map(([n]) => n).join(", ")} — the tool holds`, faults.map(([n, r]) => `${n}: ${r}`).join("; "));
  else if (snap.finished) setBanner(snap.outcome === "done" ? "done" : "stopped", snap.outcome === "done" ? `${sess.task} complete` : `Ended: ${snap.outcome}`, snap.message);
  else if (snap.input && snap.input.kind === "click") setBanner("await", "Click", `${snap.input.prompt} — on the live image or in the 3D view` + (snap.input.error ? ` (last click refused: ${snap.input.error})` : ""));
  else if (snap.input && snap.input.kind === "choice") setBanner("await", "Choose", snap.input.prompt + (snap.input.error ? ` (refused: ${snap.input.error})` : ""));
  else if (cur && cur.state === "awaiting_ack") setBanner("await", cur.kind === "hold_to_run" ? `Hold ${keyName(keys.hold0)} to run: ${cur.name}` : `Acknowledge: ${cur.name}`, `${cur.description || ""} — press ${keyName(keys.hold0)} / ${keyName(keys.hold1)} or the button`);
  else if (moving || runs) setBanner("moving", `Moving: ${cur ? cur.name : ""}`, cur && cur.kind === "hold_to_run" ? "release the key to stop" : `${cur.name} runs to completion — Escape stops`);
  else if (cur && cur.state === "executing") setBanner("halted", "Halted", `hold ${keyName(keys.hold0)} to resume`);
  else if (snap.withdrawn && !snap.plan) setBanner("await", "Plan withdrawn — the scene moved", `${snap.withdrawn.reason}; planning again`);
  else setBanner("busy", snap.phase || "working", snap.message);
  // the plan's figures and the measurements, with the units the gesture gives
  const ov = st.overlay;
  const rows = figureRows((ov && ov.figures) || []);
  if (snap.plan && snap.plan.digest) rows.push(`<tr><td>plan digest</td><td class="mono">${esc(snap.plan.digest.slice(0, 12))}</td></tr>`);
  $("figures").innerHTML = rows.join("") || `<tr><td class="muted">${esc(snap.message || "—")}</td></tr>`;
  const mrows = figureRows(snap.measurements || []);
  $("measurements").innerHTML = mrows.join("") || `<tr><td class="muted">—</td></tr>`;
  renderChoice(snap);
  $("cam-hint").textContent = snap.input && snap.input.kind === "click" ? "click to answer: " + snap.input.prompt : "";
  $("cam").classList.toggle("clickable", !!(snap.input && snap.input.kind === "click"));
  const p = st.period;
  $("period").textContent = p && p.ticks ? `control ${p.target_ms.toFixed(1)} ms · measured mean ${p.mean_ms.toFixed(2)} ms, p99 ${p.p99_ms.toFixed(2)} ms` : "";
  if (!snap.finished && snap.message) flash(snap.message, false);
  if (sess.id !== S.lastSession) { S.lastSession = sess.id; S.frame = null; S.masks = {}; }
  renderLegend(ov);
  draw();
}
const KIND = { acknowledge: "acknowledge", hold_to_run: "hold to run", automatic: "automatic" };
function fmtFig(f) {
  if (f.value === null || f.value === undefined) return "—";
  return `${Number(f.value).toFixed(f.digits === undefined ? 1 : f.digits)}${f.unit ? " " + f.unit : ""}`;
}
function figureRows(figs) { return figs.map((f) => `<tr><td>${esc(f.label)}</td><td>${esc(fmtFig(f))}</td></tr>`); }
const rgb = (c, a) => c ? `rgba(${c[0]},${c[1]},${c[2]},${a !== undefined ? a : (c.length > 3 ? c[3] / 255 : 1)})` : "#fff";
// the legend: each primitive's label in its colour, then the tool
function renderLegend(ov) {
  const prims = (ov && ov.primitives) || [];
  const key = prims.map((p) => p.id).join("|");
  if (key === S.legendKey) return;
  S.legendKey = key;
  const sw = (p) => p.type === "mask" ? `background:${rgb(p.color, 0.55)}` : p.type === "polyline" && p.dashed ? `border:1px dashed ${rgb(p.color)}` : `background:${rgb(p.color)}`;
  $("legend").innerHTML = prims.map((p) => `<span><i class="sw" style="${sw(p)}"></i>${esc(p.label || p.id)}</span>`).join("") +
    `<span><i class="sw tool"></i>tool</span>`;
}
function maskImage(p) {
  let m = S.masks[p.id];
  if (!m || m.url !== p.url) { m = S.masks[p.id] = { url: p.url, img: null }; const img = new Image(); img.onload = () => { m.img = img; draw(); }; img.src = p.url; }
  return m.img;
}
function showFrame(blob) {
  const url = URL.createObjectURL(blob); const img = new Image();
  img.onload = () => { if (S.frame) URL.revokeObjectURL(S.frame.src); S.frame = img; draw(); };
  img.src = url;
}

// ---------------------------------------------------------------- overlay
function draw() {
  const cv = $("cam"), g = cv.getContext("2d");
  const W = (S.frame && S.frame.naturalWidth) || 640, H = (S.frame && S.frame.naturalHeight) || 480;
  if (cv.width !== W) { cv.width = W; cv.height = H; }
  g.fillStyle = "#05080b"; g.fillRect(0, 0, W, H);
  if (S.frame) g.drawImage(S.frame, 0, 0, W, H);
  else { g.fillStyle = "#7f93a8"; g.font = "16px system-ui"; g.textAlign = "center"; g.fillText("no image yet", W / 2, H / 2); g.textAlign = "start"; }
  const st = S.state; if (!st || !st.snapshot) return;
  const ov = st.overlay;
  const lw = Math.max(1.5, W / 320);
  if (ov) drawPrimitives(g, ov, W, H, lw);
  const T = st.snapshot.tool && st.snapshot.tool.T_cam_tool_estimate, cam = st.camera;
  if (T && cam && T[2][3] > 0) {
    const u = cam.fx * T[0][3] / T[2][3] + cam.cx, v = cam.fy * T[1][3] / T[2][3] + cam.cy;
    const sx = W / cam.width, sy = H / cam.height;
    g.strokeStyle = "#fff"; g.lineWidth = lw; g.beginPath(); g.arc(u * sx, v * sy, 7, 0, 2 * Math.PI); g.stroke();
    g.beginPath(); g.moveTo(u * sx - 11, v * sy); g.lineTo(u * sx + 11, v * sy); g.moveTo(u * sx, v * sy - 11); g.lineTo(u * sx, v * sy + 11); g.stroke();
  }
}
// the plan's primitives, by type (masks first, then lines, arrows, frames, points on top)
function drawPrimitives(g, ov, W, H, lw) {
  const sx = ov.size ? W / ov.size[0] : 1, sy = ov.size ? H / ov.size[1] : 1, P = (p) => [p[0] * sx, p[1] * sy];
  const prims = ov.primitives || [], order = { mask: 0, polyline: 1, arrow: 2, frame: 3, point: 4 };
  for (const p of [...prims].sort((a, b) => order[a.type] - order[b.type])) {
    if (p.type === "mask") { const img = maskImage(p); if (img) g.drawImage(img, 0, 0, W, H); }
    else if (p.type === "polyline") {
      const pts = p.uv.map(P); g.strokeStyle = rgb(p.color, p.dashed ? 0.6 : 1); g.lineWidth = p.dashed ? 1 : lw; g.setLineDash(p.dashed ? [6, 5] : []);
      g.beginPath(); g.moveTo(pts[0][0], pts[0][1]); for (const q of pts.slice(1)) g.lineTo(q[0], q[1]); if (p.closed) g.closePath(); g.stroke(); g.setLineDash([]);
    } else if (p.type === "arrow") arrow(g, P(p.uv[0]), P(p.uv[1]), rgb(p.color), lw * 1.4);
    else if (p.type === "frame") {
      const o = P(p.origin); ["#ff5050", "#3cc878", "#5aaaff"].forEach((c, i) => line(g, o, P(p.axes[i]), c, lw));
      label(g, o, p.label, rgb(p.color));
    } else if (p.type === "point") mark(g, P(p.uv), rgb(p.color), p.marker, p.label, lw);
  }
}
function line(g, a, b, c, w, dash) { g.strokeStyle = c; g.lineWidth = w; g.setLineDash(dash || []); g.beginPath(); g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); g.stroke(); g.setLineDash([]); }
function arrow(g, a, b, c, w) {
  line(g, a, b, c, w); const ang = Math.atan2(b[1] - a[1], b[0] - a[0]), h = 14;
  g.fillStyle = c; g.beginPath(); g.moveTo(b[0], b[1]);
  g.lineTo(b[0] - h * Math.cos(ang - 0.4), b[1] - h * Math.sin(ang - 0.4)); g.lineTo(b[0] - h * Math.cos(ang + 0.4), b[1] - h * Math.sin(ang + 0.4)); g.fill();
}
function mark(g, p, c, shape, text, lw) {
  g.fillStyle = c; g.strokeStyle = c; g.lineWidth = lw;
  g.beginPath();
  if (shape === "ring") g.arc(p[0], p[1], 7, 0, 2 * Math.PI), g.stroke();
  else if (shape === "diamond") { g.moveTo(p[0], p[1] - 7); g.lineTo(p[0] + 7, p[1]); g.lineTo(p[0], p[1] + 7); g.lineTo(p[0] - 7, p[1]); g.closePath(); g.fill(); }
  else if (shape === "cross") { g.moveTo(p[0] - 7, p[1] - 7); g.lineTo(p[0] + 7, p[1] + 7); g.moveTo(p[0] + 7, p[1] - 7); g.lineTo(p[0] - 7, p[1] + 7); g.stroke(); }
  else { g.arc(p[0], p[1], 5, 0, 2 * Math.PI); g.fill(); g.strokeStyle = "#000"; g.lineWidth = 1; g.stroke(); }
  label(g, p, text, c);
}
function label(g, p, text, c) {
  if (!text) return;
  g.font = "600 13px system-ui"; g.lineWidth = 3; g.strokeStyle = "rgba(0,0,0,.8)"; g.strokeText(text, p[0] + 9, p[1] - 8); g.fillStyle = c; g.fillText(text, p[0] + 9, p[1] - 8);
}

// a choice the gesture asks for (e.g. deep or point suture): one button per option, under the banner
function renderChoice(snap) {
  let box = $("choice");
  if (!box) { box = document.createElement("div"); box.id = "choice"; box.dataset.testid = "choice"; $("banner").appendChild(box); }
  const inp = snap.input && snap.input.kind === "choice" && !snap.finished ? snap.input : null;
  const key = inp ? inp.prompt + "|" + inp.options.join("|") + "|" + inp.pending : "";
  if (box.dataset.key === key) return;
  box.dataset.key = key;
  box.innerHTML = "";
  if (!inp) return;
  for (const o of inp.options) {
    const b = document.createElement("button");
    b.textContent = o; b.dataset.option = o; b.disabled = !!inp.pending;
    b.addEventListener("click", () => {
      if (!S.control.you) { flash("take control first: this page is watching", true); return; }
      const st = S.state;
      send({ type: "input", kind: "choice", value: o, session_id: st && st.session && st.session.id, source: "button" });
      flash(`chose ${o}`, false);
    });
    box.appendChild(b);
  }
}

// a click on the live image while the gesture asks for one: left-image pixels to the supervisor
$("cam").addEventListener("click", (e) => {
  const st = S.state, snap = st && st.snapshot;
  if (!snap || !snap.input || snap.input.kind !== "click") return;
  if (!S.control.you) { flash("take control first: this page is watching", true); return; }
  const cv = $("cam"), r = cv.getBoundingClientRect(), cam = st.camera;
  const W = cam ? cam.width : cv.width, H = cam ? cam.height : cv.height;
  const uv = [(e.clientX - r.left) * W / r.width, (e.clientY - r.top) * H / r.height];
  send({ type: "input", kind: "click", uv, session_id: st.session && st.session.id, source: "image" });
  flash(`click sent at (${uv[0].toFixed(0)}, ${uv[1].toFixed(0)}) px`, false);
});

// ---------------------------------------------------------------- security: sign-in, session ids, audit banner
// (self-contained: wraps send/render/fetch rather than editing them)
// Signed out (401 from any request, e.g. the cookie expired): back to the login page.
{ const fetchBase = window.fetch.bind(window);
  window.fetch = async (...args) => { const r = await fetchBase(...args); if (r.status === 401) location.replace("/login"); return r; }; }
// Every message names the session it acts on (the server refuses one for another session).
{ const sendBase = send;
  send = (msg) => { const sid = S.state && S.state.session && S.state.session.id;
    sendBase(sid && msg.session_id === undefined ? Object.assign({ session_id: sid }, msg) : msg); }; }
// The audit log cannot be written: nothing moves until it can; say so above everything else.
{ const renderBase = render;
  render = () => { renderBase(); const a = S.state && S.state.audit;
    if (a && a.ok === false) setBanner("fault", "Audit log cannot be written — motion is refused", a.reason || ""); }; }
// A reviewer watches: the control button says so.
{ const renderControlBase = renderControl;
  renderControl = () => { renderControlBase(); if (S.role === "reviewer") { $("take-control").disabled = true; $("take-control").textContent = "Reviewer (watch only)"; } }; }
{ const connectBase = connect;
  connect = () => { connectBase(); const ws = S.ws, onmsg = ws.onmessage;
    ws.onmessage = (ev) => { if (typeof ev.data === "string") { const m = JSON.parse(ev.data);
      if (m.type === "welcome") S.role = m.role;
      if (m.type === "audit" && !m.ok) setBanner("fault", "Audit log cannot be written — motion is refused", m.reason || ""); }
      onmsg(ev); };
    const onclose = ws.onclose;  // a refused handshake (signed out): check before reconnecting
    ws.onclose = (ev) => { fetch("/api/v1/whoami").catch(() => {}); onclose(ev); }; }; }

renderKeys(); loadScenes(); loadSessions(); connect(); draw();
