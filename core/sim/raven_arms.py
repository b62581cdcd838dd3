"""Simulated Raven II arms (paper 001's Raven IV pair) behind the CRTK robot protocol.

A :class:`SimRaven` is a :class:`~core.sim.arms.SimArm` built from the Raven arm's modified DH
table (:class:`core.robots.raven.RavenArm`: shoulder, elbow, insertion, tool roll, wrist, grasp
yaw θ₆), with two jaw fingers on the grasp axis (CRTK ``jaw``: their opening, rad). The right arm
is the mirror image of the left: its DH α and θ offsets change sign and its revolute joints turn
about −z, so that pybullet's link frames are exactly ``RavenArm(side="right").frames(q)``.

Cable-driven error (:mod:`core.robots.cable_error`) sits between command and motion, as on the
real robot: the joint *motors* follow the clamped, velocity-limited setpoint (``setpoint_jp``),
the bodies' joints are driven to where the cables put them — backlash, encoder offset and
cable stretch applied to the motor positions (:meth:`CableDrivenRaven.actual_jp`) — and the
arm's true base is off the registration it believes (``T_cam_base_estimate`` =
``T_C_B_nominal``, the true one ``T_C_B_true`` = nominal · δT). ``measured_jp()`` is what the
encoders read: the motor positions, plus any lag of the physical joint behind where the cables
should have put it (a blocked joint shows). ``measured_cp()`` is FK of ``measured_jp`` in the
(believed) base: the kinematic estimate, *not* the true pose. The true joints are
``true_jp()``, for ground truth only.

Joint limits are on the encoder (motor) side, as on a real Raven: its control software clamps the
joint positions it computes from the motor encoders through the cable coupling — the only joint
values it has — and the tool's mechanical stops lie beyond those software limits. ``servo_jp``
therefore clamps the command in encoder coordinates, and the true joints reach the limits shifted
by the cable error (encoder offset + stretch: ≈ 10–15° on the tool joints): a controller that knows
the offsets (the suturing gesture registers them) plans its reach in encoder coordinates.

The arms have no collision shapes (they touch nothing; the needle is held by the grasp
constraint of :mod:`core.sim.suture_world`); every link gets a small explicit inertia so that
its joint moves. Units: m, rad, s.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import pybullet as pb

from core.robots.cable_error import CableDrivenRaven, CableErrorParams
from core.robots.dh import DHChain, JointLimits
from core.robots.raven import RavenArm
from core.sim.arms import SimArm, SimJaw

#: inertia (kg·m²) given to every Raven link (they have no collision shape, so pybullet gives none)
LINK_INERTIA = 1e-6
#: pybullet link index of the end-effector E (DH frame 6, the grasp axis) and of the two fingers
E_LINK = 5
FINGER_LINKS = (6, 7)


class RavenKinematics:
    """:class:`RavenArm` in the shape :class:`SimArm` builds from: its DH ``chain``, ``limits``,
    ``fk`` and the closed-form ``ik`` (branch nearest ``q_ref()``, the arm's current setpoint)."""

    def __init__(self, arm: RavenArm, q_ref: Callable[[], np.ndarray] | None = None):
        self.arm = arm
        m = 1.0 if arm.side == "left" else -1.0
        self.chain = DHChain(alpha=tuple(m * a for a in (0.0, arm.alpha_12, arm.alpha_23, 0.0, np.pi / 2, np.pi / 2)),
                             a=(0.0, 0.0, 0.0, 0.0, 0.0, arm.wrist_length),
                             theta_offset=(0.0, 0.0, 0.0, 0.0, m * np.pi / 2, 0.0),
                             d_offset=(0.0,) * 6, joint_types="RRPRRR")
        self.limits = JointLimits(lower=arm.lower.copy(), upper=arm.upper.copy())
        self._q_ref = q_ref

    def fk(self, q: np.ndarray) -> np.ndarray:
        return self.arm.fk(q)

    def frames(self, q: np.ndarray) -> list[np.ndarray]:
        return self.arm.frames(q)

    def ik(self, T: np.ndarray) -> np.ndarray:
        return self.arm.ik(T, q_ref=None if self._q_ref is None else self._q_ref())


class SimRaven(SimArm):
    """One simulated Raven II arm with its cable error (see module docstring).

    ``T_world_cam`` is the true camera pose; ``T_cam_base_nominal`` the registration the arm
    believes (``T_cam_base_estimate``); ``rng`` draws the cable error (encoder offsets and the
    base-registration error δT); ``params`` None builds an arm without cable error (its joints
    are what they read, its base is the nominal one: benchmarks only). ``q0``: the start's motor
    joints, or a function ``T_world_base_true → true joints`` (the arm placed by hand where it
    really is; its motors then read what the cables need for that, ≠ those joints).
    """

    def __init__(self, *, name: str, side: str, client: int, T_world_cam: np.ndarray, T_cam_base_nominal: np.ndarray,
                 q0: np.ndarray | Callable[[np.ndarray], np.ndarray], jaw0: float, rng: np.random.Generator,
                 params: CableErrorParams | None, world=None, pot_seed: int = 0):
        self.arm = RavenArm(side=side)
        home = q0 if callable(q0) else None
        q0 = self.arm.clamp((self.arm.lower + self.arm.upper) / 2 if home is not None else q0)
        self.cable = None if params is None else CableDrivenRaven(self.arm, T_cam_base_nominal, rng, params, q0=q0)
        self.T_cam_base_estimate = np.array(T_cam_base_nominal, dtype=float)
        self._T_cam_base_true = self.T_cam_base_estimate.copy() if self.cable is None else self.cable.T_C_B_true.copy()
        if home is not None:          # placed by hand: the true joints are home(T_world_base), the motors follow
            q_true = home(np.asarray(T_world_cam, dtype=float) @ self._T_cam_base_true)
            q0 = self.arm.clamp(q_true) if self.cable is None else self.cable.reset(self.cable.command_for(q_true))
        self._q_target = q0.copy()
        fingers = [{"parent": E_LINK, "shapes": []}, {"parent": E_LINK, "shapes": []}]
        super().__init__(name=name, kinematics=RavenKinematics(self.arm, q_ref=lambda: self._q_sp),
                         client=client, T_world_base=np.asarray(T_world_cam, dtype=float) @ self._T_cam_base_true,
                         q0=q0, link_shapes={}, extra_links=fingers, world=world, pot_seed=pot_seed)
        for j in range(pb.getNumJoints(self.uid, physicsClientId=client)):
            pb.changeDynamics(self.uid, j, localInertiaDiagonal=[LINK_INERTIA] * 3, physicsClientId=client)
        for j in range(self.n):
            pb.resetJointState(self.uid, j, float(self._q_target[j]), physicsClientId=client)
        self.jaw = SimJaw(self, jaw0)
        pb.resetJointState(self.uid, self.n, -jaw0 / 2, physicsClientId=client)
        pb.resetJointState(self.uid, self.n + 1, jaw0 / 2, physicsClientId=client)
        self.jaw.update(0.0)

    # ------------------------------------------------------------------- the cable model
    def _joint_axis(self, joint_type: str) -> list[float]:
        return [0.0, 0.0, -1.0] if (self.arm.side == "right" and joint_type == "R") else [0.0, 0.0, 1.0]

    def _cables(self, q_motor: np.ndarray) -> np.ndarray:
        """Where the cables put the joints for motor positions ``q_motor`` (stateful: backlash)."""
        if self.cable is None:
            return np.array(q_motor, dtype=float)
        self.cable.command(q_motor)
        return self.cable.actual_jp()

    def _apply(self) -> None:
        self._q_target = self._cables(self._q_sp)
        pb.setJointMotorControlArray(self.uid, list(range(self.n)), pb.POSITION_CONTROL,
                                     targetPositions=self._q_target.tolist(), targetVelocities=[0.0] * self.n,
                                     forces=self.force.tolist(), positionGains=[0.8] * self.n,
                                     velocityGains=[1.0] * self.n, physicsClientId=self._c)

    def true_jp(self) -> np.ndarray:
        """The joints the bodies really have (ground truth only)."""
        return super().measured_js().position

    def measured_js(self):
        """The encoders: motor positions plus the physical joints' lag behind their cable targets."""
        js = super().measured_js()
        from core.robots.base import JointState

        return JointState(position=self._q_sp + (js.position - self._q_target), velocity=js.velocity, effort=js.effort)

    @property
    def T_cam_base_true(self) -> np.ndarray:
        """The true registration (ground truth only)."""
        return self._T_cam_base_true.copy()

    # ------------------------------------------------------------------------ CRTK
    def update(self, dt: float) -> None:
        super().update(dt)
        self.jaw.update(dt)

    def hold(self) -> None:
        super().hold()
        if hasattr(self, "jaw"):
            self.jaw._goal = self.jaw._sp

    def jaw_open(self, angle: float | None = None):
        """Open the jaws (default 60°); returns the motion handle."""
        return self.jaw.open(angle)

    def jaw_close(self):
        """Close the jaws; returns the motion handle."""
        return self.jaw.close()

    def T_world_link(self, link: int) -> np.ndarray:
        """True world pose of pybullet link ``link`` (E_LINK, FINGER_LINKS, or a DH frame 0…5)."""
        return self.link_frames_world()[link]
