"""The simulated suturing rig (issue 12 parts 1–2): Raven arms with the cable error, the needle's
grasp rule, the phantom, the scenes — checked against the rig's ground truth."""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry.se3 import inv_T, make_T, rotation_angle
from core.perception.needle_pose import measure_grasper
from core.perception.tissue_tracking import track_tissue
from core.robots.cable_error import SUTURING_WORKSPACE
from core.sim.render import StereoRenderer
from core.sim.scenes import SceneSpec, list_scenes, load_scene
from core.sim.suture_bodies import T_E_Gr, T_Gr_NC_slot
from core.sim.suture_world import SutureWorld
from core.sim.world import World, build_rig

SCENES = ("suture-hard", "suture-soft")
_HIDDEN = make_T(p=(0.0, 0.0, -10.0))


def _without(state, robot: str):
    """The state with one arm moved out of the picture (a one-grasper render)."""
    return state.replace_poses({k: (_HIDDEN if k.startswith(robot + "/") else T) for k, T in state.link_poses.items()})


def _needle_over_entry(w: SutureWorld, height: float) -> list[np.ndarray]:
    """Needle poses (camera) with the tip ``height`` above the first I_d, moving into the tissue
    along the entry flank's normal, turned about that normal in 30° steps."""
    t = w.truth.tissue()
    n = t.T_C_T[:3, :3] @ w.phantom.normal("in")
    x = t.T_C_S[0][:3, 0] - (t.T_C_S[0][:3, 0] @ n) * n
    x /= np.linalg.norm(x)
    R0 = np.column_stack([x, -n, np.cross(x, -n)])        # the tip moves along +y_NC = −n
    out = []
    for a in np.radians(np.arange(0, 360, 30)):
        R = Rotation.from_rotvec(-n * a).as_matrix() @ R0
        out.append(make_T(R, t.I_d[0] + height * n - w.needle_radius * R[:, 0]))
    return out


def _reachable(w: SutureWorld, name: str, T_cam_E: np.ndarray) -> float:
    """Smallest distance (rad) of the motor joints (shoulder, elbow, roll, wrist, grasp) from their
    limits for a true pose of E; −1 when out of reach."""
    r = w.robots[name]
    try:
        q = r.arm.ik(inv_T(w.truth.T_cam_base(name)) @ T_cam_E, q_ref=w.truth.q_true(name))
    except ValueError:
        return -1.0
    u = r.cable.command_for(q)[[0, 1, 3, 4, 5]]
    return float(min(np.min(u - r.arm.lower[[0, 1, 3, 4, 5]]), np.min(r.arm.upper[[0, 1, 3, 4, 5]] - u)))


def _hold_needle_over_entry(w: SutureWorld, name: str, height: float = 0.003) -> np.ndarray:
    """Grasp, lift, and bring the needle's tip ``height`` above I_d (true-pose servo); returns the
    entry flank's normal (camera)."""
    r = w.robots[name]
    r.jaw_close().wait(1.0)
    assert w.needle_holder() == name
    T_E_NC = inv_T(w.truth.T_cam_E(name)) @ w.truth.T_cam_needle()
    cands = [T @ inv_T(T_E_NC) for T in _needle_over_entry(w, height)]
    T_C_E = max(cands, key=lambda T: _reachable(w, name, T))
    n = w.truth.tissue().T_C_T[:3, :3] @ w.phantom.normal("in")
    up = w.truth.T_cam_E(name)
    up[:3, 3] += 0.03 * n
    for T, lift in ((up, 0.0), (T_C_E, 0.03), (T_C_E, 0.01), (T_C_E, 0.0)):
        T = T.copy()
        T[:3, 3] += lift * n
        e = w.truth.servo_E(name, T, iterations=20)
    assert e[0] < 5e-4 and w.needle_holder() == name
    return n


def test_scene_files_and_bad_suture_sections_are_refused():
    assert set(SCENES) <= set(list_scenes())
    for name in SCENES:
        spec = load_scene(name)
        assert spec.task == "suturing" and spec.kind == "suture" and spec.robots == ("raven_left", "raven_right")
        assert (spec.camera.width, spec.camera.height, spec.camera.fx) == (644, 482, 820.0)
        assert spec.suture.needle_arc_length == 0.048 and spec.suture.needle_shape == 0.5     # CTX
        assert SceneSpec.from_dict(spec.to_dict()) == spec
    assert load_scene("suture-soft").suture.k_tissue < load_scene("suture-hard").suture.k_tissue / 5
    good = load_scene("suture-hard").to_dict()
    cases = [({"tissue": "medium"}, "suture.tissue"), ({"gamma": np.radians(100)}, "gamma"),
             ({"inserting": "psm1"}, "inserting"), ({"l_io": 0.004}, "l_io"), ({"colour": 1}, "unknown field"),
             ({"cable_error": {"encoder_offset": [0.0] * 5}}, "6 finite"), ({"rcm_distance": 0.1}, "rcm_distance")]
    for change, reason in cases:
        with pytest.raises(ValueError, match=reason):
            SceneSpec.from_dict({**good, "suture": {**good["suture"], **change}})
    with pytest.raises(ValueError, match="suture"):
        SceneSpec.from_dict({k: v for k, v in good.items() if k != "suture"})
    with pytest.raises(ValueError, match="raven_left"):
        SceneSpec.from_dict({**good, "robots": ["psm1", "ecm"]})
    with pytest.raises(ValueError, match="only there"):
        SceneSpec.from_dict({**load_scene("flap-left").to_dict(), "suture": good["suture"]})
    with pytest.raises(ValueError, match="build_rig"):
        World(load_scene("suture-hard"))


def test_rig_shape_snapshot_render_and_thread_rule():
    with World.from_scene("suture-hard", seed=1) as w:
        assert isinstance(w, SutureWorld)
        with build_rig("suture-soft", 1) as other:
            assert isinstance(other, SutureWorld) and other.spec.suture.tissue == "soft"
        assert set(w.robots) == {"raven_left", "raven_right"} and w.spec.suture.inserting == "raven_left"
        st = w.snapshot()
        assert {v.key for v in w.visuals()} == set(st.link_poses)
        np.testing.assert_allclose(st.joints["raven_left"], w.robots["raven_left"].measured_jp())
        f = w.render()
        assert f.left.shape == (482, 644, 3) and w.render_backend in ("egl", "tiny")
        assert w.entry_side == "left"
        errors = []
        t = threading.Thread(target=lambda: errors.append(pytest.raises(RuntimeError, w.step)))
        t.start()
        t.join()
        assert errors


@pytest.mark.slow
def test_kinematic_only_controller_misses_by_about_26mm_and_20deg():
    """Joint commands over the suturing workspace: the encoders read what was commanded, the
    kinematic estimate (registration · FK(measured)) misses the true pose by ≈ 26 mm, 20°."""
    ep, er = [], []
    for seed in range(3):
        with World.from_scene("suture-hard", seed=seed) as w:
            rng = np.random.default_rng(70 + seed)
            for name, r in w.robots.items():
                for q in rng.uniform(*SUTURING_WORKSPACE, size=(3, 6)):
                    r.move_jp(q).wait(3.0)
                    assert np.abs(r.measured_jp() - r.arm.clamp(q)).max() < 2e-3
                    T_est = r.T_cam_base_estimate @ r.measured_cp()
                    T_true = w.truth.T_cam_E(name)
                    ep.append(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
                    er.append(np.degrees(rotation_angle(T_est[:3, :3], T_true[:3, :3])))
    assert 0.020 <= np.mean(ep) <= 0.032, np.mean(ep)
    assert 16.0 <= np.mean(er) <= 24.0, np.mean(er)


def test_needle_is_held_only_after_the_jaws_close_on_it_and_falls_when_they_open():
    with World.from_scene("suture-hard", seed=2) as w:
        L, R = w.robots["raven_left"], w.robots["raven_right"]
        p0 = w.truth.T_cam_needle()[:3, 3]
        w.step(40)
        assert w.needle_holder() is None                       # open jaws around it: not held
        R.jaw_close().wait(1.0)                                # closing on nothing: a miss
        assert w.needle_holder() is None and w.needle_events[-1].kind == "miss"
        L.jaw_close().wait(1.0)
        assert w.needle_holder() == "raven_left" and [e.kind for e in w.needle_events][-1] == "grasp"
        assert np.linalg.norm(w.truth.T_cam_needle()[:3, 3] - p0) < 3e-4   # captured where it was
        up = w.truth.T_cam_E("raven_left")
        up[:3, 3] += 0.02 * (inv_T(w.T_world_cam())[:3, :3] @ np.array([0.0, 0.0, 1.0]))
        w.truth.servo_E("raven_left", up)
        assert w.needle_holder() == "raven_left"
        z0 = (w.T_world_cam() @ np.r_[w.truth.needle_tip_cam(), 1.0])[2]
        L.jaw_open().wait(1.0)
        w.step(100)
        z1 = (w.T_world_cam() @ np.r_[w.truth.needle_tip_cam(), 1.0])[2]
        assert w.needle_holder() is None and w.needle_events[-1].kind == "release" or w.needle_holders() == ()
        assert z0 - z1 > 0.005                                 # it fell


@pytest.mark.slow
def test_hand_off_left_to_right_and_a_pull_apart_slips():
    with World.from_scene("suture-hard", seed=3) as w:
        L, R = w.robots["raven_left"], w.robots["raven_right"]
        L.jaw_close().wait(1.0)
        T_C_NC = w.truth.T_cam_needle()
        cands = [T_C_NC @ inv_T(T_Gr_NC_slot(psi)) @ inv_T(T_E_Gr("right")) for psi in np.radians(np.arange(-80, 1, 10))]
        T = max(cands, key=lambda T: _reachable(w, "raven_right", T))
        assert w.truth.servo_E("raven_right", T)[0] < 3e-4
        R.jaw_close().wait(1.0)
        assert w.needle_holders() == ("raven_left", "raven_right")
        L.jaw_open().wait(1.0)
        w.step(20)
        assert w.needle_holder() == "raven_right"
        np.testing.assert_allclose(w.truth.T_Gr_NC("raven_right")[:3, 3], T_Gr_NC_slot(0.0)[:3, 3], atol=5e-4)
        # back into the left jaws, then the arms pull apart: the needle slips from one of them
        T = w.truth.T_cam_E("raven_left")
        L.jaw_close().wait(1.0)
        assert w.needle_holders() == ("raven_right", "raven_left")
        T[:3, 3] += 0.004 * T[:3, 1]
        w.truth.servo_E("raven_left", T, iterations=3)
        assert "slip" in [e.kind for e in w.needle_events] and len(w.needle_holders()) == 1
        w.inject_needle_slip()
        assert w.needle_holder() is None and w.needle_events[-1].kind == "slip"


@pytest.mark.slow
def test_soft_tissue_gives_more_than_hard_and_holds_a_released_needle():
    given = {}
    for scene in SCENES:
        with World.from_scene(scene, seed=0) as w:
            L = w.robots["raven_left"]
            n = _hold_needle_over_entry(w, "raven_left")
            n_B = inv_T(w.truth.T_cam_base("raven_left"))[:3, :3] @ n
            for _ in range(500):                               # push the tip in at 5 mm/s
                dq = np.linalg.lstsq(L.arm.jacobian(L.measured_jp()),
                                     np.r_[-n_B * 0.005 * w.control_period, 0, 0, 0], rcond=None)[0]
                L.servo_jp(L.setpoint_jp() + dq)
                w.step()
                if w.needle_embedded:
                    break
            punct = [e for e in w.needle_events if e.kind == "puncture"]
            assert len(punct) == 1 and w.needle_holder() == "raven_left"
            given[scene] = punct[0].depression
            assert given[scene] == pytest.approx(w.spec.suture.puncture_force / w.spec.suture.k_tissue, rel=0.1)
            L.servo_jp(L.setpoint_jp())
            w.step(40)
            def in_tissue():
                return (inv_T(w.truth.tissue().T_C_T) @ w.truth.T_cam_needle())[:3, 3]

            p0 = in_tissue()
            L.jaw_open().wait(1.0)
            w.step(100)
            assert w.needle_holder() is None and w.needle_embedded
            assert np.linalg.norm(in_tissue() - p0) < 2e-4     # the tissue holds it (and sags under it)
    assert given["suture-soft"] > 5 * given["suture-hard"]


def test_measure_grasper_on_the_render_recovers_the_grasper_frame():
    pos, ang, tips = [], [], []
    for seed in (0, 1):
        with World.from_scene("suture-soft", seed=seed) as w:
            for arm in w.robots.values():      # Gr is the closed grasper (open jaws carry the markers apart)
                arm.jaw_close()
            w.step(100)
            r = StereoRenderer(w.spec, visuals=w.visuals())
            try:
                for name in w.robots:
                    other = next(n for n in w.robots if n != name)
                    f = r.render(_without(w.snapshot(), other))
                    m = measure_grasper(f.left, f.right, f.camera)
                    assert m is not None, name
                    T = w.truth.T_cam_grasper(name)
                    pos.append(np.linalg.norm(m.T_C_Gr[:3, 3] - T[:3, 3]))
                    ang.append(np.degrees(rotation_angle(m.T_C_Gr[:3, :3], T[:3, :3])))
                    if name == w.spec.suture.inserting and m.p_C_NT is not None:
                        tips.append(np.linalg.norm(m.p_C_NT - w.truth.needle_tip_cam()))
            finally:
                r.close()
    assert max(pos) <= 1e-3 and max(ang) <= 2.0, (pos, ang)
    assert tips and max(tips) <= 1e-3                          # the yellow tip, where both cameras see it


def test_tissue_tracking_finds_the_nine_dots_on_the_render():
    for scene, seed in (("suture-hard", 0), ("suture-soft", 4)):
        with World.from_scene(scene, seed=seed) as w:
            f = w.render()
            g = track_tissue(f.left, f.right, f.camera, entry_side=w.entry_side)
            t = w.truth.tissue()
            assert abs(np.degrees(g.gamma - t.gamma)) < 2.5
            for s in g.stitches:
                assert np.min(np.linalg.norm(t.I_d - s.I_d, axis=1)) < 1e-3
                assert np.min(np.linalg.norm(t.O_d - s.O_d, axis=1)) < 1e-3
                assert s.w_w == pytest.approx(t.w_w, abs=5e-4)


def test_cable_error_can_be_switched_off_for_benchmarks():
    spec = load_scene("suture-hard")
    spec = replace(spec, suture=replace(spec.suture, cable_error=replace(spec.suture.cable_error, enabled=False)))
    with World.from_scene(spec, seed=0) as w:
        r = w.robots["raven_left"]
        T = r.T_cam_base_estimate @ r.measured_cp()
        assert np.linalg.norm(T[:3, 3] - w.truth.T_cam_E("raven_left")[:3, 3]) < 1e-4


def _motor_margin(w: SutureWorld, name: str, T_cam_E: np.ndarray) -> float:
    """As :func:`_reachable`, without a reference (the IK's mid-range roll)."""
    r = w.robots[name]
    try:
        q = r.arm.ik(inv_T(w.truth.T_cam_base(name)) @ T_cam_E)
    except ValueError:
        return -1.0
    u = (q - r.cable.offset - r.cable.params.compliance * r.cable.load(q))[[0, 1, 3, 4, 5]]
    return float(min(np.min(u - r.arm.lower[[0, 1, 3, 4, 5]]), np.min(r.arm.upper[[0, 1, 3, 4, 5]] - u)))


def test_planned_stitch_and_extraction_are_within_the_arms_reach():
    """The rig's geometry lets the gesture run: with its start grasp the inserting arm can turn the
    needle about the planned centre from entry to hand-off, and the extracting arm can take it there
    (near the tip) and turn it on until the rear end is out — all inside the motors' joint limits."""
    from core.planning.needle_path import CTX, XI_DEEP, XI_POINT, plan_fixed

    to_nc = np.diag([1.0, -1.0, -1.0, 1.0])      # planner's NC (z = z_S) → the perception's (body toward −ψ)
    with World.from_scene("suture-hard", seed=1) as w:
        L = w.robots["raven_left"]
        L.jaw_close().wait(1.0)
        T_E_NC = inv_T(w.truth.T_cam_E("raven_left")) @ w.truth.T_cam_needle()
        T_C_S = w.truth.tissue().T_C_S[0]
        for xi in (XI_DEEP, XI_POINT):
            p = plan_fixed(w.spec.suture.tissue_geometry(), CTX, xi).path
            stitch = np.linspace(p.phi_entry, p.phi_handoff, 12)
            assert min(_motor_margin(w, "raven_left", T_C_S @ p.T_S_NC(phi) @ to_nc @ inv_T(T_E_NC))
                       for phi in stitch) > 0.1
            out = np.linspace(p.phi_handoff, p.phi_exit - np.pi, 10)
            grasp = inv_T(T_Gr_NC_slot(np.radians(-45))) @ inv_T(T_E_Gr("right"))
            assert min(_motor_margin(w, "raven_right", T_C_S @ p.T_S_NC(phi) @ to_nc @ grasp) for phi in out) > 0.1


def test_a_jammed_joint_shows_in_the_encoders_and_faults_the_arm():
    with World.from_scene("suture-soft", seed=0) as w:
        L = w.robots["raven_left"]
        L.inject_fault("tracking_error", joint=1)
        L.servo_jp(L.measured_jp())
        w.step(30)
        assert str(L.operating_state) == "FAULT" and "joint 2 tracking error" in L.fault_reason
        with pytest.raises(RuntimeError, match="FAULT"):
            L.servo_jp(L.measured_jp())
        L.enable()
        w.step(20)
        assert str(L.operating_state) == "ENABLED" and np.abs(L.measured_jp() - L.setpoint_jp()).max() < 1e-4
