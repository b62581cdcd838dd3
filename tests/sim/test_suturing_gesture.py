"""The suturing gesture on the pybullet Raven rig (suture-hard): its perception on the rig's own
render against the simulator's truth, the registration and first plan, and one whole throw
(needle through the tissue, extracted and handed back) with its measured needle pose against
the truth.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry.se3 import rotation_angle
from core.perception.needle_pose import measure_graspers
from core.tasks.supervisor import Supervisor, SupervisorConfig
from core.tasks.suturing import SutureState, SuturingConfig, SuturingGesture, _tissue_job
from tests.suture_fakes import answer_suture

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rig():
    from core.sim.world import World

    r = World.from_scene("suture-hard", 1)
    yield r
    r.close()


def test_tissue_and_graspers_from_the_render(rig):
    for r in rig.robots.values():                        # the markers on the two jaws form a grasper when closed
        r.jaw_close()
    rig.step(100)
    frame = rig.render()
    tis, _, _ = _tissue_job(SuturingConfig())(type("Ctx", (), {"render": lambda self, state=None: frame})())
    assert not isinstance(tis, str), tis
    truth = rig.truth.tissue()
    assert abs(np.degrees(tis.gamma - truth.gamma)) < 2.0
    I_meas = np.array([s.I_d for s in tis.stitches])
    for I in truth.I_d:                                  # each marked entry point found within 1 mm
        assert np.min(np.linalg.norm(I_meas - I, axis=1)) < 1.0e-3
    S = SutureState(rig, ("raven_left", "raven_right"), SuturingConfig())
    pred = {a: S.predicted_T_C_Gr(rig.robots[a], a) for a in S.arms}
    meas = measure_graspers(frame.left, frame.right, frame.camera, pred)
    seen = [a for a in S.arms if meas[a] is not None]
    assert seen, "no grasper measured on the rig's render"
    for a in seen:
        T = rig.truth.T_cam_grasper(a)
        assert np.linalg.norm(meas[a].T_C_Gr[:3, 3] - T[:3, 3]) < 1.0e-3
        assert np.degrees(rotation_angle(meas[a].T_C_Gr[:3, :3], T[:3, :3])) < 3.0


def test_registration_on_the_rig_then_a_plan_or_a_fault_with_its_reason():
    """Session start on the rig: both arms registered from their markers (eq. 4–7) and the needle
    to the inserting grasper from its tip (eq. 8–10), their registration against the truth; then
    within 12 simulated seconds the first throw's plan is proposed (or the session ended with a
    suture fault whose reason the surgeon sees)."""
    from core.sim.world import World

    r = World.from_scene("suture-hard", 1)
    g = SuturingGesture()
    sup = Supervisor(gesture=g, rig=r, config=SupervisorConfig(heartbeat_timeout=None, live_frame_period=None))
    events = []
    sup.add_listener(events.append)
    try:
        for _ in range(int(12.0 / r.control_period)):
            s = sup.snapshot()
            if s.finished or (s.plan or {}).get("kind") == "suturing-throw":
                break
            answer_suture(sup, s)
            sup.tick()
        s = sup.snapshot()
        [reg] = [e.data for e in events if e.kind == "registration"]
        assert all(v["samples"] >= 3 for v in reg["arms"].values()) and reg["needle_samples"] >= 3
        T_Gr_NC_true = r.truth.T_Gr_NC("raven_left")
        T_Gr_NC = g.state.T_Gr_NC["raven_left"]
        assert np.linalg.norm(T_Gr_NC[:3, 3] - T_Gr_NC_true[:3, 3]) < 1.5e-3
        assert np.degrees(rotation_angle(T_Gr_NC[:3, :3], T_Gr_NC_true[:3, :3])) < 5.0
        if s.finished:
            faults = [e.data for e in events if e.kind == "suture_fault"]
            assert s.outcome == "failed" and faults and faults[-1]["reason"] in s.message
        else:
            assert s.plan["kind"] == "suturing-throw" and s.view["primitives"]
    finally:
        sup.close()


def test_refused_input_and_stale_ack_move_nothing_on_the_rig():
    from core.sim.world import World
    from core.tasks.steps import AckRefused

    r = World.from_scene("suture-soft", 2)
    sup = Supervisor(gesture=SuturingGesture(), rig=r, config=SupervisorConfig(heartbeat_timeout=None,
                                                                                live_frame_period=None))
    try:
        for _ in range(200):
            if sup.snapshot().input:
                break
            sup.tick()
        q0 = {n: np.asarray(x.measured_jp()).copy() for n, x in r.robots.items()}
        t0 = {n: r.truth.q_true(n).copy() for n in r.robots}
        assert sup.submit_input("choice", "shallow", "test").result()[0] == "refused"
        sup.submit_input("choice", "deep", "test")
        for _ in range(5):
            sup.tick()
        digest = sup.snapshot().plan["digest"]
        with pytest.raises(AckRefused):
            sup.acknowledge("grasp-needle", digest[::-1], "test")
        with pytest.raises(AckRefused):
            sup.acknowledge("register-1", digest, "test")
        for _ in range(40):
            sup.tick()
        for n, x in r.robots.items():
            assert np.allclose(np.asarray(x.measured_jp()), q0[n], atol=1e-6), n
            assert np.allclose(r.truth.q_true(n), t0[n], atol=1e-4), n
    finally:
        sup.close()


def test_one_whole_throw_on_the_rig_measured_against_the_truth():
    """One throw on suture-hard (seed 7 000 000, the bench's first trial: deep suture): the session
    ends ``done`` with the needle out of the tissue and back in the inserting arm (the rig's grasp
    state); the needle centre the gesture measured (markers → filter → ᴳʳT_NC) along the stitch and
    the extraction is within the issue's targets of the truth (RMSE ≤ 1.5 mm, the plane's normal
    ≤ 3°), and the true centre stays near the planned fixed centre."""
    from core.sim.world import World

    r = World.from_scene("suture-hard", 7_000_000)
    g = SuturingGesture(seed=7_000_000)
    sup = Supervisor(gesture=g, rig=r, config=SupervisorConfig(heartbeat_timeout=None, live_frame_period=None))
    truth: dict = {}
    try:
        for _ in range(int(70.0 / r.control_period)):
            s = sup.snapshot()
            if s.finished:
                break
            if s.input and not s.input["pending"]:
                sup.submit_input("choice", "deep" if "deep" in s.input["options"] else "1", "test")
            cur = next((st for st in s.steps if st["id"] == s.current_step), None)
            if cur and cur["state"] == "awaiting_ack":
                if cur["kind"] == "acknowledge":
                    sup.acknowledge(cur["id"], cur["digest"], "test")
                elif not s.pedal_held:
                    sup.pedal(True, "test")
            sup.tick()
            truth[round(r.time, 6)] = r.truth.T_cam_needle()
        s = sup.snapshot()
        assert s.outcome == "done", s.message
        assert r.needle_holder() == "raven_left" and not r.needle_embedded
        kinds = [e.kind for e in r.needle_events]
        assert "puncture" in kinds and "exit" in kinds
        rows = [x for x in g.state.trajectory if x["phase"] in ("stitch", "extract")]
        assert len(rows) >= 20
        e_p, e_a = [], []
        for x in rows:
            T = truth[round(x["t"], 6)]
            e_p.append(np.linalg.norm(x["T_C_NC"][:3, 3] - T[:3, 3]))
            e_a.append(np.arccos(np.clip(abs(x["T_C_NC"][:3, 2] @ T[:3, 2]), 0.0, 1.0)))
        rmse_mm, rmse_deg = np.sqrt(np.mean(np.square(e_p))) * 1e3, np.degrees(np.sqrt(np.mean(np.square(e_a))))
        print(f"measured needle centre vs truth: {rmse_mm:.2f} mm, normal {rmse_deg:.2f}° RMSE over {len(rows)} samples")
        assert rmse_mm <= 1.5 and rmse_deg <= 3.0
        plan = sup.plan
        c = plan.cam(plan.needle_plan.path.centre)
        stitch_t = [x["t"] for x in rows if x["phase"] == "stitch"]
        e_c = [np.linalg.norm(truth[round(t, 6)][:3, 3] - c) for t in stitch_t]
        print(f"true centre vs planned fixed centre (stitch): {np.sqrt(np.mean(np.square(e_c))) * 1e3:.2f} mm RMSE")
        assert np.sqrt(np.mean(np.square(e_c))) <= 2.5e-3
    finally:
        sup.close()


def test_registration_centre_and_throw_plan_inside_the_true_joint_limits():
    """suture-hard seed 7 000 010 (a dev seed): the arm's start orientation is out of reach above the
    stitch, so the registration centre is chosen elsewhere — the ten poses run without the needle
    touching the tissue and both arms are registered; the first throw's plan is proposed, and every
    grasper goal of it, solved with the TRUE base and joint offsets of the rig, keeps both arms'
    encoder joints inside their limits (the check made with the fitted offsets holds for the truth)."""
    from dataclasses import replace

    from core.geometry.se3 import inv_T
    from core.sim.world import World
    from core.tasks.suturing import T_Gr_NC_at, _q6

    r = World.from_scene("suture-hard", 7_000_010)
    g = SuturingGesture(seed=7_000_010)
    sup = Supervisor(gesture=g, rig=r, config=SupervisorConfig(heartbeat_timeout=None, live_frame_period=None))
    events = []
    sup.add_listener(events.append)
    try:
        for _ in range(int(20.0 / r.control_period)):
            s = sup.snapshot()
            if s.finished or (s.plan or {}).get("kind") == "suturing-throw":
                break
            if s.input and not s.input["pending"]:
                sup.submit_input("choice", "point" if "point" in s.input["options"] else "1", "test")
            cur = next((st for st in s.steps if st["id"] == s.current_step), None)
            if cur and cur["state"] == "awaiting_ack" and cur["kind"] == "acknowledge":
                sup.acknowledge(cur["id"], cur["digest"], "test")
            sup.tick()
        s = sup.snapshot()
        assert (s.plan or {}).get("kind") == "suturing-throw", s.message
        assert not [e for e in r.needle_events if e.kind == "puncture"]
        [reg] = [e.data for e in events if e.kind == "registration"]
        assert all(v["samples"] >= 8 for v in reg["arms"].values()), reg
        plan = sup.plan
        T_Gr_NC = {plan.inserting: g.state.T_Gr_NC[plan.inserting],
                   plan.extracting: T_Gr_NC_at(plan.psi_extract, g.config.grasper)}
        for a in (plan.inserting, plan.extracting):
            robot = r.robots[a]
            off = r.truth.q_true(a) - _q6(robot)                 # the cable error now (offset + stretch)
            T_B_C = inv_T(r.truth.T_cam_base(a))
            q = r.truth.q_true(a)
            shifted = replace(robot.arm, lower=robot.arm.lower + off, upper=robot.arm.upper + off)
            n = 0
            for step in ("enter", "stitch", "regrasp", "extract", "handoff"):
                for w in plan.waypoints[step]:
                    for goal in w.goals:
                        if goal.arm != a or goal.T is None:
                            continue
                        T = goal.T @ inv_T(T_Gr_NC[a]) if goal.carry else goal.T
                        q = shifted.ik(T_B_C @ T @ inv_T(g.state.T_E_Gr[a]), q_ref=q)   # raises past a limit
                        n += 1
            assert n > 5, a
    finally:
        sup.close()
