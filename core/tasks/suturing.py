"""Autonomous bimanual suturing on a Raven pair as a supervised gesture — paper 001, Fig. 7 and 9
(:class:`SuturingGesture`, task ``suturing``).

```
session start   tissue markers + wound → γ, I_d, O_d, E_i, E_o, S   Perceive(tissue) (§II-E.2)
                surgeon: deep or point suture (ξ presets, §III-B.2)  AskInput("choice")
                close the inserting jaws on the needle               Run "grasp-needle" (acknowledge)
                ten sample poses of both arms, markers seen          Run "register-i" (automatic) + Perceive
                → ᶜT_B per arm (eq. 4–7), ᴳʳT_NC (eq. 8–10)
                surgeon: number of throws                            AskInput("choice")
per throw k     tissue → planner (eq. 1–3) → plan + view             Perceive(tissue), Propose
 (II)           approach, enter perpendicularly                      Run "enter-k" (acknowledge)
 (III)          stitch along the fixed-centre path, vision servo     Run "stitch-k" (hold to run)
 (IV)           extracting arm approaches, grasps (tip kept visible) Run "regrasp-k" (acknowledge)
                ᴳʳT_NC of the extracting arm (eq. 8–10)              Perceive(tip)
 (V)            extract along the circle, lift                       Run "extract-k" (acknowledge)
 (VII)          hand off to the inserting arm, ᴳʳT_NC again          Run "handoff-k" (acknowledge), Perceive
                e_in, e_out, β_in, β_out, d_h, s_n (eq. 16–17)       Record("throw"), Metrics
```

The vision-based controller (Fig. 4, eq. 11–13) is look-then-move: at each waypoint the arm is
commanded, a stereo pair is rendered and measured on the perception worker
(:attr:`ExecContext.submit`), the grasper markers give ᶜT_Gr (eq. 14) through the Kalman filter
(eq. 15), mapped into the base frame with the *registered* ᶜT_B, and eq. 13 gives the next joint
command from the encoders' q̂; a waypoint is done when the grasper is within tolerance (its count
of eq. 13 steps is the vision iteration count). With ``controller="kinematic"`` the same
waypoints are commanded by inverse kinematics through the robot's nominal registration, with no
vision in the loop (the benchmark's baseline). The simulator's truth never reaches the
controller: the gesture reads only rendered frames, encoders, the robots' nominal registrations
and the grasp sensor ``rig.needle_holder()``.

Needle frame NC (§II-E.1): x toward the tip, z = z_Gr (the marker face's normal, toward the
camera), the body trailing at negative angles about z_NC. The planner's fixed-centre path (its
needle frame has z = z_S and the tip turning clockwise about z_S) therefore carries NC with
z_NC = −z_S; the entry side is chosen so that z_S points away from the camera (the markers face
it through the stitch).

Faults the surgeon sees (each halts the arms, fails the step with its reason and is an event
``suture_fault``): the needle slipping from the grasper, the markers occluded longer than the
filter's bridge, a target outside an arm's workspace (found when the plan is made), the vision
correction diverging or not converging.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from core.geometry.registration import register_needle_to_grasper
from core.geometry.se3 import inv_T, make_T, rotation_angle, transform_points
from core.metrics.suture import measure_suture
from core.perception.needle_pose import (
    GrasperGeometry,
    TrackerConfig,
    TrackerState,
    measure_graspers,
    track,
)
from core.perception.stereo_markers import YELLOW, stereo_points, to_hsv
from core.planning.needle_path import (
    CTX,
    XI_DEEP,
    XI_POINT,
    InfeasiblePlan,
    Needle,
    NeedlePlan,
    TissueGeometry,
    plan_fixed,
    plan_through,
)
from core.robots.raven import pose_error, vision_servo_step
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
from core.tasks.steps import Step, StepKind
from core.tasks.view import Arrow, Figure, Frame, PlanView, Point, Polyline

#: the surgeon's presets (paper §III-B.2): ξ favouring the depth, or the entry/exit points
PRESETS: dict[str, np.ndarray] = {"deep": XI_DEEP, "point": XI_POINT}
#: NC of the planner's path (z = z_S) → the needle frame of the grasper (z_NC = −z_S)
R_FLIP = np.diag([1.0, -1.0, -1.0])
#: Gr in the end-effector frame E when the robot does not give its own ``T_E_Gr`` (our mount):
#: the grasper 6 mm out along the jaws (x_E), its marker face's normal z_Gr back along them (−x_E)
#: and x_Gr along the jaw axis z_E, so that the needle plane is normal to the jaws and tool roll
#: turns the needle about its centre
T_E_GR_DEFAULT = make_T(np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]), [0.006, 0.0, 0.0])
CONTROLLERS = ("vision", "kinematic")
#: a throw's steps, in order (Fig. 7: II approach and enter, III stitch, IV regrasp, V extract, VII hand-off)
THROW_STEPS = ("enter", "stitch", "regrasp", "extract", "handoff")
#: the Raven large needle driver's shaft radius (8.4 mm shaft): it can hide its own grasper's markers
SHAFT_RADIUS = 0.0042
WRIST_LENGTH, WRIST_RADIUS = 0.013, 0.0025       # the rig's wrist clevis (core.sim.suture_bodies.arm_visuals)


def preset_xi(name: Any) -> np.ndarray:
    """ξ of a preset name; ValueError naming the presets for anything else."""
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"unknown suture preset {name!r}: choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


def parse_throws(value: Any, n_max: int) -> int:
    """The number of throws, 1 … ``n_max`` (the marked entry/exit pairs); ValueError saying why not."""
    try:
        n = int(str(value).strip())
    except (TypeError, ValueError):
        raise ValueError(f"the number of throws is a whole number, got {value!r}") from None
    if n < 1:
        raise ValueError(f"{n} throws: at least one throw is needed")
    if n > n_max:
        raise ValueError(f"{n} throws: the tissue marks only {n_max} entry/exit pair{'s' if n_max != 1 else ''} "
                         f"(I_d, O_d) along the wound; choose 1–{n_max}")
    return n


# ----------------------------------------------------------------------------- settings

@dataclass(frozen=True, kw_only=True)
class SuturingConfig:
    """Settings of the gesture (m, rad, s).

    Registration: ``registration_samples`` poses within ``sample_translation`` / ``sample_rotation``
    of the arm's start pose when both cameras see it (``view_margin_px``), else of a centre
    ``registration_height`` above the first stitch moved ``registration_offset`` (inserting,
    extracting arm) along x_S; the held needle is first lifted ``lift_first`` off the tissue.
    Motion: joints stream at ``joint_speed`` (rad/s; m/s on the insertion); one eq. 13 step moves
    no joint by more than ``max_step`` (the whole Δq* scaled down); a plan whose waypoints come within
    ``limit_margin`` of a joint limit (encoder coordinates, through the registered offsets) is replaced
    or refused — the correction needs room for what the registration leaves: on the rig the fitted wrist
    offset is within 2.5° of the truth, the backlash ±1° (wrist 4°; roll and grasp 5.7°, their offsets
    trade against each other near the wrist's ±90°); ``min_expose_length``: the least needle out of the
    exit a regrasp may have, ``longer_stitch_steps``: how many ``step_angle`` past the planned stitch end
    a plan may go (see :func:`make_throw_plan`); a waypoint is reached
    when the encoders are within ``reach_tolerance`` of the command (or ``reach_timeout`` after
    it), then ``settle`` s pass before the frame is taken. Vision servo: converged within
    ``position_tolerance`` and ``angle_tolerance``; at most ``max_iterations`` eq. 13 steps per
    waypoint (then accepted within 3× the tolerance, else a fault) — a carried needle whose holder's
    markers are seen also within ``centre_tolerance`` at its centre (0: not checked); an error growing by
    ``diverge_factor`` twice in a row (and above 3× the tolerance) is divergence. Path: tip
    waypoints every ``step_angle``; the approach ends ``approach_angle`` before the entry, raised to one of
    ``approach_heights`` above the tissue model, carried there in the joints keeping the needle
    ``approach_clearance`` above it, and lowered (straight moves in steps of ``approach_straight_step``);
    ``grasp_standoff`` before a grasp (the extracting arm parks ``park_distance`` out from its grasp
    while the inserting arm enters and stitches); the stitch goes on past the plan's hand-off angle until
    ``expose_length`` of needle is out (a grasp with the tip in view) while the inserting grasper
    keeps ``clear_length`` from the entry; extraction goes ``extract_margin`` past the rear end
    leaving O_a, then lifts ``lift``; the hand-off is where the throw began, or on the way from there
    to ``handoff_height`` above the planned centre where the camera sees both graspers. The extracting
    grasp prefers ψ whose markers stay ``marker_clearance`` above the tissue model and in view.
    ``bridge``: how long the filter may carry an arm's pose without its markers (s); past it, the
    encoders may carry it while the arm turned ≤ ``blind_rotation`` and moved ≤ ``blind_translation``
    since (``refit``: the base and joint offsets refitted on every settled frame when the markers are
    lost). ``servo_gain``: eq. 13's gain after a waypoint's first step. ``grasp_wait``: how long a
    grasp may take to show in the grasp sensor. ``handoff_clearance``: both graspers above the tissue.
    ``controller``: "vision" (eq. 11–13) or "kinematic" (inverse kinematics through the robots' nominal
    registration, no vision in the loop); ``kinematic_steps``: throw steps (of :data:`THROW_STEPS`) run
    by the kinematic controller in a vision session — the benchmark's kinematic baseline along the
    vision run's own approach (``("stitch",)``).
    """

    registration_samples: int = 10
    registration_height: float = 0.035
    lift_first: float = 0.012
    view_margin_px: float = 60.0
    registration_offset: tuple[float, float] = (0.0, -0.03)
    sample_translation: float = 0.005
    sample_rotation: float = np.radians(8.0)
    joint_speed: tuple[float, ...] = (0.2, 0.2, 0.015, 1.0, 1.0, 1.0)
    max_step: tuple[float, ...] = (0.4, 0.4, 0.02, 1.0, 1.0, 1.0)
    limit_margin: tuple[float, ...] = (0.05, 0.05, 0.005, 0.1, 0.07, 0.1)
    reach_tolerance: float = 1e-4
    reach_timeout: float = 1.0
    settle: float = 0.05
    jaw_time: float = 0.3
    position_tolerance: float = 0.0006
    angle_tolerance: float = np.radians(2.0)
    centre_tolerance: float = 0.0
    max_iterations: int = 20
    diverge_factor: float = 1.5
    step_angle: float = np.radians(4.0)
    approach_angle: float = np.radians(15.0)
    approach_steps: int = 6
    approach_heights: tuple[float, ...] = (0.006, 0.012, 0.02)
    approach_clearance: float = 0.003
    approach_straight_step: float = 0.004
    grasp_standoff: float = 0.008
    park_distance: float = 0.025
    handoff_height: float = 0.012
    marker_clearance: float = 0.001
    extract_margin: float = np.radians(10.0)
    lift: float = 0.01
    expose_length: float = 0.016
    min_expose_length: float = 0.011
    longer_stitch_steps: int = 4
    clear_length: float = 0.005
    servo_gain: float = 0.6
    handoff_clearance: float = 0.002
    refit: bool = True
    grasp_wait: float = 1.0
    bridge: float = 0.35
    blind_rotation: float = np.radians(60.0)
    blind_translation: float = 0.015
    tip_frames: int = 3
    tip_gate: float = 0.005
    blind_tip: bool = True
    controller: str = "vision"
    kinematic_steps: tuple[str, ...] = ()
    needle: Needle = CTX
    h_ti: float = 2e-3
    l_ins: float = 4e-3
    tracker: TrackerConfig = TrackerConfig(accel_sigma=2.0, window=1)
    grasper: GrasperGeometry = GrasperGeometry()

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if not set(self.kinematic_steps) <= set(THROW_STEPS):
            raise ValueError(f"kinematic_steps must be among {THROW_STEPS}, got {self.kinematic_steps!r}")
        if self.registration_samples < 3:
            raise ValueError(f"the registration needs at least 3 samples, got {self.registration_samples}")
        if len(self.joint_speed) != 6 or min(self.joint_speed) <= 0:
            raise ValueError("joint_speed is 6 positive speeds")
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be at least 1")


# ----------------------------------------------------------------------------- robot adapters

def _q6(robot: Any) -> np.ndarray:
    """The encoders' 6-DoF joint estimate q̂ (θ₁, θ₂, d₃, θ₄, θ₅, θ₆ = mean jaw angle)."""
    q = np.asarray(robot.measured_jp(), dtype=float).reshape(-1)
    return q[:6].copy() if len(q) == 6 else np.r_[q[:5], 0.5 * (q[5] + q[6])]


def _servo(robot: Any, q6: np.ndarray) -> None:
    """Stream a 6-DoF command; a 7-joint robot keeps its jaw opening as measured."""
    n = len(np.asarray(robot.measured_jp()).reshape(-1))
    if n == 6:
        robot.servo_jp(np.asarray(q6, dtype=float))
    else:
        g = np.asarray(robot.measured_jp(), dtype=float).reshape(-1)
        o = g[5] - g[6]
        robot.servo_jp(np.r_[q6[:5], q6[5] + o / 2, q6[5] - o / 2])


def _jaw(robot: Any, action: str) -> None:
    if hasattr(robot, f"jaw_{action}"):
        getattr(robot, f"jaw_{action}")()
    else:
        getattr(robot.jaw, action)()


def _T_E_Gr(robot: Any) -> np.ndarray:
    T = getattr(robot, "T_E_Gr", None)
    return T_E_GR_DEFAULT if T is None else np.asarray(T, dtype=float)



def _motion_t(ctx: ExecContext) -> float:
    """The clock the robots' motion runs on (s): the rig's (simulated) time where it has one, else
    the session's. The console's session clock is the wall's, and on a loaded CPU a tick comes
    late while the simulator still steps one control period per tick: timed by the wall, the jaws
    "closed" before they reached the needle and a move "settled" short of its target (a live
    grasp-needle step failed with the needle "held by nobody"). Marker tracking keeps ``ctx.t``."""
    t = getattr(ctx.rig, "time", None)
    return float(t) if t is not None else float(ctx.t)

def _holder(rig: Any) -> str | None | bool:
    """Who holds the needle by the rig's grasp sensor; False when the rig has none."""
    f = getattr(rig, "needle_holder", None)
    return f() if callable(f) else False


def tilt_to_normal(T_Gr_NC: np.ndarray, z_target: np.ndarray, p_slot: np.ndarray, r: float) -> np.ndarray:
    """``T_Gr_NC`` turned about the chord from its needle point nearest ``p_slot`` (where the jaws hold
    it) to its tip, by the angle that brings its plane normal nearest ``z_target``: the two points eq. 10
    pins down stay, the plane's tilt about them comes from elsewhere. Eq. 10 takes the needle plane for
    the grasper's, which the grasp need not give (the rig captures within 25°); eq. 8 through the other
    grasper gives the plane from that grasper's pose (used for the extracting arm's grasp)."""
    T = np.asarray(T_Gr_NC, dtype=float)
    ang = np.linspace(-np.pi, 0.0, 181)
    P = transform_points(T, r * np.column_stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)]))
    p_g = P[int(np.argmin(np.linalg.norm(P - p_slot, axis=1)))]
    p_tip = transform_points(T, np.array([[r, 0.0, 0.0]]))[0]
    u = p_tip - p_g
    if np.linalg.norm(u) < 1e-6:
        return T
    u /= np.linalg.norm(u)
    za = T[:3, 2] - (T[:3, 2] @ u) * u
    zb = np.asarray(z_target, dtype=float) * np.sign(float(T[:3, 2] @ z_target) or 1.0)
    zb = zb - (zb @ u) * u
    if np.linalg.norm(za) < 1e-9 or np.linalg.norm(zb) < 1e-9:
        return T
    theta = float(np.arctan2(np.cross(za, zb) @ u, za @ zb))
    R = Rotation.from_rotvec(theta * u).as_matrix()
    return make_T(R, p_tip - R @ p_tip) @ T


def T_Gr_NC_at(psi: float, geometry: GrasperGeometry) -> np.ndarray:
    """ᴳʳT_NC of a grasp at needle angle ψ (about z_NC from the tip): the slot x = d_x + r_n on x_Gr
    lies on the needle (eq. 10a's offsets, NC z = Gr z)."""
    return make_T(Rotation.from_euler("z", -psi).as_matrix(), [geometry.d_x, 0.0, -geometry.d_z])


def interpolate_pose(T0: np.ndarray, T1: np.ndarray, n: int) -> list[np.ndarray]:
    """``n`` poses from T0 (excluded) to T1 (included): linear position, slerp orientation."""
    R = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    sl = Slerp([0.0, 1.0], R)
    out = []
    for s in np.linspace(0.0, 1.0, n + 1)[1:]:
        out.append(make_T(sl(s).as_matrix(), (1 - s) * T0[:3, 3] + s * T1[:3, 3]))
    return out


# ----------------------------------------------------------------------------- registration with joint offsets

class OffsetArm:
    """A robot's kinematics seen through its encoders: the joints the cables really give are the
    encoders' q̂ plus constant ``offset`` (the cable model's encoder offset and pretension stretch,
    estimated by :func:`register_base_and_offsets`). ``fk``/``jacobian``/``ik`` take and return
    encoder coordinates (what ``servo_jp`` commands); ``clamp`` and the limits stay the robot's.

    The joint limits are on the encoder side, as on a real Raven (its software limits are checked
    on the joint positions computed from the motor encoders, which is all the controller knows;
    the tool's mechanical stops lie beyond them): ``ik`` solves for the true joints q̂ + δq within
    the limits shifted by δq, i.e. encoder joints within the robot's limits — not within both."""

    def __init__(self, arm: Any, offset: np.ndarray | None = None) -> None:
        self.base = arm
        self.offset = np.zeros(6) if offset is None else np.asarray(offset, dtype=float).copy()
        self.lower, self.upper, self.side = arm.lower, arm.upper, getattr(arm, "side", "left")

    def fk(self, q: np.ndarray) -> np.ndarray:
        return self.base.fk(np.asarray(q, dtype=float) + self.offset)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        return self.base.jacobian(np.asarray(q, dtype=float) + self.offset)

    def frames(self, q: np.ndarray) -> list[np.ndarray]:
        return self.base.frames(np.asarray(q, dtype=float) + self.offset)

    def ik(self, T_B_E: np.ndarray, q_ref: np.ndarray | None = None) -> np.ndarray:
        ref = None if q_ref is None else np.asarray(q_ref, dtype=float) + self.offset
        base = self.base
        if np.any(self.offset != 0) and hasattr(base, "lower"):
            base = replace(base, lower=base.lower + self.offset, upper=base.upper + self.offset)
        return base.ik(T_B_E, q_ref=ref) - self.offset

    def clamp(self, q: np.ndarray) -> np.ndarray:
        return self.base.clamp(q)


#: prior widths of the joint registration: the base within a few mm / degrees of the nominal
#: registration; the positioning joints' offsets small (θ₁, θ₂: 3°), the insertion's and the
#: cable-driven tool joints' loose (2 cm; 30°) (rad, m on the insertion); the fit's pose noise
REG_PRIOR = {"base_rad": np.radians(2.0), "base_m": 0.006, "offset": np.array([0.05, 0.05, 0.02, 0.5, 0.5, 0.5]),
             "meas_m": 2e-4, "meas_rad": np.radians(1.0)}


def register_base_and_offsets(arm: Any, Q: np.ndarray, T_C_E: np.ndarray, T_C_B0: np.ndarray,
                              prior: dict | None = None) -> tuple[np.ndarray, np.ndarray, float, float]:
    """ᶜT_B and the joints' encoder offsets δq from m paired samples (encoders Q, m×6; markers
    ᶜT_E, m×4×4) — eq. 4–7 extended: eq. 7's rigid fit alone must absorb a cable-driven wrist's
    constant joint offsets (≈ 10–15° here) into the base, which then fits the samples only where
    they were taken (its Θ residual ≈ 20 mm RMS, the base 70–90 mm / 18° off) and turns eq. 13's
    Jacobian by as much. Here ᶜT_B·FK(q_i + δq) ≈ ᶜT_E,i in position and orientation is solved by
    nonlinear least squares (scipy), with Gaussian priors of the base about the robot's nominal
    registration ``T_C_B0`` and of δq about 0 (:data:`REG_PRIOR`). Returns (ᶜT_B, δq, position
    RMS residual m, angle RMS residual rad)."""
    from scipy.optimize import least_squares

    pr = {**REG_PRIOR, **(prior or {})}
    Q, T_C_E = np.asarray(Q, dtype=float), np.asarray(T_C_E, dtype=float)
    R0, p0 = T_C_B0[:3, :3], T_C_B0[:3, 3]

    def unpack(x):
        return make_T(Rotation.from_rotvec(x[:3]).as_matrix() @ R0, p0 + x[3:6]), x[6:12]

    def res(x):
        T_C_B, off = unpack(x)
        out = []
        for q, T in zip(Q, T_C_E):
            P = T_C_B @ arm.fk(q + off)
            out.append((P[:3, 3] - T[:3, 3]) / pr["meas_m"])
            out.append(Rotation.from_matrix(P[:3, :3] @ T[:3, :3].T).as_rotvec() / pr["meas_rad"])
        out += [x[:3] / pr["base_rad"], x[3:6] / pr["base_m"], x[6:12] / pr["offset"]]
        return np.concatenate(out)

    sol = least_squares(res, np.zeros(12), x_scale=np.r_[[pr["base_rad"]] * 3, [pr["base_m"]] * 3, pr["offset"]])
    T_C_B, off = unpack(sol.x)
    r = res(sol.x)[:6 * len(Q)].reshape(-1, 2, 3)
    return (T_C_B, off, float(np.sqrt(np.mean(np.sum((r[:, 0] * pr["meas_m"]) ** 2, axis=1)))),
            float(np.sqrt(np.mean(np.sum((r[:, 1] * pr["meas_rad"]) ** 2, axis=1)))))


def sample_residuals(arm: Any, Q: np.ndarray, T_C_E: np.ndarray, T_C_B: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Per sample: (position m, angle rad) between ᶜT_B·FK(qᵢ + δq) and the measured ᶜT_E,i."""
    out = []
    for q, T in zip(Q, T_C_E):
        P = T_C_B @ arm.fk(np.asarray(q, dtype=float) + off)
        out.append((float(np.linalg.norm(P[:3, 3] - T[:3, 3])), rotation_angle(P[:3, :3], T[:3, :3])))
    return np.array(out)


#: a registration sample this far off the fit (and 3× the median residual) is a mismeasurement
OUTLIER = {"m": 0.004, "rad": np.radians(8.0)}


def register_robust(arm: Any, Q: np.ndarray, T_C_E: np.ndarray, T_C_B0: np.ndarray, min_samples: int = 6) -> tuple:
    """:func:`register_base_and_offsets` with the mismeasured samples left out: a sample whose pose
    residual is over :data:`OUTLIER` and 3× the median (on the rig: a grasper measured 30° off,
    which turned the fitted wrist offset by 36°) is dropped, the worst first, and the fit redone
    while ``min_samples`` remain. Returns (ᶜT_B, δq, position RMS m, angle RMS rad, kept mask)."""
    Q, T_C_E = np.asarray(Q, dtype=float), np.asarray(T_C_E, dtype=float)
    keep = np.ones(len(Q), dtype=bool)
    while True:
        T_C_B, off, rp, rr = register_base_and_offsets(arm, Q[keep], T_C_E[keep], T_C_B0)
        if keep.sum() <= min_samples:
            return T_C_B, off, rp, rr, keep
        e = sample_residuals(arm, Q, T_C_E, T_C_B, off)
        med = np.median(e[keep], axis=0)
        bad = keep & (((e[:, 0] > OUTLIER["m"]) & (e[:, 0] > 3 * med[0]))
                      | ((e[:, 1] > OUTLIER["rad"]) & (e[:, 1] > 3 * med[1])))
        if not bad.any():
            return T_C_B, off, rp, rr, keep
        score = np.where(bad, np.maximum(e[:, 0] / OUTLIER["m"], e[:, 1] / OUTLIER["rad"]), -np.inf)
        keep[int(np.argmax(score))] = False


# ----------------------------------------------------------------------------- shared state

@dataclass
class ArmTrack:
    """One arm's vision state: its filter (eq. 15), the last filtered ᶜT_Gr and when it was seen."""

    tracker: TrackerState = field(default_factory=TrackerState)
    T_C_Gr: np.ndarray | None = None
    t_measured: float | None = None
    t_seen: float | None = None
    tip: np.ndarray | None = None
    q_seen: np.ndarray | None = None          # the encoders when the markers were last seen
    T_C_Gr_seen: np.ndarray | None = None     # the filtered pose at that frame


class SutureState:
    """What the program and its executors share (control thread): registrations, filters, logs."""

    def __init__(self, rig: Any, arms: tuple[str, str], cfg: SuturingConfig) -> None:
        self.cfg = cfg
        self.arms = arms
        robots = self.robots = rig.robots
        self.T_C_B_nominal = {a: np.asarray(robots[a].T_cam_base_estimate, dtype=float) for a in arms}
        self.T_C_B = dict(self.T_C_B_nominal)
        self.T_E_Gr = {a: _T_E_Gr(robots[a]) for a in arms}
        self.kin = {a: OffsetArm(robots[a].arm) for a in arms}     # encoder offsets: registered
        self.samples: dict[str, list] = {a: [] for a in arms}      # (q̂, ᶜT_E) of settled frames, for refits
        self.refit_at: dict[str, int] = {a: 0 for a in arms}
        self.T_Gr_NC: dict[str, np.ndarray | None] = {a: None for a in arms}
        self.registration_source: dict[str, str] = {}
        self.tracks = {a: ArmTrack() for a in arms}
        self.holder: str | None = arms[0]
        self.trajectory: list[dict] = []
        self.iterations: list[int] = []
        self.first_iterations: list[int] = []
        self.recording = False               # the running step goes to a waypoint on the needle's path
        self.phase = ""
        self.tip_fix: tuple[np.ndarray, str, np.ndarray] | None = None     # (Δp, holder, its encoders then)
        self.blind_fix: dict[str, np.ndarray] = {}     # holder → the seen tip's offset while its markers are unseen

    def predicted_T_C_Gr(self, robot: Any, arm: str) -> np.ndarray:
        """ᶜT_Gr by the encoders and the current registration."""
        return self.T_C_B[arm] @ self.kin[arm].fk(_q6(robot)) @ self.T_E_Gr[arm]

    def current_T_C_Gr(self, arm: str) -> np.ndarray | None:
        """ᶜT_Gr now: the last frame that saw the markers (filtered, eq. 15) carried to the encoders'
        present reading by the registered kinematics, ᶜT_E,seen·FK(q_seen)⁻¹·FK(q̂) — a look-then-move
        step's motion is known from the encoders, whereas the filter's constant-velocity prediction
        through an unseen frame extrapolates the velocity between two settled poses (tens of mm).
        None before the markers were ever seen. Carried blind while holding the needle, moved by the
        offset of the needle tip seen last (:meth:`fix_blind`) until the markers are seen again."""
        T = self._carried(arm)
        d = self.blind_fix.get(arm)
        if T is None or d is None:
            return T
        return make_T(T[:3, :3], T[:3, 3] + d)

    def _carried(self, arm: str) -> np.ndarray | None:
        tr = self.tracks[arm]
        if tr.T_C_Gr_seen is None or tr.q_seen is None:
            return None
        q = _q6(self.robots[arm])
        if float(np.max(np.abs(q - tr.q_seen))) < 1e-9:
            return tr.T_C_Gr_seen
        kin, T_E = self.kin[arm], self.T_E_Gr[arm]
        return tr.T_C_Gr_seen @ inv_T(T_E) @ inv_T(kin.fk(tr.q_seen)) @ kin.fk(q) @ T_E

    def add_sample(self, arm: str, q: np.ndarray, T_C_Gr: np.ndarray) -> None:
        self.samples[arm].append((np.asarray(q, dtype=float).copy(), T_C_Gr @ inv_T(self.T_E_Gr[arm])))

    def refit(self, arm: str) -> bool:
        """Re-solve ᶜT_B and the joint offsets (:func:`register_base_and_offsets`) from every settled
        frame of this arm so far — the registration's ten poses span a few degrees, the motion since
        (the approach and the stitch) tens, which pins the wrist offsets down — keeping the last
        frame's pose where it was (the carried estimate starts from it). Done when the markers are
        lost, before the encoders must carry the pose; False when there is nothing new."""
        n = len(self.samples[arm])
        if n < 6 or n == self.refit_at[arm]:
            return False
        Q = np.stack([q for q, _ in self.samples[arm]])
        T = np.stack([t for _, t in self.samples[arm]])
        T_C_B, off, _, _, _ = register_robust(self.robots[arm].arm, Q, T, self.T_C_B_nominal[arm])
        self.T_C_B[arm], self.kin[arm] = T_C_B, OffsetArm(self.robots[arm].arm, off)
        self.refit_at[arm] = n
        return True

    def within_blind_budget(self, arm: str) -> bool:
        """Whether the arm moved so little since its markers were last seen (``blind_rotation``,
        ``blind_translation`` by the registered kinematics) that :meth:`current_T_C_Gr` still holds:
        the end of the stitch carries the inserting grasper's markers under the tissue surface."""
        T = self._carried(arm)
        tr = self.tracks[arm]
        if T is None:
            return False
        return (rotation_angle(T[:3, :3], tr.T_C_Gr_seen[:3, :3]) <= self.cfg.blind_rotation
                and float(np.linalg.norm(T[:3, 3] - tr.T_C_Gr_seen[:3, 3])) <= self.cfg.blind_translation)

    def estimate_T_C_Gr(self, arm: str) -> np.ndarray:
        """:meth:`current_T_C_Gr`, or the registered kinematics when the markers were never seen."""
        T = self.current_T_C_Gr(arm)
        return self.predicted_T_C_Gr(self.robots[arm], arm) if T is None else T

    def T_C_NC(self) -> np.ndarray | None:
        """The needle-centre pose from the holding arm's grasper (eq. 8), as :meth:`current_T_C_Gr`."""
        a = self.holder
        if a is None or self.T_Gr_NC.get(a) is None:
            return None
        T = self.current_T_C_Gr(a)
        return None if T is None else T @ self.T_Gr_NC[a]

    def needle_for_grasp(self) -> np.ndarray | None:
        """:meth:`T_C_NC` moved by the last measured tip offset (:meth:`fix_tip`) while the holder has not
        moved since: what a grasp of the needle aims at (the grasp point lies near the tip)."""
        return self.tip_fixed(self.holder, self.T_C_NC())

    def tip_fixed(self, arm: str | None, T_C_NC: np.ndarray | None) -> np.ndarray | None:
        """A needle pose ``T_C_NC`` through ``arm``'s grasper moved by the tip offset measured while
        ``arm`` held it, if ``arm`` has not moved since (else unchanged)."""
        if T_C_NC is None or self.tip_fix is None or arm is None:
            return T_C_NC
        d, a, q = self.tip_fix
        if a != arm or float(np.max(np.abs(_q6(self.robots[a]) - q))) > 1e-4:
            return T_C_NC
        return make_T(T_C_NC[:3, :3], T_C_NC[:3, 3] + d)

    def seen_tip(self, arm: str, T_C_NC: np.ndarray) -> np.ndarray | None:
        """Where the tip was seen (camera frame) while ``arm`` held the needle as ``T_C_NC`` (its grasper
        and ᴳʳT_NC), if ``arm`` has not moved since; None otherwise."""
        T = self.tip_fixed(arm, T_C_NC)
        if T is T_C_NC:
            return None
        return transform_points(T, np.array([[self.cfg.grasper.needle_radius, 0.0, 0.0]]))[0]

    def fix_tip(self, points: np.ndarray, gate: float) -> bool:
        """The needle's yellow tip seen in stereo (``points``, camera frame): the one nearest the tip
        :meth:`T_C_NC` predicts, within ``gate``, gives the offset :meth:`needle_for_grasp` applies. Where
        the holder's markers are under the tissue its pose is carried by the encoders (mm off after
        tens of degrees of stitch), and ᴳʳT_NC registered through such a pose carries that error on."""
        T = self.T_C_NC()
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        if T is None or not len(P):
            return False
        tip = transform_points(T, np.array([[self.cfg.grasper.needle_radius, 0.0, 0.0]]))[0]
        d = P - tip
        k = int(np.argmin(np.linalg.norm(d, axis=1)))
        if float(np.linalg.norm(d[k])) > gate:
            return False
        self.tip_fix = (d[k].copy(), self.holder, _q6(self.robots[self.holder]).copy())
        return True

    def fix_blind(self, seen: bool, points: np.ndarray | None, gate: float) -> bool:
        """The end of the stitch takes the holder's markers under the tissue while the needle's tip has
        come out of it: from a frame that does not see the holder's markers (``seen`` False) the tip
        seen in stereo (``points``, camera frame; the one nearest the tip the encoders' carry predicts,
        within ``gate``) moves the carried pose by its offset (:meth:`current_T_C_Gr`) until the markers
        are seen again. The carry from the last frame that saw them was 2 mm off after a few waypoints
        on dev seed 7 000 000 (a translation at the tip; the needle's plane comes from the carry).
        A frame that sees the markers, or the tip not seen, keeps or clears nothing but that."""
        a = self.holder
        if a is None:
            return False
        if seen:
            self.blind_fix.pop(a, None)
            return False
        T, P = self._carried(a), np.asarray([] if points is None else points, dtype=float).reshape(-1, 3)
        if T is None or self.T_Gr_NC.get(a) is None or not len(P):
            return False
        tip = transform_points(T @ self.T_Gr_NC[a], np.array([[self.cfg.grasper.needle_radius, 0.0, 0.0]]))[0]
        d = P - tip
        k = int(np.argmin(np.linalg.norm(d, axis=1)))
        if float(np.linalg.norm(d[k])) > gate:
            return False
        self.blind_fix[a] = d[k].copy()
        return True

    def update(self, arm: str, meas: Any, t: float) -> None:
        """Eq. 15 for one arm with this frame's measurement (None: predicted through the gap)."""
        tr = self.tracks[arm]
        dt = self.cfg.tracker.dt if tr.t_measured is None else max(t - tr.t_measured, 1e-3)
        cfg = replace(self.cfg.tracker, dt=dt)
        T_Gr_NC = self.T_Gr_NC.get(arm)
        T_Gr_NC = T_Gr_NC_at(0.0, self.cfg.grasper) if T_Gr_NC is None else T_Gr_NC
        if meas is None and tr.tracker.kf is None:
            return
        tr.tracker, pose = track(tr.tracker, meas, T_Gr_NC, cfg)
        tr.T_C_Gr, tr.t_measured = pose.T_C_Gr, t
        if meas is not None:
            self.blind_fix.pop(arm, None)
            tr.t_seen = t
            tr.tip = None if meas.p_C_NT is None else np.asarray(meas.p_C_NT, dtype=float)
            tr.T_C_Gr_seen, tr.q_seen = pose.T_C_Gr, _q6(self.robots[arm])

    def reset_filter(self, arm: str) -> None:
        self.tracks[arm] = ArmTrack()
        self.blind_fix.pop(arm, None)

    def log(self, t: float) -> None:
        """A sample of the needle's measured trajectory (centre and tip, camera frame)."""
        T = self.T_C_NC()
        if T is None:
            return
        r = self.cfg.grasper.needle_radius
        self.trajectory.append({"t": float(t), "phase": self.phase, "holder": self.holder,
                                "T_C_NC": T.copy(), "tip": transform_points(T, np.array([r, 0.0, 0.0]))})


# ----------------------------------------------------------------------------- waypoints and executors

@dataclass(frozen=True, kw_only=True)
class Goal:
    """Where one arm goes at a waypoint: its grasper ``T_C_Gr``, or — ``carry`` — the needle's
    ``T_C_NC`` carried by this arm (mapped through its ᴳʳT_NC when the step starts); ``jaw``
    ("open" / "close") after reaching; ``servo``: iterate eq. 13 to tolerance there. ``on_needle``: a
    grasp of the needle held by the other arm — the goal is ᶜT_NC (the holder's measured grasper and
    its ᴳʳT_NC, :meth:`SutureState.T_C_NC`) times ``on_needle`` at each command, not the planned pose
    ``T`` (kept for the plan's reach checks): the holder's own servo leaves up to 3× its tolerance, which
    the grasp need not add to its own."""

    arm: str
    T: np.ndarray | None = None
    carry: bool = False
    jaw: str | None = None
    servo: bool = True
    on_needle: np.ndarray | None = None     # a grasp: ᴺᶜT_Gr, the goal is the needle *as measured now* times this


@dataclass(frozen=True, kw_only=True)
class Waypoint:
    goals: tuple[Goal, ...]
    record: bool = False                 # sample the needle's trajectory here
    holder_after: str | None = None      # the grasp sensor must say this after the jaws moved
    grasped_by: str | None = None        # … or name this arm among the holders (a grasp before the other lets go)


class SutureFault(Exception):
    """A fault the surgeon must see: ``kind`` (slip, occlusion, workspace, divergence), ``reason``."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(reason)
        self.kind, self.reason = kind, reason


class ServoExecutor:
    """Moves the arms through waypoints (control thread), one control period at a time.

    Per waypoint: a joint command per arm (vision: eq. 13 from the filtered grasper pose, or
    inverse kinematics through the nominal registration for ``kinematic``), streamed at bounded
    joint speeds; once reached and settled, a frame is measured on the perception worker; vision
    goals iterate until within tolerance; then the jaws act and the grasp sensor is checked.
    ``hold_to_run``: moves only while ``ctx.may_move``; a release halts and a new press resumes.
    """

    def __init__(self, state: SutureState, waypoints: list[Waypoint], *, label: str, hold_to_run: bool = False,
                 record_phase: str = "", controller: str | None = None) -> None:
        self.S, self.cfg = state, state.cfg
        self.controller = controller or self.cfg.controller
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        self.waypoints, self.label, self.hold_to_run, self.record_phase = list(waypoints), label, hold_to_run, record_phase
        self.moving = False
        self.fault: SutureFault | None = None
        self.i = 0
        self.phase = "command"
        self.goal_q: dict[str, np.ndarray] = {}
        self.sp: dict[str, np.ndarray] = {}
        self.t_phase = 0.0
        self.future = None
        self.iter = 0
        self.errors: list[float] = []
        self.grows = 0
        self.halts = 0

    # the goals of the current waypoint in the camera frame (grasper poses)
    def _goal_T(self, g: Goal) -> np.ndarray | None:
        if g.T is None:
            return None
        if g.on_needle is not None:
            T_C_NC = self.S.needle_for_grasp()
            if T_C_NC is None:
                raise SutureFault("occlusion", f"'{self.label}': the needle's pose is unknown ({self.S.holder}'s grasper "
                                               "markers never seen)")
            return T_C_NC @ g.on_needle
        if not g.carry:
            return g.T
        T_Gr_NC = self.S.T_Gr_NC[g.arm]
        if T_Gr_NC is None:
            raise SutureFault("registration", f"{g.arm} carries the needle but its ᴳʳT_NC is not registered")
        return g.T @ inv_T(T_Gr_NC)

    def start(self, ctx: ExecContext) -> None:
        self.S.phase = self.record_phase or self.label
        self.S.recording = False
        for name in self.S.arms:
            self.sp[name] = _q6(ctx.robots[name])
        self.phase, self.t_phase = "command", _motion_t(ctx)

    def halt(self, ctx: ExecContext) -> None:
        for name in self.S.arms:
            ctx.robots[name].hold()
            self.sp[name] = _q6(ctx.robots[name])
        if self.moving:
            self.halts += 1
        self.moving = False

    def _fail(self, ctx: ExecContext, fault: SutureFault) -> tuple[str, str]:
        self.fault = fault
        self.halt(ctx)
        return "failed", fault.reason

    def tick(self, ctx: ExecContext) -> tuple[str, str]:
        try:
            return self._tick(ctx)
        except SutureFault as f:
            return self._fail(ctx, f)

    def _check_holder(self, ctx: ExecContext) -> None:
        h = _holder(ctx.rig)
        if h is False or self.S.holder is None:
            return
        if h != self.S.holder:
            who = "nobody" if h is None else h
            raise SutureFault("slip", f"needle slipped from {self.S.holder}'s grasper during '{self.label}' "
                                      f"(the grasp sensor reports it held by {who})")

    def _tick(self, ctx: ExecContext) -> tuple[str, str]:
        if self.i >= len(self.waypoints):
            return "done", f"{self.label}: {len(self.waypoints)} waypoints"
        if self.phase != "jaw":
            self._check_holder(ctx)
        wp = self.waypoints[self.i]
        self.S.recording = wp.record           # on the fixed-centre path (the benchmark's RMSE counts these)
        if self.phase == "command":
            self._command(ctx, wp, first=True)
        if self.phase == "move":
            if self.hold_to_run and not ctx.may_move:
                if self.moving:
                    self.halt(ctx)
                return "running", ""
            if self._stream(ctx):
                self.phase, self.t_phase = "reach", _motion_t(ctx)
            return "running", ""
        if self.phase == "reach":
            self.moving = False
            close = all(np.max(np.abs(_q6(ctx.robots[a]) - q)) <= self.cfg.reach_tolerance
                        for a, q in self.goal_q.items())
            if close or _motion_t(ctx) - self.t_phase >= self.cfg.reach_timeout:
                self.phase, self.t_phase = "settle", _motion_t(ctx)
            return "running", ""
        if self.phase == "settle":
            if _motion_t(ctx) - self.t_phase + 1e-12 < self.cfg.settle:
                return "running", ""
            if self.controller == "kinematic":
                self.phase = "jaw_start"
            else:
                self._submit(ctx, wp)
                self.phase = "measure"
        if self.phase == "measure":
            if self.future is None or not self.future.done():
                return "running", ""
            meas, t_frame, tips = self.future.result()
            self.future = None
            if self.controller == "vision" and self.cfg.blind_tip and self.S.holder is not None:
                self.S.fix_blind(meas.get(self.S.holder) is not None, tips, self.cfg.tip_gate)
            if tips is not None and any(g.on_needle is not None for g in wp.goals):
                self.S.fix_tip(tips, self.cfg.tip_gate)
            self._measured(ctx, wp, meas, t_frame)
            if self.phase == "measure":         # converged: on to the jaws
                self.phase = "jaw_start"
            else:
                return "running", ""
        if self.phase == "jaw_start":
            if wp.record:
                self.S.log(ctx.t)
            acts = [g for g in wp.goals if g.jaw]
            for g in acts:
                _jaw(ctx.robots[g.arm], g.jaw)
            self.phase, self.t_phase = ("jaw", _motion_t(ctx)) if acts else ("next", _motion_t(ctx))
        if self.phase == "jaw":
            if _motion_t(ctx) - self.t_phase + 1e-12 < self.cfg.jaw_time:
                return "running", ""
            if wp.holder_after is not None or any(g.jaw for g in wp.goals):
                h = _holder(ctx.rig)
                if wp.holder_after is not None and h is not False and h != wp.holder_after:
                    who = "nobody" if h is None else h
                    raise SutureFault("slip", f"'{self.label}': after the jaws moved the needle is held by {who}, "
                                              f"not {wp.holder_after}")
                if wp.holder_after is not None:
                    self.S.holder = wp.holder_after
            holders = getattr(ctx.rig, "needle_holders", None)
            if wp.grasped_by is not None and callable(holders) and wp.grasped_by not in holders():
                if _motion_t(ctx) - self.t_phase + 1e-12 < self.cfg.jaw_time + self.cfg.grasp_wait:
                    return "running", ""        # the jaws are still closing
                raise SutureFault("slip", f"'{self.label}': {wp.grasped_by}'s jaws closed but did not take the needle "
                                          "(the grasp sensor); the other arm keeps it")
            self.phase = "next"
        if self.phase == "next":
            self.i += 1
            self.phase, self.iter, self.errors, self.grows = "command", 0, [], 0
            if self.i >= len(self.waypoints):
                self.S.recording = False
                return "done", f"{self.label}: {len(self.waypoints)} waypoints"
        return "running", ""

    def _command(self, ctx: ExecContext, wp: Waypoint, first: bool) -> None:
        self.goal_q = {}
        for g in wp.goals:
            T = self._goal_T(g)
            if T is None:
                continue
            robot = ctx.robots[g.arm]
            T_E = self.S.T_E_Gr[g.arm]
            q_hat = _q6(robot)
            tr = self.S.tracks[g.arm]
            # eq. 13 from a fresh measurement; a stale one (the arm moved unseen) → the registered kinematics
            # (or older, when the arm has not moved since: e.g. its jaws opened, which hides the markers)
            still = tr.q_seen is not None and float(np.max(np.abs(q_hat - tr.q_seen))) < 1e-4
            fresh = tr.T_C_Gr_seen is not None and tr.t_seen is not None and (
                ctx.t - tr.t_seen <= self.cfg.bridge or still or self.S.within_blind_budget(g.arm))
            vision = self.controller == "vision" and fresh
            if vision:
                T_B_C = inv_T(self.S.T_C_B[g.arm])
                T_des, T_hat = T_B_C @ T @ inv_T(T_E), T_B_C @ self.S.current_T_C_Gr(g.arm) @ inv_T(T_E)
                # eq. 11–13; after the first step at a waypoint the gain is below 1, so the iterations
                # average the markers' pose noise (≈ 1–4° in orientation at this range) instead of chasing it
                gain = 1.0 if first else self.cfg.servo_gain
                q = vision_servo_step(self.S.kin[g.arm], q_hat, T_des, T_hat, gain=gain)
                # a trust region on Δq*: near the wrist singularity (θ₅ → ±90°) eq. 13's least-squares
                # step swings the roll by radians; scaled down, the next iteration re-linearises
                dq = q - q_hat
                scale = float(np.min(np.asarray(self.cfg.max_step) / np.maximum(np.abs(dq), 1e-12)))
                if scale < 1.0:
                    q = robot.arm.clamp(q_hat + scale * dq)
            else:
                kin = self.controller == "kinematic"
                T_B_C = inv_T(self.S.T_C_B_nominal[g.arm] if kin else self.S.T_C_B[g.arm])
                try:
                    q = (robot.arm if kin else self.S.kin[g.arm]).ik(T_B_C @ T @ inv_T(T_E), q_ref=q_hat)
                except ValueError as e:
                    raise SutureFault("workspace", f"'{self.label}': target outside {g.arm}'s workspace ({e})") from None
            self.goal_q[g.arm] = q
        self.iter += 1
        self.phase, self.t_phase = "move", _motion_t(ctx)

    def _stream(self, ctx: ExecContext) -> bool:
        """One period of joint streaming toward the goals; True when every setpoint is there."""
        done = True
        v = np.asarray(self.cfg.joint_speed) * ctx.dt
        for a, q in self.goal_q.items():
            d = q - self.sp[a]
            step = np.clip(d, -v, v)
            if np.any(np.abs(d) > 0):
                self.sp[a] = self.sp[a] + step
                _servo(ctx.robots[a], self.sp[a])
            done &= bool(np.all(np.abs(q - self.sp[a]) <= 1e-12))
        self.moving = not done
        return done

    def _submit(self, ctx: ExecContext, wp: Waypoint) -> None:
        predicted = {a: self.S.estimate_T_C_Gr(a) for a in self.S.arms}
        geometry, holder, t = self.cfg.grasper, self.S.holder, ctx.t
        # a grasp of the needle: its tip too; and the needle carried, for the end of the stitch (fix_blind)
        want_tip = any(g.on_needle is not None or (g.carry and self.cfg.blind_tip) for g in wp.goals)

        def job(pctx: PerceiveContext):
            frame = pctx.render()
            meas = measure_graspers(frame.left, frame.right, frame.camera, predicted, geometry, tip_for=holder)
            tips = None
            if want_tip:
                tips = stereo_points(to_hsv(frame.left), to_hsv(frame.right), frame.camera, YELLOW,
                                     rgb=(frame.left, frame.right)).points
            return meas, t, tips

        if ctx.submit is None:
            raise SutureFault("perception", f"'{self.label}': no perception worker to measure the graspers")
        self.future = ctx.submit(job)

    def _measured(self, ctx: ExecContext, wp: Waypoint, meas: dict, t_frame: float) -> None:
        for a in self.S.arms:
            self.S.update(a, meas.get(a), t_frame)
            if meas.get(a) is not None and self.controller == "vision":
                self.S.add_sample(a, _q6(ctx.robots[a]), meas[a].T_C_Gr)
        # the arms the vision loop needs now: those servoed at this waypoint and the needle's holder (a
        # transit move of the other arm is commanded from its last pose and need not be in view)
        watched = {g.arm for g in wp.goals if g.T is not None and g.servo} | ({self.S.holder} if self.S.holder else set())
        for a in watched:
            tr = self.S.tracks[a]
            if meas.get(a) is None and tr.t_seen is not None and self.cfg.refit:
                self.S.refit(a)                  # the encoders carry it from here: their kinematics at their best
            gap = t_frame - (tr.t_seen if tr.t_seen is not None else -np.inf)
            if gap > self.cfg.bridge and not self.S.within_blind_budget(a):
                seen = "never seen" if tr.t_seen is None else f"unseen for {gap:.2f} s"
                raise SutureFault("occlusion", f"'{self.label}': {a}'s grasper markers {seen}, past the Kalman "
                                               f"filter's bridge of {self.cfg.bridge:.2f} s")
        servoed = [g for g in wp.goals if g.T is not None and g.servo]
        if not servoed:
            return                                            # stays in "measure": converged
        err_p, err_r, err_c = 0.0, 0.0, 0.0
        for g in servoed:
            T = self._goal_T(g)
            T_hat = self.S.current_T_C_Gr(g.arm)
            e = pose_error(T, T_hat)
            err_p, err_r = max(err_p, float(np.linalg.norm(e[:3]))), max(err_r, float(np.linalg.norm(e[3:])))
            # the needle carried, its holder's markers seen in this frame (a measurement to trust): its centre
            # too — 2° at the grasper is 0.5 mm at the centre, and the suture is measured from the centre
            T_Gr_NC = self.S.T_Gr_NC.get(g.arm)
            if g.carry and T_Gr_NC is not None and meas.get(g.arm) is not None and self.cfg.centre_tolerance:
                err_c = max(err_c, float(np.linalg.norm((T @ T_Gr_NC)[:3, 3] - (T_hat @ T_Gr_NC)[:3, 3])))
        score = max(err_p / self.cfg.position_tolerance, err_r / self.cfg.angle_tolerance,
                    err_c / self.cfg.centre_tolerance if self.cfg.centre_tolerance else 0.0)
        if score <= 1.0:
            self.S.iterations.append(self.iter)
            return
        if self.errors and score > self.cfg.diverge_factor * self.errors[-1] and score > 3:
            self.grows += 1
        else:
            self.grows = 0
        self.errors.append(score)
        if self.grows >= 2:
            raise SutureFault("divergence", f"'{self.label}': vision correction diverging — the grasper error grew "
                                            f"to {err_p * 1e3:.1f} mm, {np.degrees(err_r):.1f}° over {self.iter} "
                                            "eq. 13 steps")
        if self.iter >= self.cfg.max_iterations and score <= 3:   # within 3× the tolerance: as good as it gets here
            self.S.iterations.append(self.iter)
            return
        if self.iter >= self.cfg.max_iterations:
            raise SutureFault("divergence", f"'{self.label}': vision correction did not converge in {self.iter} eq. 13 "
                                            f"steps ({err_p * 1e3:.2f} mm, {np.degrees(err_r):.2f}° left)")
        self._command(ctx, wp, first=False)


class JawExecutor:
    """Close or open arms' jaws (the first one's is the grasp) and check the grasp sensor (``holder_after``)."""

    def __init__(self, state: SutureState, arm: str | tuple[str, ...], action: str, holder_after: str | None,
                 label: str) -> None:
        self.arms = (arm,) if isinstance(arm, str) else tuple(arm)
        self.S, self.arm, self.action, self.holder_after, self.label = state, self.arms[0], action, holder_after, label
        self.moving = False
        self.t0 = 0.0
        self.fault: SutureFault | None = None

    def start(self, ctx: ExecContext) -> None:
        for a in self.arms:
            _jaw(ctx.robots[a], self.action)
        self.t0 = _motion_t(ctx)

    def tick(self, ctx: ExecContext) -> tuple[str, str]:
        if _motion_t(ctx) - self.t0 + 1e-12 < self.S.cfg.jaw_time:
            return "running", ""
        h = _holder(ctx.rig)
        if h is not False and h != self.holder_after:
            self.fault = SutureFault("slip", f"'{self.label}': the needle is held by {h or 'nobody'} after "
                                             f"{self.arm}'s jaws {'closed' if self.action == 'close' else 'opened'}")
            ctx.robots[self.arm].hold()
            return "failed", self.fault.reason
        self.S.holder = self.holder_after
        return "done", f"{self.arm} jaws {self.action}"

    def halt(self, ctx: ExecContext) -> None:
        ctx.robots[self.arm].hold()


class JointMoveExecutor:
    """Move arms to joint goals (the registration's sample poses), no vision in the loop."""

    def __init__(self, state: SutureState, goals: dict[str, np.ndarray], label: str, speed: float = 1.0) -> None:
        self.S, self.goals, self.label, self.speed = state, goals, label, float(speed)
        self.fault: SutureFault | None = None
        self.sp: dict[str, np.ndarray] = {}
        self.moving = False
        self.t_reached: float | None = None
        self.t_close: float | None = None

    def start(self, ctx: ExecContext) -> None:
        self.sp = {a: _q6(ctx.robots[a]) for a in self.goals}

    def tick(self, ctx: ExecContext) -> tuple[str, str]:
        cfg = self.S.cfg
        h = _holder(ctx.rig)
        if h is not False and self.S.holder is not None and h != self.S.holder:
            self.fault = SutureFault("slip", f"needle slipped from {self.S.holder}'s grasper during '{self.label}' "
                                             f"(the grasp sensor reports it held by {h or 'nobody'})")
            self.halt(ctx)
            return "failed", self.fault.reason
        if self.t_reached is None:
            v = np.asarray(cfg.joint_speed) * ctx.dt * self.speed
            done = True
            for a, q in self.goals.items():
                self.sp[a] = self.sp[a] + np.clip(q - self.sp[a], -v, v)
                _servo(ctx.robots[a], self.sp[a])
                done &= bool(np.all(np.abs(q - self.sp[a]) <= 1e-12))
            self.moving = not done
            if done:
                self.t_reached = _motion_t(ctx)
            return "running", ""
        self.moving = False
        close = all(np.max(np.abs(_q6(ctx.robots[a]) - q)) <= cfg.reach_tolerance for a, q in self.goals.items())
        if not close and _motion_t(ctx) - self.t_reached < cfg.reach_timeout:
            return "running", ""
        if self.t_close is None:
            self.t_close = _motion_t(ctx)
        if _motion_t(ctx) - self.t_close + 1e-12 < cfg.settle:
            return "running", ""
        return "done", self.label

    def halt(self, ctx: ExecContext) -> None:
        for a in self.goals:
            ctx.robots[a].hold()
        self.moving = False


# ----------------------------------------------------------------------------- plans

def _digest(*parts: Any) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(np.round(np.asarray(p, dtype=float), 9).tobytes())
        else:
            h.update(repr(p).encode())
    return h.hexdigest()[:16]


@dataclass(frozen=True, kw_only=True)
class SetupPlan:
    """Session start: close the inserting jaws on the needle, then the registration's sample poses
    (both arms; camera frame, through the robots' nominal registrations)."""

    preset: str
    inserting: str
    extracting: str
    samples: tuple[dict, ...]           # per sample: arm → T_C_Gr (nominal)
    joint_goals: tuple[dict, ...]       # per sample: arm → q (6)
    digest: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "digest", _digest("setup", self.preset, self.inserting, self.extracting,
                                                   *[s[a] for s in self.samples for a in sorted(s)]))

    def to_dict(self) -> dict:
        return {"kind": "suturing-setup", "digest": self.digest, "preset": self.preset, "xi": PRESETS[self.preset].tolist(),
                "inserting": self.inserting, "extracting": self.extracting,
                "samples": [{a: np.round(T, 6).tolist() for a, T in s.items()} for s in self.samples]}

    def view(self) -> PlanView:
        prims = []
        for a, col in ((self.inserting, (80, 220, 255)), (self.extracting, (255, 170, 60))):
            P = np.array([s[a][:3, 3] for s in self.samples if a in s])
            prims.append(Polyline(id=f"samples-{a}", label=f"registration poses, {a}", xyz_cam=P, color=col, dashed=True))
        return PlanView(primitives=prims, figures=(
            Figure(label="registration samples per arm", value=float(len(self.samples)), digits=0),
            Figure(label="preset", value=None, unit=self.preset)))


@dataclass(frozen=True, kw_only=True)
class ThrowPlan:
    """One throw: the stitch (tissue frame S in the camera), the needle plan (eq. 1–3) and every
    waypoint of its steps (camera frame, m). ``psi_extract``: the extracting arm's grasp angle on
    the needle (about z_NC from the tip), chosen to keep the tip in view."""

    index: int
    preset: str
    inserting: str
    extracting: str
    tissue: TissueGeometry
    needle_plan: NeedlePlan
    T_C_S: np.ndarray
    I_d: np.ndarray
    O_d: np.ndarray
    E_i: np.ndarray
    E_o: np.ndarray
    psi_extract: float
    waypoints: dict                      # step → list[Waypoint]
    plan_ms: float = 0.0
    choices: dict = field(default_factory=dict)   # what make_throw_plan chose within the joint limits, and why
    digest: str = ""

    def __post_init__(self) -> None:
        wp = [g.T for k in sorted(self.waypoints) for w in self.waypoints[k] for g in w.goals if g.T is not None]
        object.__setattr__(self, "digest", _digest("throw", self.index, self.preset, self.needle_plan.r_n, self.T_C_S,
                                                   self.psi_extract, *wp))

    def T_C_NC(self, phi: float) -> np.ndarray:
        """The needle's centre frame (grasper convention, z_NC = −z_S) with the tip at angle φ in S."""
        return self.T_C_S @ self.needle_plan.path.T_S_NC(phi) @ make_T(R_FLIP)

    def cam(self, P_S: np.ndarray) -> np.ndarray:
        return transform_points(self.T_C_S, np.asarray(P_S, dtype=float))

    def to_dict(self) -> dict:
        p, r = self.needle_plan, self.needle_plan.r_s
        path = p.path
        return {"kind": "suturing-throw", "digest": self.digest, "throw": self.index, "preset": self.preset,
                "xi": p.xi.tolist(), "inserting": self.inserting, "extracting": self.extracting,
                "needle": {"d_c_m": p.needle.d_c, "a_n": p.needle.a_n, "name": p.needle.name},
                "centre_S_m": [p.s0, p.l0], "centre_cam_m": np.round(self.cam(path.centre), 6).tolist(),
                "tissue": {"gamma_rad": self.tissue.gamma, "l_io_m": self.tissue.l_io, "w_w_m": self.tissue.w_w,
                           "h_ti_m": self.tissue.h_ti, "l_ins_m": self.tissue.l_ins},
                "T_cam_S": np.round(self.T_C_S, 6).tolist(),
                "desired": {"beta_in_rad": float(np.pi / 2), "e_in_m": 0.0, "d_h_m": self.tissue.l_io / 2, "s_n_m": 0.0,
                            "beta_out_rad": float(np.pi / 2), "e_out_m": 0.0},
                "planned": {k: float(v) for k, v in zip(("beta_in_rad", "e_in_m", "d_h_m", "s_n_m", "beta_out_rad",
                                                        "e_out_m"), r.as_array())},
                "objective": p.objective, "psi_extract_rad": self.psi_extract, "plan_ms": self.plan_ms,
                "waypoints": {k: len(v) for k, v in self.waypoints.items()}, "choices": self.choices}

    def view(self) -> PlanView:
        path, r = self.needle_plan.path, self.needle_plan.r_s
        k = self.index
        tip_arc = self.cam(path.tip_arc)
        n_entry = self.cam(path.needle_points(path.phi_entry))
        n_hand = self.cam(path.needle_points(path.phi_handoff))
        c = self.cam(path.centre)
        t_in = self.cam(path.entry + 0.004 * np.array([np.sin(path.phi_entry), -np.cos(path.phi_entry), 0.0]))
        t_out = self.cam(path.exit + 0.004 * np.array([np.sin(path.phi_exit), -np.cos(path.phi_exit), 0.0]))
        prims = [
            Polyline(id=f"tip-sweep-{k}", label="needle tip path (fixed centre)", xyz_cam=tip_arc, color=(255, 220, 40)),
            Polyline(id=f"needle-entry-{k}", label="needle at entry", xyz_cam=n_entry, color=(200, 200, 210)),
            Polyline(id=f"needle-handoff-{k}", label="needle at hand-off", xyz_cam=n_hand, color=(200, 200, 210),
                     dashed=True),
            Point(id=f"centre-{k}", label="needle centre (fixed)", xyz_cam=c, color=(255, 255, 255), marker="cross"),
            Point(id=f"I_d-{k}", label="I_d desired entry", xyz_cam=self.I_d, color=(255, 60, 60), marker="ring"),
            Point(id=f"O_d-{k}", label="O_d desired exit", xyz_cam=self.O_d, color=(255, 60, 60), marker="ring"),
            Point(id=f"I_a-{k}", label="planned entry", xyz_cam=self.cam(path.entry), color=(80, 255, 120),
                  edit="entry_px"),
            Point(id=f"O_a-{k}", label="planned exit", xyz_cam=self.cam(path.exit), color=(80, 255, 120),
                  edit="exit_px"),
            Point(id=f"M-{k}", label=f"deepest point, bite depth {r.d_h * 1e3:.1f} mm", xyz_cam=self.cam(path.deepest),
                  color=(80, 200, 255), marker="diamond"),
            Polyline(id=f"wound-{k}", label="wound edges", xyz_cam=np.stack([self.E_i, self.E_o]), color=(140, 40, 60)),
            Arrow(id=f"entry-dir-{k}", label=f"entry {np.degrees(r.beta_in):.1f}°",
                  xyz_cam=np.stack([self.cam(path.entry), t_in]), color=(80, 255, 120)),
            Arrow(id=f"exit-dir-{k}", label=f"exit {np.degrees(r.beta_out):.1f}°", xyz_cam=np.stack([self.cam(path.exit), t_out]),
                  color=(80, 255, 120)),
            Frame(id=f"S-{k}", label="stitch frame S", T_cam=self.T_C_S, size_m=0.005),
        ]
        figs = (Figure(label="bite depth d_h (desired l_io/2)", value=r.d_h * 1e3, unit="mm", digits=2),
                Figure(label="entry angle β_in (desired 90°)", value=np.degrees(r.beta_in), unit="°"),
                Figure(label="exit angle β_out (desired 90°)", value=np.degrees(r.beta_out), unit="°"),
                Figure(label="entry offset e_in", value=r.e_in * 1e3, unit="mm", digits=2),
                Figure(label="exit offset e_out", value=r.e_out * 1e3, unit="mm", digits=2),
                Figure(label="symmetry s_n", value=r.s_n * 1e3, unit="mm", digits=2),
                Figure(label="needle d_c", value=self.needle_plan.needle.d_c * 1e3, unit="mm"),
                Figure(label="throw", value=float(k), digits=0)) + self.choice_figures()
        return PlanView(primitives=prims, figures=figs)

    def choice_figures(self) -> tuple[Figure, ...]:
        """What :func:`make_throw_plan` chose inside the joint limits, and why (mm, degrees)."""
        c = self.choices
        if not c:
            return ()
        figs = [Figure(label="stitch turn before the regrasp (planned amount "
                             f"{np.degrees(c['stitch_turn_default_rad']):.0f}°)", value=np.degrees(c["stitch_turn_rad"]),
                       unit="°", digits=0),
                Figure(label="needle out of the exit at the regrasp", value=c["exposed_m"] * 1e3, unit="mm"),
                Figure(label=f"extracting grasp ψ (rank {c['psi_extract_rank']} of {c['psi_candidates']}: its markers in view "
                             "first, then the tip)",
                       value=np.degrees(self.psi_extract), unit="°", digits=0)]
        for a, lim in c["closest_to_limit"].items():
            figs.append(Figure(label=f"{a}: {lim['joint']} closest to its limit (encoder, registered offsets)",
                               value=np.degrees(lim["slack_rad"]), unit="°"))
        figs.append(Figure(label="why", value=None, unit=c["why"]))
        return tuple(figs)


def _stitch_tissue(tis: Any, k: int, cfg: SuturingConfig) -> TissueGeometry:
    st = tis.stitches[k]
    return TissueGeometry(gamma=float(tis.gamma), l_io=float(st.l_io), w_w=float(st.w_w), h_ti=cfg.h_ti, l_ins=cfg.l_ins)


def rank_extract_grasps(T_C_NC: np.ndarray, phi_tip: float, phi_exit: float, camera: Any, cfg: SuturingConfig,
                        n: int = 25) -> list[tuple[float, float]]:
    """Candidate ψ of the extracting arm's grasp on the needle part out of the tissue (tip angle
    φ_tip, exit at φ_exit in S; ψ about z_NC from the tip), best first: of the angles leaving
    ``h_ti`` to the exit and the jaws' half width to the tip, ranked by how far the projected
    grasper body lies from the projected tip (px; the tip stays visible for eq. 10), each as
    (ψ, distance). The middle of the exposed arc alone when the arc is too short."""
    import cv2

    g = cfg.grasper
    r = g.needle_radius
    span = phi_exit - phi_tip                       # exposed arc, rad
    lo, hi = -span + (cfg.h_ti + 0.004) / r, -0.004 / r
    if hi <= lo:
        return [(-span / 2, 0.0)]
    tip_uv = camera.project(transform_points(T_C_NC, np.array([[r, 0.0, 0.0]])))[0]
    box = grasper_box(g)
    out = []
    for psi in np.linspace(lo, hi, n):
        T_C_Gr = T_C_NC @ inv_T(T_Gr_NC_at(psi, g))
        uv = camera.project(transform_points(T_C_Gr, box)).astype(np.float32)
        d = cv2.pointPolygonTest(cv2.convexHull(uv), (float(tip_uv[0]), float(tip_uv[1])), True)
        out.append((float(psi), float(-d)))             # outside the hull: d < 0
    return sorted(out, key=lambda x: -x[1])


def choose_extract_grasp(T_C_NC: np.ndarray, phi_tip: float, phi_exit: float, camera: Any, cfg: SuturingConfig,
                         n: int = 25) -> float:
    """The best-ranked ψ of :func:`rank_extract_grasps` (the tip's visibility alone)."""
    return rank_extract_grasps(T_C_NC, phi_tip, phi_exit, camera, cfg, n)[0][0]


def height_above_tissue(P_S: np.ndarray, tissue: TissueGeometry) -> np.ndarray:
    """Signed height (m) of stitch-frame points above the planner's two tissue surfaces (Fig. 3):
    the entry surface for x_S ≥ 0, the exit surface otherwise (the wound's gap counts as tissue)."""
    P = np.atleast_2d(np.asarray(P_S, dtype=float))
    th, half = tissue.theta, tissue.l_io / 2
    h_in = np.sin(th) * (P[:, 0] - half) + np.cos(th) * P[:, 1]
    h_out = -np.sin(th) * (P[:, 0] + half) + np.cos(th) * P[:, 1]
    return np.where(P[:, 0] >= 0, h_in, h_out)


def grasper_box(geometry: GrasperGeometry) -> np.ndarray:
    """The 8 corners of the grasper body (Gr)."""
    return np.array([[x, y, z] for x in (geometry.body_min[0], geometry.body_max[0])
                     for y in (geometry.body_min[1], geometry.body_max[1]) for z in (geometry.body_min[2], geometry.body_max[2])])


def ik_with_margin(arm: Any, T_B_E: np.ndarray, q_ref: np.ndarray, margin: Any) -> np.ndarray:
    """Closed-form IK (branch nearest ``q_ref``) that also refuses a solution within ``margin`` of a
    joint limit: the vision correction needs room, the true joints differ from the encoders' by
    the cable error. ValueError naming the joints."""
    q = arm.ik(T_B_E, q_ref=q_ref)
    m = np.asarray(margin, dtype=float)
    near = (q < arm.lower + m) | (q > arm.upper - m)
    if near.any():
        from core.robots.raven import JOINT_NAMES

        names = ", ".join(JOINT_NAMES[i] for i in np.flatnonzero(near))
        raise ValueError(f"{names} within the vision correction's margin of the joint limit")
    return q


def shaft_hides(P_C: np.ndarray, shafts: list, camera: Any, right: bool) -> bool:
    """Whether any of the points ``P_C`` lies behind one of the tool shafts in the image: each shaft
    a camera-frame segment (end at the wrist, far end, radius), sampled every few mm."""
    for a_end, b_end, radius in shafts:
        S = np.linspace(a_end, b_end, 24)
        uv_s = camera.project(S, right=right)
        uv_p = camera.project(P_C, right=right)
        rad_px = camera.fx * radius / S[:, 2] + 3.0
        for uv, z in zip(uv_p, P_C[:, 2]):
            d = np.linalg.norm(uv_s - uv, axis=1)
            if np.any((d < rad_px) & (S[:, 2] < z)):
                return True
    return False


def graspers_in_view(T_C_Grs: dict, camera: Any, geometry: GrasperGeometry, margin: float = 20.0,
                     shafts: list | None = None) -> bool:
    """Whether every grasper's four markers project inside both images (``margin`` px in) and no
    grasper's body, nor a tool shaft in ``shafts`` (:func:`shaft_hides`), covers a grasper's markers
    in either image (so the vision loop sees them all)."""
    import cv2

    box = np.array([[x, y, z] for x in (geometry.body_min[0], geometry.body_max[0])
                    for y in (geometry.body_min[1], geometry.body_max[1]) for z in (geometry.body_min[2], geometry.body_max[2])])
    markers = np.vstack([geometry.green, geometry.blue])
    for right in (False, True):
        hulls, marks = {}, {}
        for a, T in T_C_Grs.items():
            uv = camera.project(transform_points(T, markers), right=right)
            if (uv < margin).any() or (uv[:, 0] > camera.width - margin).any() or (uv[:, 1] > camera.height - margin).any():
                return False
            marks[a] = uv
            hulls[a] = cv2.convexHull(camera.project(transform_points(T, box), right=right).astype(np.float32))
        for a in T_C_Grs:
            for b in T_C_Grs:
                if a != b and any(cv2.pointPolygonTest(hulls[b], (float(u), float(v)), True) > -3.0 for u, v in marks[a]):
                    return False
            if shafts and shaft_hides(transform_points(T_C_Grs[a], markers), shafts, camera, right):
                return False
    return True


def shaft_segment(state: SutureState, arm: str, q: np.ndarray, length: float = 0.08) -> tuple:
    """The tool shaft of ``arm`` at encoder joints ``q`` in the camera (registered kinematics): from
    the wrist (DH frame 4, the rig's shaft visual ends 5 mm before it) ``length`` back along −z₄."""
    F = state.T_C_B[arm] @ state.kin[arm].frames(q)[3]
    return F[:3, 3] - 0.005 * F[:3, 2], F[:3, 3] - length * F[:3, 2], SHAFT_RADIUS


def wrist_segment(state: SutureState, arm: str, q: np.ndarray) -> tuple:
    """The wrist clevis of ``arm`` at encoder joints ``q`` in the camera (registered kinematics): from
    DH frame 5 ``WRIST_LENGTH`` along x₅ toward the grasp axis (the rig's ``wrist`` visual)."""
    F = state.T_C_B[arm] @ state.kin[arm].frames(q)[4]
    return F[:3, 3], F[:3, 3] + WRIST_LENGTH * F[:3, 0], WRIST_RADIUS


def tool_segments(state: SutureState, arm: str, q: np.ndarray) -> list:
    """The shaft and wrist clevis of ``arm`` (camera frame), what can hide a grasper's markers."""
    return [shaft_segment(state, arm, q), wrist_segment(state, arm, q)]


def markers_visible(T_C_Gr: np.ndarray, camera: Any, geometry: GrasperGeometry, shafts: list,
                    others: tuple = (), margin: float = 20.0) -> bool:
    """Whether one grasper's four markers project inside both images (``margin`` px in), in front of
    the tool segments ``shafts`` (:func:`shaft_hides`, its own wrist and shaft included: seen from
    behind its wrist a marker is covered by it) and outside the other graspers' bodies ``others``."""
    import cv2

    box = grasper_box(geometry)
    P = transform_points(T_C_Gr, np.vstack([geometry.green, geometry.blue]))
    for right in (False, True):
        uv = camera.project(P, right=right)
        if (uv < margin).any() or (uv[:, 0] > camera.width - margin).any() or (uv[:, 1] > camera.height - margin).any():
            return False
        for T in others:
            hull = cv2.convexHull(camera.project(transform_points(T, box), right=right).astype(np.float32))
            if any(cv2.pointPolygonTest(hull, (float(u), float(v)), True) > -3.0 for u, v in uv):
                return False
        if shafts and shaft_hides(P, shafts, camera, right):
            return False
    return True


def tip_visible(T_C_NC: np.ndarray, T_C_Grs: dict, camera: Any, geometry: GrasperGeometry, shafts: list,
                margin: float = 10.0) -> bool:
    """Whether the needle tip of ``T_C_NC`` projects inside both images and outside every grasper's
    body (``T_C_Grs``) and the tool segments ``shafts`` there."""
    import cv2

    P = transform_points(T_C_NC, np.array([[geometry.needle_radius, 0.0, 0.0]]))
    box = grasper_box(geometry)
    for right in (False, True):
        uv = camera.project(P, right=right)[0]
        if (uv < margin).any() or uv[0] > camera.width - margin or uv[1] > camera.height - margin:
            return False
        for T in T_C_Grs.values():
            hull = cv2.convexHull(camera.project(transform_points(T, box), right=right).astype(np.float32))
            if cv2.pointPolygonTest(hull, (float(uv[0]), float(uv[1])), True) > -3.0:
                return False
        if shafts and shaft_hides(P, shafts, camera, right):
            return False
    return True


def choose_handoff(T_C_NC_home: np.ndarray, T_lift: np.ndarray, p_above: np.ndarray, T_Gr_NCs: dict, carrier: str,
                   state: SutureState, robots: dict, camera: Any, cfg: SuturingConfig,
                   T_C_S: np.ndarray | None = None, tissue: TissueGeometry | None = None) -> np.ndarray:
    """Where the needle is handed back: candidate poses from the throw's start pose toward ``p_above``
    (above the planned centre) in position, and from the start orientation toward the extracted
    needle's (``T_lift``) in orientation; the first where both graspers are in both views and clear
    of each other and of the tool shafts (:func:`graspers_in_view`), both graspers' bodies at their
    grasps and stand-offs ``handoff_clearance`` above the tissue (``T_C_S``, ``tissue``: the rig's
    arms pass through the phantom, which then hides their markers), and that the ``carrier``
    reaches along the way from ``T_lift`` and the other arm at its grasp, joint limits kept continuous;
    of those, the first where the needle's tip is in view too (:func:`tip_visible`: the grasp aims at the
    needle corrected by the seen tip, :meth:`SutureState.fix_tip`)."""
    fallback = seen = None
    box = grasper_box(cfg.grasper)
    out = make_T(np.eye(3), [cfg.grasp_standoff, 0.0, 0.0])
    sl = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_C_NC_home[:3, :3], T_lift[:3, :3]])))
    for beta in np.linspace(0.0, 1.0, 5):
        R = sl(beta).as_matrix()
        for lam in np.linspace(0.0, 1.0, 5):
            T = make_T(R, (1 - lam) * T_C_NC_home[:3, 3] + lam * np.asarray(p_above, dtype=float))
            Grs = {a: T @ inv_T(X) for a, X in T_Gr_NCs.items()}
            if T_C_S is not None and tissue is not None:
                P = np.vstack([transform_points(inv_T(T_C_S) @ G @ D, box) for G in Grs.values() for D in (np.eye(4), out)])
                if float(np.min(height_above_tissue(P, tissue))) < cfg.handoff_clearance:
                    continue
            shafts = []
            try:
                for a in T_Gr_NCs:
                    q = _q6(robots[a])
                    path = interpolate_pose(T_lift, T, 3) if a == carrier else [T]
                    for j, P in enumerate(path):
                        G = P @ inv_T(T_Gr_NCs[a])
                        q_next = ik_with_margin(state.kin[a], inv_T(state.T_C_B[a]) @ G @ inv_T(state.T_E_Gr[a]), q,
                                                cfg.limit_margin)
                        if a == carrier and j > 0 and abs(q_next[3] - q[3]) > np.pi + 1e-9:
                            raise ValueError("the carrier's roll would wrap round on the way")   # see check_reach
                        q = q_next
                    shafts.append(shaft_segment(state, a, q))
            except ValueError:
                continue
            fallback = T if fallback is None else fallback
            if graspers_in_view(Grs, camera, cfg.grasper, shafts=shafts):
                if tip_visible(T, Grs, camera, cfg.grasper, shafts):
                    return T
                seen = T if seen is None else seen
    return seen if seen is not None else T_C_NC_home if fallback is None else fallback


def joint_slack(arm: Any, q: np.ndarray) -> np.ndarray:
    """How far encoder joints ``q`` are from the arm's limits, per joint (rad; m on the insertion)."""
    q = np.asarray(q, dtype=float)
    return np.minimum(q - arm.lower, arm.upper - q)


def check_reach(state: SutureState, steps: list[tuple[str, list]], T_Gr_NC_plan: dict, q_ref: dict,
                cfg: SuturingConfig) -> tuple[dict, dict]:
    """Every grasper goal of ``steps`` ((name, waypoints), in execution order) by IK through the
    registration (the fitted joint offsets: limits in encoder coordinates) with the vision
    correction's ``limit_margin``, chained per arm from ``q_ref`` so that the roll stays continuous
    (a roll wrapped round by 2π between two goals that carry the needle is refused). Returns (the
    last joints per arm, the least slack per arm and joint); ValueError naming the step, the waypoint
    and the joints."""
    q_ref = {a: np.asarray(q, dtype=float).copy() for a, q in q_ref.items()}
    slack = {a: np.full(6, np.inf) for a in q_ref}
    first = {a: True for a in q_ref}
    for step, wps in steps:
        for j, w in enumerate(wps):
            for g in w.goals:
                if g.T is None:
                    continue
                T = g.T @ inv_T(T_Gr_NC_plan[g.arm]) if g.carry else g.T
                T_B_E = inv_T(state.T_C_B[g.arm]) @ T @ inv_T(state.T_E_Gr[g.arm])
                where = f"at step '{step}' (waypoint {j + 1} of {len(wps)})"
                try:
                    q = ik_with_margin(state.kin[g.arm], T_B_E, q_ref[g.arm], cfg.limit_margin)
                except ValueError as e:
                    raise ValueError(f"target outside {g.arm}'s workspace {where}: {e}") from None
                # the IK takes the roll nearest the last waypoint's (within ±π of it), wrapped by 2π where
                # that leaves its range: the grasper would turn the long way round between two waypoints —
                # refused where it carries the needle (a free arm's transit may turn either way)
                if g.carry and not first[g.arm] and abs(q[3] - q_ref[g.arm][3]) > np.pi + 1e-9:
                    raise ValueError(f"target outside {g.arm}'s workspace {where}: the roll would turn "
                                     f"{np.degrees(q[3] - q_ref[g.arm][3]):.0f}° between two waypoints "
                                     "(past its ±180° limit, back the other way)")
                q_ref[g.arm], first[g.arm] = q, False
                slack[g.arm] = np.minimum(slack[g.arm], joint_slack(state.kin[g.arm], q_ref[g.arm]))
    return q_ref, slack


def make_throw_plan(index: int, preset: str, tis: Any, stitch_index: int, state: SutureState, robots: dict,
                    camera: Any, T_C_NC_home: np.ndarray, cfg: SuturingConfig,
                    needle_plan: NeedlePlan | None = None) -> ThrowPlan:
    """The plan of one throw; ValueError (the surgeon's reason) when the path is infeasible or no
    choice keeps every waypoint inside both arms' joint limits.

    What the paper leaves free is chosen here with every joint checked against its limits (encoder
    coordinates, through the registered base and joint offsets, ``limit_margin`` kept) over the whole
    needle path before the plan is proposed: how far the stitch turns the needle before the regrasp
    (φ_end: the planned amount first, then shorter down to ``min_expose_length`` of needle out, then
    longer up to the plan's hand-off angle) and where on the exposed arc the extracting arm grasps
    (ψ, ranked by how well the tip stays in view, :func:`rank_extract_grasps`). The first pair that
    both arms reach for the approach, stitch, regrasp, extraction and hand-off is the plan; the
    plan's ``choices`` say which, what was passed over and why. ``needle_plan``: the needle path
    to use instead of eq. 2's optimum (the surgeon's edit, :func:`edit_needle_plan`)."""
    t0 = time.perf_counter()
    ins, ext = state.arms
    st = tis.stitches[stitch_index]
    tissue = _stitch_tissue(tis, stitch_index, cfg)
    plan = plan_fixed(tissue, cfg.needle, preset_xi(preset)) if needle_plan is None else needle_plan
    if isinstance(plan, InfeasiblePlan):
        raise ValueError(f"no needle path for throw {index}: {plan.reason}")
    plan_ms = (time.perf_counter() - t0) * 1e3
    path = plan.path
    T_C_S = np.asarray(st.T_C_S, dtype=float)

    def nc(phi: float) -> np.ndarray:
        return T_C_S @ path.T_S_NC(phi) @ make_T(R_FLIP)

    def arc(a: float, b: float) -> list[float]:
        m = max(1, int(np.ceil(abs(b - a) / cfg.step_angle)))
        return list(np.linspace(a, b, m + 1)[1:])

    phi_pre = path.phi_entry + cfg.approach_angle
    # the approach is a transit: its poses are spaced evenly in the joints (through the registered
    # kinematics: a Cartesian interpolation can swing the wrist through its ±90° limit and singularity; the
    # home pose is near it) from where the arm is to a pose straight above the pre-entry pose, then the
    # needle comes straight down onto it. A joint-space path swings the held needle about the grasper:
    # carried from where the registration left it (near the tissue) it drove the tip into the phantom away
    # from the entry, the phantom could not give along that face and the grasp slipped. So every transit pose
    # whose needle is lower than ``approach_clearance`` above the planner's tissue surfaces is raised along
    # their normal y_S (where the needle starts lower, no lower than it starts at first), the path between
    # them checked densely; each height of ``approach_heights`` above the pre-entry pose is tried, the
    # lowest first (the joint limits; the markers in view there).
    kin_i = state.kin[ins]
    T_E_NC = state.T_E_Gr[ins] @ state.T_Gr_NC[ins]
    q_home = {a: _q6(robots[a]) for a in (ins, ext)}
    T_S_C = inv_T(T_C_S)
    t_arc = np.linspace(-path.arc_angle, 0.0, 24)
    arc_NC = path.radius * np.column_stack([np.cos(t_arc), np.sin(t_arc), np.zeros_like(t_arc)])
    up = T_C_S[:3, 1]

    def needle_height(T_C_NC: np.ndarray) -> float:
        return float(np.min(height_above_tissue(transform_points(T_S_C @ T_C_NC, arc_NC), tissue)))

    def raised(T: np.ndarray, h: float) -> np.ndarray:
        return make_T(T[:3, :3], T[:3, 3] + max(0.0, h - needle_height(T)) * up)

    T_start = state.T_C_B[ins] @ kin_i.fk(q_home[ins]) @ T_E_NC
    T_pre = nc(phi_pre)
    approach, why_not = None, []
    h0 = needle_height(T_start)
    n = cfg.approach_steps

    def required(s: float) -> float:
        """The least needle height over the tissue model at a fraction ``s`` of the transit: where the
        needle starts lower than ``approach_clearance`` (the model's planes extend past the phantom), no
        lower than it starts, rising to the clearance over the first third."""
        return cfg.approach_clearance if h0 >= cfg.approach_clearance else h0 - 5e-4 + min(s / 0.3, 1.0) * (
            cfg.approach_clearance - h0 + 5e-4)

    for h in cfg.approach_heights:
        T_b = raised(T_pre, h)
        try:
            q_b = ik_with_margin(kin_i, inv_T(state.T_C_B[ins]) @ T_b @ inv_T(T_E_NC), q_home[ins], cfg.limit_margin)
        except ValueError as e:
            why_not.append(f"{h * 1e3:.0f} mm above the pre-entry pose: {e}")
            continue
        poses, qs, q, bad = [], [q_home[ins]], q_home[ins], ""
        for s_k in np.linspace(0.0, 1.0, n + 1)[1:]:
            T = state.T_C_B[ins] @ kin_i.fk(q_home[ins] + s_k * (q_b - q_home[ins])) @ T_E_NC
            T = make_T(T[:3, :3], T[:3, 3] + max(0.0, required(s_k) - needle_height(T)) * up)   # raised where low
            try:
                q = ik_with_margin(kin_i, inv_T(state.T_C_B[ins]) @ T @ inv_T(T_E_NC), q, cfg.limit_margin)
            except ValueError as e:
                bad = f"the transit raised at {s_k:.0%} of the way: {e}"
                break
            poses.append(T)
            qs.append(q)
        if not bad:             # between the waypoints the arm moves in the joints: checked densely
            for k in range(n):
                for u in np.linspace(0.0, 1.0, 5)[1:]:
                    s_u = (k + u) / n
                    hh = needle_height(state.T_C_B[ins] @ kin_i.fk(qs[k] + u * (qs[k + 1] - qs[k])) @ T_E_NC)
                    if hh < required(s_u) - 5e-4:
                        bad = (f"the transit takes the needle to {hh * 1e3:.1f} mm above the tissue model at "
                               f"{s_u:.0%} of the way (needs {required(s_u) * 1e3:.1f} mm)")
                        break
                if bad:
                    break
        if not bad and not graspers_in_view({ins: T_b @ inv_T(state.T_Gr_NC[ins])}, camera, cfg.grasper):
            bad = "the grasper's markers out of view"
        if bad:
            why_not.append(f"{h * 1e3:.0f} mm above the pre-entry pose: {bad}")
            continue
        approach = [Waypoint(goals=(Goal(arm=ins, T=T, carry=True),)) for T in poses]
        n_down = int(np.ceil(np.linalg.norm(T_b[:3, 3] - T_pre[:3, 3]) / cfg.approach_straight_step))
        if n_down:
            approach += [Waypoint(goals=(Goal(arm=ins, T=T, carry=True),)) for T in interpolate_pose(T_b, T_pre, n_down)]
        approach[-1] = Waypoint(goals=(Goal(arm=ins, T=T_pre, carry=True),))
        break
    if approach is None:
        raise ValueError(f"throw {index}: target outside {ins}'s workspace at step 'enter' (the approach): "
                         + "; ".join(why_not))
    approach += [Waypoint(goals=(Goal(arm=ins, T=nc(f), carry=True),), record=True) for f in arc(phi_pre, path.phi_entry)]
    # the stitch goes past the plan's hand-off angle (l_g out on each side) until ``expose_length`` of
    # needle is out of the exit, for a grasp that leaves the tip in view, while the inserting grasper
    # stays ``clear_length`` from the entry (its grasp point is at S angle φ_tip − ψ_ins)
    r_n = path.radius
    psi_ins = -float(np.arctan2(state.T_Gr_NC[ins][1, 0], state.T_Gr_NC[ins][0, 0]))
    phi_default = min(path.phi_handoff, max(path.phi_exit - cfg.expose_length / r_n,
                                            path.phi_entry + cfg.clear_length / r_n + psi_ins))
    # the tip turns toward decreasing φ (clockwise about z_S): a shorter stitch ends at a larger φ_end,
    # at least ``min_expose_length`` of needle out; a longer one at a smaller, the inserting grasper kept
    # ``clear_length`` from the entry
    phi_short = path.phi_exit - cfg.min_expose_length / r_n
    phi_long = path.phi_entry + cfg.clear_length / r_n + psi_ins
    n_short = max(0, int(np.floor((phi_short - phi_default) / cfg.step_angle + 1e-9)))
    n_long = min(cfg.longer_stitch_steps, max(0, int(np.floor((phi_default - phi_long) / cfg.step_angle + 1e-9))))
    phi_ends = ([phi_default] + [phi_default + (i + 1) * cfg.step_angle for i in range(n_short)]
                + [phi_default - (i + 1) * cfg.step_angle for i in range(n_long)])
    T_Gr_NC_ins = state.T_Gr_NC[ins]
    out = make_T(np.eye(3), [cfg.grasp_standoff, 0.0, 0.0])
    passed: list[str] = []
    chosen = None
    for phi_end in phi_ends:
        stitch = [Waypoint(goals=(Goal(arm=ins, T=nc(f), carry=True),), record=True) for f in arc(path.phi_entry, phi_end)]
        try:
            q_ins = check_reach(state, [("enter", approach), ("stitch", stitch)], {ins: T_Gr_NC_ins},
                                {ins: q_home[ins]}, cfg)[0][ins]
        except ValueError as e:
            passed.append(f"stitch turned {np.degrees(abs(phi_end - path.phi_entry)):.0f}°: {e}")
            continue
        ranked = rank_extract_grasps(nc(phi_end), phi_end, path.phi_exit, camera, cfg)
        # the extracting grasper's markers must stay in view at its pre-grasp and grasp (the vision loop
        # servoes it there): a grasp near the exit can put a marker under the tissue surface (the rig's arms
        # pass through the phantom, which then hides it; seen on dev seed 7 000 002), and a marker behind
        # its own wrist clevis, the inserting grasper or a shaft is covered — such ψ go after the others
        # (rank kept within each)
        G1_end = nc(phi_end) @ inv_T(T_Gr_NC_ins)
        segs_ins = tool_segments(state, ins, q_ins)
        marks = np.vstack([cfg.grasper.green, cfg.grasper.blue])

        def ext_markers_seen(psi: float) -> bool:
            G = nc(phi_end) @ inv_T(T_Gr_NC_at(psi, cfg.grasper))
            for T in (G @ out, G):
                if float(np.min(height_above_tissue(transform_points(T_S_C @ T, marks), tissue))) < cfg.marker_clearance:
                    return False
                try:
                    q = ik_with_margin(state.kin[ext], inv_T(state.T_C_B[ext]) @ T @ inv_T(state.T_E_Gr[ext]),
                                       q_home[ext], cfg.limit_margin)
                except ValueError:
                    return True          # out of reach: the reach check below passes it over and says why
                if not markers_visible(T, camera, cfg.grasper, tool_segments(state, ext, q) + segs_ins, (G1_end,)):
                    return False
            return True

        seen = [ext_markers_seen(psi) for psi, _ in ranked]
        ranked = [r for r, v in zip(ranked, seen) if v] + [r for r, v in zip(ranked, seen) if not v]
        n_seen = int(sum(seen))
        for i_psi, (psi, _) in enumerate(ranked):
            G2 = nc(phi_end) @ inv_T(T_Gr_NC_at(psi, cfg.grasper))
            # the extracting arm waits out of the inserting arm's way, ``park_distance`` radially out
            # from its grasp (or less far, where that pose is outside its reach; or where it is)
            park = None
            for f in (1.0, 0.6, 0.3):
                P = G2 @ make_T(np.eye(3), [f * cfg.park_distance, 0.0, 0.0])
                try:
                    ik_with_margin(state.kin[ext], inv_T(state.T_C_B[ext]) @ P @ inv_T(state.T_E_Gr[ext]), q_home[ext],
                                   cfg.limit_margin)
                except ValueError:
                    continue
                park = P
                break
            parked = [Waypoint(goals=(Goal(arm=ext, T=park, servo=False),))] if park is not None else []
            # a grasp: servo through the pre-grasp to the grasp pose with the jaws closed (the markers on
            # the two jaws form the CAD rectangle only then; the arms touch nothing), then open and close
            # there, "staying stationary" (§III-B.2)
            X2 = inv_T(T_Gr_NC_at(psi, cfg.grasper))              # ᴺᶜT_Gr of the extracting grasp
            regrasp = [Waypoint(goals=(Goal(arm=ext, T=G2 @ out, on_needle=X2 @ out),)),
                       Waypoint(goals=(Goal(arm=ext, T=G2, on_needle=X2),)),
                       Waypoint(goals=(Goal(arm=ext, T=G2, jaw="open", servo=False, on_needle=X2),)),
                       Waypoint(goals=(Goal(arm=ext, T=G2, jaw="close", servo=False, on_needle=X2),), grasped_by=ext),
                       Waypoint(goals=(Goal(arm=ins, jaw="open"),), holder_after=ext)]
            G1_hand = nc(phi_end) @ inv_T(T_Gr_NC_ins)
            phi_out = path.phi_exit - path.arc_angle - cfg.extract_margin
            extract = [Waypoint(goals=(Goal(arm=ins, T=G1_hand @ out, jaw="close", servo=False),))]
            extract += [Waypoint(goals=(Goal(arm=ext, T=nc(f), carry=True),), record=True) for f in arc(phi_end, phi_out)]
            lift = make_T(np.eye(3), T_C_S[:3, 1] * cfg.lift) @ nc(phi_out)
            extract.append(Waypoint(goals=(Goal(arm=ext, T=lift, carry=True),)))
            T_plan = {ins: T_Gr_NC_ins, ext: T_Gr_NC_at(psi, cfg.grasper)}
            try:
                check_reach(state, [("enter", parked), ("regrasp", regrasp), ("extract", extract)], T_plan,
                            {ins: q_ins, ext: q_home[ext]}, cfg)
            except ValueError as e:
                passed.append(f"stitch turned {np.degrees(abs(phi_end - path.phi_entry)):.0f}°, extracting grasp "
                              f"ψ {np.degrees(psi):.0f}°: {e}")
                continue
            T_hand = choose_handoff(T_C_NC_home, lift, transform_points(T_C_S, path.centre)
                                    + cfg.handoff_height * T_C_S[:3, 1], T_plan, ext, state, robots, camera, cfg,
                                    T_C_S=T_C_S, tissue=tissue)
            G1_home = T_hand @ inv_T(T_Gr_NC_ins)
            handoff = [Waypoint(goals=(Goal(arm=ext, T=T, carry=True),)) for T in interpolate_pose(lift, T_hand, 3)]
            X1 = inv_T(T_Gr_NC_ins)
            handoff += [Waypoint(goals=(Goal(arm=ins, T=G1_home @ out, on_needle=X1 @ out),)),
                        Waypoint(goals=(Goal(arm=ins, T=G1_home, on_needle=X1),)),
                        Waypoint(goals=(Goal(arm=ins, T=G1_home, jaw="open", servo=False, on_needle=X1),)),
                        Waypoint(goals=(Goal(arm=ins, T=G1_home, jaw="close", servo=False, on_needle=X1),),
                                 grasped_by=ins),
                        Waypoint(goals=(Goal(arm=ext, jaw="open"),), holder_after=ins)]
            G2_home = T_hand @ inv_T(T_Gr_NC_at(psi, cfg.grasper))
            handoff.append(Waypoint(goals=(Goal(arm=ext, T=G2_home @ out, jaw="close", servo=False),)))
            waypoints = {"enter": parked + approach, "stitch": stitch, "regrasp": regrasp, "extract": extract,
                         "handoff": handoff}
            try:                                 # the whole throw in execution order, both arms chained
                _, slack = check_reach(state, list(waypoints.items()), T_plan, q_home, cfg)
            except ValueError as e:
                passed.append(f"stitch turned {np.degrees(abs(phi_end - path.phi_entry)):.0f}°, extracting grasp "
                              f"ψ {np.degrees(psi):.0f}°: {e}")
                continue
            chosen = (phi_end, i_psi, len(ranked), psi, waypoints, slack, i_psi < n_seen)
            break
        if chosen is not None:
            break
    if chosen is None:
        why = passed[0] if len(passed) == 1 else f"{passed[0]}; … ({len(passed)} choices tried, the last: {passed[-1]})"
        raise ValueError(f"throw {index}: no stitch end or extracting grasp keeps both arms inside their joint limits "
                         f"(encoder coordinates, registered offsets, margin kept): {why}")
    phi_end, i_psi, n_psi, psi, waypoints, slack, ext_seen = chosen
    from core.robots.raven import JOINT_NAMES

    limit = {}
    for a, s in slack.items():
        j = int(np.argmin(np.where(np.arange(6) == 2, np.inf, s)))          # the revolute joints (rad)
        limit[a] = {"joint": JOINT_NAMES[j], "slack_rad": float(s[j]), "insertion_slack_m": float(s[2])}
    choices = {"stitch_turn_rad": float(abs(phi_end - path.phi_entry)),
               "stitch_turn_default_rad": float(abs(phi_default - path.phi_entry)),
               "exposed_m": float(max(path.phi_exit - phi_end, 0.0) * r_n),
               "psi_extract_rank": i_psi + 1, "psi_candidates": n_psi, "extract_markers_in_view": bool(ext_seen),
               "passed_over": passed[:8],
               "passed_over_count": len(passed), "closest_to_limit": limit,
               "why": ("the planned stitch end and the extracting grasp that best keeps the tip in view"
                       if not passed else f"{len(passed)} choice{'s' if len(passed) > 1 else ''} passed over "
                       f"(a joint past its limit): {passed[0]}")}
    return ThrowPlan(index=index, preset=preset, inserting=ins, extracting=ext, tissue=tissue, needle_plan=plan,
                     T_C_S=T_C_S, I_d=np.asarray(st.I_d), O_d=np.asarray(st.O_d), E_i=np.asarray(st.E_i),
                     E_o=np.asarray(st.E_o), psi_extract=psi, waypoints=waypoints, plan_ms=plan_ms, choices=choices)


def throw_steps(plan: ThrowPlan) -> tuple[Step, ...]:
    k, d = plan.index, plan.digest
    return (Step(id=f"enter-{k}", name=f"throw {k}: approach and enter perpendicularly", kind=StepKind.ACKNOWLEDGE,
                 digest=d, description=f"{plan.inserting} carries the needle above the planned entry and enters"),
            Step(id=f"stitch-{k}", name=f"throw {k}: stitch (hold the pedal)", kind=StepKind.HOLD_TO_RUN, digest=d,
                 description="fixed-centre rotation to the hand-off angle under the vision-based controller"),
            Step(id=f"regrasp-{k}", name=f"throw {k}: extracting arm grasps the needle", kind=StepKind.ACKNOWLEDGE,
                 digest=d, description=f"{plan.extracting} grasps the exposed needle; {plan.inserting} lets go"),
            Step(id=f"extract-{k}", name=f"throw {k}: extract", kind=StepKind.ACKNOWLEDGE, digest=d,
                 description=f"{plan.extracting} pulls the needle out along its circle and lifts it"),
            Step(id=f"handoff-{k}", name=f"throw {k}: hand off", kind=StepKind.ACKNOWLEDGE, digest=d,
                 description=f"{plan.extracting} hands the needle back to {plan.inserting}"))


def setup_steps(plan: SetupPlan) -> tuple[Step, ...]:
    d = plan.digest
    out = [Step(id="grasp-needle", name="grasp the needle with the inserting arm", kind=StepKind.ACKNOWLEDGE, digest=d,
                description=f"{plan.inserting} closes its jaws on the needle ({plan.extracting} closes its own: the "
                            "markers on its two jaws are a grasper frame only when closed)")]
    out += [Step(id=f"register-{i + 1}", name=f"registration pose {i + 1} of {len(plan.samples)}",
                 kind=StepKind.AUTOMATIC, digest=d, description="both arms; grasper markers measured (eq. 4–10)")
            for i in range(len(plan.samples))]
    return tuple(out)


# ----------------------------------------------------------------------------- edited and stale throw plans

#: what a surgeon's edit of a throw plan may name (``Supervisor.edit_plan``; docs/plans.md)
THROW_EDIT_FIELDS = ("entry_px", "exit_px", "e_in_mm", "e_out_mm")


@dataclass(frozen=True, kw_only=True)
class ThrowReplanConfig:
    """The surgeon's edits of a throw plan and when a throw plan is stale (issue 14; docs/plans.md).

    Edit: a pixel dropped within ``edit_px`` of the image of a tissue surface's line in the needle
    plane (the plane normal to the wound through the stitch's marks, where the needle moves) is
    placed on that line; the planned entry and exit points must lie inside the left image cropped by
    ``image_crop`` on each side (the workspace the camera sees). Recheck: the tissue's marks seen again
    on a fresh render, fitted to those the throw was planned on
    (:func:`~core.perception.tissue_tracking.track_marks`: after the registration the arms hide some);
    the plan is stale when its entry I_a or exit O_a, carried by that motion, is more than ``shift``
    (m) from where it was planned, or too few marks are found near where they were. Undisturbed they
    move by 0.016–0.023 mm on suture-hard seed 7 000 000, the phantom slid 1 mm / 3 mm by 1.05 / 2.95 mm:
    1 mm separates the two and is well inside the planner's clearance (h_ti = 2 mm).
    ``steps``: the guarded steps (``<step>-<throw>``): the approach and entry only (see docs/plans.md).
    ``max_replans``: plans withdrawn in a row before the session fails ("the tissue keeps moving").
    """

    edit_px: float = 15.0
    image_crop: float = 0.05
    shift: float = 0.001
    steps: tuple[str, ...] = ("enter",)
    max_replans: int = 3

    def __post_init__(self) -> None:
        if not (self.edit_px > 0 and 0 <= self.image_crop < 0.5 and self.shift > 0 and self.max_replans >= 0):
            raise ValueError(f"ThrowReplanConfig: edit_px and shift must be positive, image_crop in [0, 0.5), "
                             f"max_replans ≥ 0; got {self!r}")


def _surface_line(tissue: TissueGeometry, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(desired point, unit direction toward the wound, outward normal) of the entry or exit surface
    in S (Fig. 3): I_d, t_i, n_i or O_d, t_o, n_o."""
    c, s, h = np.cos(tissue.theta), np.sin(tissue.theta), tissue.l_io / 2
    if side == "entry":
        return np.array([h, 0.0, 0.0]), np.array([-c, s, 0.0]), np.array([s, c, 0.0])
    return np.array([-h, 0.0, 0.0]), np.array([c, s, 0.0]), np.array([-s, c, 0.0])


def surface_offset_from_pixel(uv: Any, side: str, plan: ThrowPlan, camera: Any, max_px: float) -> float:
    """e (m, along the ``side`` ("entry"/"exit") surface from I_d or O_d, positive toward the wound, as
    eq. 1's e_in, e_out) of the left-image pixel ``uv``: its ray meets the surface plane (through
    the line and the wound's direction z_S), and the point is taken onto the line in the needle plane
    (z_S = 0). ValueError when the ray misses the surface or the pixel is more than ``max_px`` from
    the line's image."""
    uv = np.asarray(uv, dtype=float).reshape(2)
    P0, t, n = _surface_line(plan.tissue, side)
    T_S_C = inv_T(plan.T_C_S)
    ray = T_S_C[:3, :3] @ camera.backproject(uv[None], 1.0)[0]
    o = T_S_C[:3, 3]
    den = float(n @ ray)
    lam = float(n @ (P0 - o)) / den if abs(den) > 1e-9 else -1.0
    if not lam > 0:
        raise ValueError(f"{side}_px ({uv[0]:.0f}, {uv[1]:.0f}) does not look at the {side} side's tissue surface")
    e = float(t @ (o + lam * ray - P0))
    on = camera.project(plan.cam(P0 + e * t)[None])[0]
    d = float(np.linalg.norm(on - uv))
    if d > max_px:
        raise ValueError(f"{side}_px ({uv[0]:.0f}, {uv[1]:.0f}) is {d:.0f} px from the {side} surface's line in the "
                         f"needle plane (at most {max_px:.0f} px): the needle moves in the plane normal to the wound "
                         "through the stitch's marks I_d, O_d")
    return e


def throw_edit_form(value: Any) -> dict:
    """A throw plan edit of the right form (:data:`THROW_EDIT_FIELDS`: ``entry_px`` or ``e_in_mm``, and/or
    ``exit_px`` or ``e_out_mm``; pixels as two finite numbers, mm as one) as {field: array or float};
    ValueError saying what is wrong."""
    if not isinstance(value, dict) or not value or set(value) - set(THROW_EDIT_FIELDS) or (
            {"entry_px", "e_in_mm"} <= set(value)) or ({"exit_px", "e_out_mm"} <= set(value)):
        raise ValueError(f"a suture plan edit names entry_px or e_in_mm and/or exit_px or e_out_mm; got {value!r}")
    out: dict = {}
    for name, x in value.items():
        try:
            a = np.asarray(x, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            a = np.array([np.nan])
        want = 2 if name.endswith("_px") else 1
        if a.shape != (want,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be {'two finite pixel coordinates [u, v]' if want == 2 else 'a finite number (mm)'}, "
                             f"got {x!r}")
        out[name] = a if want == 2 else float(a[0])
    return out


def edit_needle_plan(plan: ThrowPlan, value: Any, camera: Any, needle: Needle,
                     cfg: ThrowReplanConfig = ThrowReplanConfig()) -> NeedlePlan:
    """The needle path of ``plan`` with the surgeon's entry and/or exit point: ``{"entry_px": [u, v]}``
    / ``{"exit_px": [u, v]}`` (left-image pixels, placed on the surface's line in the needle plane,
    :func:`surface_offset_from_pixel`) or ``{"e_in_mm": e}`` / ``{"e_out_mm": e}`` (eq. 1's offsets from
    the marked I_d, O_d along the surface, positive toward the wound; mm). The point not named stays
    where ``plan`` has it. The path through both (:func:`core.planning.needle_path.plan_through`) must
    keep the constraints of eq. 3, and both points the image bounds (``image_crop``). ValueError with
    the reason otherwise (the edit's form, or the rule it breaks)."""
    form = throw_edit_form(value)
    r_s = plan.needle_plan.r_s
    e = {"entry": r_s.e_in, "exit": r_s.e_out}
    for side, px, mm in (("entry", "entry_px", "e_in_mm"), ("exit", "exit_px", "e_out_mm")):
        if px in form:
            e[side] = surface_offset_from_pixel(form[px], side, plan, camera, cfg.edit_px)
        elif mm in form:
            e[side] = form[mm] * 1e-3
    out = plan_through(plan.tissue, needle, plan.needle_plan.xi, e["entry"], e["exit"])
    if isinstance(out, InfeasiblePlan):
        raise ValueError(f"throw {plan.index}: {out.reason}")
    m = cfg.image_crop
    lo, hi = np.array([m * camera.width, m * camera.height]), np.array([(1 - m) * camera.width, (1 - m) * camera.height])
    for side, P in (("entry", out.path.entry), ("exit", out.path.exit)):
        uv = camera.project(plan.cam(P)[None])[0]
        if not (np.all(uv >= lo) and np.all(uv <= hi)):
            raise ValueError(f"throw {plan.index}: the {side} point would be at ({uv[0]:.0f}, {uv[1]:.0f}) px, outside "
                             f"the image cropped by {m * 100:.0f} % (the workspace the camera sees)")
    return out


def throw_plan_moved(plan: ThrowPlan, motion: Any, cfg: ThrowReplanConfig = ThrowReplanConfig()) -> tuple[str | None, float]:
    """Why ``plan`` no longer fits the tissue seen now, or None; and how far (m) its entry or exit point
    moved. ``motion``: the tissue's marks tracked again against those the plan was made on
    (:class:`~core.perception.tissue_tracking.MarkMotion`), or the reason they could not be."""
    if not hasattr(motion, "moved"):
        return f"the tissue can no longer be tracked: {motion}", float("inf")
    path = plan.needle_plan.path
    moved = dict(zip(("entry", "exit"), (float(d) for d in motion.moved(np.stack([plan.cam(path.entry),
                                                                                   plan.cam(path.exit)])))))
    name = max(moved, key=moved.get)
    if moved[name] > cfg.shift:
        return (f"the tissue moved: the planned {name} point is now {moved[name] * 1e3:.1f} mm from where it was "
                f"planned (tolerance {cfg.shift * 1e3:.1f} mm)"), moved[name]
    return None, moved[name]


def _marks_job(tis: Any, k: int):
    """Perception job: the tissue's marks on a fresh render against those of ``tis`` (throw ``k``'s own
    I_d, O_d required) → :class:`~core.perception.tissue_tracking.MarkMotion` or the reason."""
    from core.perception.tissue_tracking import mark_points, track_marks

    reference = mark_points(tis)
    required = ()

    def job(ctx: PerceiveContext):
        frame = ctx.render()
        try:
            return track_marks(frame.left, frame.right, frame.camera, reference, required=required)
        except ValueError as e:
            return str(e)
    return job


class _JointsAtPlan:
    """A robot as its encoders read when its throw was planned: what an edit re-plans from on the
    perception worker (the arms do not move before the plan's first acknowledgement, and the worker
    must not touch the simulator)."""

    def __init__(self, robot: Any) -> None:
        self._q = np.asarray(robot.measured_jp(), dtype=float).copy()
        self.arm = robot.arm

    def measured_jp(self) -> np.ndarray:
        return self._q.copy()


# ----------------------------------------------------------------------------- perception jobs

def _tissue_job(cfg: SuturingConfig):
    def job(ctx: PerceiveContext):
        from core.perception.tissue_tracking import track_tissue

        t0 = time.perf_counter()
        frame = ctx.render()
        last = None
        for side in ("right", "left"):
            try:
                tis = track_tissue(frame.left, frame.right, frame.camera, entry_side=side)
            except ValueError as e:
                last = str(e)
                continue
            # the markers must face the camera through the stitch: z_S pointing away from it
            T = tis.stitches[0].T_C_S
            if float(T[:3, 2] @ T[:3, 3]) > 0:
                return tis, frame, (time.perf_counter() - t0) * 1e3
            last = "the needle plane would turn the grasper markers away from the camera on either entry side"
        return last, frame, (time.perf_counter() - t0) * 1e3
    return job


def _sample_job(predicted: dict, holder: str, geometry: GrasperGeometry):
    def job(ctx: PerceiveContext):
        frame = ctx.render()
        return measure_graspers(frame.left, frame.right, frame.camera, predicted, geometry, tip_for=holder), frame
    return job


# ----------------------------------------------------------------------------- the gesture

class SuturingGesture:
    """Paper 001's bimanual suturing on the Raven pair, as a program the supervisor drives.

    ``inserting`` / ``extracting``: the arms (default: ``rig.spec.suture.inserting`` or
    ``raven_left``, and the other); ``config``: :class:`SuturingConfig` (or its fields as keywords,
    e.g. ``controller="kinematic"``); ``seed``: the registration's sample poses; ``replan``:
    :class:`ThrowReplanConfig` (the surgeon's edits of a throw plan, when a throw plan is stale).
    """

    name = "suturing"
    main_robot = "raven_left"

    def __init__(self, *, inserting: str | None = None, extracting: str | None = None,
                 config: SuturingConfig | None = None, seed: int = 0, replan: ThrowReplanConfig | None = None,
                 **overrides: Any) -> None:
        self.config = replace(config or SuturingConfig(), **overrides)
        self.replan = replan or ThrowReplanConfig()
        self.inserting, self.extracting, self.seed = inserting, extracting, int(seed)
        self.state: SutureState | None = None
        self.throws: list[dict] = []

    def versions(self) -> dict:
        return {}

    def _arms(self, rig: Any) -> tuple[str, str]:
        names = list(rig.robots)
        sut = getattr(getattr(rig, "spec", None), "suture", None)
        ins = self.inserting or getattr(sut, "inserting", None) or ("raven_left" if "raven_left" in names else names[0])
        ext = self.extracting or next(n for n in names if n != ins)
        for a in (ins, ext):
            if a not in rig.robots:
                raise ValueError(f"the rig has no robot {a!r} (robots: {', '.join(names)})")
        return ins, ext

    def _setup_plan(self, rig: Any, S: SutureState, preset: str, tis: Any = None) -> SetupPlan:
        """The registration's poses: about each arm's start pose when its grasper is predicted in both
        images (``view_margin_px`` inside), else about a centre ``registration_height`` above the first stitch,
        ``registration_offset`` along x_S (the inserting arm above the stitch, the extracting arm
        toward the exit side), in the arm's start orientation — where both cameras see the markers."""
        rng = np.random.default_rng([self.seed, 0x5E7])
        cfg = self.config
        samples, goals = [], []
        start = {a: S.predicted_T_C_Gr(rig.robots[a], a) for a in S.arms}
        if tis is not None and tis.stitches:
            T_C_S = np.asarray(tis.stitches[0].T_C_S, dtype=float)
            cam = rig.camera
            for a, off in zip(S.arms, cfg.registration_offset):
                uv = np.vstack([cam.project(start[a][:3, 3][None], right=rr) for rr in (False, True)])
                m = cfg.view_margin_px
                if np.all((uv >= m) & (uv <= np.array([cam.width - m, cam.height - m]))):
                    continue                             # already in both views: register where it is
                p = T_C_S[:3, 3] + cfg.registration_height * T_C_S[:3, 1] + off * T_C_S[:3, 0]
                start[a] = self._registration_centre(rig, S, a, start[a], p, T_C_S[:3, 1])
        if tis is not None and tis.stitches:          # first lift the needle straight off the tissue
            y_S = np.asarray(tis.stitches[0].T_C_S, dtype=float)[:3, 1]
            a = S.arms[0]
            T_lift = S.predicted_T_C_Gr(rig.robots[a], a)
            T_lift = make_T(T_lift[:3, :3], T_lift[:3, 3] + cfg.lift_first * y_S)
            try:
                q_lift = rig.robots[a].arm.ik(inv_T(S.T_C_B_nominal[a]) @ T_lift @ inv_T(S.T_E_Gr[a]),
                                              q_ref=_q6(rig.robots[a]))
            except ValueError:                   # no lift within this arm's reach: it registers without one
                q_lift = None
            if q_lift is not None:
                samples.append({a: T_lift})
                goals.append({a: q_lift})
        for i in range(cfg.registration_samples):
            s, q = {}, {}
            for a in S.arms:
                robot = rig.robots[a]
                T0 = start[a]
                last = None
                for attempt in range(30):                # a draw the arm reaches; the centre itself last
                    if i == 0 or attempt == 29:
                        dT = np.eye(4)
                    else:
                        axis = rng.normal(size=3)
                        dT = make_T(Rotation.from_rotvec(cfg.sample_rotation * rng.uniform(0.3, 1.0)
                                                         * axis / np.linalg.norm(axis)).as_matrix(),
                                    rng.uniform(-cfg.sample_translation, cfg.sample_translation, 3))
                    T = make_T(T0[:3, :3] @ dT[:3, :3], T0[:3, 3] + dT[:3, 3])
                    try:
                        q[a] = robot.arm.ik(inv_T(S.T_C_B_nominal[a]) @ T @ inv_T(S.T_E_Gr[a]), q_ref=_q6(robot))
                    except ValueError as e:
                        last = e
                        continue
                    s[a] = T
                    break
                if a not in s:
                    raise ValueError(f"{a}'s registration centre: {last}")
            samples.append(s)
            goals.append(q)
        return SetupPlan(preset=preset, inserting=S.arms[0], extracting=S.arms[1], samples=tuple(samples),
                         joint_goals=tuple(goals))

    def _registration_centre(self, rig: Any, S: SutureState, arm: str, T_start: np.ndarray, p: np.ndarray,
                             up: np.ndarray) -> np.ndarray:
        """The centre of an arm's registration poses when its start pose is out of view: at ``p`` (above
        the first stitch) in the start orientation when the arm reaches that (through its nominal
        registration: the offsets are not known yet; the draws about it are each checked again) and the
        cameras see its markers there (predicted inside both images). Else, of the poses at ``p`` or 10 mm
        higher (along ``up``, the tissue normal) or moved back toward the start pose, in the start
        orientation tilted by up to 30°
        about x_Gr and y_Gr (the marker face toward the camera; not turned about z_Gr, which would swing
        the held needle, whose place in the grasper is not registered yet, below the grasper: with the
        nominal kinematics ≈ 20 mm low that put it into the tissue), reachable with half
        ``sample_rotation`` of room on the tool joints (for the draws about it) and with the markers in
        both views: the highest, then the one with the most room. ValueError with the reason."""
        cfg, robot, cam = self.config, rig.robots[arm], rig.camera
        T_B_C = inv_T(S.T_C_B_nominal[arm])
        best, best_key, last = None, None, "no candidate"
        tilts = np.radians([0.0, 15.0, -15.0, 30.0, -30.0])
        for lam in (0.0, 0.25, 0.5):
            for dh in (0.0, 0.01):
                pos = (1 - lam) * np.asarray(p, dtype=float) + lam * T_start[:3, 3] + dh * np.asarray(up, dtype=float)
                for tx in tilts:
                    for ty in tilts:
                        R = T_start[:3, :3] @ Rotation.from_euler("xy", [tx, ty]).as_matrix()
                        T = make_T(R, pos)
                        try:
                            q = robot.arm.ik(T_B_C @ T @ inv_T(S.T_E_Gr[arm]), q_ref=_q6(robot))
                        except ValueError as e:
                            last = str(e)
                            continue
                        if not graspers_in_view({arm: T}, cam, cfg.grasper, margin=0.0):
                            last = "the markers would be outside a camera's view"
                            continue
                        if lam == 0.0 and dh == 0.0 and tx == 0.0 and ty == 0.0:
                            return T                   # the start orientation above the stitch: as planned
                        slack = float(joint_slack(robot.arm, q)[3:].min())
                        if slack < cfg.sample_rotation / 2:
                            last = (f"{np.degrees(slack):.1f}° of room on a tool joint, the draws need "
                                    f"{np.degrees(cfg.sample_rotation / 2):.0f}°")
                            continue
                        key = (dh, -lam, slack)
                        if best_key is None or key > best_key:
                            best, best_key = T, key
        if best is None:
            raise ValueError(f"{arm}'s registration centre: no pose above the first stitch, 10 mm higher or on the way "
                             f"back to its start pose, tilted up to 30°, is reachable with room and in view "
                             f"(last: {last})")
        return best

    def program(self, rig: Any):
        """Fig. 7: tissue → preset → grasp + registration → throws → per throw the five steps and the
        measured suture."""
        cfg = self.config
        ins, ext = self._arms(rig)
        self.main_robot = ins
        S = self.state = SutureState(rig, (ins, ext), cfg)
        m: dict = {"throws_done": 0, "controller": cfg.controller}
        try:
            outcome = yield from self._program(rig, S, m)
        except Interrupted as stop:
            outcome = Outcome(stop.outcome, stop.reason)
        m["vision_iterations"] = list(S.iterations)
        yield Metrics(dict(m), figures=self.figures(m))
        return outcome

    def _fault(self, kind: str, reason: str, step: str | None = None):
        return Record("suture_fault", {"kind": kind, "reason": reason, "step": step})

    def _run(self, step_id: str, ex: Any):
        r = yield Run(step_id, ex)
        fault = getattr(ex, "fault", None)
        if not r.done and fault is not None:
            yield self._fault(fault.kind, fault.reason, step_id)
        return r

    def _program(self, rig: Any, S: SutureState, m: dict):
        cfg = self.config
        ins, ext = S.arms
        tis, frame, ms = yield Perceive(_tissue_job(cfg), "perceiving: tissue dots and wound → γ, I_d, O_d, w_w (§II-E.2)")
        if isinstance(tis, str) or tis is None:
            yield Record("detection", {"found": False, "reason": tis, "ms": ms}, {"left": frame.left})
            return Outcome("nothing_detected", f"tissue not found: {tis}")
        n_max = len(tis.stitches)
        yield Record("detection", {"found": True, "gamma_deg": float(np.degrees(tis.gamma)), "stitches": n_max, "ms": ms,
                                   "w_w_mm": [s.w_w * 1e3 for s in tis.stitches]}, {"left": frame.left})
        while True:
            inp = yield AskInput("choice", "suture: deep (ξ favours the bite depth) or point (ξ favours the entry "
                                           "and exit points)", tuple(PRESETS))
            try:
                preset_xi(inp.value)
                preset = inp.value
                break
            except ValueError as e:
                yield Refuse(str(e))
        m["preset"] = preset
        try:
            setup = self._setup_plan(rig, S, preset, tis)
        except ValueError as e:
            reason = f"a registration pose is outside an arm's workspace: {e}"
            yield self._fault("workspace", reason)
            yield Refuse(reason)
            return Outcome("failed", reason)
        yield Propose(setup, setup_steps(setup))
        r = yield from self._run("grasp-needle", JawExecutor(S, (ins, ext), "close", ins, "grasp the needle"))
        if not r.done:
            return Outcome("failed", f"step 'grasp-needle' failed: {r.reason}")
        Tb, Tc, grasps, tips = {a: [] for a in S.arms}, {a: [] for a in S.arms}, [], []
        for i, goals in enumerate(setup.joint_goals):
            r = yield from self._run(f"register-{i + 1}", JointMoveExecutor(S, goals, f"registration pose {i + 1}",
                                                                            speed=0.25 if i == 0 else 1.0))
            if not r.done:
                return Outcome("failed", f"step 'register-{i + 1}' failed: {r.reason}")
            q = {a: _q6(rig.robots[a]) for a in S.arms}
            pred = {a: S.T_C_B_nominal[a] @ rig.robots[a].arm.fk(q[a]) @ S.T_E_Gr[a] for a in S.arms}
            meas, frame = yield Perceive(_sample_job(pred, ins, cfg.grasper), f"registration sample {i + 1}: markers")
            for a in S.arms:
                if meas.get(a) is not None:
                    Tb[a].append(q[a])
                    Tc[a].append(meas[a].T_C_Gr @ inv_T(S.T_E_Gr[a]))          # eq. 4
            if meas.get(ins) is not None and meas[ins].p_C_NT is not None:
                grasps.append(meas[ins].T_C_Gr)
                tips.append(meas[ins].p_C_NT)
        reg = {}
        for a in S.arms:
            if len(Tb[a]) < 3:
                reason = f"registration of {a}: its grasper markers were seen in only {len(Tb[a])} of {len(setup.samples)} poses"
                yield self._fault("occlusion", reason, "register")
                return Outcome("failed", reason)
            # eq. 5–7 with the joints' encoder offsets (see register_base_and_offsets)
            T_C_B, off, rp, rr, kept = register_robust(rig.robots[a].arm, np.stack(Tb[a]), np.stack(Tc[a]),
                                                       S.T_C_B_nominal[a])
            S.T_C_B[a] = T_C_B
            S.kin[a] = OffsetArm(rig.robots[a].arm, off)
            S.samples[a] = [(np.asarray(q, dtype=float), T) for q, T, k in zip(Tb[a], Tc[a], kept) if k]
            S.refit_at[a] = len(S.samples[a])
            reg[a] = {"samples": len(Tb[a]), "left_out": int((~kept).sum()),
                      "rms_residual_mm": rp * 1e3, "rms_residual_deg": float(np.degrees(rr)),
                      "joint_offsets": np.round(off, 5).tolist(),
                      "change_from_nominal_mm": float(np.linalg.norm(T_C_B[:3, 3] - S.T_C_B_nominal[a][:3, 3]) * 1e3),
                      "change_from_nominal_deg": float(np.degrees(rotation_angle(T_C_B[:3, :3], S.T_C_B_nominal[a][:3, :3])))}
        if len(grasps) < 3:
            reason = f"needle-to-grasper registration: the needle tip was seen in only {len(grasps)} poses"
            yield self._fault("occlusion", reason, "register")
            return Outcome("failed", reason)
        g = cfg.grasper
        S.T_Gr_NC[ins] = register_needle_to_grasper(np.stack(grasps), np.stack(tips), g.d_x, g.d_z).T   # eq. 8–10
        yield Record("registration", {"arms": reg, "needle_samples": len(grasps),
                                      "T_Gr_NC": np.round(S.T_Gr_NC[ins], 6).tolist()})
        yield from self._refresh(rig, S, ins)
        while True:
            inp = yield AskInput("choice", f"number of throws along the wound (1–{n_max}: the tissue marks {n_max} "
                                           "entry/exit pairs)", tuple(str(i + 1) for i in range(n_max)))
            try:
                throws = parse_throws(inp.value, n_max)
                break
            except ValueError as e:
                yield Refuse(str(e))
        m["throws"] = throws
        for k in range(1, throws + 1):
            replans, edited = 0, None
            while True:                       # a withdrawn plan: the tissue tracked again, planned again
                if edited is None:
                    if k > 1 or replans:      # soft tissue moves: tracked again
                        tis, why = yield from self._tissue_again(rig, tis, k, replans)
                        if why is not None:
                            yield self._fault("plan", why)
                            return Outcome("failed", why)
                    home = S.T_C_NC()
                    if home is None:
                        reason = f"throw {k}: {ins}'s grasper markers are not in view: the needle's pose is unknown"
                        yield self._fault("occlusion", reason)
                        if k == 1 and not replans:
                            yield Refuse(reason)
                        return Outcome("failed", reason)
                    try:
                        plan = make_throw_plan(k, preset, tis, k - 1, S, rig.robots, rig.camera, home, cfg)
                    except ValueError as e:
                        kind = "workspace" if "workspace" in str(e) else "plan"
                        yield self._fault(kind, str(e))
                        if k == 1 and not replans:
                            yield Refuse(str(e))
                        return Outcome("failed", str(e))
                else:                         # the surgeon's edit of the plan shown
                    plan, edited = edited, None
                proposed = throw_steps(plan)
                guarded = tuple(s.id for s in proposed if s.id.rsplit("-", 1)[0] in self.replan.steps)
                yield Propose(plan, proposed, data={"plan_ms": plan.plan_ms},
                              recheck=self._throw_recheck(plan, tis) if guarded else None, recheck_steps=guarded,
                              edit=self._throw_edit(plan, tis, S, rig, home))
                try:
                    out = yield from self._throw(rig, S, plan, m)
                except PlanWithdrawn as w:
                    if w.replacement is not None:
                        edited = w.replacement
                        continue
                    replans += 1
                    if replans > self.replan.max_replans:
                        return Outcome("failed", f"throw {k}: the tissue keeps moving: {replans} plans withdrawn in a "
                                                 f"row (last: {w.reason})")
                    continue
                break
            if out is not None:
                return out
        return Outcome("done", f"{throws} throw{'s' if throws > 1 else ''} sutured ({preset}); the needle is back "
                               f"in {ins}'s grasper")

    def _tissue_again(self, rig: Any, tis: Any, k: int, replans: int):
        """The tissue for throw ``k`` seen again: tracked (all nine marks), else — an arm hides some —
        ``tis`` carried by the rigid motion of the marks in view (:func:`_marks_job`,
        :func:`~core.perception.tissue_tracking.carry_tissue`), else ``tis`` as it was (before a first
        plan of the throw: its recheck then judges it) or, after a withdrawal (``replans``), the reason it
        cannot be planned again. Returns (tissue, None | reason) and records how it was found."""
        from core.perception.tissue_tracking import carry_tissue, mark_points

        tis2, frame, _ = yield Perceive(_tissue_job(self.config), f"throw {k}: tissue tracking")
        if not isinstance(tis2, str) and tis2 is not None and len(tis2.stitches) >= k:
            yield Record("detection", {"found": True, "throw": k, "replan": replans,
                                       "by": "tissue tracking (all nine marks)"}, {"left": frame.left})
            return tis2, None
        motion = yield Perceive(_marks_job(tis, k), f"throw {k}: the tissue's marks in view")
        if hasattr(motion, "T"):
            moved = float(np.median(motion.moved(mark_points(tis))))
            yield Record("detection", {"found": True, "throw": k, "replan": replans,
                                       "by": f"the tissue carried by the {len(motion.matched)} marks seen again",
                                       "rms_mm": motion.rms * 1e3, "moved_mm": moved * 1e3})
            return carry_tissue(tis, motion.T, rig.camera), None
        if replans:
            return tis, f"throw {k}: the tissue is not found again after the plan was withdrawn: {tis2}; its marks: {motion}"
        return tis, None

    def _throw_recheck(self, plan: ThrowPlan, tis: Any):
        """The throw plan's recheck (perception worker): the tissue's marks on a fresh render against those
        the plan was made on (the arms may hide some now), the plan's entry and exit carried by their
        motion (:func:`throw_plan_moved`)."""
        track, rc = _marks_job(tis, plan.index), self.replan

        def job(ctx: PerceiveContext) -> str | None:
            return throw_plan_moved(plan, track(ctx), rc)[0]
        return job

    def _throw_edit(self, plan: ThrowPlan, tis: Any, S: SutureState, rig: Any, home: np.ndarray):
        """The surgeon's edit of a throw plan (:func:`edit_needle_plan`: the entry and/or exit point), re-planned
        with the gesture's own rules on the tissue it was planned on: eq. 3's constraints, the image bounds,
        then :func:`make_throw_plan`'s — both arms inside their joint limits over the whole throw. The edit
        keeps what it does not name of ``plan`` (an edited plan's other point stays where the surgeon put it)."""
        cfg, rc, camera = self.config, self.replan, rig.camera
        robots = {a: _JointsAtPlan(rig.robots[a]) for a in S.arms}

        def edit(value):
            throw_edit_form(value)                        # ValueError at once: the edit's form

            def job(ctx: PerceiveContext) -> ThrowPlan:
                needle_plan = edit_needle_plan(plan, value, camera, cfg.needle, rc)
                out = make_throw_plan(plan.index, plan.preset, tis, plan.index - 1, S, robots, camera, home, cfg,
                                      needle_plan=needle_plan)
                if out.digest == plan.digest:
                    raise ValueError("the edit leaves the plan as it is")
                return out
            return job
        return edit

    def _refresh(self, rig: Any, S: SutureState, holder: str):
        """Fresh frames of both graspers into the filters (and the tip) after a registration."""
        for a in S.arms:
            S.reset_filter(a)
        for _ in range(self.config.tip_frames):
            pred = {a: S.predicted_T_C_Gr(rig.robots[a], a) for a in S.arms}
            meas, _ = yield Perceive(_sample_job(pred, holder, self.config.grasper), "measuring the graspers")
            for a in S.arms:
                S.update(a, meas.get(a), float(getattr(rig, "time", 0.0)))

    def _register_tip(self, rig: Any, S: SutureState, arm: str, label: str, other: str | None = None):
        """ᴳʳT_NC of ``arm`` from a few frames of its grasper and the needle tip (eq. 8–10); where the
        tip is hidden in every frame (the grasper in front of it), eq. 8 with ᶜT_NC from ``other``,
        the arm that held the needle until now and has not moved (its grasper and ᴳʳT_NC) — or, where the
        tip was seen while ``other`` held the needle and neither has moved since (:meth:`SutureState.seen_tip`),
        eq. 10 with that tip: its error is then this arm's grasper measurement and grasp, not ``other``'s
        pose carried blind under the tissue (2–3° on the rig)."""
        grasps, tips, via, before = [], [], [], []
        for _ in range(self.config.tip_frames):
            pred = {a: S.estimate_T_C_Gr(a) for a in S.arms}
            meas, _ = yield Perceive(_sample_job(pred, arm, self.config.grasper), f"{label}: needle tip (eq. 8–10)")
            mm = meas.get(arm)
            if mm is not None and mm.p_C_NT is not None:
                grasps.append(mm.T_C_Gr)
                tips.append(mm.p_C_NT)
            mo = meas.get(other) if other is not None else None
            if other is not None and mo is None and S.within_blind_budget(other):
                mo = S.current_T_C_Gr(other)        # its markers under the tissue: the encoders' bridge
            else:
                mo = None if mo is None else mo.T_C_Gr
            if mm is not None and mo is not None and S.T_Gr_NC.get(other) is not None:
                via.append(inv_T(mm.T_C_Gr) @ S.tip_fixed(other, mo @ S.T_Gr_NC[other]))   # eq. 8 (tip-fixed)
                p_tip = S.seen_tip(other, mo @ S.T_Gr_NC[other])
                if p_tip is not None:
                    before.append((mm.T_C_Gr, p_tip))
        g = self.config.grasper
        if grasps:
            S.T_Gr_NC[arm] = register_needle_to_grasper(np.stack(grasps), np.stack(tips), g.d_x, g.d_z).T
            S.registration_source[arm] = "tip"
        elif before:
            T10 = register_needle_to_grasper(np.stack([b[0] for b in before]), np.stack([b[1] for b in before]),
                                             g.d_x, g.d_z).T
            if via:           # its plane tilted about the slot–tip chord to eq. 8's normal (see tilt_to_normal)
                from core.geometry.registration import absolute_orientation, theta_points

                T8 = absolute_orientation(np.tile(theta_points(np.eye(4)), (len(via), 1)),
                                          np.vstack([theta_points(T) for T in via])).T
                T10 = tilt_to_normal(T10, T8[:3, 2], np.array([g.slot_x, 0.0, -g.d_z]), g.needle_radius)
            S.T_Gr_NC[arm] = T10
            S.registration_source[arm] = f"tip seen while {other} held it"
        elif via:
            from core.geometry.registration import absolute_orientation, theta_points

            S.T_Gr_NC[arm] = absolute_orientation(np.tile(theta_points(np.eye(4)), (len(via), 1)),
                                                  np.vstack([theta_points(T) for T in via])).T
            S.registration_source[arm] = other
        else:
            return False
        S.reset_filter(arm)
        yield from self._refresh(rig, S, arm)
        return True

    def _throw(self, rig: Any, S: SutureState, plan: ThrowPlan, m: dict):
        k, ins, ext = plan.index, plan.inserting, plan.extracting
        S.trajectory = []
        wp = plan.waypoints
        t0 = float(getattr(rig, "time", 0.0))
        # (step, hold to run, phase the trajectory records, whose grasp ᴳʳT_NC is registered after it and
        # from which other arm's: eq. 8–10)
        sequence = (("enter", False, "enter", None), ("stitch", True, "stitch", None),
                    ("regrasp", False, "", (ext, ins, f"{ext}'s grasp: ᴳʳT_NC cannot be registered", "extracting grasp")),
                    ("extract", False, "extract", None),
                    ("handoff", False, "", (ins, ext, "the hand-off", "hand-off")))
        for step, hold, phase, then in sequence:
            label = f"{'hand-off' if step == 'handoff' else step} {k}"
            ctl = "kinematic" if step in self.config.kinematic_steps else None
            r = yield from self._run(f"{step}-{k}", ServoExecutor(S, wp[step], label=label, hold_to_run=hold,
                                                                   record_phase=phase, controller=ctl))
            if not r.done:
                return Outcome("failed", f"step '{step}-{k}' failed: {r.reason}")
            if step == "extract":
                # the needle is out and lifted, the tip usually in view: ᴳʳT_NC of the extracting arm again
                # from its tip (eq. 10), for the hand-off's grasp. At the regrasp it came from eq. 8 when the
                # body hid the tip, through the inserting grasper carried blind under the tissue (mm off);
                # where the tip is hidden here too, that registration stays
                got = yield from self._register_tip(rig, S, ext, f"throw {k}: extracted needle")
                yield Record("needle_registration", {"arm": ext, "step": f"{step}-{k}", "from_tip": bool(got)})
            if then is None:
                continue
            arm, other, after, what = then
            ok = yield from self._register_tip(rig, S, arm, f"throw {k}: {what}", other=other)
            if not ok:
                reason = f"throw {k}: the needle tip is not visible after {after}"
                yield self._fault("occlusion", reason, f"{step}-{k}")
                return Outcome("failed", reason)
        row = self.measure_throw(plan, S.trajectory)
        row.update(throw=k, time_s=float(getattr(rig, "time", 0.0)) - t0, plan_ms=plan.plan_ms,
                   digest=plan.digest)
        self.throws.append(row)
        yield Record("throw", row)
        m["throws_done"] = k
        m[f"throw_{k}"] = row
        yield Metrics({"throws_done": k, "last_throw": row}, figures=self.throw_figures(row))
        return None

    @staticmethod
    def measure_throw(plan: ThrowPlan, trajectory: list[dict]) -> dict:
        """e_in, e_out, β_in, β_out, d_h, s_n (eq. 16–17) from the measured needle trajectory, beside
        the planned and desired values (SI; ``…_mm`` / ``…_deg`` for display)."""
        rows = [s for s in trajectory if s["phase"] in ("enter", "stitch", "extract")]
        out: dict = {"samples": len(rows), "planned": plan.needle_plan.r_s.in_report_units(),
                     "desired": {"beta_in": 90.0, "e_in": 0.0, "d_h": plan.tissue.l_io / 2 * 1e3, "s_n": 0.0,
                                 "beta_out": 90.0, "e_out": 0.0},
                     "trajectory": [{"t": s["t"], "phase": s["phase"], "centre": np.round(s["T_C_NC"][:3, 3], 6).tolist(),
                                     "normal": np.round(s["T_C_NC"][:3, 2], 6).tolist(),
                                     "tip": np.round(s["tip"], 6).tolist()} for s in rows]}
        if len(rows) < 3:
            out["measured"], out["error"] = None, "too few needle samples"
            return out
        C = np.array([s["T_C_NC"][:3, 3] for s in rows])
        P = np.array([s["tip"] for s in rows])
        try:
            ms = measure_suture(C, P, plan.tissue, plan.T_C_S, plan.needle_plan)
        except ValueError as e:
            out["measured"], out["error"] = None, str(e)
            return out
        out["measured"] = ms.r_s.in_report_units()
        out["errors"] = ms.errors.in_report_units()
        return out

    @staticmethod
    def throw_figures(row: dict) -> tuple[Figure, ...]:
        meas = row.get("measured") or {}
        plan = row.get("planned") or {}
        labels = (("e_in", "e_in", "mm"), ("e_out", "e_out", "mm"), ("beta_in", "β_in", "°"), ("beta_out", "β_out", "°"),
                  ("d_h", "d_h", "mm"), ("s_n", "s_n", "mm"))
        figs = []
        for key, name, unit in labels:
            figs.append(Figure(label=f"{name} measured (throw {row.get('throw')})", value=meas.get(key), unit=unit, digits=2))
            figs.append(Figure(label=f"{name} planned", value=plan.get(key), unit=unit, digits=2))
        return tuple(figs)

    @staticmethod
    def figures(m: dict) -> tuple[Figure, ...]:
        it = m.get("vision_iterations") or []
        return (Figure(label="throws done", value=float(m.get("throws_done", 0)), digits=0),
                Figure(label="vision iterations per waypoint (median)", value=float(np.median(it)) if it else None,
                       digits=1))


__all__ = ["SuturingGesture", "SuturingConfig", "SetupPlan", "ThrowPlan", "ServoExecutor", "JawExecutor",
           "JointMoveExecutor", "SutureState", "SutureFault", "Goal", "Waypoint", "PRESETS", "preset_xi", "parse_throws",
           "make_throw_plan", "choose_extract_grasp",
           "ThrowReplanConfig", "THROW_EDIT_FIELDS", "throw_edit_form", "edit_needle_plan", "surface_offset_from_pixel",
           "throw_plan_moved", "T_Gr_NC_at", "R_FLIP", "T_E_GR_DEFAULT", "CONTROLLERS", "THROW_STEPS"]
