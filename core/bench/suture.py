"""``assent bench suture``: whole suturing gestures in simulation (paper 001 §IV, Tables III–V).

The paper's design: 16 trials = hard/soft phantom × deep/point ξ × 4 repetitions. Each trial is
one session of the real gesture on the real Supervisor (inline perception) on the pybullet rig
(``suture-hard`` / ``suture-soft``, cable error on, placements drawn from the seed; seeds start at
7 000 000 and were never tuned on), a scripted surgeon choosing the preset and one throw,
acknowledging each step and holding the pedal through the stitch. The same scene and seed is then
run again with the kinematic controller for the stitch (below).

Per tick of the fixed-centre motion — the stitch and the extraction's turn along the needle's circle,
the steps' waypoints on the needle path (``SutureState.recording``), not the inserting arm's back-off
nor the 10 mm lift after the extraction — the simulator's truth (``rig.truth``, read here only, never
by the gesture) gives the needle centre and plane normal; their RMSE against the planned fixed centre
and the stitch-frame normal are ``needle_centre_rmse_mm`` / ``…_deg`` (Table III's definition: the
fixed-centre motion). ``needle_centre_rmse_all_mm`` / ``…_deg``: every tick of both steps, the lift
too (this bench's figure before 2026-12-18). ``needle_centre_rmse_stitch_mm`` / ``…_deg``: the stitch
alone. The suture parameters are the gesture's own measurement (eq. 16–17, from the marker-measured
trajectory): their absolute errors against the plan are averaged (``e_in_mm_mean`` …).
``success_count``: sessions ending ``done`` with the needle back in the inserting arm (the rig's grasp
state). ``vision_iterations_median``: eq. 13 steps per waypoint; ``plan_ms_median``: the planner.

The kinematic baseline runs the same scene and seed again with the same vision-based approach and
entry, and the stitch by the kinematic controller alone (``kinematic_steps=("stitch",)``: inverse
kinematics through the robot's nominal registration, no vision in the loop); the session is cut when
that stitch ends. ``kinematic_rmse_mm`` / ``…_deg``: its needle centre against the planned fixed centre
over the stitch (compare ``needle_centre_rmse_stitch_*``). A kinematic controller from the start
faulted before the stitch on the rig (26 mm off, the needle met the tissue or the tray in the approach
and slipped). ``kinematic_estimate_rmse_mm`` / ``…_deg``: on the vision runs, per tick of the stitch and
extraction, the needle centre as the encoders and the robot's nominal registration put it
(ᶜT_B,nominal·FK(q̂)·ᴱT_Gr·ᴳʳT_NC, the gesture's registered needle grasp) against the truth.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from core.bench.common import add_json_argument, median, progress, report

SEED_START = 7_000_000
KEYS = ("e_in", "e_out", "beta_in", "beta_out", "d_h", "s_n")


def add_arguments(parser) -> None:
    parser.add_argument("--trials", type=int, default=16, help="sessions (hard/soft × deep/point × repetitions), 16")
    parser.add_argument("--seed", type=int, default=SEED_START, help=f"first seed (default {SEED_START})")
    parser.add_argument("--max-time", type=float, default=120.0, help="simulated seconds per session at most")
    parser.add_argument("--no-kinematic", action="store_true", help="skip the kinematic-controller baseline runs")
    parser.add_argument("--no-blind-tip", action="store_true",
                        help="carry the holder blind at the end of the stitch without the seen tip (fix_blind off): "
                             "the comparison for that correction")
    add_json_argument(parser)


def trial_design(n: int, seed0: int) -> list[tuple[str, str, int]]:
    """(scene, preset, seed) of trial i: scenes and presets alternate so any prefix is balanced."""
    out = []
    for i in range(n):
        scene = ("suture-hard", "suture-soft")[i % 2]
        preset = ("deep", "point")[(i // 2) % 2]
        out.append((scene, preset, seed0 + i))
    return out


def kinematic_needle_estimate(robot, T_E_Gr: np.ndarray, T_Gr_NC: np.ndarray) -> np.ndarray:
    """ᶜT_NC as a kinematic-only controller sees it: the encoders' joints through the robot's
    nominal registration and its kinematics (no offsets), the grasper mount and the needle grasp."""
    from core.tasks.suturing import _q6

    return np.asarray(robot.T_cam_base_estimate, dtype=float) @ robot.arm.fk(_q6(robot)) @ T_E_Gr @ T_Gr_NC


def run_session(scene: str, preset: str, seed: int, *, controller: str = "vision", max_time: float = 120.0,
                kinematic_steps: tuple[str, ...] = (), blind_tip: bool = True) -> dict:
    """One scripted session; returns its outcome, truth errors and the gesture's measurements.
    ``kinematic_steps``: throw steps run by the kinematic controller (the rest by ``controller``); the
    session is then cut at the end of the first such step (the comparison ends there)."""
    from core.sim.world import World
    from core.tasks.supervisor import Supervisor, SupervisorConfig
    from core.tasks.suturing import SuturingGesture

    t0 = time.perf_counter()
    rig = World.from_scene(scene, seed)
    gesture = SuturingGesture(controller=controller, seed=seed, kinematic_steps=tuple(kinematic_steps),
                              blind_tip=blind_tip)
    cut = kinematic_steps[0] if kinematic_steps else None
    sup = Supervisor(gesture=gesture, rig=rig, config=SupervisorConfig(heartbeat_timeout=None, live_frame_period=None))
    events: list = []
    sup.add_listener(events.append)
    truth, kin_est, steps, on_path = [], [], [], []
    try:
        for _ in range(int(max_time / rig.control_period)):
            s = sup.snapshot()
            if s.finished:
                break
            if cut is not None and any(st["id"].split("-")[0] == cut and st["state"] in ("done", "failed")
                                       for st in s.steps):
                break
            if s.input and not s.input["pending"]:
                sup.submit_input("choice", preset if preset in s.input["options"] else "1", "bench")
            cur = next((st for st in s.steps if st["id"] == s.current_step), None)
            if cur and cur["state"] == "awaiting_ack":
                if cur["kind"] == "acknowledge":
                    sup.acknowledge(cur["id"], cur["digest"], "bench")
                elif not s.pedal_held:
                    sup.pedal(True, "bench")
            if cur and cur["state"] == "executing" and cur["id"].split("-")[0] in ("stitch", "extract"):
                truth.append(rig.truth.T_cam_needle())
                steps.append(cur["id"].split("-")[0])
                on_path.append(bool(gesture.state is not None and gesture.state.recording))
                S = gesture.state
                h = rig.needle_holder()
                if controller == "vision" and S is not None and h is not None and S.T_Gr_NC.get(h) is not None:
                    est = kinematic_needle_estimate(rig.robots[h], S.T_E_Gr[h], S.T_Gr_NC[h])
                    T = truth[-1]
                    kin_est.append((np.linalg.norm(est[:3, 3] - T[:3, 3]),
                                    np.arccos(np.clip(abs(est[:3, 2] @ T[:3, 2]), 0.0, 1.0))))
            sup.tick()
        s = sup.snapshot()
        plan = sup.plan
        row: dict = {"scene": scene, "preset": preset, "seed": seed, "controller": controller, "outcome": s.outcome,
                     "message": s.message, "wall_s": time.perf_counter() - t0, "sim_s": float(rig.time),
                     "handed_back": s.outcome == "done" and rig.needle_holder() == gesture.state.arms[0],
                     "kinematic_steps": list(kinematic_steps),
                     "iterations": list(gesture.state.iterations) if gesture.state else []}
        if truth and hasattr(plan, "needle_plan"):
            c = plan.cam(plan.needle_plan.path.centre)
            z = plan.T_C_S[:3, 2]
            e = np.array([np.linalg.norm(T[:3, 3] - c) for T in truth])
            a = np.array([np.arccos(np.clip(abs(T[:3, 2] @ z), 0, 1)) for T in truth])
            row.update(centre_rmse_all_mm=float(np.sqrt(np.mean(e ** 2)) * 1e3),
                       normal_rmse_all_deg=float(np.degrees(np.sqrt(np.mean(a ** 2)))), plan_ms=plan.plan_ms)
            fc = np.array(on_path)          # the fixed-centre motion: not the back-off, not the lift after it
            if fc.any():
                row.update(centre_rmse_mm=float(np.sqrt(np.mean(e[fc] ** 2)) * 1e3),
                           normal_rmse_deg=float(np.degrees(np.sqrt(np.mean(a[fc] ** 2)))))
            st = (np.array(steps) == "stitch") & fc
            if st.any():            # the stitch alone: what the kinematic-stitch comparison covers
                row.update(centre_rmse_stitch_mm=float(np.sqrt(np.mean(e[st] ** 2)) * 1e3),
                           normal_rmse_stitch_deg=float(np.degrees(np.sqrt(np.mean(a[st] ** 2)))))
        if kin_est:
            e = np.array(kin_est)
            row.update(kinematic_estimate_rmse_mm=float(np.sqrt(np.mean(e[:, 0] ** 2)) * 1e3),
                       kinematic_estimate_rmse_deg=float(np.degrees(np.sqrt(np.mean(e[:, 1] ** 2)))))
        throws = [e.data for e in events if e.kind == "throw"]
        if throws and throws[0].get("errors"):
            row["errors"] = {k: abs(float(throws[0]["errors"][k])) for k in KEYS}
        faults = [dict(e.data) for e in events if e.kind == "suture_fault"]
        if faults:
            row["faults"] = faults
        return row
    finally:
        sup.close()


def run(args) -> int:
    rows = []
    design = trial_design(args.trials, args.seed)
    for scene, preset, seed in progress(design, "sessions"):
        blind_tip = not getattr(args, "no_blind_tip", False)
        row = {"vision": run_session(scene, preset, seed, max_time=args.max_time, blind_tip=blind_tip)}
        if not args.no_kinematic:
            row["kinematic"] = run_session(scene, preset, seed, max_time=args.max_time, kinematic_steps=("stitch",),
                                           blind_tip=blind_tip)
        rows.append(row)
        if args.json:
            with open(Path(args.json).with_suffix(".rows.jsonl"), "a") as fh:
                fh.write(json.dumps(row, default=float) + "\n")
    v = [r["vision"] for r in rows]
    k = [r["kinematic"] for r in rows if "kinematic" in r]

    def rms(vals):
        vals = [x for x in vals if x is not None]
        return float(np.sqrt(np.mean(np.square(vals)))) if vals else None

    def mean_err(key):
        vals = [r["errors"][key] for r in v if r.get("errors")]
        return float(np.mean(vals)) if vals else None

    its = [i for r in v for i in r["iterations"]]
    plan_ms = [r["plan_ms"] for r in v if r.get("plan_ms") is not None]
    summary = {
        "needle_centre_rmse_mm": rms([r.get("centre_rmse_mm") for r in v]),
        "needle_centre_rmse_deg": rms([r.get("normal_rmse_deg") for r in v]),
        "kinematic_rmse_mm": rms([r.get("centre_rmse_stitch_mm") for r in k]),
        "kinematic_rmse_deg": rms([r.get("normal_rmse_stitch_deg") for r in k]),
        "needle_centre_rmse_all_mm": rms([r.get("centre_rmse_all_mm") for r in v]),
        "needle_centre_rmse_all_deg": rms([r.get("normal_rmse_all_deg") for r in v]),
        "needle_centre_rmse_stitch_mm": rms([r.get("centre_rmse_stitch_mm") for r in v]),
        "needle_centre_rmse_stitch_deg": rms([r.get("normal_rmse_stitch_deg") for r in v]),
        "kinematic_estimate_rmse_mm": rms([r.get("kinematic_estimate_rmse_mm") for r in v]),
        "kinematic_estimate_rmse_deg": rms([r.get("kinematic_estimate_rmse_deg") for r in v]),
        "e_in_mm_mean": mean_err("e_in"), "e_out_mm_mean": mean_err("e_out"),
        "beta_in_deg_mean": mean_err("beta_in"), "beta_out_deg_mean": mean_err("beta_out"),
        "d_h_mm_mean": mean_err("d_h"), "s_n_mm_mean": mean_err("s_n"),
        "success_count": int(sum(bool(r["handed_back"]) for r in v)),
        "vision_iterations_median": median(its) if its else None,
        "plan_ms_median": median(plan_ms) if plan_ms else None,
    }
    outcomes: dict = {}
    for r in v:
        outcomes[r["message"][:120]] = outcomes.get(r["message"][:120], 0) + 1
    details = {"trials": len(rows), "seed": args.seed, "blind_tip": not getattr(args, "no_blind_tip", False),
               "rows": rows, "vision_outcomes": outcomes,
               "paper": {"needle_centre_rmse_mm": 2.07, "needle_centre_rmse_deg": 4.29, "e_in_mm": 0.71,
                         "e_out_mm": 1.09, "beta_in_deg": 3.75, "beta_out_deg": 3.51, "d_h_mm": 0.59, "s_n_mm": 0.48},
               "units": "mm and degrees in this report; SI inside; suture parameter errors are |measured − planned|"}
    report("suture", summary, details, args.json)
    return 0
