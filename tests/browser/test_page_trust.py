"""Issue 15: a page the surgeon can trust, in Debian's chromium with the 3D view open.

Two pages (A, B) on one console. B watches while A holds control: its motion controls are disabled
and a refusal stays on screen. B takes control only after confirming; A is told. B acknowledges and
holds the key; hidden mid-motion it releases the hold and control — the halt and the vacancy name
their cause, and A is offered to take over or abort. A takes over, holds and releases: the halt
says "key released". A's page closes: B is offered the orphaned session and aborts it. Keys: Esc
cannot be unbound nor be a hold key, the hold key cannot be a stop key, an extra stop key stops.
Start while a step awaits acknowledgement asks first. A fresh page after the session shows the
current image and no plan. The layout fits 1024×700 and 1280×800, viser's own panel collapsed
(screenshots in tmp).
"""

from __future__ import annotations

import contextlib
import time
import urllib.request

import pytest

from tests.browser.conftest import (
    TOKEN,
    close_viser_notice,
    console_server,
    get_json,
    hold_until_moving,
    js,
    open_browser,
    sign_in,
    wait_banner,
)

pytestmark = pytest.mark.browser
SCENE, SEED = "flap-left", 7


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with console_server(tmp_path_factory, "trust-console") as url:
        yield url


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = open_browser(p)
        yield b
        b.close()


@pytest.fixture(autouse=True)
def nothing_left_over(browser, server):
    """A test that fails mid-session leaves neither pages (one may hold control) nor a running
    session (REST abort is always allowed): the next test starts on an idle console and reports
    its own failure, not this one's."""
    yield
    for ctx in list(browser.contexts):
        ctx.close()
    for _ in range(100):
        s = get_json(f"{server}/api/v1/live/status")["session"]
        if not (s and s["running"]):
            return
        req = urllib.request.Request(f"{server}/api/v1/sessions/{s['id']}/abort", data=b"{}", method="POST",
                                     headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
        with contextlib.suppress(OSError):
            urllib.request.urlopen(req, timeout=10).close()
        time.sleep(0.2)
    raise AssertionError(f"session {s['id']} still runs 20 s after its abort")


def new_page(browser, server, w=1280, h=800):
    pg = browser.new_page(viewport={"width": w, "height": h}, bypass_csp=True)
    pg.errors = []
    pg.on("pageerror", lambda e: pg.errors.append(str(e)))
    sign_in(pg, server)
    pg.wait_for_function("S.conn && S.clientId", timeout=30_000)
    return pg


def text(pg, sel: str) -> str:
    return pg.inner_text(sel)


def test_layout_fits_a_laptop_without_horizontal_scrolling(browser, server, tmp_path):
    for w, h in ((1024, 700), (1280, 800)):
        pg = new_page(browser, server, w, h)
        close_viser_notice(pg)
        assert pg.evaluate("document.documentElement.scrollWidth") <= w
        for sel in ("#start", "#steps", "#ack", "#hold", "#abort", "#figures", "#estop", "#take-control", "#cam", "#viser"):
            box = pg.locator(sel).bounding_box()
            assert box and box["x"] >= 0 and box["x"] + box["width"] <= w + 0.5, (w, sel, box)
        for sel in ("#start", "#ack", "#hold", "#abort", "#estop"):   # on screen without scrolling
            box = pg.locator(sel).bounding_box()
            assert box["y"] + box["height"] <= h, (w, h, sel, box)
        # viser's own panel is collapsed: the 3D canvas is what shows on a 20 × 20 grid over the view
        # (its mobile bottom sheet, open over the narrow column, left 64 % of it)
        pg.wait_for_function("document.getElementById('viser').contentDocument.querySelector('canvas')", timeout=30_000)
        shown = pg.evaluate("""() => {
            const d = document.getElementById('viser').contentDocument, W = d.defaultView.innerWidth,
                  H = d.defaultView.innerHeight;
            let n = 0;
            for (let i = 0; i < 20; i++) for (let j = 0; j < 20; j++) {
              const e = d.elementFromPoint((i + 0.5) * W / 20, (j + 0.5) * H / 20);
              if (e && e.tagName === 'CANVAS') n++;
            }
            return n / 400; }""")
        assert shown >= 0.85, (w, h, shown)
        shot = tmp_path / f"console-{w}x{h}.png"
        pg.screenshot(path=str(shot))
        assert shot.stat().st_size > 10_000
        assert not pg.errors, pg.errors
        pg.close()


def test_keys_escape_always_stops_and_is_never_a_hold_key(browser, server):
    pg = new_page(browser, server)
    pg.evaluate("localStorage.setItem('assent.keys.v2', JSON.stringify({hold0: 'Escape', hold1: 'KeyB', stops: ['Space']}))")
    pg.reload()
    pg.wait_for_function("S.conn", timeout=30_000)
    assert pg.evaluate("[Keys.hold0, Keys.stops()]") == ["Space", ["Escape"]]   # the stored bad bindings dropped
    pg.click("#key-hold0")
    pg.keyboard.press("Escape")                      # Esc while binding: a stop, not a binding
    assert pg.evaluate("Keys.hold0") == "Space"
    pg.click("#key-stop")
    pg.keyboard.press("Space")                       # the hold key cannot be a stop key
    assert "hold key" in text(pg, "#message") and pg.evaluate("Keys.stops()") == ["Escape"]
    pg.click("#key-stop")
    pg.keyboard.press("KeyX")
    assert pg.evaluate("Keys.stops()") == ["Escape", "KeyX"]
    pg.click("#key-hold1")
    pg.keyboard.press("KeyX")                        # a stop key cannot be a hold key
    assert pg.evaluate("Keys.hold1") == "KeyB" and "emergency-stop key" in text(pg, "#message")
    assert "Esc" in text(pg, "#stop-keys") and pg.locator("#stop-keys [data-unbind=Escape]").count() == 0
    pg.close()


def test_control_hand_over_halts_orphans_and_abort(browser, server):
    a, b = new_page(browser, server), new_page(browser, server)
    for pg in (a, b):
        close_viser_notice(pg)
    a.select_option("#scene", SCENE)
    a.fill("#seed", str(SEED))
    a.click("#start")
    wait_banner(a, "acknowledge", 300_000)
    js(a, "S.control.you")
    sid = a.evaluate("S.state.session.id")
    # B watches: its controls look and act disabled; a refusal stays until the state changes
    js(b, "S.state && S.state.session && S.state.session.id === '%s' && S.control.holder" % sid)
    assert "holds control" in text(b, "#control-status")
    assert b.is_disabled("#ack") and b.is_disabled("#hold") and b.is_disabled("#abort")
    assert "watching" in text(b, "#banner-detail")
    b.keyboard.down("Space")
    b.keyboard.up("Space")
    b.wait_for_timeout(1200)                         # a dozen state messages later
    assert "take control first" in text(b, "#message")
    # taking control asks first; A is told
    b.click("#take-control")
    assert b.is_visible("#ask") and "holds control" in text(b, "#ask-text")
    b.click("#ask-no")
    b.wait_for_timeout(300)
    assert not b.evaluate("S.control.you")
    b.click("#take-control")
    b.click("#ask-yes")
    js(b, "S.control.you")
    js(a, "!S.control.you")
    assert "control was taken from this page" in text(a, "#message")
    # B acknowledges, holds; hidden mid-motion it lets go of the hold and of control
    b.keyboard.down("Space")
    js(b, "document.querySelector('[data-step=approach] .state').textContent !== 'awaiting ack'")
    b.keyboard.up("Space")
    wait_banner(b, "hold space to run", 120_000)
    hold_until_moving(b)
    b.evaluate("""Object.defineProperty(document, 'hidden', {get: () => true, configurable: true});
                  document.dispatchEvent(new Event('visibilitychange'))""")
    js(a, "S.state.snapshot.halt && S.state.snapshot.halt.source.startsWith('page-hidden') && !S.control.holder")
    assert "nobody holds control" in text(a, "#control-status")
    wait_banner(a, "nobody holds control", 5000)
    assert "hidden" in text(a, "#banner-detail")
    for act in ("take", "abort"):
        assert a.locator(f"#banner-actions [data-act={act}]").is_visible()
    b.keyboard.up("Space")
    b.evaluate("""Object.defineProperty(document, 'hidden', {get: () => false, configurable: true});
                  document.dispatchEvent(new Event('visibilitychange'))""")
    # A takes over (nobody held control: no question), holds and releases: the halt names its cause
    a.click("#banner-actions [data-act=take]")
    js(a, "S.control.you")
    hold_until_moving(a)
    a.wait_for_timeout(300)
    a.keyboard.up("Space")
    wait_banner(a, "key released", 5000)
    assert "resume" in text(a, "#banner-detail") and "released" in text(a, "[data-testid=tool-state]")
    wait_banner(b, "key released", 5000)
    # A's page goes away mid-step: B is offered the orphaned session, with the reason, and aborts it
    a_id = a.evaluate("S.clientId")
    a.close()                                        # (a closing page is hidden first: it lets go of control)
    wait_banner(b, "nobody holds control", 10_000)
    # the reason names the page that left: "closed" when its last message or its close frame (1001)
    # got out, "connection was lost" when the browser tore the page down first (seen under load)
    why = text(b, "#banner-detail")
    assert "closed" in why or f"connection was lost (console {a_id})" in why, why
    b.click("#banner-actions [data-act=abort]")
    wait_banner(b, "ended", 10_000)
    assert "aborted" in text(b, "#banner-title").lower()
    for _ in range(100):
        s = get_json(f"{server}/api/v1/sessions/{sid}")
        if s["status"] == "ended":
            break
        b.wait_for_timeout(100)
    assert s["outcome"] == "aborted" and {st["id"]: st["state"] for st in s["steps"]}["retract"] == "aborted"
    # after the session: a normal note, not a red one, for a key press; a fresh page shows the current image, no plan
    b.keyboard.press("Space")
    assert "no session is running" in text(b, "#message") and "bad" not in b.get_attribute("#message", "class")
    c = new_page(browser, server)
    js(c, "S.state && S.state.session && S.frame !== null")
    assert c.evaluate("overlayNow()") is None and c.evaluate("S.state.overlay") is None
    c.close()
    assert not b.errors, b.errors
    b.close()                                        # (its control lease would refuse the next test's start)


def test_start_while_a_step_awaits_acknowledgement_asks_first_and_an_extra_stop_key_stops(browser, server):
    pg = new_page(browser, server)
    pg.evaluate("localStorage.setItem('assent.keys.v2', JSON.stringify({hold0: 'Space', hold1: 'KeyB', stops: ['KeyX']}))")
    pg.reload()
    pg.wait_for_function("S.conn && S.clientId", timeout=30_000)
    pg.select_option("#scene", SCENE)
    pg.click("#start")
    wait_banner(pg, "acknowledge", 300_000)
    sid = pg.evaluate("S.state.session.id")
    pg.click("#start")
    assert pg.is_visible("#ask") and "awaits acknowledgement" in text(pg, "#ask-text")
    pg.click("#ask-no")
    pg.wait_for_timeout(500)
    assert pg.evaluate("S.state.session.id") == sid and pg.evaluate("running()")
    pg.keyboard.press("KeyX")
    wait_banner(pg, "emergency stop", 10_000)
    assert "key:KeyX" in pg.evaluate("document.querySelector('#banner-title').textContent")
    assert not pg.errors, pg.errors
    pg.close()
