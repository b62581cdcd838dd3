"""Suture-thread grasping as a supervised gesture — paper 002, §III-D/E, Alg. 2 (:class:`ThreadGraspGesture`).

```
   surgeon clicks near the cut tip                      AskInput("click") (refused clicks: ask again)
2-3 X_g, n_g, ᶜT_j, ʳT_e (eq. 10–19) from the frames     Perceive(detect): render, thread U-Net on both
                                                          images, trace from the click, 3D (SSP), grasp
                                                          pose through the *estimated* hand-eye, trials
                                                          (eq. 20's plan), deployment (eq. 21) → Propose
4-5 move to (ʳR_e, ʳP̄_e): l_res back (depth axis)     Run "approach" (acknowledge)
6-10 per trial: jaw open → position (depth, l_i)          Run "trial-k" (automatic): ACTION 1 close,
     ACTION 1 → 2 → 3                                     2 pull up, 3 transverse
10 SIMI (eq. 20) on a re-rendered left image              Perceive(simi) → Record("trial")
11-12 SIMI ≤ 0.8: grasped, break                          → "pull-up"
16 ACTION 4: open, back to (ʳR_e, ʳP̄_e)                  Run "return-k" (automatic) → next trial
19-20 move to (ʳR_e, ʳX_{p_i}) (eq. 21)                  Run "pull-up" (hold to run)
22 "Grasping Fail"                                        Outcome("failed", "all N trials failed")
```

A plan goes stale when the thread is displaced before the approach moves (issue 14): while the
approach awaits its acknowledgement, and again after it, the tip-to-grasp thread is segmented on a
fresh image and compared with the plan's (:class:`RecheckConfig`); beyond the tolerance the plan
is withdrawn and the surgeon is asked to click the tip again.

Perception sees only the rendered stereo pair and the camera model the rig gives it (with the
rig's stereo calibration error), and plans through the robot's estimated hand-eye; the simulator's
truth (is the thread held, E3 = the computed grasp point against the true one, paper 002 Table IV)
is recorded beside each trial for review and metrics only, never used to decide.

Choices (``docs/thread_grasp.md``): the trials are Alg. 2's set — depths in 5 mm increments
from the pre-grasp pose ``l_res`` back, lateral offsets l_i of 0, ±1, ±2 mm, each trial ACTIONS
1–4 and the SIMI test — with one change: the depth increments step along the camera's optical
axis (through the estimated hand-eye) instead of the tool's eY, and each trial descends along that
axis from above its lateral offset (``GraspConfig.depth_axis="optical"``; "tool" is the paper's).
The hand-eye error lies mostly along the optical axis and eY, the resting surface's normal, is
tilted from it by up to 12°: a sweep along eY leaves up to ~2.5 mm of a 12 mm error across the
jaws, on top of the lateral error, beyond the ±2 mm offsets (bench seed 5 000 032); and a descent
the tissue stops now ends displaced along the axis, not across the jaws. (The viewing ray through
X_g, along which the stereo depth error lies, is up to 16° off the optical axis and swept worse
than eY in the capture model of the docs.) The trials
are ordered *lateral-major* (at l_i = 0 every depth from the top, then l_i = +1 mm, …): the
calibration error is mostly in depth (the short stereo baseline) and small across the jaws, so a
sweep in depth at the nominal lateral position finds most threads in a few trials where Alg. 2's
literal nesting (five lateral trials at each wrong depth) needs up to five times as many. Each
lateral sweep still descends from the top, so no trial goes deeper than one that could have found
the thread above it. ``trial_order="depth-major"`` gives the literal order.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, is_dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from core.geometry.se3 import inv_T, make_T, rotation_angle, transform_points
from core.planning.thread_grasp import JAW_CLOSING, PULL_UP, TRANSVERSE, GraspConfig, GraspTrialPlan, grasped
from core.robots.psm import SHAFT_RADIUS
from core.tasks.gesture import (
    AskInput,
    ExecContext,
    Interrupted,
    Metrics,
    Outcome,
    Perceive,
    PerceiveContext,
    PlanWithdrawn,
    Propose,
    Record,
    Refuse,
    Run,
)
from core.tasks.retraction import CartesianMove
from core.tasks.steps import Step, StepKind
from core.tasks.view import Arrow, Figure, Frame, PlanView, Point, Polyline
from core.versions import model_version

#: paper 002 F_e (eY along the jaws, eZ the jaw's rotation axis, origin at the jaw pivot) → the
#: PSM's tip frame (z along the jaws, x the jaw's rotation axis, same origin): ᵉR_tip = [eZ, eX, eY]
R_E_TIP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])

#: the plan's settings: Alg. 2's trial set (5 mm depth increments, l_i = 0, ±1, ±2 mm) with
#: l_res = 17 mm and six depths (−12 … +13 mm about the computed point: the rig's depth error is
#: up to ±12 mm, a 9.5 mm jaw catches the thread over about 4.5 mm of depth), the depths along the
#: camera's optical axis (the direction of that error) instead of eY
DEFAULT_GRASP = GraspConfig(l_res=0.017, n_depths=6, lateral_offsets=(0.0, 0.001, -0.001, 0.002, -0.002),
                            depth_axis="optical")
TRIAL_ORDERS = ("lateral-major", "depth-major")


#: the jaws turned half a turn about their own axis (tip z): the same grasp, the two jaws swapped
R_FLIP = np.diag([-1.0, -1.0, 1.0])


def tip_pose(T_r_e: np.ndarray, flip: bool = False) -> np.ndarray:
    """The PSM tip-frame pose of an end-effector pose ʳT_e of paper 002 (same origin), turned half
    a turn about the jaws' axis when ``flip`` (the jaws are symmetric: the same grasp)."""
    T = np.array(T_r_e, dtype=float)
    T[:3, :3] = T[:3, :3] @ R_E_TIP @ (R_FLIP if flip else np.eye(3))
    return T


def choose_jaw_flip(kin: Any, T_r_e: np.ndarray) -> bool:
    """Whether to command the grasp pose turned half a turn about the jaws' axis: the one of the two
    equivalent poses within the joint limits whose tool roll (PSM joint 4) is nearer 0, so that the
    streamed motions stay clear of the roll's ±π wrap of the closed-form IK (near it successive
    setpoints alternate between +π and −π and the roll joint chases them round). No kinematics:
    no flip."""
    if kin is None or not hasattr(kin, "solve"):
        return False
    best, key_best = False, None
    for flip in (False, True):
        try:
            sol = kin.solve(tip_pose(T_r_e, flip))
        except ValueError:
            continue
        key = (not sol.within_limits, abs(float(sol.q[3])))
        if key_best is None or key < key_best:
            best, key_best = flip, key
    return best


# ----------------------------------------------------------------------------- settings

@dataclass(frozen=True, kw_only=True)
class ExecutionConfig:
    """Speeds (m/s, rad/s), jaw angles (rad), tolerances (m, rad) and times (s) of the motions.

    The free motions (approach, trials, returns) run at ``speed``; the deployment pull-up, which
    drags the thread over the tissue while the pedal is held, at ``pull_speed``. ``jaw_open``:
    the opening for a trial (30°: 4.9 mm between the tips, above the grasp rule's 15° re-arm).
    A motion is done when the tool is within ``position_tolerance`` / ``angle_tolerance`` of its
    target, or ``settle_timeout`` after the last setpoint (a descent stopped by the tissue goes
    on to close there). ``clamp_tolerance``: a command the joint limits move by more than this
    is out of reach. The pull-up stops ``min_camera_distance`` in front of the camera and inside
    the left image cropped by ``crop`` on each side. A trial's descent that ends more than
    ``blocked_tolerance`` short of its target was stopped by the tissue: the thread, which rests
    on it, is not deeper, so the deeper trials at that lateral offset are skipped.
    """

    speed: float = 0.09
    pull_speed: float = 0.02
    angular_speed: float = 2.0
    jaw_open: float = np.radians(30.0)
    jaw_tolerance: float = np.radians(2.0)
    jaw_timeout: float = 0.6
    position_tolerance: float = 0.0003
    angle_tolerance: float = 0.02
    settle_timeout: float = 0.3
    clamp_tolerance: float = 0.002
    min_camera_distance: float = 0.04
    crop: float = 0.05
    blocked_tolerance: float = 0.002

    def __post_init__(self) -> None:
        for name in ("speed", "pull_speed", "angular_speed", "jaw_open", "jaw_tolerance", "jaw_timeout",
                     "position_tolerance", "angle_tolerance", "settle_timeout", "clamp_tolerance",
                     "min_camera_distance", "blocked_tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if not 0 <= self.crop < 0.5:
            raise ValueError(f"crop must be in [0, 0.5), got {self.crop!r}")


@dataclass(frozen=True, kw_only=True)
class RecheckConfig:
    """When a thread-grasp plan is stale: the thread between the tip and the grasp point, segmented
    again on a fresh left image, lies more than ``shift`` (m, at the grasp point's depth; the median
    over its pixels a tool does not hide) from where the plan saw it. Guards the approach (the
    trials and the pull-up move the thread themselves); ``max_replans`` plans withdrawn in a row
    end the session."""

    shift: float = 0.0015
    max_replans: int = 3

    def __post_init__(self) -> None:
        if not self.shift > 0 or self.max_replans < 0:
            raise ValueError(f"shift must be positive and max_replans ≥ 0, got {self.shift!r}, {self.max_replans!r}")


# ----------------------------------------------------------------------------- perception adapter

class Perception(Protocol):
    """What the gesture needs from the thread perception (one adapter: :class:`ThreadPerception`)."""

    def detect(self, frame: Any, click_uv: Any, T_r_c: np.ndarray) -> Any: ...

    def simi_reference(self, frame: Any, detection: Any) -> Any: ...

    def simi_observe(self, reference: Any, frame: Any, tool: np.ndarray | None = None) -> Any: ...


@dataclass(frozen=True, kw_only=True)
class Refusal:
    """No plan from this frame and click: ``reason`` for the surgeon, ``stage`` that refused."""

    reason: str
    stage: str
    timings_ms: dict = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class SimiCheck:
    """Eq. 20 after a trial's TRANSVERSE: ``simi`` of the thread's tip-to-grasp pixels before and
    after; ``occluded``: share of those pixels a tool hid (left out); ``undetermined``: too few
    pixels left to judge (read as not grasped)."""

    simi: float
    occluded: float = 0.0
    undetermined: bool = False


class ThreadPerception:
    """The thread perception behind one adapter (paper 002 §III-A–E): ``detect`` (both images
    segmented by the thread U-Net, traced from the click, reconstructed, grasp pose and trials)
    and the SIMI inputs of eq. 20. Reads only the frame's images and camera model."""

    def __init__(self, segmenter: Any, grasp: GraspConfig = DEFAULT_GRASP, seed: int = 0) -> None:
        self.segmenter, self.grasp, self.seed = segmenter, grasp, int(seed)
        # SIMI segments small boxes around the tip-to-grasp pixels: the whole-image decision's group
        # filter (groups under ``min_component_px``, 400 px for the shipped network) would drop the
        # thread's 150–350 px there and read an unchanged thread as gone — a grasp. The boxes are
        # segmented with the same network and threshold, without that filter.
        self.box_segmenter = (replace(segmenter, min_component_px=0)
                              if is_dataclass(segmenter) and hasattr(segmenter, "min_component_px") else segmenter)

    def detect(self, frame: Any, click_uv: Any, T_r_c: np.ndarray) -> Any:
        """A detection (``left``/``thread``/``grasp``/``plan``/``pixels_tip_to_grasp``/``timings_ms``)
        or a :class:`Refusal` saying why not."""
        from core.perception.thread_pipeline import ThreadPipelineConfig, ThreadRefusal, detect_thread

        out = detect_thread(frame, click_uv, self.segmenter, ThreadPipelineConfig(grasp=self.grasp, seed=self.seed),
                            T_r_c=T_r_c)
        if isinstance(out, ThreadRefusal):
            return Refusal(reason=out.reason, stage=out.stage, timings_ms=dict(out.timings_ms))
        return out

    def simi_reference(self, frame: Any, detection: Any) -> Any:
        from core.perception.thread_pipeline import simi_reference

        return simi_reference(frame, detection.pixels_tip_to_grasp, self.box_segmenter)

    def simi_observe(self, reference: Any, frame: Any, tool: np.ndarray | None = None) -> SimiCheck:
        """Eq. 20 on ``frame`` against ``reference``; ``tool``: the instrument's predicted silhouette in
        the left image (:func:`tool_in_view`), near which a lost thread pixel counts as hidden."""
        from core.perception.thread_pipeline import simi_observe

        obs = simi_observe(reference, frame, self.box_segmenter, tool=tool)
        return SimiCheck(simi=float(obs.simi), occluded=float(obs.occluded), undetermined=bool(obs.undetermined))

    def displacement(self, reference: Any, frame: Any) -> float | None:
        """How far the tip-to-grasp thread moved since ``reference`` (px), None if a tool hides it."""
        from core.perception.thread_pipeline import thread_displacement

        return thread_displacement(reference, frame, self.box_segmenter)


# ----------------------------------------------------------------------------- the plan

@dataclass(frozen=True, kw_only=True)
class Trial:
    """One grasp trial of Alg. 2: depth increment ``n_inc`` (1 = the first below the pre-grasp
    pose), lateral offset ``lateral`` (m, along eX), and its end-effector poses (robot base
    frame): ``T_entry`` (above the trial point, where the descent along the depth axis starts),
    ``T_close`` (ACTION 1), ``T_pulled`` (ACTION 2), ``T_transverse`` (ACTION 3)."""

    index: int
    n_inc: int
    lateral: float
    depth: float                      #: along the depth axis from the computed grasp pose (m; < 0: above)
    T_entry: np.ndarray
    T_close: np.ndarray
    T_pulled: np.ndarray
    T_transverse: np.ndarray


def order_trials(plan: GraspTrialPlan, order: str, transverse_sign: int = -1) -> tuple[Trial, ...]:
    """Alg. 2's trials (from :func:`~core.planning.thread_grasp.plan_trials`, depth-major) in
    ``order``: "depth-major" (Alg. 2's nesting) or "lateral-major" (each l_i swept over the depths
    from the top, in the order of ``lateral_offsets``); ACTION 3 moves ``transverse_sign``·30 mm
    along eX (plan_trials: −1)."""
    if order not in TRIAL_ORDERS:
        raise ValueError(f"trial_order must be one of {TRIAL_ORDERS}, got {order!r}")
    cfg = plan.config
    trials = list(plan.trials)
    if order == "lateral-major":
        rank = {float(off): i for i, off in enumerate(cfg.lateral_offsets)}
        trials.sort(key=lambda t: (rank[float(t.lateral)], t.n_inc))
    if transverse_sign not in (-1, 1):
        raise ValueError(f"transverse_sign must be −1 or +1, got {transverse_sign!r}")
    r1 = np.asarray(plan.grasp.T_r_e, dtype=float)[:3, 0]
    out = []
    for k, t in enumerate(trials):
        wp = {w.action: np.array(w.T_r_e, dtype=float) for w in t.waypoints}
        T1, T2, T3 = wp[JAW_CLOSING], wp[PULL_UP], wp[TRANSVERSE]
        T3[:3, 3] = T2[:3, 3] + transverse_sign * cfg.transverse * r1
        out.append(Trial(index=k + 1, n_inc=int(t.n_inc), lateral=float(t.lateral),
                         depth=float(cfg.depth_step * t.n_inc - cfg.l_res), T_entry=np.array(t.T_entry, dtype=float),
                         T_close=T1, T_pulled=T2, T_transverse=T3))
    return tuple(out)


def tool_cover(p_cam: np.ndarray, rcm_cam: np.ndarray, camera: Any, pixels: np.ndarray, *,
               radius: float = SHAFT_RADIUS, reach: float = 0.08, step: float = 0.001) -> int:
    """How many of ``pixels`` (K×2, left image) the tool would hide with its jaws' middle at
    ``p_cam``: the tool as discs of its shaft's radius, projected, from the jaws' tips along the
    line to the remote centre of motion ``rcm_cam`` for ``reach`` (camera frame, m)."""
    p, rcm = np.asarray(p_cam, dtype=float), np.asarray(rcm_cam, dtype=float)
    d = rcm - p
    n = float(np.linalg.norm(d))
    if n < 1e-9:
        return 0
    q = p[None] + np.arange(-0.005, min(reach, n), step)[:, None] * (d / n)[None]
    q = q[q[:, 2] > 0.01]
    if len(q) == 0:
        return 0
    uv = camera.project(q)
    r_px = camera.fx * radius / q[:, 2]
    px = np.asarray(pixels, dtype=float).reshape(-1, 2)
    dist = np.linalg.norm(px[:, None, :] - uv[None, :, :], axis=2)
    return int((dist <= r_px[None, :]).any(axis=1).sum())


def tool_in_view(camera: Any, T_cam_base: np.ndarray, q: np.ndarray, jaw: float) -> np.ndarray:
    """Where the PSM's instrument is in the left image (H×W bool) at the measured joints ``q`` and jaw
    angle ``jaw`` (rad), through the registration ``T_cam_base`` the robot plans with (its hand-eye
    estimate) and ``camera`` (the model perception is given): the kinematic silhouette of
    :func:`core.planning.retraction_arms.tool_silhouette`. Eq. 20's check leaves the thread pixels
    near it out (:func:`core.perception.thread_pipeline.simi_observe`)."""
    from core.planning.retraction_arms import tool_silhouette

    return tool_silhouette(camera, np.asarray(T_cam_base, dtype=float), np.asarray(q, dtype=float), float(jaw))


def _measured_tool(robot: Any) -> tuple[np.ndarray, float, np.ndarray] | None:
    """(joints, jaw angle, estimated T_cam_base) as the robot measures them now; None for a robot
    without joint encoders or a registration (then eq. 20 judges without the tool's silhouette)."""
    try:
        q = np.asarray(robot.measured_js().position, dtype=float).reshape(-1)
        return q, _jaw(robot), np.asarray(robot.T_cam_base_estimate, dtype=float)
    except (AttributeError, TypeError, ValueError):
        return None


def transverse_side(tp: GraspTrialPlan, pixels: np.ndarray, camera: Any) -> int:
    """ACTION 3's side (−1: plan_trials' −eX; +1: +eX) that leaves more of the SIMI pixels ˡX_{1∼g}
    in view after the move (the first trial's pose; the RCM, the base frame's origin, through the
    hand-eye estimate): eq. 20 can only judge the pixels the tool does not hide. A tie keeps −1."""
    T_c_r = inv_T(tp.grasp.T_r_c)
    T = tp.grasp.T_r_e
    r1, r2 = T[:3, 0], T[:3, 1]
    rcm = transform_points(T_c_r, np.zeros((1, 3)))[0]
    p2 = next(w.T_r_e for w in tp.trials[0].waypoints if w.action == PULL_UP)[:3, 3]
    l_half = 0.5 * tp.config.l_jaw * r2
    cover = {s: tool_cover(transform_points(T_c_r, (p2 + s * tp.config.transverse * r1 + l_half)[None])[0], rcm,
                           camera, pixels) for s in (-1, 1)}
    return 1 if cover[1] < cover[-1] else -1


def deployment_targets(T_c_ex: np.ndarray, r_ex: float, rho: float, camera: Any, *, l_jaw: float,
                       min_depth: float, crop: float, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 21's two deployment points ᶜX_{p_i} = ᶜT_ex·[(−1)^i r cos ρ, 0, r sin ρ] (camera frame),
    with r the largest ≤ r_ex whose point stays ``min_depth`` in front of the camera and inside the
    left image cropped by ``crop`` (the tool keeps to the workspace the camera sees; r_ex itself,
    the length from X_g to X_end, would put a long thread's grasp point behind the endoscope).
    Returns (2×3 points, the two r used)."""
    T = np.asarray(T_c_ex, dtype=float)
    W, H = float(camera.width), float(camera.height)
    u0, v0, u1, v1 = crop * W, crop * H, (1 - crop) * W, (1 - crop) * H
    pts, rs = [], []
    for i in (1, 2):
        d = T[:3, :3] @ np.array([(-1) ** i * np.cos(rho), 0.0, np.sin(rho)])
        r_ok = 0.0
        for r in np.linspace(0.0, r_ex, n + 1)[1:]:
            p = T[:3, 3] + r * d
            if p[2] < min_depth + l_jaw:
                break
            u, v = camera.project(p[None])[0]
            if not (u0 <= u <= u1 and v0 <= v <= v1):
                break
            r_ok = float(r)
        pts.append(T[:3, 3] + r_ok * d)
        rs.append(r_ok)
    return np.array(pts), np.array(rs)


@dataclass(frozen=True, kw_only=True)
class ThreadGraspPlan:
    """A planned thread grasp (paper 002 eq. 10–21, Alg. 2): camera frame ᶜ· (m, the left camera as
    perception models it), robot base frame ʳ· (m, through the estimated hand-eye ʳT_c), left-image
    pixels. The digest binds the click and every number an acknowledgement approves."""

    click_uv: np.ndarray               #: the surgeon's click (px)
    thread_uv: np.ndarray              #: the traced left thread, from the tip (N×2 px)
    thread_cam: np.ndarray             #: the 3D thread, from the tip (M×3, m)
    tip_to_grasp_uv: np.ndarray        #: ˡX_{1∼g}: the SIMI reference pixels (K×2 px)
    X_g: np.ndarray                    #: grasp point ᶜX_g
    T_c_j: np.ndarray                  #: jaw frame at the grasp point (eq. 13–18)
    theta: float                       #: eq. 18's θ (rad)
    T_r_c: np.ndarray                  #: the hand-eye estimate the plan was made with
    T_r_e: np.ndarray                  #: eq. 19 grasp pose (robot base)
    T_r_pre: np.ndarray                #: Alg. 2 line 4: pre-grasp pose, l_res back along −eY
    trials: tuple[Trial, ...]
    T_c_ex: np.ndarray                 #: eq. 21 exit frame at X_end
    r_ex: float                        #: arc length X_g → X_end (m)
    rho: float                         #: eq. 21 pull-up angle (rad)
    deploy_cam: np.ndarray             #: 2×3 eq. 21 targets of the held point, ᶜ· (m)
    deploy_r: np.ndarray               #: the same in the robot base frame
    deploy_radius: np.ndarray          #: the r of each target (≤ r_ex, m)
    thread_length: float               #: 3D length (m)
    grasp: GraspConfig
    trial_order: str
    camera: dict                       #: the camera model perception used
    jaw_flip: bool = False             #: command the poses turned half a turn about the jaws' axis
    transverse_sign: int = -1          #: ACTION 3 along −eX (−1) or +eX (+1): see :func:`transverse_side`
    digest: str = ""

    def __post_init__(self) -> None:
        for name in ("click_uv", "thread_uv", "thread_cam", "tip_to_grasp_uv", "X_g", "T_c_j", "T_r_c", "T_r_e",
                     "T_r_pre", "T_c_ex", "deploy_cam", "deploy_r", "deploy_radius"):
            a = np.array(getattr(self, name), dtype=float, copy=True)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "trials", tuple(self.trials))
        object.__setattr__(self, "digest", self.compute_digest())

    def compute_digest(self) -> str:
        """sha256 (first 16 hex digits) of the click and every number of the plan (rounded to 1e-9)."""
        h = hashlib.sha256()
        for name in ("click_uv", "thread_uv", "thread_cam", "tip_to_grasp_uv", "X_g", "T_c_j", "T_r_c", "T_r_e",
                     "T_r_pre", "T_c_ex", "deploy_cam", "deploy_r", "deploy_radius"):
            h.update(name.encode())
            h.update(np.round(np.asarray(getattr(self, name), dtype=np.float64), 9).tobytes())
        h.update(np.round(np.array([self.theta, self.r_ex, self.rho, self.thread_length]), 9).tobytes())
        for t in self.trials:
            h.update(repr((t.index, t.n_inc, round(t.lateral, 9), round(t.depth, 9))).encode())
            for T in (t.T_entry, t.T_close, t.T_pulled, t.T_transverse):
                h.update(np.round(np.asarray(T, dtype=np.float64), 9).tobytes())
        h.update(repr(sorted((k, repr(v)) for k, v in vars(self.grasp).items())).encode())
        h.update(self.trial_order.encode() + (b"flip" if self.jaw_flip else b"-")
                 + bytes([self.transverse_sign + 1]))
        h.update(repr(sorted(self.camera.items())).encode())
        return h.hexdigest()[:16]

    # ------------------------------------------------------------------ geometry helpers
    @property
    def T_c_r(self) -> np.ndarray:
        """The robot base in the camera frame as the robot estimates it."""
        return inv_T(self.T_r_c)

    def jaw_centre_cam(self, T_r_e: np.ndarray) -> np.ndarray:
        """Where the jaws' middle (the grasp point of a pose) is, camera frame (m)."""
        T = np.asarray(T_r_e, dtype=float)
        p = T[:3, 3] + 0.5 * self.grasp.l_jaw * T[:3, 1]
        return transform_points(self.T_c_r, p[None])[0]

    def tip(self, T_r_e: np.ndarray) -> np.ndarray:
        """The tip pose the robot is commanded for an end-effector pose of the plan."""
        return tip_pose(T_r_e, self.jaw_flip)

    def depth_axis_tilt_deg(self) -> float:
        """The angle between the trials' depth axis (``grasp.depth_axis``) and the grasp pose's eY (°)."""
        first = {}
        for t in self.trials:
            first.setdefault(t.lateral, {})[t.n_inc] = t.T_close[:3, 3]
        for by_n in first.values():
            if len(by_n) >= 2:
                n0, n1 = sorted(by_n)[:2]
                d = by_n[n1] - by_n[n0]
                c = float(d @ self.T_r_e[:3, 1] / np.linalg.norm(d))
                return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
        return 0.0

    @property
    def simi_threshold(self) -> float:
        return float(self.grasp.simi_threshold)

    def to_dict(self) -> dict:
        """JSON-able plan: metres, radians and pixels; millimetres only under ``display``."""
        def lst(a, d=6):
            return np.round(np.asarray(a, dtype=float), d).tolist()

        d = self.display()
        return {
            "digest": self.digest, "click_px": lst(self.click_uv, 3), "thread_px": lst(self.thread_uv, 2),
            "thread_cam_m": lst(self.thread_cam), "tip_to_grasp_px": lst(self.tip_to_grasp_uv, 2),
            "X_g_cam_m": lst(self.X_g), "T_cam_jaw": lst(self.T_c_j), "theta_rad": round(float(self.theta), 6),
            "T_base_cam_estimate": lst(self.T_r_c), "T_base_e_grasp": lst(self.T_r_e),
            "T_base_e_pre": lst(self.T_r_pre),
            "trials": [{"index": t.index, "n_inc": t.n_inc, "lateral_m": round(t.lateral, 6),
                        "depth_m": round(t.depth, 6), "T_base_e_entry": lst(t.T_entry), "T_base_e_close": lst(t.T_close),
                        "T_base_e_pulled": lst(t.T_pulled), "T_base_e_transverse": lst(t.T_transverse)}
                       for t in self.trials],
            "trial_order": self.trial_order, "simi_threshold": self.simi_threshold, "jaw_flip": bool(self.jaw_flip),
            "transverse_sign": int(self.transverse_sign),
            "T_cam_exit": lst(self.T_c_ex), "r_ex_m": round(float(self.r_ex), 6), "rho_rad": round(float(self.rho), 6),
            "deploy_cam_m": lst(self.deploy_cam), "deploy_base_m": lst(self.deploy_r),
            "deploy_radius_m": lst(self.deploy_radius), "thread_length_m": round(float(self.thread_length), 6),
            "grasp_config": {k: (list(v) if isinstance(v, tuple) else float(v) if isinstance(v, float) else v)
                             for k, v in vars(self.grasp).items()},
            "camera": dict(self.camera),
            "display": {f["key"]: f["value"] for f in d},
        }

    def display(self) -> list[dict]:
        """The figures the surgeon sees (mm, degrees, counts)."""
        laterals = sorted({round(t.lateral * 1e3, 3) for t in self.trials})
        depths = sorted({round(t.depth * 1e3, 3) for t in self.trials})
        return [
            {"key": "thread_length_mm", "label": "thread length (3D)", "value": self.thread_length * 1e3, "unit": "mm"},
            {"key": "grasp_from_tip_mm", "label": "grasp point from the tip", "value": self.grasp.grasp_distance * 1e3,
             "unit": "mm"},
            {"key": "grasp_depth_mm", "label": "grasp point depth", "value": float(self.X_g[2]) * 1e3, "unit": "mm"},
            {"key": "l_res_mm", "label": "pre-grasp retraction l_res", "value": self.grasp.l_res * 1e3, "unit": "mm"},
            {"key": "depth_first_mm", "label": "first trial depth", "value": depths[0], "unit": "mm"},
            {"key": "depth_last_mm", "label": "last trial depth", "value": depths[-1], "unit": "mm"},
            {"key": "depth_step_mm", "label": "depth increment", "value": self.grasp.depth_step * 1e3, "unit": "mm"},
            {"key": "depth_axis_tilt_deg", "label": f"depth axis ({self.grasp.depth_axis}) from eY",
             "value": self.depth_axis_tilt_deg(), "unit": "°"},
            {"key": "lateral_max_mm", "label": "lateral offsets ±", "value": max(abs(v) for v in laterals),
             "unit": "mm"},
            {"key": "trials", "label": "grasp trials planned", "value": float(len(self.trials)), "unit": "",
             "digits": 0},
            {"key": "pull_up_mm", "label": "pull-up (ACTION 2)", "value": self.grasp.pull_up * 1e3, "unit": "mm"},
            {"key": "transverse_mm", "label": "transverse (ACTION 3)", "value": self.grasp.transverse * 1e3,
             "unit": "mm"},
            {"key": "r_ex_mm", "label": "r_ex (grasp → end)", "value": self.r_ex * 1e3, "unit": "mm"},
            {"key": "deploy_radius_mm", "label": "pull-up radius (in view)",
             "value": float(self.deploy_radius.max()) * 1e3, "unit": "mm"},
            {"key": "rho_deg", "label": "pull-up angle ρ", "value": float(np.degrees(self.rho)), "unit": "°"},
            {"key": "theta_deg", "label": "jaw roll θ (eq. 18)", "value": float(np.degrees(self.theta)), "unit": "°"},
        ]

    def view(self) -> PlanView:
        """The traced thread (2D), the 3D curve, the click, the tip, the grasp point and jaw frame,
        the pre-grasp point, the trial points (one line across the thread per depth, through its
        lateral offsets), the pull-up targets and the figures in mm."""
        pre = self.jaw_centre_cam(self.T_r_pre)
        prims: list = [
            Polyline(id="thread_2d", label="traced thread", uv=self.thread_uv, color=(255, 196, 0)),
            Polyline(id="thread_3d", label="3D thread", xyz_cam=self.thread_cam, color=(90, 170, 255)),
            Polyline(id="tip_to_grasp", label="SIMI pixels (tip → grasp)", uv=self.tip_to_grasp_uv, dashed=True,
                     color=(255, 255, 255)),
            Point(id="click", label="click", uv=self.click_uv, marker="cross", color=(90, 170, 255)),
            Point(id="tip", label="cut tip", uv=self.thread_uv[0], xyz_cam=self.thread_cam[0], color=(255, 196, 0),
                  marker="ring"),
            Point(id="grasp_point", label="grasp point", xyz_cam=self.X_g, color=(255, 80, 80), edit="grasp_px"),
            Frame(id="jaw_frame", label="jaw frame", T_cam=self.T_c_j, size_m=0.006),
            Point(id="pre_grasp", label="pre-grasp", xyz_cam=pre, color=(200, 200, 200), marker="ring"),
            Arrow(id="descent", label="descent", xyz_cam=[pre, self.X_g], color=(200, 200, 200)),
        ]
        by_depth: dict[int, list[Trial]] = {}
        for t in self.trials:
            by_depth.setdefault(t.n_inc, []).append(t)
        for n_inc, ts in sorted(by_depth.items()):
            ts = sorted(ts, key=lambda t: t.lateral)
            pts = [self.jaw_centre_cam(t.T_close) for t in ts]
            if len(pts) == 1:
                pts = [pts[0], pts[0]]
            prims.append(Polyline(id=f"trials_{n_inc}", label=f"trials at {ts[0].depth * 1e3:+.0f} mm",
                                  xyz_cam=pts, color=(150, 230, 150)))
        first = self.trials[0]
        prims.append(Point(id="trial_1", label="trial 1", xyz_cam=self.jaw_centre_cam(first.T_close),
                           color=(150, 230, 150), marker="diamond"))
        prims.append(Arrow(id="trial_1_motion", label="transverse (ACTION 3)",
                           xyz_cam=[self.jaw_centre_cam(first.T_pulled), self.jaw_centre_cam(first.T_transverse)],
                           color=(150, 230, 150)))
        for i, p in enumerate(self.deploy_cam, start=1):
            prims.append(Point(id=f"pull_up_{i}", label=f"pull-up target {i} (eq. 21)", xyz_cam=p,
                               color=(230, 120, 255), marker="diamond"))
        prims.append(Frame(id="exit_frame", label="exit frame", T_cam=self.T_c_ex, size_m=0.006))
        return PlanView(primitives=tuple(prims), figures=tuple(
            Figure(label=f["label"], value=f["value"], unit=f["unit"], digits=f.get("digits", 1))
            for f in self.display()))


def make_plan(detection: Any, click_uv: Any, camera: Any, *, grasp: GraspConfig, trial_order: str,
              execution: ExecutionConfig, kin: Any = None) -> ThreadGraspPlan:
    """The plan from a detection (its grasp pose and Alg. 2 trial plan through ʳT_c); ``kin``: the
    robot's kinematics, for :func:`choose_jaw_flip`."""
    tp: GraspTrialPlan = detection.plan
    g = tp.grasp
    deploy_cam, radius = deployment_targets(tp.T_c_ex, tp.r_ex, tp.rho, camera, l_jaw=grasp.l_jaw,
                                            min_depth=execution.min_camera_distance, crop=execution.crop)
    deploy_r = transform_points(g.T_r_c, deploy_cam)
    pixels = np.asarray(detection.pixels_tip_to_grasp, dtype=float).reshape(-1, 2)
    side = transverse_side(tp, pixels, camera)
    return ThreadGraspPlan(
        click_uv=np.asarray(click_uv, dtype=float), thread_uv=np.asarray(detection.left.pixels, dtype=float),
        thread_cam=np.asarray(detection.thread.points, dtype=float),
        tip_to_grasp_uv=np.asarray(detection.pixels_tip_to_grasp, dtype=float).reshape(-1, 2), X_g=g.X_g,
        T_c_j=g.T_c_j, theta=float(g.theta), T_r_c=g.T_r_c, T_r_e=g.T_r_e, T_r_pre=tp.T_r_pre,
        trials=order_trials(tp, trial_order, side), T_c_ex=tp.T_c_ex, r_ex=float(tp.r_ex), rho=float(tp.rho),
        deploy_cam=deploy_cam, deploy_r=deploy_r, deploy_radius=radius,
        thread_length=float(np.linalg.norm(np.diff(detection.thread.points, axis=0), axis=1).sum()),
        grasp=grasp, trial_order=trial_order, jaw_flip=choose_jaw_flip(kin, tp.T_r_pre), transverse_sign=side,
        camera=camera.to_dict() if hasattr(camera, "to_dict") else {})


# ----------------------------------------------------------------------------- steps

def steps(plan: ThreadGraspPlan) -> list[Step]:
    """approach (acknowledge), then per trial ``trial-k`` and ``return-k`` (automatic: covered by
    the approach's acknowledgement), then ``pull-up`` (hold to run)."""
    d = plan.digest
    out = [Step(id="approach", name="approach", kind=StepKind.ACKNOWLEDGE, digest=d,
                description=f"move to the pre-grasp pose {plan.grasp.l_res * 1e3:.0f} mm above the grasp point, "
                            "jaw axis along the thread, jaws opening (Alg. 2 lines 4–5)")]
    for t in plan.trials:
        out.append(Step(id=f"trial-{t.index}", name=f"trial {t.index}", kind=StepKind.AUTOMATIC, digest=d,
                        description=f"depth {t.depth * 1e3:+.0f} mm, lateral {t.lateral * 1e3:+.0f} mm: open, descend, "
                                    "close (ACTION 1), pull up (2), transverse (3); then SIMI (eq. 20)"))
        out.append(Step(id=f"return-{t.index}", name=f"return {t.index}", kind=StepKind.AUTOMATIC, digest=d,
                        description="not grasped: open the jaws, back to the pre-grasp pose (ACTION 4)"))
    out.append(Step(id="pull-up", name="pull-up", kind=StepKind.HOLD_TO_RUN, digest=d,
                    description="pull the grasped thread up to the deployment point of eq. 21 while the pedal is "
                                "held (Alg. 2 line 20)"))
    return out


# ----------------------------------------------------------------------------- executors

def _clamp(result: Any, requested: np.ndarray) -> float:
    """How far (m) the robot moved a Cartesian command because of its joint limits (0: not at all)."""
    sent = np.asarray(getattr(result, "sent", result), dtype=float)
    if sent.shape != (4, 4):
        return 0.0
    if hasattr(result, "joint_clamped") and not bool(np.any(result.joint_clamped)):
        return 0.0
    return float(np.linalg.norm(sent[:3, 3] - requested[:3, 3]))


def _setpoint(robot: Any) -> np.ndarray:
    return np.asarray(robot.setpoint_cp() if hasattr(robot, "setpoint_cp") else robot.measured_cp(), dtype=float)


def _jaw(robot: Any) -> float:
    return float(np.asarray(robot.jaw.measured_jp()).reshape(-1)[0])


class Motions:
    """Runs a sequence of phases on the main robot, one control period at a time:
    ``("jaw", angle)`` (wait for the jaws), ``("move", T_tip)`` (a straight line at the configured
    speed, then settle), ``("jaw_and_move", angle, T_tip)`` (both at once). A move that has not
    settled ``settle_timeout`` after its last setpoint goes on (a descent the tissue stops closes
    there) unless ``strict``: then more than 10 tolerances off fails the step.

    The jaw and settle timeouts count control periods (``ctx.dt`` per tick), the time the robot's
    motion runs on, not ``ctx.t``: the console's supervisor reads the wall clock, and on a loaded
    CPU a tick comes late while the simulator still steps one control period per tick — timed by
    the wall, the jaws "closed" before they reached the thread and the move "settled" short of its
    target (every trial of a live session missed a thread the same plan grasped offline).

    ``reached``: per move phase, the distance (m) left to its target when it ended;
    ``unreachable``: the joint limits moved a setpoint by more than ``clamp_tolerance`` (the
    motions stop there; the step is done, with that reason).
    """

    def __init__(self, phases: list[tuple], cfg: ExecutionConfig, what: str, strict: bool = False) -> None:
        self.phases, self.cfg, self.what, self.strict = list(phases), cfg, what, strict
        self.i = -1
        self.moving = False
        self.reached: list[float] = []
        self.unreachable = ""
        self._move: CartesianMove | None = None
        self._goal: np.ndarray | None = None
        self._jaw_goal: float | None = None
        self._clock = 0.0                   # control periods run (s), see the class docstring
        self._t0 = 0.0
        self._t_last: float | None = None

    def start(self, ctx: ExecContext) -> None:
        self._next(ctx)

    def _next(self, ctx: ExecContext) -> None:
        self.i += 1
        self._move, self._goal, self._jaw_goal, self._t_last = None, None, None, None
        self._t0 = self._clock
        if self.i >= len(self.phases):
            return
        ph = self.phases[self.i]
        if ph[0] in ("jaw", "jaw_and_move"):
            self._jaw_goal = float(ph[1])
            ctx.robot.jaw.move_jp(self._jaw_goal)
        if ph[0] in ("move", "jaw_and_move"):
            self._goal = np.asarray(ph[1] if ph[0] == "move" else ph[2], dtype=float)
            self._move = CartesianMove(_setpoint(ctx.robot), self._goal, self.cfg.speed, self.cfg.angular_speed)

    def _jaw_done(self, ctx: ExecContext) -> bool:
        if self._jaw_goal is None:
            return True
        return (abs(_jaw(ctx.robot) - self._jaw_goal) <= self.cfg.jaw_tolerance
                or self._clock - self._t0 >= self.cfg.jaw_timeout)

    def tick(self, ctx: ExecContext) -> tuple[str, str]:
        self._clock += ctx.dt
        while self.i < len(self.phases):
            if self._move is None:                                  # a jaw phase
                self.moving = False
                if not self._jaw_done(ctx):
                    return "running", ""
                self._next(ctx)
                continue
            if self._move.elapsed < self._move.duration:
                T_set, _ = self._move.setpoint(ctx.dt)
                clamped = _clamp(ctx.robot.servo_cp(T_set), T_set)
                self.moving = True
                if clamped > self.cfg.clamp_tolerance:
                    self.halt(ctx)
                    self.unreachable = (f"{self.what}: the robot cannot reach the pose (joint limits move it by "
                                        f"{clamped * 1e3:.1f} mm)")
                    return "done", self.unreachable
                return "running", ""
            self.moving = False
            if self._t_last is None:
                self._t_last = self._clock
            T = np.asarray(ctx.robot.measured_cp(), dtype=float)
            err_p = float(np.linalg.norm(T[:3, 3] - self._goal[:3, 3]))
            err_a = rotation_angle(T[:3, :3], self._goal[:3, :3])
            settled = err_p <= self.cfg.position_tolerance and err_a <= self.cfg.angle_tolerance
            timed_out = self._clock - self._t_last >= self.cfg.settle_timeout
            if not (settled or timed_out) or not self._jaw_done(ctx):
                return "running", ""
            if not settled and self.strict and err_p > 10 * self.cfg.position_tolerance:
                self.halt(ctx)
                return "failed", (f"{self.what}: the tool did not settle at its target ({err_p * 1e3:.1f} mm, "
                                  f"{np.degrees(err_a):.1f}° off)")
            self.reached.append(err_p)
            self._next(ctx)
        return "done", f"{self.what}: done"

    def halt(self, ctx: ExecContext) -> None:
        self.moving = False
        ctx.robot.hold()


def approach_executor(plan: ThreadGraspPlan, cfg: ExecutionConfig) -> Motions:
    """Alg. 2 line 5: to (ʳR_e, ʳP̄_e), opening the jaws on the way (line 9's opening for trial 1)."""
    return Motions([("jaw_and_move", cfg.jaw_open, plan.tip(plan.T_r_pre))], cfg, "approach", strict=True)


def trial_executor(plan: ThreadGraspPlan, trial: Trial, cfg: ExecutionConfig) -> Motions:
    """Alg. 2 lines 9–10: jaws open (on the way to the trial's entry point above its position) →
    descend along the depth axis to the trial's position → ACTION 1 (close) → 2 (pull up) →
    3 (transverse). ``reached[DESCENT]`` is how far the descent ended from its target."""
    return Motions([("jaw_and_move", cfg.jaw_open, plan.tip(trial.T_entry)), ("move", plan.tip(trial.T_close)),
                    ("jaw", 0.0), ("move", plan.tip(trial.T_pulled)), ("move", plan.tip(trial.T_transverse))], cfg,
                   f"trial {trial.index}")


#: the index in a trial executor's ``reached`` of its descent (after the entry move)
DESCENT = 1


def descent_residual(motions: Motions) -> float | None:
    """How far (m) a trial's descent ended from its target (None: it did not get that far)."""
    return motions.reached[DESCENT] if len(motions.reached) > DESCENT else None


def return_executor(plan: ThreadGraspPlan, trial: Trial, cfg: ExecutionConfig) -> Motions:
    """ACTION 4: back to (ʳR_e, ʳP̄_e), the jaws opening on the way (the next trial's line 9)."""
    return Motions([("jaw_and_move", cfg.jaw_open, plan.tip(plan.T_r_pre))], cfg, f"return {trial.index}")


class PullUpExecutor:
    """Alg. 2 line 20, eq. 21: the held point (the jaws' middle) along a straight line to the
    deployment target nearer the tool, orientation ʳR_e kept, only while ``ctx.may_move``."""

    def __init__(self, plan: ThreadGraspPlan, cfg: ExecutionConfig) -> None:
        self.plan, self.cfg = plan, cfg
        self.s = 0.0
        self.length = 0.0
        self.moving = False
        self.halts = 0
        self.target_index: int | None = None
        self.stopped_short = ""
        self._a = self._b = None
        self._R: np.ndarray | None = None
        self._reach = np.array([0.0, 0.0, 0.5 * plan.grasp.l_jaw])   # tip frame: jaws' middle along +z

    def start(self, ctx: ExecContext) -> None:
        T = _setpoint(ctx.robot)
        self._R = T[:3, :3].copy()
        self._a = T[:3, 3] + self._R @ self._reach
        d = np.linalg.norm(self.plan.deploy_r - self._a, axis=1)          # eq. 21: the nearer target
        self.target_index = int(np.argmin(d))
        self._b = np.asarray(self.plan.deploy_r[self.target_index], dtype=float)
        self.length = float(np.linalg.norm(self._b - self._a))
        self.s = 0.0

    def _T(self, s: float) -> np.ndarray:
        p = self._a + (self._b - self._a) * (s / self.length if self.length > 0 else 1.0)
        return make_T(self._R, p - self._R @ self._reach)

    def tick(self, ctx: ExecContext) -> tuple[str, str]:
        if self.s >= self.length - 1e-9:
            if self.moving:
                self.halt(ctx)
            return "done", f"at the deployment point {self.target_index + 1} of eq. 21"
        if not ctx.may_move:
            if self.moving:
                self.halt(ctx)
            return "running", ""
        s = min(self.s + self.cfg.pull_speed * ctx.dt, self.length)
        T = self._T(s)
        if _clamp(ctx.robot.servo_cp(T), T) > self.cfg.clamp_tolerance:
            self.halt(ctx)
            self.stopped_short = (f"stopped {(self.length - self.s) * 1e3:.0f} mm short of the deployment point: "
                                  "the robot's joint limits")
            self.s = self.length
            return "done", self.stopped_short
        self.s = s
        self.moving = True
        return "running", ""

    def halt(self, ctx: ExecContext) -> None:
        """Stop now; resume later from where the tool actually is on the line."""
        ctx.robot.hold()
        self.moving = False
        self.halts += 1
        if self._a is None or self.length <= 0:
            return
        T = np.asarray(ctx.robot.measured_cp(), dtype=float)
        p = T[:3, 3] + T[:3, :3] @ self._reach
        along = float((p - self._a) @ (self._b - self._a) / self.length)
        self.s = float(np.clip(along, 0.0, self.s))


# ----------------------------------------------------------------------------- truth (review only)

def _truth(rig: Any, X_g_cam: np.ndarray | None = None, distance: float = 0.025,
           e3_mm: float | None = None) -> dict:
    """The simulator's ground truth for review and metrics (never used to decide): whether the
    jaws hold the thread (the grasp constraint) and E3 (mm, paper 002 Table IV: the computed grasp
    point against the true one of the thread *at rest* — computed when the plan is made, given as
    ``e3_mm`` later). Empty on a rig that does not know it (a real robot)."""
    out: dict = {}
    g = getattr(rig, "grasp", None)
    if g is not None and hasattr(g, "holding"):
        out["held"] = bool(g.holding)
    e3 = getattr(rig, "grasp_point_error", None)
    if e3_mm is not None:
        out["e3_mm"] = float(e3_mm)
    elif X_g_cam is not None and callable(e3):
        try:
            out["e3_mm"] = float(e3(np.asarray(X_g_cam, dtype=float), distance)) * 1e3
        except ValueError:
            pass
    if out:
        out["ground_truth"] = True
    return out


# ----------------------------------------------------------------------------- the gesture

@dataclass(frozen=True, kw_only=True)
class Detected:
    """What the detection job gives back: the plan (or the refusal), the frame it saw, the SIMI
    reference taken on that frame, and the wall times (ms)."""

    plan: ThreadGraspPlan | None
    refusal: Refusal | None
    frame: Any
    detection: Any
    reference: Any
    timings_ms: dict

    @property
    def digest(self) -> str:
        """The plan's digest (a surgeon's edit comes back as a Detected: the supervisor reads this)."""
        return "" if self.plan is None else self.plan.digest


#: the grasp point's distance from the cut tip a surgeon may choose by editing the plan (m; paper
#: 002 grasps 20–30 mm from the tip; closer than 10 mm the jaws reach the tip, beyond 40 mm the
#: trials leave the part of the thread the camera was shown)
GRASP_DISTANCE_RANGE = (0.010, 0.040)


class ThreadGraspGesture:
    """Paper 002's suture-thread grasping on the dVRK PSM (``psm1``), as a program the supervisor drives.

    ``model_path``: the thread U-Net (default ``models/thread_unet_fast.pt`` where it is shipped, else
    ``models/thread_unet.pt``); ``perception``: a
    :class:`Perception` in its place (tests); ``grasp``: the plan's
    :class:`~core.planning.thread_grasp.GraspConfig` (default :data:`DEFAULT_GRASP`);
    ``trial_order``: :data:`TRIAL_ORDERS`; ``execution``: :class:`ExecutionConfig`.
    """

    name = "thread-grasp"
    main_robot = "psm1"

    def __init__(self, *, model_path: str | Path | None = None, perception: Perception | None = None,
                 grasp: GraspConfig = DEFAULT_GRASP, trial_order: str = "lateral-major",
                 execution: ExecutionConfig = ExecutionConfig(), recheck: RecheckConfig = RecheckConfig(),
                 seed: int = 0) -> None:
        if trial_order not in TRIAL_ORDERS:
            raise ValueError(f"trial_order must be one of {TRIAL_ORDERS}, got {trial_order!r}")
        self.grasp, self.trial_order, self.execution, self.recheck = grasp, trial_order, execution, recheck
        self.model_path: Path | None = None
        if perception is None:
            from core.perception.thread_seg import DEFAULT_MODEL, FAST_MODEL, load_fast_segmenter, load_thread_segmenter

            if model_path is None:                             # the fast path's segmenter (network, threads)
                self.model_path = FAST_MODEL if FAST_MODEL.exists() else DEFAULT_MODEL
                segmenter = load_fast_segmenter()
            else:
                self.model_path = Path(model_path)
                segmenter = load_thread_segmenter(self.model_path)
            perception = ThreadPerception(segmenter, grasp, seed)
        self.perception = perception

    def versions(self) -> dict:
        """The thread U-Net's weights: path relative to the repository, sha256."""
        return {} if self.model_path is None else {"thread_unet": model_version(self.model_path)}

    # jobs for the perception worker
    def _detect_job(self, click: tuple[float, float], T_r_c: np.ndarray, kin: Any = None):
        def job(ctx: PerceiveContext) -> Detected:
            t0 = time.perf_counter()
            frame = ctx.render()
            t1 = time.perf_counter()
            det = self.perception.detect(frame, click, T_r_c)
            t2 = time.perf_counter()
            timings = {"render": (t1 - t0) * 1e3, **dict(getattr(det, "timings_ms", {}) or {}),
                       "detect_plan": (t2 - t1) * 1e3}
            if isinstance(det, Refusal):
                return Detected(plan=None, refusal=det, frame=frame, detection=None, reference=None, timings_ms=timings)
            try:
                plan = make_plan(det, click, frame.camera, grasp=self.grasp, trial_order=self.trial_order,
                                 execution=self.execution, kin=kin)
            except ValueError as e:
                return Detected(plan=None, refusal=Refusal(reason=f"no grasp plan: {e}", stage="plan"), frame=frame,
                                detection=det, reference=None, timings_ms=timings)
            t3 = time.perf_counter()
            reference = self.perception.simi_reference(frame, det)
            timings.update(plan=(t3 - t2) * 1e3, simi_reference=(time.perf_counter() - t3) * 1e3)
            return Detected(plan=plan, refusal=None, frame=frame, detection=det, reference=reference,
                            timings_ms=timings)
        return job

    def _simi_job(self, reference: Any, tool: tuple[np.ndarray, float, np.ndarray] | None = None):
        """Eq. 20 on a fresh render; ``tool``: the robot's (joints, jaw, estimated T_cam_base) after
        ACTION 3 — the instrument's silhouette is drawn from them on the frame's camera model."""
        def job(ctx: PerceiveContext) -> tuple[SimiCheck, float, Any]:
            t0 = time.perf_counter()
            frame = ctx.render()
            if tool is None:
                check = self.perception.simi_observe(reference, frame)
            else:
                q, jaw, T_cam_base = tool
                check = self.perception.simi_observe(reference, frame,
                                                     tool=tool_in_view(frame.camera, T_cam_base, q, jaw))
            return check, (time.perf_counter() - t0) * 1e3, frame
        return job

    def _recheck_job(self, plan: "ThreadGraspPlan", reference: Any):
        """The plan's recheck: the thread moved beyond :class:`RecheckConfig` ``shift`` since the plan."""
        def job(ctx: PerceiveContext) -> str | None:
            frame = ctx.render()
            d_px = self.perception.displacement(reference, frame)
            if d_px is None:
                return None                                    # hidden by a tool: no evidence of a move
            d = d_px * float(plan.X_g[2]) / float(frame.camera.fx)
            if d > self.recheck.shift:
                return (f"the thread moved {d * 1e3:.1f} mm since the plan (tolerance "
                        f"{self.recheck.shift * 1e3:.1f} mm)")
            return None
        return job

    def _edit(self, plan: "ThreadGraspPlan", click: tuple[float, float], T_r_c: np.ndarray, kin: Any):
        """The surgeon's edit: the grasp point moved along the thread, ``{"grasp_distance_mm": d}`` from
        the cut tip, or dragged on the image, ``{"grasp_px": [u, v]}`` (the thread point nearest to it,
        within 15 px; its arc length from the tip on the plan's 3D thread) — within
        :data:`GRASP_DISTANCE_RANGE`; detected and planned again from the same click on a fresh
        image, with every rule of the gesture's own plan."""
        def edit(value):
            if not isinstance(value, dict) or len(value) != 1 or set(value) - {"grasp_distance_mm", "grasp_px"}:
                raise ValueError("a thread-grasp plan edit is {'grasp_distance_mm': d} or {'grasp_px': [u, v]}, "
                                 f"got {value!r}")
            if "grasp_px" in value:
                d = _arc_length_at(plan, value["grasp_px"])
            else:
                d = float(value["grasp_distance_mm"]) * 1e-3
            lo, hi = GRASP_DISTANCE_RANGE
            if not lo <= d <= hi:
                raise ValueError(f"the grasp point must be {lo * 1e3:.0f}–{hi * 1e3:.0f} mm from the cut tip, "
                                 f"got {d * 1e3:.1f} mm")
            gesture = _Edited(self, replace(self.grasp, grasp_distance=d))
            job = gesture._detect_job(click, T_r_c, kin)

            def checked(ctx: PerceiveContext) -> Detected:
                res = job(ctx)
                if res.plan is None:
                    raise ValueError(f"no plan with the grasp point {d * 1e3:.0f} mm from the tip: {res.refusal.reason}")
                return res
            return checked
        return edit

    def _ask(self, again: str | None = None):
        prompt = "click the thread's cut tip on the left image"
        return AskInput("click", prompt if again is None else f"{again}: {prompt}")

    def program(self, rig):
        """Alg. 2: click → detect and plan → approach → trials (SIMI after each; return on a miss)
        → pull-up; a clear outcome when every trial fails."""
        robot = rig.robots[self.main_robot]
        T_r_c = inv_T(np.asarray(robot.T_cam_base_estimate, dtype=float))
        replans, again, edited = 0, None, None
        while True:                                            # a withdrawn plan: the surgeon clicks again
            # the click, refused and asked again until a plan comes from it (or the surgeon's edit of it)
            while edited is None:
                inp = yield self._ask(again)
                click = (float(inp.value[0]), float(inp.value[1]))
                t_click = float(getattr(rig, "time", inp.t))
                res: Detected = yield Perceive(self._detect_job(click, T_r_c, getattr(robot, "kin", None)),
                                               "perceiving: rendering, thread U-Net on both images, tracing "
                                               "from the click, 3D thread, grasp pose, trials")
                if res.plan is not None:
                    break
                yield Record("detection", {"found": False, "click_px": list(click), "stage": res.refusal.stage,
                                           "reason": res.refusal.reason, "timings_ms": res.timings_ms},
                             {"left": res.frame.left})
                yield Refuse(res.refusal.reason)
            if edited is not None:
                res, edited = edited, None
            plan = res.plan
            truth0 = _truth(rig, plan.X_g, plan.grasp.grasp_distance)
            yield Record("detection", {"found": True, "click_px": list(click), "timings_ms": res.timings_ms,
                                       "thread_length_m": plan.thread_length, "trials": len(plan.trials),
                                       "untraced": getattr(res.detection, "untraced", ""),
                                       "truth": truth0},
                         {"left": res.frame.left,
                          "thread_mask": np.asarray(res.detection.mask_left, np.uint8) * 255})
            if getattr(res.detection, "untraced", ""):            # said, never silent
                yield Record("message", {"message": f"the thread is not traced whole ({res.detection.untraced}); "
                                                    "the plan uses the stretch from the tip to the grasp point, the "
                                                    "thread length shown is the traced part's"})
            proposed = steps(plan)
            guard = hasattr(self.perception, "displacement")
            yield Propose(plan, proposed, data={"timings_ms": res.timings_ms},
                          recheck=self._recheck_job(plan, res.reference) if guard else None,
                          recheck_steps=("approach",) if guard else (),
                          edit=self._edit(plan, click, T_r_c, getattr(robot, "kin", None)))
            m: dict = {"grasped": False, "trials": 0, "detect_plan_ms": res.timings_ms.get("detect_plan"),
                       "e3_mm": truth0.get("e3_mm"), "simi_values": []}
            try:
                outcome = yield from self._execute(rig, plan, res, m, t_click)
            except PlanWithdrawn as stale:
                if stale.replacement is not None:              # the surgeon's edit, proposed in its place
                    edited = stale.replacement
                    continue
                replans += 1
                if replans > self.recheck.max_replans:
                    return Outcome("failed", f"the thread keeps moving: {replans} plans withdrawn in a row "
                                             f"(last: {stale.reason})")
                again = stale.reason
                continue
            except Interrupted as stop:
                outcome = Outcome(stop.outcome, stop.reason)
            break
        m["simi_values"] = [float(v) for v in m["simi_values"]]
        yield Metrics(dict(m), figures=self.figures(m))
        return outcome

    def _execute(self, rig, plan: ThreadGraspPlan, res: Detected, m: dict, t_click: float):
        """Alg. 2 lines 5–23 (the metrics go into ``m``); returns the Outcome."""
        ex = self.execution
        r = yield Run("approach", approach_executor(plan, ex))
        if not r.done:
            return Outcome("failed", f"step 'approach' failed: {r.reason}")
        blocked: dict[float, int] = {}                         # lateral → the depth the tissue stopped
        for trial in plan.trials:
            if trial.lateral in blocked and trial.n_inc > blocked[trial.lateral]:
                continue                                       # below the tissue surface: cannot hold the thread
            motions = trial_executor(plan, trial, ex)
            r = yield Run(f"trial-{trial.index}", motions)
            if not r.done:
                return Outcome("failed", f"step 'trial {trial.index}' failed: {r.reason}")
            m["trials"] += 1
            short = descent_residual(motions)
            stopped = short is not None and short > ex.blocked_tolerance
            data = {"index": trial.index, "n_inc": trial.n_inc, "depth_mm": trial.depth * 1e3,
                    "lateral_mm": trial.lateral * 1e3, "simi_threshold": plan.simi_threshold,
                    "residual_mm": [round(e * 1e3, 3) for e in motions.reached],
                    "blocked": bool(stopped)}
            if motions.unreachable:                            # no grasp was tried: nothing to check
                yield Record("trial", {**data, "grasped": False, "skipped": motions.unreachable,
                                       "truth": _truth(rig, e3_mm=m["e3_mm"])})
            else:
                robot = rig.robots[self.main_robot]
                check, ms, frame = yield Perceive(self._simi_job(res.reference, _measured_tool(robot)),
                                                  f"trial {trial.index}: SIMI (eq. 20) on a fresh left image")
                ok = grasped(check.simi, plan.simi_threshold) and not check.undetermined
                m["simi_values"].append(check.simi)
                truth = _truth(rig, e3_mm=m["e3_mm"])
                yield Record("trial", {**data, "simi": check.simi, "occluded": check.occluded,
                                       "undetermined": check.undetermined, "grasped": ok, "simi_ms": ms,
                                       "truth": truth}, {"left": frame.left})
                if ok:
                    m.update(grasped=True, simi_grasped=check.simi, grasp_trial=trial.index,
                             grasp_time_s=float(getattr(rig, "time", 0.0)) - t_click,
                             held_at_confirmation=truth.get("held"))
                    break
            if stopped:
                blocked[trial.lateral] = trial.n_inc
                yield Record("message", {"message": f"trial {trial.index}: the tissue stopped the descent "
                                                    f"{short * 1e3:.1f} mm short; the deeper trials at "
                                                    f"{trial.lateral * 1e3:+.0f} mm are skipped"})
            r = yield Run(f"return-{trial.index}", return_executor(plan, trial, ex))
            if not r.done:
                return Outcome("failed", f"step 'return {trial.index}' failed: {r.reason}")
        if not m["grasped"]:                                   # Alg. 2 line 22: "Grasping Fail"
            skipped = len(plan.trials) - m["trials"]
            below = f"; {skipped} below the tissue surface were skipped" if skipped else ""
            return Outcome("failed", f"all {len(plan.trials)} trials failed: the thread was not grasped (SIMI above "
                                     f"{plan.simi_threshold:.2f} after each of the {m['trials']} tried{below})")
        pull = PullUpExecutor(plan, ex)
        r = yield Run("pull-up", pull)
        m.update(pull_up_target=pull.target_index + 1 if pull.target_index is not None else None,
                 pull_up_halts=pull.halts)
        if not r.done:
            return Outcome("failed", f"step 'pull-up' failed: {r.reason}")
        m["held_at_end"] = _truth(rig, e3_mm=m["e3_mm"]).get("held")
        message = f"thread grasped at trial {m['grasp_trial']} and pulled up"
        return Outcome("done", message + (f" ({pull.stopped_short})" if pull.stopped_short else ""))

    @staticmethod
    def figures(m: dict) -> tuple[Figure, ...]:
        out = [Figure(label="trials", value=float(m.get("trials", 0)), unit="", digits=0)]
        if m.get("grasp_time_s") is not None:
            out.append(Figure(label="grasp time (click → confirmed)", value=m["grasp_time_s"], unit="s"))
        if m.get("simi_grasped") is not None:
            out.append(Figure(label="SIMI at the grasp", value=m["simi_grasped"], unit="", digits=2))
        if m.get("e3_mm") is not None:
            out.append(Figure(label="E3 (ground truth)", value=m["e3_mm"], unit="mm"))
        return tuple(out)


__all__ = ["ThreadGraspGesture", "ThreadGraspPlan", "ThreadPerception", "Perception", "Refusal", "SimiCheck", "Trial",
           "ExecutionConfig", "RecheckConfig", "DEFAULT_GRASP", "TRIAL_ORDERS", "order_trials", "deployment_targets", "make_plan",
           "tool_in_view",
           "steps", "Motions", "PullUpExecutor", "approach_executor", "trial_executor", "return_executor", "tip_pose",
           "choose_jaw_flip", "R_FLIP",
           "R_E_TIP"]


def _arc_length_at(plan: "ThreadGraspPlan", uv: Any, max_px: float = 15.0) -> float:
    """Arc length (m) from the cut tip along the plan's 3D thread to the point whose image is nearest
    to ``uv``; ValueError when ``uv`` is not within ``max_px`` of the traced thread."""
    uv = np.asarray(uv, dtype=float).reshape(-1)
    if uv.shape != (2,) or not np.all(np.isfinite(uv)):
        raise ValueError(f"grasp_px must be two finite pixel coordinates, got {uv.tolist()!r}")
    P = np.asarray(plan.thread_cam, dtype=float)
    cam = plan.camera
    fx, fy, cx, cy = (float(cam[k]) for k in ("fx", "fy", "cx", "cy"))
    px = np.stack([fx * P[:, 0] / P[:, 2] + cx, fy * P[:, 1] / P[:, 2] + cy], axis=1)
    i = int(np.argmin(np.linalg.norm(px - uv, axis=1)))
    off = float(np.linalg.norm(px[i] - uv))
    if off > max_px:
        raise ValueError(f"the grasp point ({uv[0]:.0f}, {uv[1]:.0f}) px is {off:.0f} px from the thread "
                         f"(at most {max_px:.0f} px)")
    return float(np.linalg.norm(np.diff(P[: i + 1], axis=0), axis=1).sum())


class _Edited:
    """The gesture's detection job with another :class:`GraspConfig` (a surgeon's edit)."""

    def __init__(self, gesture: ThreadGraspGesture, grasp: GraspConfig) -> None:
        self.grasp, self.trial_order, self.execution = grasp, gesture.trial_order, gesture.execution
        p = gesture.perception
        self.perception = (ThreadPerception(p.segmenter, grasp, p.seed) if isinstance(p, ThreadPerception)
                           else _with_grasp(p, grasp))

    _detect_job = ThreadGraspGesture._detect_job


def _with_grasp(perception: Any, grasp: GraspConfig) -> Any:
    """A perception adapter planning with ``grasp`` (one that takes it: ``with_grasp``), else itself."""
    make = getattr(perception, "with_grasp", None)
    return make(grasp) if make is not None else perception
