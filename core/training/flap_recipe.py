"""Training the flap U-Net on a user's own frames (``assent train flap --data DIR``, issue 16).

A lab with endoscope recordings has a few hundred labelled frames from a handful of recordings;
consecutive frames of one recording are nearly the same picture. The recipe is made for that:

* **split by recording** — validation (and an optional test set) are whole recordings, never
  frames of a recording the network trains on; a flat folder (``DIR/images`` + ``DIR/masks``) is
  read as independent images, each its own group;
* **paper 003's augmentations** (§II-C): random rotation (±``rotate`` degrees), horizontal and
  vertical flips, zoom (a crop of 80–100 % of each side), and the *pasted instrument* of Fig. 5 — the
  depth-map pixels of a labelled tool (``<recording>/tools/``) from one frame laid over another
  frame, where the flap label is cleared (the tool is in front of it);
* **threshold and early stopping chosen on the validation recordings**: after each epoch the
  network's output on them is binarised at every threshold of a grid; the score is the mean per
  frame of the IoU, where a frame without a flap scores 1 when nothing is detected and 0 when
  anything is — a false alarm (regions under ``min_area`` dropped, as at run time); training stops
  ``patience`` epochs after the best score and keeps that epoch's weights and threshold;
* **test recordings** (``test``) are touched only once, at the end: pixel accuracy, precision (the
  paper's 80.9 % and 72.6 %), recall, IoU and the false alarms on their flap-free frames.

Everything runs at the network's input size (64×64 in the paper); no simulator is used.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from core.bench.common import progress
from core.perception.unet import UNet

THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


@dataclass(frozen=True, kw_only=True)
class Recordings:
    """Frames at the network's input size: images N×h×w×3 uint8 (DMs), flap masks and tool masks
    N×h×w float32 in [0, 1] (area-resized), the recording of each frame, and the frames' names."""

    X: np.ndarray
    Y: np.ndarray
    tools: np.ndarray
    recording: np.ndarray
    names: tuple[str, ...]
    has_tools: np.ndarray

    @property
    def recordings(self) -> list[str]:
        return sorted(set(self.recording.tolist()))

    def select(self, recs) -> np.ndarray:
        return np.isin(self.recording, list(recs))


def recording_folders(data_dir: str | Path) -> dict[str, Path]:
    """The recordings of a data folder: ``{name: folder}`` for each sub-folder with ``images/`` and
    ``masks/``; a flat folder (``DIR/images``, ``DIR/masks``) is ``{"": DIR}``."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ValueError(f"no such data folder: {data_dir}")
    if (data_dir / "images").is_dir():
        return {"": data_dir}
    recs = {p.name: p for p in sorted(data_dir.iterdir()) if (p / "images").is_dir() and (p / "masks").is_dir()}
    if not recs:
        raise ValueError(f"{data_dir} has neither images/ + masks/ nor recording folders <name>/images + <name>/masks")
    return recs


def load_recordings(data_dir: str | Path, input_size: tuple[int, int]) -> Recordings:
    """Every frame of every recording of ``data_dir`` at ``input_size = (w, h)``. A flat folder's
    images are each their own recording (named by stem)."""
    from core.training.flap_data import _files, find_pairs, read_image, read_mask

    X, Y, T, rec, names, has_t = [], [], [], [], [], []
    for name, folder in recording_folders(data_dir).items():
        tools = _files(folder / "tools") if (folder / "tools").is_dir() else {}
        for ip, mp in progress(find_pairs(folder), f"loading {name or folder.name}"):
            img, mask = read_image(ip), read_mask(mp)
            if img.shape[:2] != mask.shape:
                raise ValueError(f"{ip} is {img.shape[1]}×{img.shape[0]} but its mask is "
                                 f"{mask.shape[1]}×{mask.shape[0]}")
            X.append(cv2.resize(img, input_size, interpolation=cv2.INTER_AREA))
            Y.append(cv2.resize(mask.astype(np.float32), input_size, interpolation=cv2.INTER_AREA))
            tool = read_mask(tools[ip.stem]) if ip.stem in tools else np.zeros(mask.shape, bool)
            T.append(cv2.resize(tool.astype(np.float32), input_size, interpolation=cv2.INTER_AREA))
            rec.append(name or ip.stem)
            names.append(f"{name}/{ip.stem}" if name else ip.stem)
            has_t.append(ip.stem in tools)
    return Recordings(X=np.stack(X), Y=np.stack(Y), tools=np.stack(T), recording=np.array(rec), names=tuple(names),
                      has_tools=np.array(has_t))


def split_recordings(data: Recordings, val: int | list[str], test: int | list[str] = 0,
                     seed: int = 1) -> tuple[list[str], list[str], list[str]]:
    """(train, validation, test) recording names. Counts are drawn with ``seed``: the validation
    set first, then the test set, each given one recording without a flap when at least two are
    left (so that training keeps one), the rest drawn from the recordings with a flap."""
    recs = data.recordings
    flap_free = {r for r in recs if not (data.Y[data.select([r])] > 0.5).any()}

    def take(spec, pool: list[str], rng) -> list[str]:
        if isinstance(spec, (list, tuple)):
            taken = [r for r in spec if r in recs and r not in pool]
            if taken:
                raise ValueError(f"recording(s) {taken} already drawn for validation (seed {seed}): name the "
                                 "validation recordings too, or hold out others")
            bad = [r for r in spec if r not in pool]
            if bad:
                raise ValueError(f"recording(s) {bad} not in {data_dir_hint(pool)}")
            return list(spec)
        n = int(spec)
        if n == 0:
            return []
        order = [pool[i] for i in rng.permutation(len(pool))]
        free = [r for r in order if r in flap_free]
        picked = free[:1] if len(free) >= 2 else []
        picked += [r for r in order if r not in flap_free][:n - len(picked)]
        picked += [r for r in free if r not in picked][:n - len(picked)]
        return picked

    rng = np.random.default_rng(seed)
    val_r = take(val, recs, rng)
    rest = [r for r in recs if r not in val_r]
    test_r = take(test, rest, rng)
    train_r = [r for r in rest if r not in test_r]
    if not val_r or not train_r:
        shown = ", ".join(recs[:6]) + ("…" if len(recs) > 6 else "")
        raise ValueError(f"need at least one recording for training and one for validation; the data has "
                         f"{len(recs)} ({shown}) and {len(test_r)} held out for testing")
    return train_r, val_r, test_r


def data_dir_hint(pool: list[str]) -> str:
    return "the data's recordings: " + ", ".join(pool[:8]) + ("…" if len(pool) > 8 else "")


def _tensors(X: np.ndarray, *masks: np.ndarray) -> tuple[torch.Tensor, ...]:
    return (torch.from_numpy(X).permute(0, 3, 1, 2).float().div_(255.0),
            *(torch.from_numpy(m)[:, None].float() for m in masks))


def augment(x: torch.Tensor, y: torch.Tensor, gen: torch.Generator, *, rotate: float = 20.0,
            tool_x: torch.Tensor | None = None, tool_m: torch.Tensor | None = None,
            paste: float = 0.3) -> tuple[torch.Tensor, torch.Tensor]:
    """Paper 003 §II-C on a batch (N×3×h×w DMs in [0, 1], N×1×h×w masks): the pasted instrument
    (with probability ``paste``, a tool's DM pixels from the bank ``tool_x``/``tool_m`` laid on the
    frame, the flap label cleared under it), then one random affine per frame — rotation within
    ±``rotate``°, zoom to 80–100 %, flips about either axis — applied to DM and mask alike
    (outside the frame: black, the DM's "no disparity")."""
    n = x.shape[0]
    if tool_x is not None and len(tool_x) and paste > 0:
        do = torch.rand(n, generator=gen) < paste
        pick = torch.randint(len(tool_x), (n,), generator=gen)
        m = tool_m[pick] * do[:, None, None, None]
        x = x * (1 - m) + tool_x[pick] * m
        y = y * (1 - m)
    a = (torch.rand(n, generator=gen) * 2 - 1) * np.radians(rotate)
    s = 0.8 + 0.2 * torch.rand(n, generator=gen)
    fx = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0)
    fy = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0)
    cx = (torch.rand(n, generator=gen) * 2 - 1) * (1 - s)
    cy = (torch.rand(n, generator=gen) * 2 - 1) * (1 - s)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0], theta[:, 0, 1] = s * torch.cos(a) * fx, -s * torch.sin(a) * fy
    theta[:, 1, 0], theta[:, 1, 1] = s * torch.sin(a) * fx, s * torch.cos(a) * fy
    theta[:, 0, 2], theta[:, 1, 2] = cx, cy
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return (F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False),
            F.grid_sample(y, grid, mode="bilinear", padding_mode="zeros", align_corners=False))


def _predict(net: UNet, x: torch.Tensor) -> np.ndarray:
    net.eval()
    with torch.inference_mode():
        return torch.cat([torch.sigmoid(net(x[i:i + 64])) for i in range(0, len(x), 64)])[:, 0].numpy()


def _drop_small(mask: np.ndarray, min_area: float) -> np.ndarray:
    if min_area <= 0 or not mask.any():
        return mask
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area * mask.size
    return keep[labels]


def frame_scores(prob: np.ndarray, gt: np.ndarray, threshold: float, min_area: float) -> dict:
    """Pooled pixel figures and per-frame scores of probabilities N×h×w against masks N×h×w (> 0.5
    is flap): ``score`` is the mean per frame of the IoU, a flap-free frame scoring 1 with nothing
    detected and 0 with anything (a false alarm)."""
    tp = fp = fn = tn = 0
    per, false_alarms, free = [], 0, 0
    for p, g in zip(prob, gt > 0.5):
        m = _drop_small(p >= threshold, min_area)
        a, b, c = int((m & g).sum()), int((m & ~g).sum()), int((~m & g).sum())
        tp, fp, fn, tn = tp + a, fp + b, fn + c, tn + m.size - a - b - c
        if not g.any():
            free += 1
            false_alarms += int(m.any())
            per.append(0.0 if m.any() else 1.0)
        else:
            per.append(a / (a + b + c))

    def ratio(x, y):
        return x / y if y else float("nan")

    return {"score": float(np.mean(per)) if per else float("nan"), "iou": ratio(tp, tp + fp + fn),
            "precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn),
            "pixel_accuracy": ratio(tp + tn, tp + fp + fn + tn), "frames": len(per),
            "frames_without_flap": free, "false_alarms": false_alarms}


@dataclass
class RecipeResult:
    net: UNet
    threshold: float
    history: list[dict] = field(default_factory=list)
    best_epoch: int = 0
    validation: dict = field(default_factory=dict)
    test: dict | None = None


def train_on_recordings(data: Recordings, train: list[str], val: list[str], test: list[str] = (), *,
                        epochs: int = 200, patience: int = 25, seed: int = 1, base: int = 8, batch_size: int = 8,
                        lr: float = 1e-3, min_area: float = 0.005, rotate: float = 20.0, paste: float = 0.3,
                        augment_on: bool = True, pooled_dice: bool = True, init: UNet | None = None) -> RecipeResult:
    """The recipe of the module docstring. Dice loss (pooled over the batch: flap-free frames weigh
    as pixels, see :func:`core.training.flap.dice_loss`), Adam (``lr``, cosine decay to 5 %).
    ``init``: a trained U-Net to start from (a copy is trained; e.g. the simulator-trained model,
    fine-tuned on a lab's few recordings), else a fresh one of width ``base``."""
    from core.training.flap import dice_loss

    if set(train) & set(val) or set(train) & set(test) or set(val) & set(test):
        raise ValueError("training, validation and test recordings must be disjoint")
    tr, va, te = data.select(train), data.select(val), data.select(list(test))
    if tr.sum() < 2 or va.sum() < 1:
        raise ValueError(f"need ≥ 2 training frames and ≥ 1 validation frame, got {tr.sum()} and {va.sum()}")
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    x_tr, y_tr = _tensors(data.X[tr], data.Y[tr])
    x_va = _tensors(data.X[va])[0]
    bank = tr & data.has_tools & (data.tools.reshape(len(data.tools), -1).max(axis=1) > 0.5)
    tool_x, tool_m = (None, None)
    if bank.any():
        tool_x, tool_m = _tensors(data.X[bank], (data.tools[bank] > 0.5).astype(np.float32))
    if init is not None:
        if init.config.get("in_channels", 3) != 3 or init.config.get("out_channels", 1) != 1:
            raise ValueError(f"the U-Net to start from must map 3 channels to 1, got {init.config}")
        net = copy.deepcopy(init)
    else:
        net = UNet(in_channels=3, out_channels=1, base=base)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    steps = -(-len(x_tr) // batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs * steps, eta_min=lr * 0.05)
    best = (-1.0, None, 0.5, 0)
    history: list[dict] = []
    bar = progress(range(epochs), "training flap U-Net on recordings", total=epochs)
    for epoch in bar:
        net.train()
        order = torch.randperm(len(x_tr), generator=gen)
        losses = []
        for b in range(steps):
            sel = order[b * batch_size:(b + 1) * batch_size]
            xb, yb = x_tr[sel], y_tr[sel]
            if augment_on:
                xb, yb = augment(xb, yb, gen, rotate=rotate, tool_x=tool_x, tool_m=tool_m, paste=paste)
            opt.zero_grad()
            loss = dice_loss(torch.sigmoid(net(xb)), yb, pooled=pooled_dice)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
        prob = _predict(net, x_va)
        by_t = {t: frame_scores(prob, data.Y[va], t, min_area) for t in THRESHOLDS}
        t_best = max(THRESHOLDS, key=lambda t: (by_t[t]["score"], t))
        v = by_t[t_best]
        history.append({"epoch": epoch + 1, "train_dice_loss": float(np.mean(losses)), "val_score": v["score"],
                        "val_threshold": t_best, "val_iou": v["iou"], "val_false_alarms": v["false_alarms"]})
        if v["score"] > best[0]:
            best = (v["score"], copy.deepcopy(net.state_dict()), t_best, epoch + 1)
        if epoch + 1 - best[3] >= patience:
            break
    net.load_state_dict(best[1])
    net.eval()
    threshold = best[2]
    out = RecipeResult(net=net, threshold=threshold, history=history, best_epoch=best[3],
                       validation=frame_scores(_predict(net, x_va), data.Y[va], threshold, min_area))
    if te.any():
        out.test = frame_scores(_predict(net, _tensors(data.X[te])[0]), data.Y[te], threshold, min_area)
    return out


def evaluate_recordings(net: UNet, data: Recordings, recs: list[str], threshold: float, min_area: float) -> dict:
    """:func:`frame_scores` of ``net`` on the frames of recordings ``recs``."""
    sel = data.select(recs)
    return frame_scores(_predict(net, _tensors(data.X[sel])[0]), data.Y[sel], threshold, min_area)


__all__ = ["Recordings", "RecipeResult", "recording_folders", "load_recordings", "split_recordings", "augment",
           "frame_scores", "train_on_recordings", "evaluate_recordings", "THRESHOLDS"]
