"""The 3D view (a real viser server on a loopback port) with the real Supervisor on the fake rig:
a plan's 3D primitives become nodes under /plan, placed at the camera's pose in the world and
created once per plan; a click in the 3D view becomes the gesture's click input at the pixel its
ray meets (measured disparity of the frame), answered with the plan."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import pytest

from server.live import LiveSession
from server.store import SessionStore
from server.view3d import View3D, click_pixel, plan_nodes
from tests.api.conftest import wait_for
from tests.api.console_fake import fake_factory
from tests.fakes import CAMERA, SURFACE_Z, ReachGesture


def test_plan_nodes_keep_3d_primitives_in_the_camera_frame_and_leave_pixel_only_ones_out():
    view = {"primitives": [
        {"type": "point", "id": "a b", "label": "A", "color": [1, 2, 3], "uv": [5, 5], "xyz_cam": [0.0, 0.01, 0.1]},
        {"type": "point", "id": "click", "label": "click", "color": [1, 2, 3], "uv": [5, 5], "xyz_cam": None},
        {"type": "polyline", "id": "loop", "label": "", "color": [9, 9, 9], "uv": None, "closed": True,
         "xyz_cam": [[0, 0, 0.1], [0.01, 0, 0.1], [0, 0.01, 0.1]]},
        {"type": "polyline", "id": "bounds", "label": "", "color": [9, 9, 9], "uv": [[0, 0], [1, 1]], "xyz_cam": None},
        {"type": "arrow", "id": "dir", "label": "", "color": [9, 9, 9], "xyz_cam": [[0, 0, 0.1], [0, 0, 0.09]]},
        {"type": "frame", "id": "grasp", "label": "grasp", "color": [9, 9, 9], "T_cam": np.eye(4).tolist(),
         "size_m": 0.004},
        {"type": "mask", "id": "m", "label": "m", "color": [1, 1, 1, 1], "shape": [2, 2]}]}
    nodes = {n["id"]: n for n in plan_nodes(view)}
    assert set(nodes) == {"a_b", "loop", "dir", "grasp"}
    np.testing.assert_allclose(nodes["a_b"]["position"], [0.0, 0.01, 0.1])
    assert nodes["loop"]["points"].shape == (3, 2, 3)          # closed: three segments
    np.testing.assert_allclose(nodes["loop"]["points"][2], [[0, 0.01, 0.1], [0, 0, 0.1]], atol=1e-7)
    assert nodes["dir"]["points"].shape == (1, 2, 3) and nodes["grasp"]["size"] == 0.004


@dataclass
class Click:
    ray_origin: tuple
    ray_direction: tuple
    client_id: int = 7


@pytest.fixture
def viewed(tmp_path):
    store = SessionStore(tmp_path)
    view = View3D()
    sid = store.create_session(task="reach", scene="reach-a", seed=2, versions={})
    live = LiveSession(session_id=sid, task="reach", scene="reach-a", seed=2, gesture=ReachGesture(click=True),
                       factory=fake_factory, store=store, on_ready=view.attach, clock=time.monotonic)
    try:
        yield live, view
    finally:
        live.stop()
        view.close()
        store.close()


def test_a_click_in_the_3d_view_is_the_gestures_click_and_the_plan_nodes_sit_in_the_world(viewed):
    live, view = viewed
    sup = live.supervisor
    wait_for(lambda: sup.latest_frame() is not None and view._clicks_on)
    frame = sup.latest_frame()
    T_world_cam = np.asarray(frame.T_world_cam)
    # a viewer beside the camera, in front of the surface, clicks toward the target's surface point
    p_cam = CAMERA.backproject(sup.rig.target_uv[None], SURFACE_Z)[0]
    p_world = T_world_cam[:3, :3] @ p_cam + T_world_cam[:3, 3]
    eye = T_world_cam[:3, :3] @ np.array([0.05, -0.04, 0.02]) + T_world_cam[:3, 3]
    uv = click_pixel(frame, eye, p_world - eye)
    assert uv is not None and np.linalg.norm(uv - sup.rig.target_uv) < 1.5
    # from the measured disparity alone (no ground-truth depth), within a pixel or two as well
    measured = click_pixel(dataclasses.replace(frame, depth=None), eye, p_world - eye)
    assert measured is not None and np.linalg.norm(measured - sup.rig.target_uv) < 2.5
    messages = []
    live.notify = messages.append
    view._on_click(Click(tuple(eye), tuple(p_world - eye)))
    wait_for(lambda: messages)
    assert messages[0]["result"] == "plan" and messages[0]["source"] == "viser:7"
    assert sup.snapshot().plan["click_px"] == pytest.approx(list(uv), abs=1e-6)
    # the plan's nodes: once, under /plan, which sits at the camera's pose
    wait_for(lambda: view._plan_digest == sup.snapshot().plan["digest"] and view._plan_handles)
    wait_for(lambda: not view._clicks_on)                 # no click awaited any more
    names = {h.name for h in view._plan_handles}
    assert {"/plan/target", "/plan/push", "/plan/contact"} <= names and "/plan/click" not in names
    np.testing.assert_allclose(view._T_plan, T_world_cam)
    target = next(h for h in view._plan_handles if h.name == "/plan/target")
    np.testing.assert_allclose(target.position, sup.plan.p_target, atol=1e-6)
    first = list(view._plan_handles)
    time.sleep(0.2)
    assert view._plan_handles == first                    # not re-created while the plan stays


def test_the_recordings_time_zero_is_an_event_on_the_sessions_clock(viewed):
    """The review page maps its timeline onto the replay with ``replay_started``: attached before the
    first tick, so at or after session_started and before every later event of the session."""
    live, view = viewed
    store = live.store
    wait_for(lambda: view._clicks_on)  # the program runs: it asks for the click
    live.supervisor.submit_input("click", tuple(live.supervisor.rig.target_uv), "test")
    wait_for(lambda: any(e["kind"] == "plan" for e in store.events(live.session_id)))
    evs = store.events(live.session_id)
    kinds = [e["kind"] for e in evs]
    assert kinds.count("replay_started") == 1
    r = evs[kinds.index("replay_started")]
    started = evs[kinds.index("session_started")]["t"]
    assert started <= r["t"] < started + 5.0
    assert all(e["t"] >= r["t"] for e in evs if e["kind"] not in ("session_started", "replay_started"))
    assert len(evs) > 2


@dataclass(frozen=True)
class _State:
    link_poses: dict
    T_world_cam: np.ndarray


@dataclass(frozen=True)
class _Snap:
    plan: dict | None = None
    view: dict | None = None
    input: dict | None = None


class _Sup:
    """What the 3D view's updater reads of a Supervisor: the world state, the frame, the snapshot."""

    def __init__(self, state):
        self.state = state

    def world_state(self):
        return self.state

    def latest_frame(self):
        return None

    def snapshot(self):
        return _Snap()


def test_link_nodes_follow_the_world_state_and_unmoved_links_are_not_sent_again():
    from scipy.spatial.transform import Rotation

    from core.geometry.se3 import make_T, quat_wxyz_from_R

    view = View3D()
    try:
        scene = view.server.scene
        view._nodes = {k: scene.add_frame(f"/world/{k}", show_axes=False) for k in ("arm/l0", "arm/l1", "flap/l0")}
        view._plan_root = scene.add_frame("/plan", show_axes=False, visible=False)
        rot = Rotation.from_rotvec([[0.3, -0.2, 0.9], [1.2, 0.4, -0.1], [0.0, 2.5, 0.3]]).as_matrix()
        poses = {k: make_T(R, np.array([0.01 * i, -0.02, 0.1 + i])) for i, (k, R) in enumerate(zip(view._nodes, rot))}
        view._update(_Sup(_State(dict(poses), np.eye(4))))
        for k, T in poses.items():                 # the batched conversion: each node's own quaternion
            np.testing.assert_allclose(view._nodes[k].wxyz, quat_wxyz_from_R(T[:3, :3]), atol=1e-12)
            np.testing.assert_allclose(view._nodes[k].position, T[:3, 3], atol=1e-12)
        sent = dict(view._sent)
        moved = dict(poses, **{"arm/l1": make_T(rot[0], np.array([0.0, 0.05, 0.2]))})
        view._update(_Sup(_State(moved, np.eye(4))))
        np.testing.assert_allclose(view._nodes["arm/l1"].position, [0.0, 0.05, 0.2])
        np.testing.assert_allclose(view._nodes["arm/l1"].wxyz, quat_wxyz_from_R(rot[0]), atol=1e-12)
        assert view._sent["arm/l1"] is not sent["arm/l1"]
        assert all(view._sent[k] is sent[k] for k in ("arm/l0", "flap/l0"))  # not sent again
    finally:
        view.close()
