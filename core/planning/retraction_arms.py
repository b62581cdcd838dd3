"""Which PSM retracts: the arm whose instrument hides least of the view at the end (issue 16).

Paper 003 measures the visible background on the endoscope's own image, so the instrument hides
the background like the tissue does, and it notes that "the placement of the PSM with respect to
the scene may influence the effectiveness of the retraction" (§III-B). On a dVRK with two PSMs
entering from either side the planner can choose. Before anything moves it predicts, for each
arm, from the kinematics and the camera model only:

1. the tool poses the executor will command (:func:`tool_goals`, the same code the
   :class:`~core.tasks.retraction.ApproachExecutor` runs): above the approach point with a straight
   wrist (Alg. 1 line 9), aligned with the camera's z (line 10) in the plan's own orientation —
   the open jaws spread across the retraction direction, a wide front that pushes the flap's edge
   with the instrument's side (§II-E: "mobilised by using the rounded side of the instrument") and
   never lands a jaw on it — or, where the joint limits forbid that, pointed by the wrist pitch
   alone as far as they allow (:func:`pitch_roll`, bisection :func:`reachable_alignment`),
   lowered to the contact point (line 13), then moved along the retraction line (line 15);
2. whether those poses are reachable within the joint limits (the approach goals and samples along
   the line, closed-form IK);
3. the instrument at the final pose, projected into the left image (:func:`tool_silhouette`: the
   shaft, housing, clevis and the two open jaws as convex solids, each the convex hull of its
   projected outline — exact for a convex solid in front of the camera);
4. the flap at the end, to first order: the mask translated with its edge (GP) carried to the
   tool's final position (:func:`predicted_flap_after`) — the flap slides out of the view;

and so the predicted visible background at the end, whole image and central ROI (paper 003
Fig. 12), tool counted. :func:`choose_arm` takes the reachable arm with the largest predicted
whole + ROI visible fraction (ties within ``tie`` go to the first arm, psm1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from core.geometry.camera import StereoCameraModel
from core.metrics.visibility import central_roi
from core.robots.psm import JAW_LENGTH, PITCH_TO_YAW, SHAFT_RADIUS, PSMKinematics, tip_pose_from_direction

#: the jaws' opening while retracting (the approach opens them, Alg. 1 line 11): 60°
OPEN_JAW = float(np.radians(60.0))
#: the instrument's parts (Large Needle Driver, as the simulator draws it): on DH frame 3 the shaft
#: (a cylinder of SHAFT_RADIUS, 0.35 m long, ending 8 mm before the wrist), on frame 4 the housing,
#: on frame 5 the clevis (across, along x), on frame 6 the jaws (boxes, opened ∓ jaw/2 about z)
SHAFT_LENGTH = 0.35
_D4 = 0.4162
_JAW_HALF = (0.0011, JAW_LENGTH / 2, 0.0018)


@dataclass(frozen=True, kw_only=True)
class ArmModel:
    """What the planner knows of one PSM before it moves: its kinematics, its estimated
    registration ``T_cam_base`` (camera ← base, the hand-eye calibration it plans with), its
    measured joints ``q`` and the reach (m) from the tip frame to the point the plan places."""

    name: str
    T_cam_base: np.ndarray
    q: np.ndarray
    kin: PSMKinematics = field(default_factory=PSMKinematics)
    reach: float = JAW_LENGTH

    def __post_init__(self) -> None:
        T = np.array(self.T_cam_base, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"{self.name}: T_cam_base must be a finite 4×4 pose")
        q = np.array(self.q, dtype=float).reshape(-1)
        if q.shape != (6,) or not np.isfinite(q).all():
            raise ValueError(f"{self.name}: q must be 6 finite joint positions")
        object.__setattr__(self, "T_cam_base", T)
        object.__setattr__(self, "q", q)

    @property
    def T_base_cam(self) -> np.ndarray:
        return np.linalg.inv(self.T_cam_base)


@dataclass(frozen=True, kw_only=True)
class ToolGoals:
    """The executor's goals for one arm, TCP poses in the arm's base frame (m): ``above`` (straight
    wrist), ``align`` (as close to the camera's z as reachable; ``alignment_fraction`` of the way),
    ``descend`` (the contact point, aligned); ``jaws_across``: aligned in the plan's orientation
    (the jaws spread across the retraction direction)."""

    above: np.ndarray
    align: np.ndarray
    descend: np.ndarray
    alignment_fraction: float
    jaws_across: bool = False


@dataclass(frozen=True, kw_only=True)
class ArmPrediction:
    """One arm's predicted end of the retraction (fractions in [0, 1]; None where unreachable).

    q_final: joints at the final pose; tool_mask: the instrument's silhouette in the left image
    there (H×W bool); tool_fraction / tool_roi_fraction: the image / ROI share it covers;
    visible_whole / visible_roi: predicted visible background at the end, tool counted.
    """

    arm: str
    reachable: bool
    reason: str = ""
    q_final: np.ndarray | None = None
    tool_mask: np.ndarray | None = None
    tool_fraction: float | None = None
    tool_roi_fraction: float | None = None
    visible_whole: float | None = None
    visible_roi: float | None = None
    alignment_fraction: float | None = None
    jaws_across: bool | None = None

    @property
    def score(self) -> float:
        return -np.inf if not self.reachable else float(self.visible_whole + self.visible_roi)

    def to_dict(self) -> dict:
        def r(x):
            return None if x is None else round(float(x), 6)

        return {"arm": self.arm, "reachable": self.reachable, "reason": self.reason,
                "q_final": None if self.q_final is None else np.round(self.q_final, 6).tolist(),
                "tool_fraction": r(self.tool_fraction), "tool_roi_fraction": r(self.tool_roi_fraction),
                "visible_whole": r(self.visible_whole), "visible_roi": r(self.visible_roi),
                "alignment_fraction": r(self.alignment_fraction), "jaws_across": self.jaws_across}


@dataclass(frozen=True, kw_only=True)
class ArmChoice:
    """The arm the plan uses, every arm's prediction, and why (for the surgeon)."""

    arm: str
    predictions: tuple[ArmPrediction, ...]
    reason: str
    flap_after: np.ndarray | None = None   # the predicted flap at the end (H×W bool)

    def prediction(self, arm: str | None = None) -> ArmPrediction:
        arm = self.arm if arm is None else arm
        return next(p for p in self.predictions if p.arm == arm)

    def to_dict(self) -> dict:
        return {"arm": self.arm, "reason": self.reason, "predictions": [p.to_dict() for p in self.predictions]}


# ----------------------------------------------------------------------------- the executor's goals

def _T_tcp_tip(reach: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = -reach
    return T


def straight_wrist(p_tcp: np.ndarray, reach: float) -> np.ndarray:
    """TCP pose at ``p_tcp`` (base frame) with the jaws along the shaft, which passes through the
    remote centre of motion at the base origin: reachable with a straight wrist (Alg. 1 line 9)."""
    r = float(np.linalg.norm(p_tcp))
    T_tip = tip_pose_from_direction(p_tcp * (r - reach) / r)
    T_tip_tcp = np.eye(4)
    T_tip_tcp[2, 3] = reach
    return T_tip @ T_tip_tcp


def pitch_roll(kin, q_now: np.ndarray, T_tcp: np.ndarray, reach: float) -> np.ndarray:
    """Among the rolls about the jaws' axis, the one that aligns with the wrist pitch alone (PSM
    wrist yaw q6 nearest 0, then the least roll change from ``q_now``): a 2-DOF pointing, tried on
    a 5° grid."""
    T_tcp_tip = _T_tcp_tip(reach)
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


def reachable_alignment(kin, T_from: np.ndarray, T_to: np.ndarray, reach: float) -> tuple[np.ndarray, float]:
    """Alg. 1 line 10, align(Z): rotate from the straight wrist ``T_from`` toward ``T_to`` as far as
    the joint limits allow (bisection on the slerp fraction, checked with the closed-form IK).
    Returns the pose and the fraction of the way reached."""
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_from[:3, :3], T_to[:3, :3]])))
    T_tcp_tip = _T_tcp_tip(reach)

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
        return T_to, 1.0
    lo, hi = 0.0, 1.0
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return at(lo), lo


def _within_limits(kin, T_tcps, reach: float) -> bool:
    T_tcp_tip = _T_tcp_tip(reach)
    try:
        return all(kin.solve(T @ T_tcp_tip).within_limits for T in T_tcps)
    except ValueError:
        return False


def tool_goals(kin, q_now: np.ndarray, T_base_cam: np.ndarray, T_cam_approach: np.ndarray,
               T_cam_contact: np.ndarray, reach: float, T_cam_final: np.ndarray | None = None) -> ToolGoals:
    """The approach's goals (Alg. 1 lines 9–13) for an arm with kinematics ``kin`` at ``q_now``
    whose estimated camera pose in its base frame is ``T_base_cam`` (``kin`` None: a robot without
    closed-form IK, aligned with the camera's z at once)."""
    T_above = T_base_cam @ T_cam_approach
    T_straight = straight_wrist(T_above[:3, 3], reach)
    if kin is not None and hasattr(kin, "solve"):
        ends = [T_above, T_base_cam @ T_cam_contact] + ([] if T_cam_final is None else [T_base_cam @ T_cam_final])
        if _within_limits(kin, ends, reach):          # the plan's orientation: jaws across the push
            T_descend = T_base_cam @ T_cam_contact
            return ToolGoals(above=T_straight, align=T_above, descend=T_descend, alignment_fraction=1.0,
                             jaws_across=True)
    # the smallest rotation taking the jaws' axis onto the camera's z (no roll about it)
    z_s, z_c = T_straight[:3, 2], T_above[:3, 2]
    axis = np.cross(z_s, z_c)
    angle = float(np.arctan2(np.linalg.norm(axis), z_s @ z_c))
    R_min = Rotation.from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * angle).as_matrix()
    T_cam_z = T_above.copy()
    T_cam_z[:3, :3] = R_min @ T_straight[:3, :3]
    if kin is None or not hasattr(kin, "solve"):
        T_align, frac = T_cam_z, 1.0
    else:
        T_cam_z = pitch_roll(kin, np.asarray(q_now, dtype=float), T_cam_z, reach)
        T_align, frac = reachable_alignment(kin, T_straight, T_cam_z, reach)
    T_descend = T_base_cam @ T_cam_contact
    T_descend[:3, :3] = T_align[:3, :3]
    return ToolGoals(above=T_straight, align=T_align, descend=T_descend, alignment_fraction=frac)


# ----------------------------------------------------------------------------- the instrument in the image

def _cylinder_points(T: np.ndarray, radius: float, z0: float, z1: float, n: int = 20) -> np.ndarray:
    """Points on the two end circles of a cylinder along z of frame ``T`` (from z0 to z1)."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    pts = np.concatenate([np.c_[ring, np.full(n, z0)], np.c_[ring, np.full(n, z1)]])
    return pts @ T[:3, :3].T + T[:3, 3]


def _box_points(T: np.ndarray, half: tuple[float, float, float], centre: tuple[float, float, float]) -> np.ndarray:
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    pts = s * np.asarray(half) + np.asarray(centre)
    return pts @ T[:3, :3].T + T[:3, 3]


def instrument_parts(T_cam_base: np.ndarray, q: np.ndarray, jaw: float = OPEN_JAW,
                     piece: float = 0.01) -> list[np.ndarray]:
    """The instrument at joints ``q`` as convex pieces (each an N×3 point set, left camera frame, m):
    the shaft cut into ``piece``-long cylinders, the housing, the clevis and the two jaws."""
    F = [T_cam_base @ T for T in PSMKinematics().chain.frames(np.asarray(q, dtype=float))]
    z_end = _D4 - 0.008
    cuts = np.append(np.arange(z_end - SHAFT_LENGTH, z_end, piece), z_end)
    a = np.linspace(0.0, 2 * np.pi, 20, endpoint=False)
    ring = np.stack([SHAFT_RADIUS * np.cos(a), SHAFT_RADIUS * np.sin(a)], axis=1)
    rings = np.concatenate([np.broadcast_to(ring, (len(cuts), 20, 2)),
                            np.broadcast_to(cuts[:, None, None], (len(cuts), 20, 1))], axis=2)
    rings = rings @ F[2][:3, :3].T + F[2][:3, 3]                      # (cuts, 20, 3), camera frame
    parts = [np.concatenate([rings[k], rings[k + 1]]) for k in range(len(cuts) - 1)]
    parts.append(_cylinder_points(F[3], SHAFT_RADIUS, -0.008, 0.0))
    rot_y90 = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    T_clevis = F[4].copy()
    T_clevis[:3, 3] = (F[4] @ np.array([PITCH_TO_YAW / 2, 0.0, 0.0, 1.0]))[:3]
    T_clevis = T_clevis @ rot_y90
    half_len = (PITCH_TO_YAW + 0.003) / 2
    parts.append(_cylinder_points(T_clevis, 0.0022, -half_len, half_len))
    for sign in (-1.0, 1.0):
        c, s = np.cos(sign * jaw / 2), np.sin(sign * jaw / 2)
        Rz = np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        parts.append(_box_points(F[5] @ Rz, _JAW_HALF, (-sign * _JAW_HALF[0], _JAW_HALF[1], 0.0)))
    return parts


def tool_silhouette(camera: StereoCameraModel, T_cam_base: np.ndarray, q: np.ndarray, jaw: float = OPEN_JAW,
                    near: float = 0.01) -> np.ndarray:
    """The instrument at joints ``q`` as it will appear in the left image (H×W bool): each convex
    piece of :func:`instrument_parts` in front of ``near`` (m) filled as the convex hull of its
    projected points; pieces that fall wholly outside the image (with a margin) are skipped."""
    h, w = camera.height, camera.width
    mask = np.zeros((h, w), np.uint8)
    margin = max(w, h)
    for pts in instrument_parts(T_cam_base, q, jaw):
        if (pts[:, 2] < near).any():
            continue
        uv = camera.project(pts)
        if (uv[:, 0].max() < -margin or uv[:, 0].min() > w + margin
                or uv[:, 1].max() < -margin or uv[:, 1].min() > h + margin):
            continue
        hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def instruments_in_view(arms, camera: StereoCameraModel, jaw: float = OPEN_JAW) -> np.ndarray:
    """Where the arms' instruments are in the left image now (H×W bool): the union of each arm's
    :func:`tool_silhouette` at its measured joints ``arm.q`` through its registration
    ``arm.T_cam_base`` — the prediction the arm choice makes, at the present pose; the jaws drawn
    ``jaw`` open (the widest the retraction opens them). What the flap detector sets aside
    (:meth:`core.perception.flap.FlapModel.regions`)."""
    mask = np.zeros((camera.height, camera.width), dtype=bool)
    for arm in arms:
        mask |= tool_silhouette(camera, arm.T_cam_base, arm.q, jaw)
    return mask


def predicted_flap_after(flap_mask: np.ndarray, GP: np.ndarray, final_px: np.ndarray) -> np.ndarray:
    """First-order flap at the end of the retraction: the mask translated by ``final_px − GP`` (its
    edge carried to where the tool stops), what leaves the image gone (H×W bool)."""
    du, dv = (float(x) for x in np.asarray(final_px, float) - np.asarray(GP, float))
    M = np.float32([[1.0, 0.0, du], [0.0, 1.0, dv]])
    h, w = flap_mask.shape
    moved = cv2.warpAffine(flap_mask.astype(np.uint8), M, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)
    return moved.astype(bool)


def _visible(occluded: np.ndarray) -> tuple[float, float]:
    rows, cols = central_roi(*occluded.shape)
    return float(1.0 - occluded.mean()), float(1.0 - occluded[rows, cols].mean())


# ----------------------------------------------------------------------------- prediction and choice

def _reach_check(arm: ArmModel, goals: ToolGoals, T_base_cam: np.ndarray, T_cam_contact: np.ndarray,
                 T_cam_final: np.ndarray, samples: int) -> tuple[np.ndarray | None, str]:
    """Joints at the final pose, or None and why not: the approach goals and ``samples`` points
    along the retraction line must be within the joint limits (closed-form IK)."""
    T_tcp_tip = _T_tcp_tip(arm.reach)
    for phase in ("above", "align", "descend"):
        try:
            sol = arm.kin.solve(getattr(goals, phase) @ T_tcp_tip)
        except ValueError as e:
            return None, f"{phase}: {e}"
        if not sol.within_limits:
            return None, f"{phase}: outside the joint limits"
    R = goals.descend[:3, :3]
    p0 = (T_base_cam @ T_cam_contact)[:3, 3]
    p1 = (T_base_cam @ T_cam_final)[:3, 3]
    q = None
    for s in np.linspace(0.0, 1.0, samples):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, (1 - s) * p0 + s * p1
        try:
            sol = arm.kin.solve(T @ T_tcp_tip)
        except ValueError as e:
            return None, f"retraction line: {e}"
        if not sol.within_limits:
            return None, f"retraction line leaves the joint limits {100 * s:.0f} % of the way"
        q = sol.q
    return q, ""


def predict_arm(arm: ArmModel, plan, camera: StereoCameraModel, flap_after: np.ndarray | None = None,
                samples: int = 6) -> ArmPrediction:
    """The end of ``plan`` (a :class:`~core.planning.retraction.RetractionPlan`) done by ``arm``,
    predicted from kinematics and camera model alone (see module docstring)."""
    T_base_cam = arm.T_base_cam
    try:
        goals = tool_goals(arm.kin, arm.q, T_base_cam, plan.T_cam_approach, plan.T_cam_contact, arm.reach,
                           plan.T_cam_final)
    except ValueError as e:
        return ArmPrediction(arm=arm.name, reachable=False, reason=str(e))
    q, why = _reach_check(arm, goals, T_base_cam, plan.T_cam_contact, plan.T_cam_final, samples)
    if q is None:
        return ArmPrediction(arm=arm.name, reachable=False, reason=why, alignment_fraction=goals.alignment_fraction)
    tool = tool_silhouette(camera, arm.T_cam_base, q)
    flap = predicted_flap_after(plan.flap_mask, plan.GP, plan.final_px) if flap_after is None else flap_after
    whole, roi = _visible(flap | tool)
    rows, cols = central_roi(*tool.shape)
    return ArmPrediction(arm=arm.name, reachable=True, q_final=q, tool_mask=tool, tool_fraction=float(tool.mean()),
                         tool_roi_fraction=float(tool[rows, cols].mean()), visible_whole=whole, visible_roi=roi,
                         alignment_fraction=goals.alignment_fraction, jaws_across=goals.jaws_across)


def choose_arm(arms: list[ArmModel] | tuple[ArmModel, ...], plan, camera: StereoCameraModel,
               tie: float = 0.005) -> ArmChoice | str:
    """The reachable arm that leaves the most background (whole + ROI) visible at the end of
    ``plan``; ties within ``tie`` go to the earlier arm. A string says why none can (no arm given,
    none reachable)."""
    if not arms:
        return "no PSM to retract with"
    flap_after = predicted_flap_after(plan.flap_mask, plan.GP, plan.final_px)
    preds = tuple(predict_arm(a, plan, camera, flap_after) for a in arms)
    ok = [p for p in preds if p.reachable]
    if not ok:
        return "no PSM can reach the planned retraction: " + "; ".join(f"{p.arm}: {p.reason}" for p in preds)
    best = ok[0]
    for p in ok[1:]:
        if p.score > best.score + 2 * tie:
            best = p
    others = [p for p in preds if p.arm != best.arm]
    if not others:
        reason = f"{best.arm}: the only PSM"
    else:
        parts = []
        for o in others:
            if not o.reachable:
                parts.append(f"{o.arm} cannot reach it ({o.reason})")
            else:
                parts.append(f"{o.arm} would leave {100 * o.visible_whole:.0f} % / {100 * o.visible_roi:.0f} % "
                             f"(whole / ROI) visible, its instrument covering {100 * o.tool_roi_fraction:.0f} % "
                             "of the ROI")
        reason = (f"{best.arm} leaves {100 * best.visible_whole:.0f} % / {100 * best.visible_roi:.0f} % "
                  f"(whole / ROI) visible at the end, its instrument covering {100 * best.tool_roi_fraction:.0f} % "
                  "of the ROI; " + "; ".join(parts))
    return ArmChoice(arm=best.arm, predictions=preds, reason=reason, flap_after=flap_after)


__all__ = ["ArmModel", "ArmPrediction", "ArmChoice", "ToolGoals", "tool_goals", "straight_wrist", "pitch_roll",
           "reachable_alignment", "instrument_parts", "tool_silhouette", "instruments_in_view", "predicted_flap_after",
           "predict_arm", "choose_arm", "OPEN_JAW"]
