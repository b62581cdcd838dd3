"""``assent bench latency``: StereoFrame → retraction plan at 640×480, disparity included.

Frames are rendered once (not timed) from the three retraction scenes at held-out seeds; then
each frame goes through the whole chain ``detect_flap`` + ``plan_retraction`` + the choice of PSM
(``with_arm`` over the scene's two PSMs; the figure that matters, ``retraction_detect_plan_ms_median``;
paper 003: the U-Net alone < 42 ms on a GPU), and through its parts separately: SGBM disparity,
the U-Net share (colour depth map, network at its input size, upsampling, the 0.8 threshold, small
regions and the relief rule), the features/plan share (CT, CB, GP, 3D, plan) and the arm choice
(each arm's approach goals, reach check and instrument silhouette at the final pose).
Medians over ``--repeats`` runs per frame after one warm-up; torch uses ``--threads`` threads.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from core.bench.common import add_json_argument, median, progress, report

SCENES = ("flap-left", "flap-right", "flap-bottom")


def add_arguments(parser) -> None:
    parser.add_argument("--seeds", type=int, default=3, help="seeds per scene (default 3)")
    parser.add_argument("--seed", type=int, default=2000, help="first seed (default 2000)")
    parser.add_argument("--repeats", type=int, default=10, help="timed runs per frame (default 10)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: on a small shared machine more threads oversubscribe the cores "
                             "and OpenMP spin-waits make the U-Net ~50× slower)")
    parser.add_argument("--model", default=None, help="flap U-Net weights (default models/flap_unet.pt)")
    add_json_argument(parser)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3


def render_frames(scenes, seeds) -> list:
    from core.sim.world import World

    frames = []
    for scene in scenes:
        for seed in seeds:
            world = World.from_scene(scene, seed)
            try:
                frames.append((scene, seed, world.render()))
            finally:
                world.close()
    return frames


def run(args) -> int:
    import torch

    from core.geometry.se3 import inv_T
    from core.perception.flap import DEFAULT_MODEL_PATH, FlapModel, detect_flap
    from core.perception.stereo import colour_depth_map, compute_disparity
    from core.planning.retraction import RetractionConfig, RetractionPlan, plan_retraction, with_arm
    from core.planning.retraction_arms import ArmModel
    from core.sim.scenes import load_scene

    if args.repeats < 1 or args.seeds < 1:
        raise SystemExit("assent bench latency: need --repeats ≥ 1 and --seeds ≥ 1")
    torch.set_num_threads(args.threads)
    model = FlapModel.load(args.model or DEFAULT_MODEL_PATH)
    cfg = RetractionConfig()
    frames = render_frames(SCENES, range(args.seed, args.seed + args.seeds))
    parts = {"total": [], "disparity": [], "unet": [], "features_plan": [], "arm_choice": []}
    planned = 0
    for scene, _seed, frame in progress(frames, desc="latency frames", total=len(frames)):
        spec = load_scene(scene)
        arms = [ArmModel(name=n, T_cam_base=inv_T(frame.T_world_cam) @ p.T_world_base(), q=p.q_home)
                for n, p in spec.psms.items()]

        def whole():
            det = detect_flap(frame, model)
            if not hasattr(det, "mask"):
                return det
            plan = plan_retraction(det.mask, det.disparity, frame.camera, cfg)
            return with_arm(plan, arms) if isinstance(plan, RetractionPlan) else plan

        out = whole()  # warm-up
        planned += isinstance(out, RetractionPlan)
        for _ in range(args.repeats):
            _, ms = _timed(whole)
            parts["total"].append(ms)
            disparity, ms_d = _timed(lambda: compute_disparity(frame.left, frame.right, frame.camera, model.stereo))

            def unet():
                dm = colour_depth_map(disparity, frame.camera, model.stereo)
                return model.segment(model.predict(dm), disparity, frame.camera.fx * frame.camera.baseline)

            mask, ms_u = _timed(unet)
            parts["disparity"].append(ms_d)
            parts["unet"].append(ms_u)
            if mask.any():
                plan, ms_p = _timed(lambda: plan_retraction(mask, disparity, frame.camera, cfg))
                parts["features_plan"].append(ms_p)
                if isinstance(plan, RetractionPlan):
                    _, ms_a = _timed(lambda: with_arm(plan, arms))
                    parts["arm_choice"].append(ms_a)
    summary = {
        "retraction_detect_plan_ms_median": median(parts["total"]),
        "disparity_ms_median": median(parts["disparity"]),
        "unet_ms_median": median(parts["unet"]),
        "features_plan_ms_median": median(parts["features_plan"]) if parts["features_plan"] else float("nan"),
        "arm_choice_ms_median": median(parts["arm_choice"]) if parts["arm_choice"] else float("nan"),
        "retraction_detect_plan_ms_p90": float(np.percentile(parts["total"], 90)),
        "frames": len(frames),
        "frames_planned": planned,
        "torch_threads": torch.get_num_threads(),
    }
    details = {"resolution": [frames[0][2].camera.width, frames[0][2].camera.height] if frames else None,
               "repeats_per_frame": args.repeats, "stereo": dataclasses.asdict(model.stereo),
               "model_input_size": list(model.input_size),
               "samples_ms": {k: [round(x, 3) for x in v] for k, v in parts.items()}}
    report("latency", summary, details, args.json)
    return 0
