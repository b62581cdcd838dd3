"""The live websocket: control is explicit, only the holder moves the tool, release and a lost
connection stop it, Escape (estop) works from any page."""

from __future__ import annotations

import json
import time

from tests.api.conftest import wait_for

BODY = {"task": "reach", "scene": "reach-a", "seed": 3}


def recv_until(ws, pred, limit=400):
    for _ in range(limit):
        m = ws.receive()
        if m.get("text") is None:
            continue
        msg = json.loads(m["text"])
        if pred(msg):
            return msg
    raise AssertionError("message not received")


def tool_x(sup) -> float:
    """The tool's x in the camera frame (m), as the console shows it."""
    return sup.snapshot().tool["T_cam_tool_estimate"][0][3]


def state_of(msg, step):
    return {s["id"]: s["state"] for s in (msg.get("snapshot") or {}).get("steps", [])}.get(step)


def test_watcher_cannot_move_controller_can_and_release_stops(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    sup = client.app.state.console.live.supervisor
    with client.websocket_connect("/api/v1/live") as a, client.websocket_connect("/api/v1/live") as b:
        wa = recv_until(a, lambda m: m["type"] == "welcome")
        recv_until(b, lambda m: m["type"] == "welcome")
        st = recv_until(a, lambda m: m["type"] == "state" and state_of(m, "approach") == "awaiting_ack")
        digest = next(s["digest"] for s in st["snapshot"]["steps"] if s["id"] == "approach")
        # a watcher's key press is refused and changes nothing
        b.send_text(json.dumps({"type": "pedal", "pressed": True, "step_id": "approach", "digest": digest,
                                "session_id": sid}))
        r = recv_until(b, lambda m: m["type"] == "refused")
        assert "take control" in r["reason"]
        assert state_of(recv_until(a, lambda m: m["type"] == "state"), "approach") == "awaiting_ack"
        # take control, press the key: acknowledges the approach
        a.send_text(json.dumps({"type": "take_control"}))
        recv_until(a, lambda m: m["type"] == "control" and m.get("you"))
        a.send_text(json.dumps({"type": "pedal", "pressed": True, "source": "key:Space",
                                "step_id": "approach", "digest": digest, "session_id": sid}))
        recv_until(a, lambda m: m["type"] == "ack" and m["accepted"])
        a.send_text(json.dumps({"type": "pedal", "pressed": False, "source": "key:Space"}))
        recv_until(a, lambda m: m["type"] == "state" and state_of(m, "retract") == "awaiting_ack")
        # hold: moves while held and heartbeats arrive
        a.send_text(json.dumps({"type": "heartbeat"}))
        a.send_text(json.dumps({"type": "pedal", "pressed": True, "source": "key:Space", "session_id": sid}))
        for _ in range(3):
            a.send_text(json.dumps({"type": "heartbeat"}))
            recv_until(a, lambda m: m["type"] == "state")
        x_contact = sup.plan.T_cam_contact[0, 3]
        assert tool_x(sup) > x_contact
        a.send_text(json.dumps({"type": "pedal", "pressed": False, "source": "key:Space"}))
        wait_for(lambda: not sup.snapshot().pedal_held)
        time.sleep(0.02)                     # the tool tracks its last setpoint within a period
        x = tool_x(sup)
        for _ in range(5):
            recv_until(a, lambda m: m["type"] == "state")
        assert tool_x(sup) == x  # stopped on release
        assert x < sup.plan.T_cam_final[0, 3]
        # the watcher can still stop everything
        b.send_text(json.dumps({"type": "estop", "source": "key:Escape"}))
        recv_until(b, lambda m: m["type"] == "estop")
        wait_for(lambda: client.get(f"/api/v1/sessions/{sid}").json()["status"] == "ended")
    client.app.state.console.store.flush()
    s = client.get(f"/api/v1/sessions/{sid}").json()
    assert s["outcome"] == "emergency_stop"
    assert s["acknowledgements"][0]["source"] == f"key:Space@{wa['client_id']}"


def test_lost_controller_connection_stops_the_tool(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    sup = client.app.state.console.live.supervisor
    with client.websocket_connect("/api/v1/live") as a:
        st = recv_until(a, lambda m: m["type"] == "state" and state_of(m, "approach") == "awaiting_ack")
        digest = next(s["digest"] for s in st["snapshot"]["steps"] if s["id"] == "approach")
        a.send_text(json.dumps({"type": "take_control"}))
        a.send_text(json.dumps({"type": "ack", "step_id": "approach", "digest": digest, "source": "button",
                                "session_id": sid}))
        recv_until(a, lambda m: m["type"] == "state" and state_of(m, "retract") == "awaiting_ack")
        a.send_text(json.dumps({"type": "heartbeat"}))
        a.send_text(json.dumps({"type": "pedal", "pressed": True, "session_id": sid}))
        for _ in range(5):
            a.send_text(json.dumps({"type": "heartbeat"}))
            recv_until(a, lambda m: m["type"] == "state")
        wait_for(lambda: sup.snapshot().pedal_held)
    wait_for(lambda: not sup.snapshot().pedal_held)  # websocket closed → connection_lost
    time.sleep(0.02)
    x = tool_x(sup)
    assert client.app.state.console.hub.controller is None
    time.sleep(0.1)
    assert tool_x(sup) == x


def test_malformed_ws_message_refused(client):
    with client.websocket_connect("/api/v1/live") as a:
        a.send_text("not json")
        assert "malformed" in recv_until(a, lambda m: m["type"] == "refused")["reason"]
        a.send_text(json.dumps({"type": "fly"}))
        assert "unknown message type" in recv_until(a, lambda m: m["type"] == "refused")["reason"]


def test_camera_frames_go_out_as_they_are_rendered_not_at_the_state_ticks(tmp_path):
    """A frame reaches the pages when the supervisor has rendered it (the hub's frame loop), not
    at the next state tick: with states every 4 s, frames still arrive at the render rate, each
    a JPEG of the live left image, none sent twice."""
    import cv2
    import numpy as np
    from fastapi.testclient import TestClient

    from server.app import create_app
    from tests.api.conftest import OPERATOR, fake_settings

    app = create_app(fake_settings(tmp_path))
    app.state.console.hub.rate_hz = 0.25
    with TestClient(app, headers=OPERATOR) as client:
        client.post("/api/v1/sessions", json=BODY).raise_for_status()
        sup = client.app.state.console.live.supervisor
        wait_for(lambda: sup.latest_frame() is not None)
        renders = lambda: sum(r.renders for r in sup.rig.renderers)  # noqa: E731
        with client.websocket_connect("/api/v1/live") as ws:
            r0, frames, states, end = renders(), [], 0, time.monotonic() + 2.0
            while time.monotonic() < end:
                m = ws.receive()
                if m.get("bytes") is not None:
                    frames.append(m["bytes"])
                elif json.loads(m["text"])["type"] == "state":
                    states += 1
            r1 = renders()
        assert states <= 2, states
        assert len(frames) >= 5, f"{len(frames)} frames in 2 s with a state every 4 s"
        shape = sup.latest_frame().left.shape
        for data in frames:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            assert img is not None and img.shape == shape
        assert len(frames) <= r1 - r0 + 1, (len(frames), r1 - r0)    # the welcome's frame, then only new ones
