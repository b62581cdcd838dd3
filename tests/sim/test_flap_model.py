"""The shipped flap U-Net against its card, on freshly rendered held-out scenes.

The card (models/flap_unet.md) reports the held-out evaluation on scenes 9001…9200; here the
first 20 of them are rendered afresh and run through the whole pipeline (SGBM → DM → U-Net →
threshold 0.8) at 640×480. Twenty scenes are a sample of the 200, so the figures are allowed a
small margin under the card's.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from core.perception.flap import DEFAULT_MODEL_PATH, FlapDetection, FlapModel, NothingDetected, detect_flap
from core.training.flap_eval import evaluate_scenes

CARD = DEFAULT_MODEL_PATH.with_suffix(".md")
N_SCENES, FIRST_SEED = 20, 9001
MARGIN = 0.05


def card_metrics() -> dict:
    text = CARD.read_text()
    block = re.search(r"## Metrics.*?```json\n(.*?)\n```", text, re.S)
    assert block, f"{CARD} has no JSON metrics block"
    return json.loads(block.group(1))


@pytest.fixture(scope="module")
def model() -> FlapModel:
    return FlapModel.load(DEFAULT_MODEL_PATH)


def test_card_names_the_shipped_weights():
    text = CARD.read_text()
    sha = hashlib.sha256(Path(DEFAULT_MODEL_PATH).read_bytes()).hexdigest()
    assert f"`{sha}`" in text
    assert DEFAULT_MODEL_PATH.stat().st_size < 8e6  # a few MB
    assert "assent train flap" in text


def test_held_out_scenes_match_the_card(model):
    card = card_metrics()
    got = evaluate_scenes(model, N_SCENES, FIRST_SEED)  # rendered afresh, no cache
    assert got["images"] == N_SCENES
    for key in ("iou", "precision", "recall"):
        assert got[key] >= card[key] - MARGIN, (key, got[key], card[key])
    assert got["iou"] >= 0.85


@pytest.mark.parametrize("name", ["flap-left", "flap-right", "flap-bottom"])
def test_named_scenes(model, name):
    """The console's scenes: the mask and the depths the planner reads, against ground truth."""
    from core.sim.render import render_scene
    from core.sim.scenes import load_scene

    frame = render_scene(load_scene(name))
    det = detect_flap(frame, model)
    assert isinstance(det, FlapDetection)
    gt = frame.mask("flap")
    iou = (det.mask & gt).sum() / (det.mask | gt).sum()
    assert iou >= 0.85, iou
    Z = frame.depth
    assert abs(det.Z_flap - np.median(Z[gt])) < 3e-3  # m
    assert abs(det.Z_background - np.median(Z[frame.mask("background")])) < 3e-3


def test_no_flap_in_view_is_reported(model):
    from core.sim.render import render_scene
    from core.sim.scenes import load_scene

    spec = load_scene("flap-left")
    spec = replace(spec, flap=replace(spec.flap, root_xy=(1.0, 1.0)))  # flap far out of view
    frame = render_scene(spec)
    assert not frame.mask("flap").any()
    det = detect_flap(frame, model)
    assert isinstance(det, NothingDetected)
    assert det.message == "no tissue flap detected"


def test_flap_free_scenes_the_relief_rule_and_the_instrument_cue(model):
    """Issue 16 ("no flap, no plan"): the first 10 flap-free scenes of seeds 9201… (development
    for this rule), rendered afresh, through the whole pipeline. Without the rule these weights
    answer "flap" on 5 of them, with the 2.5 mm rule alone on 2 (9201, 2.6 mm out of the plane;
    9202, the instrument), with the shipped rule (instruments set aside, 3.0 mm) on none; each
    step only ever removes detections. The card's fresh held-out figures are the target's."""
    from core.training.flap_data import render_frames
    from core.training.flap_eval import scene_instruments

    card = card_metrics()
    assert card["flap_free_scenes"] >= 50
    assert card["false_alarm_rate"] <= 1 / 50, card["false_alarm_rate"]
    assert (model.min_area, model.min_relief, model.instrument_margin) == (0.02, 0.003, 20.0)
    no_rule = replace(model, min_area=0.005, min_relief=0.0, instrument_margin=0.0)
    old_rule = replace(model, min_relief=0.0025, instrument_margin=0.0)
    counts = np.zeros(3, int)
    for seed, frame in render_frames(range(9201, 9211), "flap-free scenes", flap_free=True):
        assert not frame.mask("flap").any()
        found = np.array([isinstance(detect_flap(frame, no_rule), FlapDetection),
                          isinstance(detect_flap(frame, old_rule), FlapDetection),
                          isinstance(detect_flap(frame, model, scene_instruments(seed, True)), FlapDetection)])
        assert found[0] >= found[1] >= found[2]                         # each step only removes
        counts += found
    assert counts.tolist() == [5, 2, 0]


@pytest.mark.parametrize("seed", [9202, 9262])
def test_the_instrument_is_not_a_flap(model, seed):
    """Issue 16: held-out flap-free scenes where the U-Net calls the instrument a flap, and the
    instrument stands far out of the background, so the relief rule alone keeps it. Told where the
    instrument is predicted (its kinematics, registration and the camera model, as the retraction
    gesture tells it), the detector answers "no tissue flap detected" and says why."""
    from core.training.flap_data import render_scene
    from core.training.flap_eval import scene_instruments

    frame = render_scene(seed, flap_free=True)
    assert not frame.mask("flap").any() and frame.mask("tool").mean() > 0.01
    assert isinstance(detect_flap(frame, model), FlapDetection)           # without the cue: a false alarm
    det = detect_flap(frame, model, scene_instruments(seed, flap_free=True))
    assert isinstance(det, NothingDetected) and det.message == "no tissue flap detected"
    assert any("the instrument" in d["why"] for d in det.dropped)


@pytest.mark.parametrize("seed", [5043, 5051])
def test_a_flap_beside_the_instrument_is_still_found(model, seed):
    """Development scenes where the instrument lies over the flap (3–4 % of the image, flap pixels,
    set aside with the margin): with the cue the flap is kept, its mask the U-Net's, against ground truth."""
    from core.training.flap_data import render_scene
    from core.training.flap_eval import scene_instruments

    frame = render_scene(seed)
    tools = scene_instruments(seed)
    gt = frame.mask("flap")
    assert tools is not None and (model.instrument_zone(tools, gt.shape) & gt).mean() > 0.02   # 3–4 % set aside
    det = detect_flap(frame, model, tools)
    assert isinstance(det, FlapDetection)
    assert (det.mask & gt).sum() / (det.mask | gt).sum() >= 0.80       # (the U-Net's region holds the instrument too)
    plain = detect_flap(frame, model)
    assert isinstance(plain, FlapDetection) and np.array_equal(det.mask, plain.mask)
