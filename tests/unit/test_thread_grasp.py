"""Grasp pose (paper 002 eq. 10–19), trial plan and SIMI (eq. 20–21, Alg. 2) on ground-truth curves."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from core.geometry.se3 import inv_T, make_T
from core.planning.thread_grasp import (
    ACTIONS,
    GraspConfig,
    T_j_e,
    depth_axis,
    grasp_pose,
    grasped,
    plan_trials,
    simi,
    simi_patch,
)
from core.sim.grasp import GraspRule
from tests.unit._thread_curves import synth_curve

CASES = [(s, L, seed) for s in ("curved", "one_crossing", "two_crossings") for L in (0.11, 0.19) for seed in (0, 1)]


def _truth_at(P: np.ndarray, normals: np.ndarray, dist: float):
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    i = int(np.searchsorted(s, dist))
    t = P[i + 1] - P[i - 1]
    return P[i], t / np.linalg.norm(t), normals[i]


def _deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


@pytest.mark.parametrize("shape,length,seed", CASES)
def test_jaw_axes_follow_the_tangent_and_the_surface_normal(shape, length, seed):
    P, _, normals = synth_curve(seed, shape, length)      # normals point into the tissue
    G = grasp_pose(P, rng=seed)
    X_true, t_true, n_true = _truth_at(P, normals, 0.025)
    R = G.T_c_j[:3, :3]
    assert np.linalg.norm(G.X_g - X_true) < 1e-4                       # 25 mm from the tip, on the thread
    assert _deg(R[:, 0], t_true) < 5.0                                 # jX along the tangent
    assert _deg(R[:, 2], n_true) < 10.0                                # jZ along the resting-surface normal
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)


def test_h7_ground_truth_curves_give_the_jaw_axes():
    """On the generator's curves (normals there point towards the camera)."""
    from core.sim.thread_images import HELD_OUT_SEED_START, render_thread_sample

    for shape in ("curved", "two_crossings"):
        s = render_thread_sample(HELD_OUT_SEED_START + 901, shape=shape, length=0.19, distractors=False)
        G = grasp_pose(s.curve)
        _, t_true, n_true = _truth_at(s.curve, -s.normals, 0.025)
        assert _deg(G.T_c_j[:3, 0], t_true) < 5.0
        assert _deg(G.T_c_j[:3, 2], n_true) < 10.0


@pytest.mark.parametrize("seed", range(6))
def test_theta_maximises_f_and_eq18_agrees_where_it_can(seed):
    P, _, _ = synth_curve(seed, "curved", 0.11)
    G = grasp_pose(P, rng=seed)
    res = minimize_scalar(lambda t: -float(G.f(t)), bounds=(0.0, 2 * np.pi), method="bounded",
                          options={"xatol": 1e-10})
    grid = np.linspace(0, 2 * np.pi, 200001)
    assert G.f(G.theta) >= G.f(grid).max() - 1e-9
    assert abs(G.f(G.theta) - (-res.fun)) < 1e-9
    assert np.isclose(G.f(G.theta), np.hypot(G.A_hat, G.B_hat))       # eq. 17: max = √(Â² + B̂²)
    if G.A_hat > 0:                                                    # the printed eq. 18 is right there
        assert np.isclose(G.theta, G.theta_eq18)
    # the pose itself: jZ = ᶜR_j(t0)·Rot(X, θ) third column, as eq. 15
    r = G.R_c_j0
    jZ = np.array([-r[i, 1] * np.sin(G.theta) + r[i, 2] * np.cos(G.theta) for i in range(3)])
    assert np.allclose(G.T_c_j[:3, 2], jZ)


def test_chain_of_frames_eq10_11_19():
    P, _, _ = synth_curve(2, "one_crossing", 0.19)
    T_r_c = make_T(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), [0.1, -0.05, 0.2])
    G = grasp_pose(P, T_r_c=T_r_c, cfg=GraspConfig(l_jaw=0.01))
    Tje = T_j_e(0.01)
    # eq. 11: eY is jZ, eX is −jY, and the end-effector sits l_jaw/2 behind the jaw centre along jZ
    assert np.allclose(Tje[:3, 1], [0, 0, 1]) and np.allclose(Tje[:3, 0], [0, -1, 0])
    assert np.allclose(Tje[:3, 3], [0, 0, -0.005])
    assert np.allclose(G.T_r_e, T_r_c @ G.T_c_j @ Tje)
    T_c_e = inv_T(T_r_c) @ G.T_r_e
    assert np.allclose(T_c_e[:3, 3], G.X_g - 0.005 * G.T_c_j[:3, 2])
    assert np.allclose(T_c_e[:3, 1], G.T_c_j[:3, 2])


def test_trial_plan_as_alg2():
    P, _, _ = synth_curve(1, "curved", 0.19)
    cfg = GraspConfig()
    plan = plan_trials(grasp_pose(P), cfg)
    T = plan.grasp.T_r_e
    r1, r2, P_e = T[:3, 0], T[:3, 1], T[:3, 3]
    assert np.allclose(plan.T_r_pre[:3, 3], P_e - cfg.l_res * r2)     # retracted by l_res along −eY
    assert len(plan.trials) == cfg.n_depths * 5
    assert [t.lateral for t in plan.trials[:5]] == [0.0, 0.001, 0.002, -0.001, -0.002]
    for tr in plan.trials:
        wp = {w.action: w for w in tr.waypoints}
        assert tuple(w.action for w in tr.waypoints) == ACTIONS
        expect = P_e - (cfg.l_res - 0.005 * tr.n_inc) * r2 + tr.lateral * r1
        assert np.allclose(wp["jaw_closing"].T_r_e[:3, 3], expect)
        assert np.allclose(wp["pull_up"].T_r_e[:3, 3], expect - 0.02 * r2)
        assert np.allclose(wp["transverse"].T_r_e[:3, 3], expect - 0.02 * r2 - 0.03 * r1)
        assert np.allclose(wp["return"].T_r_e, plan.T_r_pre) and not wp["return"].jaw_closed
        assert np.allclose(tr.T_entry[:3, 3], plan.T_r_pre[:3, 3] + tr.lateral * r1)   # descends along eY
        for w in tr.waypoints:                                         # orientation never changes
            assert np.allclose(w.T_r_e[:3, :3], T[:3, :3])
    depths = sorted({round(float((t.waypoints[0].T_r_e[:3, 3] - plan.T_r_pre[:3, 3]) @ r2), 6) for t in plan.trials})
    assert np.allclose(np.diff(depths), 0.005)
    # eq. 21: two targets r_ex from X_end, 75° out of the tissue plane, on either side
    X_end = plan.T_c_ex[:3, 3]
    eZ = plan.T_c_ex[:3, 2]
    for X_p in plan.deploy_r:
        v = X_p - X_end
        assert np.isclose(np.linalg.norm(v), plan.r_ex)
        assert np.isclose(np.degrees(np.arcsin(v @ eZ / plan.r_ex)), 75.0)
    assert np.allclose(plan.deployment_target(plan.deploy_r[1] + 0.001), plan.deploy_r[1])
    assert eZ @ plan.grasp.n_g < 0                                      # out of the tissue, towards the camera


def _tilted_thread(tilt_deg: float) -> np.ndarray:
    """A thread (from its tip) on a plane 0.1 m in front of the camera, turned ``tilt_deg`` about the
    camera's x axis: the resting surface's normal (eY) is that far from the optical axis. Straight
    along x for its first 35 mm (the grasp point, 25 mm from the tip, with eX across it in the tilt
    direction), then a quarter circle of 10 mm and 40 mm along y (the turn defines the plane)."""
    a = np.linspace(0.0, np.pi / 2, 60)[1:]
    x = np.concatenate([np.linspace(-0.05, -0.015, 140), -0.015 + 0.01 * np.sin(a), np.full(80, -0.005)])
    y = np.concatenate([np.zeros(140), 0.01 * (1 - np.cos(a)), 0.01 + np.linspace(0.0005, 0.04, 80)])
    c, s = np.cos(np.radians(tilt_deg)), np.sin(np.radians(tilt_deg))
    return np.stack([x, c * y, 0.1 + s * y], axis=1)


def _trial_holding(plan, thread_true: np.ndarray, radius: float = 0.00015):
    """The first trial whose closing jaws enclose the true thread by the simulator's grasp rule
    (core.sim.grasp: 0 ≤ p_y ≤ jaw length, |p_z| ≤ finger half width + r, |p_x| ≤ p_y·tan(θ/2) + r
    in the jaw-pivot frame = F_e), no tissue; None if none does."""
    rule = GraspRule()
    for t in plan.trials:
        T = next(w.T_r_e for w in t.waypoints if w.action == "jaw_closing")
        p = (thread_true - T[:3, 3]) @ T[:3, :3]
        ok = ((p[:, 1] >= 0) & (p[:, 1] <= rule.jaw_length) & (np.abs(p[:, 2]) <= rule.finger_half_width + radius)
              & (np.abs(p[:, 0]) <= p[:, 1] * np.tan(rule.close_below / 2) + radius))
        if ok.any():
            return t
    return None


def test_a_calibration_error_along_the_optical_axis_is_reached_by_the_optical_depth_axis_not_by_ey():
    """Bench seed 5 000 032's miss: the surface tilted 12° from the camera, the truth 11 mm deeper along
    the optical axis and 0.8 mm across it (the hand-eye error). Alg. 2's depths along eY leave
    11·sin 12° + 0.8 ≈ 3.1 mm across the jaws, beyond l_i = ±2 mm plus the capture width: no trial
    holds the thread. Stepping the depths along the optical axis leaves the 0.8 mm: l_i = 1 mm holds it."""
    P = _tilted_thread(12.0)
    g = grasp_pose(P, cfg=GraspConfig(ridge=1e-6))                        # the plane, not the ridge's pull
    assert np.degrees(np.arccos(g.T_r_e[:3, 1] @ [0, 0, 1.0])) == pytest.approx(12.0, abs=1.0)
    error = np.array([0.0, 0.0008, 0.011])
    truth = P + error
    cfg = GraspConfig(l_res=0.017, n_depths=6)
    assert _trial_holding(plan_trials(g, cfg), truth) is None
    optical = plan_trials(g, GraspConfig(l_res=0.017, n_depths=6, depth_axis="optical"))
    t = _trial_holding(optical, truth)
    assert t is not None and abs(t.lateral) == pytest.approx(0.001)
    assert len(optical.trials) == len(plan_trials(g, cfg).trials) == 30         # the trial count is unchanged
    # no error: the optical sweep still holds the thread at l_i = 0, 2 mm above the computed point
    t0 = _trial_holding(optical, P)
    assert t0 is not None and t0.lateral == 0.0 and t0.n_inc == 3


def test_the_depth_axes_and_each_trials_descent_along_its_axis():
    P = _tilted_thread(12.0)
    T_r_c = make_T(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), [0.01, 0.02, -0.03])   # a hand-eye estimate
    g = grasp_pose(P, T_r_c=T_r_c)
    r1, r2 = g.T_r_e[:3, 0], g.T_r_e[:3, 1]
    assert np.allclose(depth_axis(g, "tool"), r2)
    assert np.allclose(depth_axis(g, "optical"), T_r_c[:3, 2])                 # into the tissue: +z of the camera
    assert np.allclose(depth_axis(g, "ray"), T_r_c[:3, :3] @ g.X_g / np.linalg.norm(g.X_g))
    for axis in ("optical", "ray"):
        cfg = GraspConfig(depth_axis=axis)
        plan = plan_trials(g, cfg)
        a = depth_axis(g, axis)
        assert np.allclose(plan.depth_axis_r, a)
        assert np.allclose(plan.T_r_pre[:3, 3], g.T_r_e[:3, 3] - cfg.l_res * a)
        for t in plan.trials:
            close = next(w.T_r_e for w in t.waypoints if w.action == "jaw_closing")
            d = close[:3, 3] - t.T_entry[:3, 3]                                # the descent: along a only
            assert np.allclose(d, cfg.depth_step * t.n_inc * a)
            assert np.allclose(t.T_entry[:3, 3], plan.T_r_pre[:3, 3] + t.lateral * r1)
            pulled = next(w.T_r_e for w in t.waypoints if w.action == "pull_up")
            assert np.allclose(pulled[:3, 3], close[:3, 3] - cfg.pull_up * r2)   # ACTION 2 still along −eY
            assert np.allclose(close[:3, :3], g.T_r_e[:3, :3])
    with pytest.raises(ValueError, match="depth_axis"):
        GraspConfig(depth_axis="sideways")


def test_simi_eq20_and_threshold():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 255, (480, 640))
    px = np.stack([np.linspace(100, 160, 60), np.linspace(200, 230, 60)], axis=1)
    assert simi(img, img) == 1.0
    assert not grasped(simi_patch(img, img, px))                      # nothing moved: not grasped
    moved = img.copy()
    moved[190:245, 90:175] = rng.uniform(0, 255, (55, 85))            # the thread's patch changed
    value = simi_patch(img, moved, px)
    assert value < 0.8 and grasped(value)
    a = rng.uniform(size=(5, 7))
    assert np.isclose(simi(a, 0.9 * a), 1 - 2 * 0.1 / 1.9)
    with pytest.raises(ValueError):
        simi(a, a[:, :6])
    with pytest.raises(ValueError):
        simi_patch(img, img, np.zeros((0, 2)))


def test_bad_threads_are_refused():
    with pytest.raises(ValueError, match="too short"):
        grasp_pose(np.stack([np.linspace(0, 0.01, 20), np.zeros(20), np.full(20, 0.1)], axis=1))
    with pytest.raises(ValueError, match="M×3"):
        grasp_pose(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="4×4"):
        P, _, _ = synth_curve(0, "curved", 0.11)
        grasp_pose(P, T_r_c=np.eye(3))
