"""Training the flap U-Net on a user's recordings (issue 16, ``assent train flap --data DIR``): split by
recording, paper 003's augmentations, threshold/early stopping on the validation recordings with
flap-free frames as false alarms, output only where ``--out`` says. Synthetic recordings (drawn
with numpy, no simulator)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from core.training.flap_recipe import augment, frame_scores, load_recordings, split_recordings


def _write_recordings(root: Path, n: int = 6, frames: int = 4, free: tuple[int, ...] = (1, 4), size=(96, 64)):
    """Recordings of a 'DM': a warm disc (the flap) from the left on a blue background; recordings in
    ``free`` have no flap; a grey bar (the tool) in every other frame, labelled in tools/."""
    rng = np.random.default_rng(0)
    w, h = size
    v, u = np.mgrid[0:h, 0:w]
    for r in range(n):
        rec = root / f"rec{r}"
        for sub in ("images", "masks", "tools"):
            (rec / sub).mkdir(parents=True)
        edge = rng.uniform(0.35, 0.6) * w
        for k in range(frames):
            img = np.zeros((h, w, 3), np.uint8)
            img[..., 2] = 150 + rng.integers(0, 20)
            flap = (u < edge + 3 * k) & (r not in free)
            img[flap] = (230, 120, 20)
            tool = (np.abs(v - h // 2) < 3) & (u > w // 2) & (k % 2 == 0)
            img[tool] = (90, 90, 90)
            flap &= ~tool
            Image.fromarray(img).save(rec / "images" / f"{k:03d}.png")
            Image.fromarray((flap * 255).astype(np.uint8)).save(rec / "masks" / f"{k:03d}.png")
            Image.fromarray((tool * 255).astype(np.uint8)).save(rec / "tools" / f"{k:03d}.png")


def test_the_split_keeps_recordings_whole_and_puts_a_flap_free_one_in_validation(tmp_path):
    _write_recordings(tmp_path)
    data = load_recordings(tmp_path, (64, 64))
    assert len(data.names) == 24 and data.recordings == [f"rec{i}" for i in range(6)]
    train, val, test = split_recordings(data, 2, 1, seed=3)
    assert not (set(train) & set(val)) and not (set(val) & set(test)) and not (set(train) & set(test))
    assert sorted(train + val + test) == data.recordings and len(val) == 2 and len(test) == 1
    assert len(set(val) & {"rec1", "rec4"}) == 1 and len(set(train) & {"rec1", "rec4"}) == 1   # one each
    for r in data.recordings:                                     # no recording's frames on two sides
        assert sum(r in s for s in (train, val, test)) == 1
    assert split_recordings(data, ["rec2"], ["rec5"])[1:] == (["rec2"], ["rec5"])
    with pytest.raises(ValueError, match="rec9"):
        split_recordings(data, ["rec9"])
    with pytest.raises(ValueError, match=r"\['rec2'\] already drawn for validation"):
        split_recordings(data, ["rec2"], ["rec2", "rec5"])
    with pytest.raises(ValueError, match="at least one recording"):
        split_recordings(data, 6)
    _write_recordings(tmp_path / "more", n=8, frames=1, free=(0, 3, 6))
    more = load_recordings(tmp_path / "more", (64, 64))
    train, val, test = split_recordings(more, 2, 2, seed=1)
    for part in (train, val, test):                               # three flap-free: one for each part
        assert len(set(part) & {"rec0", "rec3", "rec6"}) == 1


def test_augmentations_move_the_depth_map_and_the_label_together_and_paste_the_instrument():
    gen = torch.Generator().manual_seed(0)
    y = torch.zeros(16, 1, 64, 64)
    y[:, :, 10:40, 5:30] = 1.0
    x = y.repeat(1, 3, 1, 1) * 0.8                                # the DM shows the label exactly
    xa, ya = augment(x, y, gen, rotate=20.0, paste=0.0)
    assert torch.allclose(xa[:, 0], 0.8 * ya[:, 0], atol=1e-5)     # rotation/zoom/flip applied alike
    assert not torch.allclose(ya, y)                               # and something moved
    flipped = [(ya[i, 0, :, :32].sum() < ya[i, 0, :, 32:].sum()).item() for i in range(16)]
    assert any(flipped) and not all(flipped)                       # flips both ways
    tool_m = torch.zeros(1, 1, 64, 64)
    tool_m[:, :, 20:24, :] = 1.0
    tool_x = torch.full((1, 3, 64, 64), 0.3)
    xp, yp = augment(x, y, gen, rotate=0.0, tool_x=tool_x, tool_m=tool_m, paste=1.0)
    # with paste=1 every frame gets the tool (then its own affine): where the pasted DM shows the
    # tool's value, the label is cleared
    on_tool = (xp[:, 0] - 0.3).abs() < 1e-4
    assert on_tool.any() and (yp[:, 0][on_tool] < 1e-4).all()


def test_a_detection_on_a_flap_free_frame_is_a_false_alarm_scoring_zero():
    gt = np.zeros((3, 8, 8), np.float32)
    gt[0, :, :4] = 1.0                                              # frame 0 has a flap, 1 and 2 do not
    prob = np.zeros((3, 8, 8), np.float32)
    prob[0, :, :4] = 0.9
    prob[1, :2, :2] = 0.95                                          # a false alarm
    s = frame_scores(prob, gt, 0.8, 0.0)
    assert s["false_alarms"] == 1 and s["frames_without_flap"] == 2
    assert s["score"] == pytest.approx((1.0 + 0.0 + 1.0) / 3)
    assert frame_scores(prob, gt, 0.8, 0.1)["false_alarms"] == 0    # 4 px < 10 % of 64: dropped as noise
    assert s["precision"] == pytest.approx(32 / 36) and s["pixel_accuracy"] == pytest.approx(188 / 192)


def test_train_flap_on_recordings_writes_only_where_out_says(tmp_path, monkeypatch):
    """The whole command on six small recordings: no simulator, nothing but ``--out`` and its card
    written (the working directory stays empty), the split by recording in the weights' metadata,
    and the held-out recording's pixel accuracy and precision in the card beside the paper's."""
    from server.cli import main

    data, work, out = tmp_path / "data", tmp_path / "work", tmp_path / "models" / "mine.pt"
    _write_recordings(data)
    work.mkdir()
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    monkeypatch.chdir(work)
    rc = main(["train", "flap", "--data", str(data), "--out", str(out), "--epochs", "3", "--threads", "1",
               "--val-recordings", "rec1,rec2", "--test-recordings", "rec3,rec4", "--seed", "2"])
    assert rc in (0, None)
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert sorted(set(after) - set(before)) == [Path("models"), Path("models/mine.md"), Path("models/mine.pt")]
    assert not os.listdir(work)
    from core.perception.unet import load_unet

    _, meta = load_unet(out)
    assert meta["recordings"]["validation"] == ["rec1", "rec2"] and meta["recordings"]["test"] == ["rec3", "rec4"]
    assert not {"rec3", "rec4"} & set(meta["recordings"]["train"]) and meta["recordings"]["frames"]["test"] == 8
    assert meta["test"]["frames_without_flap"] == 4 and 0.0 < meta["threshold"] < 1.0
    card = (out.with_suffix(".md")).read_text()
    assert "rec4" in card and "80.9 %" in card and "72.6 %" in card
    json.dumps(meta)                                                  # the metadata is plain JSON


def test_train_flap_on_data_refuses_a_missing_out_and_a_bad_folder(tmp_path):
    from server.cli import main

    _write_recordings(tmp_path / "d", n=2)
    with pytest.raises((ValueError, SystemExit), match="--out"):
        main(["train", "flap", "--data", str(tmp_path / "d"), "--epochs", "1"])
    (tmp_path / "empty").mkdir()
    with pytest.raises((ValueError, SystemExit), match="recording folders"):
        main(["train", "flap", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "m.pt"), "--epochs", "1"])
    assert not (tmp_path / "m.pt").exists()


def test_train_flap_on_data_refuses_a_frame_without_mask_and_an_unknown_recording(tmp_path):
    """Bad input is named, and nothing is written: a frame whose mask is missing, a held-out
    recording that is not in the data."""
    from server.cli import main

    data, out = tmp_path / "d", tmp_path / "out" / "m.pt"
    _write_recordings(data, n=4)
    with pytest.raises(ValueError, match="rec9"):
        main(["train", "flap", "--data", str(data), "--out", str(out), "--epochs", "1", "--test-recordings", "rec9"])
    (data / "rec2" / "masks" / "001.png").unlink()
    with pytest.raises(ValueError, match="no mask"):
        main(["train", "flap", "--data", str(data), "--out", str(out), "--epochs", "1"])
    assert not out.parent.exists()


def test_train_flap_on_data_starts_from_the_weights_it_is_given_and_refuses_a_mismatched_input(tmp_path):
    """``--init PT``: the recipe trains a copy of those weights (with a learning rate of 1e-12 they
    come back unchanged, where a fresh U-Net's differ), the weights' sha256 in the metadata; a model
    of another input size, or no file, is refused before anything is written."""
    import hashlib

    from core.perception.unet import load_unet
    from server.cli import main

    data = tmp_path / "data"
    _write_recordings(data)
    first, tuned, fresh = (tmp_path / f"{n}.pt" for n in ("first", "tuned", "fresh"))
    common = ["--epochs", "1", "--threads", "1", "--val-recordings", "rec1,rec2", "--test-recordings", "rec3",
              "--no-card"]
    main(["train", "flap", "--data", str(data), "--out", str(first), "--seed", "2", *common])
    main(["train", "flap", "--data", str(data), "--out", str(tuned), "--init", str(first), "--lr", "1e-12",
          "--seed", "3", *common])
    main(["train", "flap", "--data", str(data), "--out", str(fresh), "--lr", "1e-12", "--seed", "3", *common])
    (a, _), (b, meta), (c, _) = (load_unet(p) for p in (first, tuned, fresh))
    weights = [k for k, v in a.state_dict().items() if k.endswith("weight") and v.ndim == 4]
    assert all(torch.equal(a.state_dict()[k], b.state_dict()[k]) for k in weights)
    assert not all(torch.equal(a.state_dict()[k], c.state_dict()[k]) for k in weights)
    assert meta["train"]["init"]["sha256"] == hashlib.sha256(first.read_bytes()).hexdigest()
    with pytest.raises(ValueError, match="input"):
        main(["train", "flap", "--data", str(data), "--out", str(tmp_path / "x.pt"), "--init", str(first),
              "--input", "96x64", *common])
    with pytest.raises(ValueError, match="no weights"):
        main(["train", "flap", "--data", str(data), "--out", str(tmp_path / "x.pt"), "--init", str(tmp_path / "no.pt"),
              *common])
    assert not (tmp_path / "x.pt").exists()
