"""Flap model wrapper, the 0.8 threshold, the figures for planning, data folders and training."""

from __future__ import annotations

import argparse
from dataclasses import asdict

import numpy as np
import pytest
import torch
from PIL import Image

from core.geometry.camera import StereoFrame
from core.perception.flap import NO_FLAP_MESSAGE, FlapDetection, FlapModel, NothingDetected, detect_flap, flap_depths
from core.perception.stereo import StereoConfig, compute_disparity
from core.perception.unet import UNet, save_unet
from core.training import flap as train_flap
from core.training import flap_data
from tests.unit.test_stereo import CAM, Z_BACKGROUND, Z_FLAP, synthetic_pair


def constant_net(logit: float) -> UNet:
    """A real U-Net whose output layer ignores its input and answers ``logit`` everywhere."""
    net = UNet(base=2)
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.fill_(logit)
    return net.eval()


def model(logit: float = 0.0, **kw) -> FlapModel:
    return FlapModel(net=constant_net(logit), input_size=(64, 64), stereo=StereoConfig(), **kw)


def test_threshold_is_the_papers_080():
    m = model()
    assert m.threshold == 0.8
    p = np.zeros((100, 100), np.float32)
    p[:50, :50] = 0.79  # below 80 % confidence → background (paper 003 §II-D)
    p[50:, 50:] = 0.81
    mask = m.segment(p)
    assert not mask[:50, :50].any()
    assert mask[50:, 50:].all()
    assert mask.sum() == 2500


def test_small_regions_are_dropped():
    m = model(min_area=0.01)  # 1 % of the image
    p = np.zeros((100, 100), np.float32)
    p[0:5, 0:5] = 1.0  # 25 px < 100 px: noise
    p[40:80, 40:80] = 1.0  # 1600 px: kept
    mask = m.segment(p)
    assert not mask[0:5, 0:5].any() and mask[40:80, 40:80].all()


def test_nothing_detected_says_so():
    left, right, _, _ = synthetic_pair()
    det = detect_flap(StereoFrame(left=left, right=right, camera=CAM), model(logit=-20.0))
    assert isinstance(det, NothingDetected)
    assert det.message == NO_FLAP_MESSAGE == "no tissue flap detected"
    assert det.probability.shape == det.disparity.shape == (480, 640)
    assert det.probability.max() < 1e-6


def test_detection_is_at_full_resolution():
    left, right, _, _ = synthetic_pair()
    det = detect_flap(StereoFrame(left=left, right=right, camera=CAM), model(logit=20.0))
    assert isinstance(det, FlapDetection)
    assert det.mask.shape == (480, 640) and det.mask.all() and det.flap_fraction == 1.0
    assert det.depth_map.shape == (480, 640, 3)


def test_detect_refuses_what_is_not_a_frame_or_a_model():
    left, right, _, _ = synthetic_pair()
    with pytest.raises(ValueError, match="StereoFrame"):
        detect_flap((left, right), model())
    with pytest.raises(ValueError, match="FlapModel"):
        detect_flap(StereoFrame(left=left, right=right, camera=CAM), constant_net(0.0))


def test_flap_depths_against_ground_truth():
    left, right, _, flap = synthetic_pair()
    d = compute_disparity(left, right, CAM, StereoConfig())
    d_flap, d_bg, Z_flap, Z_bg = flap_depths(flap, d, CAM)
    assert Z_flap == pytest.approx(Z_FLAP, abs=1.5e-3)
    assert Z_bg == pytest.approx(Z_BACKGROUND, abs=1.5e-3)
    assert Z_flap == pytest.approx(CAM.fx * CAM.baseline / d_flap)
    assert d_flap > d_bg  # the flap is nearer


def test_model_round_trip_and_refusals(tmp_path):
    stereo = StereoConfig(min_depth=0.05, max_depth=0.3)
    path = tmp_path / "m.pt"
    save_unet(constant_net(3.0), path, metadata={"input_size": [64, 32], "stereo": asdict(stereo),
                                                 "threshold": 0.8, "min_area": 0.01})
    m = FlapModel.load(path)
    assert m.stereo == stereo and m.input_size == (64, 32) and m.min_area == 0.01
    p = m.predict(np.zeros((48, 80, 3), np.uint8))
    assert p.shape == (48, 80)
    assert np.allclose(p, 1 / (1 + np.exp(-3.0)), atol=2e-3)  # float16 bias
    with pytest.raises(ValueError, match="not found"):
        FlapModel.load(tmp_path / "missing.pt")
    save_unet(constant_net(0.0), tmp_path / "plain.pt")
    with pytest.raises(ValueError, match="not a flap model"):
        FlapModel.load(tmp_path / "plain.pt")
    with pytest.raises(ValueError, match="multiple of 32"):
        FlapModel(net=constant_net(0.0), input_size=(100, 64), stereo=stereo)
    with pytest.raises(ValueError, match="threshold"):
        FlapModel(net=constant_net(0.0), input_size=(64, 64), stereo=stereo, threshold=1.5)
    with pytest.raises(ValueError, match="H×W×3 uint8"):
        m.predict(np.zeros((48, 80), np.uint8))


def rectangles_folder(root, n: int, seed: int, fmt: str = "png", size=(96, 72)):
    """A flap folder: a 'near' (red) rectangle on a 'far' (blue) background, DM-like colours."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    w, h = size
    for i in range(n):
        x0, y0 = rng.integers(0, w // 2), rng.integers(0, h // 2)
        x1, y1 = x0 + rng.integers(w // 4, w // 2), y0 + rng.integers(h // 4, h // 2)
        img = np.zeros((h, w, 3), np.uint8)
        img[...] = (0, 60, 200)
        img[y0:y1, x0:x1] = (220, 60, 0)
        img = np.clip(img + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)
        mask = np.zeros((h, w), np.uint8)
        mask[y0:y1, x0:x1] = 200
        Image.fromarray(img).save(root / "images" / f"{i:03d}.{fmt}")
        Image.fromarray(mask).save(root / "masks" / f"{i:03d}.png")
    return root


def test_folder_reading(tmp_path):
    root = rectangles_folder(tmp_path / "a", 3, 0, fmt="gif")
    Image.fromarray(np.full((72, 96, 3), 9, np.uint8)).save(root / "images" / "extra.jpg")
    Image.fromarray(np.where(np.arange(96) < 48, 127, 128).astype(np.uint8)[None].repeat(72, 0)).save(
        root / "masks" / "extra.png")
    pairs = flap_data.find_pairs(root)
    assert [p[0].name for p in pairs] == ["000.gif", "001.gif", "002.gif", "extra.jpg"]
    m = flap_data.read_mask(pairs[-1][1])
    assert not m[:, :48].any() and m[:, 48:].all()  # mask > 127 is flap
    X, Y, stems = flap_data.load_folder(root, (64, 32))
    assert X.shape == (4, 32, 64, 3) and Y.shape == (4, 32, 64) and stems[-1] == "extra"
    (root / "masks" / "001.png").unlink()
    with pytest.raises(ValueError, match="no mask with the same stem.*001"):
        flap_data.find_pairs(root)
    with pytest.raises(ValueError, match="missing folder"):
        flap_data.find_pairs(tmp_path / "nowhere")


def test_mask_size_mismatch_is_refused(tmp_path):
    root = rectangles_folder(tmp_path / "b", 1, 0)
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(root / "masks" / "000.png")
    with pytest.raises(ValueError, match="but its mask"):
        flap_data.load_folder(root, (64, 64))


def test_training_refuses_held_out_seeds():
    flap_data.check_training_seeds(range(1, 9001))
    with pytest.raises(ValueError, match="overlap the held-out"):
        flap_data.check_training_seeds(range(8000, 9002))
    for fresh in (80200, 81001):                       # the fresh held-out sets of issue 16
        with pytest.raises(ValueError, match="overlap the fresh held-out"):
            flap_data.check_training_seeds(range(fresh, fresh + 1))


def test_dice_loss():
    y = torch.zeros(2, 1, 8, 8)
    y[:, :, :4] = 1
    assert train_flap.dice_loss(y, y).item() == pytest.approx(0.0, abs=1e-6)
    assert train_flap.dice_loss(1 - y, y).item() == pytest.approx(1.0, abs=0.05)


def test_input_size_parsing():
    assert train_flap.parse_size("128x96") == (128, 96)
    with pytest.raises(ValueError, match="multiples of 32"):
        train_flap.parse_size("100x96")
    with pytest.raises(ValueError, match="look like"):
        train_flap.parse_size("big")


def test_train_on_a_folder_learns_the_rectangles(tmp_path):
    """`assent train flap --data DIR` on a small folder: the saved model segments held-out images."""
    from core.training import flap_eval

    train_dir = rectangles_folder(tmp_path / "train", 40, seed=1)
    test_dir = rectangles_folder(tmp_path / "test", 10, seed=2)
    parser = argparse.ArgumentParser()
    train_flap.add_arguments(parser)
    out = tmp_path / "m.pt"
    args = parser.parse_args(["--data", str(train_dir), "--epochs", "20", "--batch-size", "8", "--base", "4",
                              "--input", "64x64", "--out", str(out), "--no-card", "--threads", "1"])
    assert train_flap.run(args) == 0
    m = FlapModel.load(out)
    assert m.metadata["n_images"] == 40 and m.input_size == (64, 64)
    metrics = flap_eval.evaluate_folder(m, test_dir)
    assert metrics["images"] == 10
    assert metrics["iou"] > 0.6


def test_confusion_figures_by_hand():
    from core.training.flap_eval import Confusion

    c = Confusion()
    gt = np.zeros((10, 10), bool)
    gt[:, :5] = True  # 50 flap pixels
    pred = np.zeros((10, 10), bool)
    pred[:, 1:6] = True  # 40 TP, 10 FP, 10 FN, 40 TN
    assert c.add(pred, gt) == pytest.approx(40 / 60)
    c.add(np.zeros((10, 10), bool), np.zeros((10, 10), bool))  # nothing, correctly: IoU 1, adds 100 TN
    s = c.summary()
    assert s["iou"] == pytest.approx(40 / 60)
    assert s["precision"] == pytest.approx(40 / 50) and s["recall"] == pytest.approx(40 / 50)
    assert s["pixel_accuracy"] == pytest.approx(180 / 200)
    assert s["iou_mean"] == pytest.approx((40 / 60 + 1) / 2) and s["iou_min"] == pytest.approx(40 / 60)
    assert s["missed_flaps"] == 0 and s["false_alarms"] == 0
    c.add(gt, np.zeros((10, 10), bool))
    c.add(np.zeros((10, 10), bool), gt)
    assert c.summary()["false_alarms"] == 1 and c.summary()["missed_flaps"] == 1
    with pytest.raises(ValueError, match="differ in shape"):
        c.add(pred[:5], gt)


def test_the_relief_rule_drops_a_region_level_with_a_tilted_background_and_keeps_a_flap_on_it():
    """Issue 16: a flap is tissue lying on the background. A candidate region level with the
    (tilted) background is set aside with the reason; one standing 8 mm out of it is kept; without
    a disparity the rule cannot apply and only the area rule runs."""
    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w].astype(float)
    fb = 863.0 * 0.005
    d = 0.02 * u - 0.03 * v + 36.0                           # a tilted background plane (px)
    Z = fb / d
    flap = u < 50
    d = np.where(flap, fb / (Z - 0.008), d)                   # the flap 8 mm nearer the camera
    p = np.zeros((h, w), np.float32)
    p[:, :50] = 0.95
    p[:, 110:] = 0.95                                         # a 'flap' the network sees on bare background
    m = model(min_area=0.01, min_relief=0.0025)
    mask, dropped = m.regions(p, d, fb)
    assert mask[:, :50].all() and not mask[:, 50:].any()
    assert len(dropped) == 1 and abs(dropped[0]["relief_m"]) < 0.5e-3 and "less than 2.5 mm" in dropped[0]["why"]
    assert m.segment(p).sum() == (p >= 0.8).sum()             # no disparity: the area rule only
    with pytest.raises(ValueError, match="min_relief"):
        model(min_relief=-0.001)


def test_a_model_keeps_its_rule_in_its_metadata(tmp_path):
    path = tmp_path / "m.pt"
    save_unet(constant_net(0.0), path, metadata={"input_size": [64, 64], "stereo": asdict(StereoConfig()),
                                                  "threshold": 0.8, "min_area": 0.02, "min_relief": 0.0025})
    m = FlapModel.load(path)
    assert (m.min_area, m.min_relief) == (0.02, 0.0025)
    assert FlapModel.load(path, min_relief=0.0).min_relief == 0.0


def test_the_instruments_predicted_silhouette_is_not_a_flap():
    """Issue 16: the U-Net's "flap" on the instrument stands far out of the background and passed the
    relief rule. Told where the instrument is (its predicted silhouette, grown by the model's margin),
    the detector counts those pixels neither for the region's area nor its relief nor the
    background: a region that is the instrument is dropped, saying so; a flap next to it is kept,
    its mask the U-Net's, whole; a silhouette of the wrong shape is refused."""
    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w].astype(float)
    fb = 863.0 * 0.005
    d = 0.02 * u - 0.03 * v + 36.0                            # the background plane (px)
    Z = fb / d
    flap, tool = u < 50, (v > 40) & (v < 56) & (u > 90)        # a shaft from the right border
    d = np.where(flap, fb / (Z - 0.008), d)                   # the flap 8 mm out of the background
    d = np.where(tool, fb / (Z - 0.06), d)                    # the shaft 60 mm out
    p = np.zeros((h, w), np.float32)
    p[flap] = p[tool] = 0.95
    m = model(min_area=0.01, min_relief=0.0025, instrument_margin=3)
    without, _ = m.regions(p, d, fb)
    assert without[tool].all()                                # no cue: the instrument passes as a flap
    predicted = (v > 42) & (v < 54) & (u > 93)                # off by ≤ 3 px (the registration's error)
    mask, dropped = m.regions(p, d, fb, predicted)
    assert mask[flap].all() and not mask[~flap].any()
    assert len(dropped) == 1 and "the instrument" in dropped[0]["why"]
    assert np.array_equal(m.segment(p, d, fb, np.zeros((h, w), bool)), without)   # none in view: as before
    with pytest.raises(ValueError, match="differ in shape"):
        m.regions(p, d, fb, predicted[:, :100])
    with pytest.raises(ValueError, match="instrument_margin"):
        model(instrument_margin=-1)
