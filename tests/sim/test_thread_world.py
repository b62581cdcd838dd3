"""The thread as a physical body: it rests, it is rendered as it lies, the jaws hold it only when
they enclose it, pulling moves it, opening lets it go — and the thread frames' ground truth.

Grasps are scripted from the truth (the chain's own centreline through the true hand-eye): the
grasp pose of paper 002 eq. 10–19 (core.planning.thread_grasp) for the point 25 mm from the
cut tip, reached from 15 mm back along the jaws, then moved by the offsets under test.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry.polyline import self_crossings
from core.geometry.se3 import inv_T, transform_points
from core.planning.thread_grasp import grasp_pose
from core.sim.render import StereoRenderer
from core.sim.thread_body import tissue_height
from core.sim.thread_images import N_CROSSINGS
from core.sim.thread_scenes import T_tip_from_e
from core.sim.world import World

SCENE = "thread-110-one-crossing"


def _length(P: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())


def _approach(world: World, lateral: float = 0.0, above: float = 0.0):
    """Open the jaws and bring them to the grasp pose of the true thread, moved by ``lateral``
    (m, along eX: across the thread) and ``above`` (m, back along the jaws); returns the pose
    (base frame) and the grasp frame's axes r1 (eX), r2 (eY) in the base frame."""
    g = grasp_pose(world.thread_points_cam(), T_r_c=inv_T(world.T_cam_psm_base_true()))
    T_e = g.T_r_e.copy()
    r1, r2 = T_e[:3, 0].copy(), T_e[:3, 1].copy()
    T_e[:3, 3] += lateral * r1 - above * r2
    T = T_tip_from_e(T_e)
    pre = T.copy()
    pre[:3, 3] -= 0.015 * r2
    world.psm.jaw.open(np.radians(60))
    world.psm.move_cp(pre, speed=0.04).wait(5.0)
    world.psm.move_cp(T, speed=0.02).wait(5.0)
    return T, r1, r2


@pytest.fixture(scope="module")
def settled():
    """The scene after one simulated second: (world, joint points before, after)."""
    w = World.from_scene(SCENE, seed=0)
    p0 = w.thread_points()
    w.step(200)
    yield w, p0, w.thread_points()
    w.close()


def test_thread_rests_keeps_its_length_and_crossing_and_falls_asleep(settled):
    w, p0, p1 = settled
    th = w.spec.thread
    assert w.thread.sleeping()                                           # at rest: no cost to step
    assert np.abs(p1 - p0).max() < 3e-4                                  # settled where it was laid
    assert _length(p1) == pytest.approx(th.length, rel=0.01)
    assert _length(p1) == pytest.approx(th.length, rel=0.001)
    z = p1[:, 2] - tissue_height(w.spec.tissue, p1[:, 0], p1[:, 1])[0]
    assert np.median(z) == pytest.approx(th.diameter / 2, abs=0.1e-3)    # lying on the tissue
    uv = w.camera_true.project(w.thread_points_cam())
    cr = self_crossings(uv)
    assert len(cr) == N_CROSSINGS[th.shape] == 1
    i, ti, j, tj = cr[0]
    Pc = w.thread_points_cam()
    za, zb = Pc[i, 2] + ti * (Pc[i + 1, 2] - Pc[i, 2]), Pc[j, 2] + tj * (Pc[j + 1, 2] - Pc[j, 2])
    assert abs(za - zb) == pytest.approx(th.diameter, rel=0.1)           # one strand rests on the other
    assert (za < zb) == (th.over[0] == 0)                                # and the scene's upper one is on top


def test_masks_are_where_the_body_is(settled):
    w = settled[0]
    r = StereoRenderer(w.spec, visuals=w.visuals())
    lab = r.render_labelled(w.snapshot())
    r.close()
    f = lab.frame
    P = w.thread_points_cam()
    dense = np.concatenate([np.linspace(a, b, 20, endpoint=False) for a, b in zip(P[:-1], P[1:])])
    for mask, right in ((f.mask("thread"), False), (lab.segmentation_right == f.labels["thread"], True)):
        uv = w.camera_true.project(dense, right=right)
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        assert mask[v, u].mean() > 0.97                                  # the centreline is thread
        vs, us = np.nonzero(mask)
        d = np.sqrt(((us[:, None] - uv[None, :, 0]) ** 2 + (vs[:, None] - uv[None, :, 1]) ** 2).min(axis=1))
        assert d.max() < 2.5                                               # and nothing else is
        length_px = np.linalg.norm(np.diff(uv, axis=0), axis=1).sum()
        width_px = 2 * w.camera_true.fx * w.spec.thread.diameter / 2 / dense[:, 2].mean()
        assert length_px * (width_px - 1.0) < mask.sum() < length_px * (width_px + 1.5)
    assert np.isfinite(f.depth[f.mask("thread")]).all()


def test_same_scene_and_seed_render_identically_and_seeds_differ():
    frames = []
    for seed in (4, 4, 5):
        with World.from_scene(SCENE, seed=seed) as w:
            w.step(20)
            frames.append((w.render() if seed == 4 else None, w.thread_points()))
    (a, pa), (b, pb_), (_, pc) = frames
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert np.array_equal(a.segmentation, b.segmentation) and np.array_equal(pa, pb_)
    assert not np.array_equal(pa, pc)                                     # the trial lays the thread anew


@pytest.mark.slow
def test_closed_jaws_hold_the_thread_pulling_moves_it_and_opening_lets_go():
    with World.from_scene(SCENE, seed=1) as w:
        T, r1, r2 = _approach(w)
        before = w.thread_points()
        w.psm.jaw.close().wait(1.0)
        assert w.grasp.holding and [e.kind for e in w.grasp.events] == ["grasp"]
        k = w.grasp.held_link
        s_held = (k + 0.5) * w.thread.link_length
        assert s_held == pytest.approx(0.025, abs=0.003)                 # the link at the grasp point
        lift = T.copy()
        lift[:3, 3] -= 0.02 * r2                                          # pull up 20 mm (Alg. 2 action 2)
        w.psm.move_cp(lift, speed=0.01).wait(5.0)
        side = lift.copy()
        side[:3, 3] -= 0.03 * r1                                          # transverse 30 mm
        w.psm.move_cp(side, speed=0.01).wait(5.0)
        after = w.thread_points()
        moved = np.linalg.norm(after - before, axis=1)
        tool = np.hypot(0.02, 0.03)
        assert moved[k] == pytest.approx(tool, rel=0.1)                   # the held part follows the jaws
        assert moved[k + 5] > 0.5 * tool                                  # its neighbours follow through the chain
        assert moved[-1] < 1e-3 and np.median(moved[len(moved) // 2:]) < 0.2 * tool   # far away: much less
        assert _length(after) == pytest.approx(w.spec.thread.length, rel=0.01)
        w.psm.jaw.open(np.radians(40)).wait(1.0)
        assert not w.grasp.holding and [e.kind for e in w.grasp.events] == ["grasp", "release"]
        w.step(400)
        dropped = w.thread_points()
        z = dropped[:, 2] - tissue_height(w.spec.tissue, dropped[:, 0], dropped[:, 1])[0]
        assert np.percentile(z, 90) < 2e-3                                # it fell back onto the tissue
        assert w.thread.sleeping()


@pytest.mark.parametrize("lateral, above", [(0.0, 0.0025), (0.003, 0.0), (-0.003, 0.0)])
def test_a_grasp_above_or_beside_the_thread_misses(lateral, above):
    """Paper 002's tips 2–3 mm above the thread (depth error) or 3 mm to its side (lateral)."""
    with World.from_scene(SCENE, seed=1) as w:
        T, r1, r2 = _approach(w, lateral=lateral, above=above + 0.00475)   # tips `above` over the thread
        before = w.thread_points()
        w.psm.jaw.close().wait(1.0)
        assert not w.grasp.holding and [e.kind for e in w.grasp.events] == ["miss"]
        lift = T.copy()
        lift[:3, 3] -= 0.02 * r2
        w.psm.move_cp(lift, speed=0.02).wait(3.0)
        assert np.abs(w.thread_points() - before).max() < 5e-4            # nothing was picked up


def test_a_grasp_half_a_millimetre_off_still_holds_and_closed_jaws_pushed_on_it_do_not():
    with World.from_scene(SCENE, seed=1) as w:
        _approach(w, lateral=0.0005)
        w.psm.jaw.close().wait(1.0)
        assert w.grasp.holding
    with World.from_scene(SCENE, seed=1) as w:
        T, r1, r2 = _approach(w, above=0.01)
        w.psm.jaw.close().wait(1.0)                                       # closed 10 mm back along the jaws
        w.psm.move_cp(_moved(T, 0.01 * r2), speed=0.02).wait(3.0)        # then pushed down onto the thread
        assert not w.grasp.holding and [e.kind for e in w.grasp.events] == ["miss"]


def _moved(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += d
    return out


def test_world_calibration_error_is_the_scene_setting_and_e3_follows_from_the_bodies():
    from core.sim.calibration import draw_calibration_error, perceived_point, perfect_perception_e3

    with World.from_scene(SCENE, seed=6) as w:
        err = draw_calibration_error(w.spec)
        assert w.spec.calibration.trial == 6
        np.testing.assert_allclose(w.psm.T_cam_base_estimate, err.delta @ w.T_cam_psm_base_true(), atol=1e-12)
        assert w.camera != w.camera_true and w.camera == err.perceived_camera(w.camera_true)
        w.step(60)
        assert w.render().camera == w.camera                               # perception is given the estimate
        X = w.true_grasp_point()
        e3 = w.grasp_point_error(perceived_point(X, w.camera_true, w.camera)[0])
        assert e3 == pytest.approx(perfect_perception_e3(w.spec, 6), abs=3e-4)   # from the bodies ≈ as laid out
        assert w.grasp_point_error(X) == pytest.approx(np.linalg.norm(
            transform_points(inv_T(err.delta), X[None])[0] - X), abs=1e-9)
