"""``assent bench page``: the console page in real chromium, the 3D view open, a loaded machine.

What the surgeon feels: a console is started (``assent serve`` in a child process, with the 3D
view; the retraction slowed to ``--retract-speed`` so that all the holds fit in one retraction —
a finished retraction starts a new session), Debian's chromium opens the page on software WebGL
(swiftshader) at ``--viewport``, and ``--load`` CPU-bound processes run beside it. The page
starts a ``--scene`` session, acknowledges the approach with the key, and then holds the key
``--holds`` times for ``--hold-s`` seconds each, ``--gap-s`` apart. Figures (summary keys):

- ``holds_cut``: holds halted while the key was still held (by a lost heartbeat, a lost
  connection or an unresponsive page — anything but the release) — target 0;
- ``keyup_halt_ms_p99``: key released → tool halted on the server (the supervisor's ``halt``
  event, on the server's monotonic clock, the same clock as this process; plus one control
  period for the tick that commands the hold) — target ≤ 100 ms;
- ``keyup_page_ms_p99``: key released → the page shows the tool halted (its own record, wall
  clock) — target ≤ 250 ms;
- ``live_fps_median``: camera frames the page received per second while the tool moved (≥ 10);
- ``pose_hz_median``: viser websocket frames carrying pose updates that the 3D view received per
  second while the tool moved (≥ 30);
- ``control_period_ms_p99`` (and ``_mean``): the server's control period over the holds (the
  last 4000 ticks, ≤ 2 periods);
- ``view_fps_median``: frames the 3D view drew per second while the tool moved (viser-pace.js).

The key goes to the page as Playwright's key events (through the DevTools protocol: the page's
main thread handles them as it would a keyboard's).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = os.environ.get("ASSENT_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]


def add_arguments(parser) -> None:
    from core.bench.common import add_json_argument

    parser.add_argument("--holds", type=int, default=50, help="key holds (default 50)")
    parser.add_argument("--hold-s", type=float, default=1.5, help="each hold (s, default 1.5: > the heartbeat timeout)")
    parser.add_argument("--gap-s", type=float, default=0.4, help="between holds (s, default 0.4)")
    parser.add_argument("--scene", default="flap-left", help="retraction scene (default flap-left)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--load", type=int, default=1, help="CPU-bound processes beside the page (default 1)")
    parser.add_argument("--retract-speed", type=float, default=0.0004,
                        help="retraction speed (m/s, default 0.0004: 50 holds fit in one retraction)")
    parser.add_argument("--viewport", default="1280x800", help="page size (default 1280x800)")
    parser.add_argument("--chromium", default=CHROMIUM)
    add_json_argument(parser)


# ------------------------------------------------------------------ the console (child process)
def _child(argv: list[str]) -> int:
    """``python -m server.bench_page --serve PORT DATA SPEED``: ``assent serve`` with a slower retraction."""
    import argparse

    from server import main as serve

    port, data, speed = int(argv[0]), Path(argv[1]), float(argv[2])

    def configure(settings) -> None:
        from dataclasses import replace

        make = settings.make_gesture

        def make_gesture(task, **config):
            g = make(task, **config)
            if task == "retraction":
                g.execution = replace(g.execution, retract_speed=speed)
            return g

        settings.make_gesture = make_gesture

    p = argparse.ArgumentParser()
    serve.add_arguments(p)
    args = p.parse_args(["--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data)])
    return serve.run(args, configure=configure)


def _die_with_parent() -> None:
    import ctypes
    import signal

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, token: str):
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


@contextlib.contextmanager
def _console(tmp: Path, speed: float, token: str):
    port = _free_port()
    log = open(tmp / "server.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "server.bench_page", "--serve", str(port), str(tmp / "data"),
                             repr(speed)], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "ASSENT_OPERATOR_TOKEN": token}, preexec_fn=_die_with_parent)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(600):
            try:
                if _get(url + "/healthz", token)["status"] == "ok":
                    break
            except OSError:
                if proc.poll() is not None:
                    raise RuntimeError((tmp / "server.log").read_text()) from None
                time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


@contextlib.contextmanager
def _load(n: int):
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=_die_with_parent)
             for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


# ------------------------------------------------------------------ the page
def _pose_frame(payload: bytes) -> bool:
    """Whether one viser websocket frame carries pose updates (zstd-compressed msgpack)."""
    import struct

    import zstandard

    try:
        raw, size = struct.unpack("<QQ", payload[:16])
        body = zstandard.ZstdDecompressor().decompress(payload[16:16 + size], max_output_size=raw)
    except Exception:  # noqa: BLE001 - not a frame of that format: not counted
        return False
    return b"SetPositionMessage" in body or b"SetOrientationMessage" in body


def _tool_state(pg) -> str:
    return pg.inner_text("[data-testid=tool-state]")


def _start(pg, scene: str, seed: int) -> str:
    pg.select_option("#scene", scene)
    pg.fill("#seed", str(seed))
    pg.click("#start")
    if pg.is_visible("#ask"):
        pg.click("#ask-yes")
    pg.wait_for_function("document.querySelector('#banner-title').textContent.toLowerCase().includes('acknowledge')",
                         timeout=300_000, polling=100)
    pg.wait_for_function("S.control.you", timeout=10_000, polling=50)
    sid = pg.evaluate("S.state.session.id")
    pg.keyboard.down("Space")
    pg.wait_for_function("document.querySelector('[data-step=approach] .state').textContent !== 'awaiting ack'",
                         timeout=30_000, polling=50)
    pg.keyboard.up("Space")
    pg.wait_for_function("(() => { const s = S.state.snapshot.steps.find(x => x.id === 'retract');"
                         " return s && s.state === 'awaiting_ack'; })()", timeout=120_000, polling=100)
    return sid


def run(args) -> int:
    from playwright.sync_api import sync_playwright

    from core.bench.common import report

    token = secrets.token_urlsafe(24)
    W, H = (int(x) for x in args.viewport.split("x"))
    holds: list[dict] = []
    periods: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="assent-bench-page-") as tmp, \
            _console(Path(tmp), args.retract_speed, token) as url, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=args.chromium, headless=True, args=ARGS)
        pg = browser.new_page(viewport={"width": W, "height": H}, bypass_csp=True)
        errors: list[str] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pose_t: list[float] = []

        def on_ws(ws):
            if "/api/v1/live" not in ws.url:
                ws.on("framereceived", lambda payload: pose_t.append(time.monotonic())
                      if isinstance(payload, bytes) and _pose_frame(payload) else None)

        pg.on("websocket", on_ws)
        pg.goto(f"{url}/?token={token}")
        pg.frame_locator("#viser").get_by_text("Connected", exact=True).wait_for(timeout=60_000)
        with _load(args.load):
            sid = _start(pg, args.scene, args.seed)
            sessions = [sid]
            i = 0
            while i < args.holds:
                if pg.evaluate("!running()"):
                    periods.append(_get(f"{url}/api/v1/sessions/{sid}", token).get("metrics", {}).get("control_period_ms") or {})
                    sid = _start(pg, args.scene, args.seed)
                    sessions.append(sid)
                f0, v0 = pg.evaluate("[S.diag.framesIn, viewPace() ? viewPace().frames : 0]")
                t_down = time.monotonic()
                pg.keyboard.down("Space")
                try:
                    pg.wait_for_function("document.querySelector('[data-testid=tool-state]').textContent === 'moving'",
                                         timeout=5000, polling=10)
                except Exception:  # noqa: BLE001 - the retraction ended (bounds): a new session next
                    pg.keyboard.up("Space")
                    if pg.evaluate("running()"):  # a press that did not move the tool: a failed hold
                        holds.append({"session": sid, "t_down": t_down, "t_moving": None, "t_up": time.monotonic(),
                                      "no_motion": pg.evaluate("[document.querySelector('#banner-title').textContent,"
                                                               " document.querySelector('#message').textContent]")})
                        i += 1
                    time.sleep(args.gap_s)
                    continue
                t_moving = time.monotonic()
                time.sleep(args.hold_s)
                n_halts_page = pg.evaluate("S.diag.haltShown.length")
                f1, v1 = pg.evaluate("[S.diag.framesIn, viewPace() ? viewPace().frames : 0]")
                t_up_wall, t_up = time.time(), time.monotonic()
                pg.keyboard.up("Space")
                pg.wait_for_function(f"S.diag.haltShown.length > {n_halts_page} || "
                                     "document.querySelector('[data-testid=tool-state]').textContent !== 'moving'",
                                     timeout=10_000, polling=5)
                shown = pg.evaluate("S.diag.haltShown")
                t_shown = shown[-1] / 1e3 if len(shown) > n_halts_page else None
                dur = t_up - t_moving
                holds.append({"session": sid, "t_down": t_down, "t_moving": t_moving, "t_up": t_up,
                              "keyup_page_ms": None if t_shown is None else 1e3 * (t_shown - t_up_wall),
                              "cut_on_page": len(shown) > n_halts_page + 1 or
                              (len(shown) > n_halts_page and shown[n_halts_page] / 1e3 < t_up_wall),
                              "live_fps": (f1 - f0) / dur, "view_fps": (v1 - v0) / dur,
                              "pose_hz": sum(t_moving <= t <= t_up for t in pose_t) / dur,
                              "keydown_moving_ms": 1e3 * (t_moving - t_down)})
                i += 1
                time.sleep(args.gap_s)
            status = _get(f"{url}/api/v1/live/status", token)
            periods.append(status.get("period") or {})
            diag = pg.evaluate("assentDiagnostics()")
        # the server's halts, per hold
        halts = []
        for s in sessions:
            ev = _get(f"{url}/api/v1/sessions/{s}/events?kind=halt&kind=heartbeat_lost&limit=1000", token)["data"]
            halts += [dict(e, session=s) for e in ev if e["kind"] == "halt"]
        browser.close()
    period_s = (periods[-1].get("target_ms") or 5.0) / 1e3
    for h in holds:
        if h["t_moving"] is None:
            h.update(cut=True, cut_cause="no motion", keyup_halt_ms=None, keyup_page_ms=None, live_fps=None,
                     view_fps=None, pose_hz=None, keydown_moving_ms=None)
            continue
        mine = sorted((e for e in halts if e["session"] == h["session"]
                       and h["t_moving"] - 0.05 <= e["t"] <= h["t_up"] + 2.0), key=lambda e: e["t"])
        early = [e for e in mine if e["t"] < h["t_up"]]
        h["cut"] = bool(early) or h["cut_on_page"]
        h["cut_cause"] = early[0]["data"].get("cause") if early else None
        after = [e for e in mine if e["t"] >= h["t_up"]]
        h["keyup_halt_ms"] = 1e3 * (after[0]["t"] - h["t_up"] + period_s) if after and not early else None

    def p99(key):
        v = [h[key] for h in holds if h[key] is not None]
        return round(float(np.percentile(v, 99)), 1) if v else None

    def med(key):
        v = [h[key] for h in holds if h[key] is not None]
        return round(float(np.median(v)), 1) if v else None

    summary = {
        "holds": len(holds), "holds_cut": sum(h["cut"] for h in holds),
        "keyup_halt_ms_p99": p99("keyup_halt_ms"), "keyup_halt_ms_median": med("keyup_halt_ms"),
        "keyup_page_ms_p99": p99("keyup_page_ms"), "keyup_page_ms_median": med("keyup_page_ms"),
        "live_fps_median": med("live_fps"), "pose_hz_median": med("pose_hz"), "view_fps_median": med("view_fps"),
        "control_period_ms_p99": round(float(periods[-1].get("p99_ms", float("nan"))), 2),
        "control_period_ms_mean": round(float(periods[-1].get("mean_ms", float("nan"))), 2),
        "control_period_target_ms": periods[-1].get("target_ms"),
        "control_tick_cpu_ms_mean": periods[-1].get("tick_cpu_mean_ms"),
        "control_tick_cpu_ms_p99": periods[-1].get("tick_cpu_p99_ms"),
        "sessions": len(sessions), "load_processes": args.load, "page_errors": len(errors),
    }
    report("page", summary, {"holds": holds, "periods": periods, "diagnostics": diag, "errors": errors[:20],
                             "config": {k: getattr(args, k) for k in ("holds", "hold_s", "gap_s", "scene", "seed", "load",
                                                                      "retract_speed", "viewport")}}, args.json)
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--serve":
        raise SystemExit(_child(sys.argv[2:]))
    raise SystemExit("use `assent bench page`")
