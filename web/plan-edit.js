// Plan edits by dragging on the live image (issue 14; docs/plans.md). A point the plan marks as
// editable (its `edit` field: retraction GP and final point, the thread's grasp point) can be
// dragged by the page that holds control, before the plan's first step is acknowledged. The drop
// goes to POST /api/v1/sessions/{id}/plan/edit; the console re-plans under the gesture's own rules
// and answers with the edited plan (a new digest, which the acknowledgement then names) or the
// reason it refuses — nothing changes then. Loaded after app.js (it uses its S, $, note, draw).
"use strict";
{
  const cv = $("cam");
  const GRAB_PX = 14;                 // screen pixels around a point that pick it up
  let drag = null;                    // { p, from, to, digest, sid }

  const imageScale = () => {
    const cam = S.state && S.state.camera, r = cv.getBoundingClientRect();
    return [(cam ? cam.width : cv.width) / r.width, (cam ? cam.height : cv.height) / r.height, r];
  };
  const toImage = (e) => { const [sx, sy, r] = imageScale(); return [(e.clientX - r.left) * sx, (e.clientY - r.top) * sy]; };

  // the points a drag may move now (none for a watcher, after the first acknowledgement, or ended)
  function editable() {
    const snap = S.state && S.state.snapshot, ov = overlayNow();
    if (!ov || !snap || !snap.plan || !S.control.you || S.role === "reviewer") return [];
    const steps = snap.steps || [];
    if (!steps.length || steps.some((s) => s.state !== "planned" && s.state !== "awaiting_ack")) return [];
    return (ov.primitives || []).filter((p) => p.type === "point" && p.edit && p.uv);
  }
  function pick(uv) {
    const [sx] = imageScale(), reach = GRAB_PX * sx;
    let best = null, bestD = reach;
    for (const p of editable()) {
      const d = Math.hypot(p.uv[0] - uv[0], p.uv[1] - uv[1]);
      if (d <= bestD) { best = p; bestD = d; }
    }
    return best;
  }

  cv.addEventListener("pointerdown", (e) => {
    const uv = toImage(e), p = pick(uv), st = S.state;
    if (!p) return;
    drag = { p, from: p.uv.slice(), to: uv, digest: st.snapshot.plan.digest, sid: st.session && st.session.id };
    cv.setPointerCapture(e.pointerId);
    cv.classList.add("dragging");
    e.preventDefault();
  });
  cv.addEventListener("pointermove", (e) => {
    const hover = !drag && pick(toImage(e));
    cv.classList.toggle("draggable", !!hover);
    if (!drag) return;
    drag.to = toImage(e);
    draw();
  });
  const drop = async (e, cancelled) => {
    if (!drag) return;
    const d = drag; drag = null;
    cv.classList.remove("dragging");
    draw();
    if (cancelled || Math.hypot(d.to[0] - d.from[0], d.to[1] - d.from[1]) < 2) return;
    note(`re-planning with ${d.p.label} at (${d.to[0].toFixed(0)}, ${d.to[1].toFixed(0)}) px…`, "info");
    try {
      const r = await fetch(`/api/v1/sessions/${encodeURIComponent(d.sid)}/plan/edit`, {
        method: "POST", headers: { "content-type": "application/json" },
        body: JSON.stringify({ digest: d.digest, edit: { [d.p.edit]: d.to.map((x) => Math.round(x * 10) / 10) }, source: "drag" }) });
      const body = await r.json();
      if (r.ok) note(`plan edited (${d.p.label} moved): acknowledge the edited plan, digest ${body.digest.slice(0, 12)}`, "info");
      else note(`edit refused: ${typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail)}`, "bad");
    } catch (err) { note(`edit not sent: ${err}`, "bad"); }
  };
  cv.addEventListener("pointerup", (e) => drop(e, false));
  cv.addEventListener("pointercancel", (e) => drop(e, true));

  // while dragging: the point where it would go, joined to where it was
  const drawBase = draw;
  draw = () => {
    drawBase();
    if (!drag) {
      const points = editable(), hint = $("cam-hint");
      if (points.length && !hint.textContent) hint.textContent = `drag ${points.map((p) => p.label).join(" or ")} to edit the plan`;
      return;
    }
    const g = cv.getContext("2d"), W = cv.width, H = cv.height, cam = S.state && S.state.camera;
    const fx = cam ? W / cam.width : 1, fy = cam ? H / cam.height : 1;     // image pixels → canvas pixels
    const a = [drag.from[0] * fx, drag.from[1] * fy], b = [drag.to[0] * fx, drag.to[1] * fy];
    line(g, a, b, "rgba(255,255,255,.8)", 1.5, [5, 4]);
    mark(g, b, rgb(drag.p.color), "ring", `${drag.p.label} (edit)`, Math.max(1.5, W / 320));
  };
}
