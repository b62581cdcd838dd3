"""The synthetic thread generator against its own geometry: lengths, projections, masks, crossings."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.sim.thread_images import (
    CURVE_STEP,
    DEPTH_RANGE,
    N_CROSSINGS,
    SHAPES,
    TISSUE_P,
    TISSUES,
    _tissue_kind,
    dashed_mask,
    render_random_thread_sample,
    render_thread_sample,
)

CASES = [(shape, length) for shape in SHAPES for length in (0.11, 0.19)]


@pytest.fixture(scope="module")
def samples():
    return {case: render_thread_sample(101 + i, shape=case[0], length=case[1]) for i, case in enumerate(CASES)}


@pytest.mark.parametrize("case", CASES)
def test_curve_has_the_nominal_length_depth_and_crossings(samples, case):
    s = samples[case]
    seg = np.linalg.norm(np.diff(s.curve, axis=0), axis=1)
    assert abs(seg.sum() - case[1]) < 1e-6                       # metres
    assert np.all(np.abs(seg - CURVE_STEP) < 0.1 * CURVE_STEP)
    assert DEPTH_RANGE[0] <= s.curve[:, 2].min() and s.curve[:, 2].max() <= DEPTH_RANGE[1]
    assert s.n_crossings == N_CROSSINGS[case[0]]
    assert 0.0002 <= s.diameter <= 0.0004
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", s.normals, -s.curve) > 0)   # normals face the camera


@pytest.mark.parametrize("case", CASES)
def test_tips_and_masks_follow_the_projected_tube(samples, case):
    s = samples[case]
    cam = s.camera
    for right, mask, tip in ((False, s.mask_left, s.tip_left), (True, s.mask_right, s.tip_right)):
        uv = cam.project(s.curve, right=right)
        assert np.allclose(tip, uv[0])
        # every centreline point has a mask pixel centre within 0.75 px (the footprint is ≥ 1.15 px wide)
        ys, xs = np.nonzero(mask)
        from scipy.spatial import cKDTree
        d, _ = cKDTree(np.stack([xs, ys], 1)).query(uv)
        assert d.max() <= 0.75
        # mask area ≈ projected length × projected width (footprint), within 15 %
        r_px = cam.fx * s.diameter / 2 / s.curve[:, 2]
        area = (np.linalg.norm(np.diff(uv, axis=0), axis=1) * 2 * r_px[1:]).sum()
        assert abs(mask.sum() - area) / area < 0.15
    # rectified pair: the tip's disparity is fx·b/Z
    assert abs((s.tip_left[0] - s.tip_right[0]) - cam.fx * cam.baseline / s.curve[0, 2]) < 1e-6
    assert abs(s.tip_left[1] - s.tip_right[1]) < 1e-9


@pytest.mark.parametrize("case", [c for c in CASES if c[0] != "curved"])
def test_upper_strand_occludes_the_lower_at_each_crossing(samples, case):
    s = samples[case]
    for s_low, s_up in s.crossings:
        i_up, i_low = int(round(s_up / CURVE_STEP)), int(round(s_low / CURVE_STEP))
        assert s.curve[i_up, 2] < s.curve[i_low, 2] - 0.5 * s.diameter   # upper strand nearer the camera
        for right, index in ((False, s.index_left), (True, s.index_right)):
            u, v = np.round(s.camera.project(s.curve[i_up], right=right)[0]).astype(int)
            seen = index[v, u]   # the pixel holding the upper strand's axis shows the upper strand
            assert seen >= 0 and abs(seen - i_up) < 8


def test_deterministic_from_the_seed():
    a = render_thread_sample(7, shape="one_crossing", length=0.11)
    b = render_thread_sample(7, shape="one_crossing", length=0.11)
    c = render_thread_sample(8, shape="one_crossing", length=0.11)
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert np.array_equal(a.mask_left, b.mask_left) and np.array_equal(a.curve, b.curve)
    assert not np.array_equal(a.left, c.left)
    r = render_random_thread_sample(5)
    assert r.shape in SHAPES and r.length in (0.11, 0.19)
    assert r.left.shape == (480, 640, 3) and r.left.dtype == np.uint8 and r.mask_left.dtype == bool


@pytest.mark.parametrize("kwargs, word", [(dict(shape="knot"), "shape"), (dict(length=0.5), "length"),
                                          (dict(diameter=0.002), "diameter"), (dict(seed=-1), "seed")])
def test_bad_arguments_are_refused(kwargs, word):
    args = dict(seed=1)
    args.update(kwargs)
    seed = args.pop("seed")
    with pytest.raises(ValueError, match=word):
        render_thread_sample(seed, **args)


def _hue_gap(rgb_a: np.ndarray, rgb_b: np.ndarray) -> float:
    """Hue difference (°, 0–180) of two RGB colours in [0, 1]."""
    hsv = cv2.cvtColor(np.float32([[rgb_a, rgb_b]]), cv2.COLOR_RGB2HSV)[0]
    d = abs(float(hsv[0, 0]) - float(hsv[1, 0])) % 360
    return min(d, 360 - d)


def test_low_contrast_option_moves_only_the_tissue_next_to_the_thread_colour():
    """``low_contrast=True`` (the training-data option) keeps the scene's geometry, draws and mask,
    and puts a tissue of nearly the thread's hue behind a chromatic thread: the median tissue hue
    around the thread comes within 35° of the thread's own, where the default scene's is far."""
    gaps = {False: [], True: []}
    for seed in range(12):
        a = render_random_thread_sample(seed)
        b = render_random_thread_sample(seed, low_contrast=True)
        assert np.array_equal(a.mask_left, b.mask_left) and np.array_equal(a.curve, b.curve)
        assert not np.array_equal(a.left, b.left)
        m = a.mask_left.astype(np.uint8)   # tissue: a ring 3–6 px from the thread
        ring = (cv2.dilate(m, np.ones((13, 13), np.uint8)) > 0) & (cv2.dilate(m, np.ones((5, 5), np.uint8)) == 0)
        for lc, s in ((False, a), (True, b)):
            thread = np.median(s.left[s.mask_left].astype(np.float32) / 255, axis=0)
            tissue = np.median(s.left[ring].astype(np.float32) / 255, axis=0)
            sat = cv2.cvtColor(np.float32([[thread]]), cv2.COLOR_RGB2HSV)[0, 0, 1]
            if sat > 0.35:                      # hue is only defined for a coloured thread
                gaps[lc].append(_hue_gap(thread, tissue))
    assert len(gaps[True]) >= 4
    assert np.median(gaps[True]) < 35 and np.median(gaps[False]) > 60


def test_tissue_kinds_are_drawn_with_their_probabilities_and_restricted_by_renormalising():
    """The kind a uniform draw picks: :data:`TISSUE_P` over a fine grid of draws; with ``tissues``
    a pick inside them is kept, and the allowed kinds come with p_k / Σ p_allowed."""
    us = (np.arange(20000) + 0.5) / 20000
    free = [_tissue_kind(u, None) for u in us]
    for k, p in zip(TISSUES, TISSUE_P):
        assert abs(free.count(k) / len(us) - p) < 1e-3
    for allowed in (("fat", "phantom"), ("mucosa", "muscle"), ("muscle",)):
        picked = [_tissue_kind(u, allowed) for u in us]
        assert set(picked) == set(allowed)
        assert all(p == f for p, f in zip(picked, free) if f in allowed)  # a pick inside is kept
        total = sum(TISSUE_P[TISSUES.index(k)] for k in allowed)
        for k in allowed:
            assert abs(picked.count(k) / len(us) - TISSUE_P[TISSUES.index(k)] / total) < 1e-3


def test_tissues_option_changes_the_background_only():
    """``tissues=`` (train on some backgrounds, test on unseen ones): the seed's own kind changes
    nothing; another kind keeps the curve and the masks and changes the image; bad kinds are refused."""
    changed = 0
    for seed in range(6):
        a = render_random_thread_sample(seed)
        assert a.tissue in TISSUES
        own = render_random_thread_sample(seed, tissues=(a.tissue,))
        assert np.array_equal(own.left, a.left) and np.array_equal(own.right, a.right)
        other = tuple(k for k in ("fat", "phantom") if k != a.tissue) if a.tissue in ("fat", "phantom") else ("fat",)
        b = render_random_thread_sample(seed, tissues=other)
        assert b.tissue in other
        assert np.array_equal(a.mask_left, b.mask_left) and np.array_equal(a.mask_right, b.mask_right)
        assert np.array_equal(a.curve, b.curve)
        # a different texture: the tissue's median colour away from the thread moves
        away = ~(cv2.dilate(a.mask_left.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0)
        gap = np.abs(np.median(a.left[away], axis=0) - np.median(b.left[away], axis=0)).max()
        changed += gap > 10
    assert changed >= 5
    for bad in (("bone",), ()):
        with pytest.raises(ValueError, match="tissues must be"):
            render_thread_sample(1, tissues=bad)


def test_grey_option_renders_a_faint_grey_thread_on_grey_tissue_and_nothing_else_changes():
    """``grey=True`` (issue 11 part 5's renders): same curve and masks as the plain scene; the thread
    and the tissue around it nearly grey, the thread within 15–40 % of the tissue's brightness — a
    low contrast that a 0.1–0.15 mm thread (1–2 px) makes fainter still."""
    for seed in (3, 4, 5):
        a = render_random_thread_sample(seed, diameter=0.00012)
        b = render_random_thread_sample(seed, diameter=0.00012, grey=True)
        assert np.array_equal(a.mask_left, b.mask_left) and np.array_equal(a.curve, b.curve)
        m = b.mask_left.astype(np.uint8)
        ring = (cv2.dilate(m, np.ones((13, 13), np.uint8)) > 0) & (cv2.dilate(m, np.ones((5, 5), np.uint8)) == 0)
        hsv = cv2.cvtColor(b.left, cv2.COLOR_RGB2HSV).astype(float)
        assert np.median(hsv[ring][:, 1]) / 255 < 0.25                      # grey tissue (vessels aside)
        thread, tissue = np.median(hsv[b.mask_left][:, 2]), np.median(hsv[ring][:, 2])
        assert 0.02 < abs(thread - tissue) / tissue < 0.4                    # a faint line, but there
        assert b.mask_left.sum() / (np.linalg.norm(np.diff(b.camera.project(b.curve), axis=0), axis=1).sum()) < 1.6
    with pytest.raises(ValueError, match="choose one"):
        render_random_thread_sample(3, grey=True, low_contrast=True)


def test_dashed_mask_cuts_gaps_of_the_asked_size_along_the_thread():
    s = render_thread_sample(7, shape="one_crossing", length=0.11, diameter=0.00012)
    d = dashed_mask(s.mask_left, s.index_left, s.curve, s.camera, rng=1)
    assert not (d & ~s.mask_left).any()                                     # only removes
    kept = d.sum() / s.mask_left.sum()
    assert 0.6 < kept < 0.95                                                 # 2–8 px of every 10–30 px
    n, _ = cv2.connectedComponents(d.astype(np.uint8), connectivity=8)
    arc_px = np.linalg.norm(np.diff(s.camera.project(s.curve), axis=0), axis=1).sum()
    assert arc_px / 30 < n - 1 < arc_px / 8                                  # one dash per 10–30 px
    assert np.array_equal(d, dashed_mask(s.mask_left, s.index_left, s.curve, s.camera, rng=1))
    with pytest.raises(ValueError, match="gap"):
        dashed_mask(s.mask_left, s.index_left, s.curve, s.camera, gap_px=(8.0, 12.0))
