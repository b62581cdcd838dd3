"""Whole thread grasps on the simulated dVRK (pybullet DIRECT): the real gesture (thread U-Net on the
rendered frames, trace, 3D, grasp pose through the estimated hand-eye, Alg. 2's trials with SIMI)
on the real Supervisor with a scripted surgeon, checked against the simulator's ground truth (the
grasp constraint, the thread's bodies); and SIMI with the real tool in the patch."""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry.se3 import inv_T, transform_points
from core.tasks.scripted import ScriptedSurgeon, run_session
from core.tasks.supervisor import Supervisor, SupervisorConfig
from core.tasks.thread_grasp import ThreadGraspGesture

pytestmark = pytest.mark.slow

CONFIG = SupervisorConfig(live_frame_period=None)
SCENE, SEED = "thread-110-curved", 3


@pytest.fixture(scope="module")
def gesture():
    return ThreadGraspGesture()


@pytest.fixture(scope="module")
def grasp_session(gesture):
    """One whole grasp, the pedal let go for 0.3 s during the pull-up."""
    sup = Supervisor.for_scene(gesture, SCENE, SEED, config=CONFIG)
    world = sup.rig
    tip = world.camera_true.project(world.thread_points_cam()[:1])[0]
    events: list = []
    sup.add_listener(events.append)
    lift: dict = {"rest_z": [float(T[2, 3]) for T in world.thread.link_poses()]}
    surgeon = ScriptedSurgeon(click=lambda snap: (float(tip[0]) + 5.0, float(tip[1]) - 4.0))

    def on_tick(s):
        snap = s.snapshot()
        pull = next((x for x in snap.steps if x["id"] == "pull-up"), None)
        if pull is not None and pull["state"] == "executing" and "t" not in lift:
            lift["t"] = snap.t
            lift["link"] = world.grasp.held_link
            surgeon.releases.append((snap.t + 0.4, snap.t + 0.7))

    snap = run_session(sup, surgeon, max_time=90.0, on_tick=on_tick)
    yield sup, snap, events, lift
    sup.close()


def test_the_thread_is_grasped_for_real_and_pulled_up_toward_the_deployment_target(grasp_session):
    sup, snap, events, lift = grasp_session
    world = sup.rig
    assert snap.outcome == "done", snap.message
    assert world.grasp.holding and world.grasp.held_link == lift["link"]      # the constraint holds it, still
    m = snap.metrics
    assert m["grasped"] and m["held_at_confirmation"] and m["held_at_end"]
    # lifted: the held link is well above where it rested on the tissue
    z1 = float(world.thread.link_poses()[lift["link"]][2, 3])
    assert z1 - lift["rest_z"][lift["link"]] > 0.01
    # the jaws' middle reached the deployment target of eq. 21 (as the robot measures it)
    plan = sup.plan
    T = np.asarray(world.psm.measured_cp())
    held = T[:3, 3] + 0.5 * plan.grasp.l_jaw * T[:3, 2]
    assert np.linalg.norm(held - plan.deploy_r[m["pull_up_target"] - 1]) < 0.002
    halts = [e for e in events if e.kind == "halt" and e.step_id == "pull-up"]
    assert halts, "the release during the pull-up did not halt it"
    kinds = [e.kind for e in events]
    assert kinds.count("plan") == 1 and "plan_withdrawn" not in kinds   # rechecked before the approach, kept


def test_every_trial_simi_and_e3_are_events_and_simi_agrees_with_the_truth(grasp_session):
    sup, snap, events, _ = grasp_session
    trials = [e.data for e in events if e.kind == "trial"]
    assert trials and len(trials) == snap.metrics["trials"]
    for t in trials:
        assert {"index", "depth_mm", "lateral_mm", "simi", "grasped", "truth"} <= set(t)
        assert t["truth"]["ground_truth"] is True
        assert t["grasped"] == t["truth"]["held"], t            # the vision test and the constraint agree
    assert trials[-1]["grasped"] and trials[-1]["simi"] <= 0.8
    assert all(not t["grasped"] and (t["simi"] > 0.8 or t["undetermined"]) for t in trials[:-1])
    det = next(e for e in events if e.kind == "detection" and e.data["found"])
    e3 = det.data["truth"]["e3_mm"]                            # at planning, the thread at rest
    assert 1.0 < e3 < 20.0 and snap.metrics["e3_mm"] == e3 and all(t["truth"]["e3_mm"] == e3 for t in trials)
    assert det.data["timings_ms"]["detect_plan"] > 0 and "left" in det.images


def test_the_real_tool_over_the_simi_patch_is_not_a_grasp(gesture):
    """The tool held just above the thread between its tip and the grasp point, hiding part of it:
    SIMI leaves the hidden pixels out and stays above the threshold; the same pixels judged without
    that (the thread 'gone' where the tool hides it) would have read as a grasp."""
    from core.perception.thread_pipeline import simi_observe
    from core.sim.render import StereoRenderer
    from core.tasks.thread_grasp import make_plan

    sup = Supervisor.for_scene(gesture, SCENE, SEED, config=CONFIG)
    world = sup.rig
    renderer = StereoRenderer(world.spec, visuals=world.visuals())
    try:
        frame = renderer.render(world.snapshot())
        tip = world.camera_true.project(world.thread_points_cam()[:1])[0]
        psm = world.psm
        T_r_c = inv_T(np.asarray(psm.T_cam_base_estimate))
        det = gesture.perception.detect(frame, (tip[0] + 5.0, tip[1] - 4.0), T_r_c)
        plan = make_plan(det, tip, frame.camera, grasp=gesture.grasp, trial_order=gesture.trial_order,
                         execution=gesture.execution, kin=psm.kin)
        ref = gesture.perception.simi_reference(frame, det)
        # the jaws' middle 6 mm above the thread's true point 12 mm from the tip, closed, not holding it
        P = world.thread_points_cam()
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
        mid = np.array([np.interp(0.012, s, P[:, k]) for k in range(3)])
        T = plan.tip(plan.T_r_e)
        eY = T[:3, 2]
        target = transform_points(inv_T(world.T_cam_psm_base_true()), mid[None])[0] - (0.006 + 0.00475) * eY
        T[:3, 3] = target
        psm.jaw.close()
        for _ in range(600):
            psm.servo_cp(T)
            world.step()
        assert not world.grasp.holding
        after = renderer.render(world.snapshot())
        check = gesture.perception.simi_observe(ref, after)
        assert check.occluded > 0.1, "the tool does not hide the patch: the test does not test"
        assert check.simi > 0.8                                # not a grasp (undetermined reads 1.0)
        naive = simi_observe(ref, after, gesture.perception.box_segmenter, change=1e9)   # nothing left out
        assert naive.occluded == 0.0 and naive.simi <= 0.8
    finally:
        renderer.close()
        sup.close()


@pytest.mark.parametrize("lateral", [0.0, 0.003])
def test_jaws_closed_beside_the_thread_read_not_grasped_and_on_it_grasped(gesture, lateral):
    """ACTIONs 1–3 with the jaws placed from the truth on the thread's point 25 mm from the tip, or
    3 mm beside it across the jaws; then eq. 20 as the gesture runs it — the fresh render against
    the reference of the planning frame, the instrument's silhouette from the robot's measured
    joints through its estimated hand-eye (``tool_in_view``). Beside: the constraint holds
    nothing and SIMI reads not grasped; on it: held, and SIMI reads grasped."""
    from core.planning.thread_grasp import grasp_pose, grasped
    from core.sim.render import StereoRenderer
    from core.sim.thread_scenes import T_tip_from_e
    from core.tasks.thread_grasp import tool_in_view

    sup = Supervisor.for_scene(gesture, SCENE, SEED, config=CONFIG)
    world = sup.rig
    renderer = StereoRenderer(world.spec, visuals=world.visuals())
    try:
        frame = renderer.render(world.snapshot())
        tip = world.camera_true.project(world.thread_points_cam()[:1])[0]
        psm = world.psm
        det = gesture.perception.detect(frame, (tip[0] + 5.0, tip[1] - 4.0), inv_T(np.asarray(psm.T_cam_base_estimate)))
        ref = gesture.perception.simi_reference(frame, det)
        g = grasp_pose(world.thread_points_cam(), T_r_c=inv_T(world.T_cam_psm_base_true()))   # the truth: test set-up only
        T_e = g.T_r_e.copy()
        r1, r2 = T_e[:3, 0].copy(), T_e[:3, 1].copy()
        T_e[:3, 3] += lateral * r1
        T = T_tip_from_e(T_e)
        psm.jaw.open(np.radians(30))
        psm.move_cp(_moved(T, -0.015 * r2), speed=0.04).wait(5.0)
        psm.move_cp(T, speed=0.02).wait(5.0)
        psm.jaw.close().wait(1.0)                                          # ACTION 1
        psm.move_cp(_moved(T, -0.02 * r2), speed=0.02).wait(5.0)            # ACTION 2: pull up 20 mm
        psm.move_cp(_moved(T, -0.02 * r2 - 0.03 * r1), speed=0.02).wait(5.0)   # ACTION 3: 30 mm across
        after = renderer.render(world.snapshot())
        q = np.asarray(psm.measured_js().position)
        jaw = float(np.asarray(psm.jaw.measured_jp()).reshape(-1)[0])
        tool = tool_in_view(after.camera, psm.T_cam_base_estimate, q, jaw)
        check = gesture.perception.simi_observe(ref, after, tool=tool)
        assert world.grasp.holding == (lateral == 0.0)
        assert grasped(check.simi) and not check.undetermined if lateral == 0.0 else not grasped(check.simi)
    finally:
        renderer.close()
        sup.close()


def _moved(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    out = np.array(T, dtype=float)
    out[:3, 3] += d
    return out
