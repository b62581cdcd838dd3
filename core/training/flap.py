"""``assent train flap``: train the tissue-flap U-Net (paper 003 §II-C/D).

Paper 003 trains its U-Net on 64×64 colour depth maps with the Dice loss and Adam (learning
rate 0.001, batch 30), augmenting with flips and zoom. This trainer does the same (the learning
rate decays from ``--lr`` to 5 % of it along a cosine over the run; batch size is an option) on

* rendered, domain-randomised scenes (default; :mod:`core.training.flap_data`: scene seeds
  ``--seed`` … ``--seed + --scenes − 1``, rendered once into the git-ignored ``datasets/``), or
* a user's folder ``--data DIR`` (``DIR/images/*`` + ``DIR/masks/*``, matching stems).

A tenth of the data (every 10th item) is a validation split; the weights of the epoch with the
best validation IoU are kept. Augmentation: vertical flips and zoom (a random crop of 80–100 %
of each side, resized back). Horizontal flips are left out: SGBM leaves its unmatched band on
the left border of the left image, and a flip would move it to the right.

Writes the weights (``save_unet``, float16, the pipeline settings in the metadata) and, unless
``--no-card``, the model card with the held-out evaluation (``assent eval flap`` on scenes 9001…).
"""

from __future__ import annotations

import copy
import json
import shlex
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from core.bench.common import progress
from core.perception.flap import PAPER_THRESHOLD, FlapModel
from core.perception.stereo import StereoConfig
from core.perception.unet import UNet, save_unet
from core.training import flap_data
from core.versions import file_sha256 as sha256


def dice_loss(p: torch.Tensor, y: torch.Tensor, eps: float = 1.0, pooled: bool = False) -> torch.Tensor:
    """Soft Dice loss 1 − (2·Σpy + ε)/(Σp + Σy + ε) (paper 003 §II-D, [36]): per image, averaged over
    the batch; ``pooled``: the sums taken over the whole batch. On an image without a flap the
    per-image loss is 1 − ε/(Σp + ε), near 1 for any prediction at all, so a set with many flap-free
    images pulls the network toward predicting nothing anywhere; pooled over the batch, a flap-free
    image's false positives weigh as pixels, like the flap images' own."""
    if pooled:
        return 1 - (2 * (p * y).sum() + eps) / (p.sum() + y.sum() + eps)
    dims = tuple(range(1, p.ndim))
    return (1 - (2 * (p * y).sum(dims) + eps) / (p.sum(dims) + y.sum(dims) + eps)).mean()


def _augment(x: torch.Tensor, y: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    n, _, h, w = x.shape
    flip = torch.rand(n, generator=gen) < 0.5
    x = torch.where(flip[:, None, None, None], x.flip(2), x)
    y = torch.where(flip[:, None, None, None], y.flip(2), y)
    s = 0.8 + 0.2 * torch.rand(n, generator=gen)
    cx = (torch.rand(n, generator=gen) * 2 - 1) * (1 - s)
    cy = (torch.rand(n, generator=gen) * 2 - 1) * (1 - s)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0], theta[:, 1, 1], theta[:, 0, 2], theta[:, 1, 2] = s, s, cx, cy
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return (F.grid_sample(x, grid, mode="bilinear", align_corners=False),
            F.grid_sample(y, grid, mode="bilinear", align_corners=False))


def _to_tensors(X: np.ndarray, Y: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    return (torch.from_numpy(X).permute(0, 3, 1, 2).float().div_(255.0),
            torch.from_numpy(Y)[:, None].float())


def _iou(net: UNet, x: torch.Tensor, y: torch.Tensor, threshold: float) -> float:
    net.eval()
    with torch.inference_mode():
        p = torch.cat([torch.sigmoid(net(x[i:i + 64])) for i in range(0, len(x), 64)])
    pred, gt = p >= threshold, y > 0.5
    union = (pred | gt).sum().item()
    return (pred & gt).sum().item() / union if union else 1.0


def train_unet(X: np.ndarray, Y: np.ndarray, *, epochs: int, seed: int, base: int = 8,
               batch_size: int = 30, lr: float = 1e-3, augment: bool = True,
               threshold: float = PAPER_THRESHOLD, pooled_dice: bool = False) -> tuple[UNet, list[dict]]:
    """Dice loss (per image, or ``pooled_dice`` over the batch) + Adam on images N×h×w×3 uint8 and
    masks N×h×w in [0, 1]. Returns (net, history)."""
    if len(X) != len(Y) or len(X) < 2:
        raise ValueError(f"need at least 2 images with one mask each, got {len(X)} images, {len(Y)} masks")
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"epochs and batch size must be ≥ 1, got {epochs}, {batch_size}")
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    idx = np.arange(len(X))
    val = idx % 10 == 9 if len(X) >= 10 else idx == len(X) - 1
    x_tr, y_tr = _to_tensors(X[~val], Y[~val])
    x_va, y_va = _to_tensors(X[val], Y[val])
    net = UNet(in_channels=3, out_channels=1, base=base)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    steps_per_epoch = -(-len(x_tr) // batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs * steps_per_epoch, eta_min=lr * 0.05)
    bar = progress(range(epochs * steps_per_epoch), "training flap U-Net", total=epochs * steps_per_epoch)
    it = iter(bar)
    history: list[dict] = []
    best = (-1.0, None)
    for epoch in range(epochs):
        net.train()
        order = torch.randperm(len(x_tr), generator=gen)
        losses = []
        for b in range(steps_per_epoch):
            sel = order[b * batch_size:(b + 1) * batch_size]
            xb, yb = x_tr[sel], y_tr[sel]
            if augment:
                xb, yb = _augment(xb, yb, gen)
            opt.zero_grad()
            loss = dice_loss(torch.sigmoid(net(xb)), yb, pooled=pooled_dice)
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
            next(it, None)
        val_iou = _iou(net, x_va, y_va, threshold)
        history.append({"epoch": epoch + 1, "train_dice_loss": float(np.mean(losses)), "val_iou": val_iou})
        bar.set_postfix(loss=f"{np.mean(losses):.3f}", val_iou=f"{val_iou:.3f}")
        if val_iou > best[0]:
            best = (val_iou, copy.deepcopy(net.state_dict()))
    bar.close()
    net.load_state_dict(best[1])
    net.eval()
    return net, history


def add_arguments(parser) -> None:
    parser.add_argument("--data", metavar="DIR",
                        help="train on your own frames: DIR/<recording>/images/* + masks/* (+ tools/*), or a flat "
                             "DIR/images + DIR/masks; the small-set recipe (core.training.flap_recipe), no simulator")
    parser.add_argument("--scenes", type=int, default=320, help="rendered training scenes (default 320)")
    parser.add_argument("--flap-free", type=int, default=0, metavar="M",
                        help="also M rendered scenes without a flap (seeds after the --scenes ones)")
    parser.add_argument("--seed", type=int, default=1, help="first scene seed; also seeds the training (default 1)")
    parser.add_argument("--datasets", default="datasets", help="where rendered data is kept (git-ignored)")
    parser.add_argument("--epochs", type=int, default=None, help="epochs (default 80; with --data: at most 200)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--base", type=int, default=8, help="U-Net width of the first encoder")
    parser.add_argument("--input", default="64x64", help="network input W×H, multiples of 32 (default 64x64, as paper 003)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--no-augment", action="store_true")
    parser.add_argument("--dice", choices=("image", "batch"), default=None,
                        help="Dice loss per image or pooled over the batch (default: image for rendered scenes, as "
                             "the first shipped model; batch with --data)")
    parser.add_argument("--min-area", type=float, default=0.005,
                        help="smallest flap region kept, fraction of the image (default 0.005)")
    parser.add_argument("--min-relief", type=float, default=0.0,
                        help="least median height (m) a region must stand out of the background (default 0: no rule)")
    parser.add_argument("--val-recordings", default=None,
                        help="with --data: validation recordings, a count or comma-separated names (default: a fifth)")
    parser.add_argument("--test-recordings", default="0",
                        help="with --data: recordings held out for the final figures, a count or names (default 0)")
    parser.add_argument("--init", metavar="PT", default=None,
                        help="with --data: start from these weights (e.g. models/flap_unet.pt, trained on rendered "
                             "scenes) instead of a fresh U-Net; their input size must be --input's")
    parser.add_argument("--patience", type=int, default=25,
                        help="with --data: stop after this many epochs without a better validation score")
    parser.add_argument("--out", default=None, help="weights (default models/flap_unet.pt; required with --data)")
    parser.add_argument("--card", default=None, help="model card path (default: --out with .md)")
    parser.add_argument("--no-card", action="store_true", help="write no card and skip the held-out evaluation")
    parser.add_argument("--eval-scenes", type=int, default=200, help="held-out scenes for the card (default 200)")
    parser.add_argument("--eval-seed", type=int, default=9001)
    parser.add_argument("--eval-flap-free", type=int, default=100, help="held-out flap-free scenes for the card")
    parser.add_argument("--fresh-eval", action="store_true",
                        help="render the held-out scenes afresh instead of reusing those cached in --datasets")


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"input size must look like 128x96, got {text!r}") from None
    if w <= 0 or h <= 0 or w % 32 or h % 32:
        raise ValueError(f"input size {w}×{h} must be positive multiples of 32 (5 poolings)")
    return w, h


def _command() -> str:
    return "assent train flap " + shlex.join(sys.argv[3:] if sys.argv[1:3] == ["train", "flap"] else sys.argv[1:])


def run(args) -> int:
    torch.set_num_threads(args.threads)
    input_size = parse_size(args.input)
    if args.data:
        return run_recordings(args, input_size)
    stereo = StereoConfig()
    t0 = time.perf_counter()
    epochs = 80 if args.epochs is None else args.epochs
    seeds = range(args.seed, args.seed + args.scenes)
    free = range(seeds.stop, seeds.stop + args.flap_free)
    flap_data.check_training_seeds(range(seeds.start, free.stop))
    folder = flap_data.cache_folder(args.datasets, stereo)
    flap_data.render_folder(folder, seeds, stereo)
    stems = flap_data.seed_stems(seeds)
    data_desc = (f"{args.scenes} rendered scenes, seeds {seeds.start}…{seeds.stop - 1} "
                 f"(core.sim.scenes.sample_flap_scene, domain randomised)")
    if args.flap_free:
        flap_data.render_folder(folder, free, stereo, flap_free=True)
        stems += flap_data.seed_stems(free, flap_free=True)
        data_desc += (f", and {args.flap_free} flap-free scenes, seeds {free.start}…{free.stop - 1} "
                      "(the same generator, no flap)")
    X, Y, stems = flap_data.load_folder(folder, input_size, stems)
    pooled = args.dice == "batch"
    net, history = train_unet(X, Y, epochs=epochs, seed=args.seed, base=args.base,
                              batch_size=args.batch_size, lr=args.lr, augment=not args.no_augment, pooled_dice=pooled)
    train_s = time.perf_counter() - t0
    meta = {"input_size": list(input_size), "stereo": asdict(stereo), "threshold": PAPER_THRESHOLD,
            "min_area": args.min_area, "min_relief": args.min_relief, "data": data_desc, "n_images": len(stems),
            "n_flap_free": int(sum((Y.reshape(len(Y), -1) > 0.5).any(axis=1) == 0)),
            "train_seeds": [seeds.start, free.stop],
            "train": {"epochs": epochs, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
                      "augment": not args.no_augment, "base": args.base, "threads": args.threads,
                      "dice": "batch" if pooled else "image", "wall_s": round(train_s, 1), "history": history},
            "command": _command()}
    out = Path(args.out or "models/flap_unet.pt")
    out.parent.mkdir(parents=True, exist_ok=True)
    save_unet(net, out, metadata=meta)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) after {train_s / 60:.1f} min; "
          f"best validation IoU {max(h['val_iou'] for h in history):.3f}")
    if not args.no_card:
        from core.training.flap_eval import evaluate_scenes

        metrics = evaluate_scenes(FlapModel.load(out), args.eval_scenes, args.eval_seed,
                                  cache=None if args.fresh_eval else args.datasets, other_thresholds=(0.5, 0.9),
                                  flap_free=args.eval_flap_free)
        card = write_card(out, Path(args.card) if args.card else None, metrics, args.eval_scenes, args.eval_seed,
                          "(evaluated by the training command itself)")
        print(f"wrote {card}")
    return 0


def _recordings_arg(text: str | None, default: int):
    if text is None:
        return default
    text = str(text).strip()
    return int(text) if text.isdigit() else [t for t in text.split(",") if t]


#: paper 003 §II-D, over its K = 10 folds: pixel accuracy 80.9 ± 1.3 %, precision 72.6 ± 1.9 %
PAPER_ACCURACY, PAPER_PRECISION = 0.809, 0.726


def run_recordings(args, input_size: tuple[int, int]) -> int:
    """``assent train flap --data DIR``: the small-set recipe of :mod:`core.training.flap_recipe`
    on a user's recordings; writes only ``--out`` and its card."""
    from core.training.flap_recipe import load_recordings, split_recordings, train_on_recordings

    if not args.out:
        raise ValueError("with --data, say where the weights go: --out PATH (the shipped model is not overwritten "
                         "by default)")
    init, init_desc = None, None
    if args.init:
        import hashlib

        from core.perception.unet import load_unet

        if not Path(args.init).is_file():
            raise ValueError(f"--init: no weights at {args.init}")
        init, init_meta = load_unet(args.init)
        if tuple(init_meta.get("input_size", input_size)) != tuple(input_size):
            raise ValueError(f"--init {args.init} was trained at input {init_meta['input_size']}, not "
                             f"{list(input_size)}: give --input to match")
        init_desc = {"path": str(args.init), "sha256": hashlib.sha256(Path(args.init).read_bytes()).hexdigest()}
    t0 = time.perf_counter()
    data = load_recordings(args.data, input_size)
    n_rec = len(data.recordings)
    train_r, val_r, test_r = split_recordings(data, _recordings_arg(args.val_recordings, max(1, n_rec // 5)),
                                              _recordings_arg(args.test_recordings, 0), seed=args.seed)
    res = train_on_recordings(data, train_r, val_r, test_r, epochs=200 if args.epochs is None else args.epochs,
                              patience=args.patience, seed=args.seed, base=args.base, batch_size=args.batch_size,
                              lr=args.lr, min_area=args.min_area, augment_on=not args.no_augment,
                              pooled_dice=args.dice != "image", init=init)
    train_s = time.perf_counter() - t0
    frames = {name: int(data.select(r).sum()) for name, r in (("train", train_r), ("validation", val_r),
                                                                 ("test", test_r))}
    meta = {"input_size": list(input_size), "stereo": asdict(StereoConfig()), "threshold": float(res.threshold),
            "min_area": args.min_area, "min_relief": 0.0, "data": f"recordings in {args.data}",
            "n_images": len(data.names),
            "recordings": {"train": train_r, "validation": val_r, "test": test_r, "frames": frames},
            "validation": res.validation, "test": res.test, "best_epoch": res.best_epoch,
            "train": {"recipe": "core.training.flap_recipe", "epochs_run": len(res.history), "patience": args.patience,
                      "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed, "augment": not args.no_augment,
                      "base": init.config["base"] if init is not None else args.base, "init": init_desc,
                      "threads": args.threads, "wall_s": round(train_s, 1), "history": res.history},
            "command": _command()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_unet(res.net, out, metadata=meta)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) after {train_s / 60:.1f} min: best epoch {res.best_epoch}, "
          f"threshold {res.threshold:g} (validation: {', '.join(val_r)})")
    if res.test is not None:
        t = res.test
        print(f"held-out recordings {', '.join(test_r)}: pixel accuracy {100 * t['pixel_accuracy']:.1f} % "
              f"(paper {100 * PAPER_ACCURACY:.1f} %), precision {100 * t['precision']:.1f} % "
              f"(paper {100 * PAPER_PRECISION:.1f} %), IoU {t['iou']:.3f}, false alarms {t['false_alarms']} of "
              f"{t['frames_without_flap']} flap-free frames")
    if not args.no_card:
        card = Path(args.card) if args.card else out.with_suffix(".md")
        card.write_text(recordings_card(out, meta))
        print(f"wrote {card}")
    return 0


def recordings_card(weights: Path, meta: dict) -> str:
    """The card of a model trained on recordings (``--data``)."""
    r, t = meta["recordings"], meta["train"]

    def fig(m, k):
        return "—" if m is None or m.get(k) is None or not np.isfinite(m[k]) else f"{100 * m[k]:.1f} %"

    rows = "\n".join(f"| {name} | {', '.join(r[key]) or '—'} | {r['frames'][key]} | {fig(m, 'pixel_accuracy')} | "
                     f"{fig(m, 'precision')} | {fig(m, 'recall')} | {fig(m, 'iou')} | "
                     f"{'—' if m is None else str(m['false_alarms']) + ' / ' + str(m['frames_without_flap'])} |"
                     for name, key, m in (("validation", "validation", meta["validation"]),
                                          ("test (held out)", "test", meta["test"])))
    augmentation = "rotation ±20°, flips, zoom 80–100 %, pasted instrument" if t["augment"] else "none"
    paper_acc, paper_prec = f"{100 * PAPER_ACCURACY:.1f} %", f"{100 * PAPER_PRECISION:.1f} %"
    i = t.get("init")
    init = (f"fine-tuned from `{i['path']}` (sha256 `{i['sha256'][:8]}…`, `--init`)" if i
            else f"a fresh `UNet(base={t['base']})`")
    return f"""# Tissue-flap U-Net trained on recordings (`{weights.name}`)

- **sha256**: `{sha256(weights)}`
- **size**: {weights.stat().st_size / 1e6:.2f} MB (float16 weights)
- **data**: {meta['data']}; {meta['n_images']} frames; recordings for training: {', '.join(r['train'])}
  ({r['frames']['train']} frames).
- **start**: {init}
- **recipe** (`core.training.flap_recipe`): split by recording; Dice loss, Adam (lr {t['lr']}, cosine), batch
  {t['batch_size']}, augmentation {augmentation};
  threshold and early stopping (patience {t['patience']}) chosen on the validation recordings, flap-free
  frames scored as false alarms; best epoch {meta['best_epoch']} of {t['epochs_run']}, threshold {meta['threshold']:g},
  regions under {meta['min_area'] * 100:.1f} % of the image dropped; {t['wall_s'] / 60:.1f} min on
  {t['threads']} thread(s).

| split | recordings | frames | pixel accuracy | precision | recall | IoU | false alarms / flap-free frames |
|---|---|---|---|---|---|---|---|
{rows}
| paper 003 §II-D (K-fold validation) | — | — | {paper_acc} | {paper_prec} | — | — | — |

## Command

```
{meta['command']}
```
"""


def write_card(weights: Path, card: Path | None, metrics: dict, eval_scenes: int, eval_seed: int,
               eval_command: str) -> Path:
    """Write the model card of ``weights`` (training facts from its metadata) with held-out metrics."""
    from core.perception.unet import load_unet

    _, meta = load_unet(weights)
    card = card or Path(weights).with_suffix(".md")
    prereg = ""
    if card.is_file():                       # a pre-registration written before scoring is kept as it was
        old = card.read_text()
        if "## Pre-registration" in old:
            section = old.split("## Pre-registration", 1)[1].split("\n## ", 1)[0]
            prereg = "## Pre-registration" + section.rstrip() + "\n\n"
    text = model_card(Path(weights), meta, metrics, eval_scenes, eval_seed, meta.get("command", "?"), eval_command)
    if prereg:
        text = text.replace("## Metrics", prereg + "## Metrics", 1)
    card.write_text(text)
    return card


def model_card(weights: Path, meta: dict, metrics: dict, eval_scenes: int, eval_seed: int, command: str,
               eval_command: str) -> str:
    t = meta["train"]
    best = max(t["history"], key=lambda h: h["val_iou"])
    metrics = dict(metrics)
    by_threshold = metrics.pop("by_threshold", {})
    rows = "\n".join(f"| {th} | {m['iou']:.3f} | {m['precision']:.3f} | {m['recall']:.3f} | {m['false_alarms']} | "
                     f"{m.get('flap_free_false_alarms', '—')} |"
                     for th, m in sorted({**by_threshold, f"{meta['threshold']:g}": metrics}.items()))
    free_n = metrics.get("flap_free_scenes", 0)
    relief = meta.get("min_relief", 0.0)
    rule = (f"; regions standing less than {relief * 1e3:.1f} mm out of the background (median height above the "
            "plane fitted to the background's disparity) are dropped too" if relief else "")
    w, h = meta["input_size"]
    return f"""# Tissue-flap U-Net (`{weights.name}`)

- **sha256**: `{sha256(weights)}`
- **size**: {weights.stat().st_size / 1e6:.2f} MB (float16 weights)
- **what it does**: paper 003 §II-A. Input: the colour depth map (DM) of a rectified stereo pair
  (OpenCV SGBM disparity, JET over the disparities of depths {meta['stereo']['min_depth']}–{meta['stereo']['max_depth']} m,
  invalid = black; `core.perception.stereo`), resized to {w}×{h}. Output: per-pixel flap likelihood,
  resized to the left image's resolution and binarised at {meta['threshold']} (the paper's 80 %);
  regions smaller than {meta['min_area'] * 100:.1f} % of the image are dropped{rule} (`core.perception.flap`).
- **architecture**: `core.perception.unet.UNet(base={t['base']})`, five encoder/decoder blocks,
  batch norm, ReLU, dropout on the three blocks nearest the centre, sigmoid output.

## Data

- **training**: {meta['data']}; {meta['n_images']} images ({meta.get('n_flap_free', '?')} without a flap),
  every 10th kept aside as validation
  (the weights of the epoch with the best validation IoU at the threshold are kept).
- **training recipe**: Dice loss ({t.get('dice', 'image')}), Adam (lr {t['lr']}, cosine decay to 5 %),
  batch {t['batch_size']}, {t['epochs']} epochs,
  augmentation {'vertical flips + zoom 80–100 %' if t['augment'] else 'none'}, seed {t['seed']},
  torch threads {t['threads']}, {t['wall_s'] / 60:.1f} min wall time (with any rendering it had to do).
  Best validation IoU {best['val_iou']:.3f} at epoch {best['epoch']}.
- **held-out protocol**: scene seeds {eval_seed}…{eval_seed + eval_scenes - 1}, never used for
  training (the trainer refuses seeds 9001…9400), rendered by the same generator (8 % of scenes
  with the flap out of view: `images_without_flap`; a detection there is a `false_alarm`), and
  {free_n} flap-free scenes (seeds from 9201: the same generator without any flap; any detection is a
  `flap_free_false_alarm`; `false_alarm_rate` pools both kinds of flap-less images), run
  through the whole pipeline (SGBM → DM → U-Net → threshold → small regions dropped) at full
  640×480 resolution against the simulator's ground-truth flap mask. Pixel counts are pooled over
  all scenes; `iou_mean`/`iou_min` are over per-scene IoUs (a false alarm scores 0).
  `tests/sim/test_flap_model.py` re-renders the first 20 of these scenes and checks the figures.

## Metrics (held-out, {eval_scenes} scenes from seed {eval_seed})

```json
{json.dumps(metrics, indent=2)}
```

Threshold check (same scenes; the shipped threshold is the paper's {meta['threshold']}):

| threshold | IoU | precision | recall | false alarms (mixed scenes) | false alarms (flap-free scenes) |
|---|---|---|---|---|---|
{rows}

## Commands that made it

```
{command}
{eval_command}
```

Re-check: `assent eval flap --scenes {eval_scenes} --seed {eval_seed} --flap-free {free_n} \\
  --model {weights.as_posix()} --json OUT`.
"""
