"""``assent bench stop``: hold-to-run halts the tool within one control period.

Trials run in real retraction sessions (perception, plan, acknowledged approach) during the
pedal-held retraction: the scripted surgeon presses the pedal, holds it for a random 2–12 control
periods, then one of three randomised stops happens — a pedal release, a lost connection
(``connection_lost``) or missed heartbeats (the surgeon stops sending them; the stop instant is
when the last heartbeat becomes older than ``heartbeat_timeout``). A trial counts as *halted within
one period* when, from the end of the first control period after the stop instant, the tool tip
(``measured_cp``) moves less than ``--tolerance`` (default 20 µm) over the next ``--watch``
periods (``coast_in_first_period_um_max`` reports how far it still went during that first
period). A new session starts whenever the retraction line is used up.

``control_period_ms`` is the supervisor's fixed period; the benchmark also runs one session on a
real-time control thread (sleep until the next deadline, perception on a worker thread, as the
server does) for ``--realtime`` seconds and reports the measured period (median, p99) and the
tick's own duration.

With ``--ws-trials N`` (default 40; 0 skips it) it also measures through the real channel: the
websocket of a running ``assent serve`` under load (``--ws-watchers`` reading clients and one that
never reads) — see :mod:`core.bench.stop_ws` for the ``ws_*`` figures.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time

import numpy as np

from core.bench.common import add_json_argument, report

KINDS = ("release", "connection_lost", "heartbeat")


def add_arguments(parser) -> None:
    parser.add_argument("--trials", type=int, default=1000, help="number of stops (default 1000)")
    parser.add_argument("--seed", type=int, default=3000, help="seed of the trial schedule and first scene seed")
    parser.add_argument("--tolerance", type=float, default=20e-6, help="residual motion counted as halted (m)")
    parser.add_argument("--watch", type=int, default=20, help="periods watched after the stop")
    parser.add_argument("--realtime", type=float, default=5.0, help="seconds of the real-time period check (0: skip)")
    parser.add_argument("--heartbeat-timeout", type=float, default=0.1,
                        help="heartbeat timeout of the trial sessions (s, default 0.1: short, so that a missed-heartbeat "
                             "trial uses little of the retraction line)")
    parser.add_argument("--model", default=None, help="flap U-Net weights (default models/flap_unet.pt)")
    parser.add_argument("--ws-trials", type=int, default=40,
                        help="stops measured through a running console's websocket (default 40; 0: skip)")
    parser.add_argument("--ws-estops", type=int, default=10,
                        help="emergency stops while the tool moves, one per session (default 10)")
    parser.add_argument("--ws-watchers", type=int, default=100, help="watching clients loading that console (default 100)")
    parser.add_argument("--ws-heartbeat-timeout", type=float, default=0.25,
                        help="heartbeat timeout of that console (s, default 0.25)")
    parser.add_argument("--ws-url", default=None,
                        help="measure an already running console (its operator token in $ASSENT_OPERATOR_TOKEN) "
                             "instead of starting one")
    parser.add_argument("--ws-only", action="store_true", help="only the websocket measurement")
    add_json_argument(parser)


def _tip(sup) -> np.ndarray:
    return np.asarray(sup.robot.measured_cp(), dtype=float)[:3, 3].copy()


def _to_retraction(sup, surgeon) -> bool:
    """Tick until the retract step is executing (the surgeon acks the approach and presses once)."""
    for _ in range(int(60.0 / sup.control_period)):
        snap = sup.snapshot()
        if snap.finished:
            return False
        step = next((s for s in snap.steps if s["id"] == snap.current_step), None)
        if step is not None and step["id"] == "retract" and step["state"] == "executing":
            return True
        surgeon.act(sup)
        sup.tick()
    return False


def _stop_trials(sup, rng: np.random.Generator, n_max: int, tol: float, watch: int) -> list[dict]:
    """Press / hold / stop repeatedly in the executing retract step of ``sup``."""
    out = []
    hb_timeout = sup.config.heartbeat_timeout
    src = "bench"
    while len(out) < n_max:
        snap = sup.snapshot()
        if snap.finished or snap.current_step != "retract":
            break
        kind = KINDS[int(rng.integers(len(KINDS)))]
        sup.heartbeat(src)
        sup.pedal(True, src)
        for _ in range(int(rng.integers(2, 13))):
            sup.heartbeat(src)
            sup.tick()
        moved_before = sup.snapshot().moving
        if kind == "release":
            sup.pedal(False, src)
            t_stop = sup.now()
        elif kind == "connection_lost":
            sup.connection_lost(src)
            t_stop = sup.now()
        else:  # heartbeats stop now: the stop instant is when the last one is older than the timeout
            t_last = sup.now()
            sup.heartbeat(src)
            t_stop = t_last + hb_timeout
            while sup.now() + 1e-12 < t_stop:
                sup.tick()
        p_stop = _tip(sup)
        sup.tick()                                   # the first period after the stop instant
        p0 = _tip(sup)
        coast = float(np.linalg.norm(p0 - p_stop))
        drift = 0.0
        for _ in range(watch):
            sup.tick()
            drift = max(drift, float(np.linalg.norm(_tip(sup) - p0)))
        finished = sup.snapshot().finished
        if not moved_before and not finished:
            continue                                 # nothing was moving: not a stop trial
        out.append({"kind": kind, "t_stop": t_stop, "drift_m": drift, "coast_m": coast, "halted": drift < tol,
                    "moving_after": sup.snapshot().moving, "end_of_line": finished})
        if kind != "release":
            sup.pedal(False, src)                    # the surgeon lets go before the next trial
            sup.tick()
    return out


def _realtime_periods(scene: str, seed: int, seconds: float, model_path) -> dict:
    """Fixed-rate control thread (sleep until deadline, as the server's) with perception on a worker
    thread; a scripted surgeon acknowledges and holds the pedal, so physics, perception and the
    retraction all run during the measurement."""
    from core.tasks.scripted import ScriptedSurgeon
    from core.tasks.supervisor import Supervisor, SupervisorConfig

    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="perception")
    surgeon = ScriptedSurgeon(source="bench-realtime")
    starts, ticks, errors = [], [], []
    stop = threading.Event()

    def loop():
        # the control thread builds the Supervisor: it owns the physics world from the start
        sup = Supervisor.for_scene("retraction", scene, seed, gesture_config={"model_path": model_path},
                                   executor=pool, clock=time.monotonic, config=SupervisorConfig())
        try:
            period = sup.control_period
            deadline = time.monotonic()
            while not stop.is_set() and not sup.snapshot().finished:
                t0 = time.monotonic()
                starts.append(t0)
                surgeon.act(sup)
                sup.tick()
                ticks.append(time.monotonic() - t0)
                deadline += period
                delay = deadline - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -period:
                    deadline = time.monotonic()      # overran: do not try to catch up in a burst
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)
        finally:
            sup.close()

    th = threading.Thread(target=loop, name="control")
    th.start()
    th.join(seconds)
    stop.set()
    th.join()
    pool.shutdown(wait=True)
    if errors:
        raise errors[0]
    periods = np.diff(np.array(starts)) * 1e3
    ticks_ms = np.array(ticks) * 1e3
    return {"measured_period_ms_median": float(np.median(periods)), "measured_period_ms_p99": float(np.percentile(periods, 99)),
            "measured_period_ms_max": float(periods.max()), "tick_ms_median": float(np.median(ticks_ms)),
            "tick_ms_p99": float(np.percentile(ticks_ms, 99)), "ticks": int(len(ticks))}


def run(args) -> int:
    import torch
    from tqdm import tqdm

    from core.tasks.scripted import ScriptedSurgeon
    from core.tasks.supervisor import Supervisor, SupervisorConfig

    torch.set_num_threads(1)   # more threads oversubscribe a small shared machine (see bench latency)
    if args.trials < 1:
        raise SystemExit("assent bench stop: need --trials ≥ 1")
    if args.ws_only:
        from core.bench.stop_ws import run_ws

        ws = run_ws(args)
        details = ws.pop("_details")
        report("stop", ws, {"ws": details}, args.json)
        return 0
    rng = np.random.default_rng(args.seed)
    scenes = ("flap-left", "flap-right", "flap-bottom")
    trials: list[dict] = []
    sessions = []
    bar = tqdm(total=args.trials, desc="stop trials", unit="stop", dynamic_ncols=True, leave=False)
    i = 0
    period = None
    while len(trials) < args.trials and i < 200:
        scene, seed = scenes[i % 3], args.seed + i
        i += 1
        sup = Supervisor.for_scene("retraction", scene, seed, gesture_config={"model_path": args.model},
                                   config=SupervisorConfig(live_frame_period=None, heartbeat_timeout=args.heartbeat_timeout))
        period = sup.control_period
        try:
            if not _to_retraction(sup, ScriptedSurgeon(source="bench")):
                sessions.append({"scene": scene, "seed": seed, "reached_retraction": False,
                                 "outcome": sup.snapshot().outcome, "message": sup.snapshot().message})
                continue
            sup.pedal(False, "bench")
            sup.tick()
            got = _stop_trials(sup, rng, args.trials - len(trials), args.tolerance, args.watch)
        finally:
            sup.close()
        sessions.append({"scene": scene, "seed": seed, "reached_retraction": True, "trials": len(got)})
        trials.extend(got)
        bar.update(len(got))
    bar.close()
    halted = [t["halted"] for t in trials]
    drift = np.array([t["drift_m"] for t in trials]) if trials else np.array([np.nan])
    summary = {
        "halted_within_one_period_fraction": float(np.mean(halted)) if halted else float("nan"),
        "control_period_ms": float(period * 1e3) if period else float("nan"),
        "trials": len(trials),
        "residual_motion_um_max": float(np.nanmax(drift) * 1e6),
        "coast_in_first_period_um_max": float(max((t["coast_m"] for t in trials), default=float("nan")) * 1e6),
    }
    for kind in KINDS:
        rows = [t["halted"] for t in trials if t["kind"] == kind]
        summary[f"halted_fraction_{kind}"] = float(np.mean(rows)) if rows else float("nan")
    details = {"sessions": sessions, "tolerance_m": args.tolerance, "watch_periods": args.watch,
               "trials": trials[:50]}
    if args.realtime > 0:
        rt = _realtime_periods("flap-left", args.seed, args.realtime, args.model)
        summary.update({k: v for k, v in rt.items() if k != "ticks"})
        details["realtime"] = rt
    if args.ws_trials > 0:
        from core.bench.stop_ws import run_ws

        ws = run_ws(args)
        details["ws"] = ws.pop("_details")
        summary.update(ws)
    report("stop", summary, details, args.json)
    return 0

