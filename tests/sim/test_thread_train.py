"""``assent train thread`` end to end on a tiny budget: it fits, it records its choices, it refuses bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from core.perception.thread_seg import load_thread_segmenter
from core.training import thread_eval
from core.training.thread import ridge_centres
from core.training.thread_data import is_low_contrast
from server.cli import main


def test_a_tiny_run_fits_its_labelled_crops_and_chooses_postprocessing_on_validation(tmp_path):
    out = tmp_path / "t.pt"
    rc = main(["train", "thread", "--labelled", "2", "--unlabelled", "2", "--steps", "200", "--batch", "2",
               "--crop", "64", "--base", "8", "--depth", "3", "--lr", "0.01", "--validation", "2",
               "--ridge-crops", "0.7", "--student-shuffle", "0.5", "--low-contrast", "1", "--labelled-tissues", "fat",
               "--cache", str(tmp_path / "cache"), "--out", str(out)])
    assert rc == 0
    log = json.loads(out.with_suffix(".train.json").read_text())
    meta = log["metadata"]
    assert meta["bn_labelled_only"] is True and meta["n_unlabelled"] == 2
    assert (meta["ridge_crops"], meta["student_shuffle"], meta["low_contrast"]) == (0.7, 0.5, 1.0)
    assert meta["labelled"] == "generated seeds 0…1, 2 of them low-contrast, on fat only"
    assert meta["validation_seeds"] == "1500000…1500001 on fat" and meta["labelled_tissues"] == ["fat"]
    cached = sorted(p.name for p in (tmp_path / "cache").glob("*.npz"))
    assert cached == ["0.lc.t-fat.npz", "1.lc.t-fat.npz", "100000.npz", "100001.npz",
                      "1500000.t-fat.npz", "1500001.t-fat.npz"]  # labelled / validation on fat; unlabelled as drawn
    assert meta["threshold"] in thread_eval.THRESHOLDS and meta["min_component_px"] in thread_eval.MIN_COMPONENTS_PX
    assert meta["link_px"] in thread_eval.LINKS_PX
    seg = load_thread_segmenter(out)
    assert (seg.threshold, seg.min_component_px, seg.link_px) == (meta["threshold"], meta["min_component_px"], meta["link_px"])
    # the supervised loss of the last tenth of the steps is well below its start (eq. 2 is being minimised)
    assert log["final_losses"]["L_S"] < 0.9 * log["first_losses"]["L_S"]


def test_a_tiny_distillation_of_a_pixel_shuffle_network_learns_its_teacher_and_loads(tmp_path):
    """--distill + --space-to-depth 2: the lean network learns the teacher's masks (its distillation
    loss falls), is saved with its block factor, and loads as a full-resolution segmenter."""
    teacher = tmp_path / "teacher.pt"
    base = ["train", "thread", "--labelled", "2", "--unlabelled", "2", "--batch", "2", "--crop", "64",
            "--depth", "3", "--validation", "0", "--cache", str(tmp_path / "cache")]
    assert main([*base, "--steps", "60", "--lr", "0.01", "--out", str(teacher)]) == 0
    out = tmp_path / "fast.pt"
    assert main([*base, "--steps", "150", "--lr", "0.01", "--distill", str(teacher), "--space-to-depth", "2",
                 "--grey", "1", "--out", str(out)]) == 0
    log = json.loads(out.with_suffix(".train.json").read_text())
    meta = log["metadata"]
    assert meta["space_to_depth"] == 2 and meta["distill"] == str(teacher) and len(meta["distill_sha256"]) == 64
    assert meta["labelled"].endswith("plus 2 of them grey on grey with a 1–2 px thread")
    assert log["final_losses"]["L_distill"] < 0.8 * log["first_losses"]["L_distill"]
    seg = load_thread_segmenter(out)
    assert type(seg.model).__name__ == "PixelShuffleUNet" and seg.model.multiple == 16
    img = np.zeros((100, 130, 3), np.uint8)
    assert seg(img).shape == (100, 130)
    with pytest.raises(ValueError, match="trained by distillation"):
        main([*base, "--steps", "1", "--space-to-depth", "2", "--out", str(tmp_path / "y.pt")])


@pytest.mark.parametrize("argv, message", [
    (["--labelled", "0"], "--labelled must be ≥ 1"),
    (["--crop", "60", "--depth", "4"], "multiple of 2\\*\\*depth"),
    (["--unlabelled", "-1"], "≥ 0"),
    (["--student-shuffle", "1.5"], "--student-shuffle is a probability"),
    (["--ridge-crops", "-0.1"], "--ridge-crops is a probability"),
    (["--low-contrast", "2"], "low-contrast fraction is a probability"),
    (["--labelled-tissues", "fat,bone"], "choice of mucosa, muscle, fat, phantom; got unknown kind.*'bone'"),
    (["--labelled-tissues", ",,"], "choice of mucosa, muscle, fat, phantom; got none"),
    (["--labelled-tissues", "fat", "--images", "."], "does not apply to --images"),
])
def test_bad_arguments_are_refused_before_training(tmp_path, argv, message):
    with pytest.raises(ValueError, match=message):
        main(["train", "thread", "--steps", "1", "--labelled", "1", "--unlabelled", "0", "--validation", "0",
              "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "x.pt"), *argv])
    assert not (tmp_path / "x.pt").exists()


def test_ridge_centres_find_a_thin_line_and_not_the_smooth_shading_around_it():
    """The label-free crop centres of ``--ridge-crops``: on a shaded, noisy tissue with one 2-px dark
    curve, almost every centre lies on the curve (a random pixel would ~1 % of the time)."""
    rng = np.random.default_rng(3)
    H, W = 240, 320
    yy, xx = np.mgrid[0:H, 0:W]
    tissue = 150 + 60 * np.sin(xx / 47.0) * np.cos(yy / 31.0) + rng.normal(0, 2, (H, W))
    img = np.repeat(tissue[..., None], 3, axis=2) * np.array([1.0, 0.6, 0.5])
    curve = np.zeros((H, W), np.uint8)
    u = np.arange(20, 300)
    v = (120 + 50 * np.sin(u / 40.0)).astype(np.int32)
    cv2.polylines(curve, [np.stack([u, v], 1).astype(np.int32)], False, 1, thickness=2)
    img[curve > 0] *= 0.5
    centres = ridge_centres(np.clip(img, 0, 255).astype(np.uint8))
    near = cv2.dilate(curve, np.ones((7, 7), np.uint8)) > 0
    assert len(centres) >= 0.009 * H * W
    assert near[centres[:, 0], centres[:, 1]].mean() > 0.9


def test_low_contrast_seeds_are_a_fixed_growing_subset():
    picked = {f: {s for s in range(200) if is_low_contrast(s, f)} for f in (0.0, 0.3, 0.6, 1.0)}
    assert picked[0.0] == set() and picked[1.0] == set(range(200))
    assert picked[0.3] <= picked[0.6] and 40 <= len(picked[0.3]) <= 80
    with pytest.raises(ValueError, match="probability"):
        is_low_contrast(1, 1.2)


def test_eval_on_chosen_tissues_scores_those_renders_and_refuses_unknown_kinds(tmp_path):
    """``assent eval thread --tissues fat``: the held-out seeds rendered on fat, each scored against
    its own ground truth (the same IoU as segmenting that render directly), recorded as such."""
    from core.sim.thread_images import render_random_thread_sample

    out = tmp_path / "e.json"
    rc = main(["eval", "thread", "--tissues", "fat", "--images", "2", "--seed", "1000000",
               "--cache", str(tmp_path / "cache"), "--json", str(out)])
    assert rc == 0
    report = json.loads(out.read_text())
    assert report["details"]["tissues"] == ["fat"] and report["summary"]["images"] == 2
    assert sorted(p.name for p in (tmp_path / "cache").glob("*.npz")) == ["1000000.t-fat.npz", "1000001.t-fat.npz"]
    seg = load_thread_segmenter()
    for row in report["details"]["per_image"]:
        s = render_random_thread_sample(row["seed"], tissues=("fat",))
        assert s.tissue == "fat"
        assert abs(row["iou"] - thread_eval.mask_scores(seg(s.left), s.mask_left)["iou"]) < 1e-9
    with pytest.raises(ValueError, match="unknown kind.*'bone'"):
        main(["eval", "thread", "--tissues", "bone", "--images", "1", "--cache", str(tmp_path / "cache")])
