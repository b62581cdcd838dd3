"""The review page in Debian's chromium (Playwright, headless), as the reviewer, against the real
server (issue 14 part 6, review): filter the sessions, open one, move the timeline and see the viser
replay's clock and the tool pose follow; play the replay and see the cursor follow it; and no write
works for the reviewer — the page sends none, and the ones tried from it are refused and change
nothing. The store is filled with known sessions before the console starts
(:mod:`tests.browser.review_data`), with a real viser recording of the traced tool motion.
"""

from __future__ import annotations

import re

import pytest

from tests.browser import review_data
from tests.browser.conftest import TOKEN, console_server, get_json, open_browser

pytestmark = pytest.mark.browser

REVIEWER_TOKEN = "browser-test-reviewer-token-9876543210"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    ids: dict = {}
    with console_server(tmp_path_factory, "review-data", env={"ASSENT_REVIEWER_TOKEN": REVIEWER_TOKEN},
                        prepare=lambda d: ids.update(review_data.fill(d))) as url:
        yield url, ids


@pytest.fixture(scope="module")
def page(server):
    from playwright.sync_api import sync_playwright

    url, _ = server
    with sync_playwright() as p:
        browser = open_browser(p)
        # the page's own scripts run under its Content-Security-Policy (script-src 'self'): no violation
        strict = browser.new_page()
        violations = []
        strict.on("console", lambda m: violations.append(m.text) if "Content Security Policy" in m.text else None)
        strict.goto(f"{url}/?token={REVIEWER_TOKEN}")
        strict.goto(f"{url}/review")
        strict.wait_for_selector("#rows tr[data-id]", timeout=30_000)
        strict.wait_for_timeout(500)
        assert not violations, violations
        strict.close()
        pg = browser.new_page(viewport={"width": 1600, "height": 1000}, bypass_csp=True)
        pg.errors, pg.requests = [], []
        pg.on("pageerror", lambda e: pg.errors.append(str(e)))
        pg.on("request", lambda r: pg.requests.append((r.method, r.url)))
        pg.goto(f"{url}/?token={REVIEWER_TOKEN}")
        assert pg.url == url + "/", "the token must leave the address bar"
        pg.goto(f"{url}/review")
        pg.wait_for_selector("#rows tr[data-id]", timeout=30_000)
        yield pg
        browser.close()


def _titles(pg, sel: str) -> list[str]:
    """The tooltips (SVG <title>) of a chart's bars, sorted."""
    return sorted(pg.evaluate(f"Array.from(document.querySelectorAll('{sel} rect title')).map(t => t.textContent)"))


def _t(pg, sel: str) -> float:
    return float(pg.inner_text(sel))


def _tool_x(pg) -> float:
    m = re.search(r"x (-?[\d.]+)", pg.inner_text("[data-testid=tool-pose]"))
    assert m, pg.inner_text("[data-testid=tool-pose]")
    return float(m.group(1))


def _replay_clock(pg) -> float | None:
    """viser's own playback clock, read from its slider inside the replay iframe."""
    return pg.evaluate("""() => { const d = document.getElementById('viser').contentDocument;
        const s = d && d.querySelector('[role=slider]');
        return s ? parseFloat(s.getAttribute('aria-valuenow')) : null; }""")


def _click_timeline(pg, t_rel: float, duration: float) -> None:
    """A real mouse click on the timeline at ``t_rel`` seconds after the start (its time axis spans
    x = 110…990 of the SVG's 1000 units)."""
    box = pg.locator("#tl-svg").bounding_box()
    x = box["x"] + (110 + t_rel / duration * 880) / 1000 * box["width"]
    pg.mouse.click(x, box["y"] + 20)


def test_filter_open_and_the_replay_follows_the_timeline(page, server):
    pg = page
    url, ids = server
    assert pg.inner_text("[data-testid=role]") == "reviewer"
    assert pg.inner_text("[data-testid=count]") == "4 matching"
    # analytics plotted: one success bar per (gesture, scene) — retraction 100 %, thread grasp 33 %
    bars = _titles(pg, "[data-testid=chart-success]")
    assert bars == ["success rate (%): 100", "success rate (%): 33.33"], bars

    pg.select_option("#f-outcome", "failed")
    pg.click("#apply")
    pg.wait_for_function("document.querySelector('[data-testid=count]').textContent === '2 matching'", timeout=10_000)
    assert {r.get_attribute("data-id") for r in pg.locator("#rows tr[data-id]").all()} == {ids["thread1"], ids["thread2"]}
    # a bad filter (from after to) is refused with its reason and the listing stays as it was
    pg.fill("#f-from", "2026-12-31")
    pg.fill("#f-to", "2026-01-01")
    pg.click("#apply")
    pg.wait_for_function("document.querySelector('[data-testid=filter-error]').textContent.includes('must be before')",
                         timeout=10_000)
    assert pg.locator("#rows tr[data-id]").count() == 2
    pg.fill("#f-from", "")
    pg.fill("#f-to", "")
    pg.select_option("#f-outcome", "")
    pg.select_option("#f-task", "retraction")
    pg.click("#apply")
    pg.wait_for_function("document.querySelector('[data-testid=count]').textContent === '1 matching'", timeout=10_000)
    assert pg.inner_text("[data-testid=filter-error]") == ""

    pg.click(f"#rows tr[data-id='{ids['reviewed']}']")
    pg.wait_for_selector("#detail:not([hidden])", timeout=10_000)
    assert "1.25 s" in pg.inner_text("[data-testid=acks]") and "key:Space" in pg.inner_text("[data-testid=acks]")
    incidents = pg.inner_text("[data-testid=incidents]")
    assert "the digest is not the plan's" in incidents and "pedal released" in incidents and "render took 2 s" in incidents
    assert "grasp depth" in pg.inner_text("[data-testid=plan-figures]")
    assert pg.locator("#keyframes img").count() == 2
    assert _titles(pg, "[data-testid=visible]") == ["after: 55", "after: 61", "before: 30", "before: 42"]
    pg.wait_for_function("window.assentReview().replay !== null", timeout=60_000)  # viser loaded the recording
    duration = 6.2  # session_started at 0 s … session_ended at 6.2 s

    for t_rel in (2.0, 4.6, 1.4):
        before_x = _tool_x(pg) if "x " in pg.inner_text("[data-testid=tool-pose]") else None
        _click_timeline(pg, t_rel, duration)
        pg.wait_for_timeout(600)
        clock = _t(pg, "[data-testid=clock]")
        assert abs(clock - t_rel) < 0.05, (clock, t_rel)
        replay = _replay_clock(pg)
        assert replay is not None and abs(replay - (clock - review_data.REPLAY_START)) < 0.02, (replay, clock)
        assert _t(pg, "[data-testid=replay-clock]") == pytest.approx(replay, abs=0.01)
        x = _tool_x(pg)
        assert abs(x - review_data.tool_x_mm(clock)) <= 0.5 + 1e-6, (x, clock)          # the traced pose then
        if before_x is not None:
            assert abs(x - before_x) > 5.0
    # the cursor moves on its own when the replay plays (viser's own play button)
    pg.evaluate("""() => { const d = document.getElementById('viser').contentDocument;
        d.querySelector('.mantine-ActionIcon-root').click(); }""")
    pg.wait_for_timeout(1500)
    clock, replay = _t(pg, "[data-testid=clock]"), _replay_clock(pg)
    assert clock > 1.4 + 0.5, clock
    assert abs(clock - review_data.REPLAY_START - replay) < 0.3, (clock, replay)
    assert not pg.errors, pg.errors


def test_the_reviewer_changes_nothing(page, server):
    pg = page
    url, ids = server
    before = get_json(url + "/api/v1/sessions?limit=100")
    events = get_json(url + f"/api/v1/sessions/{ids['reviewed']}/events")
    # the page itself sent only reads
    sent = {m for m, u in pg.requests if u.startswith(url)}
    assert sent <= {"GET"}, sent
    assert all(u.startswith(url) or u.startswith("data:") or u.startswith("blob:") for _, u in pg.requests), \
        [u for _, u in pg.requests if not u.startswith(url)][:5]
    # writes tried from the signed-in reviewer's page: refused, with the reason
    got = pg.evaluate("""async (sid) => {
        const out = [];
        const tries = [["POST", "/api/v1/sessions", {task: "retraction", scene: "flap-left", seed: 1}],
                       ["POST", `/api/v1/sessions/${sid}/acknowledge`, {step_id: "approach", digest: "abc123"}],
                       ["POST", `/api/v1/sessions/${sid}/abort`, {}],
                       ["DELETE", `/api/v1/sessions/${sid}`, null],
                       ["PUT", `/api/v1/sessions/${sid}`, {outcome: "failed"}]];
        for (const [method, path, body] of tries) {
            const r = await fetch(path, {method, headers: {"content-type": "application/json"},
                                         body: body === null ? undefined : JSON.stringify(body)});
            out.push([method, path, r.status, (await r.json()).detail]);
        }
        return out; }""", ids["reviewed"])
    for method, path, status, detail in got:
        assert status == 403, (method, path, status, detail)
        assert "reviewers may read" in detail
    assert get_json(url + "/api/v1/sessions?limit=100") == before
    assert get_json(url + f"/api/v1/sessions/{ids['reviewed']}/events") == events
    assert get_json(url + "/api/v1/whoami", token=REVIEWER_TOKEN)["role"] == "reviewer"
    assert TOKEN != REVIEWER_TOKEN
