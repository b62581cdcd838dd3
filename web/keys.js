// Assent console: key bindings (a USB foot pedal is a keyboard).
//
// Two acknowledge/hold keys and the emergency-stop keys. Escape always stops: it cannot be
// unbound, and no hold key may be Escape or any other stop key; extra stop keys may be added
// (never a hold key). Bindings persist in localStorage; a stored binding that breaks these rules
// (an older page allowed them) is dropped when the page loads.
"use strict";

const Keys = (() => {
  const ESCAPE = "Escape";
  const STORE = "assent.keys.v2";
  const MAX_EXTRA_STOPS = 3;
  const k = { hold0: "Space", hold1: "KeyB", stops: [] };

  const isStop = (code) => code === ESCAPE || k.stops.includes(code);
  const isHold = (code) => !!code && (code === k.hold0 || code === k.hold1);
  const name = (code) => !code ? "—" : code === "Space" ? "Space" : code === ESCAPE ? "Esc"
    : code.replace(/^Key/, "").replace(/^Digit/, "");

  // why `code` cannot be bound to `slot` ("hold0", "hold1" or "stop"), or null
  function refusal(slot, code) {
    if (!code || code === "Unidentified") return "that key has no code; pick another";
    if (slot === "stop") {
      if (code === ESCAPE) return "Esc always stops; it is bound already";
      if (isHold(code)) return `${name(code)} is a hold key: a stop key cannot be a hold key`;
      if (k.stops.includes(code)) return `${name(code)} is a stop key already`;
      if (k.stops.length >= MAX_EXTRA_STOPS) return `at most ${MAX_EXTRA_STOPS} extra stop keys`;
      return null;
    }
    if (isStop(code)) return `${name(code)} is an emergency-stop key: it cannot be a hold key`;
    const other = slot === "hold0" ? k.hold1 : k.hold0;
    if (code === other) return `${name(code)} is the other hold key already`;
    return null;
  }

  function save() { localStorage.setItem(STORE, JSON.stringify(k)); }

  function load() {
    let raw = null;
    try { raw = JSON.parse(localStorage.getItem(STORE) || "null"); } catch (e) { raw = null; }
    if (raw === null) {  // the first page stored {hold0, hold1, stop}: its stop key becomes an extra one
      try { const old = JSON.parse(localStorage.getItem("assent.keys") || "{}"); raw = { hold0: old.hold0, hold1: old.hold1, stops: old.stop ? [old.stop] : [] }; }
      catch (e) { raw = {}; }
    }
    const dropped = [];
    for (const slot of ["hold0", "hold1"]) {
      const c = raw[slot];
      if (typeof c === "string" && c && c !== ESCAPE) k[slot] = c;
      else if (c !== undefined) dropped.push(`${slot}: ${c}`);
    }
    if (k.hold0 === k.hold1) k.hold1 = k.hold0 === "Space" ? "KeyB" : "Space";
    for (const c of Array.isArray(raw.stops) ? raw.stops : []) {
      if (typeof c === "string" && !refusal("stop", c)) k.stops.push(c);
      else if (c !== ESCAPE) dropped.push(`stop: ${c}`);
    }
    k.stops = k.stops.filter((c) => !isHold(c));
    save();
    return dropped;
  }

  const dropped = load();
  return {
    dropped, name, isStop, isHold, refusal,
    get hold0() { return k.hold0; }, get hold1() { return k.hold1; },
    stops: () => [ESCAPE, ...k.stops],
    extraStops: () => [...k.stops],
    holds: () => [k.hold0, k.hold1].filter(Boolean),
    // bind `code` to `slot`: null when done, else the reason it was refused (nothing changed)
    bind(slot, code) {
      const why = refusal(slot, code);
      if (why) return why;
      if (slot === "stop") k.stops.push(code); else k[slot] = code;
      save();
      return null;
    },
    unbindStop(code) {
      if (code === ESCAPE) return "Esc always stops; it cannot be unbound";
      k.stops = k.stops.filter((c) => c !== code);
      save();
      return null;
    },
  };
})();
