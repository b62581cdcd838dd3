"""Thread tracing from a click (paper 002 eq. 4): order, coverage and accuracy against the
projected ground-truth centre line of synthetic threads, through their crossings."""

from __future__ import annotations

import numpy as np
import pytest

from core.perception.thread_trace import ThreadTrace, TraceConfig, trace_stereo, trace_thread
from tests.unit._thread_curves import CAMERA, draw_mask, synth_curve

CASES = [("curved", 0.11, 0), ("curved", 0.19, 1), ("one_crossing", 0.11, 0), ("one_crossing", 0.19, 1),
         ("two_crossings", 0.11, 0), ("two_crossings", 0.19, 0),
         ("two_crossings", 0.11, 2)]      # a tight loop whose way out turns more than max_turn (was cut short)


def _follow(trace_px: np.ndarray, truth_px: np.ndarray, window: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """Match every traced pixel to the ground-truth sample nearest it *near the previous match*
    (so that at a crossing the other strand is not taken); returns indices and distances (px)."""
    idx = np.zeros(len(trace_px), dtype=int)
    dist = np.zeros(len(trace_px))
    j = int(np.argmin(np.linalg.norm(truth_px[:200] - trace_px[0], axis=1)))
    for i, p in enumerate(trace_px):
        lo, hi = max(j - window, 0), min(j + window, len(truth_px))
        d = np.linalg.norm(truth_px[lo:hi] - p, axis=1)
        j = lo + int(np.argmin(d))
        idx[i], dist[i] = j, d.min()
    return idx, dist


@pytest.mark.parametrize("shape,length,seed", CASES)
def test_trace_follows_the_thread_from_tip_to_end_in_both_images(shape, length, seed):
    P, thick, _ = synth_curve(seed, shape, length)
    ml, mr = draw_mask(P, thick), draw_mask(P, thick, right=True)
    click = CAMERA.project(P[:1])[0] + np.array([6.0, -6.0])          # 8.5 px from the true tip
    left, right = trace_stereo(ml, mr, click, camera=CAMERA)
    for trace, right_image in ((left, False), (right, True)):
        truth = CAMERA.project(P, right=right_image)
        idx, dist = _follow(trace.pixels, truth)
        assert np.linalg.norm(trace.pixels[0] - truth[0]) < 2.0          # starts at the tip
        assert np.linalg.norm(trace.pixels[-1] - truth[-1]) < 2.5        # ends at the far end
        assert idx[-1] >= len(truth) - 40                                # covered the whole thread
        assert np.all(np.diff(idx) >= 0)                                 # ordered, through crossings
        assert np.percentile(dist, 95) < 0.6 and dist.max() < 1.6        # sub-pixel centre line
        true_len = np.linalg.norm(np.diff(truth, axis=0), axis=1).sum()
        assert abs(trace.length_px - true_len) < 0.01 * true_len
    if shape != "curved":                 # each crossing is passed twice (once per strand)
        n = {"one_crossing": 1, "two_crossings": 2}[shape]
        assert len(left.junction_indices) >= 2 * n


def test_a_broken_mask_is_bridged_and_reported():
    P, thick, _ = synth_curve(0, "curved", 0.11)
    mask = draw_mask(P, thick)
    mid = np.round(CAMERA.project(P[len(P) // 2:len(P) // 2 + 1])[0]).astype(int)
    broken = mask.copy()
    broken[mid[1] - 3:mid[1] + 4, mid[0] - 3:mid[0] + 4] = False      # a 7 px hole in the thread
    full = trace_thread(mask, CAMERA.project(P[:1])[0])
    bridged = trace_thread(broken, CAMERA.project(P[:1])[0])
    assert bridged.n_gaps == 1 and full.n_gaps == 0
    assert abs(bridged.length_px - full.length_px) < 2.0
    assert np.linalg.norm(bridged.pixels[-1] - full.pixels[-1]) < 1.0


def test_the_trace_starts_at_the_clicked_end_not_the_other_one():
    P, thick, _ = synth_curve(1, "curved", 0.11)
    mask = draw_mask(P, thick)
    tip, end = CAMERA.project(P[[0, -1]])
    from_tip = trace_thread(mask, tip + 5.0)
    from_end = trace_thread(mask, end - 5.0)
    assert np.linalg.norm(from_tip.pixels[0] - tip) < 2.0
    assert np.linalg.norm(from_end.pixels[0] - end) < 2.0
    assert np.allclose(from_tip.length_px, from_end.length_px, rtol=0.01)


def test_bad_clicks_and_masks_are_refused_with_a_reason():
    P, thick, _ = synth_curve(0, "curved", 0.11)
    mask = draw_mask(P, thick)
    tip = CAMERA.project(P[:1])[0]
    mid = CAMERA.project(P[len(P) // 2:len(P) // 2 + 1])[0]
    with pytest.raises(ValueError, match="no thread end within"):
        trace_thread(mask, mid)                                         # a click in the middle
    with pytest.raises(ValueError, match="empty"):
        trace_thread(np.zeros_like(mask), tip)
    with pytest.raises(ValueError, match="H×W"):
        trace_thread(np.dstack([mask] * 3), tip)
    with pytest.raises(ValueError, match="outside"):
        trace_thread(mask, (700.0, 10.0))
    with pytest.raises(ValueError, match="right image"):               # the right image lacks the thread there
        trace_stereo(mask, np.roll(mask, 60, axis=0), tip, camera=CAMERA)
    assert isinstance(trace_thread(mask, tip), ThreadTrace)


def test_ragged_segmentation_edges_and_pinholes_do_not_derail_the_trace():
    import cv2

    rng = np.random.default_rng(3)
    P, thick, _ = synth_curve(0, "one_crossing", 0.11)
    for right_image in (False, True):
        mask = draw_mask(P, thick, right=right_image)
        ring = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~mask
        ragged = mask | (ring & (rng.uniform(size=mask.shape) < 0.3))   # a third of the border pixels added
        truth = CAMERA.project(P, right=right_image)
        clean = trace_thread(mask, truth[0])
        noisy = trace_thread(ragged, truth[0])
        idx, dist = _follow(noisy.pixels, truth)
        assert idx[-1] >= len(truth) - 40 and np.all(np.diff(idx) >= 0)
        assert abs(noisy.length_px - clean.length_px) < 0.015 * clean.length_px
        assert np.percentile(dist, 95) < 1.0


def test_a_stray_blob_on_the_tip_row_of_the_right_image_is_not_taken_for_the_thread():
    import cv2

    P, thick, _ = synth_curve(1, "curved", 0.11)
    ml, mr = draw_mask(P, thick), draw_mask(P, thick, right=True)
    tip_l, tip_r = CAMERA.project(P[:1])[0], CAMERA.project(P[:1], right=True)[0]
    ahead = CAMERA.project(P[40:41], right=True)[0] - tip_r          # the thread's direction at its tip
    ahead /= np.linalg.norm(ahead)
    start = tip_r + np.array([-25.0, 0.0])                          # same row, 25 px more disparity
    stray = mr.astype(np.uint8)
    cv2.line(stray, tuple(np.round(start).astype(int)), tuple(np.round(start + 30 * ahead).astype(int)), 1, 2)
    left, right = trace_stereo(ml, stray.astype(bool), tip_l, camera=CAMERA)
    assert np.linalg.norm(right.pixels[0] - tip_r) < 2.0
    assert abs(right.S - left.S) < 20


def test_a_crossing_broken_on_both_strands_is_walked_through_the_loop():
    """Where both strands lose their pixels just before the crossing, what is left there is a
    bend joining the first strand's far side to the second's: the walk has to land inside that
    bend and take the arm that continues it (into the loop), not the nearer one that skips it."""
    P, thick, _ = synth_curve(0, "one_crossing", 0.11)
    truth = CAMERA.project(P)
    far = np.abs(np.arange(len(P))[:, None] - np.arange(len(P))[None]) > 100
    d = np.where(far, np.linalg.norm(truth[:, None] - truth[None], axis=2), np.inf)
    i, j = sorted(np.unravel_index(np.argmin(d), d.shape))          # the crossing, first and second pass
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    mask = draw_mask(P, thick)
    yy, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    for k in (i, j):                                                # 5 px holes, 5 px before the crossing
        c = truth[int(np.searchsorted(arc, arc[k] - 5.0))]
        mask[(xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= 2.5**2] = False
    trace = trace_thread(mask, truth[0] + 5.0)
    true_len = arc[-1]
    idx, dist = _follow(trace.pixels, truth)
    assert trace.n_gaps in (1, 2)        # the holes lie 5 px apart: the dash join of one may close both
    assert abs(trace.length_px - true_len) < 0.02 * true_len
    assert idx[-1] >= len(truth) - 40 and np.median(dist) < 0.6
    assert np.diff(arc[np.unique(idx)]).max() < 10.0                # no stretch skipped: the loop is in it


def test_a_tip_fragment_clicked_near_its_inner_end_still_starts_the_whole_thread():
    """A segmentation that found the first ~10 px of the thread apart from the rest (as on a
    low-contrast tip): the skeleton end nearest a click 9 px from the tip is the fragment's inner
    end, whose walk runs out after a few pixels (the old trace: 8 px). The trace must start at the
    fragment's outer end — the tip — and bridge the break into the rest of the thread."""
    P, thick, _ = synth_curve(1, "curved", 0.11)
    mask = draw_mask(P, thick)
    truth = CAMERA.project(P)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    broken = mask.copy()
    for u, v in np.round(truth[(arc > 12) & (arc < 24)]).astype(int):     # a ~16-px break
        broken[v - 2:v + 3, u - 2:u + 3] = False
    click = truth[np.searchsorted(arc, 9.0)]                              # at the fragment's inner end
    assert np.linalg.norm(click - truth[0]) < 10.0
    full = trace_thread(mask, truth[0])
    t = trace_thread(broken, click)
    assert np.linalg.norm(t.pixels[0] - truth[0]) < 2.0                  # tip first
    assert t.n_gaps == 1 and abs(t.length_px - full.length_px) < 5.0     # the whole thread, once


def _crossing(P):
    """Projected centre line, arc length (px), and the sample indices of the crossing's two passes."""
    truth = CAMERA.project(P)
    far = np.abs(np.arange(len(P))[:, None] - np.arange(len(P))[None]) > 100
    d = np.where(far, np.linalg.norm(truth[:, None] - truth[None], axis=2), np.inf)
    i, j = sorted(np.unravel_index(np.argmin(d), d.shape))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    return truth, arc, i, j


@pytest.mark.parametrize("holes", [
    [(1, -6.0, 2.5)],                     # the second pass broken just before the crossing
    [(0, 6.0, 2.5)],                      # the first pass broken just after it
    [(0, -6.0, 2.5)],                     # … just before it
    [(0, 0.0, 4.0)],                      # the whole crossing erased: four loose ends
    [(1, -6.0, 2.5), (0, -12.0, 2.5)],    # and the first pass broken 12 px before it (a plain break)
], ids=["second-before", "first-after", "first-before", "erased", "plus-plain-break"])
def test_a_crossing_broken_next_to_its_junction_keeps_its_loop(holes):
    """A U-Net mask that loses a few pixels of a strand beside a shallow crossing (held-out bench
    threads 1000201, 1000204, 1000205) leaves a three-arm junction and a loose end, or four loose
    ends: the walk went straight on and lost the loop (15–20 % of the thread; every case here
    failed so before). The trace must go round it. Seed 1 crosses itself at 42°."""
    P, thick, _ = synth_curve(1, "one_crossing", 0.11)
    truth, arc, i, j = _crossing(P)
    mask = draw_mask(P, thick)
    yy, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    for which, offset, radius in holes:
        k = (i, j)[which]
        c = truth[int(np.searchsorted(arc, arc[k] + offset))]
        mask[(xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= radius**2] = False
    trace = trace_thread(mask, truth[0] + 5.0)
    idx, dist = _follow(trace.pixels, truth)
    assert abs(trace.length_px - arc[-1]) < 0.02 * arc[-1]
    assert idx[-1] >= len(truth) - 40 and np.median(dist) < 0.6
    assert np.diff(arc[np.unique(idx)]).max() < 12.0                # no stretch skipped: the loop is in it



def _gapped_thread(turn_deg: float, gap_px: float = 55.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 0.3 mm thread 100 mm away: 25 mm straight, an arc turning ``turn_deg`` over 6.4 mm (55 px),
    25 mm straight on; returns (full mask, the mask with the arc's ``gap_px`` erased, tip (u, v))."""
    Z, thick, step = 0.1, 0.0003, 0.00002
    arc = gap_px * Z / CAMERA.fx                      # m of arc that spans gap_px
    turn = np.deg2rad(turn_deg)
    s = np.arange(0.0, 0.05 + arc, step)
    heading = np.clip((s - 0.025) / arc, 0.0, 1.0) * turn
    x = np.cumsum(np.cos(heading)) * step - 0.025
    y = np.cumsum(np.sin(heading)) * step - 0.004
    P = np.stack([x, y, np.full_like(x, Z)], axis=1)
    on_arc = (s >= 0.025) & (s <= 0.025 + arc)
    hole = draw_mask(P[on_arc], 4 * thick)
    full = draw_mask(P, thick)
    return full, full & ~hole, CAMERA.project(P[:1])[0]


@pytest.mark.parametrize("turn_deg", [0.0, 8.0])
def test_a_long_break_straight_on_is_bridged(turn_deg):
    """A strand the mask lost over ~60 px (as where a thread crosses a dark vessel), beyond
    ``max_gap_px`` = 40: bridged when the thread runs straight on across it (``long_gap_px``,
    ``long_gap_turn``), and not without that bridge."""
    full_mask, broken, tip = _gapped_thread(turn_deg)
    full = trace_thread(full_mask, tip)
    t = trace_thread(broken, tip)
    assert t.n_gaps == 1 and abs(t.length_px - full.length_px) < 3.0
    assert np.linalg.norm(t.pixels[-1] - full.pixels[-1]) < 1.5
    short = trace_thread(broken, tip, cfg=TraceConfig(long_gap_px=0.0))
    assert short.n_gaps == 0 and short.length_px < 0.6 * full.length_px


@pytest.mark.parametrize("turn_deg", [50.0, 90.0])
def test_a_long_break_where_the_thread_turns_is_not_bridged(turn_deg):
    """Across a long break where the thread turns, a straight-on jump could land on anything: the
    walk stops at the break instead (the caller then sees a short thread, not a wrong one)."""
    full_mask, broken, tip = _gapped_thread(turn_deg)
    full = trace_thread(full_mask, tip)
    t = trace_thread(broken, tip)
    assert t.n_gaps == 0 and t.length_px < 0.6 * full.length_px


def _dashed(P: np.ndarray, thick: float, right: bool, seed: int) -> np.ndarray:
    """The thread's mask cut into dashes: gaps of 2–8 px every 10–30 px of projected arc length
    (what a 1–2 px thread at the resolution limit gives), each strand on its own arc length."""
    truth = CAMERA.project(P, right=right)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    rng = np.random.default_rng(seed)
    keep = np.ones(len(P), bool)
    s = rng.uniform(0, 30)
    while s < arc[-1]:
        g = rng.uniform(2.0, 8.0)
        keep[(arc >= s) & (arc < s + g)] = False
        s += rng.uniform(10.0, 30.0)
    runs = np.split(np.arange(len(P)), np.flatnonzero(np.diff(keep.astype(int))) + 1)
    mask = np.zeros((CAMERA.height, CAMERA.width), bool)
    for r in runs:
        if keep[r[0]] and len(r) > 1:
            mask |= draw_mask(P[r], thick, right=right)
    return mask


@pytest.mark.parametrize("shape,length,seed", CASES)
def test_a_thread_segmented_in_dashes_is_followed_through_its_crossings(shape, length, seed):
    """Issue 11 part 5: a mask broken into dashes (gaps of 2–8 px every 10–30 px, independently in
    the two images) is joined and walked as the whole thread, tip to end, through its crossings."""
    P, thick, _ = synth_curve(seed, shape, length)
    thin = min(thick, 0.00015)                                        # a 1–2 px thread
    ml, mr = _dashed(P, thin, False, seed), _dashed(P, thin, True, seed + 100)
    click = CAMERA.project(P[:1])[0] + np.array([6.0, -6.0])
    left, right = trace_stereo(ml, mr, click, camera=CAMERA)
    for trace, right_image in ((left, False), (right, True)):
        truth = CAMERA.project(P, right=right_image)
        idx, dist = _follow(trace.pixels, truth)
        true_len = np.linalg.norm(np.diff(truth, axis=0), axis=1).sum()
        assert np.linalg.norm(trace.pixels[0] - truth[0]) < 9.0           # the tip (or its first dash)
        assert idx[-1] >= len(truth) - 80 and np.all(np.diff(idx) >= 0)    # the whole thread, in order
        assert abs(trace.length_px - true_len) < 0.03 * true_len
        assert trace.n_gaps >= 10                                         # the dashes were joined


def test_a_crossing_split_into_two_bends_one_closing_the_loop_is_walked_through():
    """Simulator frame 1000006: the U-Net's mask of a clean X lost its centre pixels so that the
    loop's two arms touch (a bend closing the loop into a cycle with no end) while the other two
    arms end apart. The old walk stopped at the crossing (a third of the thread); the cycle is cut
    at its sharp bend and the crossing walked through."""
    import cv2

    P, thick, _ = synth_curve(1, "one_crossing", 0.11)
    truth, arc, i, j = _crossing(P)
    mask = draw_mask(P, thick)
    c = truth[i]
    yy, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    mask[(xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= 6.0**2] = False           # the centre lost …
    a = truth[int(np.searchsorted(arc, arc[i] + 7.0))]                   # … but the loop's arm leaving pass 1
    b = truth[int(np.searchsorted(arc, arc[j] - 7.0))]                   # and the one arriving at pass 2
    m = mask.astype(np.uint8)                                            # still meet there: a V
    cv2.polylines(m, [np.round(np.array([a, c, b])).astype(np.int32)], False, 1, 2)
    trace = trace_thread(m.astype(bool), truth[0] + 5.0)
    idx, dist = _follow(trace.pixels, truth)
    assert abs(trace.length_px - arc[-1]) < 0.03 * arc[-1]
    assert idx[-1] >= len(truth) - 40 and np.median(dist) < 0.6


def _cut_crossing(P, right: bool, radius: float) -> np.ndarray:
    """The thread's mask in one image with a disc of ``radius`` px erased at its crossing."""
    truth = CAMERA.project(P, right=right)
    _, _, i, _ = _crossing(P)
    mask = draw_mask(P, synth_curve(1, "one_crossing", 0.11)[1], right=right)
    yy, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    mask[(xx - truth[i, 0]) ** 2 + (yy - truth[i, 1]) ** 2 <= radius**2] = False
    return mask


def test_the_right_image_is_read_along_the_left_where_its_own_walk_loses_the_crossing():
    """A crossing the right image's mask lost (a 12 px hole: no junction, two loose ends facing
    four ways) while the left's is whole: the right's own walk cannot pass it, so the right
    sequence is read along the left one on the same rows (``guided_right_trace``) — the whole
    thread, sub-pixel on its true projection, tip first."""
    from core.perception.thread_trace import guided_right_trace

    P, thick, _ = synth_curve(1, "one_crossing", 0.11)
    ml, mr = draw_mask(P, thick), _cut_crossing(P, True, 12.0)
    click = CAMERA.project(P[:1])[0] + np.array([6.0, -6.0])
    left, right = trace_stereo(ml, mr, click, camera=CAMERA)
    truth = CAMERA.project(P, right=True)
    true_len = np.linalg.norm(np.diff(truth, axis=0), axis=1).sum()
    idx, dist = _follow(right.pixels, truth)
    assert idx[-1] >= len(truth) - 40 and np.all(np.diff(idx) >= 0)
    assert abs(right.length_px - true_len) < 0.03 * true_len
    assert np.median(dist) < 0.7
    assert np.linalg.norm(right.pixels[0] - truth[0]) < 2.0
    # read along the left one: the same rows, point for point
    g = guided_right_trace(mr, left, 0.0, 200.0)
    assert g.S == left.S and np.allclose(g.pixels[:, 1], left.pixels[:, 1])


def test_a_right_image_that_lost_a_stretch_of_the_thread_is_refused_with_where():
    """Read along the left sequence, a right mask missing 120 px of the thread is refused, and the
    reason names the stretch, rather than bridging it with a guess."""
    from core.perception.thread_trace import guided_right_trace

    P, thick, _ = synth_curve(0, "curved", 0.11)
    ml = draw_mask(P, thick)
    left = trace_thread(ml, CAMERA.project(P[:1])[0])
    mr = draw_mask(P, thick, right=True)
    truth = CAMERA.project(P, right=True)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
    lost = (arc > 150) & (arc < 270)
    hole = draw_mask(P[lost], thick + 0.0004, right=True)
    with pytest.raises(ValueError, match=r"right image loses the thread for \d+ px from the left pixel"):
        guided_right_trace(mr & ~hole, left, 0.0, 200.0)
    assert guided_right_trace(mr, left, 0.0, 200.0).S == left.S


def test_bench_dashed_reading_traces_rendered_threads_cut_into_dashes_and_counts_refusals():
    """``assent bench thread --dashed``'s ground-truth reading on five rendered development threads
    (seeds 4 000 000…004; the last, two crossings, had its right walk lose a crossing before the
    right image was read along the left): none refused, each length within 2 mm of the truth (0.8 mm mean);
    without a segmenter the U-Net reading is reported as not measured."""
    from core.bench.thread import _dashed_threads

    out = _dashed_threads(5, None, start=4_000_000)
    s = out["summary"]
    assert s["dashed_threads"] == 5 and s["dashed_gt_refusals"] == 0 and s["dashed_unet_refusals"] is None
    assert out["rows"][4]["shape"] == "two_crossings"
    err = [abs(r["gt_error_mm"]) for r in out["rows"]]
    assert max(err) < 2.0 and sum(err) / len(err) < 1.0


@pytest.mark.parametrize("gap_px, spliced", [(26.0, True), (41.0, False)])
def test_a_loop_both_images_skip_is_put_back_or_refused_never_returned_short(gap_px, spliced):
    """The loop's first arm lost for ``gap_px`` just after the crossing, in both images (as the
    U-Net lost it on simulator frame 6 000 099): each image's walk turns off at the three-arm
    crossing and skips the loop, and the two sequences still agree in length — a consistent 3D
    thread 30 % short. The coverage check sees the loop's centre line left untraced: a gap the walk
    could bridge (≤ max_gap_px) has the loop put back — the whole thread, tip first — and a longer
    one is refused with the coverage reason, never returned short."""
    from core.perception.thread_trace import TraceCoverageError, sequences_agree, trace_coverage

    P, thick, _ = synth_curve(0, "one_crossing", 0.11)
    masks, truths = [], []
    for right in (False, True):
        truth = CAMERA.project(P, right=right)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
        far = np.abs(np.arange(len(P))[:, None] - np.arange(len(P))[None]) > 100
        d = np.where(far, np.linalg.norm(truth[:, None] - truth[None], axis=2), np.inf)
        i = min(np.unravel_index(np.argmin(d), d.shape))                    # the crossing's first pass
        lost = (arc > arc[i] + 4.0) & (arc < arc[i] + 4.0 + gap_px)
        masks.append(draw_mask(P, thick, right=right) & ~draw_mask(P[lost], thick + 0.0004, right=right))
        truths.append(arc[-1])
    click = CAMERA.project(P[:1])[0] + 5.0
    short_l, short_r = trace_stereo(*masks, click, camera=CAMERA, coverage=False)   # the walk alone
    assert sequences_agree(short_l.S, short_r.S) and short_l.length_px < 0.8 * truths[0]
    assert not trace_coverage(masks[0], short_l).complete
    if spliced:
        left, right = trace_stereo(*masks, click, camera=CAMERA)
        assert abs(left.length_px - truths[0]) < 0.03 * truths[0]
        assert abs(right.length_px - truths[1]) < 0.03 * truths[1]
        assert sequences_agree(left.S, right.S) and np.linalg.norm(left.pixels[0] - CAMERA.project(P[:1])[0]) < 2.0
        idx, dist = _follow(left.pixels, CAMERA.project(P))
        assert idx[-1] >= len(P) - 40 and np.median(dist) < 0.7                # through the loop to the far end
    else:
        with pytest.raises(TraceCoverageError, match=r"leaves \d+ px of the segmented thread untraced"):
            trace_stereo(*masks, click, camera=CAMERA)
