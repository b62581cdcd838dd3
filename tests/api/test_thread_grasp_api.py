"""The thread-grasp gesture through HTTP: the click on the cut tip answered with the plan (its
traced thread, grasp frame, trials and pull-up targets drawn on the live image), a click far from
the thread or off the image refused with the reason (422), a click while none is awaited 409,
nothing moving meanwhile; a thread scene refused for another task. The fast tests run the real
app, Supervisor and gesture program on the fake thread rig and perception (tests/unit/_thread_fakes.py);
the slow one runs a real thread scene (pybullet world, renderer, thread U-Net)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from core.tasks.supervisor import Supervisor
from core.tasks.thread_grasp import DEFAULT_GRASP, ThreadGraspGesture
from server.app import create_app
from server.settings import Settings
from tests.api.conftest import OPERATOR, OPERATOR_TOKEN, REVIEWER_TOKEN, fake_settings, wait_for
from tests.unit._thread_fakes import CAMERA, FakeThreadPerception, FakeThreadRig

SCENE = "thread-fake"
BODY = {"task": "thread-grasp", "scene": SCENE, "seed": 2}


def _gesture(task: str, **config: Any) -> ThreadGraspGesture:
    if task != "thread-grasp":
        raise ValueError(f"unknown task {task!r}; known tasks: thread-grasp")
    return ThreadGraspGesture(perception=FakeThreadPerception(DEFAULT_GRASP), **config)


def _factory(*, gesture: Any, scene: str, seed: int, **kwargs: Any) -> Supervisor:
    return Supervisor(gesture=gesture, rig=FakeThreadRig(seed=seed, name=scene), **kwargs)


@pytest.fixture
def client(tmp_path):
    settings = fake_settings(tmp_path, supervisor_factory=_factory, make_gesture=_gesture,
                             list_scenes=lambda: [SCENE, "reach-a"],
                             scene_task=lambda name: "thread-grasp" if name == SCENE else "reach",
                             tasks=("thread-grasp", "reach"))
    with TestClient(create_app(settings), headers=OPERATOR) as c:
        yield c


def snapshot(c) -> dict:
    return c.get("/api/v1/live/status").json()["snapshot"] or {}


def tool(c) -> np.ndarray:
    return np.asarray(c.app.state.console.live.supervisor.rig.psm.T)[:3, 3].copy()


def tip(c) -> list[float]:
    rig = c.app.state.console.live.supervisor.rig
    return [float(x) for x in CAMERA.project(rig.rest[:1])[0]]


def test_a_click_on_the_tip_gives_the_plan_and_bad_clicks_are_refused_with_nothing_moved(client):
    c = client
    sid = c.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: (snapshot(c).get("input") or {}).get("kind") == "click")
    assert "cut tip" in snapshot(c)["input"]["prompt"]
    url = f"/api/v1/sessions/{sid}/click"
    p0 = tool(c)
    r = c.post(url, json={"uv": [170, 40]})
    assert r.status_code == 422 and "off the left image" in r.json()["detail"]
    u, v = tip(c)
    r = c.post(url, json={"uv": [u, v + 45]})
    assert r.status_code == 422 and "no thread near the click" in r.json()["detail"]
    assert snapshot(c)["plan"] is None and np.allclose(tool(c), p0)
    r = c.post(url, json={"uv": [u + 2, v - 1], "source": "test"})
    assert r.status_code == 200, r.text
    plan = r.json()["plan"]
    assert plan["click_px"] == pytest.approx([u + 2, v - 1]) and r.json()["digest"] == plan["digest"]
    assert len(plan["trials"]) == 30 and plan["display"]["grasp_from_tip_mm"] == pytest.approx(25.0)
    wait_for(lambda: any(s["id"] == "approach" and s["state"] == "awaiting_ack" for s in snapshot(c)["steps"]))
    st = c.get("/api/v1/live/status").json()
    for k in ("click", "tip", "grasp_point", "pre_grasp", "trial_1", "pull_up_1", "pull_up_2"):
        assert k in st["overlay"]["points"], k
    kinds = {p["type"] for p in st["overlay"]["primitives"]}
    assert {"polyline", "point", "frame"} <= kinds
    assert any(f["unit"] == "mm" for f in st["overlay"]["figures"])
    r = c.post(url, json={"uv": [u, v]})
    assert r.status_code == 409 and "no click is awaited" in r.json()["detail"]
    r = c.post(f"/api/v1/sessions/{sid}/acknowledge", json={"step_id": "approach", "digest": plan["digest"][::-1]})
    assert r.status_code == 409
    assert np.allclose(tool(c), p0)                        # nothing moved before the acknowledgement
    r = c.post(f"/api/v1/sessions/{sid}/acknowledge", json={"step_id": "approach", "digest": plan["digest"]})
    assert r.status_code == 200
    wait_for(lambda: any(s["id"] == "trial-1" and s["state"] in ("executing", "done") for s in snapshot(c)["steps"]))
    c.app.state.console.store.flush()
    kinds = [e["kind"] for e in c.get(f"/api/v1/sessions/{sid}/events").json()["data"]]
    assert kinds.count("input_refused") == 2 and "plan" in kinds and "detection" in kinds


def test_a_thread_session_is_refused_for_another_task_and_another_scene_for_thread_grasp(client):
    c = client
    for body in ({**BODY, "task": "reach"}, {**BODY, "scene": "reach-a"}):
        r = c.post("/api/v1/sessions", json=body)
        assert r.status_code == 422 and "nothing was started" in r.json()["detail"], r.text
    assert c.app.state.console.live is None


@pytest.mark.slow
def test_a_real_thread_scene_answers_the_click_with_a_plan_or_the_reason(tmp_path):
    app = create_app(Settings(data_dir=tmp_path / "data", viser=False, operator_token=OPERATOR_TOKEN,
                              reviewer_token=REVIEWER_TOKEN, allowed_hosts=("testserver",)))
    with TestClient(app, headers=OPERATOR) as c:
        r = c.post("/api/v1/sessions", json={"task": "retraction", "scene": "thread-110-curved", "seed": 3})
        assert r.status_code == 422 and "thread-grasp" in r.json()["detail"]
        r = c.post("/api/v1/sessions", json={"task": "thread-grasp", "scene": "flap-left", "seed": 3})
        assert r.status_code == 422 and "'retraction'" in r.json()["detail"], r.text
        assert c.app.state.console.live is None                                   # nothing was started
        sid = c.post("/api/v1/sessions", json={"task": "thread-grasp", "scene": "thread-110-curved",
                                               "seed": 3}).json()["id"]
        wait_for(lambda: (snapshot(c).get("input") or {}).get("kind") == "click", timeout=120)
        world = c.app.state.console.live.supervisor.rig
        u, v = (float(x) for x in world.camera_true.project(world.thread_points_cam()[:1])[0])
        url = f"/api/v1/sessions/{sid}/click"
        far = [u + 150 if u < 320 else u - 150, v + 100 if v < 240 else v - 100]
        r = c.post(url, json={"uv": far})
        assert r.status_code == 422 and r.json()["detail"], r.text
        r = c.post(url, json={"uv": [u + 4, v - 3]})
        assert r.status_code == 200, r.text
        plan = r.json()["plan"]
        assert c.app.state.console.live.supervisor.gesture.name == "thread-grasp"
        true_g = world.true_grasp_point()
        assert np.linalg.norm(np.asarray(plan["X_g_cam_m"]) - true_g) < 0.015     # E3's perception part
        r = c.post(url, json={"uv": [u, v]})
        assert r.status_code == 409
