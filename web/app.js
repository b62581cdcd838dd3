// Assent console page: plain JS, no framework, nothing fetched from outside this origin.
// Live state comes over the websocket /api/v1/live, owned by a Web Worker (live-worker.js: its
// heartbeats do not wait for this thread, which also runs the 3D view); keys (keydown AND keyup,
// also inside the same-origin viser iframe) become pedal/ack/estop (bindings: keys.js).
"use strict";

const $ = (id) => document.getElementById(id);
const S = { clientId: null, role: null, control: { you: false, holder: null }, state: null, held: new Set(),
  frame: null, masks: {}, lastSession: null, binding: null, scenes: {}, note: null, conn: false,
  diag: { keyup: [], haltShown: [], frames: [], framesIn: 0 } };

// ---------------------------------------------------------------- the live channel (a worker)
const live = new Worker("/static/live-worker.js");
live.onmessage = (ev) => {
  const m = ev.data;
  if (m.kind === "frame") showFrame(m.data);
  else if (m.kind === "text") onMessage(JSON.parse(m.data));
  else if (m.kind === "open") setConn(true);
  else if (m.kind === "close") { setConn(false); S.control = { you: false, holder: null }; renderControl(); fetch("/api/v1/whoami").catch(() => {}); }
  else if (m.kind === "released") { S.held.clear(); viewHold(false); note(`the hold was released: ${m.why}`, "bad"); }
  else if (m.kind === "stats") S.diag.worker = m.stats;
};
live.postMessage({ cmd: "connect", url: `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/v1/live` });
// the worker sends heartbeats only while this thread shows it is alive (and the page is visible)
setInterval(() => live.postMessage({ cmd: "alive", visible: !document.hidden, stats: true }), 100);
// every message names the session the page shows (the server refuses one for another session)
function send(msg) {
  const sid = S.state && S.state.session && S.state.session.id;
  live.postMessage({ cmd: "send", msg: sid && msg.session_id === undefined ? Object.assign({ session_id: sid }, msg) : msg });
}
function onMessage(m) {
  if (m.type === "welcome") { S.clientId = m.client_id; S.role = m.role; S.control = m.control; renderControl(); }
  else if (m.type === "state") {
    const wasMine = S.control.you;
    S.state = m; S.control = m.control;
    // the state may tell of the hand-over before the control message does: say so either way
    if (wasMine && !S.control.you && S.control.holder) note("control was taken from this page by another page", "bad");
    render();
  }
  else if (m.type === "refused") { if (!(m.for === "estop" && !running())) note(m.reason, "bad"); }  // nothing ran: nothing to stop
  else if (m.type === "control") onControl(m);
  else if (m.type === "event") onEvent(m);
  else if (m.type === "input_result") { if (m.result === "refused") note(`${m.kind || "input"} refused: ${m.reason}`, "bad"); else note("plan ready", "ok"); }
  else if (m.type === "session_ended") loadSessions();
  else if (m.type === "audit" && !m.ok) setBanner("fault", "Audit log cannot be written — motion is refused", m.reason || "");
}
function onControl(m) {
  if (m.you !== undefined) { S.control.you = m.you; S.control.holder = m.holder; renderControl(); return; }
  const wasMine = S.control.you;
  S.control.holder = m.holder; S.control.you = m.holder !== null && m.holder === S.clientId;
  S.control.vacated = m.holder === null ? { reason: m.reason || "control was released" } : null;
  if (wasMine && !S.control.you && m.holder) note(`control was taken from this page: ${m.reason}`, "bad");
  renderControl();
}
// a halt reaches the page as an event at once (the state follows within 100 ms): show it now
function onEvent(m) {
  if (m.kind === "ack_refused") note(`acknowledgement refused: ${m.data.reason}`, "bad");
  if (m.kind === "plan_withdrawn") note(`plan withdrawn: ${m.data.reason} — a fresh plan follows`, "bad");
  if ((m.kind === "halt" || m.kind === "estop") && S.state && S.state.snapshot) {
    const snap = S.state.snapshot;
    S.state.snapshot = Object.assign({}, snap, { moving: false, halt: m.kind === "halt"
      ? { cause: m.data.cause, reason: m.data.reason, source: m.data.source, t: m.t }
      : { cause: "estop", reason: `emergency stop by ${m.data.source}`, source: m.data.source, t: m.t } });
    render();
  }
}
function setConn(on) { S.conn = on; const c = $("conn"); c.textContent = on ? "connected" : "offline"; c.className = "pill " + (on ? "on" : "off"); }
window.assentDiagnostics = () => ({ heartbeatMaxGapMs: S.diag.worker ? S.diag.worker.maxGapMs : null, worker: S.diag.worker,
  keyup: S.diag.keyup.slice(), haltShown: S.diag.haltShown.slice(), framesIn: S.diag.framesIn,
  viewFrames: viewPace() ? viewPace().frames : null });

// ---------------------------------------------------------------- commands
const snapshot = () => S.state && S.state.snapshot;
const running = () => { const st = S.state; return !!(st && st.session && st.session.running && st.snapshot && !st.snapshot.finished); };
function currentStep() {
  const snap = snapshot(); if (!snap || !snap.steps) return null;
  return snap.steps.find((s) => s.id === snap.current_step) || null;
}
function pedal(pressed, source) {
  if (!pressed) { send({ type: "pedal", pressed: false, source }); return; }  // a release is always sent
  if (!running()) { note("no session is running — start one", "info"); return; }
  if (!S.control.you) { note("this page is watching: take control first", "bad"); return; }
  const st = currentStep();
  const msg = { type: "pedal", pressed: true, source };
  if (st && st.state === "awaiting_ack") { msg.step_id = st.id; msg.digest = st.digest; }
  send({ type: "heartbeat" });  // a press proves the page is alive: the heartbeat it carries is fresh
  send(msg);
}
function estop(source) { send({ type: "estop", source }); }
function abort() {
  if (!running()) return;
  if (!S.control.you) {
    if (S.control.holder) { note("another console holds control: take control to abort (Esc stops from any page)", "bad"); return; }
    send({ type: "take_control" });  // nobody holds it (an orphaned session): take it, then abort
  }
  send({ type: "abort", source: "button" });
}
function takeControl() {
  if (document.hidden) return;  // a hidden page cannot take control
  if (S.control.you) { send({ type: "release_control" }); return; }
  const holder = S.control.holder;
  if (!holder) { send({ type: "take_control" }); return; }
  ask(`Console ${holder}${S.control.holder_who ? ` (${S.control.holder_who})` : ""} holds control. Take it? ` +
      "That page is told, and its hold (if any) is released.", "Take control", () => send({ type: "take_control" }));
}

// ---------------------------------------------------------------- keys (minimal work: send first)
function viewPace() { try { return $("viser").contentWindow.assentPace || null; } catch (e) { return null; } }
// while a hold key is held the 3D view draws only if its frames are cheap (viser-pace.js)
function viewHold(on) { const p = viewPace(); if (p) p.hold(on); }
function onKeyDown(e) {
  if (Keys.isStop(e.code)) {  // a stop key stops, always — also while a key is being bound
    e.preventDefault(); estop(`key:${e.code}`);
    if (S.binding && S.binding !== "stop") note(Keys.refusal(S.binding, e.code), "bad");
    S.binding = null; hideAsk(); renderKeys(); return;
  }
  if (S.binding) { e.preventDefault(); const why = Keys.bind(S.binding, e.code); S.binding = null; renderKeys(); if (why) note(why, "bad"); return; }
  if (e.target && (e.target.tagName === "INPUT" || e.target.tagName === "SELECT")) return;
  if (Keys.isHold(e.code)) {
    e.preventDefault();
    if (e.repeat || S.held.has(e.code)) return;
    S.held.add(e.code);
    if (S.held.size === 1) { pedal(true, `key:${e.code}`); viewHold(true); }
  }
}
function onKeyUp(e) {
  if (!Keys.isHold(e.code)) return;
  e.preventDefault();
  if (!S.held.delete(e.code)) return;
  if (S.held.size === 0) { pedal(false, `key:${e.code}`); S.diag.keyup.push(Date.now()); viewHold(false); }
}
function releaseAll(why) { if (S.held.size) { S.held.clear(); pedal(false, why); viewHold(false); } }
function listen(win) {
  win.addEventListener("keydown", onKeyDown, true);
  win.addEventListener("keyup", onKeyUp, true);
}
listen(window);
// the viser iframe is same-origin (served by the console), so its key events are ours too; focus
// moving between the page and the iframe blurs one window: a held key stays held then
$("viser").addEventListener("load", () => { try { listen($("viser").contentWindow); } catch (err) { console.warn(err); } });
// a hidden page releases its hold, and gives up control of a step that executes (it cannot watch it)
document.addEventListener("visibilitychange", () => {
  live.postMessage({ cmd: "alive", visible: !document.hidden });
  if (!document.hidden) return;
  releaseAll("page-hidden");
  const cur = currentStep();
  if (S.control.you && cur && cur.state === "executing") send({ type: "release_control", reason: "the page was hidden or closed mid-step" });
});

// ---------------------------------------------------------------- buttons
$("estop").addEventListener("click", () => estop("button"));
$("take-control").addEventListener("click", takeControl);
$("abort").addEventListener("click", abort);
$("ack").addEventListener("click", () => {
  const st = currentStep(); if (!st) return;
  if (!S.control.you) { note("this page is watching: take control first", "bad"); return; }
  send({ type: "ack", step_id: st.id, digest: st.digest, source: "button" });
});
const hold = $("hold");
hold.addEventListener("pointerdown", (e) => { if (hold.disabled) return; hold.setPointerCapture(e.pointerId); hold.classList.add("active"); pedal(true, "button"); viewHold(true); });
const holdUp = () => { if (hold.classList.contains("active")) { hold.classList.remove("active"); pedal(false, "button"); viewHold(false); } };
hold.addEventListener("pointerup", holdUp); hold.addEventListener("pointercancel", holdUp); hold.addEventListener("lostpointercapture", holdUp);
$("banner-actions").addEventListener("click", (e) => {
  const act = e.target && e.target.dataset && e.target.dataset.act;
  if (act === "take") takeControl(); else if (act === "abort") abort();
});
$("ask-no").addEventListener("click", hideAsk);
$("ask-yes").addEventListener("click", () => { const fn = S.askYes; hideAsk(); if (fn) fn(); });

$("start").addEventListener("click", () => {
  const snap = snapshot(), cur = currentStep();
  if (running() && cur && cur.state === "awaiting_ack") {
    ask(`Session ${S.state.session.id} awaits acknowledgement of '${cur.name}'. Starting a new session ends it (aborted). Start anyway?`,
        "Start anyway", startSession);
    return;
  }
  if (running() && snap && !snap.moving && !(cur && cur.state === "executing")) {
    ask(`Session ${S.state.session.id} is still running (${snap.phase}). Starting a new session ends it. Start anyway?`, "Start anyway", startSession);
    return;
  }
  startSession();
});
async function startSession() {
  $("start-error").textContent = ""; $("start-abort").hidden = true; $("start").disabled = true;
  const scene = $("scene").value, task = S.scenes[scene];
  setBanner("busy", "Starting", `building the scene, perceiving, planning (${task || "?"})…`);
  try {
    const r = await fetch("/api/v1/sessions", { method: "POST", headers: { "content-type": "application/json" },
      body: JSON.stringify({ task, scene, seed: Number($("seed").value) }) });
    const body = await r.json();
    if (!r.ok) {
      $("start-error").textContent = typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail);
      $("start-abort").hidden = !(r.status === 409 && /abort/.test($("start-error").textContent));
    } else if (!S.control.you && !document.hidden) send({ type: "take_control" });
  } catch (err) { $("start-error").textContent = String(err); }
  $("start").disabled = false;
}
$("start-abort").addEventListener("click", abort);

document.querySelectorAll(".key[data-bind]").forEach((b) => b.addEventListener("click", () => {
  S.binding = b.dataset.bind; renderKeys(); b.blur();
}));
$("stop-keys").addEventListener("click", (e) => {
  const code = e.target && e.target.dataset && e.target.dataset.unbind;
  if (code) { const why = Keys.unbindStop(code); if (why) note(why, "bad"); renderKeys(); }
});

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
    return `<li><span class="mono">${esc(s.id)}</span> ${esc(s.scene)} · seed ${esc(s.seed)} · <b>${esc(s.outcome || s.status)}</b><br>` +
      `<a href="/api/v1/sessions/${s.id}" target="_blank">review</a> · <a href="/api/v1/sessions/${s.id}/events" target="_blank">events</a>${replay}</li>`;
  }).join("") : `<li class="muted">none yet</li>`;
  const last = body.data.find((s) => s.recording_path);
  if (last) { const a = $("replay-link"); a.hidden = false; a.href = `/viser/?playbackPath=/api/v1/sessions/${last.id}/recording`; }
}
setInterval(loadSessions, 5000);
// signed out (401 from any request, e.g. the cookie expired): back to the login page
{ const fetchBase = window.fetch.bind(window);
  window.fetch = async (...args) => { const r = await fetchBase(...args); if (r.status === 401) location.replace("/login"); return r; }; }

// ---------------------------------------------------------------- messages that stay
// A note stays until the state it was about changes (the session, its phase or current step, or who
// holds control), not until the next state message.
function stateSig() {
  const st = S.state, snap = st && st.snapshot, cur = currentStep();
  return [st && st.session && st.session.id, snap && snap.phase, cur && cur.id, cur && cur.state,
    S.control.you, S.control.holder, snap && snap.finished].join("|");
}
// (the state it is about is read a second after the note: a state message already on its way
// when the note was made must not clear it)
function note(text, level) { S.note = { text, level, sig: null, t: Date.now() }; showNote(); }
function showNote() {
  const m = $("message"), n = S.note;
  if (n && n.sig === null) { if (Date.now() - n.t > 1000) n.sig = stateSig(); }
  else if (n && n.sig !== stateSig()) S.note = null;
  m.textContent = S.note ? S.note.text : "—";
  m.className = S.note ? "note " + S.note.level : "muted";
}
function ask(text, yes, onYes) { $("ask-text").textContent = text; $("ask-yes").textContent = yes; S.askYes = onYes; $("ask").hidden = false; }
function hideAsk() { $("ask").hidden = true; S.askYes = null; }

// ---------------------------------------------------------------- rendering
function setBanner(cls, title, detail, actions) {
  const b = $("banner"); b.className = "banner " + cls; $("banner-title").textContent = title; $("banner-detail").textContent = detail || "";
  const key = (actions || []).join(",");
  if ($("banner-actions").dataset.key !== key) {  // rebuilt only when they change: a click is never lost
    $("banner-actions").dataset.key = key;
    $("banner-actions").innerHTML = (actions || []).map((a) => a === "take" ? `<button class="btn primary" data-act="take">Take over</button>`
      : `<button class="btn danger" data-act="abort">Abort session</button>`).join("");
  }
}
function renderKeys() {
  for (const k of ["hold0", "hold1"]) { const b = $("key-" + k); b.textContent = S.binding === k ? "press…" : Keys.name(Keys[k]); b.classList.toggle("listening", S.binding === k); }
  $("stop-keys").innerHTML = `<span class="key fixed" title="Esc always stops">Esc</span>` +
    Keys.extraStops().map((c) => `<span class="key">${esc(Keys.name(c))}<button class="unbind" data-unbind="${esc(c)}" title="remove">×</button></span>`).join("");
  const add = $("key-stop"); add.textContent = S.binding === "stop" ? "press…" : "+ add"; add.classList.toggle("listening", S.binding === "stop");
  $("estop-key").textContent = "Esc";
  $("hold-key-name").textContent = Keys.name(Keys.hold0);
}
function renderControl() {
  const c = $("control-status"), you = S.control.you, holder = S.control.holder;
  c.textContent = you ? "you hold control" : holder ? `watching — console ${holder} holds control` : "nobody holds control";
  c.className = "pill " + (you ? "ctrl" : holder ? "watch" : "vacant");
  const tc = $("take-control");
  tc.textContent = you ? "Release control" : holder ? "Take control…" : "Take control";
  tc.disabled = S.role === "reviewer";
  if (S.role === "reviewer") tc.textContent = "Reviewer (watch only)";
  document.body.classList.toggle("watching", !you);
}
const HOLD_CAUSE = {
  released: "key released", heartbeat_lost: "heartbeat lost", connection_lost: "connection lost",
  interlock: "interlock", estop: "emergency stop", aborted: "aborted", fault: "fault",
};
// why the tool halted, in words, and what to do next
function haltWords(h, holdKey) {
  if (!h) return { title: "Halted", detail: `hold ${holdKey} to run` };
  const src = String(h.source || "").replace(/@\w+$/, "");
  let title = HOLD_CAUSE[h.cause] || h.cause, why = "";
  if (h.cause === "released") {
    if (src === "page-hidden") { title = "the page was hidden"; why = "a hidden page cannot run a hold-to-run step"; }
    else if (src === "page-unresponsive") { title = "this page stopped responding"; why = "it could not see the key's release"; }
    else if (src.startsWith("control taken")) { title = "control was taken by another console"; }
    else if (src === "focus-lost") { title = "the page lost focus"; }
    else if (src === "button") { title = "button released"; }
    else title = `key released (${Keys.name(src.replace(/^key:/, ""))})`;
  } else if (h.cause === "heartbeat_lost") why = "the controlling page's heartbeats stopped reaching the console";
  else if (h.cause === "connection_lost") why = "the controlling page's connection dropped";
  else if (h.cause === "interlock") why = h.reason;
  const next = S.control.you ? `hold ${holdKey} to resume, or Abort` : S.control.holder ? "another console holds control" : "take over to resume, or abort";
  return { title: `Halted — ${title}`, detail: [why, next].filter(Boolean).join(" · ") };
}
function render() {
  renderControl();
  const st = S.state, snap = st.snapshot, sess = st.session;
  const a = st.audit;
  if (!sess || !snap) { showNote(); return; }
  $("session-info").textContent = `session ${sess.id} · ${sess.task} · ${sess.scene} · seed ${sess.seed}` + (sess.running ? "" : ` · ended (${sess.outcome})`);
  const steps = snap.steps || [];
  $("steps").innerHTML = steps.length ? steps.map((s) =>
    `<li class="${s.state}" data-step="${esc(s.id)}"><span><span class="nm">${esc(s.name)}</span><span class="kd">${KIND[s.kind] || s.kind}</span></span><span class="state">${s.state.replace("_", " ")}</span></li>`).join("")
    : `<li class="muted">${esc(snap.message || "no plan yet")}</li>`;
  const cur = currentStep(), you = S.control.you, live_ = running();
  const watchTip = you ? "" : "this page is watching: take control first";
  $("ack").disabled = !(you && cur && cur.state === "awaiting_ack" && cur.kind === "acknowledge");
  $("hold").disabled = !(you && live_ && cur && cur.kind === "hold_to_run");
  $("ack").title = $("hold").title = watchTip;
  $("abort").disabled = !(live_ && (you || !S.control.holder));
  $("abort").title = live_ && !you && S.control.holder ? "another console holds control; Esc stops from any page" : "";
  // tool
  const ts = $("tool-state"), moving = !!snap.moving;
  const runs = cur && cur.state === "executing" && cur.kind !== "hold_to_run";  // runs to completion
  const hk = Keys.name(Keys.hold0);
  const was = ts.textContent;
  ts.textContent = snap.estopped ? "emergency stop" : moving ? "moving" : (cur && cur.state === "executing" ? (cur.kind === "hold_to_run" ? `halted${snap.halt ? " — " + (HOLD_CAUSE[snap.halt.cause] || snap.halt.cause) : ""}` : `moving (${cur.name})`) : "holding");
  ts.className = moving || runs ? "moving" : "halted";
  if (was === "moving" && ts.textContent !== "moving") { S.diag.haltShown.push(Date.now()); const vp = viewPace(); if (vp) vp.resume(); }
  const T = snap.tool && (snap.tool.T_cam_tool_estimate || null);
  $("tool-pos").textContent = T ? `cam [${[T[0][3], T[1][3], T[2][3]].map((v) => (1000 * v).toFixed(1)).join(", ")}] mm` : "—";
  // banner: the most important thing first
  const faults = Object.entries(snap.faults || {});
  const orphan = live_ && !S.control.holder;
  const vac = S.control.vacated;
  if (a && a.ok === false) setBanner("fault", "Audit log cannot be written — motion is refused", a.reason || "");
  else if (snap.estopped) setBanner("stopped", `Emergency stop${snap.halt && snap.halt.source ? " by " + snap.halt.source : ""}`, "every robot holds; the session has ended — start a new session when it is safe");
  else if (faults.length) setBanner("fault", `Fault: ${faults.map(([n]) => n).join(", ")} — the tool holds`, faults.map(([n, r]) => `${n}: ${r}`).join("; ") + " · the session has ended");
  else if (snap.finished) {
    const done = snap.outcome === "done";
    setBanner(done ? "done" : snap.outcome === "failed" ? "stopped" : "ended", done ? `${sess.task} complete` : `Ended: ${snap.outcome}`, snap.message);
  } else if (orphan) setBanner("await", "Nobody holds control", `${vac ? vac.reason : "no page holds control of this session"} — take over to continue, or abort it`, S.role === "reviewer" ? [] : ["take", "abort"]);
  else if (snap.input && snap.input.kind === "click") setBanner("await", "Click", `${snap.input.prompt} — on the live image or in the 3D view` + (snap.input.error ? ` (last click refused: ${snap.input.error})` : "") + (you ? "" : " · take control to answer"));
  else if (snap.input && snap.input.kind === "choice") setBanner("await", "Choose", snap.input.prompt + (snap.input.error ? ` (refused: ${snap.input.error})` : "") + (you ? "" : " · take control to answer"));
  else if (cur && cur.state === "awaiting_ack") setBanner("await", cur.kind === "hold_to_run" ? `Hold ${hk} to run: ${cur.name}` : `Acknowledge: ${cur.name}`,
    `${cur.description || ""} — ` + (you ? `press ${hk} / ${Keys.name(Keys.hold1)} or the button` : "this page is watching: take control to acknowledge"));
  else if (moving || runs) setBanner("moving", `Moving: ${cur ? cur.name : ""}`, cur && cur.kind === "hold_to_run" ? "release the key to stop · Esc: emergency stop" : `${cur.name} runs to completion — Esc stops`);
  else if (cur && cur.state === "executing") { const w = haltWords(snap.halt, hk); setBanner("halted", w.title, w.detail); }
  else if (snap.withdrawn && !snap.plan) setBanner("await", "Plan withdrawn — the scene moved", `${snap.withdrawn.reason}; planning again`);
  else setBanner("busy", snap.phase || "working", snap.message);
  // the plan's figures and the measurements, with the units the gesture gives
  const ov = overlayNow();
  const rows = figureRows((ov && ov.figures) || []);
  if (ov && snap.plan && snap.plan.digest) rows.push(`<tr><td>plan digest</td><td class="mono">${esc(snap.plan.digest.slice(0, 12))}</td></tr>`);
  if (snap.withdrawn && !snap.finished) rows.push(`<tr class="withdrawn"><td>plan ${esc(snap.withdrawn.digest.slice(0, 12))} withdrawn</td><td>${esc(snap.withdrawn.reason)}</td></tr>`);
  $("figures").innerHTML = rows.join("") || `<tr><td class="muted">${esc(snap.finished ? "the session has ended: see its measurements" : snap.message || "—")}</td></tr>`;
  const mrows = figureRows(snap.measurements || []);
  $("measurements").innerHTML = mrows.join("") || `<tr><td class="muted">—</td></tr>`;
  renderChoice(snap);
  $("cam-hint").textContent = snap.input && snap.input.kind === "click" ? "click to answer: " + snap.input.prompt : "";
  $("cam").classList.toggle("clickable", !!(snap.input && snap.input.kind === "click"));
  const p = st.period;
  $("period").textContent = p && p.ticks ? `control ${p.target_ms.toFixed(1)} ms · measured mean ${p.mean_ms.toFixed(2)} ms, p99 ${p.p99_ms.toFixed(2)} ms` : "";
  // another session: its image is not the old one's (the first state only names the session of
  // the image the console sent with its welcome, which may already be here: keep that one)
  if (sess.id !== S.lastSession) { if (S.lastSession !== null) S.frame = null; S.lastSession = sess.id; S.masks = {}; }
  showNote();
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
// The plan's overlay as it may be drawn now: none once the session has ended (the page shows the
// current image and the result); its masks only while nothing has moved since the frame they were
// computed on (no step of the plan has started executing).
function overlayNow() {
  const st = S.state, ov = st && st.overlay;
  if (!ov || !running()) return null;
  const started = (st.snapshot.steps || []).some((s) => s.state !== "planned" && s.state !== "awaiting_ack");
  if (!started) return ov;
  return Object.assign({}, ov, { primitives: (ov.primitives || []).filter((p) => p.type !== "mask") });
}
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
  S.diag.framesIn += 1;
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
  else { g.fillStyle = "#7f93a8"; g.font = "16px system-ui"; g.textAlign = "center"; g.fillText("no image yet", W / 2, H / 2); g.textAlign = "start"; return; }
  const st = S.state; if (!st || !st.snapshot) return;
  const ov = overlayNow();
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
      if (!S.control.you) { note("this page is watching: take control first", "bad"); return; }
      const st = S.state;
      send({ type: "input", kind: "choice", value: o, session_id: st && st.session && st.session.id, source: "button" });
      note(`chose ${o}`, "info");
    });
    box.appendChild(b);
  }
}

// a click on the live image while the gesture asks for one: left-image pixels to the supervisor
$("cam").addEventListener("click", (e) => {
  const st = S.state, snap = st && st.snapshot;
  if (!snap || !snap.input || snap.input.kind !== "click") return;
  if (!S.control.you) { note("this page is watching: take control first", "bad"); return; }
  const cv = $("cam"), r = cv.getBoundingClientRect(), cam = st.camera;
  const W = cam ? cam.width : cv.width, H = cam ? cam.height : cv.height;
  const uv = [(e.clientX - r.left) * W / r.width, (e.clientY - r.top) * H / r.height];
  send({ type: "input", kind: "click", uv, session_id: st.session && st.session.id, source: "image" });
  note(`click sent at (${uv[0].toFixed(0)}, ${uv[1].toFixed(0)}) px`, "info");
});

renderKeys(); loadScenes(); loadSessions(); draw();
if (Keys.dropped.length) note(`key bindings dropped (a stop key cannot be a hold key): ${Keys.dropped.join(", ")}`, "bad");
