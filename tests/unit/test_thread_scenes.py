"""Thread scenes as data: the scene format (rigs and objects), the seeded sampler, the thread's
rest shape on the tissue, and the calibration error model against paper 002's E3 (Table IV)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.geometry.polyline import self_crossings
from core.geometry.se3 import inv_T, transform_points
from core.sim.calibration import (
    draw_calibration_error,
    e3_statistics,
    perceived_point,
    perfect_perception_e3,
    true_grasp_point_cam,
)
from core.sim.render import camera_model
from core.sim.scenes import CalibrationSpec, SceneSpec, TissueSpec, list_scenes, load_scene
from core.sim.thread_body import path_crossings, thread_rest_points, tissue_height, tissue_normal
from core.sim.thread_images import N_CROSSINGS, TISSUES
from core.sim.thread_scenes import SCENE_FILES, sample_thread_scene, trial_poses_reachable

THREAD_SCENES = sorted(SCENE_FILES)


def _rest_cam(spec: SceneSpec) -> np.ndarray:
    return transform_points(inv_T(spec.T_world_cam()), thread_rest_points(spec.thread, spec.tissue))


def _image_crossings(spec: SceneSpec) -> int:
    return len(self_crossings(camera_model(spec).project(_rest_cam(spec))))


def test_scene_files_name_task_robots_and_objects():
    names = list_scenes()
    assert set(THREAD_SCENES) <= set(names) and len(THREAD_SCENES) >= 6
    seen = set()
    for name in THREAD_SCENES:
        spec = load_scene(name)
        assert spec.task == "thread-grasp" and spec.robots == ("psm1", "ecm") and spec.kind == "thread"
        assert spec.flap is None and spec.thread is not None and spec.tissue.kind in TISSUES
        assert spec.camera.fx == 860.0 and spec.camera.baseline == 0.005
        assert 0.0002 <= spec.thread.diameter <= 0.0004
        assert SceneSpec.from_dict(spec.to_dict()) == spec
        assert _image_crossings(spec) == N_CROSSINGS[spec.thread.shape]
        seen.add((spec.thread.length, spec.thread.shape))
    assert {0.11, 0.19} == {length for length, _ in seen}
    assert {"curved", "one_crossing", "two_crossings"} == {shape for _, shape in seen}
    for name in ("flap-left", "flap-right", "flap-bottom"):
        spec = load_scene(name)
        assert spec.task == "retraction" and spec.robots == ("psm1", "psm2", "ecm") and spec.kind == "flap"


def test_bad_scenes_are_refused_with_the_reason():
    good = load_scene("thread-110-curved").to_dict()
    cases = [
        (dict(task="knitting"), "task"),
        (dict(robots=["psm1", "ecm", "psm9"]), "robots"),
        (dict(tissue=None), "tissue"),
        (dict(flap=load_scene("flap-left").to_dict()["flap"]), "not both"),
        (dict(task="suturing", thread=None), "neither a 'flap' nor a 'thread'"),
        (dict(robots=["psm1", "psm2", "ecm"]), "'psm2' section"),
        (dict(task="retraction"), "flap"),
    ]
    for change, reason in cases:
        d = {**good, **change}
        d = {k: v for k, v in d.items() if v is not None}
        with pytest.raises(ValueError, match=reason):
            SceneSpec.from_dict(d)
    for field, value, reason in (("length", 0.5, "length"), ("diameter", 0.002, "diameter"),
                                 ("shape", "knot", "shape"), ("over", [2], "over")):
        d = {**good, "thread": {**good["thread"], field: value}}
        with pytest.raises(ValueError, match=reason):
            SceneSpec.from_dict(d)
    d = {**good, "thread": {**good["thread"], "path_xy": good["thread"]["path_xy"][:20]}}
    with pytest.raises(ValueError, match="shorter"):
        SceneSpec.from_dict(d)
    with pytest.raises(ValueError, match="tissue.kind"):
        TissueSpec(kind="liver")
    with pytest.raises(ValueError, match="depth_mm"):
        CalibrationSpec(depth_mm=(5.0, 1.0))


def test_world_refuses_robots_it_does_not_build():
    from core.sim.world import World

    spec = replace(load_scene("thread-110-curved"), robots=("psm1", "ecm", "raven_left"))
    with pytest.raises(ValueError, match="builds"):
        World(spec)
    spec = replace(load_scene("flap-left"), robots=("psm2", "ecm"), psm2=load_scene("flap-left").psm2)
    with pytest.raises(ValueError, match="psm1"):
        World(spec)


def test_rest_shape_is_the_thread_length_on_the_tissue_with_strands_resting_on_each_other():
    spec = load_scene("thread-190-two-crossings")
    th, tis = spec.thread, spec.tissue
    P = thread_rest_points(th, tis)
    chords = np.linalg.norm(np.diff(P, axis=0), axis=1)
    np.testing.assert_allclose(chords, th.length / (len(P) - 1), rtol=1e-9)
    assert chords.sum() == pytest.approx(th.length, abs=1e-9)
    r = th.diameter / 2
    n = tissue_normal(tis, P[:, 0], P[:, 1])
    height = (P[:, 2] - tissue_height(tis, P[:, 0], P[:, 1])[0]) * n[:, 2]       # ≈ along the normal
    lifted = height > 1.5 * r
    assert np.all(height > 0.9 * r)                                 # nowhere below its resting height
    assert 0.0 < lifted.mean() < 0.2                                # only the upper passes are lifted
    crossings = path_crossings(th.path_xy)
    assert len(crossings) == 2 and len(th.over) == 2
    for (sa, sb), o in zip(crossings, th.over):
        s_up = sa if o == 0 else sb
        k = int(round(s_up / (th.length / (len(P) - 1))))
        assert height[k] == pytest.approx(3 * r, rel=0.05)           # one diameter above the lower strand


def test_sample_thread_scene_is_seeded_varied_and_laid_out_for_the_grasp():
    assert sample_thread_scene(7) == sample_thread_scene(7)
    specs = [sample_thread_scene(s) for s in range(12)]
    assert len({s.thread.path_xy for s in specs}) == 12
    assert {s.thread.shape for s in specs} == {"curved", "one_crossing", "two_crossings"}
    assert {s.thread.length for s in specs} == {0.11, 0.19}
    assert len({s.tissue.kind for s in specs}) >= 3
    for s in specs:
        P = _rest_cam(s)
        assert 0.06 <= P[:, 2].min() and P[:, 2].max() <= 0.15
        cam = camera_model(s)
        for right in (False, True):
            uv = cam.project(P, right=right)
            assert uv.min() >= 16 and uv[:, 0].max() <= cam.width - 16 and uv[:, 1].max() <= cam.height - 16
        assert _image_crossings(s) == N_CROSSINGS[s.thread.shape]
        assert trial_poses_reachable(s)
        assert s.task == "thread-grasp" and s.calibration == CalibrationSpec()
    with pytest.raises(ValueError, match="190 mm"):
        sample_thread_scene(3, shape="two_crossings", length=0.11)
    with pytest.raises(ValueError):
        sample_thread_scene(-1)


def test_calibration_error_is_seeded_and_exact_calibration_gives_no_error():
    spec = load_scene("thread-110-one-crossing")
    a, b = draw_calibration_error(spec, 3), draw_calibration_error(spec, 3)
    assert np.array_equal(a.delta, b.delta) and a.focal_scale == b.focal_scale
    assert not np.array_equal(a.delta, draw_calibration_error(spec, 4).delta)
    exact = replace(spec, calibration=CalibrationSpec.exact())
    assert perfect_perception_e3(exact, 3) == pytest.approx(0.0, abs=1e-9)
    # a perfect perception with the perceived model: depth error only from the focal term
    true = camera_model(spec)
    X = true_grasp_point_cam(spec)
    Xp = perceived_point(X, true, a.perceived_camera(true))[0]
    assert Xp[2] / X[2] == pytest.approx(a.focal_scale * a.baseline_scale, rel=1e-9)


def test_e3_of_a_perfect_perception_is_the_papers_over_200_trials():
    """Paper 002 Table IV: E3 mean 7.22 mm, 26.5 % of grasps above 10 mm, all ≤ 11.8 mm."""
    spec = load_scene("thread-190-one-crossing")
    v = np.array([perfect_perception_e3(spec, t) for t in range(200)]) * 1e3
    assert 6.5 <= v.mean() <= 8.0, v.mean()
    assert 0.18 <= (v > 10).mean() <= 0.34, (v > 10).mean()
    assert v.max() <= 14.0 and v.min() >= 0.3


@pytest.mark.slow
def test_e3_over_200_sampled_scenes():
    st = e3_statistics(range(200))
    assert 6.5 <= st["mean_mm"] <= 8.0 and 0.18 <= st["share_above_10mm"] <= 0.34, st
