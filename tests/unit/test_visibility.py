"""Visible background, whole image and central ROI (paper 003 Fig. 12), on masks with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from core.metrics.visibility import central_roi, gain_points, visible_background


def test_central_roi_is_half_width_half_height_centred():
    rows, cols = central_roi(480, 640)
    assert (rows.start, rows.stop, cols.start, cols.stop) == (120, 360, 160, 480)


def test_fractions_of_a_left_occlusion():
    bg = np.ones((480, 640), bool)
    bg[:, :256] = False                              # 40 % of the columns occluded
    vb = visible_background(bg)
    assert vb.whole == pytest.approx(0.6)
    assert vb.roi == pytest.approx((480 - 256) / 320)   # ROI columns 160…479: 96 of 320 occluded


def test_reference_mask_is_the_denominator():
    bg = np.zeros((480, 640), bool)
    ref = np.zeros((480, 640), bool)
    ref[:, 320:] = True                               # only the right half can ever show background
    bg[:, 480:] = True
    vb = visible_background(bg, ref)
    assert vb.whole == pytest.approx(0.5)
    assert vb.roi == pytest.approx(0.0)


def test_gain_in_percentage_points():
    before = visible_background(np.pad(np.ones((480, 384), bool), ((0, 0), (256, 0))))
    after_mask = np.ones((480, 640), bool)
    after_mask[:, :64] = False
    g = gain_points(before, visible_background(after_mask))
    assert g["gain_whole_pp"] == pytest.approx(100 * (0.9 - 0.6))
    assert g["gain_roi_pp"] == pytest.approx(100 * (1.0 - 224 / 320))


@pytest.mark.parametrize("bg, ref, match", [
    (np.ones((4, 4), np.uint8), None, "bool"),
    (np.ones((4, 4), bool), np.ones((4, 5), bool), "reference"),
    (np.ones((4, 4), bool), np.zeros((4, 4), bool), "no background"),
])
def test_bad_input_is_refused(bg, ref, match):
    with pytest.raises(ValueError, match=match):
        visible_background(bg, ref)


def test_hsv_filter_counts_the_checkerboard_green_and_nothing_else():
    """Paper 003 §III-A: the HSV filter's green. The checkerboard's green at any brightness the
    scenes show passes; the tissue, background, fat and instrument colours do not."""
    from core.metrics.visibility import hsv_green
    from core.sim.textures import CHECKER_GREEN

    greens = [tuple(int(c * s) for c in CHECKER_GREEN) for s in (0.5, 0.8, 1.0, 1.3)]
    # flap, background, fat, metal, dark, vessel, grey-green
    others = [(224, 164, 142), (172, 62, 56), (225, 190, 110), (158, 160, 168), (40, 38, 43), (110, 20, 35),
              (120, 140, 110)]
    img = np.array([greens + others], dtype=np.uint8)
    got = hsv_green(img)[0]
    assert got[:len(greens)].all() and not got[len(greens):].any()
    with pytest.raises(ValueError, match="uint8"):
        hsv_green(img.astype(float))


def test_mask_agreement_iou_and_pixel_agreement():
    from core.metrics.visibility import mask_agreement

    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    a[:, :5] = True
    b[:, 2:6] = True
    g = mask_agreement(a, b)
    assert g["iou"] == pytest.approx(30 / 60) and g["pixel_agreement"] == pytest.approx(70 / 100)
    assert mask_agreement(np.zeros_like(a), np.zeros_like(a))["iou"] == 1.0
    with pytest.raises(ValueError, match="bool"):
        mask_agreement(a.astype(np.uint8), b)


def test_checkerboard_texture_and_its_ground_truth_agree():
    """The overlay's green squares are where ``checker_green_at`` says, for an odd board under both
    flips of the texture's axes (so the truth does not depend on the renderer's convention)."""
    from core.sim.textures import checker_green_at, checkerboard_overlay

    size, squares, px = 0.2, 21, 420
    tex = checkerboard_overlay(np.full((px, px, 3), 150, np.uint8), squares)
    green = (tex[..., 1] > tex[..., 0] + 40)
    centres = (np.arange(squares) + 0.5) / squares
    for flip in (lambda t: t, np.flipud, np.fliplr):
        g = flip(green)
        for i in range(squares):
            for j in range(squares):
                row, col = int(centres[j] * px), int(centres[i] * px)
                xy = np.array([[centres[i] * size - size / 2, centres[j] * size - size / 2]])
                assert g[row, col] == checker_green_at(xy, size, squares)[0]


def test_bench_summary_reads_the_instrument_counted_gains_and_the_worst_scene():
    """``assent bench retraction``'s summary: the headline is the instrument-counted gain, the
    tool-excluded reading beside it, the worst scene's mean for whole and ROI, a failed trial counts 0."""
    from core.bench.retraction import summarise

    def t(scene, gw, gr, gwx, grx, arm="psm1", done=True):
        d = {"scene": scene, "outcome": "done" if done else "failed", "arm": arm, "visible_before_whole": 48.0}
        if done:
            d.update(gain_whole=gw, gain_roi=gr, gain_whole_tool_excluded=gwx, gain_roi_tool_excluded=grx)
        return d

    trials = [t("a", 40, 60, 45, 60), t("a", 50, 50, 52, 50), t("b", 30, 40, 48, 58, "psm2"),
              t("b", 0, 0, 0, 0, "psm2", done=False)]
    s, per = summarise(trials, ["a", "b"])
    assert s["gain_whole_mean"] == pytest.approx(30.0) and s["gain_roi_mean"] == pytest.approx(37.5)
    assert s["gain_whole_mean_tool_excluded"] == pytest.approx(36.25)
    assert s["gain_whole_min_scenario"] == pytest.approx(15.0) and s["gain_roi_min_scenario"] == pytest.approx(20.0)
    assert s["gain_roi_min_scenario_tool_excluded"] == pytest.approx(29.0)
    assert s["arm_counts"] == "psm1 2, psm2 2" and per["b"]["done"] == 1


def test_console_panel_shows_the_instrument_counted_reading_with_the_tool_excluded_beside():
    """Issue 16: the console's visible-background figures are the paper's reading (the instrument
    hides the background), the tool-excluded gain beside it, never in its place."""
    from core.tasks.retraction import Visibility, metrics_dict, visible_figures

    clear = np.ones((480, 640), bool)
    before_bg = clear.copy()
    before_bg[:, 160:480] = False                     # the flap over the centre
    after_bg, after_no_tool = clear.copy(), clear.copy()
    after_bg[:, 0:64] = False                         # flap pushed to the left border …
    after_bg[120:360, 300:340] = False                # … and the instrument across the ROI
    after_no_tool[:, 0:64] = False
    before = Visibility(counted=visible_background(before_bg), tool_excluded=visible_background(before_bg))
    after = Visibility(counted=visible_background(after_bg), tool_excluded=visible_background(after_no_tool))
    shown = {f.label: f.value for f in visible_figures(metrics_dict(before, after))}
    roi_hidden_by_tool = 40 / 320                     # the tool's 40 columns over the ROI's 320
    assert shown["visible background gain, central ROI (instrument counted)"] == pytest.approx(
        100 * (1 - roi_hidden_by_tool))
    assert shown["visible background gain, central ROI, tool excluded"] == pytest.approx(100.0)
    assert shown["visible background, central ROI, after (instrument counted)"] == pytest.approx(
        100 * (1 - roi_hidden_by_tool))
    whole_tool = 240 * 40 / (480 * 640)
    assert shown["visible background gain, whole image (instrument counted)"] == pytest.approx(
        100 * (0.5 - 0.1 - whole_tool))
