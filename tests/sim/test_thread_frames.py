"""Frames of the pybullet thread world for the thread U-Net: ground truth from the bodies' state."""

from __future__ import annotations

import numpy as np
import pytest

from core.sim.thread_images import CURVE_STEP, N_CROSSINGS, ThreadSample
from core.sim.thread_scenes import sample_thread_scene
from core.sim.thread_world_frames import render_thread_frame

SEED = 1_000_003      # held out


@pytest.fixture(scope="module")
def sample() -> ThreadSample:
    return render_thread_frame(SEED)


def test_frame_ground_truth_agrees_with_itself_and_the_scene(sample):
    spec = sample_thread_scene(SEED)
    assert sample.shape == spec.thread.shape and sample.tissue == spec.tissue.kind
    assert sample.length == pytest.approx(spec.thread.length, rel=0.002)     # the chain after settling
    steps = np.linalg.norm(np.diff(sample.curve, axis=0), axis=1)
    assert steps.max() <= CURVE_STEP * 1.001 and steps.sum() == pytest.approx(sample.length, rel=1e-9)
    cam = sample.camera
    for mask, index, tip, right in ((sample.mask_left, sample.index_left, sample.tip_left, False),
                                    (sample.mask_right, sample.index_right, sample.tip_right, True)):
        assert np.array_equal(index >= 0, mask)                                 # an index on every thread pixel
        vs, us = np.nonzero(mask)
        uv = cam.project(sample.curve[index[vs, us]], right=right)
        assert np.hypot(uv[:, 0] - us, uv[:, 1] - vs).max() < 2.5               # …pointing at the curve there
        np.testing.assert_allclose(tip, cam.project(sample.curve[:1], right=right)[0])
        assert mask[int(round(tip[1])), int(round(tip[0]))] or mask[int(round(tip[1])) - 1:int(round(tip[1])) + 2,
                                                                  int(round(tip[0])) - 1:int(round(tip[0])) + 2].any()
    assert sample.crossings.shape == (N_CROSSINGS[sample.shape], 2)
    # normals of the resting surface face the camera
    assert np.all((sample.normals * -sample.curve).sum(1) > 0)
    # the right image sees the thread shifted by the disparity f·b/Z
    d = cam.fx * cam.baseline / sample.curve[:, 2]
    uvl, uvr = cam.project(sample.curve), cam.project(sample.curve, right=True)
    np.testing.assert_allclose(uvl[:, 0] - uvr[:, 0], d, rtol=1e-9)


@pytest.mark.slow
def test_frames_are_deterministic_per_seed(sample):
    again = render_thread_frame(SEED)
    for name in ("left", "right", "mask_left", "mask_right", "curve", "index_left"):
        assert np.array_equal(getattr(sample, name), getattr(again, name)), name
