"""``assent eval thread``: IoU, Dice and recall of a thread segmenter on held-out generated images.

Images are the left views of ``render_random_thread_sample(seed)`` for ``--images`` seeds from
``--seed`` on (≥ 1 000 000: never used in training), at full resolution (640×480). Per image:
IoU = |P∩G| / |P∪G|, Dice = 2|P∩G| / (|P| + |G|), recall = |P∩G| / |G|; the summary is the mean
(and standard deviation) over images, as paper 002's Tables I–II. Because the threads are 1–6 px
wide, sub-pixel boundary placement dominates IoU; ``precision_1px`` / ``recall_1px`` / ``f1_1px``
also count a pixel as right when it lies within one pixel (8-neighbourhood) of the other mask —
how usable a mask is for tracing, reported beside (never instead of) the strict figures.

``--sim``: the images are frames of the pybullet thread world instead
(:func:`core.sim.thread_world_frames.render_thread_frame`: the thread as a chain of links on the
tissue, rendered by the world's endoscope, ground truth from the bodies; cached under
``datasets/thread/sim/``), and besides the left views' IoU, Dice and recall the report gives the
3D length error of the whole perception of the gesture on each frame
(:func:`core.perception.thread_pipeline.detect_thread` with this model, from a click 7 px from the
true tip): ``length_error_mm_mean`` / ``_max`` over the frames it did not refuse, and
``refusals`` with each reason in the details; the same over the frames where nothing hides any of
the thread (``…_thread_in_view``: :func:`hidden_fraction` ≤ 1 %, from the ground truth — a tool
over the thread makes its visible length shorter than its true one whatever perception does).

``--frangi``: the baseline of Table I, scikit-image's Frangi vesselness on the grey image,
both ridge polarities (threads are dark or light), σ ∈ {0.5, 1, 1.5, 2, 3} px, normalised by its
maximum in each image and cut at a threshold chosen to maximise the mean IoU on 20 *training*
images (seeds 0–19), so the baseline is tuned as fairly as the network, on training data only.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from core.bench.common import add_json_argument, progress, report
from core.sim.thread_images import HELD_OUT_SEED_START
from core.training import thread_data

FRANGI_SIGMAS = (0.5, 1.0, 1.5, 2.0, 3.0)
FRANGI_THRESHOLDS = tuple(np.round(np.geomspace(0.005, 0.5, 25), 4))


def add_arguments(parser) -> None:
    parser.add_argument("--model", default="models/thread_unet.pt", help="weights from `assent train thread`")
    parser.add_argument("--images", type=int, default=100, help="number of held-out images")
    parser.add_argument("--seed", type=int, default=thread_data.EVAL_START,
                        help=f"first held-out seed (≥ {HELD_OUT_SEED_START})")
    parser.add_argument("--tissues", default=None,
                        help="comma-separated background kinds (mucosa, muscle, fat, phantom) of the held-out images "
                             "(default: all, as drawn)")
    parser.add_argument("--sim", action="store_true",
                        help="score frames of the pybullet thread world (and the 3D length error of detect_thread "
                             "on them) instead of the generator's images")
    parser.add_argument("--grey", action="store_true",
                        help="the same seeds grey on grey with a 0.10–0.15 mm thread (1–2 px, the resolution limit)")
    parser.add_argument("--frangi", action="store_true", help="also evaluate the Frangi-filter baseline")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--cache", default=str(thread_data.DEFAULT_CACHE), help="rendered-image cache folder")
    add_json_argument(parser)


def mask_scores(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """IoU, Dice and recall of a predicted bool mask against the ground truth."""
    pred, gt = np.asarray(pred, bool), np.asarray(gt, bool)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    if not gt.any():
        raise ValueError("ground truth mask is empty")
    inter = np.count_nonzero(pred & gt)
    union = np.count_nonzero(pred | gt)
    near_gt, near_pred = _dilate1(gt), _dilate1(pred)
    n_pred = np.count_nonzero(pred)
    p1 = np.count_nonzero(pred & near_gt) / n_pred if n_pred else 0.0
    r1 = np.count_nonzero(gt & near_pred) / np.count_nonzero(gt)
    return {"iou": inter / union, "dice": 2 * inter / (n_pred + np.count_nonzero(gt)),
            "recall": inter / np.count_nonzero(gt),
            "precision_1px": p1, "recall_1px": r1, "f1_1px": 2 * p1 * r1 / (p1 + r1) if p1 + r1 else 0.0}


def _dilate1(mask: np.ndarray) -> np.ndarray:
    """Pixels within one pixel (8-neighbourhood) of the mask."""
    return cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0


def summarise(scores: list[dict[str, float]]) -> dict[str, float]:
    out = {}
    for k in ("iou", "dice", "recall", "precision_1px", "recall_1px", "f1_1px"):
        v = np.array([s[k] for s in scores])
        out[k] = float(v.mean())
        out[k + "_std"] = float(v.std())
    out["images"] = len(scores)
    return out


def frangi_response(image: np.ndarray) -> np.ndarray:
    """Frangi vesselness of both polarities, normalised to a maximum of 1."""
    from skimage.color import rgb2gray
    from skimage.filters import frangi

    g = rgb2gray(image)
    r = np.maximum(frangi(g, sigmas=FRANGI_SIGMAS, black_ridges=True), frangi(g, sigmas=FRANGI_SIGMAS, black_ridges=False))
    return r / max(float(r.max()), 1e-12)


def calibrate_frangi(cache: Path, n: int = 20) -> float:
    """The threshold on the normalised response with the best mean IoU on training images 0…n−1."""
    resp, gts = [], []
    for seed in thread_data.seeds("labelled", n):
        img, gt = thread_data.load_image(seed, labelled=True, cache=cache)
        resp.append(frangi_response(img))
        gts.append(gt)
    best = max(FRANGI_THRESHOLDS, key=lambda t: np.mean([mask_scores(r >= t, g)["iou"] for r, g in zip(resp, gts)]))
    return float(best)


THRESHOLDS = (0.4, 0.45, 0.5, 0.55, 0.6, 0.65)
# at most half the mask of the smallest thread the task has (110 mm, 0.2 mm thick, far: ~850 px at
# 640×480): a larger minimum can delete a whole thread found in two pieces, whatever the mean IoU says
MIN_COMPONENTS_PX = (0, 25, 50, 100, 200, 400)
LINKS_PX = (0, 2, 4, 8, 16)


def select_postprocessing(model, seeds: list[int], cache: Path, tissues: tuple[str, ...] | None = None) -> dict:
    """The threshold, minimum group size and linking distance (from :data:`THRESHOLDS` ×
    :data:`MIN_COMPONENTS_PX` × :data:`LINKS_PX`) with the best mean IoU on the validation ``seeds``
    (rendered on ``tissues`` only when given), and that IoU: ``{"threshold", "min_component_px",
    "link_px", "validation_iou", "validation_seeds"}``. ``model``: a thread U-Net in eval mode."""
    from core.perception.thread_seg import ThreadSegmenter, drop_small_components

    lo, hi = thread_data.VALIDATION_START, thread_data.VALIDATION_END
    if not seeds or min(seeds) < lo or max(seeds) >= hi:
        raise ValueError(f"validation seeds must lie in {lo}…{hi - 1}: lower ones are training or held-out "
                         "evaluation data, higher ones the model test's")
    seg = ThreadSegmenter(model=model)
    iou = np.zeros((len(THRESHOLDS), len(MIN_COMPONENTS_PX), len(LINKS_PX)))
    for seed in progress(seeds, desc="validation"):
        img, gt = thread_data.load_image(seed, labelled=True, cache=cache, tissues=tissues)
        p = seg.probabilities(img)
        for i, t in enumerate(THRESHOLDS):
            for j, n in enumerate(MIN_COMPONENTS_PX):
                for k, link in enumerate(LINKS_PX):
                    m = drop_small_components(p >= t, n, link)
                    iou[i, j, k] += np.count_nonzero(m & gt) / np.count_nonzero(m | gt)
    i, j, k = np.unravel_index(int(np.argmax(iou)), iou.shape)
    return {"threshold": THRESHOLDS[i], "min_component_px": MIN_COMPONENTS_PX[j], "link_px": LINKS_PX[k],
            "validation_iou": round(float(iou[i, j, k] / len(seeds)), 4),
            "validation_seeds": f"{seeds[0]}…{seeds[-1]}" + (f" on {'/'.join(tissues)}" if tissues else "")}


def evaluate(segment, seeds: list[int], cache: Path, desc: str, tissues: tuple[str, ...] | None = None,
             grey: bool = False) -> tuple[dict[str, float], list[dict]]:
    scores = []
    for seed in progress(seeds, desc=desc):
        img, gt = thread_data.load_image(seed, labelled=True, cache=cache, tissues=tissues, grey=grey)
        s = mask_scores(segment(img), gt)
        s["seed"] = seed
        scores.append(s)
    return summarise(scores), scores


def hidden_fraction(sample) -> float:
    """The fraction of a frame's thread that something hides (the tool): centre-line points, every
    0.25 mm, whose projection lies more than 1.5 px from the visible thread's ground-truth mask, in
    the left or the right image (the larger). Ground truth, for scoring only."""
    worst = 0.0
    for right, mask in ((False, sample.mask_left), (True, sample.mask_right)):
        dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
        uv = np.round(sample.camera.project(sample.curve, right=right)).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < mask.shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < mask.shape[0])
        d = np.full(len(uv), np.inf)
        d[ok] = dist[uv[ok, 1], uv[ok, 0]]
        worst = max(worst, float(np.mean(d > 1.5)))
    return worst


def evaluate_sim(seg, seeds: list[int], cache: Path) -> tuple[dict, list[dict]]:
    """Left-view IoU / Dice / recall and the 3D length error of :func:`detect_thread` on
    simulator frames (see the module docstring)."""
    from core.geometry.camera import StereoFrame
    from core.perception.thread_pipeline import ThreadRefusal, detect_thread

    scores, rows = [], []
    for seed in progress(seeds, desc="eval thread --sim"):
        s = thread_data.load_sim_frame(seed, cache=cache)
        sc = mask_scores(seg(s.left), s.mask_left)
        right = mask_scores(seg(s.right), s.mask_right)
        d = detect_thread(StereoFrame(left=s.left, right=s.right, camera=s.camera),
                          s.tip_left + np.array([5.0, -5.0]), seg)
        row = {"seed": seed, "shape": s.shape, "length_mm": s.length * 1e3, "tissue": s.tissue,
               "hidden": hidden_fraction(s),
               "right_iou": right["iou"], "right_dice": right["dice"], "right_recall": right["recall"], **sc}
        if isinstance(d, ThreadRefusal):
            row["refusal"] = f"{d.stage}: {d.reason}"
        elif getattr(d, "untraced", ""):            # planned, but its 3D length is the traced part's only
            row["refusal"] = f"trace_coverage: {d.untraced}"
        else:
            row["length_error_mm"] = (d.thread.length - s.length) * 1e3
            row["detect_plan_ms"] = d.timings_ms["total"]
        scores.append(sc)
        rows.append(row)
    summary = summarise(scores)
    err = np.abs([r["length_error_mm"] for r in rows if "length_error_mm" in r])
    seen = [r for r in rows if r["hidden"] <= 0.01]
    err_seen = np.abs([r["length_error_mm"] for r in seen if "length_error_mm" in r])
    summary.update({
        "right_iou": float(np.mean([r["right_iou"] for r in rows])),
        "right_dice": float(np.mean([r["right_dice"] for r in rows])),
        "right_recall": float(np.mean([r["right_recall"] for r in rows])),
        "length_error_mm_mean": float(err.mean()) if len(err) else None,
        "length_error_mm_median": float(np.median(err)) if len(err) else None,
        "length_error_mm_max": float(err.max()) if len(err) else None,
        "refusals": sum(1 for r in rows if "refusal" in r),
        "frames_thread_hidden": len(rows) - len(seen),
        "length_error_mm_mean_thread_in_view": float(err_seen.mean()) if len(err_seen) else None,
        "length_error_mm_max_thread_in_view": float(err_seen.max()) if len(err_seen) else None,
        "refusals_thread_in_view": sum(1 for r in seen if "refusal" in r),
    })
    return summary, rows


def run(args) -> int:
    import torch

    from core.perception.thread_seg import load_thread_segmenter

    torch.set_num_threads(args.threads)
    if args.seed < HELD_OUT_SEED_START:
        raise ValueError(f"--seed must be ≥ {HELD_OUT_SEED_START}: lower seeds are training data")
    if args.images < 1:
        raise ValueError("--images must be ≥ 1")
    tissues = thread_data.parse_tissues(args.tissues)
    cache = Path(args.cache)
    seeds = list(range(args.seed, args.seed + args.images))
    seg = load_thread_segmenter(args.model)
    if args.sim:
        if tissues or args.grey or args.frangi:
            raise ValueError("--sim frames come as the world renders them: no --tissues, --grey or --frangi")
        summary, per_image = evaluate_sim(seg, seeds, cache)
        report("thread segmentation (simulator frames)", summary,
               {"model": str(args.model), "metadata": seg.metadata, "seeds": f"{seeds[0]}…{seeds[-1]}",
                "frames": "core.sim.thread_world_frames.render_thread_frame(seed)", "click_offset_px": 7.07,
                "units": "mm (report units)", "per_image": per_image}, args.json)
        return 0
    summary, per_image = evaluate(seg, seeds, cache, "eval thread", tissues, grey=args.grey)
    details = {"model": str(args.model), "metadata": seg.metadata, "seeds": f"{seeds[0]}…{seeds[-1]}",
               "tissues": list(tissues) if tissues else "all", "grey": args.grey,
               "resolution": "640×480 (full)", "per_image": per_image}
    if args.frangi:
        t = calibrate_frangi(cache)
        f_summary, f_per_image = evaluate(lambda im: frangi_response(im) >= t, seeds, cache, "eval frangi", tissues,
                                          grey=args.grey)
        for k, v in f_summary.items():
            if k != "images" and "1px" not in k:
                summary["frangi_" + k] = v
        details["frangi"] = {"threshold": t, "sigmas_px": FRANGI_SIGMAS, "calibrated_on": "training seeds 0…19",
                             "per_image": f_per_image}
    report("thread segmentation", summary, details, args.json)
    print(f"(held-out seeds {seeds[0]}…{seeds[-1]})", file=sys.stderr)
    return 0
