"""Tissue retraction as a supervised gesture — paper 003, Alg. 1 (:class:`RetractionGesture`).

```
1  if tissue not detected then return                       Perceive(perceive) → "no tissue flap detected"
3-8  CT, CB, GP, 3D, approach point, Z = 0.9·Z_CT             perceive() → plan_retraction() → Propose
   which PSM (two on a dVRK): the one leaving most view      with_arm(): predicted from kinematics + camera
9  moveTo(X, Y, Z)                                          Run "approach" (acknowledge):  above
10 align(Z)                                                                                   align
11 OpenGripper()                                                                             open
12-13 Z = getQuote(CB); moveTo(X, Y, Z)                                                      descend
14-15 while commandPressed() ∧ inside bounds: moveAlong    Run "retract" (hold to run)
   (Fig. 12) visible background after, the tool holding     Perceive(measure) → Metrics
```

A plan goes stale when the flap moves before the tool does (issue 14): while the approach awaits
its acknowledgement, and again after it before the tool moves, the recheck detects and plans the
flap again and compares with the plan (:class:`RecheckConfig`); beyond the tolerance the plan is
withdrawn and the gesture perceives and plans again.

The plan is in the left camera frame; the executors command the plan's arm (``plan.arm``, psm1 or
psm2; the other stays parked outside the view) in its base frame through the *estimated*
hand-eye transform ``robot.T_cam_base_estimate`` (as a real dVRK would: the true transform is
unknown to it). Motions are streamed with ``servo_cp`` one control period at a time, at bounded
linear and angular speeds, so every step can be halted within one period (``robot.hold()``).

Visible background (paper 003 §III, Fig. 12), measured on the simulator's ground truth: the
headline reading counts the instrument as an occluder as the paper's HSV filter on the
endoscope's image does — the reference is the same view with nothing in front of the background
(:func:`clear_view`); the ``*_tool_excluded`` reading compares with the view without the tissue
but with the tool (:func:`tissue_free`). On a checkerboard scene the paper's own instrument runs
beside them: the HSV filter on the left image (``hsv_*``), with its agreement with the ground truth.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry.se3 import rotation_angle
from core.metrics.visibility import VisibleBackground, gain_points, hsv_green, mask_agreement, visible_background
from core.planning.retraction import RetractionConfig, RetractionPlan, in_bounds, plan_retraction, with_arm
from core.planning.retraction_arms import ArmModel, instruments_in_view, tool_goals
from core.robots.psm import JAW_LENGTH
from core.tasks.gesture import (
    ExecContext,
    Interrupted,
    Metrics,
    Outcome,
    Perceive,
    PerceiveContext,
    PlanWithdrawn,
    Propose,
    Record,
    Run,
)
from core.tasks.steps import Step, StepKind
from core.tasks.view import Figure
from core.versions import model_version


@dataclass(frozen=True, kw_only=True)
class ExecutionConfig:
    """Speeds (m/s, rad/s), tolerances (m, rad) and times (s) of the retraction's motions.

    tool_reach: distance (m) from the robot's tip frame (the jaw pivot) to the point of the tool
    that the plan places — the end of the jaws, along +z_tip (the Large Needle Driver's jaw
    length). The plan's poses are poses of that point; the robot is commanded its tip pose.
    clamp_tolerance: a command the robot had to move by more than this (m) because of its joint
    limits means the target is unreachable and the step fails; the workspace floor (the robot's
    own safety limit above the background) is accepted: the tool then slides along it.
    """

    approach_speed: float = 0.03
    descent_speed: float = 0.01
    retract_speed: float = 0.01
    angular_speed: float = 1.0
    jaw_open_time: float = 0.3
    position_tolerance: float = 0.001
    angle_tolerance: float = 0.06
    settle_timeout: float = 2.0
    clamp_tolerance: float = 0.002
    tool_reach: float = JAW_LENGTH

    def __post_init__(self) -> None:
        for name in ("approach_speed", "descent_speed", "retract_speed", "angular_speed", "position_tolerance",
                     "angle_tolerance", "settle_timeout", "clamp_tolerance"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.tool_reach < 0:
            raise ValueError(f"tool_reach must be ≥ 0 m, got {self.tool_reach}")
        if self.jaw_open_time < 0:
            raise ValueError("jaw_open_time must be ≥ 0")


@dataclass(frozen=True, kw_only=True)
class RecheckConfig:
    """When a retraction plan is stale (the flap slid between the plan and the motion).

    The flap is detected again on a fresh render (what an instrument that came into view since
    hides is taken from the plan's detection, :func:`core.perception.flap.seen_past_occluders`) and
    planned again; the plan is stale when its contact tip CT, base CB or grasping point GP moved
    more than ``shift`` (m: across the image, at the point's depth), or the flap can no longer be
    planned. ``steps``: the steps guarded
    (each rechecked after its acknowledgement, before it moves) — the approach only: it ends with
    the tool on the flap, which it moves itself (its tip by up to 10–15 mm on flap-left seed 7 and
    flap-right seed 3), so the retraction, which starts from there, is not rechecked. Undisturbed,
    the replanned points stay within 0.05 mm (flap-left seed 7); the flap slid 3 mm moves GP by
    2–3.7 mm in the image; ``max_replans``: plans withdrawn in a row before the session fails ("the
    scene keeps moving").
    """

    shift: float = 0.001
    steps: tuple[str, ...] = ("approach",)
    max_replans: int = 3

    def __post_init__(self) -> None:
        if not self.shift > 0 or self.max_replans < 0:
            raise ValueError(f"shift must be positive and max_replans ≥ 0, got {self.shift!r}, {self.max_replans!r}")

    def reason(self, plan: RetractionPlan, again) -> str | None:
        """Why ``plan`` is stale against ``again`` (the plan made on the flap seen now, or the
        planner's refusal), or None."""
        if not isinstance(again, RetractionPlan):
            return f"the flap can no longer be planned: {getattr(again, 'message', again)}"
        # in the image, at the plan's depths: a border pixel's depth (GP's window straddles the flap's
        # edge) varies by millimetres from frame to frame, where a slid flap moves the points across
        moved = {k: float(np.linalg.norm(np.asarray(getattr(again, k)) - np.asarray(getattr(plan, k))))
                 * float(getattr(plan, f"Z_{k}")) / float(plan.camera.fx) for k in ("CT", "CB", "GP")}
        worst = max(moved, key=moved.get)
        if moved[worst] > self.shift:
            return (f"the flap moved: {worst} is {moved[worst] * 1e3:.1f} mm from the plan's "
                    f"(tolerance {self.shift * 1e3:.1f} mm)")
        return None


# ----------------------------------------------------------------------------- perception

@dataclass(frozen=True, kw_only=True)
class PerceptionResult:
    """One perception pass (runs on the perception worker): frame → detection → plan."""

    frame: object
    detection: object
    plan: RetractionPlan | None
    message: str
    timings_ms: dict
    visible_before: "Visibility | None"

    def detection_data(self) -> dict:
        det = self.detection
        data = {"found": self.plan is not None or hasattr(det, "mask"), "message": self.message,
                "threshold": float(det.threshold), "timings_ms": self.timings_ms}
        if hasattr(det, "mask"):
            data.update(flap_fraction=float(det.flap_fraction), Z_flap_m=float(det.Z_flap),
                        Z_background_m=float(det.Z_background))
        if self.visible_before is not None:
            data.update(self.visible_before.as_dict("before"))
        return data

    def detection_images(self) -> dict:
        images = {"left": self.frame.left, "depth_map": self.detection.depth_map}
        if hasattr(self.detection, "mask"):
            images["flap_mask"] = self.detection.mask.astype(np.uint8) * 255
        return images

    def plan_images(self) -> dict:
        return {}


def perceive(frame, model, cfg: RetractionConfig = RetractionConfig(), references: "References | None" = None,
             arms: list[ArmModel] | tuple[ArmModel, ...] = ()) -> PerceptionResult:
    """Alg. 1 lines 1–8 on a rendered ``StereoFrame``: detect the flap, then plan (or say why not);
    with ``arms`` (the rig's PSMs as the planner knows them) the detector sets their instruments'
    predicted silhouettes aside (:func:`~core.planning.retraction_arms.instruments_in_view`) and the
    plan names the arm that leaves the most background visible at its end
    (:func:`~core.planning.retraction.with_arm`).

    ``references``: the same view rendered with nothing in front of the background and without
    the tissue (:class:`References`), for the visible-background metric; only the ground-truth
    segmentation of the frames (and, on a checkerboard, the left images) is read for it.
    """
    from core.perception.flap import detect_flap

    t0 = time.perf_counter()
    det = detect_flap(frame, model, instruments_in_view(arms, frame.camera) if arms else None)
    t1 = time.perf_counter()
    plan, message = None, ""
    if not hasattr(det, "mask"):
        message = det.message
    else:
        out = plan_retraction(det.mask, det.disparity, frame.camera, cfg)
        if isinstance(out, RetractionPlan) and arms:
            out = with_arm(out, arms)
        if isinstance(out, RetractionPlan):
            plan, message = out, "plan ready" if out.arm is None else f"plan ready: {out.arm} retracts"
        else:
            message = out.message
    t2 = time.perf_counter()
    truth = frame.segmentation is not None and "background" in frame.labels and references is not None
    before = measure_visibility(frame, references) if truth else None
    return PerceptionResult(frame=frame, detection=det, plan=plan, message=message, visible_before=before,
                            timings_ms={"detect": (t1 - t0) * 1e3, "plan": (t2 - t1) * 1e3})


@dataclass(frozen=True, kw_only=True)
class References:
    """The same state rendered twice more, for the visible-background metric: ``clear`` with
    nothing in front of the background (:func:`clear_view`: paper 003's "image where no tissue
    occludes the scene", the instrument gone too) and ``no_tissue`` without the tissue but with the
    tool (:func:`tissue_free`); ``checker`` (optional): ground truth of the green squares seen in a
    frame, ``frame → H×W bool``, on a checkerboard scene."""

    clear: object
    no_tissue: object
    checker: object = None


@dataclass(frozen=True, kw_only=True)
class Visibility:
    """Visible background of one frame (fractions of the reference; paper 003 Fig. 12).

    counted: the instrument occludes like the tissue (the paper's reading, the headline);
    tool_excluded: against the view without the tissue (the tool never counts);
    hsv: the paper's own instrument, the HSV filter's green pixels against those of the clear
    view (checkerboard scenes; None elsewhere), and hsv_agreement: its pixel agreement with the
    ground truth of the green squares seen (``iou``, ``pixel_agreement``).
    """

    counted: VisibleBackground
    tool_excluded: VisibleBackground
    hsv: VisibleBackground | None = None
    hsv_agreement: dict | None = None

    def as_dict(self, when: str) -> dict:
        out = dict(self.counted.as_dict(when))
        out.update({f"{k}_tool_excluded": v for k, v in self.tool_excluded.as_dict(when).items()})
        if self.hsv is not None:
            out.update({f"hsv_{k}": v for k, v in self.hsv.as_dict(when).items()})
            out.update({f"hsv_{k}_{when}": v for k, v in self.hsv_agreement.items()})
        return out


def measure_visibility(frame, refs: References) -> Visibility:
    """:class:`Visibility` of a rendered frame against its :class:`References`."""
    bg = frame.mask("background")
    counted = visible_background(bg, refs.clear.mask("background"))
    excluded = visible_background(bg, refs.no_tissue.mask("background"))
    if refs.checker is None:
        return Visibility(counted=counted, tool_excluded=excluded)
    seen = hsv_green(frame.left)
    hsv = visible_background(seen, hsv_green(refs.clear.left))
    return Visibility(counted=counted, tool_excluded=excluded, hsv=hsv,
                      hsv_agreement=mask_agreement(seen, refs.checker(frame)))


def visible(frame, reference=None) -> VisibleBackground:
    """Visible background of a rendered frame from its ground-truth segmentation against a
    ``reference`` frame's (default: every pixel of the image)."""
    ref = None if reference is None else reference.mask("background")
    return visible_background(frame.mask("background"), ref)


def _moved_below(state, prefixes: tuple[str, ...]):
    below = np.eye(4)
    below[2, 3] = -10.0
    poses = {k: (below @ np.asarray(v) if k.split("/")[0] in prefixes else v) for k, v in state.link_poses.items()}
    return state.replace_poses(poses)


def tissue_free(state):
    """A copy of a ``WorldState`` with the tissue (flap links) moved 10 m below the scene, out of view."""
    return _moved_below(state, ("flap",))


def clear_view(state):
    """A copy of a ``WorldState`` with the tissue and every PSM's links moved 10 m below the scene:
    the background with nothing in front of it."""
    from core.sim.bodies import PSM_BODIES

    return _moved_below(state, ("flap", *PSM_BODIES.values()))


def metrics_dict(before: Visibility, after: Visibility) -> dict:
    """Before/after fractions and the gains in percentage points: the instrument counted
    (``visible_*``, ``gain_*_pp``), the tool excluded (``*_tool_excluded``), and the HSV filter's
    reading with its agreement where there is a checkerboard (``hsv_*``)."""
    out = {**before.as_dict("before"), **after.as_dict("after"), **gain_points(before.counted, after.counted)}
    out.update({f"{k}_tool_excluded": v for k, v in gain_points(before.tool_excluded, after.tool_excluded).items()})
    if before.hsv is not None and after.hsv is not None:
        out.update({f"hsv_{k}": v for k, v in gain_points(before.hsv, after.hsv).items()})
    return out


# ----------------------------------------------------------------------------- steps

def steps(plan: RetractionPlan) -> list[Step]:
    """The two steps of Alg. 1: approach (acknowledge), then retract (hold to run)."""
    return [
        Step(id="approach", name="approach", kind=StepKind.ACKNOWLEDGE, digest=plan.digest,
             description="move above the flap, align with the camera's z axis, open the jaws, "
                         "descend to the background depth (Alg. 1 lines 9–13)"),
        Step(id="retract", name="retract", kind=StepKind.HOLD_TO_RUN, digest=plan.digest,
             description="push the flap toward the image border while the pedal is held; stops at the "
                         "image bounds cropped by 5 % (Alg. 1 lines 14–15)"),
    ]


def executor_for(step: Step, plan: RetractionPlan, cfg: ExecutionConfig):
    if step.id == "approach":
        return ApproachExecutor(plan, cfg)
    if step.id == "retract":
        return RetractExecutor(plan, cfg)
    raise ValueError(f"no executor for step {step.id!r}")


# ----------------------------------------------------------------------------- motions

def _pose(T) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"expected a 4×4 pose, got {T.shape}")
    return T


def _limited_by_joints(result, requested: np.ndarray) -> float:
    """How far (m) the robot moved a Cartesian command because of its joint limits (0: not at all).

    Reads a CRTK ``CartesianCommand`` (``sent``, ``joint_clamped``, ``workspace_clamped``) or a
    plain 4×4 sent pose. A pure workspace-floor clamp is not a joint limit and counts as 0.
    """
    sent = getattr(result, "sent", result)
    sent = np.asarray(sent, dtype=float)
    if sent.shape != (4, 4):
        return 0.0
    change = float(np.linalg.norm(sent[:3, 3] - requested[:3, 3]))
    if hasattr(result, "joint_clamped"):
        return change if bool(np.any(result.joint_clamped)) else 0.0
    return change


class _Tool:
    """The robot seen through the point the plan places (the jaw end, ``reach`` along +z_tip)."""

    def __init__(self, robot, reach: float) -> None:
        self.robot = robot
        self.T_tip_tcp = np.eye(4)
        self.T_tip_tcp[2, 3] = reach
        self.T_tcp_tip = np.linalg.inv(self.T_tip_tcp)

    def measured(self) -> np.ndarray:
        return _pose(self.robot.measured_cp()) @ self.T_tip_tcp

    def setpoint(self) -> np.ndarray:
        src = self.robot.setpoint_cp() if hasattr(self.robot, "setpoint_cp") else self.robot.measured_cp()
        return _pose(src) @ self.T_tip_tcp

    def servo(self, T_tcp: np.ndarray) -> float:
        """Stream the TCP pose; returns the joint-limit clamp (m). ``floor_sent``: the TCP pose the
        robot was sent when its workspace floor lifted the command (None otherwise)."""
        T_tip = T_tcp @ self.T_tcp_tip
        result = self.robot.servo_cp(T_tip)
        self.floor_sent = None
        if bool(getattr(result, "workspace_clamped", False)):
            self.floor_sent = _pose(result.sent) @ self.T_tip_tcp
        return _limited_by_joints(result, T_tip)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (rad), exp([w]×)."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)


class CartesianMove:
    """Stream ``servo_cp`` setpoints from ``T_start`` to ``T_goal`` (base frame) at bounded speeds:
    position along the straight line, orientation along the geodesic (slerp), same fraction."""

    def __init__(self, T_start: np.ndarray, T_goal: np.ndarray, speed: float, angular_speed: float) -> None:
        self.T_start, self.T_goal = _pose(T_start), _pose(T_goal)
        self.length = float(np.linalg.norm(self.T_goal[:3, 3] - self.T_start[:3, 3]))
        self._w = Rotation.from_matrix(self.T_start[:3, :3].T @ self.T_goal[:3, :3]).as_rotvec()
        self.angle = float(np.linalg.norm(self._w))
        self.duration = max(self.length / speed, self.angle / angular_speed, 1e-9)
        self.elapsed = 0.0

    def setpoint(self, dt: float) -> tuple[np.ndarray, bool]:
        self.elapsed = min(self.elapsed + dt, self.duration)
        s = self.elapsed / self.duration
        T = np.eye(4)
        T[:3, :3] = self.T_goal[:3, :3] if s >= 1.0 else self.T_start[:3, :3] @ _rodrigues(s * self._w)
        T[:3, 3] = (1 - s) * self.T_start[:3, 3] + s * self.T_goal[:3, 3]
        return T, s >= 1.0


def _arm(plan: RetractionPlan, ctx: ExecContext):
    """The robot that carries out ``plan`` and its estimated camera pose in its base frame: the
    plan's arm (``plan.arm``), or the gesture's main robot for a plan made without a choice."""
    if plan.arm is None:
        return ctx.robot, ctx.T_base_cam
    return ctx.robots[plan.arm], ctx.T_base_cam_of(plan.arm)


class ApproachExecutor:
    """Alg. 1 lines 9–13: above the flap → align with the camera's z → open the jaws → descend
    (the goals: :func:`core.planning.retraction_arms.tool_goals`, which the arm choice predicted)."""

    phases = ("above", "align", "open", "descend")

    def __init__(self, plan: RetractionPlan, cfg: ExecutionConfig) -> None:
        self.plan, self.cfg = plan, cfg
        self.phase = "idle"
        self.moving = False
        self.alignment_fraction = 1.0
        self._goal_cache: dict[str, np.ndarray] | None = None
        self._move: CartesianMove | None = None
        self._t_phase = 0.0
        self._t_reached: float | None = None
        self._T_goal: np.ndarray | None = None

    def _goals(self, ctx: ExecContext) -> dict[str, np.ndarray]:
        robot, T_base_cam = _arm(self.plan, ctx)
        q_now = np.asarray(robot.measured_jp(), dtype=float) if hasattr(robot, "measured_jp") else np.zeros(6)
        g = tool_goals(getattr(robot, "kin", None), q_now, T_base_cam, self.plan.T_cam_approach,
                       self.plan.T_cam_contact, self.cfg.tool_reach, self.plan.T_cam_final)
        self.alignment_fraction = g.alignment_fraction
        return {"above": g.above, "align": g.align, "descend": g.descend}

    def start(self, ctx: ExecContext) -> None:
        self._enter("above", ctx)

    def _enter(self, phase: str, ctx: ExecContext) -> None:
        self.phase, self._t_phase, self._t_reached = phase, ctx.t, None
        robot = _arm(self.plan, ctx)[0]
        if phase == "open":
            robot.jaw.open()
            self._move, self._T_goal = None, None
            return
        if self._goal_cache is None:
            self._goal_cache = self._goals(ctx)
        goals = self._goal_cache
        speed = self.cfg.descent_speed if phase == "descend" else self.cfg.approach_speed
        T_from = _Tool(robot, self.cfg.tool_reach).setpoint()
        self._T_goal = goals[phase]
        self._move = CartesianMove(T_from, self._T_goal, speed, self.cfg.angular_speed)

    def tick(self, ctx: ExecContext) -> tuple[str, str]:
        if self.phase == "open":
            self.moving = False
            if ctx.t - self._t_phase >= self.cfg.jaw_open_time:
                self._enter("descend", ctx)
            return "running", ""
        tool = _Tool(_arm(self.plan, ctx)[0], self.cfg.tool_reach)
        T_set, last = self._move.setpoint(ctx.dt)
        clamped = tool.servo(T_set)
        self.moving = not last
        if clamped > self.cfg.clamp_tolerance:
            return "failed", (f"{self.phase}: the robot cannot reach the planned pose "
                              f"(joint limits move it by {clamped * 1e3:.1f} mm)")
        if not last:
            return "running", ""
        if self._t_reached is None:
            self._t_reached = ctx.t
        T_meas = tool.measured()
        # a goal below the robot's workspace floor (the background estimated a little too deep): the
        # tool has arrived where the floor lets it, resting just above the background
        T_goal = self._T_goal if tool.floor_sent is None else tool.floor_sent
        err_p = float(np.linalg.norm(T_meas[:3, 3] - T_goal[:3, 3]))
        err_a = rotation_angle(T_meas[:3, :3], T_goal[:3, :3])
        if err_p <= self.cfg.position_tolerance and err_a <= self.cfg.angle_tolerance:
            nxt = self.phases.index(self.phase) + 1
            if nxt == len(self.phases):
                return "done", "at the background depth beside the flap"
            self._enter(self.phases[nxt], ctx)
            return "running", ""
        if ctx.t - self._t_reached > self.cfg.settle_timeout:
            return "failed", (f"{self.phase}: tool did not settle at the target "
                              f"({err_p * 1e3:.1f} mm, {np.degrees(err_a):.1f}° off)")
        return "running", ""

    def halt(self, ctx: ExecContext) -> None:
        self.moving = False
        _arm(self.plan, ctx)[0].hold()


class RetractExecutor:
    """Alg. 1 lines 14–15: along the line from the contact point to the final position, only while
    ``ctx.may_move`` (pedal held, heartbeat fresh); done at the cropped image bounds."""

    def __init__(self, plan: RetractionPlan, cfg: ExecutionConfig) -> None:
        self.plan, self.cfg = plan, cfg
        self.length = plan.retraction_length
        self.s = 0.0                  # distance travelled along the line (m)
        self.moving = False
        self.halts = 0
        self._R_cam = np.array(plan.T_cam_contact[:3, :3], dtype=float)

    def start(self, ctx: ExecContext) -> None:
        """Begin at the contact point, keeping the orientation the approach reached."""
        self.s = 0.0
        robot, T_base_cam = _arm(self.plan, ctx)
        T_cam_tool = np.linalg.inv(T_base_cam) @ _Tool(robot, self.cfg.tool_reach).setpoint()
        self._R_cam = T_cam_tool[:3, :3].copy()

    def _T_cam(self, s: float) -> np.ndarray:
        T = np.array(self.plan.T_cam_contact, dtype=float)
        T[:3, :3] = self._R_cam
        T[:3, 3] = T[:3, 3] + s * self.plan.direction_cam
        return T

    def tick(self, ctx: ExecContext) -> tuple[str, str]:
        if self.s >= self.length - 1e-9:
            if self.moving:
                self.halt(ctx)
            return "done", "reached the image bounds cropped by 5 %"
        if not ctx.may_move:
            if self.moving:
                self.halt(ctx)
            return "running", ""
        s = min(self.s + self.cfg.retract_speed * ctx.dt, self.length)
        T_cam = self._T_cam(s)
        uv = self.plan.camera.project(T_cam[:3, 3][None])
        if not in_bounds(uv, self.plan.bounds_px, tol=1e-3)[0]:   # guard: never command outside the bounds
            self.halt(ctx)
            return "done", "reached the image bounds cropped by 5 %"
        robot, T_base_cam = _arm(self.plan, ctx)
        T_set = T_base_cam @ T_cam
        if _Tool(robot, self.cfg.tool_reach).servo(T_set) > self.cfg.clamp_tolerance:
            self.halt(ctx)
            return "failed", "retraction line leaves the robot's workspace"
        self.s = s
        self.moving = True
        return "running", ""

    def halt(self, ctx: ExecContext) -> None:
        """Stop now (``robot.hold()``) and resume later from where the tool actually is on the line."""
        robot, T_base_cam = _arm(self.plan, ctx)
        robot.hold()
        self.moving = False
        self.halts += 1
        T_cam = np.linalg.inv(T_base_cam) @ _Tool(robot, self.cfg.tool_reach).measured()
        along = float((T_cam[:3, 3] - self.plan.T_cam_contact[:3, 3]) @ self.plan.direction_cam)
        self.s = float(np.clip(along, 0.0, self.s))


# ----------------------------------------------------------------------------- the gesture

def visible_figures(m: dict) -> tuple[Figure, ...]:
    """The visible-background metrics (paper 003 Fig. 12) as the console shows them (%, pp): the
    instrument counted (the paper's reading: whatever covers the background hides it), the gain
    with the tool excluded beside it, then the HSV filter's where there is a checkerboard."""
    out = []
    for part, name in (("whole", "whole image"), ("roi", "central ROI")):
        for when in ("before", "after"):
            k = f"visible_{when}_{part}"
            if k in m:
                out.append(Figure(label=f"visible background, {name}, {when} (instrument counted)",
                                  value=100.0 * m[k], unit="%"))
        if f"gain_{part}_pp" in m:
            out.append(Figure(label=f"visible background gain, {name} (instrument counted)",
                              value=m[f"gain_{part}_pp"], unit="pp"))
        if f"gain_{part}_pp_tool_excluded" in m:
            out.append(Figure(label=f"visible background gain, {name}, tool excluded",
                              value=m[f"gain_{part}_pp_tool_excluded"], unit="pp"))
    for part, name in (("whole", "whole image"), ("roi", "central ROI")):
        if f"hsv_gain_{part}_pp" in m:
            out.append(Figure(label=f"visible background gain, {name}, HSV filter on the image",
                              value=m[f"hsv_gain_{part}_pp"], unit="pp"))
    for when in ("before", "after"):
        if f"hsv_iou_{when}" in m:
            out.append(Figure(label=f"HSV filter vs ground truth, IoU of the green squares seen, {when}",
                              value=m[f"hsv_iou_{when}"], unit="", digits=3))
    return tuple(out)


def arm_models(rig) -> list[ArmModel]:
    """The rig's PSMs as the planner knows them before anything moves (robots named ``psm…`` with
    closed-form kinematics and an estimated registration), psm1 first."""
    out = []
    for name in sorted(rig.robots):
        robot = rig.robots[name]
        kin, T = getattr(robot, "kin", None), getattr(robot, "T_cam_base_estimate", None)
        if name.startswith("psm") and T is not None and hasattr(kin, "solve"):
            out.append(ArmModel(name=name, T_cam_base=np.asarray(T, dtype=float),
                                q=np.asarray(robot.measured_jp(), dtype=float), kin=kin))
    return out


def checker_truth(rig):
    """On a checkerboard scene, the ground truth of the green squares seen in a frame (else None)."""
    spec = getattr(rig, "spec", None)
    if not getattr(spec, "checkerboard", False):
        return None
    from functools import partial

    from core.sim.scenes import CHECKER_SQUARES
    from core.sim.textures import checkerboard_truth

    return partial(checkerboard_truth, size=spec.background_size, squares=CHECKER_SQUARES)


class RetractionGesture:
    """Paper 003's tissue retraction on a dVRK with one or two PSMs, as a program the supervisor drives.

    Owns its model (the flap U-Net, ``model_path``, default ``models/flap_unet.pt``) and its
    settings: ``planner`` (:class:`~core.planning.retraction.RetractionConfig`, §II-E) and
    ``execution`` (:class:`ExecutionConfig`: speeds, tolerances). ``main_robot`` is ``psm1`` until
    the plan has chosen its arm, then that arm (the console follows it).
    """

    name = "retraction"

    def __init__(self, *, model_path: str | Path | None = None, planner: RetractionConfig = RetractionConfig(),
                 execution: ExecutionConfig = ExecutionConfig(), recheck: RecheckConfig = RecheckConfig()) -> None:
        from core.perception.flap import DEFAULT_MODEL_PATH, FlapModel

        self.model_path = Path(model_path) if model_path is not None else DEFAULT_MODEL_PATH
        self.model = FlapModel.load(self.model_path)
        self.planner, self.execution, self.recheck = planner, execution, recheck
        self.main_robot = "psm1"
        self._arms: list[ArmModel] = []
        self._checker = None

    def versions(self) -> dict:
        """The flap U-Net's weights: path relative to the repository, sha256."""
        return {"flap_unet": model_version(self.model_path)}

    # jobs for the perception worker
    def _references(self, ctx: PerceiveContext) -> References:
        return References(clear=ctx.render(clear_view(ctx.state)), no_tissue=ctx.render(tissue_free(ctx.state)),
                          checker=self._checker)

    def _perceive(self, ctx: PerceiveContext) -> PerceptionResult:
        """Alg. 1 lines 1–8 on a fresh render (and the arm choice), with the references of the same state."""
        frame = ctx.render()
        return perceive(frame, self.model, self.planner, references=self._references(ctx), arms=self._arms)

    def _measure(self, ctx: PerceiveContext):
        return ctx.render(), self._references(ctx)

    def _instruments(self, ctx: PerceiveContext, camera) -> np.ndarray | None:
        """The arms' instruments in the left image at the joints of the job's state (where the
        snapshot has them; else as the program found them): what the detector sets aside."""
        if not self._arms:
            return None
        joints = getattr(ctx.state, "joints", None) or {}
        arms = [replace(a, q=joints[a.name]) if a.name in joints else a for a in self._arms]
        return instruments_in_view(arms, camera)

    def _recheck_job(self, res: PerceptionResult, plan: RetractionPlan):
        """The plan's recheck: the flap detected and planned again (with the surgeon's edits of
        ``plan``, if any), compared with ``plan``."""
        def job(ctx: PerceiveContext) -> str | None:
            from core.perception.flap import detect_flap, seen_past_occluders

            frame = ctx.render()
            det = detect_flap(frame, self.model, self._instruments(ctx, frame.camera))
            if not hasattr(det, "mask"):
                return f"the flap is no longer detected ({det.message})"
            mask, disparity, _ = seen_past_occluders(res.detection, det)
            edited = plan.digest != res.plan.digest          # the surgeon's GP and direction, kept
            again = plan_retraction(mask, disparity, res.frame.camera, self.planner,
                                    GP=plan.GP if edited else None,
                                    direction_px=plan.final_px - plan.approach_px if edited else None)
            return self.recheck.reason(plan, again)
        return job

    #: what a surgeon's edit of a retraction plan may change (``Supervisor.edit_plan``)
    EDIT_FIELDS = ("GP_px", "direction_deg", "final_px")

    def _edit(self, res: PerceptionResult, plan: RetractionPlan):
        """The surgeon's edit of ``plan``: ``{"GP_px": [u, v]}`` (the grasping point, placed on the flap's
        border) and/or the retraction direction in the image — ``{"direction_deg": a}`` (degrees from
        +u toward +v) or ``{"final_px": [u, v]}`` (dragging the end point: the direction from the
        approach point to it) — re-planned on the plan's own detection with Alg. 1's rules and the arm
        choice's reach. An edit keeps what it does not name of ``plan``."""
        def pixel(value, name):
            uv = np.asarray(value[name], dtype=float).reshape(-1)
            if uv.shape != (2,) or not np.all(np.isfinite(uv)):
                raise ValueError(f"{name} must be two finite pixel coordinates, got {value[name]!r}")
            return uv

        def edit(value):
            if not isinstance(value, dict) or not value or set(value) - set(self.EDIT_FIELDS) or (
                    {"direction_deg", "final_px"} <= set(value)):
                raise ValueError(f"a retraction plan edit names GP_px and/or one of direction_deg, final_px; "
                                 f"got {value!r}")
            edited = plan.digest != res.plan.digest
            GP = pixel(value, "GP_px") if "GP_px" in value else (plan.GP if edited else None)
            direction = (plan.final_px - plan.approach_px) if edited else None
            if "final_px" in value:
                direction = pixel(value, "final_px") - plan.approach_px
                if not np.linalg.norm(direction) > 1.0:
                    raise ValueError("final_px must lie away from the approach point")
            if "direction_deg" in value:
                a = float(value["direction_deg"])
                if not np.isfinite(a):
                    raise ValueError("direction_deg must be finite")
                direction = np.array([np.cos(np.radians(a)), np.sin(np.radians(a))])

            def job(ctx: PerceiveContext) -> RetractionPlan:
                det = res.detection
                out = plan_retraction(det.mask, det.disparity, res.frame.camera, self.planner, GP=GP,
                                      direction_px=direction)
                if isinstance(out, RetractionPlan) and self._arms:
                    out = with_arm(out, self._arms)
                if not isinstance(out, RetractionPlan):
                    raise ValueError(out.message)
                return out
            return job
        return edit

    def program(self, rig):
        """Alg. 1: perceive (and choose the arm) → propose (approach, retract) → approach → retract →
        visible background after (also after an abort, an emergency stop or a failed step: the
        tool stays where it is)."""
        self.main_robot = "psm1"
        self._arms = arm_models(rig)
        self._checker = checker_truth(rig)
        replans, edited = 0, None
        while True:                                            # a withdrawn plan: perceive and plan again
            if edited is None:
                res = yield Perceive(self._perceive, "perceiving: rendering the stereo pair, disparity, flap U-Net, "
                                                     "planning")
                yield Record("detection", res.detection_data(), res.detection_images())
                if res.visible_before is not None:
                    before = res.visible_before.as_dict("before")
                    yield Metrics(before, figures=visible_figures(before))
                if res.plan is None:                           # line 1: nothing to retract
                    yield Record("message", {"message": res.message})
                    return Outcome("nothing_detected", res.message)
                plan = res.plan
            else:                                              # the surgeon's edit of the plan shown
                plan, edited = edited, None
            if plan.arm is not None:
                self.main_robot = plan.arm
            proposed = steps(plan)
            guarded = tuple(s for s in self.recheck.steps if s in {p.id for p in proposed})
            yield Propose(plan, proposed, data={"timings_ms": res.timings_ms},
                          recheck=self._recheck_job(res, plan) if guarded else None, recheck_steps=guarded,
                          edit=self._edit(res, plan))
            try:
                outcome = Outcome("done", "retraction complete")
                for step in proposed:                          # approach (lines 9–13), retract (14–15)
                    result = yield Run(step.id, executor_for(step, plan, self.execution))
                    if not result.done:
                        outcome = Outcome("failed", f"step '{step.name}' failed: {result.reason}")
                        break
            except PlanWithdrawn as stale:
                if stale.replacement is not None:
                    edited = stale.replacement
                    continue
                replans += 1
                if replans > self.recheck.max_replans:
                    return Outcome("failed", f"the scene keeps moving: {replans} plans withdrawn in a row "
                                             f"(last: {stale.reason})")
                continue
            except Interrupted as stop:
                outcome = Outcome(stop.outcome, stop.reason)
            break
        if res.visible_before is None:                         # no ground truth: nothing to measure
            return outcome
        try:
            frame, refs = yield Perceive(self._measure, "measuring the visible background", phase="measuring")
        except Interrupted:
            return outcome
        except Exception as exc:  # noqa: BLE001 - the retraction's outcome stands without the after-figures
            yield Record("error", {"where": "metrics render", "error": repr(exc)})
            return outcome
        m = metrics_dict(res.visible_before, measure_visibility(frame, refs))
        if plan.arm_choice is not None:
            pred = plan.arm_choice.prediction()
            m.update(arm=plan.arm, predicted_visible_after_whole=pred.visible_whole,
                     predicted_visible_after_roi=pred.visible_roi)
        yield Metrics(m, figures=visible_figures(m), images={"after_left": frame.left})
        return outcome


__all__ = ["RetractionGesture", "ExecutionConfig", "RecheckConfig", "ExecContext", "PerceptionResult", "References", "Visibility",
           "perceive", "visible", "measure_visibility", "tissue_free", "clear_view", "metrics_dict", "visible_figures",
           "arm_models", "checker_truth", "steps", "executor_for", "ApproachExecutor", "RetractExecutor",
           "CartesianMove"]
