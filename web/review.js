// Assent review page: plain JS, charts drawn here as SVG, nothing fetched from outside this origin.
// Lists sessions (filtered, paged), the analytics per gesture and scene, and one session as a
// timeline beside its viser 3D replay: the timeline cursor sets the replay's clock, and the
// replay's own clock (when it plays) moves the cursor. Reads only: the page sends no write request.
"use strict";

const $ = (id) => document.getElementById(id);
const PAGE = 50;
const OUTCOMES = ["done", "failed", "aborted", "emergency_stop", "nothing_detected", "interrupted", "stopped", "running"];
const STATE_COLOR = { planned: "#475569", awaiting_ack: "#fbbf24", executing: "#a78bfa", done: "#34d399",
  aborted: "#f87171", failed: "#ef4444" };
const MARK = { ack: ["#34d399", "acknowledged"], ack_refused: ["#fbbf24", "ack refused"],
  input_refused: ["#fbbf24", "input refused"], halt: ["#a78bfa", "halt"], fault: ["#f87171", "fault"],
  error: ["#ef4444", "error"], estop: ["#ef4444", "emergency stop"], abort: ["#f87171", "abort"],
  heartbeat_lost: ["#f87171", "heartbeat lost"], connection_lost: ["#f87171", "connection lost"],
  interlock: ["#fb923c", "interlock"], input: ["#38bdf8", "input"], plan: ["#38bdf8", "plan"],
  detection: ["#7f93a8", "detection"], pedal: ["#64748b", "pedal"], replay_started: ["#e2e8f0", "replay starts"], trial: ["#38bdf8", "trial"], session_interrupted: ["#ef4444", "interrupted"],
  plan_withdrawn: ["#fb923c", "plan withdrawn (scene moved)"], plan_edited: ["#38bdf8", "plan edited"],
  edit_refused: ["#fbbf24", "edit refused"] };
const INCIDENTS = new Set(["ack_refused", "input_refused", "halt", "fault", "error", "estop", "abort", "heartbeat_lost",
  "connection_lost", "interlock", "session_interrupted", "plan_withdrawn", "edit_refused"]);

const S = { offset: 0, count: 0, filters: {}, sid: null, sess: null, events: [], traces: [], t0: 0, t1: 1, tReplay: 0,
  cursor: 0, viser: null, replaySet: null, playing: null };

function esc(x) {
  return String(x === null || x === undefined ? "" : x).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}
function num(x, d = 2) { return (typeof x === "number" && isFinite(x)) ? x.toFixed(d) : "—"; }
async function getJSON(url) {
  const r = await fetch(url, { headers: { accept: "application/json" } });
  const body = await r.json().catch(() => ({}));
  if (!r.ok) {
    const d = body.detail;
    throw new Error(Array.isArray(d) ? d.map((e) => `${(e.loc || []).slice(-1)[0]}: ${e.msg}`).join("; ") : (d || r.statusText));
  }
  return body;
}

// ---------------------------------------------------------------- SVG charts (drawn here)
function scale(d0, d1, r0, r1) {
  const span = (d1 - d0) || 1;
  return (v) => r0 + (v - d0) / span * (r1 - r0);
}
function ticks(lo, hi, n = 5) {
  const span = hi - lo || 1, step0 = span / n, mag = Math.pow(10, Math.floor(Math.log10(step0)));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= step0) || step0;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9 * span; v += step) out.push(+v.toFixed(10));
  return out;
}
function extent(vals, pad = 0.05) {
  let lo = Math.min(...vals), hi = Math.max(...vals);
  if (!isFinite(lo)) return [0, 1];
  if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
  const p = (hi - lo) * pad;
  return [lo - p, hi + p];
}
/** A line chart: series [{name, color, pts: [[x, y]…]}]; marker at x (the cursor) when given. */
function lineChart(el, series, { xlabel = "", ylabel = "", w = 460, h = 220, cursorX = null, equal = false, id = "" } = {}) {
  const all = series.flatMap((s) => s.pts);
  if (!all.length) { el.innerHTML = `<div class="muted small">nothing recorded</div>`; return; }
  const m = { l: 48, r: 10, t: 10, b: 34 };
  let [x0, x1] = extent(all.map((p) => p[0])), [y0, y1] = extent(all.map((p) => p[1]));
  if (equal) {  // same mm per pixel on both axes (a top view)
    const sx = (x1 - x0) / (w - m.l - m.r), sy = (y1 - y0) / (h - m.t - m.b), s = Math.max(sx, sy);
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    x0 = cx - s * (w - m.l - m.r) / 2; x1 = cx + s * (w - m.l - m.r) / 2;
    y0 = cy - s * (h - m.t - m.b) / 2; y1 = cy + s * (h - m.t - m.b) / 2;
  }
  const X = scale(x0, x1, m.l, w - m.r), Y = scale(y0, y1, h - m.b, m.t);
  let g = `<rect x="${m.l}" y="${m.t}" width="${w - m.l - m.r}" height="${h - m.t - m.b}" class="plot-bg"/>`;
  for (const v of ticks(x0, x1)) g += `<line x1="${X(v)}" x2="${X(v)}" y1="${m.t}" y2="${h - m.b}" class="grid"/><text x="${X(v)}" y="${h - m.b + 13}" class="tick" text-anchor="middle">${+v.toPrecision(4)}</text>`;
  for (const v of ticks(y0, y1)) g += `<line x1="${m.l}" x2="${w - m.r}" y1="${Y(v)}" y2="${Y(v)}" class="grid"/><text x="${m.l - 4}" y="${Y(v) + 4}" class="tick" text-anchor="end">${+v.toPrecision(4)}</text>`;
  g += `<text x="${(m.l + w - m.r) / 2}" y="${h - 4}" class="axis" text-anchor="middle">${esc(xlabel)}</text>`;
  g += `<text x="12" y="${(m.t + h - m.b) / 2}" class="axis" text-anchor="middle" transform="rotate(-90 12 ${(m.t + h - m.b) / 2})">${esc(ylabel)}</text>`;
  let legend = "";
  series.forEach((s, i) => {
    const d = s.pts.map((p, k) => `${k ? "L" : "M"}${X(p[0]).toFixed(1)},${Y(p[1]).toFixed(1)}`).join("");
    g += s.pts.length > 1 ? `<path d="${d}" fill="none" stroke="${s.color}" stroke-width="1.6"/>`
      : `<circle cx="${X(s.pts[0][0])}" cy="${Y(s.pts[0][1])}" r="3" fill="${s.color}"/>`;
    if (s.dots) for (const p of s.pts) g += `<circle cx="${X(p[0])}" cy="${Y(p[1])}" r="2.5" fill="${s.color}"/>`;
    legend += `<span><i class="sw" style="background:${s.color}"></i>${esc(s.name)}</span>`;
    void i;
  });
  if (cursorX !== null) {
    if (Array.isArray(cursorX)) g += `<circle cx="${X(cursorX[0])}" cy="${Y(cursorX[1])}" r="5" class="cursor-dot" data-testid="${id}-cursor"/>`;
    else g += `<line x1="${X(cursorX)}" x2="${X(cursorX)}" y1="${m.t}" y2="${h - m.b}" class="cursor-line"/>`;
  }
  el.innerHTML = `<svg viewBox="0 0 ${w} ${h}" class="svg">${g}</svg><div class="legend small">${legend}</div>`;
}
/** Grouped bars: groups [{label, bars: [{name, value, color}]}], values in the unit of ``ylabel``. */
function barChart(el, groups, { ylabel = "", w = 460, h = 200, max = null } = {}) {
  const vals = groups.flatMap((g) => g.bars.map((b) => b.value)).filter((v) => typeof v === "number" && isFinite(v));
  if (!vals.length) { el.innerHTML = `<div class="muted small">nothing recorded</div>`; return; }
  const m = { l: 44, r: 10, t: 10, b: 46 };
  const top = max !== null ? max : Math.max(...vals, 0) * 1.1 || 1, bottom = Math.min(0, ...vals);
  const Y = scale(bottom, top, h - m.b, m.t), gw = (w - m.l - m.r) / groups.length;
  let g = "";
  for (const v of ticks(bottom, top)) g += `<line x1="${m.l}" x2="${w - m.r}" y1="${Y(v)}" y2="${Y(v)}" class="grid"/><text x="${m.l - 4}" y="${Y(v) + 4}" class="tick" text-anchor="end">${+v.toPrecision(4)}</text>`;
  const names = new Map();
  groups.forEach((grp, i) => {
    const bw = gw * 0.8 / grp.bars.length;
    grp.bars.forEach((b, k) => {
      names.set(b.name, b.color);
      if (typeof b.value !== "number" || !isFinite(b.value)) return;
      const x = m.l + i * gw + gw * 0.1 + k * bw, y = Math.min(Y(b.value), Y(0)), hh = Math.abs(Y(b.value) - Y(0));
      g += `<rect x="${x}" y="${y}" width="${bw - 2}" height="${Math.max(hh, 0.5)}" fill="${b.color}"><title>${esc(b.name)}: ${+b.value.toPrecision(4)}</title></rect>`;
      g += `<text x="${x + bw / 2 - 1}" y="${y - 2}" class="tick" text-anchor="middle">${+b.value.toPrecision(3)}</text>`;
    });
    g += `<text x="${m.l + (i + 0.5) * gw}" y="${h - m.b + 14}" class="tick" text-anchor="middle">${esc(grp.label).slice(0, 28)}</text>`;
  });
  g += `<text x="12" y="${(m.t + h - m.b) / 2}" class="axis" text-anchor="middle" transform="rotate(-90 12 ${(m.t + h - m.b) / 2})">${esc(ylabel)}</text>`;
  const legend = [...names].map(([n, c]) => `<span><i class="sw" style="background:${c}"></i>${esc(n)}</span>`).join("");
  el.innerHTML = `<svg viewBox="0 0 ${w} ${h}" class="svg">${g}</svg><div class="legend small">${legend}</div>`;
}

// ---------------------------------------------------------------- filters, listing, analytics
function query(extra = {}) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries({ ...S.filters, ...extra })) if (v !== "" && v !== null && v !== undefined) q.set(k, v);
  return q.toString();
}
function readFilters() {
  const f = {};
  for (const k of ["task", "scene", "outcome", "from", "to"]) f[k] = $(`f-${k}`).value;
  return f;
}
async function loadList() {
  $("filter-error").textContent = "";
  try {
    const body = await getJSON(`/api/v1/sessions?${query({ limit: PAGE, offset: S.offset })}`);
    S.count = body.count;
    $("count").textContent = `${body.count} matching`;
    $("rows").innerHTML = body.data.length ? body.data.map((s) => `<tr data-id="${esc(s.id)}" class="${s.id === S.sid ? "sel" : ""}">
      <td class="mono">${esc((s.created_at || "").replace("T", " ").slice(0, 19))}</td><td>${esc(s.task)}</td><td>${esc(s.scene)}</td>
      <td class="oc ${esc(s.outcome || s.status)}">${esc(s.outcome || s.status)}</td></tr>`).join("")
      : `<tr><td colspan="4" class="muted">no session matches</td></tr>`;
    const last = Math.min(S.offset + PAGE, body.count);
    $("page").textContent = body.count ? `${S.offset + 1}–${last} of ${body.count}` : "";
    $("prev").disabled = S.offset === 0;
    $("next").disabled = last >= body.count;
  } catch (e) {
    $("filter-error").textContent = e.message;
  }
}
async function loadAnalytics() {
  $("csv").href = `/api/v1/analytics?${query({ format: "csv" })}`;
  let body;
  try { body = await getJSON(`/api/v1/analytics?${query()}`); } catch (e) { $("filter-error").textContent = e.message; return; }
  const rows = body.data.filter((r) => r.scope === "scene"), label = (r) => `${r.task} · ${r.scene}`;
  S.analytics = body;
  barChart($("chart-success"), rows.map((r) => ({ label: label(r), bars: [
    { name: "success rate (%)", value: r.success_rate === null ? null : 100 * r.success_rate, color: "#34d399" }] })),
  { ylabel: "success (%)", w: 360, h: 170, max: 100 });
  barChart($("chart-latency"), rows.map((r) => ({ label: label(r), bars: [
    { name: "ack latency median (s)", value: r.ack_latency_median_s, color: "#38bdf8" },
    { name: "ack latency p90 (s)", value: r.ack_latency_p90_s, color: "#0e7490" }] })), { ylabel: "latency (s)", w: 360, h: 170 });
  const sel = $("f-figure"), keep = sel.value;
  const means = body.columns.filter((c) => c.name.endsWith("_mean"));
  sel.innerHTML = means.map((c) => `<option value="${esc(c.name)}">${esc(c.name.replace(/_mean$/, ""))}${c.unit ? ` (${esc(c.unit)})` : ""}</option>`).join("");
  if (means.some((c) => c.name === keep)) sel.value = keep;
  renderFigureChart();
  const figs = body.columns.filter((c) => c.name.endsWith("_mean")).map((c) => c);
  const head = ["gesture", "scene", "sessions", "success", "ack median s", "ack p90 s", ...figs.map((c) => `${c.name.replace(/_mean$/, "")}${c.unit ? ` (${c.unit})` : ""}`)];
  $("analytics").innerHTML = `<tr>${head.map((h) => `<th>${esc(h)}</th>`).join("")}</tr>` + body.data.map((r) => `<tr class="${r.scope}">
    <td>${esc(r.task)}</td><td>${esc(r.scene === null ? "all" : r.scene)}</td><td>${r.sessions}</td>
    <td>${r.success_rate === null ? "—" : (100 * r.success_rate).toFixed(0) + " %"}</td>
    <td>${num(r.ack_latency_median_s)}</td><td>${num(r.ack_latency_p90_s)}</td>
    ${figs.map((c) => `<td>${r[c.name] === undefined ? "" : num(r[c.name])}</td>`).join("")}</tr>`).join("");
}
function renderFigureChart() {
  const body = S.analytics, col = $("f-figure").value;
  if (!body || !col) { $("chart-figure").innerHTML = `<div class="muted small">no gesture figures recorded</div>`; return; }
  const c = body.columns.find((x) => x.name === col) || { unit: "" };
  const rows = body.data.filter((r) => r.scope === "scene" && typeof r[col] === "number");
  barChart($("chart-figure"), rows.map((r) => ({ label: `${r.task} · ${r.scene}`, bars: [
    { name: `${col.replace(/_mean$/, "")} mean`, value: r[col], color: "#a78bfa" },
    { name: "median", value: r[col.replace(/_mean$/, "_median")], color: "#5b4bb0" }] })),
  { ylabel: `${col.replace(/_mean$/, "")}${c.unit ? ` (${c.unit})` : ""}`, w: 360, h: 170 });
}
async function loadChoices() {
  const tasks = new Set(), scenes = new Set();
  try {
    const sc = await getJSON("/api/v1/scenes");
    for (const s of sc.data) { tasks.add(s.task); scenes.add(s.name); }
  } catch (e) { /* reviewers may list scenes too; a failure only leaves the stored ones */ }
  try {
    const a = await getJSON("/api/v1/analytics");
    for (const r of a.data) { tasks.add(r.task); if (r.scene) scenes.add(r.scene); }
  } catch (e) { /* shown by loadAnalytics */ }
  const fill = (el, vals) => { el.innerHTML = `<option value="">any</option>` + [...vals].sort().map((v) => `<option>${esc(v)}</option>`).join(""); };
  fill($("f-task"), tasks); fill($("f-scene"), scenes); fill($("f-outcome"), OUTCOMES);
}

// ---------------------------------------------------------------- one session
function stepIntervals() {
  const steps = new Map();
  for (const e of S.events) {
    if (e.kind !== "step_state" || !e.step_id) continue;
    if (!steps.has(e.step_id)) steps.set(e.step_id, []);
    const list = steps.get(e.step_id), st = e.data.to || e.data.state;
    if (list.length) list[list.length - 1].t1 = e.t;
    list.push({ state: st, t0: e.t, t1: null, reason: e.data.reason });
  }
  for (const list of steps.values()) for (const iv of list) if (iv.t1 === null) iv.t1 = S.t1;
  return steps;
}
function stateAt(t) {
  const out = [];
  for (const [id, list] of S.steps) {
    let st = null;
    for (const iv of list) if (iv.t0 <= t) st = iv.state;
    if (st) out.push(`${id}: ${st}`);
  }
  return out.join(" · ");
}
function traceAt(t) {
  const tr = S.traces;
  if (!tr.length) return null;
  let lo = 0, hi = tr.length - 1;
  if (t < tr[0].t) return null;
  while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (tr[mid].t <= t) lo = mid; else hi = mid - 1; }
  return tr[lo];
}
function renderTimeline() {
  const w = 1000, lane = 18, names = [...S.steps.keys()], markKinds = [...new Set(S.events.map((e) => e.kind).filter((k) => MARK[k]))];
  const h = 26 + lane * (names.length + markKinds.length) + 20;
  const X = scale(S.t0, S.t1, 110, w - 10);
  let g = "";
  for (const v of ticks(0, S.t1 - S.t0, 10)) g += `<line x1="${X(S.t0 + v)}" x2="${X(S.t0 + v)}" y1="14" y2="${h - 16}" class="grid"/><text x="${X(S.t0 + v)}" y="${h - 4}" class="tick" text-anchor="middle">${v}</text>`;
  names.forEach((id, i) => {
    const y = 16 + i * lane;
    g += `<text x="104" y="${y + 12}" class="lane" text-anchor="end">${esc(id)}</text>`;
    for (const iv of S.steps.get(id)) g += `<rect x="${X(iv.t0)}" y="${y + 2}" width="${Math.max(X(iv.t1) - X(iv.t0), 1.5)}" height="${lane - 5}" fill="${STATE_COLOR[iv.state] || "#64748b"}"><title>${esc(id)}: ${esc(iv.state)} from ${(iv.t0 - S.t0).toFixed(2)} s${iv.reason ? " — " + esc(iv.reason) : ""}</title></rect>`;
  });
  markKinds.forEach((k, j) => {
    const y = 16 + (names.length + j) * lane, [color, label] = MARK[k];
    g += `<text x="104" y="${y + 12}" class="lane" text-anchor="end">${esc(label)}</text>`;
    for (const e of S.events) if (e.kind === k) g += `<rect x="${X(e.t) - 2}" y="${y + 2}" width="4" height="${lane - 5}" fill="${color}" class="mark"><title>${esc(label)} at ${(e.t - S.t0).toFixed(2)} s ${esc(e.data.reason || e.data.source || "")}</title></rect>`;
  });
  g += `<line id="tl-cursor" x1="${X(S.cursor)}" x2="${X(S.cursor)}" y1="10" y2="${h - 14}" class="cursor-line"/>`;
  $("timeline").innerHTML = `<svg viewBox="0 0 ${w} ${h}" class="svg" id="tl-svg">${g}</svg>`;
  const svg = $("tl-svg");
  const pick = (ev) => {
    const r = svg.getBoundingClientRect(), x = (ev.clientX - r.left) / r.width * w;
    setCursor(S.t0 + (x - 110) / (w - 120) * (S.t1 - S.t0), "timeline");
  };
  svg.addEventListener("mousedown", (ev) => { pick(ev); const mv = (e2) => pick(e2); window.addEventListener("mousemove", mv);
    window.addEventListener("mouseup", () => window.removeEventListener("mousemove", mv), { once: true }); });
}
function renderTrajectory() {
  // every recorded tool pose T_world_* of the traces (the main tool; more tools when a gesture traces them)
  const keys = new Set();
  for (const e of S.traces) for (const k of Object.keys(e.data)) if (k.startsWith("T_world_") && Array.isArray(e.data[k])) keys.add(k);
  const colors = ["#e2e8f0", "#38bdf8", "#a78bfa", "#fbbf24"], axes = ["x", "y", "z"], axisColor = ["#f87171", "#34d399", "#38bdf8"];
  const top = [], time = [];
  [...keys].forEach((k, i) => {
    const tr = S.traces.filter((e) => Array.isArray(e.data[k]));
    top.push({ name: k.slice(8), color: colors[i % 4], pts: tr.map((e) => [e.data[k][0][3] * 1e3, e.data[k][1][3] * 1e3]) });
    axes.forEach((a, j) => time.push({ name: `${k.slice(8)} ${a}`, color: i ? colors[i % 4] : axisColor[j],
      pts: tr.map((e) => [e.t - S.t0, e.data[k][j][3] * 1e3]) }));
  });
  const at = traceAt(S.cursor), key = [...keys][0];
  const cur = at && key && Array.isArray(at.data[key]) ? [at.data[key][0][3] * 1e3, at.data[key][1][3] * 1e3] : null;
  const el = $("trajectory");
  if (!el.firstElementChild || el.children.length !== 2) el.innerHTML = `<div id="traj-top"></div><div id="traj-time"></div>`;
  lineChart($("traj-top"), top, { xlabel: "x (mm)", ylabel: "y (mm)", cursorX: cur, equal: true, id: "trajectory", h: 200 });
  lineChart($("traj-time"), time, { xlabel: "t (s)", ylabel: "position (mm)", cursorX: S.cursor - S.t0, h: 170 });
}
function renderAngles() {
  // any non-trace event with numeric angle fields (e.g. the suturing gesture's entry/exit angles):
  // one series per field, against time (or along the stitch when the event gives its index)
  const re = /(angle|beta|alpha|theta|psi)/i, series = new Map();
  for (const e of S.events) {
    if (e.kind === "trace") continue;
    for (const [k, v] of Object.entries(e.data || {})) {
      if (!re.test(k) || typeof v !== "number" || !isFinite(v)) continue;
      const deg = /_rad$/.test(k) ? v * 180 / Math.PI : v;
      const name = `${e.kind}.${k.replace(/_rad$/, "")}`;
      if (!series.has(name)) series.set(name, []);
      series.get(name).push([e.t - S.t0, deg]);
    }
  }
  const colors = ["#38bdf8", "#fbbf24", "#a78bfa", "#34d399", "#f87171"];
  lineChart($("angles"), [...series].map(([name, pts], i) => ({ name, color: colors[i % 5], pts, dots: true })),
    { xlabel: "t (s)", ylabel: "deg", cursorX: S.cursor - S.t0 });
}
function renderVisible(metrics) {
  const v = (k) => (typeof metrics[k] === "number" ? 100 * metrics[k] : null);
  const groups = [["whole image", "whole"], ["central ROI", "roi"]].map(([label, w]) => ({ label, bars: [
    { name: "before", value: v(`visible_before_${w}`), color: "#7f93a8" },
    { name: "after", value: v(`visible_after_${w}`), color: "#34d399" }] }));
  barChart($("visible"), groups, { ylabel: "visible background (%)", max: 100 });
}
function renderTables() {
  const s = S.sess, rel = (t) => (t - S.t0).toFixed(2);
  const steps = s.steps.map((st) => {
    const ack = s.acknowledgements.find((a) => a.step_id === st.id);
    return `<tr><td>${esc(st.name || st.id)}</td><td class="oc ${esc(st.state)}">${esc(st.state)}</td>
      <td>${ack ? rel(ack.t) + " s" : "—"}</td><td>${ack ? esc(ack.source) : ""}</td><td>${ack ? num(ack.latency_s) + " s" : ""}</td></tr>`;
  });
  $("acks").innerHTML = `<tr><th>step</th><th>state</th><th>ack at</th><th>source</th><th>latency</th></tr>` + steps.join("");
  const inc = S.events.filter((e) => INCIDENTS.has(e.kind));
  $("incidents").innerHTML = inc.length ? `<tr><th>t (s)</th><th>what</th><th>step</th><th>reason</th></tr>` + inc.map((e) => `<tr data-t="${e.t}">
    <td>${rel(e.t)}</td><td>${esc((MARK[e.kind] || [0, e.kind])[1])}</td><td>${esc(e.step_id || "")}</td>
    <td>${esc(e.data.reason || e.data.error || e.data.robot || e.data.source || "")}</td></tr>`).join("") : `<tr><td class="muted">none</td></tr>`;
  const figs = s.plans.flatMap((p) => ((p.view || {}).figures || []).map((f) => ({ ...f, digest: p.digest })));
  $("plan-figures").innerHTML = figs.length ? figs.map((f) => `<tr><td>${esc(f.label)}</td><td class="mono">${f.value === null ? "—" : esc(Number(f.value).toFixed(f.digits ?? 1))} ${esc(f.unit)}</td></tr>`).join("")
    : `<tr><td class="muted">no plan</td></tr>`;
  const mrows = Object.entries(s.metrics).filter(([, v]) => v === null || typeof v !== "object");
  $("metrics").innerHTML = `<tr><td>outcome</td><td class="oc ${esc(s.outcome || s.status)}"><b>${esc(s.outcome || s.status)}</b></td></tr>` +
    mrows.map(([k, v]) => `<tr><td>${esc(k)}</td><td class="mono">${typeof v === "number" ? +v.toPrecision(5) : esc(v)}</td></tr>`).join("");
  $("keyframes").innerHTML = s.frames.map((f) => `<figure data-t="${f.t}"><img alt="${esc(f.name)}" src="/api/v1/sessions/${esc(S.sid)}/frames/${f.id}"><figcaption>${esc(f.name)} · ${rel(f.t)} s</figcaption></figure>`).join("");
  for (const el of document.querySelectorAll("#keyframes figure, #incidents tr[data-t]")) el.addEventListener("click", () => setCursor(+el.dataset.t, "frame"));
}
function versionText(v) {
  // software and model versions: assent's own, and each model file's sha256 (first 12 hex digits)
  const sw = v.software, out = [];
  if (sw) out.push(typeof sw === "object" ? `assent ${sw.assent || "?"}` : `software ${sw}`);
  for (const [name, m] of Object.entries(v.models || {})) if (m && m.sha256) out.push(`${name} sha256 ${String(m.sha256).slice(0, 12)}…`);
  return out.join(" · ") || "versions —";
}
async function openSession(sid) {
  const [sess, evs] = await Promise.all([getJSON(`/api/v1/sessions/${encodeURIComponent(sid)}`),
    getJSON(`/api/v1/sessions/${encodeURIComponent(sid)}/events?limit=100000`)]);
  S.sid = sid; S.sess = sess; S.events = evs.data;
  S.traces = S.events.filter((e) => e.kind === "trace");
  const ts = S.events.map((e) => e.t);
  S.t0 = ts.length ? Math.min(...ts) : 0; S.t1 = ts.length ? Math.max(...ts) : 1;
  if (S.t1 <= S.t0) S.t1 = S.t0 + 1;
  // the viser recording's time 0 on the session's clock (older sessions: their first event)
  const rs = S.events.find((e) => e.kind === "replay_started");
  S.tReplay = rs ? rs.t : S.t0;
  S.steps = stepIntervals();
  $("detail").hidden = false;
  $("title").textContent = `${sess.id} · ${sess.task} · ${sess.scene} · seed ${sess.seed}`;
  $("summary").innerHTML = `<b>${esc(sess.task)}</b> on <b>${esc(sess.scene)}</b> (seed ${esc(sess.seed)}) ·
    ${esc((sess.created_at || "").replace("T", " ").slice(0, 19))} UTC · outcome <b class="oc ${esc(sess.outcome || sess.status)}">${esc(sess.outcome || sess.status)}</b> ·
    ${S.events.length} events · ${sess.acknowledgements.length} acknowledgements · ${sess.refused_acknowledgements.length} refused · ${esc(versionText(sess.versions || {}))}`;
  const cur = $("cursor");
  cur.min = S.t0; cur.max = S.t1; cur.step = Math.max((S.t1 - S.t0) / 2000, 0.001);
  S.cursor = S.t0;
  renderTables();
  renderVisible(sess.metrics || {});
  const frame = $("viser");
  S.viser = null; S.replaySet = null;
  if (sess.replay_url) {
    frame.hidden = false; $("no-replay").hidden = true;
    $("replay-hint").textContent = `viser recording; its clock = the timeline's − ${(S.tReplay - S.t0).toFixed(2)} s (when it started)`;
    frame.src = sess.replay_url + "&hideViserLogo";
  } else {
    frame.hidden = true; frame.removeAttribute("src"); $("no-replay").hidden = false; $("replay-hint").textContent = "";
  }
  renderTimeline();
  setCursor(S.t0, "open");
  for (const tr of document.querySelectorAll("#rows tr")) tr.classList.toggle("sel", tr.dataset.id === sid);
  history.replaceState(null, "", `/review?session=${encodeURIComponent(sid)}`);
}

// ---------------------------------------------------------------- cursor ⇄ replay clock
function viserPlayback() {
  // viser's playback bar (same origin): its time field sets the clock, its slider reports it
  const d = $("viser").contentDocument;
  if (!d) return null;
  const input = d.querySelector("input.mantine-NumberInput-input"), slider = d.querySelector("[role=slider]");
  return input && slider ? { input, slider } : null;
}
function replayClock() {
  const p = viserPlayback();
  if (!p) return null;
  const v = parseFloat(p.slider.getAttribute("aria-valuenow"));
  return isFinite(v) ? v : null;
}
function setReplay(tRel) {
  const p = viserPlayback();
  if (!p) return false;
  const setter = Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, "value").set;
  setter.call(p.input, tRel.toFixed(2));
  p.input.dispatchEvent(new Event("input", { bubbles: true }));
  S.replaySet = tRel;
  return true;
}
function setCursor(t, from) {
  S.cursor = Math.min(Math.max(t, S.t0), S.t1);
  if (from !== "range") $("cursor").value = S.cursor;
  if (from !== "replay") setReplay(Math.max(S.cursor - S.tReplay, 0));
  $("clock").textContent = (S.cursor - S.t0).toFixed(2);
  if ($("tl-cursor")) renderTimelineCursor();
  const tr = traceAt(S.cursor), T = tr && (tr.data.T_world_tool || Object.entries(tr.data).find(([k]) => k.startsWith("T_world_"))?.[1]);
  $("tool-pose").textContent = T ? `x ${(T[0][3] * 1e3).toFixed(1)}  y ${(T[1][3] * 1e3).toFixed(1)}  z ${(T[2][3] * 1e3).toFixed(1)} mm${tr.data.moving ? " · moving" : ""}` : "— (no trace before this time)";
  const last = [...S.events].reverse().find((e) => e.t <= S.cursor && e.kind !== "trace");
  $("at-cursor").textContent = `${stateAt(S.cursor) || "no step yet"}${last ? ` · last event: ${last.kind}${last.data.reason ? " (" + last.data.reason + ")" : ""} at ${(last.t - S.t0).toFixed(2)} s` : ""}`;
  renderTrajectory();
  renderAngles();
}
function renderTimelineCursor() {
  const w = 1000, X = scale(S.t0, S.t1, 110, w - 10), line = $("tl-cursor");
  line.setAttribute("x1", X(S.cursor)); line.setAttribute("x2", X(S.cursor));
}
setInterval(() => {  // the replay's clock → the cursor (when viser plays on its own), and its readout
  if (!S.sess) return;
  const c = replayClock();
  $("replay-clock").textContent = c === null ? "—" : c.toFixed(2);
  if (c === null) return;
  if (S.replaySet === null) { setReplay(Math.max(S.cursor - S.tReplay, 0)); return; }  // just loaded: show the cursor's time
  if (S.playing === null && Math.abs(c - S.replaySet) > 0.06 && Math.abs(c - (S.cursor - S.tReplay)) > 0.06) {
    S.replaySet = c;
    setCursor(S.tReplay + c, "replay");
  }
}, 100);
function togglePlay() {
  if (S.playing !== null) { clearInterval(S.playing); S.playing = null; $("play").textContent = "▶ play"; return; }
  let last = performance.now();
  if (S.cursor >= S.t1) setCursor(S.t0, "play");
  S.playing = setInterval(() => {
    const now = performance.now(), t = S.cursor + (now - last) / 1000;
    last = now;
    setCursor(t, "play");
    if (t >= S.t1) togglePlay();
  }, 100);
  $("play").textContent = "❚❚ pause";
}

// ---------------------------------------------------------------- start
async function main() {
  try { const me = await getJSON("/api/v1/whoami"); $("role").textContent = me.role; $("role").className = "pill " + (me.role === "operator" ? "ctrl" : "watch"); } catch (e) { /* signed out */ }
  $("filters").addEventListener("submit", (ev) => { ev.preventDefault(); S.filters = readFilters(); S.offset = 0; loadList(); loadAnalytics(); });
  $("prev").addEventListener("click", () => { S.offset = Math.max(0, S.offset - PAGE); loadList(); });
  $("next").addEventListener("click", () => { S.offset += PAGE; loadList(); });
  $("rows").addEventListener("click", (ev) => { const tr = ev.target.closest("tr[data-id]"); if (tr) openSession(tr.dataset.id).catch((e) => { $("filter-error").textContent = e.message; }); });
  $("cursor").addEventListener("input", () => setCursor(parseFloat($("cursor").value), "range"));
  $("play").addEventListener("click", togglePlay);
  $("f-figure").addEventListener("change", renderFigureChart);
  await loadChoices();
  await Promise.all([loadList(), loadAnalytics()]);
  const sid = new URLSearchParams(location.search).get("session");
  if (sid) openSession(sid).catch((e) => { $("filter-error").textContent = e.message; });
}
window.assentReview = () => ({ cursor: S.cursor - S.t0, replay: replayClock(), replayStart: S.tReplay - S.t0, session: S.sid });
main();
