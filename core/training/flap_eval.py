"""``assent eval flap``: IoU, precision, recall and pixel accuracy of a flap U-Net.

Two sources of ground truth:

* ``--scenes N --seed S``: N freshly rendered, domain-randomised scenes with seeds S … S+N−1
  (held out from training when S ≥ 9001, see :mod:`core.training.flap_data`), each run through
  the whole pipeline :func:`core.perception.flap.detect_flap` (SGBM → DM → U-Net → threshold,
  at the left image's full resolution) against the simulator's ground-truth flap mask;
* ``--data DIR``: a flap folder of DM images and masks; the model predicts at each image's
  resolution (the relief rule needs the disparity: it applies where the folder has ``disparity/``);
* ``--flap-free N --flap-free-seed S`` (with ``--scenes``): also N rendered scenes without any flap
  (held out: seeds 9201…9400), where any detection is a false alarm (issue 16: "no flap, no plan").

On rendered scenes the detector is told where the scene's instrument is predicted
(:func:`scene_instruments`: its kinematics, a registration with a simulated PSM's hand-eye error,
the camera model), as the retraction gesture tells it of its arms; ``--no-instruments`` leaves
that cue out. Any ``--seed``/``--flap-free-seed`` may be given: seeds the trainer never drew
(it refuses 9001…9400 and uses 1… by default) are fresh held-out sets, e.g. ``--seed 80001
--flap-free-seed 81001`` (models/flap_unet.md says which seeds chose the rule and which scored it).

Pixel counts (TP, FP, FN, TN) are pooled over all images for ``iou`` = TP/(TP+FP+FN),
``precision`` = TP/(TP+FP) (paper 003 §II-D), ``recall`` = TP/(TP+FN) and ``pixel_accuracy``;
``iou_mean``/``iou_min`` are over per-image IoUs (an image with no flap and no detection counts 1);
``false_alarm_rate`` is the share of the images without a flap (the flap-free scenes, and the mixed
set's scenes with the flap out of view) where something was detected.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from core.bench.common import add_json_argument, progress, report
from core.perception.flap import DEFAULT_MODEL_PATH, FlapDetection, FlapModel, detect_flap


class Confusion:
    """Pooled pixel confusion counts and per-image IoUs."""

    def __init__(self) -> None:
        self.tp = self.fp = self.fn = self.tn = 0
        self.ious: list[float] = []
        self.missed = 0  # images with a flap but no detection
        self.false_alarms = 0  # images without a flap but a detection
        self.empty = 0  # images without a flap

    def add(self, pred: np.ndarray, gt: np.ndarray) -> float:
        if pred.shape != gt.shape:
            raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
        tp, fp, fn = int((pred & gt).sum()), int((pred & ~gt).sum()), int((~pred & gt).sum())
        self.tp, self.fp, self.fn = self.tp + tp, self.fp + fp, self.fn + fn
        self.tn += int(pred.size) - tp - fp - fn
        self.missed += int(gt.any() and not pred.any())
        self.empty += int(not gt.any())
        self.false_alarms += int(pred.any() and not gt.any())
        iou = tp / (tp + fp + fn) if tp + fp + fn else 1.0
        self.ious.append(iou)
        return iou

    def summary(self) -> dict:
        def ratio(a, b):
            return a / b if b else float("nan")

        return {
            "iou": ratio(self.tp, self.tp + self.fp + self.fn),
            "precision": ratio(self.tp, self.tp + self.fp),
            "recall": ratio(self.tp, self.tp + self.fn),
            "pixel_accuracy": ratio(self.tp + self.tn, self.tp + self.fp + self.fn + self.tn),
            "iou_mean": float(np.mean(self.ious)) if self.ious else float("nan"),
            "iou_min": float(np.min(self.ious)) if self.ious else float("nan"),
            "images": len(self.ious),
            "images_without_flap": self.empty,
            "missed_flaps": self.missed,
            "false_alarms": self.false_alarms,
        }


def evaluate_scenes(model: FlapModel, n: int, seed: int, cache: str | Path | None = None,
                    other_thresholds: tuple[float, ...] = (), flap_free: int = 0,
                    flap_free_seed: int | None = None, instruments: bool = True) -> dict:
    """Metrics of the whole pipeline on rendered scenes ``seed … seed + n − 1`` and, with
    ``flap_free``, on that many flap-free scenes from ``flap_free_seed`` (their false alarms).
    ``instruments``: the detector is told where the scene's instrument is predicted
    (:func:`scene_instruments`), as the retraction gesture tells it of its arms.

    With ``cache`` (a datasets root), the scenes' DMs, disparities and masks are rendered once into
    ``cache_folder(cache, model.stereo)`` and read back: the same SGBM → DM → U-Net → threshold →
    area and relief computation as :func:`detect_flap`, without rendering again next time.
    """
    from core.training.flap_data import HELD_OUT_FLAP_FREE_SEEDS, cache_folder, render_folder, seed_stems

    if n < 1 or flap_free < 0:
        raise ValueError(f"need at least one scene and a non-negative number of flap-free ones, got {n}, {flap_free}")
    seeds = range(seed, seed + n)
    free = range(HELD_OUT_FLAP_FREE_SEEDS.start if flap_free_seed is None else flap_free_seed,
                 (HELD_OUT_FLAP_FREE_SEEDS.start if flap_free_seed is None else flap_free_seed) + flap_free)
    if cache is not None:
        folder = cache_folder(cache, model.stereo)
        render_folder(folder, seeds, model.stereo)
        tools = _stem_instruments if instruments else None
        out = evaluate_folder(model, folder, seed_stems(seeds), other_thresholds, instruments=tools)
        if flap_free:
            render_folder(folder, free, model.stereo, flap_free=True)
            _merge_flap_free(out, evaluate_folder(model, folder, seed_stems(free, True), other_thresholds,
                                                  instruments=tools))
        return out
    out = _evaluate_rendered(model, seeds, other_thresholds, flap_free=False, instruments=instruments)
    if flap_free:
        _merge_flap_free(out, _evaluate_rendered(model, free, other_thresholds, flap_free=True,
                                                 instruments=instruments))
    return out


def scene_instruments(seed: int, flap_free: bool = False) -> np.ndarray | None:
    """The instrument of rendered scene ``seed`` as the detector is told of it, or None where the
    scene does not draw it: the PSM at its home joints through the registration a simulated PSM
    would have (the true camera ← base with :func:`core.sim.arms.handeye_error` of the scene's
    seed: ≈0.5°, 1–2 mm), projected with the camera model
    (:func:`core.planning.retraction_arms.instruments_in_view`, as the retraction gesture does)."""
    from core.planning.retraction_arms import ArmModel, instruments_in_view
    from core.sim.arms import handeye_error
    from core.sim.render import camera_model
    from core.training.flap_data import scene_spec

    spec = scene_spec(seed, flap_free)
    if not spec.psm.in_view:
        return None
    T_cam_base = handeye_error(spec.seed) @ np.linalg.inv(spec.T_world_cam()) @ spec.psm.T_world_base()
    return instruments_in_view([ArmModel(name="psm1", T_cam_base=T_cam_base, q=np.asarray(spec.psm.q_home))],
                               camera_model(spec))


def _stem_instruments(stem: str) -> np.ndarray | None:
    """:func:`scene_instruments` of a rendered scene's file stem (``05001``, ``free-09201``)."""
    free = stem.startswith("free-")
    return scene_instruments(int(stem.removeprefix("free-")), free)


def _evaluate_rendered(model: FlapModel, seeds: range, other_thresholds, flap_free: bool,
                       instruments: bool = True) -> dict:
    from core.training.flap_data import render_frames

    c = Confusion()
    others = {t: (replace(model, threshold=t), Confusion()) for t in other_thresholds}
    for seed, frame in render_frames(seeds, "evaluating flap U-Net", flap_free=flap_free):
        tools = scene_instruments(seed, flap_free) if instruments else None
        det = detect_flap(frame, model, tools)
        gt = frame.mask("flap")
        c.add(det.mask if isinstance(det, FlapDetection) else np.zeros(gt.shape, bool), gt)
        fb = frame.camera.fx * frame.camera.baseline
        for m, ct in others.values():
            ct.add(m.segment(det.probability, det.disparity, fb, tools), gt)
    return _with_thresholds(c.summary(), others)


def _with_thresholds(out: dict, others: dict) -> dict:
    if others:
        out["by_threshold"] = {f"{t:g}": {k: ct.summary()[k] for k in ("iou", "precision", "recall", "false_alarms",
                                                                        "images_without_flap")}
                               for t, (_, ct) in others.items()}
    out["false_alarm_rate"] = out["false_alarms"] / out["images_without_flap"] if out["images_without_flap"] else None
    return out


def _merge_flap_free(out: dict, free: dict) -> None:
    """Add the flap-free scenes' false alarms to a mixed set's metrics (pixel metrics stay the mixed set's)."""
    out["flap_free_scenes"] = free["images"]
    out["flap_free_false_alarms"] = free["false_alarms"]
    out["flap_free_false_alarm_rate"] = free["false_alarms"] / free["images"] if free["images"] else None
    n, fa = out["images_without_flap"] + free["images"], out["false_alarms"] + free["false_alarms"]
    out["false_alarm_rate"] = fa / n if n else None
    for t, m in free.get("by_threshold", {}).items():
        if t in out.get("by_threshold", {}):
            o = out["by_threshold"][t]
            o["flap_free_false_alarms"] = m["false_alarms"]


def evaluate_folder(model: FlapModel, data_dir: str | Path, stems: list[str] | None = None,
                    other_thresholds: tuple[float, ...] = (), instruments=None) -> dict:
    """Metrics on a flap folder of DM images and masks (or the ``stems`` of it), or on every
    recording of a recordings folder (``DIR/<recording>/images`` + ``masks``), pooled.
    ``instruments``: ``stem → H×W bool or None``, the instruments' predicted silhouettes of an image
    (a folder of rendered scenes: :func:`scene_instruments` by stem); none by default.

    ``other_thresholds`` adds ``by_threshold``: IoU, precision and recall had the likelihood been
    binarised at those values instead of the model's.
    """
    from core.training.flap_data import find_pairs, read_disparity, read_image, read_mask, source_focal_baseline
    from core.training.flap_recipe import recording_folders

    data_dir = Path(data_dir)
    folders = {"": data_dir} if stems is not None else recording_folders(data_dir)
    c = Confusion()
    others = {t: (replace(model, threshold=t), Confusion()) for t in other_thresholds}
    for folder in folders.values():
        fb = source_focal_baseline(folder) or source_focal_baseline(data_dir)
        for ip, mp in progress(find_pairs(folder, stems), f"evaluating flap U-Net on {folder.name}"):
            img, gt = read_image(ip), read_mask(mp)
            d = read_disparity(folder, ip.stem) if model.min_relief > 0 else None
            tools = instruments(ip.stem) if instruments is not None else None
            p = model.predict(img)
            c.add(model.segment(p, d, fb, tools), gt)
            for m, ct in others.values():
                ct.add(m.segment(p, d, fb, tools), gt)
    return _with_thresholds(c.summary(), others)


def add_arguments(parser) -> None:
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--data", metavar="DIR", help="a folder DIR/images/* + DIR/masks/*")
    src.add_argument("--scenes", type=int, default=None, help="rendered held-out scenes (default 200)")
    parser.add_argument("--seed", type=int, default=9001, help="first scene seed (default 9001, held out)")
    parser.add_argument("--flap-free", type=int, default=0, metavar="N",
                        help="also N rendered scenes without a flap (any detection there is a false alarm)")
    parser.add_argument("--flap-free-seed", type=int, default=9201, help="their first seed (default 9201, held out)")
    parser.add_argument("--model", default=str(DEFAULT_MODEL_PATH))
    parser.add_argument("--threshold", type=float, default=None, help="override the model's threshold (0.8)")
    parser.add_argument("--min-area", type=float, default=None,
                        help="override the model's smallest region kept (fraction of the image)")
    parser.add_argument("--min-relief", type=float, default=None,
                        help="override the model's relief rule (m above the background plane; 0: none)")
    parser.add_argument("--instrument-margin", type=float, default=None,
                        help="override the model's margin (px) around the instruments' predicted silhouettes")
    parser.add_argument("--no-instruments", action="store_true",
                        help="do not tell the detector where the scenes' instruments are (the rule without that cue)")
    parser.add_argument("--compare-thresholds", default="0.5,0.9",
                        help="also report IoU/precision/recall at these thresholds (comma-separated; '' for none)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--cache", metavar="ROOT", default=None,
                        help="keep the rendered scenes under ROOT (e.g. datasets) and reuse them next time")
    parser.add_argument("--card", metavar="MD", default=None,
                        help="(re)write this model card with the metrics of the rendered scenes")
    add_json_argument(parser)


def run(args) -> int:
    import torch

    torch.set_num_threads(args.threads)
    model = FlapModel.load(args.model, threshold=args.threshold, min_area=args.min_area,
                           min_relief=args.min_relief, instrument_margin=args.instrument_margin)
    try:
        others = tuple(float(t) for t in args.compare_thresholds.split(",") if t.strip())
    except ValueError:
        raise ValueError(f"--compare-thresholds must be numbers separated by commas, got {args.compare_thresholds!r}") from None
    if args.data:
        summary = evaluate_folder(model, args.data, other_thresholds=others)
        source = {"data": str(args.data)}
    else:
        n = 200 if args.scenes is None else args.scenes
        summary = evaluate_scenes(model, n, args.seed, cache=args.cache, other_thresholds=others,
                                  flap_free=args.flap_free, flap_free_seed=args.flap_free_seed,
                                  instruments=not args.no_instruments)
        source = {"scenes": n, "seed": args.seed, "flap_free": args.flap_free, "flap_free_seed": args.flap_free_seed,
                  "instruments": not args.no_instruments}
    if args.card:
        if args.data:
            raise ValueError("--card reports held-out rendered scenes: use it with --scenes, not --data")
        import shlex
        import sys

        from core.training.flap import write_card

        write_card(Path(args.model), Path(args.card), summary, n, args.seed,
                   "assent eval flap " + shlex.join(sys.argv[3:] if sys.argv[1:3] == ["eval", "flap"] else sys.argv[1:]))
        print(f"wrote {args.card}")
    by_threshold = summary.pop("by_threshold", {})
    report("flap", summary, {"model": str(args.model), "threshold": model.threshold, "min_area": model.min_area,
                             "min_relief": model.min_relief, "instrument_margin_px": model.instrument_margin,
                             **source,
                             "by_threshold": by_threshold}, args.json)
    for t, m in by_threshold.items():
        print(f"  at threshold {t}: " + ", ".join(f"{k} {v:.4g}" for k, v in m.items()))
    return 0
