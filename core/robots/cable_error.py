"""Cable-driven error model of a Raven II arm: why a kinematic-only controller misses.

The controller commands joint values through motor encoders and the transmission model; what
the arm actually reaches differs by four documented effects (Raven / da Vinci literature: cable
elasticity, long transmission, independently mounted camera):

1. **encoder offsets** — a constant error between the motor-side joint estimate and the joint
   (homing / calibration error) ``δq_off``: this arm's signed calibration bias, each value
   scaled by a factor drawn uniformly from [1 − spread, 1 + spread] per seed;
2. **cable stretch ∝ load** — ``δq_i = c_i · τ_i`` with ``τ = J_vᵀ (m g ĝ)`` the gravity load of
   the tool mass at the end-effector on the positioning joints (N·m, or N on the insertion) and a
   constant cable-pretension torque ``tool_torque`` on the tool joints (roll, wrist, grasp);
3. **backlash** — a play element of width ``b_i`` per joint: the joint only follows the command
   once the slack of its width is taken up, so it lags by up to ``b_i/2`` against the direction
   of travel (stateful);
4. **base-registration error** — the base the controller believes in, ``T_C_B_nominal``, is off
   the true one by a rotation ``base_rotation`` about a random axis and a translation
   ``base_translation`` in a random direction: ``T_C_B_true = T_C_B_nominal · δT``.

:data:`DEFAULT_PARAMS` are chosen so that a kinematic-only controller misses by about 26 mm and
20° over :data:`SUTURING_WORKSPACE` (the Raven IV figures the suturing paper quotes, 26 mm and
20.6°, §V), averaged over seeds; see ``tests/unit/test_raven.py``. Units: m, rad, N, N·m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry.se3 import make_T
from core.robots.raven import RavenArm

#: joint box of the suturing workspace (rad, rad, m, rad, rad, rad): lower, upper
SUTURING_WORKSPACE = (np.array([-0.5, np.radians(60), 0.30, -np.pi / 2, -np.radians(45), -np.radians(45)]),
                      np.array([0.5, np.radians(120), 0.42, np.pi / 2, np.radians(45), np.radians(45)]))


@dataclass(frozen=True, kw_only=True)
class CableErrorParams:
    """Magnitudes of the four error sources (per joint in the order of ``JOINT_NAMES``)."""

    encoder_offset: np.ndarray = field(default_factory=lambda: np.array(
        [-np.radians(1.3), -np.radians(1.3), 0.012, np.radians(9.5), np.radians(9.5), -np.radians(6.5)]))
    compliance: np.ndarray = field(default_factory=lambda: np.array(
        [0.04, 0.04, 2e-4, 1.0, 1.0, 1.0]))  # rad/(N·m), m/N on the insertion
    backlash: np.ndarray = field(default_factory=lambda: np.array(
        [np.radians(0.5), np.radians(0.5), 0.0005, np.radians(2.0), np.radians(2.0), np.radians(2.0)]))
    tool_mass: float = 0.3  # kg, carried at the end-effector
    gravity_dir_B: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    tool_torque: float = 0.08  # N·m, cable pretension imbalance on roll, wrist, grasp
    base_translation: float = 0.003  # m
    base_rotation: float = np.radians(1.0)  # rad
    spread: float = 0.2  # relative per-seed variation of the encoder offsets


DEFAULT_PARAMS = CableErrorParams()


class CableDrivenRaven:
    """A Raven II arm whose joints follow commands through cables with the errors above.

    ``command(q_cmd)`` moves it; ``measured_jp()`` is what the motor encoders report (the
    command, clamped); ``T_C_E()`` is the true end-effector pose in the camera, what a perfect
    camera would measure. ``T_C_B_nominal`` is the registration the controller uses.
    """

    def __init__(self, arm: RavenArm, T_C_B_nominal: np.ndarray, rng: np.random.Generator,
                 params: CableErrorParams = DEFAULT_PARAMS, q0: np.ndarray | None = None) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator")
        self.arm, self.params = arm, params
        self.T_C_B_nominal = np.asarray(T_C_B_nominal, dtype=float)
        self.offset = params.encoder_offset * rng.uniform(1 - params.spread, 1 + params.spread, size=6)
        axis = rng.normal(size=3)
        direction = rng.normal(size=3)
        dT = make_T(Rotation.from_rotvec(params.base_rotation * axis / np.linalg.norm(axis)).as_matrix(),
                    params.base_translation * direction / np.linalg.norm(direction))
        self.T_C_B_true = self.T_C_B_nominal @ dT
        q0 = (arm.lower + arm.upper) / 2 if q0 is None else arm.clamp(q0)
        self._q_cmd = q0.copy()
        self._q_play = q0.copy()  # output of the backlash element

    def load(self, q: np.ndarray) -> np.ndarray:
        """Joint loads τ(q) (N·m; N on the insertion): gravity of the tool mass + pretension."""
        p = self.params
        g = p.tool_mass * 9.81 * np.asarray(p.gravity_dir_B, dtype=float)
        tau = self.arm.jacobian(q)[:3].T @ g
        tau[3:] = p.tool_torque
        return tau

    def command(self, q_cmd: np.ndarray) -> np.ndarray:
        """Send a joint command; returns what was sent after clamping to the joint limits."""
        q_cmd = self.arm.clamp(q_cmd)
        half = self.params.backlash / 2
        self._q_play = np.clip(self._q_play, q_cmd - half, q_cmd + half)
        self._q_cmd = q_cmd
        return q_cmd.copy()

    def command_for(self, q_actual: np.ndarray) -> np.ndarray:
        """The (clamped) command that puts the arm at rest at ``q_actual``, backlash centred: the
        inverse of :meth:`actual_jp` (u + c·τ(u) = q_actual solved by fixed-point iteration,
        u = command + offset; it contracts since c·∂τ/∂q ≪ 1)."""
        q_actual = np.asarray(q_actual, dtype=float)
        u = q_actual.copy()
        for _ in range(20):
            u = q_actual - self.params.compliance * self.load(u)
        return self.arm.clamp(u - self.offset)

    def reset(self, q_cmd: np.ndarray) -> np.ndarray:
        """Put the arm at rest at command ``q_cmd`` (clamped; the backlash slack centred there)."""
        self._q_cmd = self.arm.clamp(q_cmd)
        self._q_play = self._q_cmd.copy()
        return self._q_cmd.copy()

    def measured_jp(self) -> np.ndarray:
        """Joint values as the motor encoders and transmission model see them (= the command)."""
        return self._q_cmd.copy()

    def actual_jp(self) -> np.ndarray:
        """The joints the arm really has: backlash output + encoder offset + cable stretch."""
        q = self._q_play + self.offset
        return q + self.params.compliance * self.load(q)

    def T_B_E(self) -> np.ndarray:
        """True end-effector pose in the true base frame."""
        return self.arm.fk(self.actual_jp())

    def T_C_E(self) -> np.ndarray:
        """True end-effector pose in the camera frame (what the camera sees)."""
        return self.T_C_B_true @ self.T_B_E()
