"""The retraction rig with two PSMs (issue 16), the instrument's predicted silhouette against the
renderer's, the paper's green checkerboard and its HSV filter against ground truth, flap-free worlds."""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry.se3 import inv_T
from core.metrics.visibility import hsv_green, mask_agreement, visible_background
from core.planning.retraction_arms import tool_silhouette
from core.sim.bodies import PSM_BODIES, psm_link_poses, rest_state
from core.sim.render import StereoRenderer
from core.sim.scenes import CHECKER_SQUARES, load_scene, replace, sample_retraction_scene
from core.sim.textures import checkerboard_truth
from core.sim.world import World
from core.tasks.retraction import clear_view


def test_the_flap_rig_has_two_psms_parked_outside_the_view_with_their_own_hand_eye_errors():
    spec = load_scene("flap-right")
    assert spec.robots == ("psm1", "psm2", "ecm") and spec.psm2.rcm[0] > 0 > spec.psm.rcm[0]
    with World.from_scene(spec, seed=3) as w:
        assert list(w.robots) == ["psm1", "psm2", "ecm"]
        frame = w.render()
        assert not frame.mask("tool").any()                     # both parked outside the view
        e1, e2 = (r.handeye_error for r in (w.psm, w.psm2))
        assert np.abs(e1 - e2).max() > 1e-4                       # each its own calibration error
        for arm in (w.psm, w.psm2):
            assert 1.0 <= np.linalg.norm(arm.handeye_error[:3, 3]) * 1e3 <= 2.0
        snap = w.snapshot()
        assert set(snap.joints) == {"psm1", "psm2", "ecm"} and "psm2/shaft" in snap.link_poses
        # psm2 moves on its own command; psm1 holds
        q1 = w.psm.measured_jp().copy()
        q2 = w.psm2.measured_jp().copy()
        target = q2 + np.array([0.0, 0.0, 0.02, 0.0, 0.0, 0.0])
        w.psm2.move_jp(target).wait(2.0)
        np.testing.assert_allclose(w.psm2.measured_jp(), target, atol=1e-3)
        np.testing.assert_allclose(w.psm.measured_jp(), q1, atol=1e-6)


@pytest.mark.parametrize("robot, q", [("psm1", (0.25, 0.1, 0.155, 0.3, 0.4, -0.3)),
                                      ("psm2", (-0.3, -0.05, 0.15, -1.0, -0.5, 0.6)),
                                      ("psm1", (0.35, -0.1, 0.17, 2.0, 0.7, 0.2))])
def test_the_predicted_instrument_silhouette_is_the_rendered_one(robot, q):
    """The arm choice's prediction (kinematics + camera model, no renderer) against the renderer's
    ground-truth tool segmentation for the same joints and jaw: nothing predicted where no tool is
    drawn (precision ≥ 0.99), and ≥ 80 % of the drawn tool predicted — pybullet draws its visual
    cylinders about 1 mm fatter than their radius (see core.sim.bodies.tube_mesh), the predicted
    shaft is the instrument's true 4.2 mm radius."""
    spec = load_scene("flap-left")
    placement = spec.psms[robot]
    state = rest_state(spec)
    poses = {k: v for k, v in state.link_poses.items() if k.split("/")[0] not in PSM_BODIES.values()}
    poses.update(psm_link_poses(placement.T_world_base(), np.array(q), np.radians(60.0), PSM_BODIES[robot]))
    r = StereoRenderer(spec)
    try:
        frame = r.render(state.replace_poses(poses))
    finally:
        r.close()
    truth = frame.mask("tool")
    assert truth.mean() > 0.01
    T_cam_base = inv_T(spec.T_world_cam()) @ placement.T_world_base()
    pred = tool_silhouette(frame.camera, T_cam_base, np.array(q))
    assert (pred & truth).sum() / pred.sum() >= 0.99
    assert (pred & truth).sum() / truth.sum() >= 0.8


def test_the_hsv_filter_on_the_checkerboard_agrees_with_the_ground_truth():
    """Paper 003's instrument: green squares seen by the HSV filter on the left image against the
    ground truth of the green squares seen (segmentation + the board's geometry), on a flap scene and
    on a tilted, rolled randomised one with the tool in view; its visible-background fraction within
    2.5 pp of the ground truth's (it samples the view on the green squares only: an occluder's edge
    covers more green than not, or less, by up to a square's worth along it)."""
    specs = [replace(load_scene("flap-left"), checkerboard=True),
             sample_retraction_scene(np.random.default_rng(40007), checkerboard=True)]
    for spec in specs:
        r = StereoRenderer(spec)
        try:
            state = rest_state(spec)
            q = np.array([0.3, 0.05, 0.16, 0.0, 0.5, 0.0])
            poses = dict(state.link_poses)
            poses.update(psm_link_poses(spec.psm.T_world_base(), q, 1.0))
            frame = r.render(state.replace_poses(poses))
            reference = r.render(clear_view(state.replace_poses(poses)))
        finally:
            r.close()
        truth = checkerboard_truth(frame, spec.background_size, CHECKER_SQUARES)
        seen = hsv_green(frame.left)
        assert frame.mask("tool").any() and truth.mean() > 0.15
        assert mask_agreement(seen, truth)["iou"] >= 0.9
        hsv = visible_background(seen, hsv_green(reference.left))
        gt = visible_background(frame.mask("background"), reference.mask("background"))
        assert abs(hsv.whole - gt.whole) < 0.025 and abs(hsv.roi - gt.roi) < 0.025


def test_a_world_without_a_flap_builds_renders_and_steps():
    spec = replace(load_scene("flap-left"), name="no-flap", flap=None)
    with World.from_scene(spec, seed=1) as w:
        w.step(20)
        frame = w.render()
        assert frame.mask("background").all() and "flap/seg0" not in w.snapshot().link_poses
