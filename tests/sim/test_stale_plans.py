"""Stale plans on the simulated rigs (issue 14 part 4): the scene is disturbed between the plan and
its acknowledgement; the plan is withdrawn with the reason, its acknowledgement is refused, nothing
moves, and a fresh plan — of the scene as it is now — is proposed and runs. (That an undisturbed
scene keeps its plan, rechecked, is asserted by the whole-gesture tests of each gesture.)"""

from __future__ import annotations

import numpy as np
import pytest

from core.tasks.scripted import ScriptedSurgeon, run_session
from core.tasks.steps import AckRefused
from core.tasks.supervisor import Supervisor, SupervisorConfig, run_inline

pytestmark = pytest.mark.slow

CONFIG = SupervisorConfig(live_frame_period=None, recheck_period=0.5)


def joints(sup) -> dict:
    return {n: np.asarray(r.measured_jp(), float).copy() for n, r in sup.robots.items()}


def withdraw_then_run(sup, disturbance, surgeon):
    """Wait for the first plan, disturb the scene, see it withdrawn (robots unmoved, its ack
    refused), then let the surgeon run the fresh plan to the end."""
    events = []
    sup.add_listener(events.append)
    snap = run_inline(sup, lambda s: s.phase == "awaiting_ack", max_time=30.0)
    assert snap.current_step == "approach" and snap.phase == "awaiting_ack", snap.message
    old = snap.plan["digest"]
    q0 = joints(sup)
    sup.world.disturb(disturbance)
    snap = run_inline(sup, lambda s: s.withdrawn is not None or s.finished, max_time=3.0)
    assert snap.withdrawn is not None and snap.withdrawn["digest"] == old, snap.message
    with pytest.raises(AckRefused, match="withdrawn"):
        sup.acknowledge("approach", old, "test")
    for name, q in joints(sup).items():
        assert np.allclose(q, q0[name], atol=1e-6), f"{name} moved while the plan was withdrawn"  # m, rad
    end = run_session(sup, surgeon, max_time=90.0)
    return snap.withdrawn, end, events


def test_a_flap_slid_before_the_ack_withdraws_the_plan_and_the_fresh_plan_retracts():
    sup = Supervisor.for_scene("retraction", "flap-left", 7, config=CONFIG)
    try:
        first = None
        events = []
        sup.add_listener(events.append)
        snap = run_inline(sup, lambda s: s.phase == "awaiting_ack", max_time=30.0)
        first = snap.plan
        withdrawn, end, _ = withdraw_then_run(sup, (0.003, 0.0), ScriptedSurgeon(reaction=0.25))
        assert "the flap moved" in withdrawn["reason"]
        assert end.outcome == "done", end.message
        # the fresh plan is of the flap where it is now: its tip moved with the flap, in the image
        fresh = next(e.data["plan"] for e in reversed(events) if e.kind == "plan")
        assert fresh["digest"] != first["digest"]
        assert sum(e.kind == "plan_withdrawn" for e in events) == 1
        assert end.metrics["gain_whole_pp"] >= 20.0
    finally:
        sup.close()


def thread_plan_awaiting_ack():
    """A thread-grasp session on thread-110-curved seed 7 whose surgeon clicked the true tip: the plan
    awaits its acknowledgement."""
    sup = Supervisor.for_scene("thread-grasp", "thread-110-curved", 7, config=CONFIG)
    w = sup.world
    surgeon = ScriptedSurgeon(reaction=0.3, click=lambda _s: tuple(w.camera_true.project(w.thread_points_cam()[:1])[0]))
    for _ in range(int(30 / sup.control_period)):
        if sup.snapshot().phase == "awaiting_ack":
            break
        surgeon.act(sup)
        sup.tick()
    return sup, surgeon


def test_a_displaced_thread_withdraws_the_plan_and_the_surgeon_clicks_again():
    sup, surgeon = thread_plan_awaiting_ack()
    try:
        withdrawn, end, events = withdraw_then_run(sup, (0.004, 0.0), surgeon)
        assert "the thread moved" in withdrawn["reason"]
        assert len(surgeon.answers) == 2, "the surgeon was not asked for the tip again"
        prompts = [e.data for e in events if e.kind == "input"]
        assert len(prompts) == 1                                 # the second click (the first came before)
        assert end.outcome == "done" and end.metrics["grasped"], end.message
    finally:
        sup.close()


def edit(sup, value):
    fut = sup.edit_plan(sup.plan.digest, value, "surgeon")
    for _ in range(2000):
        if fut.done():
            break
        sup.heartbeat("test")
        sup.tick()
    return fut.result(timeout=0)


def test_a_retraction_plan_edited_on_the_flap_border_is_replanned_and_the_approach_goes_there():
    sup = Supervisor.for_scene("retraction", "flap-left", 7, config=CONFIG)
    try:
        run_inline(sup, lambda s: s.phase == "awaiting_ack", max_time=30.0)
        first = sup.plan
        kind, reason = edit(sup, {"GP_px": (first.GP + [40.0, 0.0]).tolist()})        # inside the flap
        assert kind == "refused" and "from the flap's border" in reason and sup.plan is first
        GP = first.GP + [-6.0, 30.0]                                   # near the border: placed on it
        kind, plan = edit(sup, {"GP_px": GP.tolist(), "direction_deg": 170.0})
        assert kind == "plan", plan
        edited = sup.plan
        assert edited.digest == plan["digest"] != first.digest
        assert 0 < np.linalg.norm(edited.GP - GP) <= 10.0 and np.allclose(edited.CT, first.CT)
        assert edited.flap_mask[int(edited.GP[1]), int(edited.GP[0])]                 # a flap pixel, on its border
        d = edited.final_px - edited.approach_px
        assert abs(np.degrees(np.arctan2(d[1], d[0])) - 170.0) < 1e-6
        sup.acknowledge("approach", edited.digest, "test")
        end = run_inline(sup, lambda s: s.steps[0]["state"] in ("done", "failed"), max_time=30.0)
        assert end.steps[0]["state"] == "done", end.message
        T = np.asarray(end.tool["T_cam_tool_estimate"])
        # above the edited contact point, as the robot measures it (z: the tool frame, a jaw length above)
        assert np.linalg.norm(T[:2, 3] - edited.T_cam_contact[:2, 3]) < 0.0005
        assert np.linalg.norm(T[:2, 3] - first.T_cam_contact[:2, 3]) > 0.003
    finally:
        sup.close()


def test_a_thread_grasp_plan_edited_to_20_mm_from_the_tip_grasps_there():
    sup, surgeon = thread_plan_awaiting_ack()
    try:
        first = sup.plan
        assert first.grasp.grasp_distance == pytest.approx(0.025)
        with pytest.raises(ValueError, match="10–40 mm"):                 # the edit's form: refused at once
            sup.edit_plan(first.digest, {"grasp_distance_mm": 60.0}, "surgeon")
        kind, plan = edit(sup, {"grasp_distance_mm": 20.0})
        assert kind == "plan", plan
        edited = sup.plan
        assert edited.digest != first.digest and edited.grasp.grasp_distance == pytest.approx(0.020)
        # the grasp point is 20 mm along the reconstructed thread, and 20 mm from the true tip (E3)
        assert np.linalg.norm(edited.X_g - first.X_g) > 0.003
        assert sup.world.grasp_point_error(edited.X_g, distance=0.020) < 0.003
        # dragged on the image back onto the first grasp point: 25 mm from the tip again
        uv = sup.rig.camera.project(first.X_g[None])[0]
        kind, plan = edit(sup, {"grasp_px": uv.tolist()})
        assert kind == "plan", plan
        assert sup.plan.grasp.grasp_distance == pytest.approx(0.025, abs=0.001)
        with pytest.raises(ValueError, match="px from the thread"):
            sup.edit_plan(sup.plan.digest, {"grasp_px": (uv + [0.0, 40.0]).tolist()}, "surgeon")
    finally:
        sup.close()
