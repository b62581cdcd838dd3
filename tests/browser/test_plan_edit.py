"""Issue 14 part 6, in Debian's chromium with the 3D view open, on flap-left.

Edit by dragging: the plan's grasping point GP is dragged on the live image along the flap's
border; the console re-plans (a new digest, GP moved, CT kept); a drag far inside the flap is
refused with the reason and nothing changes; the key acknowledges the edited plan and the approach
goes there. The store keeps both plans and the edit.

Stale plan: the flap slides (the simulator's control, ``--sim-controls``) while the approach awaits
its acknowledgement; the page says the plan was withdrawn and why, an acknowledgement of it is
refused, the tool has not moved, and a fresh plan awaits acknowledgement."""

from __future__ import annotations

import time

import pytest

from tests.browser.conftest import console_server, get_json, open_browser, sign_in, wait_banner

pytestmark = pytest.mark.browser
SCENE, SEED = "flap-left", 7


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with console_server(tmp_path_factory, "edit-console", args=("--sim-controls",)) as url:
        yield url


def post(server: str, path: str, body: dict) -> tuple[int, dict]:
    import json
    import urllib.error
    import urllib.request

    from tests.browser.conftest import TOKEN

    req = urllib.request.Request(server + path, method="POST", data=json.dumps(body).encode(),
                                 headers={"Authorization": f"Bearer {TOKEN}", "content-type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def status(server: str) -> dict:
    return get_json(server + "/api/v1/live/status")


def drag(pg, uv_from, uv_to) -> None:
    """Drag on the live image from one left-image pixel to another (the canvas shows 640×480 scaled)."""
    box = pg.locator("#cam").bounding_box()
    sx, sy = box["width"] / 640, box["height"] / 480
    pg.mouse.move(box["x"] + uv_from[0] * sx, box["y"] + uv_from[1] * sy)
    pg.mouse.down()
    for k in range(1, 6):
        f = k / 5
        pg.mouse.move(box["x"] + (uv_from[0] + f * (uv_to[0] - uv_from[0])) * sx,
                      box["y"] + (uv_from[1] + f * (uv_to[1] - uv_from[1])) * sy)
    pg.mouse.up()


def test_a_plan_edited_by_dragging_its_grasping_point_is_acknowledged_and_run(server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = open_browser(p)
        pg = browser.new_page(viewport={"width": 1600, "height": 900}, bypass_csp=True)
        errors: list = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        sign_in(pg, server)
        pg.wait_for_function(f"[...document.querySelectorAll('#scene option')].some(o => o.value === '{SCENE}')")
        pg.select_option("#scene", SCENE)
        pg.fill("#seed", str(SEED))
        pg.click("#start")
        wait_banner(pg, "acknowledge", 180_000)
        pg.wait_for_function("S.control.you")
        st = status(server)
        sid, first = st["session"]["id"], st["snapshot"]["plan"]
        try:
            _edit_and_run(pg, server, sid, first, st, errors)
        finally:                                                      # never leave the session for the next test
            post(server, f"/api/v1/sessions/{sid}/emergency-stop", {"source": "test"})
            browser.close()


def _edit_and_run(pg, server, sid, first, st, errors):
    """Drag GP inside the flap (refused), then along its border (edited); acknowledge by key."""
    gp = next(q for q in st["overlay"]["primitives"] if q["id"] == "GP")
    assert gp["edit"] == "GP_px"
    pg.wait_for_function("document.querySelector('#cam-hint').textContent.includes('drag GP')", timeout=10_000)

    # far inside the flap: refused with the reason, the plan stays
    drag(pg, gp["uv"], [gp["uv"][0] - 60, gp["uv"][1]])
    pg.wait_for_function("document.body.innerText.includes('edit refused')", timeout=60_000)
    assert "from the flap's border" in pg.inner_text("body")
    assert status(server)["snapshot"]["plan"]["digest"] == first["digest"]

    # along the border: re-planned, a new digest awaiting its acknowledgement
    drag(pg, gp["uv"], [gp["uv"][0] - 6, gp["uv"][1] + 30])
    for _ in range(600):
        plan = status(server)["snapshot"]["plan"]
        if plan and plan["digest"] != first["digest"]:
            break
        time.sleep(0.1)
    assert plan["digest"] != first["digest"], "the drag did not edit the plan"
    edited = status(server)
    gp2 = next(q for q in edited["overlay"]["primitives"] if q["id"] == "GP")
    assert abs(gp2["uv"][1] - (gp["uv"][1] + 30)) < 10 and edited["overlay"]["points"]["CT"] == st["overlay"]["points"]["CT"]
    # the page shows the edited plan (an acknowledgement of the old one would be refused: withdrawn)
    pg.wait_for_function(f"S.state.snapshot.plan && S.state.snapshot.plan.digest === '{plan['digest']}' && "
                         "document.querySelector('[data-step=approach] .state').textContent === 'awaiting ack'",
                         timeout=30_000)

    # the key acknowledges the plan on screen: the edited one
    pg.keyboard.down("Space")
    pg.wait_for_function("document.querySelector('[data-step=approach] .state').textContent !== 'awaiting ack'",
                         timeout=30_000)
    pg.keyboard.up("Space")
    wait_banner(pg, "hold space to run", 120_000)                               # approach done: retract awaits
    pg.keyboard.press("Escape")
    wait_banner(pg, "emergency", 30_000)
    for _ in range(200):
        s = get_json(f"{server}/api/v1/sessions/{sid}")
        if s["status"] == "ended":
            break
        time.sleep(0.1)
    assert [a["digest"] for a in s["acknowledgements"]] == [plan["digest"]]
    events = get_json(f"{server}/api/v1/sessions/{sid}/events?kind=plan&kind=plan_edited&kind=edit_refused")["data"]
    kinds = [e["kind"] for e in events]
    assert kinds.count("plan") == 2 and kinds.count("plan_edited") == 1 and kinds.count("edit_refused") == 1
    e = next(e for e in events if e["kind"] == "plan_edited")["data"]
    assert e["from_digest"] == first["digest"] and e["to_digest"] == plan["digest"] and e["source"] == "drag"
    assert not errors, errors


def test_a_plan_the_moved_flap_made_stale_is_withdrawn_on_the_page_and_its_ack_refused(server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = open_browser(p)
        pg = browser.new_page(viewport={"width": 1600, "height": 900}, bypass_csp=True)
        sign_in(pg, server)
        pg.wait_for_function(f"[...document.querySelectorAll('#scene option')].some(o => o.value === '{SCENE}')")
        pg.select_option("#scene", SCENE)
        pg.fill("#seed", str(SEED))
        pg.click("#start")
        pg.wait_for_timeout(300)
        if pg.is_visible("#ask"):                                      # a session left running: end it
            pg.click("#ask-yes")
        pg.wait_for_function("S.state && S.state.snapshot && S.state.snapshot.plan", timeout=180_000)
        wait_banner(pg, "acknowledge", 180_000)
        pg.wait_for_function("S.control.you")
        st = status(server)
        sid, first = st["session"]["id"], st["snapshot"]["plan"]["digest"]
        tool0 = st["snapshot"]["tool"]["T_cam_tool_estimate"]
        # the page holds control: the script's own request is refused (the control lease) — give it back first
        pg.evaluate("send({type: 'release_control'})")
        pg.wait_for_function("!S.control.you")
        code, body = post(server, f"/api/v1/sessions/{sid}/sim/disturb", {"offset_mm": [3.0, 0.0], "source": "test"})
        assert code == 200, body
        pg.wait_for_function("S.state.snapshot.withdrawn !== null && S.state.snapshot.withdrawn !== undefined",
                             timeout=60_000)
        shown = pg.inner_text("body")
        assert "the flap moved" in shown, "the page does not say why the plan was withdrawn"
        code, body = post(server, f"/api/v1/sessions/{sid}/acknowledge", {"step_id": "approach", "digest": first})
        assert code == 409 and "withdrawn" in body["detail"]
        pg.evaluate("send({type: 'take_control'})")                  # the page takes control back
        pg.wait_for_function("S.control.you")
        wait_banner(pg, "acknowledge", 180_000)                        # a fresh plan
        st = status(server)
        assert st["snapshot"]["plan"]["digest"] != first
        assert st["snapshot"]["tool"]["T_cam_tool_estimate"] == tool0, "the tool moved while the plan was stale"
        pg.keyboard.press("Escape")
        browser.close()
