"""Whole retraction gestures on the simulated dVRK (pybullet DIRECT), driven through the Supervisor
with a scripted surgeon, checked against the simulator's ground truth (paper 003 Alg. 1, Fig. 12)."""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry.se3 import inv_T, transform_points
from core.planning.retraction import in_bounds
from core.robots.psm import JAW_LENGTH
from core.tasks.scripted import ScriptedSurgeon, run_session
from core.tasks.steps import AckRefused
from core.tasks.supervisor import Supervisor, SupervisorConfig

CONFIG = SupervisorConfig(live_frame_period=None)


def true_tool_points_cam(sup) -> np.ndarray:
    """Ground truth, in the true left-camera frame: the jaw pivot, then the two jaw tips (the end of
    the tool, the point the plan places; each jaw runs JAW_LENGTH along its link's y axis)."""
    poses = sup.world.snapshot().link_poses
    pts = [poses["psm/jaw1"][:3, 3]] + [(poses[k] @ np.array([0.0, JAW_LENGTH, 0.0, 1.0]))[:3]
                                        for k in ("psm/jaw1", "psm/jaw2")]
    return transform_points(inv_T(sup.world.T_world_cam()), np.array(pts))


@pytest.fixture(scope="module")
def left_session():
    """One whole retraction on flap-left, with a 0.3 s pedal release in the middle of it."""
    sup = Supervisor.for_scene("retraction", "flap-left", 7, config=CONFIG)
    events = []
    sup.add_listener(events.append)
    surgeon = ScriptedSurgeon(reaction=0.25)
    record = []

    def on_tick(s):
        snap = s.snapshot()
        if snap.current_step == "retract" and snap.steps[1]["state"] == "executing":
            if not surgeon.releases:
                surgeon.releases.append((snap.t + 0.5, snap.t + 0.8))
            record.append((snap.t, surgeon.pedal_down, true_tool_points_cam(s)))

    snap = run_session(sup, surgeon, max_time=60.0, on_tick=on_tick)
    yield sup, snap, events, record, surgeon
    sup.close()


def test_a_whole_retraction_raises_visible_background(left_session):
    sup, snap, events, _, _ = left_session
    assert snap.finished and snap.outcome == "done", snap.message
    assert [s["state"] for s in snap.steps] == ["done", "done"]
    m = snap.metrics
    assert 0.40 <= m["visible_before_whole"] <= 0.55
    assert m["gain_whole_pp"] >= 20.0 and m["gain_roi_pp"] >= 20.0
    kinds = [e.kind for e in events]
    for k in ("session_started", "detection", "plan", "ack", "metrics", "session_ended"):
        assert k in kinds, k
    assert kinds.count("plan") == 1 and "plan_withdrawn" not in kinds   # rechecked, not withdrawn
    ack = next(e for e in events if e.kind == "ack" and e.step_id == "approach")
    assert ack.data["source"] == "scripted" and ack.data["latency_s"] >= 0.25 - 1e-9
    assert ack.data["digest"] == snap.plan["digest"]


def test_release_stops_the_tool_and_a_new_press_resumes(left_session):
    sup, _, _, record, surgeon = left_session
    t_rel, t_press = surgeon.releases[0]
    period = sup.control_period
    tip = lambda rec: rec[2][0]  # noqa: E731 - jaw pivot
    during = [r for r in record if t_rel + period + 1e-9 < r[0] <= t_press]
    assert len(during) > 10
    drift = max(np.linalg.norm(tip(r) - tip(during[0])) for r in during)
    assert drift < 20e-6                                     # halted within one period of the release
    before = [r for r in record if t_rel - 0.2 < r[0] <= t_rel]
    after = [r for r in record if t_press + 0.1 < r[0] <= t_press + 0.3]
    assert np.linalg.norm(tip(before[-1]) - tip(before[0])) > 1e-3   # it was moving (≈ 2 mm in 0.2 s)
    assert np.linalg.norm(tip(after[-1]) - tip(after[0])) > 1e-3     # and moves again


def test_the_tool_never_leaves_the_cropped_bounds(left_session):
    """The tool's end (both jaw tips, true positions through the true camera) stays inside the image
    cropped by 5 % during the whole retraction, despite the hand-eye calibration error."""
    sup, snap, _, record, _ = left_session
    plan = sup.plan
    pts = np.concatenate([r[2][1:] for r in record])
    uv = plan.camera.project(pts)
    assert in_bounds(uv, plan.bounds_px).all(), (uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max())


@pytest.fixture(scope="module")
def right_session():
    """A whole retraction on flap-right: the flap is pushed toward psm2's side."""
    sup = Supervisor.for_scene("retraction", "flap-right", 8, config=CONFIG)
    q1 = np.array(sup.world.psm.measured_jp())
    snap = run_session(sup, ScriptedSurgeon(), max_time=60.0)
    yield sup, snap, q1
    sup.close()


def test_on_the_right_flap_psm2_retracts_psm1_stays_parked_and_the_instrument_counted_gain_holds(right_session):
    """Issue 16: with psm1 alone the instrument ended across the ROI (+22.2 / +2.9 pp counted); the
    plan chooses psm2, predicted from kinematics and camera model, and the prediction holds."""
    from core.planning.retraction_arms import tool_silhouette

    sup, snap, q1 = right_session
    assert snap.outcome == "done", snap.message
    assert sup.plan.arm == "psm2" and snap.plan["arm"] == "psm2" and snap.tool["robot"] == "psm2"
    np.testing.assert_allclose(sup.world.psm.measured_jp(), q1, atol=1e-5)         # psm1 never moved
    assert not tool_silhouette(sup.plan.camera, sup.world.T_cam_psm_base_true("psm1"), q1).any()  # out of view
    m = snap.metrics
    assert m["gain_whole_pp"] >= 35.0 and m["gain_roi_pp"] >= 45.0
    assert m["gain_whole_pp"] <= m["gain_whole_pp_tool_excluded"] + 1e-9         # the tool only ever hides
    assert abs(m["predicted_visible_after_whole"] - m["visible_after_whole"]) < 0.05
    assert abs(m["predicted_visible_after_roi"] - m["visible_after_roi"]) < 0.05
    shown = {f["label"]: f["value"] for f in snap.measurements}     # the console's measurements panel
    assert shown["visible background gain, central ROI (instrument counted)"] == pytest.approx(m["gain_roi_pp"])
    assert shown["visible background gain, central ROI, tool excluded"] == pytest.approx(m["gain_roi_pp_tool_excluded"])


def tip(sup) -> np.ndarray:
    return np.asarray(sup.robot.measured_cp())[:3, 3].copy()


def drift_over(sup, n: int, heartbeat: bool = True) -> float:
    p0, d = tip(sup), 0.0
    for _ in range(n):
        if heartbeat:
            sup.heartbeat("test")
        sup.tick()
        d = max(d, float(np.linalg.norm(tip(sup) - p0)))
    return d


def hold_pedal(sup, n: int) -> float:
    sup.pedal(True, "test")
    p0 = tip(sup)
    for _ in range(n):
        sup.heartbeat("test")
        sup.tick()
    return float(np.linalg.norm(tip(sup) - p0))


def test_refused_acks_change_nothing_and_missed_heartbeats_lost_connections_and_estop_halt_the_tool():
    cfg = SupervisorConfig(live_frame_period=None, heartbeat_timeout=0.2)
    sup = Supervisor.for_scene("retraction", "flap-right", 3, config=cfg)
    events = []
    sup.add_listener(events.append)
    try:
        sup.tick()
        snap = sup.snapshot()
        assert snap.current_step == "approach" and snap.steps[0]["state"] == "awaiting_ack"
        q0 = np.array(sup.world.snapshot().joints["psm1"])
        digest = snap.steps[0]["digest"]
        with pytest.raises(AckRefused, match="not awaiting"):
            sup.acknowledge("retract", digest, "test")
        with pytest.raises(AckRefused, match="not the plan shown"):
            sup.acknowledge("approach", "0" * 16, "test")
        sup.pedal(True, "test")                               # a pedal press does not ack an acknowledge step
        for _ in range(40):
            sup.heartbeat("test")
            sup.tick()
        assert [s["state"] for s in sup.snapshot().steps] == ["awaiting_ack", "planned"]
        np.testing.assert_allclose(sup.world.snapshot().joints["psm1"], q0, atol=1e-6)   # physics jitter only
        assert sum(e.kind == "ack_refused" for e in events) == 2
        sup.pedal(False, "test")

        sup.acknowledge("approach", digest, "console")
        for _ in range(int(30 / sup.control_period)):
            sup.tick()
            if sup.snapshot().steps[1]["state"] == "awaiting_ack":
                break
        assert sup.snapshot().steps[0]["state"] == "done"
        assert drift_over(sup, 40) < 20e-6                    # retract awaits a fresh press: nothing moves
        assert hold_pedal(sup, 40) > 1e-3                      # the press acknowledges it and it moves

        # heartbeats stop: halted within one period of the timeout, and stays halted
        t_last = sup.now()
        while sup.now() <= t_last + cfg.heartbeat_timeout + 1e-9:
            sup.tick()
        sup.tick()
        assert drift_over(sup, 20, heartbeat=False) < 20e-6
        assert any(e.kind == "heartbeat_lost" for e in events)
        assert drift_over(sup, 20) < 20e-6                     # heartbeats back: still needs a new press

        assert hold_pedal(sup, 40) > 1e-3
        sup.connection_lost("test")
        sup.tick()
        assert drift_over(sup, 20) < 20e-6
        assert not sup.snapshot().moving

        assert hold_pedal(sup, 20) > 0.5e-3
        sup.emergency_stop("test")
        sup.tick()
        assert drift_over(sup, 20) < 20e-6
        snap = sup.snapshot()
        assert snap.estopped and snap.finished and snap.outcome == "emergency_stop"
        assert [s["state"] for s in snap.steps] == ["done", "aborted"]
        with pytest.raises(AckRefused, match="finished"):
            sup.acknowledge("retract", digest, "test")
    finally:
        sup.close()


def test_a_render_in_the_render_process_equals_the_render_in_this_thread():
    from core.sim.world import World
    from core.tasks.render_process import RenderProcess

    with World.from_scene("flap-bottom", 5) as world:
        world.step(10)
        state = world.snapshot()
        here = world.render()
        proc = RenderProcess(world.spec, visuals=world.visuals())
        try:
            there = proc.render(state)
        finally:
            proc.close()
    np.testing.assert_array_equal(there.left, here.left)
    np.testing.assert_array_equal(there.right, here.right)
    np.testing.assert_array_equal(there.segmentation, here.segmentation)


def test_threaded_perception_and_an_estop_while_awaiting_keep_the_outcome_through_the_measurement():
    """As the server runs it: perception on a worker thread (rendering in the render process); the
    emergency stop's outcome survives the after-measurement that completes later."""
    import concurrent.futures
    import time

    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    sup = Supervisor.for_scene("retraction", "flap-left", 11, executor=pool, config=CONFIG)
    try:
        deadline = time.monotonic() + 180
        while sup.snapshot().current_step is None and not sup.snapshot().finished and time.monotonic() < deadline:
            sup.tick()
        assert sup.snapshot().steps[0]["state"] == "awaiting_ack"
        sup.emergency_stop("test")
        while not sup.snapshot().finished and time.monotonic() < deadline:
            sup.tick()
        snap = sup.snapshot()
        assert snap.outcome == "emergency_stop" and snap.estopped
        assert [s["state"] for s in snap.steps] == ["aborted", "aborted"]
        assert "visible_after_whole" in snap.metrics
        assert abs(snap.metrics["visible_after_whole"] - snap.metrics["visible_before_whole"]) < 0.01  # nothing moved
    finally:
        sup.close()
        pool.shutdown(wait=True)


@pytest.mark.parametrize("scene", ["flap-none", "flap-out-of-view", "instrument-in-view"])
def test_no_flap_no_plan_no_motion(scene):
    """Issue 16: a scene without a flap (or with the flap out of view) gives "no tissue flap
    detected", no plan, no step, and neither PSM moves — also with the instrument in the view
    (held-out flap-free scene 9202, where the U-Net calls the instrument a flap: the detector is
    told where the arm's instrument is, from its kinematics and registration)."""
    from core.sim.scenes import load_scene, replace
    from core.training.flap_data import scene_spec

    if scene == "instrument-in-view":
        spec = scene_spec(9202, flap_free=True)
    else:
        spec = load_scene("flap-none") if scene == "flap-none" else replace(
            load_scene("flap-right"), name=scene, flap=replace(load_scene("flap-right").flap, root_xy=(0.3, 0.0)))
    sup = Supervisor.for_scene("retraction", spec, 5, config=CONFIG)
    try:
        q0 = {k: np.array(v) for k, v in sup.world.snapshot().joints.items()}
        if scene == "instrument-in-view":
            assert sup.world.render().mask("tool").mean() > 0.01          # the instrument is in the view
        snap = run_session(sup, ScriptedSurgeon(), max_time=5.0)
        assert snap.finished and snap.outcome == "nothing_detected"
        assert snap.message == "no tissue flap detected"
        assert snap.plan is None and snap.steps == () and sup.plan is None
        for k, q in sup.world.snapshot().joints.items():
            np.testing.assert_allclose(q, q0[k], atol=1e-6)
    finally:
        sup.close()
