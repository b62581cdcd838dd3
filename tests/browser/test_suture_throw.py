"""Issue 12 part 8: one suture throw from the console, in Debian's chromium, on suture-hard seed 7 000 000.

The page answers the gesture: deep suture, the needle grasp acknowledged by key, one throw. The
throw's needle path reaches the 3D view (viser's websocket carries its nodes). The key acknowledges
the approach, then is held to stitch. A release while the arm moves halts both arms: the halt is the
tick after the server received the release (the tool stopped within one control period of it, plus
the heartbeat margin for a late tick), and neither arm's commanded joints change after it (the
session's ``trace`` events). The key is held again: the stitch completes, the regrasp, extraction
and hand-off are acknowledged, the session ends ``done``, and the throw's measured e_in, e_out, β_in,
β_out, d_h, s_n (eq. 16–17) are on the page as the ``throw`` event recorded them.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from core.tasks.supervisor import SupervisorConfig
from tests.browser.conftest import close_viser_notice, console_server, get_json, open_browser, sign_in, wait_banner
from tests.browser.test_thread_grasp import heartbeat_gaps, hold, starved, viser_messages

pytestmark = pytest.mark.browser
SCENE, SEED = "suture-hard", 7_000_000
#: a late control tick, as the supervisor allows for a heartbeat (s)
MARGIN = SupervisorConfig().heartbeat_margin
PLAN_NODES = (b"/plan/tip-sweep-1", b"/plan/centre-1", b"/plan/needle-entry-1", b"/plan/I_a-1", b"/plan/O_a-1",
              b"/plan/M-1")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with console_server(tmp_path_factory, "suture-throw-console") as url:
        yield url


def events(server: str, sid: str, *kinds: str, after: int = 0) -> list[dict]:
    q = "&".join(f"kind={k}" for k in kinds)
    return get_json(f"{server}/api/v1/sessions/{sid}/events?{q}&after={after}")["data"]


def step_state(pg, step: str) -> str | None:
    return pg.evaluate(f"(() => {{ const e = document.querySelector('[data-step={step}] .state'); "
                       "return e ? e.textContent : null; })()")


def wait_step(pg, step: str, state: str, timeout_ms: float) -> None:
    try:
        pg.wait_for_function(f"(() => {{ const e = document.querySelector('[data-step={step}] .state'); "
                             f"return e && e.textContent === '{state}'; }})()", timeout=timeout_ms)
    except Exception:
        raise AssertionError(f"step {step} not {state!r} after {timeout_ms / 1e3:.0f} s: {step_state(pg, step)!r}; "
                             f"{pg.inner_text('#banner-title')!r} — {pg.inner_text('#banner-detail')!r}") from None


#: releases the held key from inside the page as soon as the page shows the arm moving (a stitch waypoint's
#: motion lasts a few control periods; a release sent through Playwright's round trip came after it)
RELEASE_ON_MOTION = """() => {
  const ts = document.querySelector('[data-testid=tool-state]');
  window.__assentReleased = false;
  const up = () => { window.__assentReleased = true;
                     window.dispatchEvent(new KeyboardEvent('keyup', {code: 'Space', key: ' ', bubbles: true})); };
  const ob = new MutationObserver(() => { if (ts.textContent === 'moving') { ob.disconnect(); up(); } });
  ob.observe(ts, {childList: true, characterData: true, subtree: true});
  window.__assentStopWatch = () => ob.disconnect();
}"""


def release_while_moving(pg, server: str, sid: str, tries: int = 20) -> tuple[dict, dict]:
    """Hold the key and release it the moment the page shows the arm moving; the release and the
    halt it caused. A release that lands between two waypoints' motions (the arm waiting for its
    frame) halts nothing that moved, and a late heartbeat (a starved page) halts the arm first: then
    press again."""
    for _ in range(tries):
        last = max([e["seq"] for e in events(server, sid, "pedal", "halt")] or [0])
        lost = starved(server, sid)
        pg.evaluate(RELEASE_ON_MOTION)
        pg.keyboard.down("Space")
        t_end = time.time() + 60
        while time.time() < t_end and not pg.evaluate("window.__assentReleased"):
            if starved(server, sid) > lost:                # halted for a late heartbeat: a fresh press
                break
            pg.wait_for_timeout(300)
        pg.evaluate("window.__assentStopWatch()")
        pg.keyboard.up("Space")                              # (already released by the page, or now)
        for _ in range(50):          # the store writes on its own thread; a halt follows its release in one tick
            if any(e["kind"] == "pedal" and not e["data"]["pressed"] for e in events(server, sid, "pedal", after=last)):
                break
            time.sleep(0.1)
        time.sleep(0.3)
        new = events(server, sid, "pedal", "halt", after=last)
        ups = [e for e in new if e["kind"] == "pedal" and not e["data"]["pressed"]]
        halt = next((e for e in new if e["kind"] == "halt" and ups and e["seq"] > ups[0]["seq"]), None)
        if halt is not None and halt["data"]["cause"] == "released":
            return ups[0], halt
        pg.wait_for_timeout(300)
    raise AssertionError(f"no release caught the arm moving in {tries} tries; {heartbeat_gaps(pg)}")


def test_one_suture_throw_from_the_console(server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = open_browser(p)
        pg = browser.new_page(viewport={"width": 1600, "height": 900}, bypass_csp=True)
        errors: list = []
        frames: list[bytes] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.on("websocket", lambda ws: None if "/api/v1/live" in ws.url else ws.on(
            "framereceived", lambda payload: frames.append(payload if isinstance(payload, bytes) else payload.encode())))
        sign_in(pg, server)
        sid = None
        try:
            pg.wait_for_function(f"[...document.querySelectorAll('#scene option')].some(o => o.value === '{SCENE}')")
            pg.select_option("#scene", SCENE)
            pg.fill("#seed", str(SEED))
            pg.click("#start")
            wait_banner(pg, "choose", 120_000)
            pg.wait_for_function("S.control.you")
            sid = get_json(server + "/api/v1/live/status")["session"]["id"]
            pg.click("#choice button[data-option=deep]")
            wait_step(pg, "grasp-needle", "awaiting ack", 120_000)
            pg.keyboard.press("Space")
            wait_banner(pg, "choose", 300_000)                     # registered: how many throws
            pg.click("#choice button[data-option='1']")
            wait_step(pg, "enter-1", "awaiting ack", 120_000)
            st = get_json(server + "/api/v1/live/status")
            plan = st["snapshot"]["plan"]
            assert plan["kind"] == "suturing-throw" and plan["preset"] == "deep"
            assert "bite depth d_h" in pg.inner_text("#figures") and "mm" in pg.inner_text("#figures")

            # the needle path in the 3D view: viser's websocket carried the plan's nodes
            close_viser_notice(pg)
            for name in PLAN_NODES:
                for _ in range(100):
                    if any(name in f for f in viser_messages(frames)):
                        break
                    pg.wait_for_timeout(100)
                else:
                    raise AssertionError(f"the 3D view never received {name!r} ({len(frames)} frames)")
            # checked; hidden now: swiftshader's redraws would starve the page's heartbeats (see test_thread_grasp)
            pg.evaluate("document.getElementById('viser').style.display = 'none'")

            pg.keyboard.press("Space")                             # acknowledge the approach and entry
            wait_step(pg, "stitch-1", "awaiting ack", 300_000)       # the stitch awaits a press

            # hold to stitch; a release while the arm moves halts both arms within one control period
            release, halt = release_while_moving(pg, server, sid)
            period = events(server, sid, "session_started")[0]["data"]["control_period_s"]
            assert halt["step_id"] == "stitch-1" and halt["data"]["t_last_motion"] is not None
            t_stopped = halt["data"]["t_last_motion"] + period       # its last tick's motion ended a period later
            assert t_stopped - release["data"]["t_command"] <= period + MARGIN, (halt, release)
            pg.wait_for_timeout(1500)                              # the arms hold: their commands do not change
            after = events(server, sid, "trace", after=halt["seq"])
            presses = [e for e in events(server, sid, "pedal") if e["seq"] > halt["seq"] and e["data"]["pressed"]]
            assert not presses, "the key was pressed again before the check"
            assert len(after) >= 10, f"{len(after)} trace events in 1.5 s"
            sp0 = after[0]["data"]["setpoints_jp"]
            assert set(sp0) == {"raven_left", "raven_right"}
            for e in after[1:]:
                for arm, q in e["data"]["setpoints_jp"].items():
                    assert np.allclose(q, sp0[arm], atol=1e-9), f"{arm}'s command changed after the release"
            start = next(e for e in events(server, sid, "step_state") if e["step_id"] == "stitch-1")["seq"]
            before = [e for e in events(server, sid, "trace", after=start) if e["seq"] < release["seq"]
                      and e["data"]["pedal_held"]]
            moved = [np.max(np.abs(np.subtract(e["data"]["setpoints_jp"]["raven_left"], sp0["raven_left"])))
                     for e in before]
            assert moved and max(moved) > 1e-3, "the inserting arm's command did not change while the key was held"

            # hold again: the stitch completes; the regrasp, extraction and hand-off are acknowledged
            hold(pg, server, sid, "document.querySelector('[data-step=stitch-1] .state').textContent === 'done'", 400)
            pg.keyboard.up("Space")
            for step in ("regrasp-1", "extract-1", "handoff-1"):
                wait_step(pg, step, "awaiting ack", 300_000)
                pg.keyboard.press("Space")
            wait_banner(pg, "complete", 400_000)
            for _ in range(200):
                s = get_json(f"{server}/api/v1/sessions/{sid}")
                if s["status"] == "ended":
                    break
                time.sleep(0.1)
            assert s["outcome"] == "done", s
            throw = events(server, sid, "throw")[0]["data"]
            measured = throw["measured"]
            assert measured is not None, throw.get("error")
            page = pg.inner_text("#measurements")
            for key, name in (("e_in", "e_in"), ("e_out", "e_out"), ("beta_in", "β_in"), ("beta_out", "β_out"),
                              ("d_h", "d_h"), ("s_n", "s_n")):
                row = next((ln for ln in page.splitlines() if ln.startswith(f"{name} measured (throw 1)")), None)
                assert row is not None, f"{name} is not on the page: {page!r}"
                shown = float(row.split("\t")[-1].split()[0])
                assert abs(shown - measured[key]) <= 0.0051, (row, measured[key])    # mm or ° (2 digits)
            assert "mm" in page and "°" in page
            lost = starved(server, sid)
            print(f"released → stopped {(t_stopped - release['data']['t_command']) * 1e3:.1f} ms (period "
                  f"{period * 1e3:.0f} ms); heartbeat losses {lost}; measured {measured}")
            assert not errors, errors
        finally:
            if sid is not None:
                from tests.browser.test_plan_edit import post

                post(server, f"/api/v1/sessions/{sid}/emergency-stop", {"source": "test"})
            browser.close()
