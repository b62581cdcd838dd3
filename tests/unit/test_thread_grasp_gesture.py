"""The thread-grasp gesture (paper 002 Alg. 2) on the real Supervisor with a fake rig and a fake
perception (tests/unit/_thread_fakes.py): the click and its refusals, the plan and its digest, the
trial sequence, the retry after a miss, SIMI's decision, a tool in the SIMI patch, the all-fail
outcome, the executors, the hold-to-run pull-up."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.planning.thread_grasp import GraspConfig
from core.tasks.gesture import ExecContext, InputRefused
from core.tasks.scripted import ScriptedSurgeon, run_session
from core.tasks.steps import AckRefused
from core.tasks.supervisor import Supervisor, SupervisorConfig
from core.tasks.thread_grasp import DEFAULT_GRASP, ExecutionConfig, PullUpExecutor, ThreadGraspGesture, order_trials, tip_pose
from tests.unit._thread_fakes import CAMERA, SURFACE_Z, FakeThreadPerception, FakeThreadRig

CFG = SupervisorConfig(live_frame_period=None, heartbeat_timeout=None)
TIP_UV = CAMERA.project(np.array([[(16.0 - CAMERA.cx) * SURFACE_Z / CAMERA.fx, 0.0, SURFACE_Z]]))[0] + [0, 0]
SMALL = replace(DEFAULT_GRASP, n_depths=3, lateral_offsets=(0.0, 0.001, -0.001))


def session(error=(0.0, 0.0, 0.0), grasp: GraspConfig = DEFAULT_GRASP, order: str = "lateral-major",
            task: str = "thread-grasp", **rig_kw):
    rig = FakeThreadRig(error=error, task=task, **rig_kw)
    perception = FakeThreadPerception(grasp)
    gesture = ThreadGraspGesture(perception=perception, grasp=grasp, trial_order=order)
    sup = Supervisor(gesture=gesture, rig=rig, config=CFG)
    events: list = []
    sup.add_listener(events.append)
    return sup, rig, perception, events


def tip_click(rig) -> tuple[float, float]:
    uv = CAMERA.project(rig.rest[:1])[0]
    return float(uv[0]) - 3.0, float(uv[1]) + 2.0


def click(sup, uv):
    fut = sup.submit_input("click", uv, "test")
    sup.tick()
    return fut.result(timeout=0)


def run(sup, rig, max_time=200.0, **kw):
    surgeon = ScriptedSurgeon(click=lambda snap: tip_click(rig), **kw)
    return run_session(sup, surgeon, max_time=max_time)


def trials(events) -> list[dict]:
    return [e.data for e in events if e.kind == "trial"]


def still(rig) -> bool:
    return not rig.psm.servos


# ----------------------------------------------------------------------------- the click

def test_a_click_far_from_the_thread_is_refused_with_the_reason_and_nothing_moves():
    sup, rig, perception, events = session()
    sup.tick()
    assert sup.snapshot().phase == "awaiting_input"
    kind, reason = click(sup, (80.0, 110.0))                          # well below the thread
    assert kind == "refused" and "no thread near the click" in reason
    assert sup.snapshot().phase == "awaiting_input" and sup.snapshot().input["error"] == reason
    assert sup.snapshot().plan is None and still(rig)
    kind, plan = click(sup, tip_click(rig))                            # asked again: a good click gives the plan
    assert kind == "plan" and plan["click_px"] == pytest.approx(list(tip_click(rig)), abs=1e-3)
    assert perception.detections == 2 and still(rig)
    assert [e.data["found"] for e in events if e.kind == "detection"] == [False, True]


def test_a_click_off_the_image_or_while_none_is_awaited_is_refused_and_nothing_moves():
    sup, rig, perception, _ = session()
    sup.tick()
    kind, reason = click(sup, (170.0, 50.0))
    assert kind == "refused" and "off the left image" in reason and perception.detections == 0
    kind, reason = click(sup, ("a", 1))
    assert kind == "refused" and "two numbers" in reason and perception.detections == 0
    click(sup, tip_click(rig))
    assert sup.snapshot().phase == "awaiting_ack"
    with pytest.raises(InputRefused, match="no click is awaited"):
        sup.submit_input("click", tip_click(rig), "test")
    assert still(rig) and perception.detections == 1


def test_the_plan_digest_binds_the_click_and_an_acknowledgement_of_another_plan_is_refused():
    sup_a, rig_a, _, _ = session()
    sup_b, rig_b, _, _ = session()
    for s in (sup_a, sup_b):
        s.tick()
    u, v = tip_click(rig_a)
    click(sup_a, (u, v))
    click(sup_b, (u + 1.0, v))                                         # the same thread, one pixel apart
    da, db = sup_a.snapshot().plan["digest"], sup_b.snapshot().plan["digest"]
    assert da != db
    plan = sup_a.plan
    assert replace(plan, click_uv=plan.click_uv + [0.5, 0.0]).digest != plan.digest
    T = plan.trials[0].T_close.copy()
    T[0, 3] += 1e-4
    assert replace(plan, trials=(replace(plan.trials[0], T_close=T),) + plan.trials[1:]).digest != plan.digest
    with pytest.raises(AckRefused, match="digest"):
        sup_a.acknowledge("approach", db, "test")
    assert still(rig_a)
    sup_a.acknowledge("approach", da, "test")


def test_the_plan_view_shows_the_thread_grasp_frame_trials_and_pull_up_in_mm():
    sup, rig, _, _ = session()
    sup.tick()
    click(sup, tip_click(rig))
    view = sup.snapshot().view
    ids = {p["id"]: p for p in view["primitives"]}
    for need in ("thread_2d", "thread_3d", "click", "tip", "grasp_point", "jaw_frame", "pre_grasp", "trial_1",
                 "pull_up_1", "pull_up_2"):
        assert need in ids, need
    assert sum(1 for k in ids if k.startswith("trials_")) == DEFAULT_GRASP.n_depths
    figs = {f["label"]: f for f in view["figures"]}
    g = figs["grasp point from the tip"]
    assert g["value"] == pytest.approx(25.0) and g["unit"] == "mm"
    assert figs["grasp trials planned"]["value"] == 30
    # the grasp point is the thread's point 25 mm from the tip (the fake traces whole pixel columns: ±2 px)
    assert np.linalg.norm(np.asarray(ids["grasp_point"]["xyz_cam"]) - rig.true_grasp_point()) < 2e-3
    # the pull-up targets stay in front of the camera and in the cropped image
    for i in (1, 2):
        p = np.asarray(ids[f"pull_up_{i}"]["xyz_cam"])
        u, v = CAMERA.project(p[None])[0]
        assert p[2] >= 0.04 and 0.05 * 160 <= u <= 0.95 * 160 and 0.05 * 120 <= v <= 0.95 * 120


# ----------------------------------------------------------------------------- trials

def test_trial_order_is_lateral_major_by_default_and_depth_major_on_request():
    sup, rig, _, _ = session()
    sup.tick()
    click(sup, tip_click(rig))
    plan = sup.plan
    seq = [(t.lateral, t.n_inc) for t in plan.trials]
    assert seq[:6] == [(0.0, n) for n in range(1, 7)] and seq[6] == (0.001, 1) and seq[-1] == (-0.002, 6)
    assert [round(t.depth * 1e3) for t in plan.trials[:6]] == [-12, -7, -2, 3, 8, 13]
    dm = order_trials(_trial_plan(plan), "depth-major")
    assert [(t.n_inc, t.lateral) for t in dm[:6]] == [(1, 0.0), (1, 0.001), (1, -0.001), (1, 0.002), (1, -0.002),
                                                    (2, 0.0)]


def _trial_plan(plan):
    """The GraspTrialPlan again (the fake perception's), for reordering."""
    from tests.unit._thread_fakes import FakeThreadPerception

    rig = FakeThreadRig()
    det = FakeThreadPerception(DEFAULT_GRASP).detect(rig.make_renderer().render(rig.snapshot()), tuple(plan.click_uv),
                                                     np.eye(4))
    return det.plan


def test_no_calibration_error_misses_above_the_thread_then_grasps_at_its_depth_and_pulls_up():
    """l_res = 17 mm: the two trials above the thread miss (SIMI > 0.8, the jaws close on nothing),
    each followed by a return; the third, 2 mm above the computed point, holds it."""
    sup, rig, _, events = session()
    snap = run(sup, rig)
    assert snap.outcome == "done", snap.message
    tr = trials(events)
    assert [t["index"] for t in tr] == [1, 2, 3]
    assert [t["grasped"] for t in tr] == [False, False, True]
    assert all(t["simi"] > 0.8 for t in tr[:2]) and tr[2]["simi"] <= 0.8
    assert [t["truth"]["held"] for t in tr] == [False, False, True] and all(t["truth"]["ground_truth"] for t in tr)
    assert tr[0]["truth"]["e3_mm"] < 2.0                          # the fake trace: ±2 px along the thread
    steps = {s["id"]: s["state"] for s in snap.steps}
    assert steps["return-1"] == steps["return-2"] == "done" and steps["return-3"] == "aborted"
    assert steps["trial-4"] == "aborted" and steps["pull-up"] == "done"
    m = snap.metrics
    assert m["grasped"] and m["trials"] == 3 and m["grasp_trial"] == 3 and m["simi_grasped"] == tr[2]["simi"]
    assert m["held_at_end"] and m["held_at_confirmation"]
    # lifted: the held part of the thread is off the surface, the jaws at the deployment target
    assert rig.thread[0, 2] < SURFACE_Z - 0.005
    target = np.asarray(sup.plan.deploy_cam[m["pull_up_target"] - 1])
    assert np.linalg.norm(rig._jaw_centre() - target) < 0.003


def test_a_depth_error_costs_trials_and_a_lateral_one_moves_to_the_next_offset():
    # the thread 6 mm deeper than computed: −12, −7, −2 miss, +3 mm holds (trial 4)
    sup, rig, _, events = session(error=(0.0, 0.0, 0.006))
    snap = run(sup, rig)
    assert snap.outcome == "done" and [t["grasped"] for t in trials(events)] == [False] * 3 + [True]
    assert trials(events)[0]["truth"]["e3_mm"] == pytest.approx(6.0, abs=1.0)
    # 1 mm across the jaws: the l_i = 0 sweep misses at every depth, l_i = +1 or −1 mm holds it
    sup, rig, _, events = session(error=(0.0, 0.001, 0.0), grasp=SMALL)
    snap = run(sup, rig)
    tr = trials(events)
    assert snap.outcome == "done" and [t["lateral_mm"] for t in tr[:3]] == [0.0] * 3 and tr[-1]["grasped"]
    assert abs(tr[-1]["lateral_mm"]) == pytest.approx(1.0) and len(tr) in (6, 9)   # at −2 mm, l_i = ±1 mm


def test_all_trials_failing_ends_the_session_failed_with_that_reason():
    sup, rig, _, events = session(error=(0.0, 0.005, 0.0), grasp=SMALL)     # 5 mm across: beyond every l_i
    snap = run(sup, rig)
    assert snap.outcome == "failed" and snap.message.startswith("all 9 trials failed"), snap.message
    assert len(trials(events)) == 9 and not any(t["grasped"] for t in trials(events))
    assert not any(t["truth"]["held"] for t in trials(events))
    steps = {s["id"]: s["state"] for s in snap.steps}
    assert steps["return-9"] == "done" and steps["pull-up"] == "aborted"
    assert snap.metrics["grasped"] is False and snap.metrics["trials"] == 9
    # back at the pre-grasp pose with the jaws open (ACTION 4 of the last trial)
    assert np.linalg.norm(rig.psm.T[:3, 3] - tip_pose(sup.plan.T_r_pre)[:3, 3]) < 1e-3
    assert rig.psm.jaw.angle > np.radians(20)


def test_a_tool_hiding_the_simi_patch_is_not_a_grasp():
    """The tool's disc covers the thread between the tip and the grasp point after every transverse
    move: the hidden pixels are left out, too few remain, SIMI is undetermined → not grasped (no
    grasp is read from the thread 'vanishing' under the tool)."""
    sup, rig, _, events = session(error=(0.0, 0.005, 0.0), grasp=replace(SMALL, n_depths=1), tool_radius_px=120)
    snap = run(sup, rig)
    tr = trials(events)
    assert snap.outcome == "failed" and len(tr) == 3
    assert all(t["undetermined"] and t["occluded"] > 0.7 and not t["grasped"] for t in tr)


def test_action_3_goes_to_the_side_where_the_tool_hides_fewer_simi_pixels():
    from core.tasks.thread_grasp import tool_cover

    sup, rig, _, _ = session()
    sup.tick()
    click(sup, tip_click(rig))
    plan = sup.plan
    px = plan.tip_to_grasp_uv
    rcm = np.array([0.0, -0.2, 0.05])                                    # the shaft goes up the image
    over = np.array([*((px[len(px) // 2] - [CAMERA.cx, CAMERA.cy]) * 0.08 / CAMERA.fx), 0.08])
    assert tool_cover(over, rcm, CAMERA, px) > len(px) // 4             # jaws above the patch hide it
    assert tool_cover(over + [0.0, -0.03, 0.0], rcm, CAMERA, px) == 0     # above it, the shaft going up: nothing
    assert tool_cover(over + [0.0, 0.03, 0.0], rcm, CAMERA, px) > 0       # below it, the shaft crosses it
    # the plan's side: the transverse end of each trial is 30 mm along ∓eX from its pulled pose
    t = plan.trials[0]
    r1 = plan.T_r_e[:3, 0]
    d = t.T_transverse[:3, 3] - t.T_pulled[:3, 3]
    assert np.allclose(d, plan.transverse_sign * 0.03 * r1, atol=1e-9)


def test_simi_decides_by_the_threshold_of_eq_20():
    from core.planning.thread_grasp import grasped

    assert grasped(0.8) and not grasped(0.8001) and grasped(0.2)


# ----------------------------------------------------------------------------- executors and pull-up

@pytest.mark.parametrize("late", [1, 10])
def test_the_trial_executor_runs_actions_1_to_3_at_the_planned_poses(late):
    """``late``: wall seconds per control period the rig steps (a loaded CPU runs the console's
    ticks late): the timeouts count control periods, so the jaws close and the moves settle all the same."""
    sup, rig, _, _ = session()
    sup.tick()
    click(sup, tip_click(rig))
    plan = sup.plan
    from core.tasks.thread_grasp import trial_executor

    rig.psm.T = tip_pose(plan.T_r_pre)
    rig.psm.target = rig.psm.T.copy()
    ex = trial_executor(plan, plan.trials[0], ExecutionConfig())
    ctx = ExecContext.single(rig.psm, t=0.0, dt=0.005, T_base_cam=np.eye(4), may_move=True)
    ex.start(ctx)
    seen, t = [], 0.0
    for _ in range(4000):
        t += 0.005 * late
        rig.psm.update(0.005)
        status, _ = ex.tick(replace(ctx, t=t))
        seen.append((ex.i, rig.psm.jaw.angle))
        if status != "running":
            break
    assert status == "done" and len(ex.reached) == 4 and max(ex.reached) < 1e-3   # entry, close, pulled, transverse
    jaw_at = {i: a for i, a in seen}
    jaw_when = {i: a for i, a in reversed(seen)}                             # as each phase begins
    assert jaw_at[1] > np.radians(25) and jaw_at[3] < np.radians(3)         # open while descending, closed after
    assert jaw_when[3] <= ExecutionConfig().jaw_tolerance                   # closed before ACTION 2 pulls up
    assert np.linalg.norm(rig.psm.T[:3, 3] - tip_pose(plan.trials[0].T_transverse)[:3, 3]) < 1e-3


def test_pull_up_moves_only_while_the_pedal_is_held_and_halts_on_release():
    sup, rig, _, events = session()
    held = {"t": None}
    surgeon = ScriptedSurgeon(click=lambda s: tip_click(rig), releases=[])

    def on_tick(s):
        snap = s.snapshot()
        cur = next((x for x in snap.steps if x["id"] == "pull-up"), None)
        if cur is not None and cur["state"] == "executing" and held["t"] is None:
            held["t"] = snap.t
            surgeon.releases.append((snap.t + 0.3, snap.t + 1.0))

    snap = run_session(sup, surgeon, max_time=200.0, on_tick=on_tick)
    assert snap.outcome == "done"
    halts = [e for e in events if e.kind == "halt" and e.step_id == "pull-up"]
    assert halts and halts[0].t == pytest.approx(held["t"] + 0.3, abs=0.02)
    traces = [e for e in events if e.kind == "trace" and e.step_id == "pull-up"]
    still_part = [np.asarray(e.data["T_world_tool"])[:3, 3] for e in traces
                  if held["t"] + 0.35 <= e.t <= held["t"] + 0.95]
    assert len(still_part) > 5 and np.ptp(np.array(still_part), axis=0).max() < 1e-4


def test_pull_up_executor_goes_to_the_nearer_eq_21_target():
    sup, rig, _, _ = session()
    sup.tick()
    click(sup, tip_click(rig))
    plan = sup.plan
    for k in (0, 1):
        T = tip_pose(plan.T_r_e)
        T[:3, 3] = plan.deploy_r[k] - 0.5 * plan.grasp.l_jaw * T[:3, 2] + 0.001
        rig.psm.T, rig.psm.target = T.copy(), T.copy()
        ex = PullUpExecutor(plan, ExecutionConfig())
        ex.start(ExecContext.single(rig.psm, t=0.0, dt=0.005, T_base_cam=np.eye(4), may_move=True))
        assert ex.target_index == k


def test_a_thread_scene_needs_the_thread_grasp_gesture_and_it_refuses_a_flap_scene():
    from core.sim.scenes import list_scenes

    thread_scenes = [s for s in list_scenes() if s.startswith("thread-")]
    assert len(thread_scenes) >= 6, thread_scenes            # the shipped thread scenes (issue 11)
    with pytest.raises(ValueError, match="thread-grasp"):
        Supervisor.for_scene("retraction", thread_scenes[0], 0, config=CFG)
    gesture = ThreadGraspGesture(perception=FakeThreadPerception(DEFAULT_GRASP))
    with pytest.raises(ValueError, match="'retraction' scene"):
        Supervisor.for_scene(gesture, "flap-left", 0, config=CFG)


def test_bench_grasp_seeds_are_parsed_and_bad_ones_refused_with_the_reason():
    from core.bench.grasp import parse_seeds

    assert parse_seeds("5000032,5_000_043") == [5_000_032, 5_000_043]
    with pytest.raises(ValueError, match="'x5' is not"):
        parse_seeds("5000032,x5")
    with pytest.raises(ValueError, match="repeated"):
        parse_seeds("7,7")
