"""Session lifecycle through HTTP and every bad input of issue 2 (API part)."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from server import gc_hold
from server.app import create_app
from server.store import StoreError
from tests.api.conftest import fake_settings, wait_for
from tests.api.console_fake import SCENES
from tests.fakes import CAMERA

BODY = {"task": "reach", "scene": "reach-a", "seed": 7}


def live(client):
    return client.get("/api/v1/live/status").json()


def awaiting(client, step_id):
    snap = live(client)["snapshot"] or {}
    return next((s for s in snap.get("steps", []) if s["id"] == step_id and s["state"] == "awaiting_ack"), None)


def test_healthz_and_scenes(client):
    h = client.get("/healthz").json()
    assert h["status"] == "ok" and h["database"] == "sqlite" and h["journal_mode"] == "wal"
    scenes = client.get("/api/v1/scenes").json()
    assert scenes["count"] == 3 and {s["name"] for s in scenes["data"]} == set(SCENES)
    assert all(s["task"] == "reach" for s in scenes["data"])
    paths = client.get("/openapi.json").json()["paths"]
    for p in ("/api/v1/sessions", "/api/v1/sessions/{session_id}/acknowledge", "/api/v1/sessions/{session_id}/events"):
        assert p in paths
    assert "/openapi.json" in client.get("/docs").text


def test_console_page_loads_nothing_from_outside(client):
    """No CDN at run time: the page, its script and style, and the API docs name no other origin."""
    import re

    for url in ("/", "/static/app.js", "/static/style.css", "/docs"):
        r = client.get(url)
        assert r.status_code == 200
        assert not re.findall(r"(?:src|href)\s*=\s*[\"']?(?:https?:)?//", r.text), url
        assert "cdn" not in r.text.lower(), url


def test_session_lifecycle_stored_and_reviewable(client):
    r = client.post("/api/v1/sessions", json=BODY)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    step = wait_for(lambda: awaiting(client, "approach"))
    ov = live(client)["overlay"]
    sup = client.app.state.console.live.supervisor
    assert ov["points"]["target"] == pytest.approx(list(sup.rig.target_uv), abs=0.5)
    prims = {p["id"]: p for p in ov["primitives"]}
    assert prims["bounds"]["uv"] == [[8, 6], [152, 6], [152, 114], [8, 114]] and prims["bounds"]["closed"]
    # a primitive given in 3D only is projected with the camera model: the push arrow, contact → final
    ends = CAMERA.project(np.array([sup.plan.T_cam_contact[:3, 3], sup.plan.T_cam_final[:3, 3]]))
    np.testing.assert_allclose(prims["push"]["uv"], ends, atol=0.01)  # xyz sent rounded to 1 µm
    assert ends[1, 0] - ends[0, 0] == pytest.approx(200 * 0.01 / 0.097, abs=1e-6)
    figs = {f["label"]: (f["value"], f["unit"]) for f in ov["figures"]}
    assert figs["target depth"] == (pytest.approx(100.0), "mm") and figs["push length"] == (pytest.approx(10.0), "mm")
    mask = client.get(prims["target_region"]["url"])
    assert mask.status_code == 200 and mask.content[:4] == b"\x89PNG"
    assert client.get("/api/v1/live/mask.png").content == mask.content
    assert client.get("/api/v1/live/mask.png?id=nope").status_code == 404
    ack = client.post(f"/api/v1/sessions/{sid}/acknowledge",
                      json={"step_id": "approach", "digest": step["digest"], "source": "button"})
    assert ack.status_code == 200, ack.text
    wait_for(lambda: awaiting(client, "retract"))
    client.post(f"/api/v1/sessions/{sid}/emergency-stop", json={"source": "test"})
    wait_for(lambda: client.get(f"/api/v1/sessions/{sid}").json()["status"] == "ended")
    client.app.state.console.store.flush()
    s = client.get(f"/api/v1/sessions/{sid}").json()
    assert (s["scene"], s["seed"], s["task"]) == ("reach-a", 7, "reach")
    assert s["outcome"] == "emergency_stop"
    states = {st["id"]: st["state"] for st in s["steps"]}
    assert states == {"approach": "done", "descend": "done", "retract": "aborted"}
    assert [a["source"] for a in s["acknowledgements"]] == ["button"]
    assert s["acknowledgements"][0]["latency_s"] >= 0
    assert s["versions"]["software"]["python"]
    assert s["metrics"]["control_period_ms"]["target_ms"] == pytest.approx(5.0)
    assert s["metrics"]["gc"]["collections"][2] == 0           # no full collection while it ran (server.gc_hold)
    wait_for(lambda: not gc_hold.held())                     # released as the session's thread ends
    assert gc.get_freeze_count() == 0
    kinds = [e["kind"] for e in client.get(f"/api/v1/sessions/{sid}/events").json()["data"]]
    assert kinds[0] == "session_started" and "plan" in kinds and "estop" in kinds and kinds[-1] == "session_ended"
    frames = client.get(f"/api/v1/sessions/{sid}/frames").json()
    names = {f["name"] for f in frames["data"]}
    assert {"target_mask", "left"} <= names
    png = client.get(next(f["url"] for f in frames["data"] if f["name"] == "target_mask"))
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    listing = client.get("/api/v1/sessions").json()
    assert listing["count"] == 1 and listing["data"][0]["id"] == sid


def test_events_are_append_only(client, tmp_path):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: awaiting(client, "approach"))
    store = client.app.state.console.store
    store.flush()
    before = client.get(f"/api/v1/sessions/{sid}/events").json()["data"]
    client.post(f"/api/v1/sessions/{sid}/abort", json={})
    wait_for(lambda: client.get(f"/api/v1/sessions/{sid}").json()["status"] == "ended")
    store.flush()
    after = client.get(f"/api/v1/sessions/{sid}/events").json()["data"]
    assert after[: len(before)] == before and len(after) > len(before)
    assert [e["seq"] for e in after] == list(range(1, len(after) + 1))


def test_unknown_scene_404_names_known(client):
    r = client.post("/api/v1/sessions", json={**BODY, "scene": "reach-z"})
    assert r.status_code == 404
    for name in SCENES:
        assert name in r.json()["detail"]
    assert client.get("/api/v1/sessions").json()["count"] == 0


@pytest.mark.parametrize("body", [{"task": "reach", "scene": "reach-a"},
                                  {**BODY, "seed": "seven"}, {**BODY, "seed": -1},
                                  {**BODY, "extra": 1}, {**BODY, "task": "juggling"}])
def test_malformed_body_422(client, body):
    assert client.post("/api/v1/sessions", json=body).status_code == 422
    assert client.post("/api/v1/sessions", content=b"{not json", headers={"content-type": "application/json"}).status_code == 422


def test_unknown_session_404(client):
    for path in ("", "/events", "/frames", "/recording"):
        r = client.get(f"/api/v1/sessions/nope{path}")
        assert r.status_code == 404 and "nope" in r.json()["detail"]
    r = client.post("/api/v1/sessions/nope/acknowledge", json={"step_id": "approach", "digest": "x"})
    assert r.status_code == 404
    assert client.post("/api/v1/sessions/nope/emergency-stop", json={}).status_code == 404


def test_ack_wrong_step_or_old_digest_409_nothing_moves(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    step = wait_for(lambda: awaiting(client, "approach"))
    url = f"/api/v1/sessions/{sid}/acknowledge"
    r = client.post(url, json={"step_id": "retract", "digest": step["digest"]})
    assert r.status_code == 409 and "retract" in r.json()["detail"] and "not awaiting" in r.json()["detail"]
    r = client.post(url, json={"step_id": "approach", "digest": "0ld0ld"})
    assert r.status_code == 409 and "digest" in r.json()["detail"]
    r = client.post(url, json={"step_id": "approach"})
    assert r.status_code == 422
    snap = live(client)["snapshot"]
    assert {s["id"]: s["state"] for s in snap["steps"]} == {"approach": "awaiting_ack", "descend": "planned",
                                                              "retract": "planned"}
    assert [row[3] for row in snap["tool"]["T_cam_tool_estimate"][:3]] == [0.0, 0.0, 0.06]  # where it started


def test_second_session_refused_while_executing(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    step = wait_for(lambda: awaiting(client, "approach"))
    client.post(f"/api/v1/sessions/{sid}/acknowledge", json={"step_id": "approach", "digest": step["digest"]})
    console = client.app.state.console
    wait_for(lambda: awaiting(client, "retract"))
    console.live.supervisor.pedal(True, "test")  # a fresh press: retract executes (held or halted)
    wait_for(lambda: {s["id"]: s["state"] for s in live(client)["snapshot"]["steps"]}["retract"] == "executing")
    r = client.post("/api/v1/sessions", json={**BODY, "scene": "reach-b"})
    assert r.status_code == 409 and "executing" in r.json()["detail"]
    assert console.live.session_id == sid


def test_unusable_database_path_names_path(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(StoreError, match=str(blocker / "data")):
        create_app(fake_settings(tmp_path).__class__(**{**fake_settings(tmp_path).__dict__, "data_dir": blocker / "data"}))
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "assent.db").mkdir()
    with pytest.raises(StoreError, match="is a directory"):
        create_app(fake_settings(tmp_path).__class__(**{**fake_settings(tmp_path).__dict__, "data_dir": tmp_path / "d"}))
    with pytest.raises(StoreError, match="does not exist"):
        create_app(fake_settings(tmp_path).__class__(**{**fake_settings(tmp_path).__dict__,
                                                         "database_url": f"sqlite:///{tmp_path}/no/such/x.db"}))
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"this is not a database" * 100)
    with pytest.raises(StoreError, match="bad.db"):
        create_app(fake_settings(tmp_path).__class__(**{**fake_settings(tmp_path).__dict__,
                                                         "database_url": f"sqlite:///{bad}"}))


def test_store_refuses_to_rewrite_events(tmp_path):
    from sqlalchemy import text

    from server.store import SessionStore

    store = SessionStore(tmp_path)
    sid = store.create_session(task="retraction", scene="flap-left", seed=1, versions={})
    store.submit_event(sid, kind="plan", t=0.0, data={"digest": "abc"})
    store.flush()
    for sql in ("UPDATE events SET kind = 'x'", "DELETE FROM events"):
        with pytest.raises(Exception, match="append-only"):
            with store.engine.begin() as c:
                c.execute(text(sql))
    assert [e["kind"] for e in store.events(sid)] == ["plan"]
    store.close()


def test_serve_refuses_unusable_data_dir(tmp_path, capsys):
    from server.cli import main

    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    assert main(["serve", "--port", "1", "--data-dir", str(blocker / "data")]) == 2
    err = capsys.readouterr().err
    assert str(blocker / "data") in err and "unusable" in err


def test_new_session_supersedes_one_that_only_awaits_ack(client):
    first = client.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: awaiting(client, "approach"))
    r = client.post("/api/v1/sessions", json={**BODY, "scene": "reach-c"})
    assert r.status_code == 201
    client.app.state.console.store.flush()
    old = client.get(f"/api/v1/sessions/{first}").json()
    assert old["status"] == "ended" and old["outcome"] == "superseded" and not old["live"]
    assert client.app.state.console.live.session_id == r.json()["id"]
    # commands for the old session are refused, not applied to the new one
    r = client.post(f"/api/v1/sessions/{first}/acknowledge", json={"step_id": "approach", "digest": "x"})
    assert r.status_code == 409 and "not running" in r.json()["detail"]
