"""Tissue retraction as a supervised gesture — paper 003, Alg. 1 (:class:`RetractionGesture`).

```
1  if tissue not detected then return                       Perceive(perceive) → "no tissue flap detected"
3-8  CT, CB, GP, 3D, approach point, Z = 0.9·Z_CT             perceive() → plan_retraction() → Propose
9  moveTo(X, Y, Z)                                          Run "approach" (acknowledge):  above
10 align(Z)                                                                                   align
11 OpenGripper()                                                                             open
12-13 Z = getQuote(CB); moveTo(X, Y, Z)                                                      descend
14-15 while commandPressed() ∧ inside bounds: moveAlong    Run "retract" (hold to run)
   (Fig. 12) visible background after, the tool holding     Perceive(measure) → Metrics
```

The plan is in the left camera frame; the executors command the robot in its base frame through
the *estimated* hand-eye transform ``robot.T_cam_base_estimate`` (as a real dVRK would: the true
transform is unknown to it). Motions are streamed with ``servo_cp`` one control period at a time,
at bounded linear and angular speeds, so every step can be halted within one period
(``robot.hold()``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from core.geometry.se3 import rotation_angle
from core.metrics.visibility import VisibleBackground, gain_points, visible_background
from core.planning.retraction import RetractionConfig, RetractionPlan, in_bounds, plan_retraction
from core.robots.psm import JAW_LENGTH, tip_pose_from_direction
from core.tasks.gesture import (ExecContext, Interrupted, Metrics, Outcome, Perceive, PerceiveContext, Propose,
                                Record, Run)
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


# ----------------------------------------------------------------------------- perception

@dataclass(frozen=True, kw_only=True)
class PerceptionResult:
    """One perception pass (runs on the perception worker): frame → detection → plan."""

    frame: object
    detection: object
    plan: RetractionPlan | None
    message: str
    timings_ms: dict
    visible_before: VisibleBackground | None
    visible_before_raw: VisibleBackground | None = None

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


def perceive(frame, model, cfg: RetractionConfig = RetractionConfig(), reference=None) -> PerceptionResult:
    """Alg. 1 lines 1–8 on a rendered ``StereoFrame``: detect the flap, then plan (or say why not).

    ``reference``: the same view rendered without the tissue (:func:`tissue_free`), for the
    visible-background metric; only the ground-truth segmentation of both frames is read for it.
    """
    from core.perception.flap import detect_flap

    t0 = time.perf_counter()
    det = detect_flap(frame, model)
    t1 = time.perf_counter()
    plan, message = None, ""
    if not hasattr(det, "mask"):
        message = det.message
    else:
        out = plan_retraction(det.mask, det.disparity, frame.camera, cfg)
        if isinstance(out, RetractionPlan):
            plan, message = out, "plan ready"
        else:
            message = out.message
    t2 = time.perf_counter()
    truth = frame.segmentation is not None and "background" in frame.labels
    before = visible(frame, reference) if truth else None
    before_raw = visible(frame) if truth else None
    return PerceptionResult(frame=frame, detection=det, plan=plan, message=message, visible_before=before,
                            visible_before_raw=before_raw,
                            timings_ms={"detect": (t1 - t0) * 1e3, "plan": (t2 - t1) * 1e3})


def visible(frame, reference=None) -> VisibleBackground:
    """Visible background of a rendered frame, from its ground-truth segmentation (paper 003 Fig. 12).

    Paper 003 compares the visible background with "an image where no tissue occludes the scene":
    ``reference`` is that image (the same state rendered by :func:`tissue_free`), so the figure is
    the share of the background the *tissue* hides — the tool, which stays in view holding the
    flap, is in both. Without a reference the denominator is the whole image (tool included).
    """
    ref = None if reference is None else reference.mask("background")
    return visible_background(frame.mask("background"), ref)


def tissue_free(state):
    """A copy of a ``WorldState`` with the tissue (flap links) moved 10 m below the scene, out of view."""
    below = np.eye(4)
    below[2, 3] = -10.0
    poses = {k: (below @ np.asarray(v) if k.startswith("flap/") else v) for k, v in state.link_poses.items()}
    return state.replace_poses(poses)


def metrics_dict(before: VisibleBackground, after: VisibleBackground, before_raw: VisibleBackground | None = None,
                 after_raw: VisibleBackground | None = None) -> dict:
    """Before/after fractions and the gains in percentage points; ``*_raw``: the same against the
    whole image (the tool's own occlusion counted too), for comparison."""
    out = {**before.as_dict("before"), **after.as_dict("after"), **gain_points(before, after)}
    if before_raw is not None and after_raw is not None:
        out.update({f"{k}_raw": v for k, v in {**before_raw.as_dict("before"), **after_raw.as_dict("after"),
                                               **gain_points(before_raw, after_raw)}.items()})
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
        """Stream the TCP pose; returns the joint-limit clamp (m)."""
        T_tip = T_tcp @ self.T_tcp_tip
        return _limited_by_joints(self.robot.servo_cp(T_tip), T_tip)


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


class ApproachExecutor:
    """Alg. 1 lines 9–13: above the flap → align with the camera's z → open the jaws → descend."""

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
        T_above = ctx.T_base_cam @ self.plan.T_cam_approach
        T_straight = self._straight_wrist(T_above[:3, 3])
        # the smallest rotation taking the jaws' axis onto the camera's z (no roll about it)
        z_s, z_c = T_straight[:3, 2], T_above[:3, 2]
        axis = np.cross(z_s, z_c)
        angle = float(np.arctan2(np.linalg.norm(axis), z_s @ z_c))
        R_min = Rotation.from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * angle).as_matrix()
        T_cam_z = T_above.copy()
        T_cam_z[:3, :3] = R_min @ T_straight[:3, :3]
        T_cam_z = self._pitch_roll(ctx.robot, T_cam_z)
        T_align = self._reachable_alignment(ctx.robot, T_straight, T_cam_z)
        T_descend = ctx.T_base_cam @ self.plan.T_cam_contact
        T_descend[:3, :3] = T_align[:3, :3]
        return {"above": T_straight, "align": T_align, "descend": T_descend}

    def _pitch_roll(self, robot, T_tcp: np.ndarray) -> np.ndarray:
        """Among the rolls about the jaws' axis, the one that aligns with the wrist pitch alone
        (PSM wrist yaw q6 nearest 0, then the least roll change): a 2-DOF pointing, tried on a 5° grid."""
        kin = getattr(robot, "kin", None)
        if kin is None or not hasattr(kin, "solve"):
            return T_tcp
        q_now = np.asarray(robot.measured_jp(), dtype=float)
        T_tcp_tip = np.eye(4)
        T_tcp_tip[2, 3] = -self.cfg.tool_reach
        best, best_cost = T_tcp, np.inf
        for psi in np.radians(np.arange(-180.0, 180.0, 5.0)):
            T = T_tcp.copy()
            T[:3, :3] = T_tcp[:3, :3] @ Rotation.from_rotvec([0.0, 0.0, psi]).as_matrix()
            try:
                sol = kin.solve(T @ T_tcp_tip)
            except ValueError:
                continue
            if not sol.within_limits:
                continue
            cost = abs(sol.q[5]) + 0.05 * abs(np.angle(np.exp(1j * (sol.q[3] - q_now[3]))))
            if cost < best_cost:
                best, best_cost = T, cost
        return best

    def _reachable_alignment(self, robot, T_from: np.ndarray, T_to: np.ndarray) -> np.ndarray:
        """Line 10, align(Z): rotate from the straight wrist toward the camera's z as far as the joint
        limits allow (bisection on the slerp fraction, checked with the robot's closed-form IK)."""
        kin = getattr(robot, "kin", None)
        if kin is None or not hasattr(kin, "solve"):
            return T_to
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_from[:3, :3], T_to[:3, :3]])))
        T_tcp_tip = np.eye(4)
        T_tcp_tip[2, 3] = -self.cfg.tool_reach

        def at(frac: float) -> np.ndarray:
            T = T_to.copy()
            T[:3, :3] = slerp([frac]).as_matrix()[0]
            return T

        def ok(frac: float) -> bool:
            try:
                return bool(kin.solve(at(frac) @ T_tcp_tip).within_limits)
            except ValueError:
                return False

        if ok(1.0):
            return T_to
        lo, hi = 0.0, 1.0
        for _ in range(20):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        self.alignment_fraction = lo
        return at(lo)

    def _straight_wrist(self, p_tcp: np.ndarray) -> np.ndarray:
        """TCP pose at ``p_tcp`` (base frame) with the jaws along the shaft, which passes through the
        remote centre of motion at the base origin: reachable with a straight wrist (line 9)."""
        r = float(np.linalg.norm(p_tcp))
        T_tip = tip_pose_from_direction(p_tcp * (r - self.cfg.tool_reach) / r)
        T_tip_tcp = np.eye(4)
        T_tip_tcp[2, 3] = self.cfg.tool_reach
        return T_tip @ T_tip_tcp

    def start(self, ctx: ExecContext) -> None:
        self._enter("above", ctx)

    def _enter(self, phase: str, ctx: ExecContext) -> None:
        self.phase, self._t_phase, self._t_reached = phase, ctx.t, None
        if phase == "open":
            ctx.robot.jaw.open()
            self._move, self._T_goal = None, None
            return
        if self._goal_cache is None:
            self._goal_cache = self._goals(ctx)
        goals = self._goal_cache
        speed = self.cfg.descent_speed if phase == "descend" else self.cfg.approach_speed
        T_from = _Tool(ctx.robot, self.cfg.tool_reach).setpoint()
        self._T_goal = goals[phase]
        self._move = CartesianMove(T_from, self._T_goal, speed, self.cfg.angular_speed)

    def tick(self, ctx: ExecContext) -> tuple[str, str]:
        if self.phase == "open":
            self.moving = False
            if ctx.t - self._t_phase >= self.cfg.jaw_open_time:
                self._enter("descend", ctx)
            return "running", ""
        tool = _Tool(ctx.robot, self.cfg.tool_reach)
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
        err_p = float(np.linalg.norm(T_meas[:3, 3] - self._T_goal[:3, 3]))
        err_a = rotation_angle(T_meas[:3, :3], self._T_goal[:3, :3])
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
        ctx.robot.hold()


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
        T_cam_tool = np.linalg.inv(ctx.T_base_cam) @ _Tool(ctx.robot, self.cfg.tool_reach).setpoint()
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
        T_set = ctx.T_base_cam @ T_cam
        if _Tool(ctx.robot, self.cfg.tool_reach).servo(T_set) > self.cfg.clamp_tolerance:
            self.halt(ctx)
            return "failed", "retraction line leaves the robot's workspace"
        self.s = s
        self.moving = True
        return "running", ""

    def halt(self, ctx: ExecContext) -> None:
        """Stop now (``robot.hold()``) and resume later from where the tool actually is on the line."""
        ctx.robot.hold()
        self.moving = False
        self.halts += 1
        T_cam = np.linalg.inv(ctx.T_base_cam) @ _Tool(ctx.robot, self.cfg.tool_reach).measured()
        along = float((T_cam[:3, 3] - self.plan.T_cam_contact[:3, 3]) @ self.plan.direction_cam)
        self.s = float(np.clip(along, 0.0, self.s))


# ----------------------------------------------------------------------------- the gesture

def visible_figures(m: dict) -> tuple[Figure, ...]:
    """The visible-background metrics (paper 003 Fig. 12) as the console shows them (%, pp)."""
    out = []
    for part, name in (("whole", "whole image"), ("roi", "central ROI")):
        for when in ("before", "after"):
            k = f"visible_{when}_{part}"
            if k in m:
                out.append(Figure(label=f"visible background, {name}, {when}", value=100.0 * m[k], unit="%"))
        if f"gain_{part}_pp" in m:
            out.append(Figure(label=f"visible background gain, {name}", value=m[f"gain_{part}_pp"], unit="pp"))
    return tuple(out)


class RetractionGesture:
    """Paper 003's tissue retraction on the dVRK PSM (``psm1``), as a program the supervisor drives.

    Owns its model (the flap U-Net, ``model_path``, default ``models/flap_unet.pt``) and its
    settings: ``planner`` (:class:`~core.planning.retraction.RetractionConfig`, §II-E) and
    ``execution`` (:class:`ExecutionConfig`: speeds, tolerances).
    """

    name = "retraction"
    main_robot = "psm1"

    def __init__(self, *, model_path: str | Path | None = None, planner: RetractionConfig = RetractionConfig(),
                 execution: ExecutionConfig = ExecutionConfig()) -> None:
        from core.perception.flap import DEFAULT_MODEL_PATH, FlapModel

        self.model_path = Path(model_path) if model_path is not None else DEFAULT_MODEL_PATH
        self.model = FlapModel.load(self.model_path)
        self.planner, self.execution = planner, execution

    def versions(self) -> dict:
        """The flap U-Net's weights: path relative to the repository, sha256."""
        return {"flap_unet": model_version(self.model_path)}

    # jobs for the perception worker
    def _perceive(self, ctx: PerceiveContext) -> PerceptionResult:
        """Alg. 1 lines 1–8 on a fresh render, with the tissue-free reference of the same state."""
        frame = ctx.render()
        reference = ctx.render(tissue_free(ctx.state))
        return perceive(frame, self.model, self.planner, reference=reference)

    @staticmethod
    def _measure(ctx: PerceiveContext):
        return ctx.render(), ctx.render(tissue_free(ctx.state))

    def program(self, rig):
        """Alg. 1: perceive → propose (approach, retract) → approach → retract → visible background
        after (also after an abort, an emergency stop or a failed step: the tool stays where it is)."""
        res = yield Perceive(self._perceive, "perceiving: rendering the stereo pair, disparity, flap U-Net, planning")
        yield Record("detection", res.detection_data(), res.detection_images())
        if res.visible_before is not None:
            before = res.visible_before.as_dict("before")
            yield Metrics(before, figures=visible_figures(before))
        if res.plan is None:                                   # line 1: nothing to retract
            yield Record("message", {"message": res.message})
            return Outcome("nothing_detected", res.message)
        plan = res.plan
        proposed = steps(plan)
        yield Propose(plan, proposed, data={"timings_ms": res.timings_ms})
        try:
            outcome = Outcome("done", "retraction complete")
            for step in proposed:                              # approach (lines 9–13), retract (14–15)
                result = yield Run(step.id, executor_for(step, plan, self.execution))
                if not result.done:
                    outcome = Outcome("failed", f"step '{step.name}' failed: {result.reason}")
                    break
        except Interrupted as stop:
            outcome = Outcome(stop.outcome, stop.reason)
        if res.visible_before is None:                         # no ground truth: nothing to measure
            return outcome
        try:
            frame, reference = yield Perceive(self._measure, "measuring the visible background", phase="measuring")
        except Interrupted:
            return outcome
        except Exception as exc:  # noqa: BLE001 - the retraction's outcome stands without the after-figures
            yield Record("error", {"where": "metrics render", "error": repr(exc)})
            return outcome
        m = metrics_dict(res.visible_before, visible(frame, reference), res.visible_before_raw, visible(frame))
        yield Metrics(m, figures=visible_figures(m), images={"after_left": frame.left})
        return outcome


__all__ = ["RetractionGesture", "ExecutionConfig", "ExecContext", "PerceptionResult", "perceive", "visible",
           "tissue_free", "metrics_dict", "visible_figures", "steps", "executor_for", "ApproachExecutor",
           "RetractExecutor", "CartesianMove"]
