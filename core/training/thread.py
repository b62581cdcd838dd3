"""``assent train thread``: the semi-supervised thread U-Net of paper 002 §III-B (eq. 1–3).

A student U-Net learns from labelled images through L_S + λ1·L_cont and from unlabelled images
through λ2·L_cons against its mean teacher (an EMA of the student); λ1, λ2 follow the sigmoid
ramp-up. Images come from the generator (``core.training.thread_data``: labelled seeds 0…,
unlabelled seeds 100 000…, never the held-out seeds ≥ 1 000 000 used by ``assent eval thread``);
``--images DIR`` trains on a user's folder of ``NAME.png`` + ``NAME_mask.png`` pairs instead of the
generated labelled set.

CPU budget: the networks see 128×128 crops (by default), 70 % of the labelled crops centred on a
random thread pixel, the rest (and all unlabelled crops) uniformly random; flips, 90° turns and a
colour jitter augment them; the perturbations sζ, tζ of eq. (1) are independent brightness /
contrast / Gaussian-noise draws on the same crop; with ``--student-shuffle P`` sζ also permutes the
student's colour channels (probability P) while the teacher sees the original colours — the
teacher's mask is the target whatever the hue, which is what the low-contrast failures (a thread of
nearly the tissue's colour) lack; with ``--ridge-crops F`` a fraction F of the unlabelled crops is
centred on a ridge pixel (:func:`ridge_centres`, label-free) rather than anywhere, so the
consistency term sees thread-like lines instead of mostly empty tissue. The shipped network is
the teacher (the EMA weights), in every run, so an ablation without unlabelled images differs only
by its data.
Evaluation is at full resolution (the U-Net is fully convolutional).

``--bn-labelled-only`` (the default; ``--no-bn-labelled-only`` turns it off): the student's and
the teacher's forward passes on the perturbed unlabelled crops still normalise by that batch's
statistics but leave BatchNorm's running statistics alone (momentum 0 for those passes). Without
it the teacher — the shipped network — keeps updating its own running statistics from perturbed,
mostly background unlabelled crops every step (the EMA mixes in only 1 − α of the student's), so
the statistics it uses at inference do not match those its
weights were fitted under. With it the running statistics come from the labelled crops only
(student), and reach the teacher only through the EMA.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import shlex
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from core.perception.thread_seg import PixelShuffleUNet, build_thread_net, transplant
from core.perception.thread_seg import image_tensor as to_tensor
from core.perception.unet import UNet, load_unet, save_unet
from core.training import thread_data
from core.training.thread_losses import (
    consistency_loss,
    contour_loss,
    distillation_loss,
    ema_decay,
    ema_update,
    sigmoid_rampup,
    supervised_loss,
)
from core.versions import file_sha256 as sha256


def add_arguments(parser) -> None:
    parser.add_argument("--labelled", type=int, default=60, help="generated labelled images (default 60)")
    parser.add_argument("--unlabelled", type=int, default=480, help="generated unlabelled images (default 480)")
    parser.add_argument("--images", default=None, help="folder of NAME.png + NAME_mask.png pairs used as the labelled set")
    parser.add_argument("--steps", type=int, default=10000, help="optimiser steps (default: the shipped model's 10 000)")
    parser.add_argument("--batch", type=int, default=4, help="labelled crops per step (as many unlabelled)")
    parser.add_argument("--crop", type=int, default=128, help="crop side (px), a multiple of 2**depth")
    parser.add_argument("--base", type=int, default=8, help="U-Net width of the first level")
    parser.add_argument("--depth", type=int, default=4, help="U-Net levels")
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--lambda-cont", type=float, default=0.1, help="λ1 after ramp-up")
    parser.add_argument("--lambda-cons", type=float, default=100.0, help="λ2 after ramp-up (default 100)")
    parser.add_argument("--rampup", type=float, default=0.4, help="ramp-up length, fraction of the steps")
    parser.add_argument("--ema", type=float, default=0.97, help="the teacher's EMA decay α_max")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (1: on a shared, oversubscribed CPU more threads only spin)")
    parser.add_argument("--cache", default=str(thread_data.DEFAULT_CACHE), help="rendered-image cache folder")
    parser.add_argument("--out", default="models/thread_unet.pt", help="weights file; a JSON log is written beside it")
    parser.add_argument("--bn-labelled-only", action=argparse.BooleanOptionalAction, default=True,
                        help="BatchNorm running statistics from the labelled crops only (default; see the module docstring)")
    parser.add_argument("--validation", type=int, default=50,
                        help="validation images (seeds from 1 500 000) on which the threshold, the minimum group "
                             "size and the linking distance are chosen after training (0: keep 0.5 and no filter)")
    parser.add_argument("--channel-shuffle", type=float, default=0.0,
                        help="probability of permuting a crop's colour channels (default 0)")
    parser.add_argument("--student-shuffle", type=float, default=1.0,
                        help="probability that sζ also permutes the colour channels of the student's unlabelled crop "
                             "(the teacher's tζ never does; default 1)")
    parser.add_argument("--ridge-crops", type=float, default=0.9,
                        help="fraction of the unlabelled crops centred on a ridge pixel of the image (Hessian, "
                             "label-free) instead of anywhere (default 0.9)")
    parser.add_argument("--low-contrast", type=float, default=0.0,
                        help="fraction of the labelled seeds rendered on a tissue of nearly the thread's colour "
                             "(the generator's low_contrast option; the same seeds, a harder scene; default 0)")
    parser.add_argument("--grey", type=float, default=0.0,
                        help="fraction of the labelled seeds also rendered grey on grey with a 0.10–0.15 mm thread "
                             "(1–2 px: the resolution limit), as extra labelled images (default 0); with --distill "
                             "their soft targets are their masks (the trained network does not see such threads)")
    parser.add_argument("--labelled-tissues", default=None,
                        help="comma-separated background kinds (mucosa, muscle, fat, phantom) of the generated labelled "
                             "and validation images (default: all; the unlabelled ones always have all) — for testing "
                             "on backgrounds no label showed, as paper 002's Table II")
    parser.add_argument("--init", default=None,
                        help="start from these weights (fine-tuning) instead of random ones; with --space-to-depth 2, "
                             "a plain network's lower levels are kept (core.perception.thread_seg.transplant)")
    parser.add_argument("--space-to-depth", type=int, default=1, metavar="R",
                        help="R ≥ 2: a pixel-shuffle U-Net on R×R pixel blocks (no full-resolution layer: the fast "
                             "path's lean network); default 1, the plain U-Net")
    parser.add_argument("--distill", default=None, metavar="TEACHER.pt",
                        help="distil this trained thread network: its full-image probabilities are soft targets on "
                             "every labelled and unlabelled crop (and its mask a pseudo-label on the unlabelled ones), "
                             "in place of the mean-teacher consistency term")
    parser.add_argument("--lambda-distill", type=float, default=1.0,
                        help="weight of the distillation terms (default 1)")
    parser.add_argument("--save-student", action="store_true", help="also save the student as OUT.student.pt")


# ----------------------------------------------------------------------------- data

def _folder_pairs(folder: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    pairs = []
    for img_path in sorted(folder.glob("*.png")):
        if img_path.stem.endswith("_mask"):
            continue
        mask_path = img_path.with_name(img_path.stem + "_mask.png")
        if not mask_path.exists():
            raise ValueError(f"{img_path} has no mask {mask_path.name}")
        img = cv2.cvtColor(cv2.imread(str(img_path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE) > 127
        if img.shape[:2] != mask.shape:
            raise ValueError(f"{mask_path.name} is {mask.shape}, its image {img.shape[:2]}")
        pairs.append((img, mask))
    if not pairs:
        raise ValueError(f"no NAME.png + NAME_mask.png pairs in {folder}")
    return pairs


def _window(rng: np.random.Generator, shape: tuple[int, ...], centre, size: int) -> tuple[int, int]:
    """Top-left corner of a ``size`` window around ``centre`` (row, col), jittered by ±size/4."""
    H, W = shape[:2]
    y0 = int(np.clip(centre[0] - size // 2 + rng.integers(-size // 4, size // 4 + 1), 0, H - size))
    x0 = int(np.clip(centre[1] - size // 2 + rng.integers(-size // 4, size // 4 + 1), 0, W - size))
    return y0, x0


def _crop(rng: np.random.Generator, image: np.ndarray, mask: np.ndarray | None, size: int,
          centred: bool) -> tuple[np.ndarray, np.ndarray | None]:
    H, W = image.shape[:2]
    if size > min(H, W):
        raise ValueError(f"crop {size} larger than the image {H}×{W}")
    if centred and mask is not None and mask.any():
        on = np.argwhere(mask)
        y0, x0 = _window(rng, image.shape, on[rng.integers(0, len(on))], size)
    else:
        y0, x0 = int(rng.integers(0, H - size + 1)), int(rng.integers(0, W - size + 1))
    img = image[y0:y0 + size, x0:x0 + size]
    return img, (mask[y0:y0 + size, x0:x0 + size] if mask is not None else None)


def ridge_centres(image: np.ndarray, keep: float = 0.01, sigmas=(1.0,)) -> np.ndarray:
    """(N, 2) row/column pixels whose ridge strength — the largest |Hessian eigenvalue| of the grey
    image, σ²-normalised, maximised over ``sigmas`` (px) — is among the top ``keep`` of the image.
    Label-free: thin dark or light lines (threads, and vessels, edges, glints as hard negatives)."""
    grey = image.astype(np.float32).mean(axis=2) / 255.0
    strength = np.zeros_like(grey)
    for s in sigmas:
        g = cv2.GaussianBlur(grey, (0, 0), s)
        dxx, dyy = cv2.Sobel(g, -1, 2, 0, ksize=3), cv2.Sobel(g, -1, 0, 2, ksize=3)
        dxy = cv2.Sobel(g, -1, 1, 1, ksize=3)
        root = np.sqrt(0.25 * (dxx - dyy) ** 2 + dxy**2)
        lam = np.maximum(np.abs(0.5 * (dxx + dyy) + root), np.abs(0.5 * (dxx + dyy) - root))
        strength = np.maximum(strength, s * s * lam)
    cut = np.quantile(strength, 1.0 - keep)
    return np.argwhere(strength >= cut)


def _geometric(rng, *arrays):
    k, flip = int(rng.integers(0, 4)), bool(rng.integers(0, 2))
    out = []
    for a in arrays:
        if a is None:
            out.append(None)
            continue
        a = np.rot90(a, k, axes=(0, 1))
        out.append(np.ascontiguousarray(a[:, ::-1] if flip else a))
    return out


def _colour(rng, img: np.ndarray, shuffle: float = 0.0) -> np.ndarray:
    """Channel gains, contrast and gamma jitter of a float image in [0, 1]; with probability
    ``shuffle`` the colour channels are permuted first (a tissue of any hue)."""
    if shuffle > 0 and rng.random() < shuffle:
        img = img[..., rng.permutation(3)]
    x = img * rng.uniform(0.8, 1.2, size=3)[None, None]
    m = x.mean()
    x = (x - m) * rng.uniform(0.8, 1.25) + m
    return np.clip(x, 0, 1) ** rng.uniform(0.8, 1.25)


def _perturb(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """ζ of eq. (1): per-image brightness ±0.1, contrast ×[0.85, 1.15], Gaussian noise σ = 0.03."""
    B = x.shape[0]
    b = (torch.rand(B, 1, 1, 1, generator=gen) - 0.5) * 0.2
    c = 0.85 + 0.3 * torch.rand(B, 1, 1, 1, generator=gen)
    return x * c + b + 0.03 * torch.randn(x.shape, generator=gen)


# ----------------------------------------------------------------------------- training

@contextlib.contextmanager
def _running_stats_frozen(model: torch.nn.Module, frozen: bool = True):
    """Within the block, BatchNorm layers normalise by batch statistics but do not update their
    running mean / variance (momentum 0); restored on exit."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)] if frozen else []
    saved = [m.momentum for m in bns]
    for m in bns:
        m.momentum = 0.0
    try:
        yield
    finally:
        for m, mom in zip(bns, saved):
            m.momentum = mom


def train(labelled: list[tuple[np.ndarray, np.ndarray]], unlabelled: list[np.ndarray], *, steps: int, batch: int,
          crop: int, base: int, depth: int, lr: float, lambda_cont: float, lambda_cons: float, rampup: float,
          ema: float, seed: int, bn_labelled_only: bool = True, channel_shuffle: float = 0.0,
          student_shuffle: float = 1.0, ridge_crops: float = 0.9, init: UNet | None = None,
          progress: bool = True) -> tuple[UNet, UNet, dict]:
    """Train a student/teacher pair (from ``init``'s weights when given); returns the teacher and
    the student (eval mode) and a log."""
    if not labelled:
        raise ValueError("at least one labelled image is needed")
    if crop % (2**depth):
        raise ValueError(f"crop {crop} must be a multiple of 2**depth = {2**depth}")
    for name, p in (("channel_shuffle", channel_shuffle), ("student_shuffle", student_shuffle),
                    ("ridge_crops", ridge_crops)):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"--{name.replace('_', '-')} is a probability in [0, 1], got {p}")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    student = UNet(3, 1, base=base, depth=depth, dropout=0.0)
    if init is not None:
        if init.config != student.config:
            raise ValueError(f"--init model is {init.config}, this run builds {student.config}")
        student.load_state_dict(init.state_dict())
    teacher = copy.deepcopy(student)
    for p in teacher.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    warm = max(steps // 20, 1)  # linear warm-up, then cosine decay to 2 % of lr
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: min((k + 1) / warm, 1.0) * (
        0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * min(k / max(steps - 1, 1), 1.0)))))
    ramp = int(rampup * steps)
    ridges = [ridge_centres(u) for u in unlabelled] if ridge_crops > 0 else []
    log = {"loss": [], "L_S": [], "L_cont": [], "L_cons": []}
    from tqdm import tqdm

    bar = tqdm(range(steps), desc="train thread", unit="step", dynamic_ncols=True, disable=not progress)
    t0 = time.time()
    for step in bar:
        student.train()
        teacher.train()  # batch statistics in the teacher too, as the student sees them
        xs, ys = [], []
        for _ in range(batch):
            img, msk = labelled[int(rng.integers(0, len(labelled)))]
            c, m = _crop(rng, img, msk, crop, centred=rng.random() < 0.7)
            c, m = _geometric(rng, c, m)
            xs.append(_colour(rng, c.astype(np.float32) / 255.0, channel_shuffle))
            ys.append(m)
        x = to_tensor(np.stack(xs))
        y = torch.from_numpy(np.stack(ys)[:, None].astype(np.float32))
        logits = student(x)
        l_s = supervised_loss(logits, y)
        l_c = contour_loss(logits, y)
        lam1 = sigmoid_rampup(step, ramp, lambda_cont)
        loss = l_s + lam1 * l_c
        l_u = torch.zeros(())
        if unlabelled:
            us = []
            for _ in range(batch):
                k = int(rng.integers(0, len(unlabelled)))
                if ridge_crops > 0 and rng.random() < ridge_crops:
                    y0, x0 = _window(rng, unlabelled[k].shape, ridges[k][rng.integers(0, len(ridges[k]))], crop)
                    c = unlabelled[k][y0:y0 + crop, x0:x0 + crop]
                else:
                    c, _ = _crop(rng, unlabelled[k], None, crop, centred=False)
                (c,) = _geometric(rng, c)
                us.append(_colour(rng, c.astype(np.float32) / 255.0, channel_shuffle))
            u = to_tensor(np.stack(us))
            with torch.no_grad(), _running_stats_frozen(teacher, bn_labelled_only):
                t_logits = teacher(_perturb(u, gen))
            u_s = u
            if student_shuffle > 0:  # sζ may also permute colours: the teacher's mask must not depend on hue
                perm = [torch.randperm(3, generator=gen) if torch.rand((), generator=gen) < student_shuffle
                        else torch.arange(3) for _ in range(len(u))]
                u_s = torch.stack([ui[p] for ui, p in zip(u, perm)])
            with _running_stats_frozen(student, bn_labelled_only):
                s_logits = student(_perturb(u_s, gen))
            l_u = consistency_loss(s_logits, t_logits)
            loss = loss + sigmoid_rampup(step, ramp, lambda_cons) * l_u
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        ema_update(teacher, student, ema_decay(step, ema))
        for k, v in (("loss", loss), ("L_S", l_s), ("L_cont", l_c), ("L_cons", l_u)):
            log[k].append(float(v.detach()))
        if step % 10 == 0:
            bar.set_postfix(L_S=f"{np.mean(log['L_S'][-50:]):.3f}", cons=f"{np.mean(log['L_cons'][-50:]):.4f}")
    log["seconds"] = time.time() - t0
    teacher.eval()
    student.eval()
    return teacher, student, log


def teacher_probabilities(teacher_path: str | Path, images: list[np.ndarray], progress: bool = True
                          ) -> tuple[list[np.ndarray], float]:
    """The trained network's full-image thread probabilities (H×W uint8, p·255 rounded) of every
    image, and its decision threshold: the targets of :func:`train_distilled`. Full images, so
    that a crop's targets carry the context the network has at inference."""
    from core.bench.common import progress as bar
    from core.perception.thread_seg import load_thread_segmenter

    seg = load_thread_segmenter(teacher_path, precision="float32")
    it = bar(images, desc="teacher") if progress else images
    return [np.round(seg.probabilities(im) * 255).astype(np.uint8) for im in it], seg.threshold


def _window_crop(rng: np.random.Generator, arrays: list[np.ndarray], size: int, on: np.ndarray | None
                 ) -> list[np.ndarray]:
    """The same ``size`` window of every array, around a random pixel of the bool map ``on`` (as
    :func:`_crop`'s centred crops) or, when None or empty, anywhere."""
    H, W = arrays[0].shape[:2]
    if on is not None and on.any():
        rc = np.argwhere(on)
        y0, x0 = _window(rng, arrays[0].shape, rc[rng.integers(0, len(rc))], size)
    else:
        y0, x0 = int(rng.integers(0, H - size + 1)), int(rng.integers(0, W - size + 1))
    return [a[y0:y0 + size, x0:x0 + size] for a in arrays]


def train_distilled(labelled: list[tuple[np.ndarray, np.ndarray]], unlabelled: list[np.ndarray],
                    targets_l: list[np.ndarray], targets_u: list[np.ndarray], *, teacher_threshold: float,
                    steps: int, batch: int, crop: int, base: int, depth: int, space_to_depth: int, lr: float,
                    lambda_cont: float, lambda_distill: float, rampup: float, ema: float, seed: int,
                    bn_labelled_only: bool = True, channel_shuffle: float = 0.0, student_shuffle: float = 1.0,
                    init: torch.nn.Module | None = None, progress: bool = True
                    ) -> tuple[torch.nn.Module, torch.nn.Module, dict]:
    """Knowledge distillation of a trained thread network into a (leaner) student, within eq. (1)'s
    data: labelled crops get L_S + λ1·L_cont against their masks plus λ_d·BCE against the trained
    network's probabilities (``targets_l``); unlabelled crops (70 % centred on a pixel of the
    trained network's mask, the rest anywhere; colours jittered, the student's permuted with
    probability ``student_shuffle``, ζ-perturbed) get λ_d·(BCE against its probabilities + L_S
    against its mask) — the trained network as a fixed teacher, in place of the mean teacher's
    consistency term. The shipped network is, as in :func:`train`, the EMA of the student."""
    if not labelled:
        raise ValueError("at least one labelled image is needed")
    if len(targets_l) != len(labelled) or len(targets_u) != len(unlabelled):
        raise ValueError("one teacher probability map per labelled and per unlabelled image is needed")
    student = build_thread_net(base=base, depth=depth, space_to_depth=space_to_depth)
    if crop % student.multiple:
        raise ValueError(f"crop {crop} must be a multiple of {student.multiple}")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    if init is not None:
        if isinstance(student, PixelShuffleUNet) and isinstance(init, UNet) and init.config["out_channels"] == 1:
            init = transplant(init, student.factor)      # a plain network's lower levels, kept
        if init.config != student.config:
            raise ValueError(f"--init model is {init.config}, this run builds {student.config}")
        student.load_state_dict(init.state_dict())
    teacher = copy.deepcopy(student)
    for p in teacher.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    warm = max(steps // 20, 1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: min((k + 1) / warm, 1.0) * (
        0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * min(k / max(steps - 1, 1), 1.0)))))
    ramp = int(rampup * steps)
    cut = int(np.ceil(teacher_threshold * 255))
    log = {"loss": [], "L_S": [], "L_cont": [], "L_distill": []}
    from tqdm import tqdm

    bar = tqdm(range(steps), desc="distil thread", unit="step", dynamic_ncols=True, disable=not progress)
    t0 = time.time()
    for step in bar:
        student.train()
        xs, ys, ts = [], [], []
        for _ in range(batch):
            k = int(rng.integers(0, len(labelled)))
            img, msk = labelled[k]
            c, m, t = _window_crop(rng, [img, msk, targets_l[k]], crop, msk if rng.random() < 0.7 else None)
            c, m, t = _geometric(rng, c, m, t)
            xs.append(_colour(rng, c.astype(np.float32) / 255.0, channel_shuffle))
            ys.append(m)
            ts.append(t)
        x = to_tensor(np.stack(xs))
        y = torch.from_numpy(np.stack(ys)[:, None].astype(np.float32))
        tp = torch.from_numpy(np.stack(ts)[:, None].astype(np.float32) / 255.0)
        logits = student(x)
        l_s = supervised_loss(logits, y)
        l_c = contour_loss(logits, y)
        l_d = distillation_loss(logits, tp)
        loss = l_s + sigmoid_rampup(step, ramp, lambda_cont) * l_c + lambda_distill * l_d
        if unlabelled:
            us, uts = [], []
            for _ in range(batch):
                k = int(rng.integers(0, len(unlabelled)))
                t_full = targets_u[k]
                c, t = _window_crop(rng, [unlabelled[k], t_full], crop, t_full >= cut if rng.random() < 0.7 else None)
                c, t = _geometric(rng, c, t)
                c = _colour(rng, c.astype(np.float32) / 255.0, channel_shuffle)
                if student_shuffle > 0 and rng.random() < student_shuffle:
                    c = c[..., rng.permutation(3)]
                us.append(c)
                uts.append(t)
            u = _perturb(to_tensor(np.stack(us)), gen)
            up = torch.from_numpy(np.stack(uts)[:, None].astype(np.float32) / 255.0)
            with _running_stats_frozen(student, bn_labelled_only):
                s_logits = student(u)
            l_u = distillation_loss(s_logits, up) + supervised_loss(s_logits, (up >= cut / 255.0).float())
            loss = loss + lambda_distill * l_u
            l_d = l_d + l_u
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        ema_update(teacher, student, ema_decay(step, ema))
        for key, v in (("loss", loss), ("L_S", l_s), ("L_cont", l_c), ("L_distill", l_d)):
            log[key].append(float(v.detach()))
        if step % 10 == 0:
            bar.set_postfix(L_S=f"{np.mean(log['L_S'][-50:]):.3f}", dist=f"{np.mean(log['L_distill'][-50:]):.3f}")
    log["seconds"] = time.time() - t0
    teacher.eval()
    student.eval()
    return teacher, student, log


def save_thread_net(model: torch.nn.Module, path: Path, metadata: dict) -> None:
    """``save_unet`` of the network (a pixel-shuffle U-Net as its inner U-Net, the block factor in
    the metadata, which :func:`core.perception.thread_seg.load_thread_segmenter` reads)."""
    if isinstance(model, PixelShuffleUNet):
        save_unet(model.net, path, metadata={**metadata, "space_to_depth": model.factor})
    else:
        save_unet(model, path, metadata=metadata)


def load_thread_net(path: str | Path) -> torch.nn.Module:
    """Weights written by :func:`save_thread_net`, in eval mode (BatchNorm not folded: for --init)."""
    net, meta = load_unet(path)
    r = int(meta.get("space_to_depth", 1))
    return PixelShuffleUNet(net, r).eval() if r > 1 else net


def run(args) -> int:
    torch.set_num_threads(args.threads)
    cache = Path(args.cache)
    tissues = thread_data.parse_tissues(args.labelled_tissues)
    if tissues and args.images:
        raise ValueError("--labelled-tissues chooses generated images; it does not apply to --images")
    if args.grey and args.images:
        raise ValueError("--grey renders generated images; it does not apply to --images")
    if args.images:
        labelled = _folder_pairs(Path(args.images))
        lab_desc = f"folder {args.images} ({len(labelled)} pairs)"
    else:
        if args.labelled < 1:
            raise ValueError("--labelled must be ≥ 1")
        lab_seeds = thread_data.seeds("labelled", args.labelled)
        hard = [s for s in lab_seeds if thread_data.is_low_contrast(s, args.low_contrast)]
        labelled = [thread_data.load_image(s, labelled=True, cache=cache, low_contrast=s in hard, tissues=tissues)
                    for s in lab_seeds]
        lab_desc = f"generated seeds {lab_seeds[0]}…{lab_seeds[-1]}" + (f", {len(hard)} of them low-contrast"
                                                                         if hard else "")
        greys = [s for s in lab_seeds if thread_data.is_grey(s, args.grey)] if args.grey > 0 else []
        if greys:
            labelled += [thread_data.load_image(s, labelled=True, cache=cache, grey=True, tissues=tissues)
                         for s in greys]
            lab_desc += f", plus {len(greys)} of them grey on grey with a 1–2 px thread"
        if tissues:
            lab_desc += f", on {'/'.join(tissues)} only"
    un_seeds = thread_data.seeds("unlabelled", args.unlabelled)
    unlabelled = [thread_data.load_image(s, labelled=False, cache=cache)[0] for s in un_seeds]
    print(f"labelled: {len(labelled)} ({lab_desc}); unlabelled: {len(unlabelled)}", file=sys.stderr)
    if args.space_to_depth < 1:
        raise ValueError("--space-to-depth must be ≥ 1")
    init = load_thread_net(args.init) if args.init else None
    distill = {}
    if args.distill:
        n_grey = len(greys) if not args.images and args.grey > 0 else 0
        probs, t_thr = teacher_probabilities(args.distill, [im for im, _ in labelled[:len(labelled) - n_grey]]
                                             + unlabelled)
        # the grey renders' soft targets: their own masks (the trained network does not see such threads)
        n_plain = len(labelled) - n_grey
        probs = (probs[:n_plain] + [m.astype(np.uint8) * 255 for _, m in labelled[n_plain:]] + probs[n_plain:])
        distill = {"distill": args.distill, "distill_sha256": sha256(Path(args.distill)),
                   "distill_threshold": t_thr, "lambda_distill": args.lambda_distill}
        model, student, log = train_distilled(
            labelled, unlabelled, probs[:len(labelled)], probs[len(labelled):], teacher_threshold=t_thr,
            steps=args.steps, batch=args.batch, crop=args.crop, base=args.base, depth=args.depth,
            space_to_depth=args.space_to_depth, lr=args.lr, lambda_cont=args.lambda_cont,
            lambda_distill=args.lambda_distill, rampup=args.rampup, ema=args.ema, seed=args.seed,
            bn_labelled_only=args.bn_labelled_only, channel_shuffle=args.channel_shuffle,
            student_shuffle=args.student_shuffle, init=init)
    elif args.space_to_depth > 1:
        raise ValueError("--space-to-depth is trained by distillation: give --distill TEACHER.pt")
    else:
        model, student, log = train(labelled, unlabelled, steps=args.steps, batch=args.batch, crop=args.crop,
                                    base=args.base, depth=args.depth, lr=args.lr, lambda_cont=args.lambda_cont,
                                    lambda_cons=args.lambda_cons, rampup=args.rampup, ema=args.ema, seed=args.seed,
                                    bn_labelled_only=args.bn_labelled_only, channel_shuffle=args.channel_shuffle,
                                    student_shuffle=args.student_shuffle, ridge_crops=args.ridge_crops,
                                    init=init)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    command = "assent train thread " + " ".join(shlex.quote(a) for a in sys.argv[3:]) if len(sys.argv) > 2 else ""
    meta = {"task": "thread segmentation (paper 002)", "labelled": lab_desc, "n_labelled": len(labelled),
            "n_unlabelled": len(unlabelled),
            "unlabelled_seeds": f"{un_seeds[0]}…{un_seeds[-1]}" if un_seeds else "none",
            "steps": args.steps, "batch": args.batch, "crop": args.crop, "lr": args.lr,
            "lambda_cont": args.lambda_cont, "lambda_cons": args.lambda_cons, "rampup": args.rampup, "ema": args.ema,
            "seed": args.seed, "bn_labelled_only": args.bn_labelled_only,
            "channel_shuffle": args.channel_shuffle, "student_shuffle": args.student_shuffle,
            "ridge_crops": args.ridge_crops, "low_contrast": args.low_contrast, "grey": args.grey,
            "labelled_tissues": list(tissues) if tissues else "all", "init": args.init,
            "weights": "EMA teacher", "threshold": 0.5, "space_to_depth": args.space_to_depth, **distill,
            "train_seconds": round(log["seconds"], 1), "command": command}
    if args.validation > 0:
        from core.training.thread_eval import select_postprocessing

        meta.update(select_postprocessing(model, thread_data.seeds("validation", args.validation), cache,
                                          tissues=tissues))
    save_thread_net(model, out, meta)
    if args.save_student:
        save_thread_net(student, out.with_suffix(".student.pt"), {**meta, "weights": "student"})
    k = max(len(log["loss"]) // 10, 1)
    summary = {key: float(np.mean(v[-k:])) for key, v in log.items() if isinstance(v, list) and v}
    first = {key: float(np.mean(v[:k])) for key, v in log.items() if isinstance(v, list) and v}
    (out.with_suffix(".train.json")).write_text(json.dumps({"metadata": meta, "sha256": sha256(out),
                                                            "first_losses": first, "final_losses": summary}, indent=2))
    print(f"wrote {out} (sha256 {sha256(out)[:12]}…) in {log['seconds']:.0f} s; final losses {summary}")
    return 0
