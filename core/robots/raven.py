"""Raven II arm: spherical positioning mechanism + tool, FK, closed-form IK, Jacobian, eq. 13.

Kinematic facts (design notes, public Raven II configuration): link angles α₁₂ = 75° and
α₂₃ = 52°, insertion 0.23–0.56 m, wrist length 13 mm; joints shoulder θ₁, elbow θ₂, insertion
d₃, tool roll θ₄, wrist θ₅ and two grasper jaws. The 6-DoF chain uses the jaws' mean angle
θ₆ = (g₁ + g₂)/2 (the grasper yaw); the opening g₁ − g₂ does not move the frame.

Modified DH (Craig, ``T = Rx(α_{i−1}) Tx(a_{i−1}) Rz(θ_i) Tz(d_i)``), left arm, base B at the
remote centre of motion (RCM) with z along the shoulder axis:

====  =======  =======  =====  =====
 i    α_{i−1}  a_{i−1}  θ_i    d_i
====  =======  =======  =====  =====
 1    0        0        θ₁     0
 2    α₁₂      0        θ₂     0
 3    α₂₃      0        0      d₃     (tool axis z₃ passes through the RCM)
 4    0        0        θ₄     0
 5    π/2      0        θ₅+π/2 0      (θ₅ = 0: jaws straight along the shaft)
 6    π/2      a_w      θ₆     0      (E: on the jaw axis, 13 mm from the wrist axis)
====  =======  =======  =====  =====

The right arm is the mirror image through the base x–z plane, S = diag(1, −1, 1): every α and
every revolute θ change sign, so ``T_right(q) = S · T_left(q) · S`` for the same joint values.

Closed-form IK (derived here): z₅ is normal to the plane holding the RCM O, the wrist point
p_w and E, and z₆ lies in that plane; so p_w = p_E − a_w·x₅ with x₅ = ±unit((z₆ × p_E) × z₆).
Then d₃ = ‖p_w‖, the tool axis z₃ = p_w/d₃ gives cos θ₂ = (cos α₁₂ cos α₂₃ − z₃·z₁) /
(sin α₁₂ sin α₂₃) and θ₁ by atan2. In frame 3, x₅ = −sin θ₅ x₄ + cos θ₅ z₃ and
z₆ = cos θ₅ x₄ + sin θ₅ z₃ with x₄ = (cos θ₄, sin θ₄, 0): θ₅ = atan2(z₆·z₃, x₅·z₃) and
x₄ = cos θ₅ z₆ − sin θ₅ x₅ (its xy part) gives θ₄; θ₆ is what remains of R_E. The wrist is
singular at θ₅ = ±π/2 (jaw axis along the shaft). Units: m, rad.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

JOINT_NAMES = ("shoulder", "elbow", "insertion", "tool_roll", "wrist", "grasp")
ALPHA_12 = np.radians(75.0)
ALPHA_23 = np.radians(52.0)
WRIST_LENGTH = 0.013  # m
INSERTION_LIMITS = (0.23, 0.56)  # m
_S = np.diag([1.0, -1.0, 1.0, 1.0])


def _Rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _Rz(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _link(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    T = _Rx(alpha)
    T[:3, 3] += T[:3, 0] * a
    T = T @ _Rz(theta)
    T[:3, 3] += T[:3, 2] * d
    return T


@dataclass(frozen=True, kw_only=True)
class RavenArm:
    """One Raven II arm. ``q = [θ₁, θ₂, d₃, θ₄, θ₅, θ₆]`` (rad, rad, m, rad, rad, rad).

    Only the insertion range is in the design notes; the other limits are assumed: shoulder
    ±90°, elbow 5°–175° (the spherical mechanism is singular at 0° and 180°, where z₁, z₂, z₃
    are coplanar), tool roll ±180°, wrist ±90°, grasp yaw ±90°.
    """

    side: str = "left"
    alpha_12: float = ALPHA_12
    alpha_23: float = ALPHA_23
    wrist_length: float = WRIST_LENGTH
    lower: np.ndarray = field(default_factory=lambda: np.array(
        [-np.pi / 2, np.radians(5), INSERTION_LIMITS[0], -np.pi, -np.pi / 2, -np.pi / 2]))
    upper: np.ndarray = field(default_factory=lambda: np.array(
        [np.pi / 2, np.radians(175), INSERTION_LIMITS[1], np.pi, np.pi / 2, np.pi / 2]))

    def __post_init__(self) -> None:
        if self.side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {self.side!r}")

    def clamp(self, q: np.ndarray) -> np.ndarray:
        """Joint values clipped to the limits."""
        return np.clip(self._q(q), self.lower, self.upper)

    def frames(self, q: np.ndarray) -> list[np.ndarray]:
        """``T_B_i`` for i = 1…6 (the last one is the end-effector E)."""
        t1, t2, d3, t4, t5, t6 = self._q(q)
        m = 1.0 if self.side == "left" else -1.0  # mirror: α → −α, θ → −θ
        table = [(0.0, 0.0, t1, 0.0), (self.alpha_12, 0.0, t2, 0.0), (self.alpha_23, 0.0, 0.0, d3),
                 (0.0, 0.0, t4, 0.0), (np.pi / 2, 0.0, t5 + np.pi / 2, 0.0), (np.pi / 2, self.wrist_length, t6, 0.0)]
        out, T = [], np.eye(4)
        for alpha, a, theta, d in table:
            T = T @ _link(m * alpha, a, m * theta, d)
            out.append(T)
        return out

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Forward kinematics ``T_B_E`` (4×4, m)."""
        return self.frames(q)[-1]

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6×6) in the base frame: ``[ṗ_E; ω] = J q̇`` (eq. 12).

        Revolute joint i: ``[z_i × (p_E − p_i); z_i]``; the insertion: ``[z₃; 0]``. On the
        mirrored arm a revolute joint turns about −z_i (θ enters the chain as −θ).
        """
        Ts = self.frames(q)
        p_e = Ts[-1][:3, 3]
        m = 1.0 if self.side == "left" else -1.0
        J = np.zeros((6, 6))
        for i, T in enumerate(Ts):
            z, p = T[:3, 2], T[:3, 3]
            if i == 2:
                J[:3, i] = z
            else:
                J[:3, i] = m * np.cross(z, p_e - p)
                J[3:, i] = m * z
        return J

    def ik(self, T_B_E: np.ndarray, q_ref: np.ndarray | None = None) -> np.ndarray:
        """Closed-form inverse kinematics (derivation in the module docstring).

        Of the two wrist branches (x₅ = ±u) the one within the joint limits and closest to
        ``q_ref`` (default: mid-range) is returned, with the elbow branch sin θ₂ ≥ 0. Raises
        ValueError when no branch is reachable within the limits.
        """
        T = np.asarray(T_B_E, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_B_E must be a finite 4×4 transform, got shape {T.shape}")
        if self.side == "right":
            T = _S @ T @ _S
        q_ref = (self.lower + self.upper) / 2 if q_ref is None else self._q(q_ref)
        p_e, R_e = T[:3, 3], T[:3, :3]
        z6 = R_e[:, 2]
        n = np.cross(z6, p_e)
        if np.linalg.norm(n) < 1e-9:
            raise ValueError("jaw axis passes through the remote centre: the wrist plane is undetermined")
        u = np.cross(n, z6)
        u /= np.linalg.norm(u)
        best, reasons = None, []
        for x5 in (u, -u):
            try:
                q = self._ik_branch(p_e, R_e, x5)
            except ValueError as e:
                reasons.append(str(e))
                continue
            q[3] = q_ref[3] + (q[3] - q_ref[3] + np.pi) % (2 * np.pi) - np.pi  # roll nearest q_ref
            if not self.lower[3] <= q[3] <= self.upper[3]:                    # … unless that leaves its range
                q[3] = self.lower[3] + (q[3] - self.lower[3]) % (2 * np.pi)
            if np.any(q < self.lower - 1e-9) or np.any(q > self.upper + 1e-9):
                bad = [JOINT_NAMES[i] for i in np.flatnonzero((q < self.lower - 1e-9) | (q > self.upper + 1e-9))]
                reasons.append(f"joint limits exceeded: {', '.join(bad)}")
                continue
            if best is None or np.linalg.norm(q - q_ref) < np.linalg.norm(best - q_ref):
                best = q
        if best is None:
            raise ValueError("pose unreachable: " + "; ".join(reasons))
        return best

    def _ik_branch(self, p_e: np.ndarray, R_e: np.ndarray, x5: np.ndarray) -> np.ndarray:
        p_w = p_e - self.wrist_length * x5
        d3 = float(np.linalg.norm(p_w))
        if d3 < 1e-9:
            raise ValueError("wrist at the remote centre")
        z3 = p_w / d3
        sa, ca, sb, cb = np.sin(self.alpha_12), np.cos(self.alpha_12), np.sin(self.alpha_23), np.cos(self.alpha_23)
        c2 = (ca * cb - z3[2]) / (sa * sb)
        if abs(c2) > 1 + 1e-12:
            raise ValueError("tool axis outside the cone the spherical mechanism reaches")
        t2 = float(np.arccos(np.clip(c2, -1, 1)))
        v = (_Rx(self.alpha_12) @ _Rz(t2) @ _Rx(self.alpha_23))[:3, 2]
        t1 = float(np.arctan2(z3[1], z3[0]) - np.arctan2(v[1], v[0]))
        t1 = (t1 + np.pi) % (2 * np.pi) - np.pi
        R3 = (_Rz(t1) @ _Rx(self.alpha_12) @ _Rz(t2) @ _Rx(self.alpha_23))[:3, :3]
        x5_3, z6_3 = R3.T @ x5, R3.T @ R_e[:, 2]
        t5 = float(np.arctan2(z6_3[2], x5_3[2]))
        x4 = np.cos(t5) * z6_3[:2] - np.sin(t5) * x5_3[:2]
        t4 = float(np.arctan2(x4[1], x4[0]))
        R5 = R3 @ (_Rz(t4) @ _Rx(np.pi / 2) @ _Rz(t5 + np.pi / 2) @ _Rx(np.pi / 2))[:3, :3]
        M = R5.T @ R_e
        t6 = float(np.arctan2(M[1, 0], M[0, 0]))
        return np.array([t1, t2, d3, t4, t5, t6])

    @staticmethod
    def _q(q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (6,) or not np.isfinite(q).all():
            raise ValueError(f"q must be 6 finite joint values {JOINT_NAMES}, got shape {q.shape}")
        return q


def jaw_angles(grasp: float, opening: float) -> tuple[float, float]:
    """The two jaw angles (g₁, g₂) of a grasp yaw θ₆ = (g₁+g₂)/2 and an opening g₁ − g₂ (rad)."""
    if opening < 0:
        raise ValueError(f"jaw opening must be ≥ 0 rad, got {opening}")
    return grasp + opening / 2, grasp - opening / 2


def pose_error(T_des: np.ndarray, T_hat: np.ndarray) -> np.ndarray:
    """Eq. 11: ``x_err = x_des − x̂`` (6,): position difference (m) and orientation difference.

    The orientation part is the rotation vector of ``R_des R̂ᵀ`` (rad), the first-order
    equivalent of the paper's roll–pitch–yaw difference that matches the geometric Jacobian's ω
    and has no RPY singularity.
    """
    T_des, T_hat = np.asarray(T_des, dtype=float), np.asarray(T_hat, dtype=float)
    dR = Rotation.from_matrix(T_des[:3, :3] @ T_hat[:3, :3].T).as_rotvec()
    return np.concatenate([T_des[:3, 3] - T_hat[:3, 3], dR])


def least_squares_step(J: np.ndarray, x_err: np.ndarray) -> np.ndarray:
    """Eq. 13: ``Δq* = argmin ‖J(q̂) Δq − x_err‖₂`` (numpy lstsq; minimum norm when rank-deficient)."""
    J, x_err = np.asarray(J, dtype=float), np.asarray(x_err, dtype=float).reshape(-1)
    if J.ndim != 2 or J.shape[0] != x_err.shape[0]:
        raise ValueError(f"J ({J.shape}) and x_err ({x_err.shape}) do not match")
    return np.linalg.lstsq(J, x_err, rcond=None)[0]


def vision_servo_step(arm: RavenArm, q_hat: np.ndarray, T_B_E_des: np.ndarray, T_B_E_hat: np.ndarray,
                      gain: float = 1.0) -> np.ndarray:
    """One cycle of the vision-based controller (Fig. 4, eq. 11–13): the next joint command.

    ``T_B_E_hat`` is the camera-measured end-effector mapped into the base frame with the
    registered ``T_C_B``; ``q_hat`` the joint estimate. Returns ``clamp(q̂ + gain·Δq*)``.
    """
    dq = least_squares_step(arm.jacobian(q_hat), pose_error(T_B_E_des, T_B_E_hat))
    return arm.clamp(np.asarray(q_hat, dtype=float) + gain * dq)


def mirror_T(T: np.ndarray) -> np.ndarray:
    """``S T S`` with S = diag(1, −1, 1): a pose of the left arm seen in the right arm's mirror."""
    return _S @ np.asarray(T, dtype=float) @ _S
