"""The shipped thread U-Net on freshly generated held-out images meets the figures on its card."""

from __future__ import annotations

import hashlib
import json
import re

import numpy as np
import pytest

from core.perception.thread_seg import DEFAULT_MODEL, load_thread_segmenter, native_bfloat16, segment_thread
from core.sim.thread_images import HELD_OUT_SEED_START, render_random_thread_sample
from core.training.thread_eval import mask_scores

CARD = DEFAULT_MODEL.with_suffix(".md")
FRESH_SEEDS = range(2 * HELD_OUT_SEED_START, 2 * HELD_OUT_SEED_START + 20)  # not the card's 100 seeds
METRICS = ("iou", "dice", "recall")


def card_figures() -> dict:
    block = re.search(r"```json\n(.*?)\n```", CARD.read_text(), re.S)
    assert block, "the card has no ```json block with its figures"
    return json.loads(block.group(1))


@pytest.fixture(scope="module")
def fresh_scores():
    seg = load_thread_segmenter()
    scores = []
    for seed in FRESH_SEEDS:
        s = render_random_thread_sample(seed)       # rendered now, not read from any cache
        scores.append(mask_scores(seg(s.left), s.mask_left))
    return {k: float(np.mean([x[k] for x in scores])) for k in METRICS}


def test_card_names_the_shipped_weights():
    assert card_figures()["sha256"] == hashlib.sha256(DEFAULT_MODEL.read_bytes()).hexdigest()
    assert DEFAULT_MODEL.stat().st_size < 4_000_000


@pytest.mark.parametrize("metric", METRICS)
def test_fresh_held_out_images_meet_the_card(fresh_scores, metric):
    card = card_figures()
    # the same 20 seeds scored when the card was written: generator and model are deterministic
    assert abs(fresh_scores[metric] - card["fresh_seeds_2000000_2000019"][metric]) < 0.01
    # and consistent with the 100-image figure: within 3 standard errors of a 20-image mean
    bound = card["held_out"][metric] - 3 * card["held_out_std"][metric] / np.sqrt(len(FRESH_SEEDS))
    assert fresh_scores[metric] >= bound, f"{metric} {fresh_scores[metric]:.3f} < {bound:.3f}"


def test_full_resolution_mask_of_any_size_and_bad_input():
    s = render_random_thread_sample(2 * HELD_OUT_SEED_START + 99)
    odd = s.left[:471, :633]                      # not a multiple of 2**depth: padded, then cropped
    mask = segment_thread(odd)
    assert mask.shape == (471, 633) and mask.dtype == bool
    assert mask_scores(mask, s.mask_left[:471, :633])["recall_1px"] > 0.7
    with pytest.raises(ValueError, match="uint8"):
        segment_thread(s.left.astype(np.float32))
    with pytest.raises(ValueError, match="H×W×3"):
        segment_thread(s.left[..., 0])


def test_stereo_pair_and_refusals():
    s = render_random_thread_sample(2 * HELD_OUT_SEED_START + 98)
    seg = load_thread_segmenter()
    ml, mr = seg.pair(s.left, s.right)
    assert np.array_equal(ml, seg(s.left)) and np.array_equal(mr, seg(s.right))
    with pytest.raises(ValueError, match="differ in size"):
        seg.pair(s.left, s.right[:-16])
    with pytest.raises(ValueError, match="precision"):
        load_thread_segmenter(precision="float16")


@pytest.mark.skipif(not native_bfloat16(), reason="this CPU has no native bfloat16: float32 is used")
def test_bfloat16_masks_match_float32_masks():
    fp32, bf16 = load_thread_segmenter(precision="float32"), load_thread_segmenter(precision="bfloat16")
    for seed in (2 * HELD_OUT_SEED_START + 97, 2 * HELD_OUT_SEED_START + 96):
        s = render_random_thread_sample(seed)
        a, b = fp32(s.left), bf16(s.left)
        assert np.count_nonzero(a ^ b) <= 0.02 * np.count_nonzero(a | b)      # a few boundary pixels
        assert abs(mask_scores(a, s.mask_left)["iou"] - mask_scores(b, s.mask_left)["iou"]) < 0.01


@pytest.mark.slow
def test_eval_on_simulator_frames_scores_the_world_renders_and_the_3d_length(tmp_path):
    """``assent eval thread --sim``: the left views of two frames of the pybullet thread world
    (rendered and cached here), their IoU against the bodies' masks, and detect_thread's 3D length
    error from a click near the true tip; the report's figures are those of the frames."""
    from core.training import thread_data
    from core.training.thread_eval import hidden_fraction
    from server.cli import main

    out = tmp_path / "sim.json"
    assert main(["eval", "thread", "--sim", "--images", "2", "--seed", str(HELD_OUT_SEED_START),
                 "--cache", str(tmp_path), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    rows = rep["details"]["per_image"]
    assert [r["seed"] for r in rows] == [HELD_OUT_SEED_START, HELD_OUT_SEED_START + 1]
    assert len(list((tmp_path / "sim").glob("*.npz"))) == 2
    seg = load_thread_segmenter()
    for r in rows:
        s = thread_data.load_sim_frame(r["seed"], cache=tmp_path)
        assert abs(mask_scores(seg(s.left), s.mask_left)["iou"] - r["iou"]) < 1e-9
        assert r["hidden"] == hidden_fraction(s)
        assert r["iou"] > 0.9 and abs(r["length_error_mm"]) < 2.0
    assert rep["summary"]["refusals"] == 0 and rep["summary"]["length_error_mm_mean"] < 2.0
    with pytest.raises(ValueError, match="no --tissues"):
        main(["eval", "thread", "--sim", "--grey", "--images", "1", "--cache", str(tmp_path)])
