"""3D thread from two pixel sequences (paper 002 eq. 4–9, Alg. 1) against ground-truth lengths."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.perception.thread3d import (
    SequenceMismatch,
    SSPConfig,
    clustering_weight,
    reconstruct,
    reconstruct_naive,
    triangulate,
)
from core.perception.thread_trace import trace_stereo
from tests.unit._thread_curves import CAMERA, arc_length, draw_mask, synth_curve


def _projected_sequence(P: np.ndarray, right: bool) -> np.ndarray:
    """The exact projected centre line resampled every pixel of its image length."""
    uv = CAMERA.project(P, right=right)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], int(round(s[-1])) + 1)
    return np.stack([np.interp(t, s, uv[:, 0]), np.interp(t, s, uv[:, 1])], axis=1)


def test_triangulation_inverts_the_projection():
    rng = np.random.default_rng(0)
    X = np.stack([rng.uniform(-0.03, 0.03, 50), rng.uniform(-0.02, 0.02, 50), rng.uniform(0.06, 0.15, 50)], axis=1)
    Y = triangulate(CAMERA, CAMERA.project(X), CAMERA.project(X, right=True))
    assert np.abs(Y - X).max() < 1e-9


def test_clustering_weight_makes_crowded_candidates_cheaper():
    w = clustering_weight(np.array([0, 1, 10, 100]))
    assert w[0] == 1.0 and np.all(np.diff(w) < 0) and np.all(w > 0)
    with pytest.raises(ValueError):
        clustering_weight(np.array([-1]))


@pytest.mark.parametrize("shape", ["curved", "one_crossing", "two_crossings"])
def test_exact_sequences_give_the_true_shape(shape):
    P, _, _ = synth_curve(3, shape, 0.19)
    L, R = _projected_sequence(P, False), _projected_sequence(P, True)
    exact = reconstruct(CAMERA, L, R, SSPConfig(n_samples=1, sigma=0.0, TS=0.006))   # aligned pairs alone
    assert abs(exact.length - arc_length(P)) < 0.0008                  # < 0.8 mm on ~190 mm
    d = np.min(np.linalg.norm(exact.points[:, None, :] - P[None, ::2, :], axis=2), axis=1)
    assert np.percentile(d, 95) < 0.0002 and d.max() < 0.0008
    assert np.linalg.norm(exact.points[0] - P[0]) < 0.0005             # ordered from the tip
    # SSP's nine sampled pairings per key point, and the shortest path through them, cost a little
    # on perfect input (the path prefers depth-wise straighter candidates)
    T = reconstruct(CAMERA, L, R)
    assert abs(T.length - arc_length(P)) < 0.0012
    d = np.min(np.linalg.norm(T.points[:, None, :] - P[None, ::2, :], axis=2), axis=1)
    assert np.median(d) < 0.0008


def test_ssp_beats_the_naive_same_index_pairing_on_traced_masks():
    errs, naive = [], []
    for shape, length, seed in [("curved", 0.11, 1), ("curved", 0.19, 2), ("one_crossing", 0.11, 1),
                                ("one_crossing", 0.19, 1), ("two_crossings", 0.11, 0), ("two_crossings", 0.19, 0)]:
        P, thick, _ = synth_curve(seed, shape, length)
        left, right = trace_stereo(draw_mask(P, thick), draw_mask(P, thick, right=True),
                                   CAMERA.project(P[:1])[0], camera=CAMERA)
        errs.append(abs(reconstruct(CAMERA, left.pixels, right.pixels).length - arc_length(P)))
        naive.append(abs(reconstruct_naive(CAMERA, left.pixels, right.pixels).length - arc_length(P)))
    assert np.mean(errs) < 0.0012 and max(errs) < 0.0025               # mm-level on 110–190 mm threads
    assert np.mean(naive) > 5 * np.mean(errs)


def test_h7_held_out_samples_meet_the_issue_target():
    """One held-out rendered sample per class (ground-truth masks): mean 3D length error ≤ 1 mm."""
    from core.sim.thread_images import HELD_OUT_SEED_START, render_thread_sample

    errs = []
    for shape in ("curved", "one_crossing", "two_crossings"):
        for length in (0.11, 0.19):
            s = render_thread_sample(HELD_OUT_SEED_START + 900, shape=shape, length=length)
            left, right = trace_stereo(s.mask_left, s.mask_right, s.tip_left + np.array([5.0, 5.0]), camera=s.camera)
            errs.append(abs(reconstruct(s.camera, left.pixels, right.pixels).length - s.length))
    assert np.mean(errs) <= 0.001 and max(errs) < 0.0025, np.round(np.array(errs) * 1e3, 2)


def test_epipolar_alignment_beats_the_literal_same_index_when_lengths_differ():
    P, thick, _ = synth_curve(0, "curved", 0.11)
    left, right = trace_stereo(draw_mask(P, thick), draw_mask(P, thick, right=True), CAMERA.project(P[:1])[0],
                               camera=CAMERA)
    assert left.S != right.S
    epi = abs(reconstruct(CAMERA, left.pixels, right.pixels).length - arc_length(P))
    lit = abs(reconstruct(CAMERA, left.pixels, right.pixels, SSPConfig(align="index")).length - arc_length(P))
    assert epi < 0.5 * lit


def test_reconstruction_is_deterministic_in_its_seed():
    P, thick, _ = synth_curve(1, "one_crossing", 0.11)
    L, R = _projected_sequence(P, False), _projected_sequence(P, True)
    a = reconstruct(CAMERA, L, R, rng=7)
    b = reconstruct(CAMERA, L, R, rng=np.random.default_rng(7))
    assert np.array_equal(a.points, b.points)


def test_mismatched_or_bad_sequences_are_refused():
    P, _, _ = synth_curve(0, "curved", 0.11)
    L, R = _projected_sequence(P, False), _projected_sequence(P, True)
    with pytest.raises(SequenceMismatch, match=r"\|S_l − S_r\|"):
        reconstruct(CAMERA, L, R[: int(0.8 * len(R))])
    with pytest.raises(SequenceMismatch):
        reconstruct_naive(CAMERA, L[: len(L) // 2], R)
    assert issubclass(SequenceMismatch, ValueError)
    with pytest.raises(ValueError, match="S×2"):
        reconstruct(CAMERA, L[:, :1], R)
    with pytest.raises(ValueError, match="non-finite"):
        bad = L.copy()
        bad[5] = np.nan
        reconstruct(CAMERA, bad, R)
    with pytest.raises(ValueError, match="align"):
        reconstruct(CAMERA, L, R, replace(SSPConfig(), align="sideways"))


def test_where_the_chain_confirms_the_same_row_pairing_its_depth_is_that_pairing_s():
    """Eq. 5 samples nine right pixels ±σ around the same-row one; the chain and the cluster mean
    only average that spread down, leaving depth errors of a few tenths of a mm that are correlated
    along the thread (the jaw's x-axis took them as a slope: up to 18° on the bench). With the
    same-row disparity taken where the chain agrees with it within ``snap_px``, the reconstructed
    points lie within 0.15 mm (median) of the true curve on each of nine traced threads (0.09–0.39
    mm without)."""
    for shape, length, seed in [("curved", 0.11, 1), ("curved", 0.19, 2), ("one_crossing", 0.11, 1),
                                ("one_crossing", 0.19, 1), ("two_crossings", 0.11, 0), ("two_crossings", 0.19, 0),
                                ("curved", 0.11, 4), ("one_crossing", 0.19, 5), ("two_crossings", 0.19, 6)]:
        P, thick, _ = synth_curve(seed, shape, length)
        left, right = trace_stereo(draw_mask(P, thick), draw_mask(P, thick, right=True),
                                   CAMERA.project(P[:1])[0], camera=CAMERA)
        T = reconstruct(CAMERA, left.pixels, right.pixels)
        d = np.min(np.linalg.norm(T.points[:, None, :] - P[None, ::2, :], axis=2), axis=1)
        assert np.median(d) < 0.00015 and np.percentile(d, 95) < 0.0006, (shape, length, seed)
