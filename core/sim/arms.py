"""Simulated dVRK arms behind the :class:`~core.robots.base.Robot` protocol.

An arm is a pybullet multibody built from its DH chain (one link per DH frame, revolute or
prismatic about the frame's z axis) whose joints track a setpoint with position motors of
bounded force. Every control period :meth:`SimArm.update` advances the setpoint:

* ``servo_jp``/``servo_cp`` stream a target; the setpoint moves toward it at most at the joint
  velocity limits (``V_MAX``);
* ``move_jp`` interpolates in joint space, ``move_cp`` along a straight line in Cartesian space
  (position at ``speed`` m/s, orientation slerped over the same fraction) with the closed-form
  IK at each period — the RCM is respected by construction;
* ``hold`` (and a handle's ``cancel``) freezes the setpoint where it is, so the tool stops
  within one control period.

Limits: every target is clamped into the joint limits; the PSM also has a workspace floor (its
closed jaws may not go below ``floor_margin`` above the background plane) — the returned
command says what was clamped. The hand-eye error model lives in :class:`SimPSM`: see
``T_cam_base_estimate``.

Operating states and faults (CRTK, :class:`~core.robots.base.OperatingState`): every period the
arm checks the joint tracking error ``|q_setpoint − q_encoder|`` against ``tracking_tolerance``
and a second, noisier position reading — the potentiometer, ``q_encoder`` + Gaussian noise of
``pot_noise`` — against ``pot_tolerance``; either held for ``fault_periods`` consecutive periods,
a command with NaN/inf, or a Cartesian command without IK solution puts the arm in FAULT: it
holds where it is (setpoint := measured) and refuses motion (:class:`RobotFault`) until
``enable()``. :meth:`SimArm.inject_fault` makes each of these happen for tests.
"""

from __future__ import annotations

import threading

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from core.geometry.se3 import T_from_pq_xyzw, inv_T, make_T
from core.robots.base import FAULT_KINDS, CartesianCommand, JointCommand, JointState, OperatingState, RobotFault
from core.robots.dh import PRISMATIC, mdh_transform
from core.robots.ecm import ECMKinematics
from core.robots.psm import JAW_LENGTH, JAW_LIMITS, PSMKinematics


def _check_T(T) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("a Cartesian command must be a finite 4×4 transform")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError("a Cartesian command's rotation must be orthonormal with determinant +1")
    return T


class SimMotion:
    """Handle of a ``move_*`` command (CRTK): ``wait()``, ``is_busy()``, ``cancel()``."""

    def __init__(self, arm: "SimArm", command, kind: str):
        self.command = command
        self._arm = arm
        self.kind = kind
        self._busy = True
        self._event = threading.Event()

    def _finish(self) -> None:
        self._busy = False
        self._event.set()

    def is_busy(self) -> bool:
        return self._busy

    def cancel(self) -> None:
        if self._busy:
            self._arm._cancel(self)

    def wait(self, timeout: float | None = None) -> bool:
        """Until done. In the thread that steps the world this advances the simulation itself
        (``timeout`` in simulated seconds); in any other thread it waits for that thread."""
        world = self._arm._world
        if world is not None and world._owned_by_caller():
            t_end = None if timeout is None else world.time + timeout
            while self._busy and (t_end is None or world.time < t_end - 1e-12):
                world.step()
            return not self._busy
        return self._event.wait(timeout)


class _Motion:
    """Internal trajectory: gives the setpoint at each period, tells when it has arrived."""

    def __init__(self, handle: SimMotion, q_goal: np.ndarray, path=None, duration: float = 0.0):
        self.handle, self.q_goal, self.path, self.duration = handle, q_goal, path, duration
        self.elapsed = 0.0
        self.settle = 0.0


class SimArm:
    """A DH arm in a pybullet client (see module docstring)."""

    V_MAX = np.array([1.0, 1.0, 0.10, 3.0, 3.0, 3.0])      # rad/s, m/s for the prismatic joint
    FORCE = np.array([4.0, 4.0, 12.0, 0.5, 0.5, 0.5])       # N·m / N: a few N at the tip, like a dVRK
    ARRIVE_TOL = 2e-4
    SETTLE_MAX = 0.25
    #: largest |setpoint − encoder| per joint before FAULT (rad; m for the prismatic joint)
    TRACKING_TOLERANCE = np.array([0.15, 0.15, 0.01, 0.35, 0.35, 0.35])
    #: potentiometer noise (σ) and the largest |pot − encoder| before FAULT (rad; m)
    POT_NOISE = np.array([5e-4, 5e-4, 5e-5, 1e-3, 1e-3, 1e-3])
    POT_TOLERANCE = np.array([0.05, 0.05, 0.005, 0.1, 0.1, 0.1])
    #: consecutive periods a check must fail before FAULT (transients do not trip it)
    FAULT_PERIODS = 10

    def __init__(self, *, name: str, kinematics, client: int, T_world_base: np.ndarray, q0: np.ndarray,
                 link_shapes: dict[int, list[tuple]], extra_links: list[dict] | None = None, world=None,
                 pot_seed: int = 0):
        self.name = name
        self.kin = kinematics
        self._c = client
        self._world = world
        self.T_world_base = np.array(T_world_base, dtype=float)
        chain = kinematics.chain
        self.n = chain.n
        self.v_max = self.V_MAX[: self.n].copy()
        self.force = self.FORCE[: self.n].copy()
        self.tracking_tolerance = self.TRACKING_TOLERANCE[: self.n].copy()
        self.pot_noise = self.POT_NOISE[: self.n].copy()
        self.pot_tolerance = self.POT_TOLERANCE[: self.n].copy()
        self.fault_periods = int(self.FAULT_PERIODS)
        self._state = OperatingState.ENABLED
        self.fault_reason: str | None = None
        #: every fault so far: (kind, reason)
        self.faults: list[tuple[str, str]] = []
        self._pot_rng = np.random.default_rng([int(pot_seed) & 0x7FFFFFFF, 0x907])
        self._pot = np.array(q0, dtype=float)
        self._pot_offset = np.zeros(self.n)
        self._jam: dict[int, float] = {}
        self._inject_next: set[str] = set()
        self._track_bad = 0
        self._pot_bad = 0
        self._motion: _Motion | None = None
        self._servo_goal: np.ndarray | None = None
        self.q_home = np.array(q0, dtype=float)
        self._q_sp = np.array(q0, dtype=float)
        self.uid = self._build(chain, link_shapes, extra_links or [])
        for j in range(self.n):
            pb.resetJointState(self.uid, j, float(q0[j]), physicsClientId=client)
        self._apply()

    # ---------------------------------------------------------------------------- building
    def _build(self, chain, link_shapes, extra_links) -> int:
        c = self._c
        masses, cols, vis, pos, orn, inert_p, inert_o, parents, types, axes = ([] for _ in range(10))
        for i in range(chain.n):
            T = mdh_transform(chain.alpha[i], chain.a[i], chain.theta_offset[i], chain.d_offset[i])
            col = self._compound(link_shapes.get(i, []))
            masses.append(0.02)
            cols.append(col)
            vis.append(-1)
            pos.append(T[:3, 3].tolist())
            orn.append(Rotation.from_matrix(T[:3, :3]).as_quat().tolist())
            inert_p.append([0, 0, 0])
            inert_o.append([0, 0, 0, 1])
            parents.append(i)                       # link i's parent is link i−1 (0 = base)
            types.append(pb.JOINT_PRISMATIC if chain.joint_types[i] == PRISMATIC else pb.JOINT_REVOLUTE)
            axes.append(self._joint_axis(chain.joint_types[i]))
        for e in extra_links:
            masses.append(0.005)
            cols.append(self._compound(e["shapes"]))
            vis.append(-1)
            pos.append([0, 0, 0])
            orn.append([0, 0, 0, 1])
            inert_p.append([0, 0, 0])
            inert_o.append([0, 0, 0, 1])
            parents.append(e["parent"] + 1)
            types.append(pb.JOINT_REVOLUTE)
            axes.append(self._joint_axis("R"))
        p = self.T_world_base[:3, 3].tolist()
        q = Rotation.from_matrix(self.T_world_base[:3, :3]).as_quat().tolist()
        uid = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=-1, basePosition=p,
                                 baseOrientation=q, linkMasses=masses, linkCollisionShapeIndices=cols,
                                 linkVisualShapeIndices=vis, linkPositions=pos, linkOrientations=orn,
                                 linkInertialFramePositions=inert_p, linkInertialFrameOrientations=inert_o,
                                 linkParentIndices=parents, linkJointTypes=types, linkJointAxis=axes,
                                 physicsClientId=c)
        for j in range(pb.getNumJoints(uid, physicsClientId=c)):
            pb.changeDynamics(uid, j, linearDamping=0, angularDamping=0, lateralFriction=0.4, physicsClientId=c)
        return uid

    def _joint_axis(self, joint_type: str) -> list[float]:
        """A joint's axis in its link frame: +z (DH); a mirrored arm turns its revolute joints about −z."""
        return [0.0, 0.0, 1.0]

    def _compound(self, shapes: list[tuple]) -> int:
        """Collision shape from [(kind, dims, T_link_shape)]; −1 for none."""
        if not shapes:
            return -1
        ps, qs, types, half, radii, lengths = [], [], [], [], [], []
        for kind, d, T in shapes:
            types.append(pb.GEOM_BOX if kind == "box" else pb.GEOM_CYLINDER)
            half.append(list(d) if kind == "box" else [0, 0, 0])
            radii.append(d[0] if kind == "cylinder" else 0.0)
            lengths.append(d[1] if kind == "cylinder" else 0.0)
            ps.append(T[:3, 3].tolist())
            qs.append(Rotation.from_matrix(T[:3, :3]).as_quat().tolist())
        return pb.createCollisionShapeArray(types, radii=radii, halfExtents=half, lengths=lengths,
                                            collisionFramePositions=ps, collisionFrameOrientations=qs,
                                            physicsClientId=self._c)

    # ----------------------------------------------------------------------- CRTK queries
    @property
    def operating_state(self) -> OperatingState:
        return self._state

    @property
    def _enabled(self) -> bool:
        return self._state is OperatingState.ENABLED

    @property
    def is_enabled(self) -> bool:
        return self._state is OperatingState.ENABLED

    def measured_pot_jp(self) -> np.ndarray:
        """The potentiometers' joint positions (the second, noisier reading, updated each period)."""
        return self._pot.copy()

    def measured_js(self) -> JointState:
        st = pb.getJointStates(self.uid, list(range(self.n)), physicsClientId=self._c)
        return JointState(position=np.array([s[0] for s in st]), velocity=np.array([s[1] for s in st]),
                          effort=np.array([s[3] for s in st]))

    def measured_jp(self) -> np.ndarray:
        return self.measured_js().position

    def measured_cp(self) -> np.ndarray:
        return self.kin.fk(self.measured_jp())

    def setpoint_jp(self) -> np.ndarray:
        return self._q_sp.copy()

    def setpoint_cp(self) -> np.ndarray:
        return self.kin.fk(self._q_sp)

    # ---------------------------------------------------------------------- CRTK commands
    def _require_enabled(self) -> None:
        if self._state is OperatingState.FAULT:
            raise RobotFault(self.name, self.fault_reason or "fault")
        if self._state is OperatingState.PAUSED:
            raise RuntimeError(f"{self.name} is paused; call resume() first")
        if self._state is not OperatingState.ENABLED:
            raise RuntimeError(f"{self.name} is disabled; call enable() first")

    def _corrupt(self, x: np.ndarray) -> np.ndarray:
        """An injected ``nan_command``: this command arrives corrupted (NaN), as from a bad bus."""
        if "nan_command" in self._inject_next:
            self._inject_next.discard("nan_command")
            x = np.array(x, dtype=float)
            x.reshape(-1)[0] = np.nan
        return x

    def _joint_command(self, q) -> JointCommand:
        q = self._corrupt(np.asarray(q, dtype=float).reshape(-1))
        if q.shape[0] != self.n:
            raise ValueError(f"{self.name}: a joint command needs {self.n} finite values")
        if not np.all(np.isfinite(q)):
            self.fault("nan_command", f"a joint command held non-finite values {np.round(q, 4).tolist()}")
            raise ValueError(f"{self.name}: a joint command needs {self.n} finite values (refused; {self.name} is in FAULT)")
        qc, clamped = self.kin.limits.clamp(q)
        return JointCommand(requested=q.copy(), sent=qc, clamped=clamped)

    def _ik(self, T: np.ndarray) -> np.ndarray:
        """Closed-form IK; no solution (or an injected ``ik_failure``) puts the arm in FAULT."""
        try:
            if "ik_failure" in self._inject_next:
                self._inject_next.discard("ik_failure")
                raise ValueError("no IK solution (injected)")
            q = self.kin.ik(T)
            if not np.all(np.isfinite(q)):
                raise ValueError("IK gave non-finite joints")
            return q
        except ValueError as e:
            self.fault("ik_failure", f"IK failed for a commanded pose: {e}")
            raise ValueError(f"{self.name}: {e} (refused; {self.name} is in FAULT)") from None

    def _workspace(self, T: np.ndarray) -> tuple[np.ndarray, bool]:
        return T, False

    def _cartesian_command(self, T) -> CartesianCommand:
        T = self._corrupt(np.asarray(T, dtype=float))
        if T.shape == (4, 4) and not np.all(np.isfinite(T)):
            self.fault("nan_command", "a Cartesian command held non-finite values")
            raise ValueError(f"{self.name}: a Cartesian command must be a finite 4×4 transform "
                             f"(refused; {self.name} is in FAULT)")
        T = _check_T(T)
        Tw, ws = self._workspace(T.copy())
        q = self._ik(Tw)
        qc, clamped = self.kin.limits.clamp(q)
        sent = self.kin.fk(qc)
        return CartesianCommand(requested=T.copy(), sent=sent, q_sent=qc, joint_clamped=clamped, workspace_clamped=ws,
                                position_change=float(np.linalg.norm(sent[:3, 3] - T[:3, 3])))

    def servo_jp(self, q) -> JointCommand:
        self._require_enabled()
        cmd = self._joint_command(q)
        self._stop_motion()
        self._servo_goal = cmd.sent
        return cmd

    def servo_cp(self, T) -> CartesianCommand:
        self._require_enabled()
        cmd = self._cartesian_command(T)
        self._stop_motion()
        self._servo_goal = cmd.q_sent
        return cmd

    def move_jp(self, q) -> SimMotion:
        self._require_enabled()
        cmd = self._joint_command(q)
        h = SimMotion(self, cmd, "move_jp")
        self._start(_Motion(h, cmd.sent))
        return h

    def move_cp(self, T, speed: float = 0.02, angular_speed: float = 1.0) -> SimMotion:
        """Straight-line Cartesian motion at ``speed`` m/s (orientation at ≤ ``angular_speed`` rad/s)."""
        self._require_enabled()
        if not (speed > 0 and angular_speed > 0):
            raise ValueError("move_cp speeds must be positive")
        cmd = self._cartesian_command(T)
        T0 = self.kin.fk(self._q_sp)
        T1 = cmd.sent
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        R0 = T0[:3, :3]
        rotvec = Rotation.from_matrix(R0.T @ T1[:3, :3]).as_rotvec()     # R(s) = R0·exp(s·[rotvec]×)
        angle = float(np.linalg.norm(rotvec))
        duration = max(dist / speed, angle / angular_speed, 1e-9)
        axis = rotvec / angle if angle > 1e-12 else np.zeros(3)
        K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])

        def path(s: float) -> np.ndarray:
            a = s * angle                                                # Rodrigues' formula (slerp)
            R = R0 @ (np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K))
            return make_T(R, T0[:3, 3] + s * (T1[:3, 3] - T0[:3, 3]))

        h = SimMotion(self, cmd, "move_cp")
        self._start(_Motion(h, cmd.q_sent, path=path, duration=duration))
        return h

    def hold(self) -> None:
        """Freeze the setpoint where it is now (stops within one control period)."""
        self._stop_motion()
        self._servo_goal = None

    def enable(self) -> None:
        """Power on (from DISABLED) or reset a FAULT: the setpoint starts at the measured position.
        A reset also clears the injected faults (the cause was fixed)."""
        self.hold()
        self._jam.clear()
        self._pot_offset[:] = 0.0
        self._inject_next.clear()
        self._track_bad = self._pot_bad = 0
        self._state = OperatingState.ENABLED
        self.fault_reason = None
        self._q_sp = self.measured_jp()
        self._apply()

    def disable(self) -> None:
        """Power off: motion stops, the brakes hold the measured position, commands are refused."""
        self.hold()
        self._q_sp = self.measured_jp()
        self._apply()
        self._state = OperatingState.DISABLED

    def pause(self) -> None:
        """Hold and refuse motion until :meth:`resume` (no effect unless ENABLED)."""
        if self._state is OperatingState.ENABLED:
            self.hold()
            self._state = OperatingState.PAUSED

    def resume(self) -> None:
        if self._state is OperatingState.PAUSED:
            self._q_sp = self.measured_jp()
            self._state = OperatingState.ENABLED

    def fault(self, kind: str, reason: str) -> None:
        """Enter FAULT: motion stops, the arm holds where it is now, commands are refused."""
        if self._state is OperatingState.FAULT:
            return
        self.hold()
        self._q_sp = self.measured_jp()
        self._apply()
        self._state = OperatingState.FAULT
        self.fault_reason = f"{self.name}: {reason}"
        self.faults.append((kind, self.fault_reason))

    def inject_fault(self, kind: str, *, joint: int = 0, offset: float | None = None) -> None:
        """Make a fault happen (tests): ``tracking_error`` jams ``joint`` at its position + ``offset``
        (default 2× its tolerance) — the motor can no longer move it; ``potentiometer`` offsets that
        joint's potentiometer by ``offset`` (default 2× its tolerance); ``ik_failure`` makes the next
        Cartesian command's IK fail; ``nan_command`` corrupts the next command with NaN. The arm's
        own checks then detect it and go to FAULT."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {kind!r}; known: {', '.join(FAULT_KINDS)}")
        if not 0 <= int(joint) < self.n:
            raise ValueError(f"{self.name} has joints 0…{self.n - 1}, not {joint}")
        j = int(joint)
        if kind == "tracking_error":
            d = 2.0 * self.tracking_tolerance[j] if offset is None else float(offset)
            self._jam[j] = float(self.measured_jp()[j]) + d
        elif kind == "potentiometer":
            self._pot_offset[j] = 2.0 * self.pot_tolerance[j] if offset is None else float(offset)
        else:
            self._inject_next.add(kind)

    def home(self) -> SimMotion:
        return self.move_jp(self.q_home)

    # -------------------------------------------------------------------------- internals
    def _start(self, m: _Motion) -> None:
        self._stop_motion()
        self._servo_goal = None
        self._motion = m

    def _stop_motion(self) -> None:
        if self._motion is not None:
            self._motion.handle._finish()
            self._motion = None

    def _cancel(self, handle: SimMotion) -> None:
        if self._motion is not None and self._motion.handle is handle:
            self.hold()

    def _rate_limit(self, target: np.ndarray, dt: float) -> np.ndarray:
        step = np.clip(target - self._q_sp, -self.v_max * dt, self.v_max * dt)
        return self._q_sp + step

    def update(self, dt: float) -> None:
        """Check the last period's joints (tracking, potentiometers), advance the setpoint by one
        control period and send it to the joint motors."""
        self._check_faults()
        if self._enabled:
            m = self._motion
            if m is not None:
                m.elapsed += dt
                if m.path is not None:
                    s = min(1.0, m.elapsed / m.duration)
                    try:
                        target = self.kin.limits.clamp(self._ik(self._workspace(m.path(s))[0]))[0]
                    except ValueError:
                        target = None  # FAULT: the arm holds
                    if s >= 1.0 and target is not None:
                        target = m.q_goal
                else:
                    target = m.q_goal
                if target is not None:
                    self._q_sp = self._rate_limit(target, dt)
                    if np.abs(self._q_sp - m.q_goal).max() < 1e-12:
                        m.settle += dt
                        if np.abs(self.measured_jp() - m.q_goal).max() < self.ARRIVE_TOL or m.settle >= self.SETTLE_MAX:
                            self._stop_motion()
            elif self._servo_goal is not None:
                self._q_sp = self._rate_limit(self._servo_goal, dt)
        self._apply()

    def _check_faults(self) -> None:
        for j, q in self._jam.items():  # a jammed joint: held where it jammed whatever the motor does
            pb.resetJointState(self.uid, j, q, physicsClientId=self._c)
        q = self.measured_jp()
        self._pot = q + self._pot_rng.normal(0.0, self.pot_noise) + self._pot_offset
        if self._state not in (OperatingState.ENABLED, OperatingState.PAUSED):
            self._track_bad = self._pot_bad = 0
            return
        track = np.abs(self._q_sp - q)
        self._track_bad = self._track_bad + 1 if np.any(track > self.tracking_tolerance) else 0
        pot = np.abs(self._pot - q)
        self._pot_bad = self._pot_bad + 1 if np.any(pot > self.pot_tolerance) else 0
        unit = ["rad" if t != PRISMATIC else "m" for t in self.kin.chain.joint_types[: self.n]]
        if self._track_bad >= self.fault_periods:
            j = int(np.argmax(track / self.tracking_tolerance))
            self.fault("tracking_error", f"joint {j + 1} tracking error {track[j]:.4f} {unit[j]} > "
                                         f"{self.tracking_tolerance[j]:.4f} {unit[j]} for {self._track_bad} periods")
        elif self._pot_bad >= self.fault_periods:
            j = int(np.argmax(pot / self.pot_tolerance))
            self.fault("potentiometer", f"joint {j + 1} encoder and potentiometer disagree by {pot[j]:.4f} "
                                        f"{unit[j]} > {self.pot_tolerance[j]:.4f} {unit[j]}")

    def _apply(self) -> None:
        pb.setJointMotorControlArray(self.uid, list(range(self.n)), pb.POSITION_CONTROL,
                                     targetPositions=self._q_sp.tolist(), targetVelocities=[0.0] * self.n,
                                     forces=self.force.tolist(), positionGains=[0.8] * self.n,
                                     velocityGains=[1.0] * self.n, physicsClientId=self._c)

    def link_frames_world(self) -> list[np.ndarray]:
        """World poses of every pybullet link frame (DH frames 1…n, then extra links)."""
        n = pb.getNumJoints(self.uid, physicsClientId=self._c)
        states = pb.getLinkStates(self.uid, list(range(n)), computeForwardKinematics=True, physicsClientId=self._c)
        return list(T_from_pq_xyzw([ls[4] for ls in states], [ls[5] for ls in states]))


class SimJaw:
    """The PSM's jaw (CRTK ``jaw``): opening angle in rad, −20°…80°, two fingers at ∓angle/2."""

    V_MAX = 2.0

    def __init__(self, arm: "SimPSM", angle0: float):
        self._arm = arm
        self._sp = float(angle0)
        self._goal = float(angle0)
        self._handle: SimMotion | None = None
        self._settle = 0.0

    def measured_jp(self) -> float:
        a = pb.getJointState(self._arm.uid, self._arm.n, physicsClientId=self._arm._c)[0]
        b = pb.getJointState(self._arm.uid, self._arm.n + 1, physicsClientId=self._arm._c)[0]
        return float(b - a)

    def setpoint_jp(self) -> float:
        return self._sp

    def move_jp(self, angle: float) -> SimMotion:
        self._arm._require_enabled()
        a = float(angle)
        if not np.isfinite(a):
            self._arm.fault("nan_command", "a jaw command held a non-finite angle")
            raise ValueError("jaw angle must be finite (refused; the arm is in FAULT)")
        sent = float(np.clip(a, *JAW_LIMITS))
        cmd = JointCommand(requested=np.array([a]), sent=np.array([sent]), clamped=np.array([sent != a]))
        if self._handle is not None:
            self._handle._finish()
        self._goal = sent
        self._settle = 0.0
        self._handle = SimMotion(self._arm, cmd, "jaw")
        return self._handle

    def open(self, angle: float | None = None) -> SimMotion:
        return self.move_jp(np.radians(60.0) if angle is None else angle)

    def close(self) -> SimMotion:
        return self.move_jp(0.0)

    def update(self, dt: float) -> None:
        if self._arm._enabled:
            self._sp += float(np.clip(self._goal - self._sp, -self.V_MAX * dt, self.V_MAX * dt))
        if self._handle is not None and self._sp == self._goal:
            self._settle += dt               # a jaw closing on tissue stops short: done after a settle time
            if abs(self.measured_jp() - self._goal) < 0.02 or self._settle >= SimArm.SETTLE_MAX:
                self._handle._finish()
                self._handle = None
        c, uid, n = self._arm._c, self._arm.uid, self._arm.n
        pb.setJointMotorControlArray(uid, [n, n + 1], pb.POSITION_CONTROL, targetPositions=[-self._sp / 2, self._sp / 2],
                                     forces=[0.1, 0.1], positionGains=[0.8, 0.8], physicsClientId=c)


def handeye_error(seed: int, stream: int | None = None, deg: float = 0.5,
                  mm: tuple[float, float] = (1.0, 2.0)) -> np.ndarray:
    """The seeded hand-eye calibration error Δ of a simulated PSM (4×4, camera frame): a rotation of
    ``deg`` about a random axis and a translation of ``mm`` (uniform, mm) in a random direction;
    ``T_cam_base_estimate = Δ · T_cam_base_true`` (:class:`SimPSM`; ``stream``: the second PSM's own draw)."""
    rng = np.random.default_rng([int(seed) & 0x7FFFFFFF, 0x4E1] + ([] if stream is None else [int(stream)]))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    tdir = rng.normal(size=3)
    tdir /= np.linalg.norm(tdir)
    return make_T(Rotation.from_rotvec(axis * np.radians(deg)).as_matrix(), tdir * rng.uniform(*mm) * 1e-3)


class SimPSM(SimArm):
    """Simulated dVRK PSM with a Large Needle Driver (jaws), a workspace floor and hand-eye error.

    ``T_cam_base_estimate`` is what a hand-eye calibration would give: the true camera→base
    transform with a seeded error Δ applied in the camera frame,
    ``T_cam_base_estimate = Δ · T_cam_base_true``, Δ = (rotation of ``handeye_deg`` ≈ 0.5° about a
    random axis, translation of 1–2 mm in a random direction). A target planned in the camera
    frame and sent through the estimate lands |t| + 0.5°·|p| ≈ 2–3 mm from where it was meant.
    """

    def __init__(self, *, client: int, T_world_base: np.ndarray, q0, jaw0: float, T_world_cam: np.ndarray,
                 seed: int, floor_z: float = 0.0, floor_margin: float = 0.0005, world=None,
                 handeye_deg: float = 0.5, handeye_mm: tuple[float, float] = (1.0, 2.0), name: str = "psm",
                 handeye_stream: int | None = None):
        from core.robots.psm import PITCH_TO_YAW, SHAFT_RADIUS

        d4 = 0.4162
        rot_y90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
        shapes = {
            2: [("cylinder", (SHAFT_RADIUS, 0.30), make_T(p=(0, 0, d4 - 0.008 - 0.15)))],
            3: [("cylinder", (SHAFT_RADIUS, 0.008), make_T(p=(0, 0, -0.004)))],
            4: [("cylinder", (0.0022, PITCH_TO_YAW + 0.003), make_T(rot_y90, (PITCH_TO_YAW / 2, 0, 0)))],
        }
        half = (0.0011, JAW_LENGTH / 2, 0.0018)
        jaws = [{"parent": 5, "shapes": [("box", half, make_T(p=(half[0], half[1], 0)))]},
                {"parent": 5, "shapes": [("box", half, make_T(p=(-half[0], half[1], 0)))]}]
        self.floor_z, self.floor_margin = float(floor_z), float(floor_margin)
        pot_seed = seed if handeye_stream is None else (seed << 4) + handeye_stream  # its own potentiometer noise
        super().__init__(name=name, kinematics=PSMKinematics(), client=client, T_world_base=T_world_base, q0=q0,
                         link_shapes=shapes, extra_links=jaws, world=world, pot_seed=pot_seed)
        self.jaw = SimJaw(self, jaw0)
        pb.resetJointState(self.uid, self.n, -jaw0 / 2, physicsClientId=client)
        pb.resetJointState(self.uid, self.n + 1, jaw0 / 2, physicsClientId=client)
        for j in (self.n, self.n + 1):
            pb.changeDynamics(self.uid, j, lateralFriction=0.3, physicsClientId=client)
        self.jaw.update(0.0)
        # hand-eye calibration error (seeded; a second PSM of the same world draws its own: ``handeye_stream``)
        self.handeye_error = handeye_error(seed, handeye_stream, handeye_deg, handeye_mm)
        self._T_cam_base_true = inv_T(T_world_cam) @ self.T_world_base
        self.T_cam_base_estimate = self.handeye_error @ self._T_cam_base_true

    def _workspace(self, T: np.ndarray) -> tuple[np.ndarray, bool]:
        """Floor: the closed jaws' end (tip + JAW_LENGTH·z_tip) stays ``floor_margin`` above the background."""
        Tw = self.T_world_base @ T
        lowest = Tw[2, 3] + JAW_LENGTH * min(Tw[2, 2], 0.0)
        need = self.floor_z + self.floor_margin
        if lowest >= need:
            return T, False
        Tw[2, 3] += need - lowest
        return inv_T(self.T_world_base) @ Tw, True

    def update(self, dt: float) -> None:
        super().update(dt)
        self.jaw.update(dt)

    def hold(self) -> None:
        super().hold()
        if hasattr(self, "jaw"):
            self.jaw._goal = self.jaw._sp


class SimECM(SimArm):
    """Simulated dVRK ECM holding the stereo endoscope (it holds still unless commanded)."""

    def __init__(self, *, client: int, T_world_base: np.ndarray, q0, world=None):
        from core.robots.ecm import SCOPE_RADIUS

        shapes = {3: [("cylinder", (SCOPE_RADIUS, 0.30), make_T(p=(0, 0, -0.151)))]}
        super().__init__(name="ecm", kinematics=ECMKinematics(), client=client, T_world_base=T_world_base, q0=q0,
                         link_shapes=shapes, world=world)
        self.jaw = None
