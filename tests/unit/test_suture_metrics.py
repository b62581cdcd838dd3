"""Suture measurement (paper 001 §IV-C, eq. 16–17) on synthetic trajectories with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry.se3 import make_T, transform_points
from core.metrics.suture import fixed_centre_trajectory, measure_suture
from core.planning.needle_path import (
    XI_DEEP,
    XI_POINT,
    Needle,
    TissueGeometry,
    plan_fixed,
    sample_feasible_configuration,
    suture_parameters,
)
from core.planning.needle_sensitivity import sensitivity

SEED = 4242


@pytest.fixture(scope="module")
def cases():
    rng = np.random.default_rng(SEED)
    out = []
    for k in range(8):
        tissue, needle = sample_feasible_configuration(rng)
        plan = plan_fixed(tissue, needle, XI_DEEP if k % 2 else XI_POINT)
        T_C_S = make_T(Rotation.random(random_state=k).as_matrix(), rng.uniform(-0.05, 0.05, 3) + [0, 0, 0.15])
        out.append((tissue, plan, T_C_S))
    return out


def test_perfect_fixed_centre_rotation_gives_zero_error(cases):
    for tissue, plan, T_C_S in cases:
        C_S, P_S = fixed_centre_trajectory(plan, n=361)
        m = measure_suture(transform_points(T_C_S, C_S), transform_points(T_C_S, P_S), tissue, T_C_S, plan=plan)
        err = m.errors.as_array()
        assert np.all(np.abs(err[[0, 4]]) < 1e-7), err                  # rad
        assert np.all(np.abs(err[[1, 2, 3, 5]]) < 1e-8), err            # m
        np.testing.assert_allclose(m.entry, plan.path.entry, atol=1e-8)
        np.testing.assert_allclose(m.exit, plan.path.exit, atol=1e-8)
        np.testing.assert_allclose(m.deepest, plan.path.deepest, atol=1e-8)
        np.testing.assert_allclose(m.entry_ref, transform_points(T_C_S, plan.path.entry), atol=1e-8)
        assert m.out_of_plane_rms < 1e-12 and m.t_entry < m.t_exit


def test_shifted_centre_gives_the_error_eq18_predicts(cases):
    """A rigid FCM about C0 + δ: the measured errors are Φ(r_n + δ) − Φ(r_n) ≈ ∂Φ/∂r_n δ (eq. 18)."""
    for tissue, plan, _ in cases:
        S = sensitivity(plan.r_n, tissue)
        for delta in ([1e-4, 0.0], [0.0, 1e-4], [-7e-5, 7e-5]):
            C, P = fixed_centre_trajectory(plan, n=361, centre_offset=[*delta, 0.0])
            err = measure_suture(C, P, tissue, plan=plan).errors.as_array()
            d_rn = np.array([*delta, 0.0, 0.0])
            exact = suture_parameters(plan.r_n + d_rn, tissue) - plan.r_s.as_array()
            np.testing.assert_allclose(err, exact, atol=1e-8)             # the measurement is exact
            pred = S.predicted_change(d_rn)
            # eq. 18 entries: ∂β/∂l0 δl0 + ∂β/∂s0 δs0, to first order (second-order rest ≤ 1 % here)
            eq18_in = S.dbeta_in_dl0 * delta[1] + S.dbeta_in_ds0 * delta[0]
            eq18_out = S.dbeta_out_dl0 * delta[1] + S.dbeta_out_ds0 * delta[0]
            np.testing.assert_allclose([err[0], err[4]], [eq18_in, eq18_out], rtol=0.01)
            np.testing.assert_allclose(err, pred, rtol=0.02, atol=1e-6)   # 1 µm: second-order rest


def test_paper_sensitivity_ratio_vertical_vs_horizontal():
    """Eq. 18: ∂β_in/∂s0 = tan θ ∂β_in/∂l0 — vertical centre errors matter ~1/tan θ times more."""
    tissue = TissueGeometry(gamma=np.radians(158.6), l_io=12e-3, w_w=4e-3, h_ti=2e-3, l_ins=4e-3)
    plan = plan_fixed(tissue, Needle(d_c=36e-3, a_n=0.5), XI_DEEP)
    S = sensitivity(plan.r_n, tissue)
    assert S.dbeta_in_dl0 / S.dbeta_in_ds0 == pytest.approx(1 / np.tan(tissue.theta), rel=1e-12)
    assert 5.0 < S.dbeta_in_dl0 / S.dbeta_in_ds0 < 5.5       # paper: 3.96 / 0.75 ≈ 5.3 (γ ≈ 158.6°)
    C, P = fixed_centre_trajectory(plan, centre_offset=[0.0, 1e-3, 0.0])
    dbeta = measure_suture(C, P, tissue, plan=plan).errors.beta_in
    assert dbeta == pytest.approx(S.dbeta_in_dl0 * 1e-3, rel=0.1)    # 1 mm: linear to ~10 %


def test_deepest_point_and_symmetry_follow_eq16_eq17():
    """A centre shifted sideways by 1 mm moves the deepest point (eq. 17: s_n = x_M) by 1 mm."""
    tissue = TissueGeometry(gamma=np.radians(170), l_io=12e-3, w_w=4e-3)
    plan = plan_fixed(tissue, Needle(d_c=30e-3, a_n=0.5), XI_DEEP)
    C, P = fixed_centre_trajectory(plan, n=181, centre_offset=[1e-3, -0.5e-3, 0.0])
    m = measure_suture(C, P, tissue, plan=plan)
    assert m.r_s.s_n == pytest.approx(plan.s0 + 1e-3, abs=1e-8)
    assert m.r_s.d_h == pytest.approx(plan.r_s.d_h + 0.5e-3, abs=1e-8)       # eq. 16, 0.5 mm deeper
    assert m.errors.d_h == pytest.approx(0.5e-3, abs=1e-8)


def test_refuses_trajectories_that_do_not_stitch():
    tissue = TissueGeometry(gamma=np.pi, l_io=12e-3, w_w=4e-3)
    plan = plan_fixed(tissue, Needle(d_c=30e-3, a_n=0.5), XI_DEEP)
    C, P = fixed_centre_trajectory(plan)
    above = P + [0.0, 0.05, 0.0]                                   # 5 cm above the tissue: never enters
    with pytest.raises(ValueError, match="never enters"):
        measure_suture(C, above, tissue)
    half = len(P) // 2                                             # stops inside the tissue
    with pytest.raises(ValueError, match="never leaves"):
        measure_suture(C[:half], P[:half], tissue)
    with pytest.raises(ValueError, match="same length"):
        measure_suture(C[:-1], P, tissue)
    with pytest.raises(ValueError, match="N×3"):
        measure_suture(C[:, :2], P[:, :2], tissue)
    with pytest.raises(ValueError, match="non-finite"):
        measure_suture(C, np.where(np.arange(len(P))[:, None] == 3, np.nan, P), tissue)


def test_deepest_point_from_noisy_samples_four_degrees_apart():
    """The gesture's tip samples are 4° apart and carry the markers' noise (σ 0.1 mm here): the
    bottom of the arc is flat, so a parabola through the three lowest samples put s_n (x of the
    deepest point) ≈ 0.8 mm RMS off; the circle of the needle's radius fitted to the samples near
    the bottom keeps it within 0.35 mm, and d_h within 0.06 mm."""
    tissue = TissueGeometry(gamma=np.radians(160), l_io=12e-3, w_w=4e-3)
    plan = plan_fixed(tissue, Needle(d_c=30.6e-3, a_n=0.5), XI_DEEP)
    rng = np.random.default_rng(SEED)
    s_n, d_h = [], []
    for _ in range(100):
        p = plan.path
        phis = np.arange(p.phi_entry + 0.3, p.phi_exit - 0.3, -np.radians(4.0)) - rng.uniform(0, np.radians(4.0))
        P = p.centre + p.radius * np.stack([np.cos(phis), np.sin(phis), np.zeros_like(phis)], axis=1)
        C = np.repeat(p.centre[None], len(phis), axis=0)
        m = measure_suture(C, P + rng.normal(0, 1e-4, P.shape), tissue, plan=plan)
        s_n.append(m.errors.s_n)
        d_h.append(m.errors.d_h)
    assert np.sqrt(np.mean(np.square(s_n))) < 0.35e-3
    assert np.sqrt(np.mean(np.square(d_h))) < 0.06e-3
