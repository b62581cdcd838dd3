"""``assent bench retraction``: visible-background gain of whole scripted retractions (paper 003 Fig. 12).

Each trial is a full session of the real pipeline — render, SGBM disparity, flap U-Net, plan,
acknowledged approach, pedal-held retraction on the simulated PSM — driven by a scripted surgeon.
Visible background is measured on the simulator's ground-truth segmentation before (the frame
perception saw) and after (the tool still holding the flap, as in the paper) the retraction, over
the whole image and the central ROI (half width × half height), against the paper's reference,
"an image where no tissue occludes the scene": the same state rendered without the flap
(:func:`core.tasks.retraction.tissue_free`), so the instrument in view is not counted as tissue.
The details also give the ``*_raw`` figures against the whole image (tool occlusion included).

Summary (percentage points / percent): ``gain_whole_mean``, ``gain_roi_mean``,
``gain_whole_min_scenario`` (the worst scene's mean whole-image gain), ``visible_before_min``,
``visible_before_max``. Seeds start at ``--seed`` (default 1000, outside the scenes' seeds used by
the tests).
"""

from __future__ import annotations

import statistics
import time

from core.bench.common import add_json_argument, progress, report

SCENES = ("flap-left", "flap-right", "flap-bottom")


def add_arguments(parser) -> None:
    parser.add_argument("--trials", type=int, default=5, help="seeds per scene (default 5)")
    parser.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    parser.add_argument("--seed", type=int, default=1000, help="first seed (default 1000)")
    parser.add_argument("--model", default=None, help="flap U-Net weights (default models/flap_unet.pt)")
    parser.add_argument("--max-time", type=float, default=60.0, help="simulated seconds per trial at most")
    add_json_argument(parser)


def run_trial(scene: str, seed: int, model_path=None, max_time: float = 60.0) -> dict:
    from core.tasks.scripted import ScriptedSurgeon, run_session
    from core.tasks.supervisor import Supervisor, SupervisorConfig

    t0 = time.perf_counter()
    sup = Supervisor.for_scene("retraction", scene, seed, gesture_config={"model_path": model_path},
                               config=SupervisorConfig(live_frame_period=None))
    try:
        snap = run_session(sup, ScriptedSurgeon(), max_time=max_time)
    finally:
        sup.close()
    m = snap.metrics
    out = {"scene": scene, "seed": seed, "outcome": snap.outcome, "message": snap.message,
           "steps": {s["id"]: s["state"] for s in snap.steps}, "sim_time_s": snap.t,
           "wall_s": time.perf_counter() - t0}
    if "visible_before_whole" in m:
        out.update(visible_before_whole=100 * m["visible_before_whole"], visible_before_roi=100 * m["visible_before_roi"])
    if "visible_after_whole" in m:
        out.update(visible_after_whole=100 * m["visible_after_whole"], visible_after_roi=100 * m["visible_after_roi"],
                   gain_whole=m["gain_whole_pp"], gain_roi=m["gain_roi_pp"],
                   gain_whole_raw=m.get("gain_whole_pp_raw"), gain_roi_raw=m.get("gain_roi_pp_raw"))
    return out


def run(args) -> int:
    import torch

    torch.set_num_threads(1)   # more threads oversubscribe a small shared machine (see bench latency)
    scenes = [s for s in args.scenes.split(",") if s]
    if args.trials < 1 or not scenes:
        raise SystemExit("assent bench retraction: need --trials ≥ 1 and at least one scene")
    jobs = [(scene, args.seed + i) for scene in scenes for i in range(args.trials)]
    trials = []
    for scene, seed in progress(jobs, desc="retraction trials", total=len(jobs)):
        trials.append(run_trial(scene, seed, args.model, args.max_time))
    measured = [t for t in trials if "gain_whole" in t]
    before = [t["visible_before_whole"] for t in trials if "visible_before_whole" in t]
    per_scene = {}
    for scene in scenes:
        rows = [t for t in measured if t["scene"] == scene]
        per_scene[scene] = {
            "trials": sum(t["scene"] == scene for t in trials), "measured": len(rows),
            "done": sum(t["outcome"] == "done" for t in trials if t["scene"] == scene),
            "visible_before_whole_mean": _mean([t["visible_before_whole"] for t in rows]),
            "visible_after_whole_mean": _mean([t["visible_after_whole"] for t in rows]),
            "visible_before_roi_mean": _mean([t["visible_before_roi"] for t in rows]),
            "visible_after_roi_mean": _mean([t["visible_after_roi"] for t in rows]),
            "gain_whole_mean": _mean([t["gain_whole"] for t in rows]),
            "gain_roi_mean": _mean([t["gain_roi"] for t in rows]),
            "gain_whole_raw_mean": _mean([t["gain_whole_raw"] for t in rows if t.get("gain_whole_raw") is not None]),
            "gain_roi_raw_mean": _mean([t["gain_roi_raw"] for t in rows if t.get("gain_roi_raw") is not None]),
        }
    # a trial that ended without an after-measurement (nothing detected, failure) counts as no gain
    gains_w = [t.get("gain_whole", 0.0) for t in trials]
    gains_r = [t.get("gain_roi", 0.0) for t in trials]
    scene_means = [_mean([t.get("gain_whole", 0.0) for t in trials if t["scene"] == s]) for s in scenes]
    summary = {
        "gain_whole_mean": _mean(gains_w),
        "gain_roi_mean": _mean(gains_r),
        "gain_whole_min_scenario": min(scene_means),
        "visible_before_min": min(before) if before else float("nan"),
        "visible_before_max": max(before) if before else float("nan"),
        "trials": len(trials),
        "trials_done": sum(t["outcome"] == "done" for t in trials),
    }
    report("retraction", summary, {"per_scene": per_scene, "trials": trials,
                                   "units": "percent of the image / percentage points (ground-truth masks)"},
           args.json)
    return 0


def _mean(xs) -> float:
    xs = list(xs)
    return float(statistics.fmean(xs)) if xs else float("nan")
