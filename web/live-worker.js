// Assent console: the live websocket, owned by a dedicated Web Worker.
//
// Why a worker: the page's main thread also runs the 3D view (viser's WebGL frame loop, software
// rendered on many machines); a busy main thread delayed the heartbeats by seconds and the server
// halted holds that the surgeon was still holding. Here the heartbeats (every 100 ms while the page
// holds control) are sent from the worker's own timer on the worker's own socket, whatever the
// main thread is doing; what the page sends (pedal, ack, estop …) goes out the moment it is posted.
//
// The worker still needs the page to be alive: the main thread posts {cmd: "alive"} every 100 ms.
// When it has been silent for MAIN_STALL_MS while a pedal is held, the page can no longer see the
// key's release, so the worker releases the pedal itself (source "page-unresponsive") — a named
// halt instead of a tool that keeps moving. While the page is hidden no heartbeat is sent.
//
// main → worker: {cmd: "connect", url}, {cmd: "send", msg}, {cmd: "alive", visible}
// worker → main: {kind: "open"}, {kind: "close"}, {kind: "text", data}, {kind: "frame", data: Blob},
//                {kind: "released", why}
"use strict";

const HEARTBEAT_MS = 100;
const MAIN_STALL_MS = 800;
let ws = null, url = null, me = null, you = false, visible = true, pedalHeld = false;
let lastAlive = performance.now();
const stats = { beats: 0, maxGapMs: 0, last: null };

function open() {
  ws = new WebSocket(url);
  ws.binaryType = "blob";
  ws.onopen = () => postMessage({ kind: "open" });
  ws.onclose = () => { you = false; pedalHeld = false; postMessage({ kind: "close" }); setTimeout(open, 1000); };
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") { postMessage({ kind: "frame", data: ev.data }); return; }
    track(ev.data);
    postMessage({ kind: "text", data: ev.data });
  };
}

// who holds control, read off the messages as they pass (so the timer needs nothing from the page)
function track(text) {
  if (!(text.startsWith('{"type": "control"') || text.startsWith('{"type": "welcome"') ||
        text.startsWith('{"type": "state"'))) return;
  let m; try { m = JSON.parse(text); } catch (e) { return; }
  if (m.type === "welcome") me = m.client_id;
  if (m.type === "welcome" || m.type === "state") you = !!(m.control && m.control.you);
  else if (m.type === "control") you = m.you !== undefined ? !!m.you : m.holder === me && me !== null;
  if (!you) pedalHeld = false;
}

function send(msg) {
  if (!ws || ws.readyState !== 1) return false;
  if (msg.type === "pedal") pedalHeld = !!msg.pressed;
  ws.send(JSON.stringify(msg));
  return true;
}

setInterval(() => {
  const now = performance.now();
  if (pedalHeld && now - lastAlive > MAIN_STALL_MS) {
    send({ type: "pedal", pressed: false, source: "page-unresponsive" });
    postMessage({ kind: "released", why: `the page did not respond for ${Math.round(now - lastAlive)} ms` });
  }
  if (!you || !visible || now - lastAlive > MAIN_STALL_MS) { stats.last = null; return; }
  if (stats.last !== null) stats.maxGapMs = Math.max(stats.maxGapMs, now - stats.last);
  stats.last = now;
  if (send({ type: "heartbeat" })) stats.beats += 1;
}, HEARTBEAT_MS);

onmessage = (ev) => {
  const m = ev.data;
  lastAlive = performance.now();
  if (m.cmd === "alive") { visible = m.visible !== false; if (m.stats) postMessage({ kind: "stats", stats }); }
  else if (m.cmd === "send") send(m.msg);
  else if (m.cmd === "connect") { url = m.url; if (!ws) open(); }
};
