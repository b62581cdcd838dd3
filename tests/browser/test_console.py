"""The console in Debian's chromium (Playwright, headless), against the real server.

Starts ``assent serve`` (uvicorn) on a free loopback port with a temporary data dir, opens the
console, starts a retraction on ``flap-left``, sees the plan, acknowledges the approach with the
key, holds the key inside the viser iframe and sees the tool move, releases it and sees it stop,
presses Escape (emergency stop), and checks the session in the store. Saves ``docs/console.png``
with the plan on screen. Also checks that viser's 3D view connects through the proxy.
"""

from __future__ import annotations

import os
import time

import pytest

from tests.browser.conftest import (
    REPO,
    TOKEN,
    close_viser_notice,
    console_server,
    get_json,
    hold_until_moving,
    open_browser,
    sign_in,
    wait_banner,
)

pytestmark = pytest.mark.browser

#: ``ASSENT_SCREENSHOT=1`` refreshes the README's screenshot (docs/console.png); otherwise it goes to a
#: temporary file, so a test run never changes a tracked file
SCREENSHOT = REPO / "docs" / "console.png" if os.environ.get("ASSENT_SCREENSHOT") else None


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with console_server(tmp_path_factory) as url:
        yield url


@pytest.fixture(scope="module")
def page(server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = open_browser(p)
        # the console's own scripts must run under its Content-Security-Policy (script-src 'self'):
        # a plain page signs in and loads the console; no CSP violation may be reported
        strict = browser.new_page()
        violations = []
        strict.on("console", lambda m: violations.append(m.text) if "Content Security Policy" in m.text else None)
        strict.goto(f"{server}/?token={TOKEN}")
        strict.wait_for_selector("#scene option", state="attached", timeout=30_000)
        strict.wait_for_timeout(1000)
        assert not violations, violations
        strict.close()
        # the test's own waits evaluate strings (Playwright's wait_for_function): exempt this page
        pg = browser.new_page(viewport={"width": 1600, "height": 900}, bypass_csp=True)
        pg.errors, pg.requests = [], []
        pg.on("pageerror", lambda e: pg.errors.append(str(e)))
        pg.on("request", lambda r: pg.requests.append(r.url))
        pg.goto(server + "/")  # not signed in: the login page
        assert pg.title().endswith("sign in")
        sign_in(pg, server)
        yield pg
        browser.close()


def tool_pos(pg) -> str:
    return pg.inner_text("[data-testid=tool-pos]")



def test_console_retraction_by_keys(page, server, tmp_path):
    pg = page
    pg.wait_for_function("document.querySelectorAll('#scene option').length >= 3")
    pg.select_option("#scene", "flap-left")
    pg.fill("#seed", "7")
    pg.click("#start")
    # the plan: detection + planning run on the perception worker; then the approach awaits
    pg.wait_for_function("document.querySelector('#banner-title').textContent.toLowerCase().includes('acknowledge')",
                         timeout=180_000)
    pg.wait_for_function("document.querySelector('#control-status').textContent === 'you hold control'")
    figures = pg.inner_text("#figures")
    assert "depth CT" in figures and "mm" in figures and "plan digest" in figures
    status = get_json(server + "/api/v1/live/status")
    pts = status["overlay"]["points"]
    assert {"CT", "CB", "GP", "approach", "final"} <= set(pts)
    step = next(s for s in status["snapshot"]["steps"] if s["id"] == "approach")
    assert step["state"] == "awaiting_ack"

    # acknowledge with the key (keydown on the page)
    pg.keyboard.down("Space")
    pg.wait_for_function("document.querySelector('[data-step=approach] .state').textContent !== 'awaiting ack'")
    pg.keyboard.up("Space")
    wait_banner(pg, "hold space to run", 120_000)  # approach done: retract awaits a fresh press
    pg.wait_for_timeout(800)  # let a live frame with the tool above the flap arrive
    close_viser_notice(pg)
    shot = SCREENSHOT or tmp_path / "console.png"
    pg.screenshot(path=str(shot))
    assert shot.stat().st_size > 10_000

    # hold the key inside the viser iframe (same origin): the tool moves
    box = pg.locator("#viser").bounding_box()
    pg.mouse.click(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.5)
    assert pg.evaluate("document.activeElement.id") == "viser"  # focus is inside the 3D view
    before = tool_pos(pg)
    hold_until_moving(pg)
    pg.wait_for_timeout(1500)
    moved = tool_pos(pg)
    assert moved != before, "the tool did not move while the key was held"
    # release: it stops at once and stays put
    pg.keyboard.up("Space")
    pg.wait_for_function("document.querySelector('[data-testid=tool-state]').textContent !== 'moving'", timeout=2000)
    pg.wait_for_timeout(400)
    stopped = tool_pos(pg)
    pg.wait_for_timeout(1000)
    assert tool_pos(pg) == stopped, "the tool kept moving after release"

    # Escape: emergency stop
    pg.keyboard.press("Escape")
    pg.wait_for_function("document.querySelector('#banner-title').textContent.toLowerCase().includes('emergency')",
                         timeout=10_000)
    sid = status["session"]["id"]
    for _ in range(200):
        s = get_json(f"{server}/api/v1/sessions/{sid}")
        if s["status"] == "ended":
            break
        time.sleep(0.1)
    assert s["outcome"] == "emergency_stop"
    assert s["acknowledgements"] and s["acknowledgements"][0]["source"].startswith("key:Space")
    assert {st["id"]: st["state"] for st in s["steps"]} == {"approach": "done", "retract": "aborted"}
    assert not pg.errors, pg.errors


def test_viser_view_connects_and_nothing_is_fetched_from_outside(page, server):
    frame = page.frame_locator("#viser")
    frame.get_by_text("Connected", exact=True).wait_for(timeout=30_000)
    assert page.evaluate("document.getElementById('viser').contentWindow.location.pathname") == "/viser/"
    outside = [u for u in page.requests if not u.startswith((server, "ws://127.0.0.1", "data:", "blob:"))]
    assert not outside, outside
