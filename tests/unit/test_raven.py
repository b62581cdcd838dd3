"""Raven II kinematics (FK, closed-form IK, Jacobian, mirror) and the cable-driven error model."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry.se3 import inv_T, make_T, rotation_angle
from core.robots.cable_error import SUTURING_WORKSPACE, CableDrivenRaven
from core.robots.raven import RavenArm, jaw_angles, least_squares_step, mirror_T, pose_error, vision_servo_step

T_C_B = make_T(Rotation.from_euler("xyz", [2.5, 0.3, 0.2]).as_matrix(), [0.05, -0.02, 0.4])


def _workspace_q(rng, n):
    lo, hi = SUTURING_WORKSPACE
    return rng.uniform(lo, hi, size=(n, 6))


@pytest.mark.parametrize("side", ["left", "right"])
def test_fk_of_ik_within_1e_6_m(side):
    arm = RavenArm(side=side)
    rng = np.random.default_rng(10)
    for q in _workspace_q(rng, 200):
        T = arm.fk(q)
        q_ik = arm.ik(T, q_ref=q)
        T_ik = arm.fk(q_ik)
        assert np.linalg.norm(T_ik[:3, 3] - T[:3, 3]) < 1e-6
        assert rotation_angle(T_ik[:3, :3], T[:3, :3]) < 1e-6
        np.testing.assert_allclose(q_ik, q, atol=1e-6)  # the branch closest to q_ref is q itself


@pytest.mark.parametrize("side", ["left", "right"])
def test_jacobian_matches_finite_differences_within_1e_6(side):
    arm = RavenArm(side=side)
    rng = np.random.default_rng(11)
    h = 1e-6
    for q in _workspace_q(rng, 20):
        J = arm.jacobian(q)
        Jn = np.zeros((6, 6))
        for i in range(6):
            e = np.zeros(6)
            e[i] = h
            Tp, Tm = arm.fk(q + e), arm.fk(q - e)
            Jn[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            Jn[3:, i] = Rotation.from_matrix(Tp[:3, :3] @ Tm[:3, :3].T).as_rotvec() / (2 * h)
        assert np.abs(J - Jn).max() < 1e-6


def test_arm_geometry_and_mirror():
    left, right = RavenArm(side="left"), RavenArm(side="right")
    rng = np.random.default_rng(12)
    for q in _workspace_q(rng, 10):
        Ts = left.frames(q)
        z1, z2, z3 = Ts[0][:3, 2], Ts[1][:3, 2], Ts[2][:3, 2]
        assert np.degrees(np.arccos(z1 @ z2)) == pytest.approx(75.0, abs=1e-9)
        assert np.degrees(np.arccos(z2 @ z3)) == pytest.approx(52.0, abs=1e-9)
        # the tool axis passes through the remote centre; the wrist sits d3 along it
        np.testing.assert_allclose(Ts[3][:3, 3], q[2] * z3, atol=1e-12)
        assert np.linalg.norm(Ts[5][:3, 3] - Ts[4][:3, 3]) == pytest.approx(0.013, abs=1e-12)
        np.testing.assert_allclose(right.fk(q), mirror_T(left.fk(q)), atol=1e-12)
    assert jaw_angles(0.2, 0.4) == pytest.approx((0.4, 0.0))


def test_ik_refuses_unreachable_poses():
    arm = RavenArm()
    T = arm.fk(np.array([0.0, 1.5, 0.35, 0.0, 0.0, 0.0]))
    far = T.copy()
    far[:3, 3] *= 3.0  # beyond the 0.56 m insertion
    with pytest.raises(ValueError, match="unreachable"):
        arm.ik(far)
    with pytest.raises(ValueError, match="4×4"):
        arm.ik(np.eye(3))
    with pytest.raises(ValueError, match="side"):
        RavenArm(side="middle")
    with pytest.raises(ValueError, match="6 finite"):
        arm.fk(np.zeros(5))


def test_cable_error_model_misses_by_about_26mm_and_20deg():
    """A kinematic-only controller over the suturing workspace: ≈ 26 mm and ≈ 20° (paper §V)."""
    arm = RavenArm()
    ep, er = [], []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        robot = CableDrivenRaven(arm, T_C_B, rng)
        for q in _workspace_q(rng, 40):
            T_des = T_C_B @ arm.fk(q)
            robot.command(arm.ik(inv_T(T_C_B) @ T_des, q_ref=q))
            T = robot.T_C_E()
            ep.append(np.linalg.norm(T[:3, 3] - T_des[:3, 3]))
            er.append(rotation_angle(T[:3, :3], T_des[:3, :3]))
    assert 0.022 <= np.mean(ep) <= 0.030
    assert 17.0 <= np.degrees(np.mean(er)) <= 23.0


def test_vision_servo_converges_on_erroneous_robot_while_open_loop_stays_off():
    """Eq. 11–13 driven by the camera-measured pose (0.1 mm / 0.1° measurement noise)."""
    arm = RavenArm()
    rng = np.random.default_rng(20)
    robot = CableDrivenRaven(arm, T_C_B, rng)
    for q_target in _workspace_q(rng, 8):
        T_C_E_des = T_C_B @ arm.fk(q_target)
        T_B_E_des = inv_T(T_C_B) @ T_C_E_des  # desired pose through the nominal registration
        robot.command(arm.ik(T_B_E_des, q_ref=q_target))  # kinematic-only (open loop)
        T_open = robot.T_C_E()
        assert np.linalg.norm(T_open[:3, 3] - T_C_E_des[:3, 3]) >= 0.015
        for _ in range(25):
            T_meas = robot.T_C_E()
            noise = make_T(Rotation.from_rotvec(rng.normal(0, np.radians(0.1) / np.sqrt(3), 3)).as_matrix(),
                           rng.normal(0, 0.1e-3 / np.sqrt(3), 3))
            T_B_E_hat = inv_T(T_C_B) @ (T_meas @ noise)
            robot.command(vision_servo_step(arm, robot.measured_jp(), T_B_E_des, T_B_E_hat))
        T = robot.T_C_E()
        assert np.linalg.norm(T[:3, 3] - T_C_E_des[:3, 3]) <= 1e-3
        assert np.degrees(rotation_angle(T[:3, :3], T_C_E_des[:3, :3])) <= 1.0


def test_least_squares_step_solves_the_linear_model():
    arm = RavenArm()
    q = np.array([0.1, 1.4, 0.35, 0.3, 0.2, -0.1])
    J = arm.jacobian(q)
    dq = np.array([1e-3, -2e-3, 1e-3, 5e-3, -4e-3, 2e-3])
    np.testing.assert_allclose(least_squares_step(J, J @ dq), dq, atol=1e-12)
    assert np.allclose(pose_error(arm.fk(q), arm.fk(q)), 0.0)
    with pytest.raises(ValueError, match="do not match"):
        least_squares_step(J, np.zeros(5))
    with pytest.raises(ValueError, match="Generator"):
        CableDrivenRaven(arm, T_C_B, 42)


def test_ik_roll_near_the_reference_stays_within_its_limits():
    """A roll of −2.9 rad asked from a reference at +3.0 rad: the nearest-to-reference roll
    (3.38 rad) lies past +π, so the IK gives −2.9 rad instead of refusing a reachable pose."""
    arm = RavenArm()
    q = np.array([0.1, 1.5, 0.35, -2.9, 0.3, 0.2])
    q_ik = arm.ik(arm.fk(q), q_ref=np.array([0.1, 1.5, 0.35, 3.0, 0.3, 0.2]))
    np.testing.assert_allclose(q_ik, q, atol=1e-9)
