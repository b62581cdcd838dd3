"""Thread grasping in Debian's chromium (Playwright, headless), against the real server.

Starts ``assent serve`` on a free loopback port, opens the console (the ``console`` fixture: the one
place the login happens: the operator token's login URL), starts a thread scene, clicks the
cut tip on the live image, sees the plan (its figures in mm; the 3D view receives the plan's
nodes), acknowledges the approach with the key, watches the trials run and the grasp confirmed,
then runs the pull-up by holding the key — the tool moves while it is held and stops when it is
released — to the end of the session, which the store keeps as ``done``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from tests.browser.conftest import close_viser_notice, console_server, get_json, open_browser, sign_in, wait_banner

pytestmark = pytest.mark.browser

#: seed 7 draws a small calibration error (E3 ≈ 0.6 mm): the grasp comes at the third trial, so the
#: test stays short on a loaded machine; the retries of large errors are `assent bench grasp`'s
SCENE, SEED = "thread-110-curved", 7


def true_tip_px(scene: str, seed: int) -> tuple[float, float]:
    """Where the surgeon sees the thread's cut tip: the simulator's thread projected by the true camera
    (the same world the server builds from the scene and seed)."""
    from core.sim.world import World

    world = World.from_scene(scene, seed)
    try:
        u, v = world.camera_true.project(world.thread_points_cam()[:1])[0]
    finally:
        world.close()
    return float(u), float(v)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with console_server(tmp_path_factory, "thread-console") as url:
        yield url


@pytest.fixture(scope="module")
def console(server):
    """A page on the console, signed in as the operator through the login URL."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = open_browser(p)
        # the test's own waits evaluate strings (Playwright's wait_for_function): exempt this page from the CSP
        pg = browser.new_page(viewport={"width": 1600, "height": 900}, bypass_csp=True)
        pg.errors, pg.viser_frames = [], []
        pg.on("pageerror", lambda e: pg.errors.append(str(e)))

        pg.ws_urls, pg.live_closed = [], []

        def on_ws(ws):
            pg.ws_urls.append(ws.url)
            if "/api/v1/live" in ws.url:
                ws.on("close", lambda _ws: pg.live_closed.append(time.time()))
            if "/api/v1/live" not in ws.url:                 # the 3D view's (viser's) websocket
                ws.on("framereceived", lambda payload: pg.viser_frames.append(
                    payload if isinstance(payload, bytes) else payload.encode()))

        pg.on("websocket", on_ws)
        sign_in(pg, server)                                  # the login URL: a session cookie, then the console
        yield pg
        browser.close()


def viser_messages(frames: list[bytes]) -> list[bytes]:
    """viser's websocket frames as the msgpack they carry: each is two little-endian uint64 sizes
    (raw, compressed) and a zstd frame (``zstandard`` comes with viser)."""
    import struct

    import zstandard

    d = zstandard.ZstdDecompressor()
    out = []
    for f in frames:
        raw, size = struct.unpack("<QQ", f[:16])
        out.append(d.decompress(f[16:16 + size], max_output_size=raw))
    return out


def hold(pg, server: str, sid: str, done_js: str, timeout_s: float) -> int:
    """Hold the key until ``done_js`` is true; returns the presses it took. When the supervisor
    halts the tool for a late heartbeat (a ``heartbeat_lost`` event: this loaded machine starves
    the page), the key gets a fresh press, as hold-to-run asks of the surgeon."""
    def losses() -> int:
        return starved(server, sid)

    pg.keyboard.down("Space")
    presses, seen, t_end = 1, losses(), time.time() + timeout_s
    while time.time() < t_end:
        if pg.evaluate(done_js):
            return presses
        if losses() > seen:
            seen = losses()
            pg.keyboard.up("Space")
            pg.wait_for_timeout(300)
            pg.keyboard.down("Space")
            presses += 1
        pg.wait_for_timeout(200)
    pg.keyboard.up("Space")
    raise AssertionError(f"not done after holding the key {timeout_s:.0f} s ({presses} presses): "
                         f"{pg.inner_text('#banner-title')!r} — {pg.inner_text('[data-testid=tool-state]')!r}; "
                         f"{heartbeat_gaps(pg)}")


def starved(server: str, sid: str) -> int:
    """Halts of a starved page: heartbeats that came late, and releases by the page's own live worker
    when the page's main thread stopped responding (``page-unresponsive``)."""
    ev = get_json(f"{server}/api/v1/sessions/{sid}/events?kind=heartbeat_lost&kind=halt")["data"]
    return sum(e["kind"] == "heartbeat_lost" or str(e["data"].get("source", "")).startswith("page-unresponsive")
               for e in ev)


def server_tool(server: str) -> np.ndarray:
    """The tool's position (camera frame, m) in the server's latest snapshot."""
    T = get_json(server + "/api/v1/live/status")["snapshot"]["tool"]["T_cam_tool_estimate"]
    return np.asarray(T, dtype=float)[:3, 3]


def heartbeat_gaps(pg) -> str:
    """The largest gap between two heartbeats the page sent, and between two the server received (ms)."""
    sent = pg.evaluate("window.assentDiagnostics ? window.assentDiagnostics().heartbeatMaxGapMs : null")
    got = pg.evaluate("(() => { try { return S.state.control.heartbeat_gap_ms_max } catch (e) { return null } })()")
    return f"heartbeat gaps: sent {sent} ms, received {got} ms"


def test_thread_grasp_click_plan_acknowledge_trials_and_pull_up(console, server):
    pg = console
    pg.wait_for_function(f"[...document.querySelectorAll('#scene option')].some(o => o.value === '{SCENE}')")
    pg.select_option("#scene", SCENE)
    pg.fill("#seed", str(SEED))
    pg.click("#start")
    wait_banner(pg, "click", 180_000)
    pg.wait_for_function("document.querySelector('#control-status').textContent === 'you hold control'")
    assert "cut tip" in pg.inner_text("#banner-detail")

    # click the tip on the live image (the canvas shows the 640×480 left image scaled)
    u, v = true_tip_px(SCENE, SEED)
    box = pg.locator("#cam").bounding_box()
    pg.mouse.click(box["x"] + (u + 4) * box["width"] / 640, box["y"] + (v - 3) * box["height"] / 480)
    wait_banner(pg, "acknowledge", 180_000)
    figures = pg.inner_text("#figures")
    assert "grasp point from the tip" in figures and "mm" in figures and "plan digest" in figures
    status = get_json(server + "/api/v1/live/status")
    assert {"click", "tip", "grasp_point", "pre_grasp", "trial_1", "pull_up_1"} <= set(status["overlay"]["points"])
    click = status["snapshot"]["plan"]["click_px"]
    assert abs(click[0] - (u + 4)) < 2 and abs(click[1] - (v - 3)) < 2
    # the 3D view got the plan's nodes (viser's websocket messages name them)
    close_viser_notice(pg)
    for name in (b"/plan/grasp_point", b"/plan/jaw_frame", b"/plan/thread_3d", b"/plan/trial_1"):
        for _ in range(100):
            if any(name in f for f in viser_messages(pg.viser_frames)):
                break
            pg.wait_for_timeout(100)
        else:
            raise AssertionError(f"the 3D view never received {name!r} ({len(pg.viser_frames)} frames from "
                                 f"{pg.ws_urls})")

    # The 3D view is checked; hide it now. Headless chromium draws WebGL with swiftshader on the CPU,
    # and on a 2-core machine its redraws of the moving thread starve the page's main thread: its
    # 100 ms heartbeats went out 1.7 s apart and the supervisor (rightly) kept halting the pull-up.
    # A hidden iframe is not drawn; its websocket stays connected.
    pg.evaluate("document.getElementById('viser').style.display = 'none'")
    # acknowledge the approach with the key; the trials run by themselves until the grasp is confirmed
    pg.keyboard.press("Space")
    wait_banner(pg, "hold space to run", 420_000)                      # the pull-up awaits a fresh press
    sid = status["session"]["id"]
    for _ in range(100):                                  # the store writes on its own thread
        trials = [e["data"] for e in get_json(f"{server}/api/v1/sessions/{sid}/events?kind=trial")["data"]]
        if trials and trials[-1]["grasped"]:
            break
        time.sleep(0.1)
    assert trials and trials[-1]["grasped"] and trials[-1]["truth"]["held"]

    # a console whose websocket dropped (the server starved of CPU on a loaded machine) lost control
    # with it, by design: the supervisor recorded the lost connection; the surgeon takes control again
    if pg.inner_text("#control-status") != "you hold control":
        assert pg.live_closed, "the page lost control without losing its connection"
        lost = get_json(f"{server}/api/v1/sessions/{sid}/events?kind=connection_lost")["data"]
        assert lost, "the dropped connection is not an event of the session"
        pg.click("#take-control")
        pg.wait_for_function("document.querySelector('#control-status').textContent === 'you hold control'")

    # pull-up while the key is held; releasing it halts the tool
    before = pg.inner_text("[data-testid=tool-pos]")
    presses = hold(pg, server, sid, "document.querySelector('[data-testid=tool-state]').textContent === 'moving'", 30)
    pg.wait_for_timeout(1200)
    pg.keyboard.up("Space")
    pg.wait_for_function("document.querySelector('[data-testid=tool-state]').textContent !== 'moving'", timeout=20_000)
    moved = pg.inner_text("[data-testid=tool-pos]")
    assert moved != before, f"the tool did not move while the key was held; {heartbeat_gaps(pg)}"
    # stopped: after the supervisor's halt for the release (a starved page may send the release late),
    # the tool the server reports stays put
    for _ in range(100):
        halts = get_json(f"{server}/api/v1/sessions/{sid}/events?kind=halt")["data"]
        if any(h["data"]["reason"] == "pedal released" for h in halts):
            break
        time.sleep(0.1)
    else:
        raise AssertionError(f"no halt for the release; {heartbeat_gaps(pg)}")
    time.sleep(0.5)
    stopped = server_tool(server)
    time.sleep(1.0)
    assert np.linalg.norm(server_tool(server) - stopped) < 2e-4, "the tool kept moving after the release"
    # hold to the end
    complete = "document.querySelector('#banner-title').textContent.toLowerCase().includes('complete')"
    presses += hold(pg, server, sid, complete, 120)
    pg.keyboard.up("Space")
    for _ in range(200):
        s = get_json(f"{server}/api/v1/sessions/{sid}")
        if s["status"] == "ended":
            break
        time.sleep(0.1)
    assert s["outcome"] == "done"
    states = {st["id"]: st["state"] for st in s["steps"]}
    assert states["approach"] == "done" and states["pull-up"] == "done"
    # every press beyond the two the surgeon means was a fresh press after the supervisor halted
    # the tool for a heartbeat that came late (the page, starved of CPU, sent it late)
    lost = starved(server, sid)
    assert presses - 2 <= lost, f"{presses} presses, {lost} heartbeat losses; {heartbeat_gaps(pg)}"
    assert not pg.errors, pg.errors
