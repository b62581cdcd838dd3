"""``assent bench retraction``: visible-background gain of whole scripted retractions (paper 003 Fig. 12).

Each trial is a full session of the real pipeline — render, SGBM disparity, flap U-Net, plan (and
the choice of PSM), acknowledged approach, pedal-held retraction on the simulated dVRK — driven
by a scripted surgeon. Visible background is measured on the simulator's ground-truth
segmentation before (the frame perception saw) and after (the tool still holding the flap, as in
the paper) the retraction, over the whole image and the central ROI (half width × half height).

The headline figures read it as the paper does — its HSV filter counts the green background the
endoscope sees, so whatever covers it, tissue or instrument, hides it: the reference is the same
view with nothing in front of the background (:func:`core.tasks.retraction.clear_view`). The
``*_tool_excluded`` figures compare instead with the view without the tissue but with the tool
(the instrument never counts). ``--checkerboard`` lays the paper's green checkerboard on every
scene's background and adds the paper's own instrument, the HSV filter on the left image
(``hsv_*``), with its agreement with the ground truth (IoU and pixel agreement of the green
squares seen, and the difference of its visible fractions from the ground truth's, pp).

Scenes: the scene files (``--scenes``, default the three of paper 003 Fig. 9), ``--trials`` seeds
each from ``--seed``; or ``--random N`` randomised scenes
(:func:`core.sim.scenes.sample_retraction_scene`, scene seeds ``--seed`` … ``--seed + N − 1``,
one trial each), which must not be seeds the flap U-Net was trained on (refused).

Summary (percentage points / percent): ``gain_whole_mean``, ``gain_roi_mean``,
``gain_whole_min_scenario`` and ``gain_roi_min_scenario`` (the worst scene's mean gain; a
random scene is its own scenario), the same ``*_tool_excluded``, ``visible_before_min/max``,
``arm_counts`` (which PSM the plans chose) and, with a checkerboard, the HSV figures. A trial that
ends without an after-measurement (nothing detected, a failure) counts as no gain.
"""

from __future__ import annotations

import re
import statistics
import time

from core.bench.common import add_json_argument, progress, report

SCENES = ("flap-left", "flap-right", "flap-bottom")
#: where --random draws its scene seeds by default (far from the U-Net's training seeds)
RANDOM_SEED = 30001


def add_arguments(parser) -> None:
    parser.add_argument("--trials", type=int, default=5, help="seeds per scene file (default 5)")
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    parser.add_argument("--random", type=int, default=0, metavar="N",
                        help="instead of the scene files, N randomised retraction scenes (one trial each)")
    parser.add_argument("--seed", type=int, default=None,
                        help=f"first seed (default 1000; with --random the first scene seed, default {RANDOM_SEED})")
    parser.add_argument("--checkerboard", action="store_true",
                        help="lay paper 003's green checkerboard on the backgrounds and report its HSV filter too")
    parser.add_argument("--model", default=None, help="flap U-Net weights (default models/flap_unet.pt)")
    parser.add_argument("--max-time", type=float, default=60.0, help="simulated seconds per trial at most")
    add_json_argument(parser)


def training_seeds(model_path=None) -> range | None:
    """The scene seeds the flap U-Net at ``model_path`` was trained on (its metadata), or None."""
    from core.perception.flap import DEFAULT_MODEL_PATH
    from core.perception.unet import load_unet

    _, meta = load_unet(model_path or DEFAULT_MODEL_PATH)
    if "train_seeds" in meta:
        lo, hi = meta["train_seeds"]
        return range(int(lo), int(hi))
    m = re.search(r"seeds (\d+)…(\d+)", str(meta.get("data", "")))
    return range(int(m.group(1)), int(m.group(2)) + 1) if m else None


def random_scenes(n: int, seed: int, checkerboard: bool = False) -> list:
    """The randomised scenes of ``--random n --seed seed``: ``sample_retraction_scene`` of seeds
    ``seed`` … ``seed + n − 1``, named ``random-<seed>``."""
    import numpy as np

    from core.sim.scenes import sample_retraction_scene

    return [sample_retraction_scene(np.random.default_rng(s), name=f"random-{s}", checkerboard=checkerboard)
            for s in range(seed, seed + n)]


def run_trial(scene, seed: int, model_path=None, max_time: float = 60.0, checkerboard: bool = False) -> dict:
    """One scripted session on ``scene`` (a name or a ``SceneSpec``) with ``seed``; its figures in % / pp."""
    from core.sim.scenes import load_scene, replace
    from core.tasks.scripted import ScriptedSurgeon, run_session
    from core.tasks.supervisor import Supervisor, SupervisorConfig

    spec = load_scene(scene) if isinstance(scene, str) else scene
    if checkerboard:
        spec = replace(spec, checkerboard=True)
    t0 = time.perf_counter()
    sup = Supervisor.for_scene("retraction", spec, seed, gesture_config={"model_path": model_path},
                               config=SupervisorConfig(live_frame_period=None))
    try:
        snap = run_session(sup, ScriptedSurgeon(), max_time=max_time)
    finally:
        sup.close()
    m = snap.metrics
    out = {"scene": spec.name, "seed": seed, "outcome": snap.outcome, "message": snap.message,
           "steps": {s["id"]: s["state"] for s in snap.steps}, "sim_time_s": snap.t,
           "wall_s": time.perf_counter() - t0, "arm": (snap.plan or {}).get("arm")}
    for when in ("before", "after"):
        for part in ("whole", "roi"):
            for suffix in ("", "_tool_excluded"):
                k = f"visible_{when}_{part}{suffix}"
                if k in m:
                    out[k] = 100 * m[k]
            if f"hsv_visible_{when}_{part}" in m:
                out[f"hsv_visible_{when}_{part}"] = 100 * m[f"hsv_visible_{when}_{part}"]
                out[f"hsv_error_{when}_{part}"] = 100 * (m[f"hsv_visible_{when}_{part}"] - m[f"visible_{when}_{part}"])
        for k in ("iou", "pixel_agreement"):
            if f"hsv_{k}_{when}" in m:
                out[f"hsv_{k}_{when}"] = m[f"hsv_{k}_{when}"]
    if "visible_after_whole" in m:
        for part in ("whole", "roi"):
            out[f"gain_{part}"] = m[f"gain_{part}_pp"]
            out[f"gain_{part}_tool_excluded"] = m[f"gain_{part}_pp_tool_excluded"]
            if f"hsv_gain_{part}_pp" in m:
                out[f"hsv_gain_{part}"] = m[f"hsv_gain_{part}_pp"]
            if f"predicted_visible_after_{part}" in m:
                out[f"predicted_visible_after_{part}"] = 100 * m[f"predicted_visible_after_{part}"]
    return out


def summarise(trials: list[dict], scenes: list[str]) -> tuple[dict, dict]:
    """(summary, per-scene figures) of a list of trials."""
    def col(rows, k, default=None):
        return [t.get(k, default) for t in rows if t.get(k, default) is not None]

    per_scene = {}
    for scene in scenes:
        rows = [t for t in trials if t["scene"] == scene]
        measured = [t for t in rows if "gain_whole" in t]
        per_scene[scene] = {"trials": len(rows), "measured": len(measured),
                            "done": sum(t["outcome"] == "done" for t in rows),
                            "arms": sorted({t["arm"] for t in rows if t.get("arm")})}
        for k in ("visible_before_whole", "visible_after_whole", "visible_before_roi", "visible_after_roi",
                  "predicted_visible_after_whole", "predicted_visible_after_roi"):
            per_scene[scene][f"{k}_mean"] = _mean(col(measured, k))
        for k in ("gain_whole", "gain_roi", "gain_whole_tool_excluded", "gain_roi_tool_excluded",
                  "hsv_gain_whole", "hsv_gain_roi"):
            vals = col(rows, k, 0.0) if not k.startswith("hsv") else col(measured, k)
            per_scene[scene][f"{k}_mean"] = _mean(vals)
    before = col(trials, "visible_before_whole")
    summary = {}
    for suffix in ("", "_tool_excluded"):
        for part in ("whole", "roi"):
            summary[f"gain_{part}_mean{suffix}"] = _mean(col(trials, f"gain_{part}{suffix}", 0.0))
        for part in ("whole", "roi"):
            summary[f"gain_{part}_min_scenario{suffix}"] = min(per_scene[s][f"gain_{part}{suffix}_mean"]
                                                              for s in scenes)
    summary.update(visible_before_min=min(before) if before else float("nan"),
                   visible_before_max=max(before) if before else float("nan"),
                   trials=len(trials), trials_done=sum(t["outcome"] == "done" for t in trials))
    arms = {}
    for t in trials:
        if t.get("arm"):
            arms[t["arm"]] = arms.get(t["arm"], 0) + 1
    summary["arm_counts"] = ", ".join(f"{a} {n}" for a, n in sorted(arms.items())) or "none"
    pred = [(t["predicted_visible_after_whole"], t["visible_after_whole"]) for t in trials
            if "predicted_visible_after_whole" in t]
    if pred:
        summary["predicted_minus_measured_after_whole_mean"] = _mean(p - m for p, m in pred)
        summary["predicted_minus_measured_after_whole_max_abs"] = max(abs(p - m) for p, m in pred)
    if any("hsv_gain_whole" in t for t in trials):
        for part in ("whole", "roi"):
            summary[f"hsv_gain_{part}_mean"] = _mean(col(trials, f"hsv_gain_{part}"))
        errs = [abs(t[k]) for t in trials for k in t if k.startswith("hsv_error_")]
        summary["hsv_error_abs_max_pp"] = max(errs) if errs else float("nan")
        summary["hsv_error_abs_mean_pp"] = _mean(errs)
        ious = [t[k] for t in trials for k in ("hsv_iou_before", "hsv_iou_after") if k in t]
        summary["hsv_iou_min"] = min(ious) if ious else float("nan")
        summary["hsv_iou_mean"] = _mean(ious)
        agree = [t[k] for t in trials for k in ("hsv_pixel_agreement_before", "hsv_pixel_agreement_after") if k in t]
        summary["hsv_pixel_agreement_min"] = min(agree) if agree else float("nan")
    return summary, per_scene


def run(args) -> int:
    import torch

    torch.set_num_threads(1)   # more threads oversubscribe a small shared machine (see bench latency)
    if args.random:
        if args.random < 1:
            raise SystemExit("assent bench retraction: --random needs N ≥ 1")
        first = RANDOM_SEED if args.seed is None else args.seed
        seeds = range(first, first + args.random)
        trained = training_seeds(args.model)
        if trained is not None and set(seeds) & set(trained):
            raise SystemExit(f"assent bench retraction: random scene seeds {seeds.start}…{seeds.stop - 1} overlap the "
                             f"flap U-Net's training seeds {trained.start}…{trained.stop - 1}; pick another --seed")
        specs = random_scenes(args.random, first, args.checkerboard)
        jobs = [(spec, spec_seed) for spec, spec_seed in zip(specs, seeds)]
        scenes = [s.name for s in specs]
    else:
        scenes = [s for s in args.scenes.split(",") if s]
        if args.trials < 1 or not scenes:
            raise SystemExit("assent bench retraction: need --trials ≥ 1 and at least one scene")
        first = 1000 if args.seed is None else args.seed
        jobs = [(scene, first + i) for scene in scenes for i in range(args.trials)]
    trials = []
    for scene, seed in progress(jobs, desc="retraction trials", total=len(jobs)):
        trials.append(run_trial(scene, seed, args.model, args.max_time, args.checkerboard))
    summary, per_scene = summarise(trials, scenes)
    report("retraction", summary, {"per_scene": per_scene, "trials": trials, "random": args.random,
                                   "checkerboard": args.checkerboard,
                                   "units": "percent of the image / percentage points (ground-truth masks; "
                                            "hsv_*: the HSV filter on the left image)"},
           args.json)
    return 0


def _mean(xs) -> float:
    xs = list(xs)
    return float(statistics.fmean(xs)) if xs else float("nan")
