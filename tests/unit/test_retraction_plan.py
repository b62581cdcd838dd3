"""Retraction planning (paper 003 Alg. 1) on synthetic masks and depths with known answers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from core.geometry.camera import StereoCameraModel
from core.planning.retraction import (
    NO_FLAP_MESSAGE,
    NoPlan,
    RetractionConfig,
    RetractionPlan,
    flap_features,
    in_bounds,
    plan_retraction,
)

CAM = StereoCameraModel(width=640, height=480, fx=863.0, fy=863.0, cx=320.0, cy=240.0, baseline=0.005)


def two_depth_disparity(mask: np.ndarray, Z_flap: float, Z_bg: float) -> np.ndarray:
    return CAM.disparity_from_depth(np.where(mask, Z_flap, Z_bg))


def left_flap(edge: int = 250) -> np.ndarray:
    m = np.zeros((480, 640), bool)
    m[:, :edge] = True
    return m


def test_features_of_a_left_flap_match_the_hand_computed_centroids_and_border():
    f = flap_features(left_flap(250))
    np.testing.assert_allclose(f.CT, [124.5, 239.5])
    np.testing.assert_allclose(f.CB, [444.5, 239.5])
    # border between pixel columns 249 and 250 → u = 249.5, within the march step (0.25 px)
    assert abs(f.GP[0] - 249.5) <= 0.25 and f.GP[1] == pytest.approx(239.5)


@pytest.mark.parametrize("angle_deg", [10.0, 35.0, 60.0, 120.0, 200.0, 290.0])
def test_GP_lies_on_the_flap_border_and_on_the_line_CT_CB(angle_deg):
    # flap = half plane n·(p − p0) < 0 through p0 with a tilted border
    v, u = np.mgrid[0:480, 0:640]
    a = np.radians(angle_deg)
    n = np.array([np.cos(a), np.sin(a)])
    p0 = np.array([320.0, 240.0]) - 60.0 * n
    signed = (u - p0[0]) * n[0] + (v - p0[1]) * n[1]
    mask = signed < 0
    f = flap_features(mask)
    dist_to_border = abs((f.GP - p0) @ n)
    assert dist_to_border < 1.0                                  # on the border (px)
    d = (f.CB - f.CT) / np.linalg.norm(f.CB - f.CT)
    w = f.GP - f.CT
    off_line = abs(d[0] * w[1] - d[1] * w[0])
    assert off_line < 1e-6                                       # on the line CT–CB
    assert mask[int(round(f.CT[1])), int(round(f.CT[0]))] and not mask[int(round(f.CB[1])), int(round(f.CB[0]))]


def test_plan_figures_for_a_left_flap():
    mask = left_flap(250)
    cfg = RetractionConfig(calibration_margin=0.0)
    plan = plan_retraction(mask, two_depth_disparity(mask, 0.09, 0.10), CAM, cfg)
    assert isinstance(plan, RetractionPlan)
    assert plan.Z_CT == pytest.approx(0.09) and plan.Z_GP == pytest.approx(0.09) and plan.Z_CB == pytest.approx(0.10)
    # approach: 25 % from GP toward CB, at 0.9 · Z_CT (camera side), tool z along camera z
    np.testing.assert_allclose(plan.approach_px, plan.GP + 0.25 * (plan.CB - plan.GP))
    assert plan.T_cam_approach[2, 3] == pytest.approx(0.9 * 0.09)
    np.testing.assert_allclose(plan.T_cam_approach[:3, 2], [0, 0, 1], atol=1e-12)
    # contact: same X, Y, at background depth less the clearance; projects onto the approach pixel
    np.testing.assert_allclose(plan.T_cam_contact[:2, 3], plan.T_cam_approach[:2, 3])
    assert plan.T_cam_contact[2, 3] == pytest.approx(0.10 - cfg.background_clearance)
    np.testing.assert_allclose(CAM.project(plan.T_cam_contact[:3, 3][None])[0], plan.approach_px, atol=1e-9)
    # direction CB → CT (toward the flap and the left border); final at u = 5 % of the width
    np.testing.assert_allclose(plan.direction_cam, [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(plan.final_px, [0.05 * 640, 239.5])
    np.testing.assert_allclose(CAM.project(plan.T_cam_final[:3, 3][None])[0], plan.final_px, atol=1e-9)
    assert plan.T_cam_final[2, 3] == pytest.approx(plan.T_cam_contact[2, 3])
    assert plan.to_dict()["display"]["depth_CB_mm"] == pytest.approx(100.0)
    # with the hand-eye calibration margin the line ends margin·f/Z pixels further inside
    with_margin = plan_retraction(mask, two_depth_disparity(mask, 0.09, 0.10), CAM, RetractionConfig())
    m = RetractionConfig().calibration_margin * CAM.fx / with_margin.T_cam_contact[2, 3]
    assert with_margin.margin_px == pytest.approx(m)
    assert with_margin.final_px[0] == pytest.approx(0.05 * 640 + m)


def test_3D_points_against_ground_truth_depth_of_a_tilted_scene_with_noisy_disparity(rng):
    v, u = np.mgrid[0:480, 0:640].astype(float)
    Z_bg = 0.10 + 0.00004 * (v - 240)                    # background tilted: 90 … 110 mm
    Z_flap = Z_bg - 0.012                                # flap 12 mm above it
    mask = (u < 200 + 0.3 * v)
    Z = np.where(mask, Z_flap, Z_bg)
    d = CAM.disparity_from_depth(Z) + rng.normal(0.0, 0.3, Z.shape)   # SGBM-like noise (px)
    d[rng.random(Z.shape) < 0.05] = np.nan                             # and holes
    plan = plan_retraction(mask, d, CAM)
    assert isinstance(plan, RetractionPlan)
    for name, p in (("CT", plan.p_CT), ("CB", plan.p_CB), ("GP", plan.p_GP)):
        px = getattr(plan, name)
        iu, iv = int(round(px[0])), int(round(px[1]))
        Z_true = (Z_flap if name != "CB" else Z_bg)[iv, iu]
        assert abs(p[2] - Z_true) < 0.5e-3, name                        # depth error < 0.5 mm
        truth = CAM.backproject(px, Z_true)[0]
        assert np.linalg.norm(p - truth) < 0.5e-3, name


@pytest.mark.parametrize("where", ["left", "right", "bottom", "top"])
def test_the_retraction_line_stays_inside_the_cropped_bounds_and_ends_on_them(where):
    m = np.zeros((480, 640), bool)
    {"left": lambda: m.__setitem__((slice(None), slice(0, 260)), True),
     "right": lambda: m.__setitem__((slice(None), slice(380, None)), True),
     "bottom": lambda: m.__setitem__((slice(300, None), slice(None)), True),
     "top": lambda: m.__setitem__((slice(0, 180), slice(None)), True)}[where]()
    plan = plan_retraction(m, two_depth_disparity(m, 0.088, 0.1), CAM)
    s = np.linspace(0.0, plan.retraction_length, 200)
    pts = plan.T_cam_contact[:3, 3] + s[:, None] * plan.direction_cam
    assert in_bounds(CAM.project(pts), plan.bounds_px, tol=1e-6).all()
    b = plan.bounds_px + plan.margin_px * np.array([1, 1, -1, -1])
    on_edge = min(abs(plan.final_px[0] - b[0]), abs(plan.final_px[0] - b[2]),
                  abs(plan.final_px[1] - b[1]), abs(plan.final_px[1] - b[3]))
    assert on_edge < 1e-6
    # the tool moves toward the flap: the final point is closer to CT than the start is
    assert np.linalg.norm(plan.final_px - plan.CT) < np.linalg.norm(plan.approach_px - plan.CT)


def test_no_flap_gives_no_plan_with_the_message():
    mask = np.zeros((480, 640), bool)
    out = plan_retraction(mask, np.full(mask.shape, 40.0), CAM)
    assert isinstance(out, NoPlan) and out.message == NO_FLAP_MESSAGE


def test_flap_behind_the_background_gives_no_plan():
    mask = left_flap()
    out = plan_retraction(mask, two_depth_disparity(mask, 0.12, 0.10), CAM)
    assert isinstance(out, NoPlan) and "not in front" in out.message


@pytest.mark.parametrize("bad, match", [
    (lambda m, d: (m.astype(np.uint8), d), "boolean"),
    (lambda m, d: (m, d[:, :100]), "same shape"),
    (lambda m, d: (m[:, :320], d[:, :320]), "camera"),
])
def test_malformed_input_is_refused(bad, match):
    mask = left_flap()
    m, d = bad(mask, two_depth_disparity(mask, 0.09, 0.1))
    with pytest.raises(ValueError, match=match):
        plan_retraction(m, d, CAM)


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="approach_depth_factor"):
        RetractionConfig(approach_depth_factor=1.1)   # would put the tool behind the flap surface


def test_digest_binds_the_numbers_and_the_plan_is_immutable():
    mask = left_flap()
    d = two_depth_disparity(mask, 0.09, 0.1)
    a, b = plan_retraction(mask, d, CAM), plan_retraction(mask, d.copy(), CAM)
    assert a.digest == b.digest and len(a.digest) == 16
    d2 = d.copy()
    d2[:, 300:] += 0.5                                  # background 0.5 px nearer → another Z_CB
    c = plan_retraction(mask, d2, CAM)
    assert c.digest != a.digest
    m2 = mask.copy()
    m2[0, 250] = True                                   # one more flap pixel
    assert plan_retraction(m2, d, CAM).digest != a.digest
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.digest = "0" * 16
    with pytest.raises(ValueError):
        a.T_cam_final[0, 3] = 1.0                       # arrays are read-only
    assert a.compute_digest() == a.digest


def test_on_a_tilted_background_the_tool_meets_the_background_below_it_not_at_CB(rng):
    """Alg. 1's Z = getQuote(CB) is the background's depth at CB; with a tilted view the background
    below the tool lies elsewhere (here 5 mm nearer at the final position): the plan reads it from the
    plane fitted to the background's disparity, under the approach point and under the final point."""
    v, u = np.mgrid[0:480, 0:640].astype(float)
    k = np.tan(np.radians(12.0))                          # the plane Z = 0.11 + k·X, tilted by 12°

    def plane_Z(uu):
        return 0.11 / (1.0 - k * (uu - CAM.cx) / CAM.fx)

    Z_bg = plane_Z(u)
    mask = u < 280
    Z = np.where(mask, Z_bg - 0.01, Z_bg)
    d = CAM.disparity_from_depth(Z) + rng.normal(0.0, 0.2, Z.shape)
    cfg = RetractionConfig()
    plan = plan_retraction(mask, d, CAM, cfg)
    for T, px in ((plan.T_cam_contact, plan.approach_px), (plan.T_cam_final, plan.final_px)):
        Z_true = plane_Z(px[0])
        assert T[2, 3] == pytest.approx(Z_true - cfg.background_clearance, abs=0.3e-3)
    assert plan.T_cam_final[2, 3] < plan.Z_CB - 0.005             # far from the depth at CB
    s = np.linspace(0.0, plan.retraction_length, 50)               # the line still images inside the bounds
    pts = plan.T_cam_contact[:3, 3] + s[:, None] * plan.direction_cam
    assert in_bounds(CAM.project(pts), plan.bounds_px, tol=1e-6).all()
