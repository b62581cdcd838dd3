"""``assent bench grasp``: whole suture-thread grasps in simulation (paper 002 Table IV, E1–E4).

Each trial is one session of the real gesture on the real Supervisor (inline perception: each job
runs when the program asks for it, so the simulated clock does not move while it runs): a thread
scene drawn by :func:`core.sim.thread_scenes.sample_thread_scene` from its seed (thread shape,
length, tissue, camera, PSM placement and the trial's hand-eye and stereo calibration error, paper
002's E3), the stereo pair rendered by the world's endoscope, the thread U-Net on both images, the
trace from a scripted surgeon's click (uniformly within ``--click-px`` of the true tip, seeded), the
3D thread, the grasp pose through the estimated hand-eye, Alg. 2's trials with SIMI after each,
the hold-to-run pull-up. Seeds start at 5 000 000: held out (≥ 1 000 000) from everything the
thread U-Net saw, and outside every range its card lists as used for scoring.

Summary: ``success_count`` (sessions ending ``done`` with the thread really held at the end —
the simulator's grasp constraint — out of ``trials``); ``confirmed_count`` (SIMI said grasped) and
``false_grasp_count`` (SIMI said grasped, the jaws held nothing); ``grasp_time_s_median``
(simulated seconds from the click to the confirmed grasp, E2) and the same with the measured wall
time of the perception jobs in between added (``…_with_perception``: what a console running
perception in real time would take on this machine); ``e3_mm_mean`` and ``e3_mm_share_above_10``
(computed vs true grasp point through the estimated hand-eye, E3, every session that planned);
``trials_per_grasp_mean``; ``simi_grasped_mean`` (E4; see the note in the details); and
``detect_plan_ms_median`` (segment both images, trace, reconstruct, grasp pose, trials: wall ms).

``--seeds A,B,…`` runs those scene seeds instead of ``--seed``…``--seed + --trials − 1`` (to rerun
chosen sessions, e.g. the failures of a full run). ``--max-wall S`` starts no session after S wall
seconds (``trials`` then says how many ran, beside ``trials_requested``); each session's row is
appended to ``OUT.rows.jsonl`` as it ends, so a run stopped early keeps them; ``--resume ROWS``
continues from such a file (its seeds are not rerun).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from core.bench.common import add_json_argument, median, progress, report

SEED_START = 5_000_000


def add_arguments(parser) -> None:
    parser.add_argument("--trials", type=int, default=50, help="sessions (scenes), default 50")
    parser.add_argument("--seed", type=int, default=SEED_START, help=f"first scene seed (default {SEED_START})")
    parser.add_argument("--seeds", default=None, metavar="A,B,…",
                        help="comma-separated scene seeds to run instead of --seed … --seed + --trials − 1")
    parser.add_argument("--click-px", type=float, default=10.0, help="the click lands within this of the tip (px)")
    parser.add_argument("--clicks", type=int, default=3, help="clicks the surgeon makes before giving up")
    parser.add_argument("--model", default=None, help="thread U-Net weights (default: the gesture's)")
    parser.add_argument("--order", default="lateral-major", help="trial order: lateral-major | depth-major")
    parser.add_argument("--max-time", type=float, default=150.0, help="simulated seconds per session at most")
    parser.add_argument("--max-wall", type=float, default=None,
                        help="start no session after this many wall seconds; the report covers those run")
    parser.add_argument("--resume", metavar="ROWS", default=None,
                        help="an earlier run's OUT.rows.jsonl (same settings): its sessions count, their seeds are not rerun")
    add_json_argument(parser)


def parse_seeds(text: str) -> list[int]:
    """``"5000032,5000043"`` → [5000032, 5000043]; ValueError naming what is not a seed."""
    out = []
    for part in str(text).split(","):
        part = part.strip().replace("_", "")
        if not part.isdigit():
            raise ValueError(f"--seeds: {part!r} is not a non-negative integer seed (give e.g. 5000032,5000043)")
        out.append(int(part))
    if len(set(out)) != len(out):
        raise ValueError(f"--seeds: a seed is repeated in {text!r}")
    return out


def click_offset(seed: int, radius_px: float) -> np.ndarray:
    """The scripted surgeon's click offset from the tip (px): uniform on the disc of ``radius_px``."""
    rng = np.random.default_rng([int(seed), 0xC11C])
    r, a = radius_px * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
    return np.array([r * np.cos(a), r * np.sin(a)])


def run_trial(gesture, seed: int, *, click_px: float = 10.0, clicks: int = 3, max_time: float = 150.0) -> dict:
    """One session on the scene of ``seed``; returns its row (figures in s, mm, ms)."""
    from core.sim.thread_scenes import sample_thread_scene
    from core.tasks.scripted import ScriptedSurgeon, run_session
    from core.tasks.supervisor import Supervisor, SupervisorConfig

    t0 = time.perf_counter()
    spec = sample_thread_scene(seed)
    sup = Supervisor.for_scene(gesture, spec, seed, config=SupervisorConfig(live_frame_period=None))
    try:
        world = sup.rig
        tip = world.camera_true.project(world.thread_points_cam()[:1])[0]   # where the surgeon sees the tip
        events: list = []
        sup.add_listener(events.append)
        made: list = []

        def click(snap):
            if len(made) >= clicks:
                return None
            made.append(tip + click_offset(seed * 8 + len(made), click_px))
            return tuple(float(x) for x in made[-1])

        def give_up(s):
            snap = s.snapshot()
            if len(made) >= clicks and snap.input is not None and not snap.input["pending"] and not snap.finished:
                s.abort(f"bench: no plan after {clicks} clicks")

        snap = run_session(sup, ScriptedSurgeon(click=click), max_time=max_time, on_tick=give_up)
        held = bool(world.grasp is not None and world.grasp.holding)
    finally:
        sup.close()
    m = snap.metrics
    det = [e.data for e in events if e.kind == "detection"]
    tr = [e.data for e in events if e.kind == "trial"]
    found = [d for d in det if d.get("found")]
    perception_ms = sum(d["timings_ms"].get("render", 0) + d["timings_ms"].get("detect_plan", 0)
                        + d["timings_ms"].get("plan", 0) + d["timings_ms"].get("simi_reference", 0) for d in found[-1:])
    confirmed_at = m.get("grasp_trial")
    perception_ms += sum(t.get("simi_ms", 0.0) for t in tr if confirmed_at is None or t["index"] <= confirmed_at)
    row = {"seed": seed, "scene": spec.description, "outcome": snap.outcome, "message": snap.message,
           "clicks": len(made), "refusals": [d["reason"] for d in det if not d.get("found")],
           "confirmed": bool(m.get("grasped")), "held_at_end": held,
           "held_at_confirmation": m.get("held_at_confirmation"),
           "trials": m.get("trials"), "grasp_trial": confirmed_at, "grasp_time_s": m.get("grasp_time_s"),
           "simi_grasped": m.get("simi_grasped"), "e3_mm": m.get("e3_mm"),
           "detect_plan_ms": found[-1]["timings_ms"].get("detect_plan") if found else None,
           "stage_ms": found[-1]["timings_ms"] if found else None, "perception_ms_to_grasp": perception_ms,
           "sequence": [{"depth_mm": round(t["depth_mm"], 1), "lateral_mm": round(t["lateral_mm"], 1),
                         "blocked": t.get("blocked"), "simi": t.get("simi"), "grasped": t["grasped"],
                         "held": t.get("truth", {}).get("held")} for t in tr],
           "sim_time_s": snap.t, "wall_s": time.perf_counter() - t0}
    if row["grasp_time_s"] is not None:
        row["grasp_time_with_perception_s"] = row["grasp_time_s"] + perception_ms / 1e3
    return row


def run(args) -> int:
    import torch

    from core.bench.thread import cpu_environment
    from core.tasks.thread_grasp import ThreadGraspGesture

    torch.set_num_threads(2)
    gesture = ThreadGraspGesture(model_path=args.model, trial_order=args.order)
    load0 = os.getloadavg()[0]
    rows: list[dict] = []
    if args.resume:
        rows = [json.loads(line) for line in Path(args.resume).read_text().splitlines() if line.strip()]
        print(f"resumed: {len(rows)} sessions from {args.resume}")
    done = {r["seed"] for r in rows}
    rows_path = Path(f"{args.json}.rows.jsonl") if args.json else None
    if rows_path is not None:
        rows_path.parent.mkdir(parents=True, exist_ok=True)
        rows_path.write_text("".join(json.dumps(r, default=float) + "\n" for r in rows))
    seeds = parse_seeds(args.seeds) if args.seeds else [args.seed + i for i in range(args.trials)]
    t0 = time.perf_counter()
    try:
        for seed in progress(seeds, desc="grasp bench"):
            if seed in done:
                continue
            if args.max_wall is not None and time.perf_counter() - t0 > args.max_wall:
                break
            rows.append(run_trial(gesture, seed, click_px=args.click_px, clicks=args.clicks,
                                  max_time=args.max_time))
            if rows_path is not None:                      # a stopped run keeps the sessions it ran
                with rows_path.open("a") as f:
                    f.write(json.dumps(rows[-1], default=float) + "\n")
    except KeyboardInterrupt:
        print(f"interrupted: the report covers the {len(rows)} sessions that ended")
    if not rows:
        raise SystemExit("no session ended: nothing to report")
    ok = [r for r in rows if r["outcome"] == "done" and r["held_at_end"]]
    confirmed = [r for r in rows if r["confirmed"]]
    e3 = [r["e3_mm"] for r in rows if r["e3_mm"] is not None]
    times = [r["grasp_time_s"] for r in confirmed]
    summary = {
        "trials": len(rows),
        "trials_requested": len(seeds),
        "success_count": len(ok),
        "confirmed_count": len(confirmed),
        "false_grasp_count": sum(1 for r in confirmed if not r["held_at_confirmation"]),
        "grasp_time_s_median": median(times) if times else None,
        "grasp_time_s_median_with_perception": median(r["grasp_time_with_perception_s"] for r in confirmed)
        if confirmed else None,
        "e3_mm_mean": float(np.mean(e3)) if e3 else None,
        "e3_mm_share_above_10": float(np.mean(np.asarray(e3) > 10.0)) if e3 else None,
        "trials_per_grasp_mean": float(np.mean([r["trials"] for r in confirmed])) if confirmed else None,
        "simi_grasped_mean": float(np.mean([r["simi_grasped"] for r in confirmed])) if confirmed else None,
        "detect_plan_ms_median": median(r["detect_plan_ms"] for r in rows if r["detect_plan_ms"] is not None)
        if any(r["detect_plan_ms"] is not None for r in rows) else None,
    }
    seg = getattr(gesture.perception, "segmenter", None)
    details = {
        "paper_002_table_iv": {"success": "49/50", "grasp_time_s": "3.1–57.7, mean 33.1", "e3_mm_mean": 7.22,
                               "e3_share_above_10mm": 13 / 49, "simi_grasped": "51–80 %"},
        "seeds": f"{min(r['seed'] for r in rows)}…{max(r['seed'] for r in rows)}", "click_px": args.click_px,
        "trial_order": args.order, "grasp_config": {k: v for k, v in vars(gesture.grasp).items()},
        "execution": {k: v for k, v in vars(gesture.execution).items()},
        "grasp_time_s_all": times,
        "failures": [{k: r[k] for k in ("seed", "scene", "outcome", "message", "refusals", "e3_mm", "trials")}
                     for r in rows if r not in ok],
        "cpu_load_1min": {"start": load0, "end": os.getloadavg()[0]},
        "simi_note": ("SIMI (eq. 20) over the thread's presence at its tip-to-grasp pixels before and after the "
                      "transverse move (core.perception.thread_pipeline): 1 when the thread is still there, −1 "
                      "when it left all of them; the paper's E4 compares pixel coordinates, so its values differ"),
        "units": "s (simulated unless said), mm, ms (wall)",
        "sessions": rows,
    }
    out = report("grasp", summary, details, args.json)
    out["env"].update(cpu_environment())
    out["env"]["segmenter"] = {"model": str(gesture.model_path) if gesture.model_path else None,
                               "network": type(getattr(seg, "model", seg)).__name__,
                               "dtype": str(getattr(seg, "dtype", None))}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    return 0
