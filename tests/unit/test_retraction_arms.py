"""Which PSM retracts (issue 16): predicted from kinematics and camera model, on synthetic flaps with
the flap scenes' two PSMs (their true registrations), with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry.camera import StereoCameraModel
from core.geometry.se3 import inv_T
from core.perception.background import background_plane, plane_disparity
from core.planning.retraction import NoPlan, RetractionPlan, plan_retraction, with_arm
from core.planning.retraction_arms import ArmModel, choose_arm, predicted_flap_after, tool_silhouette
from core.sim.scenes import load_scene

CAM = StereoCameraModel(width=640, height=480, fx=863.0, fy=863.0, cx=319.5, cy=239.5, baseline=0.005)


def arms(scene: str = "flap-left") -> list[ArmModel]:
    spec = load_scene(scene)
    T_cam_world = inv_T(spec.T_world_cam())
    return [ArmModel(name=n, T_cam_base=T_cam_world @ p.T_world_base(), q=np.asarray(p.q_home))
            for n, p in spec.psms.items()]


def flat_plan(where: str) -> RetractionPlan:
    """A flap over 45 % of the view from ``where``, 10 mm above a background 120 mm away."""
    m = np.zeros((480, 640), bool)
    if where == "left":
        m[:, :288] = True
    elif where == "right":
        m[:, 352:] = True
    else:
        m[264:, :] = True
    d = CAM.disparity_from_depth(np.where(m, 0.110, 0.120))
    plan = plan_retraction(m, d, CAM)
    assert isinstance(plan, RetractionPlan)
    return plan


@pytest.mark.parametrize("where, arm", [("left", "psm1"), ("right", "psm2")])
def test_the_arm_on_the_flap_side_is_chosen_because_the_other_would_cover_the_roi(where, arm):
    """Pushing a flap toward the border on the far side of a PSM leaves its shaft across the view
    (issue 16: flap-right with psm1 alone kept +2.9 pp of the ROI)."""
    choice = choose_arm(arms(), flat_plan(where), CAM)
    assert choice.arm == arm
    chosen, other = choice.prediction(), next(p for p in choice.predictions if p.arm != arm)
    assert chosen.reachable and other.reachable
    assert chosen.tool_roi_fraction < 0.02 and other.tool_roi_fraction > 0.25
    assert chosen.visible_roi > other.visible_roi + 0.2
    assert chosen.visible_whole > 0.85                    # the flap slides out, little of the tool in view
    assert arm in choice.reason and "ROI" in choice.reason


def test_the_plan_carries_the_choice_in_its_digest_dict_and_view():
    plan = flat_plan("right")
    chosen = with_arm(plan, arms())
    assert chosen.arm == "psm2" and chosen.digest != plan.digest
    d = chosen.to_dict()
    assert d["arm"] == "psm2" and {p["arm"] for p in d["arm_choice"]["predictions"]} == {"psm1", "psm2"}
    view = chosen.view()
    labels = [f.label for f in view.figures]
    for arm in ("psm1", "psm2"):
        assert any(lab.startswith("predicted visible background at the end, central ROI, " + arm) for lab in labels)
    assert any(lab.startswith("arm: psm2") for lab in labels)
    tool = view.get("tool_final")
    assert tool is not None and tool.array.any()
    # one arm only (a rig with psm1 alone): chosen, and said so
    single = with_arm(plan, arms()[:1])
    assert single.arm == "psm1" and "only PSM" in single.arm_choice.reason


def test_no_reachable_arm_gives_no_plan_saying_why():
    a = arms()
    far = [ArmModel(name=x.name, T_cam_base=x.T_cam_base @ np.array(
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1.0]]), q=x.q) for x in a]   # RCMs 0.5 m away
    out = with_arm(flat_plan("left"), far)
    assert isinstance(out, NoPlan) and "no PSM can reach" in out.message and "psm2" in out.message


def test_silhouette_of_a_shaft_is_where_the_projection_of_its_axis_is():
    """The shaft's silhouette contains the projection of its axis points and has about the projected
    diameter across it."""
    a = arms()[0]
    q = np.array([0.0, 0.0, 0.16, 0.0, 0.0, 0.0])            # straight in, toward the scene centre
    mask = tool_silhouette(CAM, a.T_cam_base, q)
    from core.robots.psm import SHAFT_RADIUS, PSMKinematics

    F = PSMKinematics().chain.frames(q)
    T3 = a.T_cam_base @ F[2]
    for z in (0.30, 0.33, 0.36):                               # along the shaft, in front of its end
        p = (T3 @ np.array([0.0, 0.0, z, 1.0]))[:3]
        u, v = CAM.project(p[None])[0]
        if 0 <= u < 640 and 0 <= v < 480:
            assert mask[int(v), int(u)]
            width = mask[int(v)].sum()
            expected = 2 * SHAFT_RADIUS * CAM.fx / p[2]
            assert width >= 0.8 * expected
    assert not mask[:, 400:].any()                            # psm1 enters from the left


def test_predicted_flap_after_is_the_mask_carried_with_its_edge():
    m = np.zeros((480, 640), bool)
    m[:, :300] = True
    moved = predicted_flap_after(m, np.array([299.5, 240.0]), np.array([60.0, 240.0]))
    cols = np.nonzero(moved.any(axis=0))[0]
    assert cols.min() == 0 and abs(cols.max() - 60) <= 1


def test_background_plane_recovers_a_tilted_plane_through_noise_and_outliers(rng):
    v, u = np.mgrid[0:480, 0:640].astype(float)
    truth = np.array([0.004, -0.006, 36.0])
    d = truth[0] * u + truth[1] * v + truth[2] + rng.normal(0.0, 0.3, u.shape)
    flap = u < 250
    d[flap] += 3.0                                             # the flap, 1 cm nearer
    d[rng.random(u.shape) < 0.05] = np.nan
    miss = (u > 250) & (u < 290)                               # part of the flap the mask missed: outliers
    d[miss] = truth[0] * u[miss] + truth[1] * v[miss] + truth[2] + 3.0
    coef = background_plane(d, ~flap)
    probe = np.array([[100.0, 50.0], [600.0, 450.0]])
    exact = truth[0] * probe[:, 0] + truth[1] * probe[:, 1] + truth[2]
    np.testing.assert_allclose(plane_disparity(coef, probe), exact, atol=0.05)
    assert background_plane(d, np.zeros_like(flap)) is None    # no background: no plane
