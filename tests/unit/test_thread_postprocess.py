"""The segmenter's decision: small isolated components dropped; validation seeds only."""

from __future__ import annotations

import numpy as np
import pytest

from core.perception.thread_seg import drop_small_components
from core.training import thread_data
from core.training.thread_eval import select_postprocessing


def test_small_components_are_dropped_and_a_long_thin_curve_is_kept():
    m = np.zeros((60, 80), bool)
    m[10, 5:75] = True                      # a 70-px one-pixel-wide line
    m[11, 40:75] = True                     # … two pixels wide in places: one component of 105 px
    m[30:33, 30:33] = True                  # a 9-px blob
    m[50, 10] = m[51, 11] = True            # two diagonal pixels: 8-connected, one component of 2
    out = drop_small_components(m, 10)
    assert out[10, 5:75].all() and out[11, 40:75].all()
    assert not out[30:33, 30:33].any() and not out[50, 10] and not out[51, 11]
    assert np.count_nonzero(out) == 105
    assert np.count_nonzero(drop_small_components(m, 2)) == 105 + 9 + 2     # the diagonal pair is one component
    assert drop_small_components(m, 0) is m
    assert not drop_small_components(m, 106).any()


def test_postprocessing_is_chosen_on_validation_seeds_only():
    with pytest.raises(ValueError, match="validation seeds"):
        select_postprocessing(None, [10, 11], cache=None)
    with pytest.raises(ValueError, match="validation seeds"):
        select_postprocessing(None, [], cache=None)
    with pytest.raises(ValueError, match="validation seeds"):      # the held-out evaluation seeds
        select_postprocessing(None, [1_000_000, 1_000_001], cache=None)
    with pytest.raises(ValueError, match="validation seeds"):      # the model test's seeds
        select_postprocessing(None, [1_999_999, 2_000_000], cache=None)
    with pytest.raises(ValueError, match="at most 500000 validation"):
        thread_data.seeds("validation", 500_001)


def test_fragments_of_one_thread_count_together_when_linked():
    m = np.zeros((40, 200), bool)
    for x0 in range(10, 190, 30):           # six 26-px dashes with 4-px gaps: a thread found in pieces
        m[20, x0:x0 + 26] = True
    m[5, 100:104] = True                    # a 4-px glint 15 rows away
    assert not drop_small_components(m, 100).any()                  # alone, each dash is too small
    linked = drop_small_components(m, 100, link_px=2)               # gaps of 4 px bridged (5×5 square)
    assert np.count_nonzero(linked) == 6 * 26 and not linked[5].any()
    assert not (linked & ~m).any()                                  # the mask is never grown


def test_the_group_filter_can_never_delete_the_smallest_thread():
    """The largest minimum group size validation may choose is at most half the mask of the
    smallest thread of the task (110 mm, 0.2 mm thick, as far as the generator places it), so
    such a thread found whole always survives the filter (800 px, once on the grid, fails this)."""
    from core.sim.thread_images import render_thread_sample
    from core.training.thread_eval import MIN_COMPONENTS_PX

    masks = [render_thread_sample(2_000_300 + k, shape="curved", length=0.11, diameter=0.0002,
                                  distractors=False).mask_left for k in range(8)]
    smallest = min(int(m.sum()) for m in masks)
    assert max(MIN_COMPONENTS_PX) <= smallest / 2, (max(MIN_COMPONENTS_PX), smallest)
    for m in masks:
        assert np.array_equal(drop_small_components(m, max(MIN_COMPONENTS_PX)), m)
