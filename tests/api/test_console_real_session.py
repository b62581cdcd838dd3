"""A whole retraction session through the API against the real Supervisor (world, renderer,
shipped flap U-Net), in real time: plan, refused and accepted acknowledgements, the one-robot
rule, hold-to-run over the live websocket (moves only while held), emergency stop, and what the
store keeps."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import DEFAULT_MODEL, Settings
from tests.api.conftest import OPERATOR, OPERATOR_TOKEN, wait_for

pytestmark = pytest.mark.slow

BODY = {"task": "retraction", "scene": "flap-left", "seed": 7}


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    if not DEFAULT_MODEL.is_file():
        pytest.fail(f"the shipped flap model {DEFAULT_MODEL} is missing")
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("real") / "data", viser=False,
                              operator_token=OPERATOR_TOKEN, allowed_hosts=("testserver",)))
    with TestClient(app, headers=OPERATOR) as c:
        yield c


def steps(c):
    snap = c.get("/api/v1/live/status").json()["snapshot"] or {}
    return {s["id"]: s for s in snap.get("steps", [])}


def tool(c) -> np.ndarray:
    return np.asarray(c.app.state.console.live.supervisor.snapshot().tool["T_world_tool"])[:3, 3]


def test_real_session_through_the_api(real):
    c = real
    sid = c.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: steps(c).get("approach", {}).get("state") == "awaiting_ack", timeout=180)
    status = c.get("/api/v1/live/status").json()
    assert {"CT", "CB", "GP", "approach", "final"} <= set(status["overlay"]["points"])
    digest = steps(c)["approach"]["digest"]
    url = f"/api/v1/sessions/{sid}/acknowledge"

    p0 = tool(c)
    r = c.post(url, json={"step_id": "approach", "digest": digest[::-1]})
    assert r.status_code == 409 and "digest" in r.json()["detail"]
    r = c.post(url, json={"step_id": "retract", "digest": digest})
    assert r.status_code == 409 and "not awaiting" in r.json()["detail"]
    time.sleep(0.3)
    assert np.allclose(tool(c), p0, atol=1e-6) and steps(c)["approach"]["state"] == "awaiting_ack"

    assert c.post(url, json={"step_id": "approach", "digest": digest, "source": "api"}).status_code == 200
    r = c.post("/api/v1/sessions", json={**BODY, "scene": "flap-right"})
    assert r.status_code == 409  # the approach is executing on the one robot
    wait_for(lambda: steps(c)["retract"]["state"] == "awaiting_ack", timeout=120)

    with c.websocket_connect("/api/v1/live") as ws:
        ws.send_text(json.dumps({"type": "take_control"}))
        ws.send_text(json.dumps({"type": "heartbeat"}))
        ws.send_text(json.dumps({"type": "pedal", "pressed": True, "source": "pedal", "session_id": sid}))
        start = tool(c)
        # held (with heartbeats) until the tool has moved 2 mm — a fixed 2 s, on a loaded machine
        # where this loop ran slower, let the 30 mm retraction reach its end and the session finish
        end = time.monotonic() + 10.0
        while np.linalg.norm(tool(c) - start) < 2e-3 and time.monotonic() < end:
            ws.send_text(json.dumps({"type": "heartbeat"}))
            time.sleep(0.05)
        assert steps(c)["retract"]["state"] == "executing"
        held = tool(c)
        assert np.linalg.norm(held - start) > 5e-4, "the tool did not move while the pedal was held"
        ws.send_text(json.dumps({"type": "pedal", "pressed": False, "source": "pedal"}))
        wait_for(lambda: not c.app.state.console.live.supervisor.snapshot().pedal_held)
        time.sleep(0.2)
        stopped = tool(c)
        for _ in range(5):
            ws.send_text(json.dumps({"type": "heartbeat"}))
            time.sleep(0.1)
        assert np.linalg.norm(tool(c) - stopped) < 2e-4, "the tool kept moving after release"

    assert c.post(f"/api/v1/sessions/{sid}/emergency-stop", json={"source": "test"}).status_code == 200
    wait_for(lambda: c.get(f"/api/v1/sessions/{sid}").json()["status"] == "ended", timeout=60)
    c.app.state.console.store.flush()
    s = c.get(f"/api/v1/sessions/{sid}").json()
    assert s["outcome"] == "emergency_stop"
    assert {st["id"]: st["state"] for st in s["steps"]} == {"approach": "done", "retract": "aborted"}
    assert s["acknowledgements"][0]["source"] == "api" and s["acknowledgements"][0]["latency_s"] > 0
    assert len(s["refused_acknowledgements"]) == 2
    assert s["versions"]["model"]["sha256"] and len(s["versions"]["model"]["sha256"]) == 64
    assert 0.35 < s["metrics"]["visible_before_whole"] < 0.6 and "visible_after_whole" in s["metrics"]
    assert s["metrics"]["control_period_ms"]["target_ms"] <= 10
    kinds = {e["kind"] for e in c.get(f"/api/v1/sessions/{sid}/events").json()["data"]}
    assert {"session_started", "detection", "plan", "ack", "pedal", "trace", "estop", "session_ended"} <= kinds
    names = {f["name"] for f in c.get(f"/api/v1/sessions/{sid}/frames").json()["data"]}
    assert {"left", "flap_mask"} <= names
