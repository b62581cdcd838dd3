"""Grasp pose and trial plan for a suture thread (paper 002 §III-D/E, eq. 10–21, Alg. 2).

Frames (paper 002 Fig. 4): F_c the endoscope's left camera (OpenCV axes), F_r the PSM base at
the RCM, F_e the end-effector (eY along the tool towards the jaw tips, eZ the wrist's rotation
axis), F_j the jaw frame at half the jaw length (jX across the jaw's opening plane, jZ along eY,
jY along eX). The grasp pose is the chain

    ʳT_e = ʳT_c · ᶜT_j · ʲT_e                                                   (10, 19)

with ʳT_c the hand-eye calibration, ᶜT_j = [ᶜR_j(t0, θ*), ᶜX_g] from the three criteria, and
ʲT_e = [Rot(Z, −π/2)·Rot(X, π/2), (0, 0, −l_jaw/2)] (eq. 11).

* ᶜX_g: the point ``grasp_distance`` (20–30 mm) from the cut tip along the 3D thread.
* ʲX (eq. 12): Σ_{i=−n_t}^{n_t} f_p(i)·(unit chord X_{g+i} − X_{g+i−1}), f_p the standard normal
  density, on the thread resampled every ``tangent_step`` (m); normalised.
* the resting surface: z = p(x, y), a quadratic polynomial fitted by least squares to the 3D
  thread (paper: MATLAB ``fit`` poly + ``surfnorm``; a ridge term keeps it defined when the
  thread is nearly straight, tilting it toward the camera in the undetermined direction);
  ᶜn_g (eq. 16) is its unit normal at X_g, taken **pointing away from the camera, into the
  tissue**: that is where the jaw's axis jZ (= eY, towards the tips) must point.
* θ* (eq. 17–18): f(θ) = ᶜn_gᵀ·ʲZ(t0, θ) = Â sin θ + B̂ cos θ with Â = −n·r_2, B̂ = n·r_3 (r_k the
  columns of ᶜR_j(t0)). Its maximum is at θ* = atan2(Â, B̂); the printed eq. 18,
  θ = π/2 − arctan(B̂/Â) on [0, π], is the same angle when Â > 0 and the *minimum* when Â < 0,
  so the quadrant-correct form is used (``theta_eq18`` keeps the printed one for comparison).

Trial plan (eq. 20–21, Alg. 2), as data for the executor: the pre-grasp pose retracted by l_res
along −eY; depth increments of 5 mm along eY, P_e − (l_res − 5 mm·n_inc)·r_e,2, n_inc = 1…;
at each depth the lateral offsets l_i·r_e,1, l_i = [0, 1, 2, −1, −2] mm; per trial the four
actions JAW_CLOSING, PULL_UP (−20 mm·r_e,2), TRANSVERSE and RETURN (to the pre-grasp pose).
The extracted text gives TRANSVERSE as "a lateral motion … −30 mm·r_e,2", repeating PULL_UP's
axis; a lateral motion is across the tool, so Assent moves 30 mm along −r_e,1 (eX). SIMI
(eq. 20) compares the left image between the tip and the grasp point before and after
TRANSVERSE: SIMI > 0.8 means the thread did not move, i.e. it was not grasped.

Alg. 2 extended (``GraspConfig.depth_axis``, ``docs/thread_grasp.md``): the depth increments step
along a unit axis a instead of r_e,2 — "tool" (r_e,2, the paper), "optical" (the camera's optical
axis ʳR_c·[0, 0, 1]) or "ray" (the viewing ray through X_g, ʳR_c·ᶜX_g/‖ᶜX_g‖), the last two
through the estimated ʳT_c and signed into the tissue (a·r_e,2 > 0):

    P_pre = P_e − l_res·a,   P_{n,i} = P_e − (l_res − 5 mm·n_inc)·a + l_i·r_e,1

and each trial descends along a from its entry point P_pre + l_i·r_e,1 (``GraspTrial.T_entry``),
so a descent the tissue stops ends displaced along a, not across the jaws. The calibration error
lies along the camera's depth direction while eY (the surface normal) is tilted from it; the part
of the error across the jaws, which the ±2 mm offsets must absorb, shrinks when the sweep follows
that direction. With "tool" the poses are the paper's. The number of trials is unchanged.

Deployment (eq. 21): the exit frame at the thread's far end X_end, ᵉY along the thread's
tangent there, ᵉZ along the surface normal (here out of the tissue, towards the camera),
ᵉX = ᵉY × ᵉZ; targets ᵉX_{p_i} = [(−1)^i r_ex cos ρ, 0, r_ex sin ρ], i ∈ {1, 2}, ρ = 75°, r_ex the
arc length from X_g to X_end. The printed vector puts r_ex sin ρ on ᵉY and 0 on ᵉZ, which would
leave the thread *in* the ᵉX–ᵉY plane although ρ is defined as the angle to that plane; the
elevation is therefore put on ᵉZ. The executor takes whichever target is nearer the tool.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.geometry.polyline import arc_length, resample_on_grid
from core.geometry.se3 import make_T

JAW_CLOSING, PULL_UP, TRANSVERSE, RETURN = "jaw_closing", "pull_up", "transverse", "return"
ACTIONS = (JAW_CLOSING, PULL_UP, TRANSVERSE, RETURN)
DEPTH_AXES = ("tool", "optical", "ray")


@dataclass(frozen=True, kw_only=True)
class GraspConfig:
    """Parameters of eq. 10–21 (m, rad)."""

    grasp_distance: float = 0.025                 #: tip → X_g along the thread (paper 20–30 mm)
    tangent_step: float = 0.00025                 #: resampling of the thread for eq. 12 (m)
    n_t: int = 4                                  #: eq. 12 half window (samples)
    l_jaw: float = 0.010                          #: jaw length (large needle driver ≈ 10 mm)
    ridge: float = 1e-3                           #: regularisation of the resting-surface fit
    surface_radius: float | None = None           #: weight the fit around X_g (m); None: all points alike (paper)
    l_res: float = 0.015                          #: pre-grasp retraction along −eY
    depth_step: float = 0.005                     #: increment along eY (paper 5 mm)
    n_depths: int = 5                             #: depths tried: l_res − 5 mm·n_inc, n_inc = 1…
    lateral_offsets: tuple[float, ...] = (0.0, 0.001, 0.002, -0.001, -0.002)   #: l_i (m)
    depth_axis: str = "tool"                      #: the depth increments' axis (DEPTH_AXES; "tool": r_e,2, the paper)
    pull_up: float = 0.020                        #: ACTION 2 (m along −eY)
    transverse: float = 0.030                     #: ACTION 3 (m along −eX)
    simi_threshold: float = 0.8                   #: eq. 20: SIMI > threshold → not grasped
    rho: float = np.deg2rad(75.0)                 #: eq. 21 pull-up angle

    def __post_init__(self) -> None:
        if not (0.0 < self.grasp_distance):
            raise ValueError(f"grasp_distance must be positive (m), got {self.grasp_distance}")
        if self.tangent_step <= 0 or self.n_t < 1:
            raise ValueError("tangent_step must be > 0 and n_t ≥ 1")
        if self.depth_axis not in DEPTH_AXES:
            raise ValueError(f"depth_axis must be one of {DEPTH_AXES}, got {self.depth_axis!r}")


@dataclass(frozen=True, kw_only=True)
class RestingSurface:
    """z = Σ c_k · monomial_k((x − x0)/s, (y − y0)/s), monomials 1, x, y, x², xy, y² (m)."""

    coeffs: np.ndarray
    x0: float
    y0: float
    s: float

    def z(self, x, y) -> np.ndarray:
        u, v = (np.asarray(x) - self.x0) / self.s, (np.asarray(y) - self.y0) / self.s
        c = self.coeffs
        return c[0] + c[1] * u + c[2] * v + c[3] * u * u + c[4] * u * v + c[5] * v * v

    def normal(self, p: np.ndarray) -> np.ndarray:
        """Unit normal at the surface point under ``p`` (x, y), pointing away from the camera (+z)."""
        u, v = (p[0] - self.x0) / self.s, (p[1] - self.y0) / self.s
        c = self.coeffs
        zx = (c[1] + 2 * c[3] * u + c[4] * v) / self.s
        zy = (c[2] + c[4] * u + 2 * c[5] * v) / self.s
        n = np.array([-zx, -zy, 1.0])
        return n / np.linalg.norm(n)


@dataclass(frozen=True, kw_only=True)
class ThreadGrasp:
    """The grasp of eq. 10–19 (camera frame ᶜ·, robot base ʳ·; metres)."""

    X_g: np.ndarray              #: grasp point ᶜX_g
    g_index: int                 #: eq. 12's g: X_g is the middle of ``thread[g−1] → thread[g]``
    jX: np.ndarray               #: eq. 12 tangent (unit, camera frame)
    n_g: np.ndarray              #: eq. 16 resting-surface normal (unit, into the tissue)
    R_c_j0: np.ndarray           #: eq. 13 initial jaw orientation ᶜR_j(t0)
    A_hat: float                 #: eq. 17
    B_hat: float
    theta: float                 #: θ* maximising f(θ) (rad)
    theta_eq18: float            #: the printed eq. 18 (for comparison)
    T_c_j: np.ndarray            #: jaw frame in the camera frame
    T_j_e: np.ndarray            #: eq. 11
    T_r_c: np.ndarray            #: hand-eye calibration used
    T_r_e: np.ndarray            #: eq. 19 end-effector grasp pose in the robot base frame
    surface: RestingSurface
    thread: np.ndarray           #: the thread resampled every tangent_step (m), from the tip

    def f(self, theta) -> np.ndarray:
        """Eq. 17: f(θ) = n_gᵀ·ʲZ(t0, θ)."""
        theta = np.asarray(theta, dtype=float)
        return self.A_hat * np.sin(theta) + self.B_hat * np.cos(theta)


@dataclass(frozen=True, kw_only=True)
class Waypoint:
    action: str                  #: one of ACTIONS
    T_r_e: np.ndarray            #: end-effector pose to reach (robot base frame)
    jaw_closed: bool


@dataclass(frozen=True, kw_only=True)
class GraspTrial:
    n_inc: int                   #: depth increment number (1…)
    lateral: float               #: l_i (m)
    waypoints: tuple[Waypoint, ...]
    T_entry: np.ndarray          #: where the descent along the depth axis starts: P_pre + l_i·r_e,1 (jaws open)


@dataclass(frozen=True, kw_only=True)
class GraspTrialPlan:
    """Alg. 2 as data: pre-grasp pose, the ordered trials, SIMI threshold and deployment targets."""

    grasp: ThreadGrasp
    T_r_pre: np.ndarray          #: pre-grasp pose, retracted by l_res along −eY
    trials: tuple[GraspTrial, ...]
    simi_threshold: float
    T_c_ex: np.ndarray           #: eq. 21 exit frame at X_end (camera frame)
    r_ex: float                  #: arc length X_g → X_end (m)
    rho: float
    deploy_r: np.ndarray         #: 2×3 targets ʳX_{p_1}, ʳX_{p_2} (robot base frame)
    depth_axis_r: np.ndarray     #: unit axis a of the depth increments (robot base frame, into the tissue)
    config: GraspConfig = field(default_factory=GraspConfig)

    def deployment_target(self, X_e_r: np.ndarray) -> np.ndarray:
        """The deployment target nearer the current end-effector position ʳX_e (eq. 21)."""
        X_e_r = np.asarray(X_e_r, dtype=float).reshape(3)
        d = np.linalg.norm(self.deploy_r - X_e_r, axis=1)
        return self.deploy_r[int(np.argmin(d))].copy()


# ----------------------------------------------------------------------------- geometry

def tangent_eq12(points: np.ndarray, g: int, n_t: int) -> np.ndarray:
    """Eq. 12: Gaussian-weighted sum of the unit chords around vertex ``g`` (unit vector)."""
    acc = np.zeros(3)
    for i in range(-n_t, n_t + 1):
        a, b = g + i - 1, g + i
        if a < 0 or b >= len(points):
            continue
        v = points[b] - points[a]
        nv = np.linalg.norm(v)
        if nv > 0:
            acc += np.exp(-0.5 * i * i) / np.sqrt(2 * np.pi) * v / nv
    n = np.linalg.norm(acc)
    if n == 0:
        raise ValueError("the thread is degenerate at the grasp point (no tangent)")
    return acc / n


def fit_resting_surface(points: np.ndarray, ridge: float = 1e-3, centre: np.ndarray | None = None,
                        radius: float | None = None) -> RestingSurface:
    """Least-squares quadratic z = p(x, y) through the 3D thread (ridge on the non-constant terms).

    With ``centre`` and ``radius`` (m) the points are weighted by exp(−½ (|x − centre| / radius)²):
    the fit then follows the resting surface near that point rather than its global trend.
    """
    P = np.asarray(points, dtype=float)
    w = np.ones(len(P)) if centre is None or radius is None else \
        np.exp(-0.5 * (np.linalg.norm(P - np.asarray(centre), axis=1) / radius) ** 2)
    x0, y0 = float(np.average(P[:, 0], weights=w)), float(np.average(P[:, 1], weights=w))
    s = float(max(np.sqrt(np.average((P[:, 0] - x0) ** 2, weights=w)),
                  np.sqrt(np.average((P[:, 1] - y0) ** 2, weights=w)), 1e-6))
    u, v = (P[:, 0] - x0) / s, (P[:, 1] - y0) / s
    A = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=1)
    reg = ridge * w.sum() * np.diag([0.0, 1, 1, 1, 1, 1])
    coeffs = np.linalg.solve((A * w[:, None]).T @ A + reg, (A * w[:, None]).T @ P[:, 2])
    return RestingSurface(coeffs=coeffs, x0=x0, y0=y0, s=s)


def Rot_x(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def Rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def T_j_e(l_jaw: float) -> np.ndarray:
    """Eq. 11: the end-effector frame in the jaw frame."""
    return make_T(Rot_z(-np.pi / 2) @ Rot_x(np.pi / 2), [0.0, 0.0, -l_jaw / 2])


def grasp_pose(thread: np.ndarray, *, T_r_c: np.ndarray | None = None, cfg: GraspConfig | None = None,
               rng: np.random.Generator | int = 0) -> ThreadGrasp:
    """Eq. 10–19 for a 3D thread (M×3, metres, camera frame, ordered from the cut tip)."""
    cfg = cfg or GraspConfig()
    P = np.asarray(thread, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 3 or not np.all(np.isfinite(P)):
        raise ValueError(f"the thread must be M×3 finite points (m), M ≥ 3; got shape {P.shape}")
    T_r_c = np.eye(4) if T_r_c is None else np.asarray(T_r_c, dtype=float)
    if T_r_c.shape != (4, 4):
        raise ValueError(f"the hand-eye transform must be 4×4, got {T_r_c.shape}")
    rng = np.random.default_rng(rng)
    total = arc_length(P)[-1]
    if total < cfg.grasp_distance + 2 * cfg.tangent_step:
        raise ValueError(f"the thread is {total * 1e3:.1f} mm long: too short for a grasp "
                         f"{cfg.grasp_distance * 1e3:.0f} mm from its tip")
    # eq. 12's chords i = −n_t…n_t join X_{g+i−1} → X_{g+i}: the sum is centred on the chord
    # X_{g−1} → X_g, so the grid is laid with X_g half a step beyond the grasp point, which
    # then sits at that chord's middle (no half-step bias of the tangent on a curved thread).
    Q, s = resample_on_grid(P, cfg.tangent_step, anchor=cfg.grasp_distance + cfg.tangent_step / 2)
    g = int(np.argmin(np.abs(s - (cfg.grasp_distance + cfg.tangent_step / 2))))
    s_all = arc_length(P)
    X_g = np.array([np.interp(cfg.grasp_distance, s_all, P[:, k]) for k in range(3)])
    jX = tangent_eq12(Q, g, cfg.n_t)                                     # eq. 12
    surface = fit_resting_surface(P, cfg.ridge, X_g, cfg.surface_radius)
    n_g = surface.normal(X_g)                                            # eq. 16
    z0 = rng.standard_normal(3)                                          # random ʲZ(t0) ⊥ ʲX(t0)
    z0 -= (z0 @ jX) * jX
    if np.linalg.norm(z0) < 1e-9:
        z0 = np.cross(jX, [1.0, 0, 0]) if abs(jX[0]) < 0.9 else np.cross(jX, [0, 1.0, 0])
    z0 /= np.linalg.norm(z0)
    y0 = np.cross(z0, jX)
    R0 = np.stack([jX, y0, z0], axis=1)                                  # eq. 13
    A_hat = float(-(R0[:, 1] @ n_g))                                     # eq. 17
    B_hat = float(R0[:, 2] @ n_g)
    theta = float(np.mod(np.arctan2(A_hat, B_hat), 2 * np.pi))          # maximiser of f
    theta18 = float(np.pi / 2 - np.arctan(B_hat / A_hat)) if A_hat != 0 else 0.0
    R_c_j = R0 @ Rot_x(theta)                                            # eq. 14
    T_c_j = make_T(R_c_j, X_g)
    Tje = T_j_e(cfg.l_jaw)
    return ThreadGrasp(X_g=X_g, g_index=g, jX=jX, n_g=n_g, R_c_j0=R0, A_hat=A_hat, B_hat=B_hat, theta=theta,
                       theta_eq18=theta18, T_c_j=T_c_j, T_j_e=Tje, T_r_c=T_r_c, T_r_e=T_r_c @ T_c_j @ Tje,
                       surface=surface, thread=Q)


def _with_position(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    out = np.array(T, dtype=float)
    out[:3, 3] = p
    return out


def depth_axis(grasp: ThreadGrasp, axis: str = "tool") -> np.ndarray:
    """The unit axis a of the depth increments (robot base frame), signed into the tissue (a·r_e,2 > 0):
    "tool" r_e,2 (Alg. 2); "optical" the camera's optical axis, "ray" the viewing ray through ᶜX_g,
    both through the hand-eye estimate ʳT_c the grasp was planned with."""
    if axis not in DEPTH_AXES:
        raise ValueError(f"depth_axis must be one of {DEPTH_AXES}, got {axis!r}")
    r2 = grasp.T_r_e[:3, 1]
    R_r_c = np.asarray(grasp.T_r_c, dtype=float)[:3, :3]
    a = r2 if axis == "tool" else R_r_c @ (np.array([0.0, 0.0, 1.0]) if axis == "optical" else grasp.X_g)
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    return a if a @ r2 >= 0 else -a


def plan_trials(grasp: ThreadGrasp, cfg: GraspConfig | None = None) -> GraspTrialPlan:
    """Eq. 20–21 and Alg. 2 as data (robot base frame); the depth increments along
    :func:`depth_axis` (``cfg.depth_axis``; "tool": the paper's r_e,2)."""
    cfg = cfg or GraspConfig()
    T = grasp.T_r_e
    r1, r2, P_e = T[:3, 0], T[:3, 1], T[:3, 3]
    a = depth_axis(grasp, cfg.depth_axis)
    P_pre = P_e - cfg.l_res * a
    T_pre = _with_position(T, P_pre)
    trials = []
    for n_inc in range(1, cfg.n_depths + 1):
        depth_p = P_e - (cfg.l_res - cfg.depth_step * n_inc) * a
        for l_i in cfg.lateral_offsets:
            p1 = depth_p + l_i * r1
            p2 = p1 - cfg.pull_up * r2
            p3 = p2 - cfg.transverse * r1
            trials.append(GraspTrial(n_inc=n_inc, lateral=float(l_i), T_entry=_with_position(T, P_pre + l_i * r1),
                                     waypoints=(
                Waypoint(action=JAW_CLOSING, T_r_e=_with_position(T, p1), jaw_closed=True),
                Waypoint(action=PULL_UP, T_r_e=_with_position(T, p2), jaw_closed=True),
                Waypoint(action=TRANSVERSE, T_r_e=_with_position(T, p3), jaw_closed=True),
                Waypoint(action=RETURN, T_r_e=T_pre.copy(), jaw_closed=False),
            )))
    # eq. 21: exit frame at the far end
    Q = grasp.thread
    X_end = Q[-1]
    eY = tangent_eq12(Q, len(Q) - 1, cfg.n_t)
    eZ = -grasp.surface.normal(X_end)                   # out of the tissue
    eY = eY - (eY @ eZ) * eZ
    eY /= np.linalg.norm(eY)
    eX = np.cross(eY, eZ)
    T_c_ex = make_T(np.stack([eX, eY, eZ], axis=1), X_end)
    r_ex = float(np.linalg.norm(np.diff(Q[grasp.g_index:], axis=0), axis=1).sum())
    Xp_ex = np.array([[(-1) ** i * r_ex * np.cos(cfg.rho), 0.0, r_ex * np.sin(cfg.rho), 1.0] for i in (1, 2)])
    deploy = (grasp.T_r_c @ T_c_ex @ Xp_ex.T).T[:, :3]
    return GraspTrialPlan(grasp=grasp, T_r_pre=T_pre, trials=tuple(trials), simi_threshold=cfg.simi_threshold,
                          T_c_ex=T_c_ex, r_ex=r_ex, rho=cfg.rho, deploy_r=deploy, depth_axis_r=a, config=cfg)


# ----------------------------------------------------------------------------- SIMI (eq. 20)

def simi(a: np.ndarray, b: np.ndarray) -> float:
    """Eq. 20: 1 − 2‖a − b‖_F / (‖a‖_F + ‖b‖_F) for two arrays of the same shape (1: identical)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"SIMI needs arrays of the same shape, got {a.shape} and {b.shape}")
    den = np.linalg.norm(a) + np.linalg.norm(b)
    if den == 0:
        return 1.0
    return float(1.0 - 2.0 * np.linalg.norm(a - b) / den)


def simi_patch(before: np.ndarray, after: np.ndarray, pixels_1_to_g: np.ndarray, margin_px: int = 6) -> float:
    """SIMI of the left-image patches around the thread between its tip and the grasp point.

    ``before``/``after``: H×W or H×W×3 images (or masks) at t_i and t_{i+1}; ``pixels_1_to_g``:
    the reference sequence ˡX_{1∼g}^{t_i} (K×2 u, v). The patch is the box around those pixels,
    grown by ``margin_px`` and cut to the image; both images are compared over the same box.
    """
    A, B = np.asarray(before), np.asarray(after)
    if A.shape != B.shape:
        raise ValueError(f"the two images differ in shape: {A.shape} vs {B.shape}")
    px = np.asarray(pixels_1_to_g, dtype=float).reshape(-1, 2)
    if len(px) == 0:
        raise ValueError("no thread pixels between the tip and the grasp point")
    H, W = A.shape[:2]
    u0, v0 = np.floor(px.min(axis=0)).astype(int) - margin_px
    u1, v1 = np.ceil(px.max(axis=0)).astype(int) + margin_px + 1
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
    if u1 <= u0 or v1 <= v0:
        raise ValueError("the tip-to-grasp pixels lie outside the image")
    return simi(A[v0:v1, u0:u1], B[v0:v1, u0:u1])


def grasped(simi_value: float, threshold: float = 0.8) -> bool:
    """Alg. 2 line 11: the thread counts as grasped when SIMI ≤ threshold (it moved)."""
    return bool(simi_value <= threshold)
