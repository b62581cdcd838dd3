// Loaded first in viser's client page (the console serves it, server/routers/viser_proxy.py):
// paces the 3D view's frame loop so that it cannot take the page's main thread from the surgeon.
//
// viser renders with react-three-fiber, which draws a frame on every requestAnimationFrame
// (60 Hz). On software WebGL (swiftshader: no GPU, or a loaded machine) one frame costs 100–900 ms
// of the one main thread that also handles the hold key's release (measured by `assent bench
// page`); a key release waits for the frame being drawn. So here requestAnimationFrame callbacks
// run (measured, without multisampling):
//   - at most `fps` times a second, and only when the last frame's cost leaves the main thread idle
//     at least (1 − duty) of the time;
//   - while a hold-to-run key is held (`holding`, set by the console page), only when frames are
//     cheap (cost under `holdMaxCostMs`, e.g. hardware WebGL), else not at all until the release
//     and `resumeMs` after it: the endoscope image keeps updating, the 3D view waits;
//   - never while the page is hidden (the browser's own rule).
// A timer waits out the interval, so idle vsyncs cost nothing.
"use strict";
(() => {
  const raf = window.requestAnimationFrame.bind(window);
  const caf = window.cancelAnimationFrame.bind(window);
  const pace = window.assentPace = {
    fps: 15, duty: 0.5, holdMaxCostMs: 40, resumeMs: 1500, antialias: false,
    holding: false, frames: 0, costMs: 0, paused: 0,
    // a hold key is down (true) or up (false: the view waits `resumeMs` — or until resume() — so
    // that the page shows the halt first)
    hold(on) { this.holding = !!on; if (!on) resumeAt = performance.now() + this.resumeMs; },
    resume() { if (!this.holding) resumeAt = Math.min(resumeAt, performance.now() + 50); },
  };
  let lastStart = -Infinity, lastEnd = -Infinity, lastTs = null, resumeAt = 0, nextId = 1;
  const pending = new Map();  // our id → {timer} or {frame}: what must be cancelled
  // A frame's cost is not only its callbacks: the canvas is drawn (software WebGL: on this thread)
  // when the frame is committed, after them. A message posted as the frame starts is handled in
  // the first task after the frame: its delay is the frame's cost.
  const probe = new MessageChannel();
  probe.start = null;
  probe.port1.onmessage = () => {
    if (probe.start === null) return;
    const now = performance.now(), cost = now - probe.start;
    probe.start = null;
    pace.costMs = pace.frames > 1 ? 0.7 * pace.costMs + 0.3 * cost : cost;
    lastEnd = Math.max(lastEnd, now);
  };

  // ms to wait before the next frame may start (Infinity: not now)
  function wait(now) {
    if (pace.holding && pace.costMs > pace.holdMaxCostMs) return Infinity;
    const byRate = lastStart + 1000 / Math.max(0.1, pace.fps);
    const byDuty = lastEnd + pace.costMs * (1 / Math.min(1, Math.max(0.05, pace.duty)) - 1);
    return Math.max(0, byRate - 4 - now, byDuty - now, resumeAt - now);
  }
  function schedule(id, run) {
    const w = wait(performance.now());
    if (w <= 0) { pending.set(id, { frame: raf(run) }); return; }
    if (w === Infinity) pace.paused += 1;
    pending.set(id, { timer: setTimeout(() => { if (pending.has(id)) schedule(id, run); }, w === Infinity ? 50 : w) });
  }
  window.requestAnimationFrame = (cb) => {
    const id = nextId++;
    const run = (ts) => {
      if (!pending.has(id)) return;
      pending.delete(id);
      const t0 = performance.now();
      if (ts !== lastTs) {  // a new frame: its cost is measured up to the first task after it
        lastTs = ts; lastStart = t0; pace.frames += 1;
        probe.start = t0; probe.port2.postMessage(0);
      }
      cb(ts);
      lastEnd = performance.now();
    };
    schedule(id, run);
    return id;
  };
  window.cancelAnimationFrame = (id) => {
    const p = pending.get(id);
    if (!p) return;
    pending.delete(id);
    if (p.timer !== undefined) clearTimeout(p.timer); else caf(p.frame);
  };
  // no multisampling: on software WebGL a 4× multisampled frame costs several times a plain one
  const getContext = HTMLCanvasElement.prototype.getContext;
  HTMLCanvasElement.prototype.getContext = function (kind, attrs) {
    if (kind === "webgl2" || kind === "webgl") attrs = Object.assign({}, attrs, { antialias: pace.antialias });
    return getContext.call(this, kind, attrs);
  };
})();
