"""Gesture-generic parts of the API, on the real Supervisor with the fake gesture: each scene names
its task and a session of another task is refused; the click input over REST and the websocket
(plan, refusal with the reason, 409 when no click is awaited, bounded bodies); no absolute path in
what the server returns."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from tests.api.conftest import OPERATOR, fake_settings, wait_for
from tests.api.console_fake import SCENES, make_fake_gesture

BODY = {"task": "reach", "scene": "reach-a", "seed": 5}


@pytest.fixture
def clicking(tmp_path):
    """The fake gesture asks for a click near its target first; one more scene of another task."""
    settings = fake_settings(tmp_path, make_gesture=lambda task, **c: make_fake_gesture(task, click=True, **c),
                             list_scenes=lambda: [*SCENES, "other-kind"])
    with TestClient(create_app(settings), headers=OPERATOR) as c:
        yield c


def snapshot(c) -> dict:
    return c.get("/api/v1/live/status").json()["snapshot"] or {}


def target(c):
    return [float(x) for x in c.app.state.console.live.supervisor.rig.target_uv]


def test_scenes_name_their_task_and_a_scene_of_another_task_is_refused_with_nothing_started(clicking):
    c = clicking
    tasks = {s["name"]: s["task"] for s in c.get("/api/v1/scenes").json()["data"]}
    assert tasks == {**{n: "reach" for n in SCENES}, "other-kind": "thread-grasp"}
    for body, names in (({**BODY, "scene": "other-kind"}, ("other-kind", "thread-grasp")),
                        ({**BODY, "task": "thread-grasp"}, ("reach-a", "reach"))):
        r = c.post("/api/v1/sessions", json=body)
        assert r.status_code == 422 and all(n in r.json()["detail"] for n in names), r.text
        assert "nothing was started" in r.json()["detail"]
    assert c.get("/api/v1/sessions").json()["count"] == 0 and c.app.state.console.live is None


def test_a_click_over_rest_is_answered_with_the_plan_or_the_reason(clicking):
    c = clicking
    sid = c.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: (snapshot(c).get("input") or {}).get("kind") == "click")
    url = f"/api/v1/sessions/{sid}/click"
    u, v = target(c)
    # malformed bodies: 422 from the schema, nothing reaches the gesture
    for bad in ({"uv": [u]}, {"uv": [u, v, 1]}, {"uv": [u, 2e4]}, {"uv": ["a", v]}, {"uv": [u, v], "x": 1}, {}):
        assert c.post(url, json=bad).status_code == 422, bad
    assert c.post(url, content=b'{"uv": [NaN, 10]}', headers={"content-type": "application/json"}).status_code == 422
    r = c.post(url, json={"uv": [-3, 10]})
    assert r.status_code == 422 and "off the left image" in r.json()["detail"]
    far = [u + 40 if u < 100 else u - 40, v]
    r = c.post(url, json={"uv": far})
    assert r.status_code == 422 and "no target near the click" in r.json()["detail"]
    assert snapshot(c)["plan"] is None and snapshot(c)["input"]["error"] == r.json()["detail"]
    r = c.post(url, json={"uv": [u + 2, v - 1], "source": "test"})
    assert r.status_code == 200, r.text
    plan = r.json()["plan"]
    assert plan["click_px"] == pytest.approx([u + 2, v - 1]) and r.json()["digest"] == plan["digest"]
    wait_for(lambda: any(s["id"] == "approach" and s["state"] == "awaiting_ack" for s in snapshot(c)["steps"]))
    assert snapshot(c)["steps"][0]["digest"] == plan["digest"]
    r = c.post(url, json={"uv": [u, v]})
    assert r.status_code == 409 and "no click is awaited" in r.json()["detail"]
    assert c.post("/api/v1/sessions/nope/click", json={"uv": [u, v]}).status_code == 404
    c.app.state.console.store.flush()
    kinds = [e["kind"] for e in c.get(f"/api/v1/sessions/{sid}/events").json()["data"]]
    # the off-image click is refused at once (input_refused only); the far one after the gesture looked
    assert kinds.count("input") == 2 and kinds.count("input_refused") == 2 and "plan" in kinds


def recv_until(ws, pred, limit=400):
    for _ in range(limit):
        m = ws.receive()
        if m.get("text") is not None and pred(msg := json.loads(m["text"])):
            return msg
    raise AssertionError("message not received")


def test_a_click_over_the_websocket_needs_control_and_its_answer_reaches_every_page(clicking):
    c = clicking
    sid = c.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: (snapshot(c).get("input") or {}).get("kind") == "click")
    u, v = target(c)
    with c.websocket_connect("/api/v1/live") as a, c.websocket_connect("/api/v1/live") as b:
        recv_until(b, lambda m: m["type"] == "welcome")
        b.send_text(json.dumps({"type": "input", "kind": "click", "uv": [u, v], "session_id": sid}))
        assert "take control" in recv_until(b, lambda m: m["type"] == "refused")["reason"]
        a.send_text(json.dumps({"type": "take_control"}))
        recv_until(a, lambda m: m["type"] == "control" and m.get("you"))
        for bad, why in (({"uv": [u, float("1e9")]}, "uv.1: Input should be less than or equal to 10000"),
                         ({"uv": "x"}, "malformed 'input' message: uv"),
                         ({"kind": "wave", "uv": [u, v]}, "malformed 'input' message: kind"),
                         ({"kind": "choice", "uv": [u, v]}, "a choice input needs a value"),
                         ({"kind": "choice", "value": "deep"}, "no choice is awaited"),
                         ({"session_id": "old"}, "is running; nothing was changed")):
            a.send_text(json.dumps({"type": "input", "kind": "click", "uv": [u, v], "session_id": sid, **bad}))
            assert why in recv_until(a, lambda m: m["type"] == "refused")["reason"], bad
        a.send_text(json.dumps({"type": "input", "kind": "click", "uv": [u + 40 if u < 100 else u - 40, v],
                                "session_id": sid, "source": "image"}))
        r = recv_until(b, lambda m: m["type"] == "input_result")
        assert r["result"] == "refused" and "no target near" in r["reason"] and r["source"].startswith("image@")
        a.send_text(json.dumps({"type": "input", "kind": "click", "uv": [u, v], "session_id": sid}))
        r = recv_until(a, lambda m: m["type"] == "input_result" and m["result"] == "plan")
        assert r["digest"]
        st = recv_until(a, lambda m: m["type"] == "state" and (m["snapshot"] or {}).get("plan"))
        assert st["snapshot"]["plan"]["digest"] == r["digest"]
        assert st["overlay"]["points"]["click"] == pytest.approx([u, v], abs=1e-3)
        a.send_text(json.dumps({"type": "input", "kind": "click", "uv": [u, v], "session_id": sid}))
        assert "no click is awaited" in recv_until(a, lambda m: m["type"] == "refused")["reason"]


def test_no_absolute_path_in_what_the_server_returns(clicking, tmp_path):
    c = clicking
    sid = c.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: snapshot(c).get("input"))
    c.post(f"/api/v1/sessions/{sid}/abort", json={})
    wait_for(lambda: c.get(f"/api/v1/sessions/{sid}").json()["status"] == "ended")
    c.app.state.console.store.flush()
    s = c.get(f"/api/v1/sessions/{sid}").json()
    assert s["versions"]["models"] == {"reach_detector": {"path": "tests/fakes.py", "sha256": None}}
    texts = [c.get(u).text for u in (f"/api/v1/sessions/{sid}", f"/api/v1/sessions/{sid}/events",
                                     "/api/v1/live/status", "/api/v1/scenes", f"/api/v1/sessions/{sid}/frames")]
    for t in texts:
        assert str(tmp_path) not in t and "/work/" not in t and "/home/" not in t


def test_a_plan_edit_over_rest_answers_the_edited_plan_or_the_reason_and_the_old_ack_is_refused(client):
    c = client
    sid = c.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: any(s["id"] == "approach" and s["state"] == "awaiting_ack" for s in snapshot(c).get("steps", [])))
    old = snapshot(c)["plan"]
    url = f"/api/v1/sessions/{sid}/plan/edit"
    u, v = old["target_px"]
    # malformed bodies: 422 from the schema; an edit the gesture does not know: 422 with its reason
    for bad in ({"edit": {"target_px": [u, v]}}, {"digest": old["digest"]}, {"digest": old["digest"], "edit": "x"},
                {"digest": old["digest"], "edit": {"Target": [u]}}, {"digest": old["digest"], "edit": {}, "x": 1}):
        assert c.post(url, json=bad).status_code == 422, bad
    r = c.post(url, json={"digest": old["digest"], "edit": {"GP_px": [u, v]}})
    assert r.status_code == 422 and "target_px" in r.json()["detail"]
    r = c.post(url, json={"digest": old["digest"], "edit": {"target_px": [u + 40, v]}})
    assert r.status_code == 422 and "from the target seen" in r.json()["detail"]
    r = c.post(url, json={"digest": "0123456789abcdef", "edit": {"target_px": [u + 2, v]}})
    assert r.status_code == 409 and "not the plan shown" in r.json()["detail"]
    assert snapshot(c)["plan"]["digest"] == old["digest"]                     # nothing changed
    r = c.post(url, json={"digest": old["digest"], "edit": {"target_px": [u + 3, v - 2]}, "source": "test"})
    assert r.status_code == 200, r.text
    new = r.json()["plan"]
    assert new["digest"] != old["digest"] and new["target_px"] == pytest.approx([u + 3, v - 2])
    wait_for(lambda: snapshot(c)["steps"][0]["digest"] == new["digest"])
    r = c.post(f"/api/v1/sessions/{sid}/acknowledge", json={"step_id": "approach", "digest": old["digest"]})
    assert r.status_code == 409 and "withdrawn" in r.json()["detail"]
    r = c.post(url, json={"digest": old["digest"], "edit": {"target_px": [u, v]}})
    assert r.status_code == 409 and "withdrawn" in r.json()["detail"]
    assert c.post(f"/api/v1/sessions/{sid}/acknowledge",
                  json={"step_id": "approach", "digest": new["digest"]}).status_code == 200
    c.app.state.console.store.flush()
    events = c.get(f"/api/v1/sessions/{sid}/events").json()["data"]
    assert [e["data"]["digest"] for e in events if e["kind"] == "plan"] == [old["digest"], new["digest"]]
    edited = [e["data"] for e in events if e["kind"] == "plan_edited"]
    assert edited == [{"from_digest": old["digest"], "to_digest": new["digest"], "edit": {"target_px": [u + 3, v - 2]},
                       "source": "test"}]


def test_the_simulators_disturbance_is_off_unless_enabled_and_moves_the_scene_not_the_robot(tmp_path):
    for enabled in (False, True):
        with TestClient(create_app(fake_settings(tmp_path / str(enabled), sim_controls=enabled)), headers=OPERATOR) as c:
            sid = c.post("/api/v1/sessions", json=BODY).json()["id"]
            wait_for(lambda: any(s["state"] == "awaiting_ack" for s in snapshot(c).get("steps", [])))
            rig = c.app.state.console.live.supervisor.rig
            before, p0 = rig.target_uv.copy(), rig.arm.p.copy()
            r = c.post(f"/api/v1/sessions/{sid}/sim/disturb", json={"offset_mm": [2.0, -1.0]})
            if not enabled:
                assert r.status_code == 404 and "--sim-controls" in r.json()["detail"]
                assert (rig.target_uv == before).all()
                continue
            assert r.status_code == 200, r.text
            assert (rig.target_uv != before).any() and (rig.arm.p == p0).all()
            for bad in ({"offset_mm": [30.0, 0.0]}, {"offset_mm": [1.0]}, {"offset_mm": [1.0, 2.0], "x": 1}):
                assert c.post(f"/api/v1/sessions/{sid}/sim/disturb", json=bad).status_code == 422, bad
