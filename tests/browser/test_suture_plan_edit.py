"""Issue 14 part 6 for the suturing gesture, in Debian's chromium, on suture-hard seed 7 000 000.

The page answers the gesture (deep suture, the grasp acknowledged by key, one throw); the first
throw's plan awaits its acknowledgement. Dragging its planned entry point far off the tissue is
refused with the reason (nothing changes); dragging it 20 px outward re-plans the throw (a new
digest, the entry where it was dropped), and the key acknowledges the edited plan: its approach
starts. A second session: the phantom slides 3 mm while the throw's plan awaits its
acknowledgement; the page says it was withdrawn and why, its acknowledgement is refused, the arms
have not moved, and a fresh plan awaits acknowledgement."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tests.browser.conftest import console_server, get_json, open_browser, sign_in, wait_banner
from tests.browser.test_plan_edit import drag, post, status

pytestmark = pytest.mark.browser
SCENE, SEED = "suture-hard", 7_000_000


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with console_server(tmp_path_factory, "suture-edit-console", args=("--sim-controls",)) as url:
        yield url


def _throw_plan(pg, server):
    """Start the session and answer it on the page up to the first throw's plan awaiting its ack."""
    pg.wait_for_function(f"[...document.querySelectorAll('#scene option')].some(o => o.value === '{SCENE}')")
    pg.select_option("#scene", SCENE)
    pg.fill("#seed", str(SEED))
    pg.click("#start")
    pg.wait_for_timeout(300)
    if pg.is_visible("#ask"):                                      # a session left running: end it
        pg.click("#ask-yes")
    wait_banner(pg, "choose", 120_000)
    pg.wait_for_function("S.control.you")
    pg.click("#choice button[data-option=deep]")
    wait_banner(pg, "acknowledge", 120_000)                          # grasp the needle
    pg.keyboard.down("Space")
    pg.wait_for_function("document.querySelector('[data-step=grasp-needle] .state').textContent !== 'awaiting ack'",
                         timeout=30_000)
    pg.keyboard.up("Space")
    pg.wait_for_function("['choose', 'ended'].some(w => document.querySelector('#banner-title').textContent"
                         ".toLowerCase().includes(w))", timeout=240_000)
    # the jaws are timed on the rig's clock (suturing._motion_t), not the wall's: a loaded machine's
    # late ticks no longer close them for less simulated time than the grasp needs
    assert "held by nobody" not in pg.inner_text("#banner-detail")
    wait_banner(pg, "choose", 10_000)                                # registered: how many throws
    pg.click("#choice button[data-option='1']")
    pg.wait_for_function("document.querySelector('[data-step=enter-1] .state') && "
                         "document.querySelector('[data-step=enter-1] .state').textContent === 'awaiting ack'",
                         timeout=120_000)
    st = status(server)
    assert st["snapshot"]["plan"]["kind"] == "suturing-throw"
    return st


def test_a_suture_entry_dragged_on_the_image_is_replanned_and_acknowledged(server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = open_browser(p)
        pg = browser.new_page(viewport={"width": 1600, "height": 900}, bypass_csp=True)
        errors: list = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        sign_in(pg, server)
        st = _throw_plan(pg, server)
        sid, first = st["session"]["id"], st["snapshot"]["plan"]
        try:
            entry = next(q for q in st["overlay"]["primitives"] if q["id"] == "I_a-1")
            assert entry["edit"] == "entry_px"
            pg.wait_for_function("document.querySelector('#cam-hint').textContent.includes('planned entry')",
                                 timeout=10_000)
            # 40 px off the entry flank's line in the needle plane: refused, the plan stays
            drag(pg, entry["uv"], [entry["uv"][0], entry["uv"][1] + 40])
            pg.wait_for_function("document.body.innerText.includes('edit refused')", timeout=60_000)
            assert "entry surface's line" in pg.inner_text("body")
            assert status(server)["snapshot"]["plan"]["digest"] == first["digest"]
            # 20 px outward: re-planned through it
            drop = [entry["uv"][0] - 20, entry["uv"][1]]
            drag(pg, entry["uv"], drop)
            for _ in range(600):
                plan = status(server)["snapshot"]["plan"]
                if plan and plan["digest"] != first["digest"]:
                    break
                time.sleep(0.1)
            assert plan["digest"] != first["digest"], "the drag did not edit the plan"
            edited = status(server)
            e2 = next(q for q in edited["overlay"]["primitives"] if q["id"] == "I_a-1")
            assert abs(e2["uv"][0] - drop[0]) < 5 and abs(e2["uv"][1] - drop[1]) < 5      # px
            code, body = post(server, f"/api/v1/sessions/{sid}/acknowledge", {"step_id": "enter-1",
                                                                               "digest": first["digest"]})
            assert code == 409, body
            pg.wait_for_function(f"S.state.snapshot.plan && S.state.snapshot.plan.digest === '{plan['digest']}' && "
                                 "document.querySelector('[data-step=enter-1] .state').textContent === 'awaiting ack'",
                                 timeout=30_000)
            pg.keyboard.down("Space")                              # the key acknowledges the plan on screen
            pg.wait_for_function("document.querySelector('[data-step=enter-1] .state').textContent !== 'awaiting ack'",
                                 timeout=30_000)
            pg.keyboard.up("Space")
            pg.keyboard.press("Escape")
            wait_banner(pg, "emergency", 30_000)
            for _ in range(200):
                s = get_json(f"{server}/api/v1/sessions/{sid}")
                if s["status"] == "ended":
                    break
                time.sleep(0.1)
            assert s["acknowledgements"][-1]["digest"] == plan["digest"]
            events = get_json(f"{server}/api/v1/sessions/{sid}/events?kind=plan_edited&kind=edit_refused")["data"]
            kinds = [e["kind"] for e in events]
            assert kinds.count("plan_edited") == 1 and kinds.count("edit_refused") == 1
            e = next(e for e in events if e["kind"] == "plan_edited")["data"]
            assert e["from_digest"] == first["digest"] and e["to_digest"] == plan["digest"] and e["source"] == "drag"
            assert not errors, errors
        finally:
            post(server, f"/api/v1/sessions/{sid}/emergency-stop", {"source": "test"})
            browser.close()


def test_a_throw_plan_the_shifted_tissue_made_stale_is_withdrawn_on_the_page(server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = open_browser(p)
        pg = browser.new_page(viewport={"width": 1600, "height": 900}, bypass_csp=True)
        sign_in(pg, server)
        st = _throw_plan(pg, server)
        sid, first = st["session"]["id"], st["snapshot"]["plan"]["digest"]
        try:
            tools0 = st["snapshot"].get("tools") or st["snapshot"].get("tool")
            pg.evaluate("send({type: 'release_control'})")          # the script's request needs the control lease
            pg.wait_for_function("!S.control.you")
            code, body = post(server, f"/api/v1/sessions/{sid}/sim/disturb", {"offset_mm": [3.0, 0.0], "source": "test"})
            assert code == 200, body
            pg.wait_for_function("S.state.snapshot.withdrawn !== null && S.state.snapshot.withdrawn !== undefined",
                                 timeout=60_000)
            assert "the tissue moved" in pg.inner_text("body"), "the page does not say why the plan was withdrawn"
            code, body = post(server, f"/api/v1/sessions/{sid}/acknowledge", {"step_id": "enter-1", "digest": first})
            assert code == 409 and "withdrawn" in body["detail"]
            pg.evaluate("send({type: 'take_control'})")
            pg.wait_for_function("S.control.you")
            pg.wait_for_function(f"S.state.snapshot.plan && S.state.snapshot.plan.digest !== '{first}' && "
                                 "document.querySelector('[data-step=enter-1] .state').textContent === 'awaiting ack'",
                                 timeout=120_000)
            st = status(server)
            tools = st["snapshot"].get("tools") or st["snapshot"].get("tool")
            assert np.allclose(tools["T_cam_tool_estimate"], tools0["T_cam_tool_estimate"], atol=1e-6), \
                "an arm moved while the plan was stale"                 # m (the encoders' estimate)
            pg.keyboard.press("Escape")
        finally:
            post(server, f"/api/v1/sessions/{sid}/emergency-stop", {"source": "test"})
            browser.close()
