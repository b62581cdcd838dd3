"""The simulated suturing rig of paper 001 (pybullet, DIRECT): two Raven arms, a CTX needle, a phantom.

``World.from_scene("suture-hard", seed)`` (or :func:`core.sim.world.build_rig`) builds a
:class:`SutureWorld` from a scene's ``suture`` section (:class:`~core.sim.scenes.SutureSpec`):

* **Camera**: a fixed stereo camera (paper: Blackfly, 644×482, :func:`core.sim.needle_images.paper_camera`'s
  f = 820 px and 35 mm baseline) looking at the phantom from the side of its marked edge.
* **Arms**: ``raven_left`` and ``raven_right`` (:class:`~core.sim.raven_arms.SimRaven`, CRTK, cable
  error between command and motion), remote centres ``rcm_distance`` from the workspace on
  either side of the wound (``raven_left`` on the entry side, which is the image's left), each
  arm's base drawn off its nominal registration by the cable model's δT. Homes: an assistant
  has placed each grasper above its flank, clear of the tissue, markers toward the camera,
  inside the stereo overlap (the true joints are the closed-form IK of that pose in the true
  base); the encoders read the motor positions the cables need for it, so the kinematic
  estimate of the home is off by the cable error (≈ 26 mm, 20°).
* **Needle** (CTX: 48 mm half circle, d_c = 30.6 mm, 0.9 mm wire; tip marked yellow): a rigid
  body in its centre frame NC (tip on +x_NC), a light ring. At the start it lies in the
  inserting arm's open jaws, in the slot of its grasper at a seeded position along the arc (an
  assistant holds it there — step I of the paper, not automated — until a grasper takes it).
* **Phantom** (:class:`~core.sim.suture_bodies.PhantomGeometry`: crest of angle γ, wound, I_d/O_d,
  nine red dots) on a tray; seeded placement (shift ≤ ``placement_shift``, turn ≤ ``placement_turn``).

Grasp rule (evaluated every control period on each arm's measured jaw opening θ):
  *grasp* when θ falls below 8° after having been above 15° and the needle's centreline passes
  within ``CAPTURE_DISTANCE`` (1.5 mm) of the slot point of that arm's grasper with its plane
  within ``CAPTURE_ANGLE`` (25°) of the grasper plane: a fixed constraint from the end-effector
  link to the needle at their relative pose of that instant (nothing jumps; the needle-to-grasper
  transform is therefore whatever the grasp gave — what eq. 8–10 register), its force bounded by
  ``GRIP_FORCE``. Closing anywhere else is a *miss*. *Release* when θ rises above 15°.
  *Slip*: a held needle pulled more than ``SLIP_DISTANCE`` (1 mm) or ``SLIP_ANGLE`` (5°) off its
  grasp pose (the grip force exceeded, e.g. by the two arms pulling apart during a hand-off) loses
  that grasp — the constraint is removed and the event recorded; :meth:`SutureWorld.inject_needle_slip`
  makes it happen for tests. Two arms may hold the needle at once (the hand-off);
  ``needle_holder()`` names the earlier grasp, ``needle_holders()`` all.

Collision rules (the needle passes through the tissue):
  * the arms have no collision shapes: they touch nothing; the needle moves with them only
    through the grasp constraint;
  * needle tip (a 0.7 mm sphere, its own link) — phantom: collide until the needle is *embedded*.
    The phantom is a rigid body on a spring: a prismatic joint along its surface normal with
    stiffness ``SutureSpec.k_tissue`` (hard 165 N/m, soft 20 N/m — paper 001 §IV-A.3's skin) and
    critical-ish damping, so the tip pushes it down (it *gives*: soft ≈ 8× as far as hard) until
    the spring force reaches ``puncture_force``; then the tip pierces: the needle is embedded and
    the tip's collision with the phantom is switched off;
  * needle wire (the arc, a chain of boxes) — phantom: collide only while the needle is free
    (held by nobody and not embedded), so a dropped needle lands on the phantom; while it is held
    or embedded the wire passes through;
  * embedded ends when no point of the needle lies inside the phantom or within ``EXIT_MARGIN``
    (1.5 mm) of it (:meth:`PhantomGeometry.inside`);
    an embedded needle that no arm holds is held by the tissue (a fixed constraint to the phantom,
    its friction) — it stays where it was released; a free one falls onto the phantom or tray;
  * needle — tray: always; phantom — tray: never (the phantom hangs on its spring).

Ground truth (benchmarks and tests only, never for the controller): ``rig.truth``
(:class:`SutureTruth`). Threading and stepping as :class:`core.sim.world.World` (one client, one
owning thread; 5 ms control period, 1 ms physics). Units: m, rad, N, s.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from core.geometry.camera import StereoCameraModel
from core.geometry.se3 import inv_T, make_T, transform_points
from core.robots.raven import RavenArm
from core.sim.bodies import BodyVisual, WorldState
from core.sim.raven_arms import E_LINK, FINGER_LINKS, SimRaven
from core.sim.render import camera_model
from core.sim.scenes import RAVEN_ROBOTS, SceneSpec
from core.sim.suture_bodies import (
    ARM_PARTS_MARKER_SIDE,
    ARM_PARTS_OTHER_SIDE,
    GRASPER,
    PhantomGeometry,
    T_E_Gr,
    T_Gr_NC_slot,
    needle_points_NC,
    needle_radius,
    phantom_pose,
    slot_point_E,
    suture_visuals,
)
from core.sim.world import SimRig

CLOSE_BELOW = np.radians(8.0)
RELEASE_ABOVE = np.radians(15.0)
CAPTURE_DISTANCE = 0.0015
CAPTURE_ANGLE = np.radians(25.0)
GRIP_FORCE = 5.0                       # N (and N·m) the grasp constraint may exert
SLIP_DISTANCE = 0.001
SLIP_ANGLE = np.radians(5.0)
GRIP_ERP = 0.9                         # error reduction of the grasp constraint (Bullet's 0.2 lets it lag)
EXIT_MARGIN = 0.0015                   # m: the needle has left the tissue when no point is within this of it
NEEDLE_MASS = 0.001                    # kg (a CTX needle is ≈ 0.1 g; ×10 for the solver)
TISSUE_MASS = 0.02                     # kg, the phantom's moving part
TISSUE_DAMPING_RATIO = 0.7
HOME_HEIGHT = 0.030                    # m, grasper homes above the crest
HOME_ACROSS = 0.014                    # m, beside the wound
HOME_ALONG = 0.010                     # m, along the wound, away from the marked edge
HOME_JITTER = 0.003                    # m, each trial's homes are moved by up to this
HOME_STEREO_SHIFT = 0.010              # m toward the right camera: into the middle of the stereo overlap
JAW_HOME = np.radians(40.0)
GRASP_PSI = np.radians(-110.0)         # nominal grasp position along the needle (tip at 0)


def _T(p, q) -> np.ndarray:
    return make_T(Rotation.from_quat(q).as_matrix(), p)


def _pq(T: np.ndarray) -> tuple[list[float], list[float]]:
    return T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist()


def _angle(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


@dataclass(frozen=True, kw_only=True)
class NeedleEvent:
    """Something that happened to the needle: ``kind`` in grasp | miss | release | slip |
    puncture | exit | tissue_hold; ``robot`` the arm concerned (None for the tissue's events)."""

    t: float
    kind: str
    robot: str | None
    detail: str = ""
    depression: float | None = None     # puncture: how far the phantom had given (m)


@dataclass(frozen=True, kw_only=True)
class TissueTruth:
    """The phantom's marks in the true camera frame (m): per stitch k, I_d[k], O_d[k], E_i[k],
    E_o[k], T_C_S[k] (stitch frame S, as core.perception.tissue_tracking); the five edge dots;
    the phantom frame T_C_T; γ and w_w."""

    I_d: np.ndarray
    O_d: np.ndarray
    E_i: np.ndarray
    E_o: np.ndarray
    edge_dots: np.ndarray
    T_C_S: np.ndarray
    T_C_T: np.ndarray
    gamma: float
    w_w: float


class SutureTruth:
    """Ground truth of a :class:`SutureWorld` (benchmarks and tests only)."""

    def __init__(self, world: "SutureWorld"):
        self._w = world

    def _cam(self, T_world_x: np.ndarray) -> np.ndarray:
        return inv_T(self._w.T_world_cam()) @ T_world_x

    def T_cam_base(self, name: str) -> np.ndarray:
        """The arm's true base (RCM) in the camera."""
        return self._cam(self._w.robots[name].T_world_base)

    def q_true(self, name: str) -> np.ndarray:
        """The arm's actual joints (what the bodies have, not what the encoders read)."""
        return self._w.robots[name].true_jp()

    def T_cam_E(self, name: str) -> np.ndarray:
        """True end-effector frame E in the camera."""
        return self._cam(self._w.robots[name].T_world_link(E_LINK))

    def T_cam_grasper(self, name: str) -> np.ndarray:
        """True grasper frame Gr (core.perception.needle_pose) on the end-effector: where the
        markers are when the jaws are closed (open jaws carry them apart with the fingers)."""
        r = self._w.robots[name]
        return self._cam(r.T_world_link(E_LINK) @ T_E_Gr(r.arm.side))

    def T_cam_needle(self) -> np.ndarray:
        """The needle-centre frame NC in the camera (tip on +x_NC, the body toward −ψ)."""
        return self._cam(self._w.T_world_needle())

    def needle_tip_cam(self) -> np.ndarray:
        return transform_points(self.T_cam_needle(), np.array([[self._w.needle_radius, 0.0, 0.0]]))[0]

    def T_Gr_NC(self, name: str) -> np.ndarray:
        """The needle in the grasper frame of arm ``name`` (what eq. 8–10 estimate)."""
        return inv_T(self.T_cam_grasper(name)) @ self.T_cam_needle()

    def tissue(self) -> TissueTruth:
        g = self._w.phantom
        T = self._cam(self._w.T_world_phantom())
        tc = lambda P: transform_points(T, P)  # noqa: E731
        return TissueTruth(I_d=tc(g.I_d), O_d=tc(g.O_d), E_i=tc(g.E_i), E_o=tc(g.E_o), edge_dots=tc(g.edge_dots),
                           T_C_S=np.stack([T @ S for S in g.T_T_S()]), T_C_T=T, gamma=g.gamma,
                           w_w=float(self._w.spec.suture.w_w))

    def tissue_depression(self) -> float:
        """How far the phantom is pushed in along its normal now (m, positive = pushed in)."""
        return -self._w.tissue_offset()

    def servo_E(self, name: str, T_cam_E_des: np.ndarray, *, iterations: int = 12, periods: int = 25,
                tol: tuple[float, float] = (2e-4, np.radians(0.2))) -> tuple[float, float]:
        """Drive arm ``name``'s true end-effector to ``T_cam_E_des`` with the vision-based law of
        eq. 11–13 fed by the *true* pose (a perfect camera and registration) — for benchmarks'
        ground-truth comparisons and for tests that must place a tool exactly; never the gesture's
        controller. A coarse joint move (true IK through the inverse cable model), then iterations
        of one ``vision_servo_step`` and ``periods`` control periods each, until within ``tol``
        (m, rad). Returns the final (position, angle) error."""
        from core.robots.raven import vision_servo_step

        r = self._w.robots[name]
        T_B_des = inv_T(self.T_cam_base(name)) @ np.asarray(T_cam_E_des, dtype=float)
        try:           # the coarse move: the true joints of the pose, through the inverse cable model
            q = r.arm.ik(T_B_des, q_ref=self.q_true(name))
            h = r.move_jp(q if r.cable is None else r.cable.command_for(q))
            h.wait(5.0)
        except ValueError:     # unreachable exactly: the iterations below get as near as the limits allow
            self.truth_servo_misses = getattr(self, "truth_servo_misses", 0) + 1
        for _ in range(int(iterations)):
            T_B_hat = inv_T(self.T_cam_base(name)) @ self.T_cam_E(name)
            e = np.linalg.norm(T_B_des[:3, 3] - T_B_hat[:3, 3]), _angle(T_B_des[:3, :3] @ T_B_hat[:3, :3].T)
            if e[0] <= tol[0] and e[1] <= tol[1]:
                break
            r.servo_jp(vision_servo_step(r.arm, r.measured_jp(), T_B_des, T_B_hat))
            self._w.step(int(periods))
        T_B_hat = inv_T(self.T_cam_base(name)) @ self.T_cam_E(name)
        return float(np.linalg.norm(T_B_des[:3, 3] - T_B_hat[:3, 3])), _angle(T_B_des[:3, :3] @ T_B_hat[:3, :3].T)


def trial_suture_spec(spec: SceneSpec, seed: int) -> SceneSpec:
    """The scene as laid out for one trial: the phantom moved by ≤ ``placement_shift`` and turned
    by ≤ ``placement_turn`` (uniform, from ``seed``); the arms stay where the scene puts them."""
    s = spec.suture
    rng = np.random.default_rng([int(seed) & 0x7FFFFFFF, 0x5A7])
    r, a = s.placement_shift * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
    xy = (float(s.phantom_xy[0] + r * np.cos(a)), float(s.phantom_xy[1] + r * np.sin(a)))
    yaw = float(s.phantom_yaw + rng.uniform(-s.placement_turn, s.placement_turn))
    return replace(spec, suture=replace(s, phantom_xy=xy, phantom_yaw=yaw))


def arm_placements(spec: SceneSpec) -> dict[str, np.ndarray]:
    """Nominal ``T_world_base`` of each arm (the design placement around the scene's phantom pose):
    the left arm's tool axis at mid-workspace (θ₁ = 0, θ₂ = 90°) points from its remote centre,
    ``rcm_distance`` away, ``approach_tilt`` from the vertical, on the entry side and beyond the
    wound's far end (``approach_azimuth`` from the wound's axis), at the workspace centre
    (``HOME_HEIGHT`` above the crest), its shoulder axis as close to up as possible; the right arm
    is its mirror image through the phantom's Y–Z plane. The camera looks from the near end."""
    s = spec.suture
    T_wT = phantom_pose(s, s.phantom_xy, s.phantom_yaw)
    arm = RavenArm(side="left")
    q_mid = np.array([0.0, np.pi / 2, s.rcm_distance, 0.0, 0.0, 0.0])
    z3 = arm.frames(q_mid)[2][:3, 2]
    target = T_wT[:3, 3] + T_wT[:3, 1] * HOME_HEIGHT
    across = np.sin(s.approach_azimuth) * T_wT[:3, 0] + np.cos(s.approach_azimuth) * T_wT[:3, 2]
    to_rcm = np.cos(s.approach_tilt) * T_wT[:3, 1] + np.sin(s.approach_tilt) * across
    d = -to_rcm

    def frame(a3, up):
        a1 = up - (up @ a3) * a3
        a1 /= np.linalg.norm(a1)
        return np.column_stack([a1, np.cross(a3, a1), a3])

    R = frame(d, np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.99 else T_wT[:3, 0]) @ frame(z3, np.array([0.0, 0.0, 1.0])).T
    T_left = make_T(R, target + s.rcm_distance * to_rcm)
    M = T_wT @ np.diag([-1.0, 1.0, 1.0, 1.0]) @ inv_T(T_wT)
    S = np.diag([1.0, -1.0, 1.0, 1.0])
    return {"raven_left": T_left, "raven_right": M @ T_left @ S}


def home_pose_world(spec: SceneSpec, name: str, T_world_cam: np.ndarray, jitter: np.ndarray | None = None
                    ) -> np.ndarray:
    """Desired grasper frame Gr of an arm's home (world): above the flank on its side, the marker
    face toward the camera, x_Gr down (the needle's centre above the slot, so the slot is the
    needle's lowest point and the needle clears the tissue)."""
    s = spec.suture
    T_wT = phantom_pose(s, s.phantom_xy, s.phantom_yaw)
    sign = 1.0 if name == "raven_left" else -1.0
    p = T_wT @ np.array([sign * HOME_ACROSS, HOME_HEIGHT, HOME_ALONG, 1.0])
    p[:3] += HOME_STEREO_SHIFT * T_world_cam[:3, 0] + (0.0 if jitter is None else jitter)
    z = T_world_cam[:3, 3] - p[:3]
    z /= np.linalg.norm(z)
    x = -T_wT[:3, 1] + 0.3 * sign * T_wT[:3, 0]
    x = x - (x @ z) * z
    x /= np.linalg.norm(x)
    return make_T(np.column_stack([x, np.cross(z, x), z]), p[:3])


def home_joints(arm: RavenArm, T_world_base: np.ndarray, T_world_Gr: np.ndarray) -> np.ndarray:
    """IK of a grasper pose (turned about its marker normal in 10° steps until reachable, the
    least turned first), keeping 0.1 rad from the joint limits where possible."""
    T_E_Gr_inv = inv_T(T_E_Gr(arm.side))
    for k in sorted(range(-18, 18), key=abs):
        Rz = make_T(Rotation.from_euler("z", np.radians(10 * k)).as_matrix())
        T_B_E = inv_T(T_world_base) @ T_world_Gr @ Rz @ T_E_Gr_inv
        try:
            q = arm.ik(T_B_E)
        except ValueError:
            continue
        if np.all(q > arm.lower + 0.1) and np.all(q < arm.upper - 0.1):
            return q
    raise ValueError("no reachable home pose for the arm: check the scene's rcm_distance and approach_tilt")


class SutureWorld(SimRig):
    """The suturing rig (see module docstring)."""

    def __init__(self, spec: SceneSpec, seed: int = 0):
        if not isinstance(spec, SceneSpec) or spec.suture is None:
            raise ValueError("SutureWorld needs a SceneSpec with a 'suture' section")
        self.seed = int(seed)
        self.scene_spec = spec
        self.spec = trial_suture_spec(spec, self.seed)
        s = self.spec.suture
        self.time = 0.0
        self._steps = 0
        self._owner = None
        self._renderer = None
        self._visuals: list[BodyVisual] | None = None
        self.camera: StereoCameraModel = camera_model(self.spec)
        self.phantom = PhantomGeometry.from_spec(s)
        self.needle_radius = needle_radius(s)
        self._needle_NC = needle_points_NC(s, 60)
        self.needle_events: list[NeedleEvent] = []
        c = self._c = pb.connect(pb.DIRECT)
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=self.physics_dt, numSubSteps=1, numSolverIterations=50,
                                     deterministicOverlappingPairs=1, contactBreakingThreshold=0.001,
                                     physicsClientId=c)
        self._T_world_cam = self.spec.T_world_cam()
        self._build_tray_and_phantom()
        params = s.cable_error.params() if s.cable_error.enabled else None
        self._robots: dict[str, SimRaven] = {}
        T_wc = self._T_world_cam
        home_rng = np.random.default_rng([self.seed & 0x7FFFFFFF, 0x40E])
        for k, (name, T_wb) in enumerate(arm_placements(spec).items()):     # around the scene's phantom pose
            side = "left" if name == "raven_left" else "right"
            arm = RavenArm(side=side)
            T_home = home_pose_world(spec, name, T_wc, jitter=home_rng.uniform(-HOME_JITTER, HOME_JITTER, 3))
            rng = np.random.default_rng([self.seed & 0x7FFFFFFF, 0xCAB, k])
            self._robots[name] = SimRaven(name=name, side=side, client=c, T_world_cam=T_wc,
                                          T_cam_base_nominal=inv_T(T_wc) @ T_wb,
                                          q0=lambda T_wb_true, arm=arm, T_home=T_home: home_joints(arm, T_wb_true, T_home),
                                          jaw0=JAW_HOME, rng=rng, params=params, world=self,
                                          pot_seed=(self.seed << 4) + k)
            self._robots[name].T_E_Gr = T_E_Gr(side)    # the grasper's CAD mount (a known geometric relationship)
        self._was_open = {n: True for n in self._robots}
        self._grasps: dict[str, tuple[int, np.ndarray]] = {}     # robot → (constraint, T_E_NC)
        self._tissue_hold: int | None = None
        self._embedded = False
        self._build_needle()
        self.truth = SutureTruth(self)
        P = transform_points(inv_T(self.T_world_phantom()) @ self.T_world_needle(), self._needle_NC)
        if self.phantom.inside(P).any():         # an arm's error put it into the tissue: it is in there
            self._embedded = True
            self._update_collisions()

    # ---------------------------------------------------------------------------- build
    def _build_tray_and_phantom(self) -> None:
        c, s, g = self._c, self.spec.suture, self.phantom
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.08, 0.08, 0.005], physicsClientId=c)
        self.tray_uid = pb.createMultiBody(0, col, -1, basePosition=[0, 0, -0.005], physicsClientId=c)
        hx, hy, hz = g.slab_half_extents
        slabs = [g.T_T_slab("in"), g.T_T_slab("out")]
        col = pb.createCollisionShapeArray([pb.GEOM_BOX] * 2, halfExtents=[[hx, hy, hz]] * 2,
                                           collisionFramePositions=[T[:3, 3].tolist() for T in slabs],
                                           collisionFrameOrientations=[_pq(T)[1] for T in slabs], physicsClientId=c)
        self._T_world_phantom0 = phantom_pose(s, s.phantom_xy, s.phantom_yaw)
        p, q = _pq(self._T_world_phantom0)
        # a static base at the phantom's rest pose; the phantom slides along the base's y (its normal)
        self.phantom_uid = pb.createMultiBody(0, -1, -1, basePosition=p, baseOrientation=q, linkMasses=[TISSUE_MASS],
                                              linkCollisionShapeIndices=[col], linkVisualShapeIndices=[-1],
                                              linkPositions=[[0, 0, 0]], linkOrientations=[[0, 0, 0, 1]],
                                              linkInertialFramePositions=[[0, 0, 0]],
                                              linkInertialFrameOrientations=[[0, 0, 0, 1]], linkParentIndices=[0],
                                              linkJointTypes=[pb.JOINT_PRISMATIC], linkJointAxis=[[0, 1, 0]],
                                              physicsClientId=c)
        pb.changeDynamics(self.phantom_uid, 0, localInertiaDiagonal=[1e-4] * 3, linearDamping=0, angularDamping=0,
                          lateralFriction=0.8, physicsClientId=c)
        pb.setJointMotorControl2(self.phantom_uid, 0, pb.VELOCITY_CONTROL, force=0, physicsClientId=c)
        pb.setCollisionFilterPair(self.phantom_uid, self.tray_uid, 0, -1, 0, physicsClientId=c)
        k = s.k_tissue
        self._k, self._damp = k, 2 * TISSUE_DAMPING_RATIO * np.sqrt(k * TISSUE_MASS)
        self._g_normal = TISSUE_MASS * 9.81 * float(self._T_world_phantom0[2, 1])

    def _build_needle(self) -> None:
        c, s = self._c, self.spec.suture
        r = self.needle_radius
        P = needle_points_NC(s, 13)
        boxes, pos, orn = [], [], []
        for a, b in zip(P[:-1], P[1:]):
            L = float(np.linalg.norm(b - a))
            x = (b - a) / L
            R = np.column_stack([x, np.cross([0, 0, 1.0], x), [0, 0, 1.0]])
            boxes.append([L / 2, s.needle_wire / 2, s.needle_wire / 2])
            pos.append(((a + b) / 2).tolist())
            orn.append(Rotation.from_matrix(R).as_quat().tolist())
        col = pb.createCollisionShapeArray([pb.GEOM_BOX] * len(boxes), halfExtents=boxes, collisionFramePositions=pos,
                                           collisionFrameOrientations=orn, physicsClientId=c)
        tip = pb.createCollisionShape(pb.GEOM_SPHERE, radius=0.0007, physicsClientId=c)
        T0 = self._needle_start()
        p, q = _pq(T0)
        self.needle_uid = pb.createMultiBody(NEEDLE_MASS, col, -1, basePosition=p, baseOrientation=q,
                                             baseInertialFramePosition=[0, 0, 0], linkMasses=[NEEDLE_MASS / 20],
                                             linkCollisionShapeIndices=[tip], linkVisualShapeIndices=[-1],
                                             linkPositions=[[r, 0, 0]], linkOrientations=[[0, 0, 0, 1]],
                                             linkInertialFramePositions=[[0, 0, 0]],
                                             linkInertialFrameOrientations=[[0, 0, 0, 1]], linkParentIndices=[0],
                                             linkJointTypes=[pb.JOINT_FIXED], linkJointAxis=[[0, 0, 1]],
                                             physicsClientId=c)
        I = NEEDLE_MASS * r * r
        pb.changeDynamics(self.needle_uid, -1, localInertiaDiagonal=[I / 2, I / 2, I], lateralFriction=0.5,
                          linearDamping=0.1, angularDamping=0.1, physicsClientId=c)
        pb.changeDynamics(self.needle_uid, 0, localInertiaDiagonal=[1e-10] * 3, physicsClientId=c)
        pb.changeDynamics(self.needle_uid, -1, activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=c)
        # the assistant holds it in the inserting arm's open jaws until a grasper takes it
        self._assistant: int | None = pb.createConstraint(self.needle_uid, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0],
                                                          [0, 0, 0], p, childFrameOrientation=q, physicsClientId=c)
        pb.changeConstraint(self._assistant, maxForce=GRIP_FORCE, erp=GRIP_ERP, physicsClientId=c)
        self._update_collisions()

    def _needle_start(self) -> np.ndarray:
        """The needle in the inserting arm's grasper slot (true pose), at a seeded position along
        its arc (``GRASP_PSI`` ± ``grasp_jitter``) and ≤ 0.3 mm / 2° off the slot."""
        s = self.spec.suture
        rng = np.random.default_rng([self.seed & 0x7FFFFFFF, 0x9EE])
        psi = GRASP_PSI + rng.uniform(-s.grasp_jitter, s.grasp_jitter)
        axis = rng.normal(size=3)
        off = make_T(Rotation.from_rotvec(np.radians(rng.uniform(0, 2)) * axis / np.linalg.norm(axis)).as_matrix(),
                     rng.normal(size=3) / np.sqrt(3) * rng.uniform(0, 0.0003))
        arm = self._robots[s.inserting]
        T_w_E = arm.T_world_base @ arm.arm.fk(arm.true_jp())
        return T_w_E @ T_E_Gr(arm.arm.side) @ T_Gr_NC_slot(psi) @ off

    # ---------------------------------------------------------------------------- robots
    @property
    def robots(self) -> dict[str, SimRaven]:
        """``raven_left`` and ``raven_right`` (CRTK; see :class:`~core.sim.raven_arms.SimRaven`)."""
        return dict(self._robots)

    @property
    def entry_side(self) -> str:
        """The image side ("left"/"right") of the entry marks I_d (tissue_tracking's ``entry_side``)."""
        u = self.camera.project(self.truth.tissue().I_d.mean(axis=0, keepdims=True))[0, 0]
        v = self.camera.project(self.truth.tissue().O_d.mean(axis=0, keepdims=True))[0, 0]
        return "left" if u < v else "right"

    def marker_finger(self, name: str) -> int:
        """pybullet link of the finger carrying green 0 and blue 0 (the one opening toward the side
        :data:`~core.sim.suture_bodies.MARKER_HALF_Y` names: finger 2 on both arms)."""
        return FINGER_LINKS[1]

    # ---------------------------------------------------------------------------- truth helpers
    def T_world_cam(self) -> np.ndarray:
        return self._T_world_cam.copy()

    def T_world_needle(self) -> np.ndarray:
        p, q = pb.getBasePositionAndOrientation(self.needle_uid, physicsClientId=self._c)
        return _T(p, q)

    def T_world_phantom(self) -> np.ndarray:
        ls = pb.getLinkState(self.phantom_uid, 0, computeForwardKinematics=True, physicsClientId=self._c)
        return _T(ls[4], ls[5])

    def tissue_offset(self) -> float:
        """The phantom's displacement along its outward normal (m; negative = pushed in)."""
        return float(pb.getJointState(self.phantom_uid, 0, physicsClientId=self._c)[0])

    def disturb(self, offset) -> None:
        """Slide the phantom on its tray by ``offset`` (world x, y; m), its wound and marks with it:
        the disturbance a throw plan's recheck must catch (issue 14, docs/plans.md). Refused while
        the needle is in the tissue (it would be torn out with it)."""
        self._claim()
        dx, dy = (float(v) for v in offset)
        if not (np.isfinite(dx) and np.isfinite(dy)):
            raise ValueError(f"a disturbance is two finite offsets (m), got {offset!r}")
        if self._embedded:
            raise ValueError("the needle is in the tissue: the phantom cannot slide now")
        p, q = pb.getBasePositionAndOrientation(self.phantom_uid, physicsClientId=self._c)
        pb.resetBasePositionAndOrientation(self.phantom_uid, [p[0] + dx, p[1] + dy, p[2]], q, physicsClientId=self._c)
        self._T_world_phantom0 = self._T_world_phantom0.copy()
        self._T_world_phantom0[:2, 3] += (dx, dy)

    # ---------------------------------------------------------------------------- needle
    def needle_holders(self) -> tuple[str, ...]:
        """The arms holding the needle, earliest grasp first."""
        return tuple(self._grasps)

    def needle_holder(self) -> str | None:
        """The arm holding the needle (the earlier grasp when both do), or None."""
        return next(iter(self._grasps), None)

    @property
    def needle_embedded(self) -> bool:
        """The needle has pierced the phantom and part of it is inside."""
        return self._embedded

    def inject_needle_slip(self, name: str | None = None) -> None:
        """Make the needle slip out of ``name``'s grasp (default: the holder) — tests of the slip fault."""
        name = name or self.needle_holder()
        if name not in self._grasps:
            raise ValueError(f"{name!r} does not hold the needle (holders: {list(self._grasps)})")
        self._drop(name, "slip", "injected")

    def _drop(self, name: str, kind: str, detail: str = "") -> None:
        cid, _ = self._grasps.pop(name)
        pb.removeConstraint(cid, physicsClientId=self._c)
        self.needle_events.append(NeedleEvent(t=self.time, kind=kind, robot=name, detail=detail))
        self._after_change()

    def _after_change(self) -> None:
        c = self._c
        if self._grasps and self._tissue_hold is not None:
            pb.removeConstraint(self._tissue_hold, physicsClientId=c)
            self._tissue_hold = None
        if self._grasps and self._assistant is not None:
            pb.removeConstraint(self._assistant, physicsClientId=c)
            self._assistant = None
        if not self._grasps and self._embedded and self._tissue_hold is None:
            T = inv_T(self.T_world_phantom()) @ self.T_world_needle()
            p, q = _pq(T)
            self._tissue_hold = pb.createConstraint(self.phantom_uid, 0, self.needle_uid, -1, pb.JOINT_FIXED, [0, 0, 0],
                                                    p, [0, 0, 0], parentFrameOrientation=q, physicsClientId=c)
            pb.changeConstraint(self._tissue_hold, maxForce=GRIP_FORCE, erp=GRIP_ERP, physicsClientId=c)
            self.needle_events.append(NeedleEvent(t=self.time, kind="tissue_hold", robot=None))
        if not self._embedded and self._tissue_hold is not None:
            pb.removeConstraint(self._tissue_hold, physicsClientId=c)
            self._tissue_hold = None
        self._update_collisions()

    def _update_collisions(self) -> None:
        free = not self._grasps and not self._embedded and self._assistant is None
        pb.setCollisionFilterPair(self.needle_uid, self.phantom_uid, -1, 0, int(free), physicsClientId=self._c)
        pb.setCollisionFilterPair(self.needle_uid, self.phantom_uid, 0, 0, int(not self._embedded),
                                  physicsClientId=self._c)

    def _capture(self, name: str) -> tuple[bool, str]:
        """Is the needle in ``name``'s slot (see the grasp rule)? (yes/no, why not)."""
        arm = self._robots[name]
        T_E_NC = inv_T(arm.T_world_link(E_LINK)) @ self.T_world_needle()
        P = transform_points(T_E_NC, self._needle_NC)
        d = float(np.min(np.linalg.norm(P - slot_point_E(arm.arm.side), axis=1)))
        cos = abs(float(T_E_NC[:3, 2] @ T_E_Gr(arm.arm.side)[:3, 2]))
        if d > CAPTURE_DISTANCE:
            return False, f"needle {d * 1e3:.1f} mm from the slot"
        if cos < np.cos(CAPTURE_ANGLE):
            return False, f"needle plane {np.degrees(np.arccos(cos)):.0f}° off the grasper plane"
        return True, ""

    def _update_grasps(self) -> None:
        c = self._c
        for name, arm in self._robots.items():
            theta = arm.jaw.measured_jp()
            if name in self._grasps and theta > RELEASE_ABOVE:
                self._drop(name, "release")
            elif name not in self._grasps and self._was_open[name] and theta < CLOSE_BELOW:
                ok, why = self._capture(name)
                if ok:
                    T_E_NC = inv_T(arm.T_world_link(E_LINK)) @ self.T_world_needle()
                    p, q = _pq(T_E_NC)
                    cid = pb.createConstraint(arm.uid, E_LINK, self.needle_uid, -1, pb.JOINT_FIXED, [0, 0, 0], p,
                                              [0, 0, 0], parentFrameOrientation=q, physicsClientId=c)
                    pb.changeConstraint(cid, maxForce=GRIP_FORCE, erp=GRIP_ERP, physicsClientId=c)
                    self._grasps[name] = (cid, T_E_NC)
                    self.needle_events.append(NeedleEvent(t=self.time, kind="grasp", robot=name))
                    self._after_change()
                else:
                    self.needle_events.append(NeedleEvent(t=self.time, kind="miss", robot=name, detail=why))
            if theta > RELEASE_ABOVE:
                self._was_open[name] = True
            elif theta < CLOSE_BELOW:
                self._was_open[name] = False

    def _check_slip(self) -> None:
        for name, (_, T_E_NC) in list(self._grasps.items()):
            D = inv_T(self._robots[name].T_world_link(E_LINK) @ T_E_NC) @ self.T_world_needle()
            dist, ang = float(np.linalg.norm(D[:3, 3])), _angle(D[:3, :3])
            if dist > SLIP_DISTANCE or ang > SLIP_ANGLE:
                self._drop(name, "slip", f"pulled {dist * 1e3:.1f} mm, {np.degrees(ang):.1f}° off the grasp")

    def _check_puncture(self) -> None:
        """After a physics step: the tip pierces once it has pushed the phantom in so far that its
        spring carries the puncture force (k·x ≥ F_p: the tissue gives x = F_p/k first)."""
        if not pb.getContactPoints(self.needle_uid, self.phantom_uid, 0, 0, physicsClientId=self._c):
            return
        x = -self.tissue_offset()
        if self._k * x >= self.spec.suture.puncture_force:
            self._embedded = True
            self.needle_events.append(NeedleEvent(t=self.time, kind="puncture", robot=None,
                                                  detail=f"after the tissue gave {x * 1e3:.2f} mm", depression=x))
            self._after_change()

    def _check_exit(self) -> None:
        P = transform_points(inv_T(self.T_world_phantom()) @ self.T_world_needle(), self._needle_NC)
        if not self.phantom.inside(P, margin=EXIT_MARGIN).any():
            self._embedded = False
            self.needle_events.append(NeedleEvent(t=self.time, kind="exit", robot=None))
            self._after_change()

    def _spring(self) -> None:
        x, v = pb.getJointState(self.phantom_uid, 0, physicsClientId=self._c)[:2]
        f = -self._k * x - self._damp * v + self._g_normal
        pb.setJointMotorControl2(self.phantom_uid, 0, pb.TORQUE_CONTROL, force=float(f), physicsClientId=self._c)

    # ---------------------------------------------------------------------------- stepping
    def step(self, n: int = 1) -> None:
        """Advance ``n`` control periods: arms, grasp rule, then ``substeps`` physics steps (the
        phantom's spring and the puncture check after each), then the exit and slip checks."""
        self._claim()
        for _ in range(int(n)):
            for arm in self._robots.values():
                arm.update(self.control_period)
            self._update_grasps()
            for _ in range(self.substeps):
                self._spring()
                pb.stepSimulation(physicsClientId=self._c)
                if not self._embedded:
                    self._check_puncture()
            if self._embedded:
                self._check_exit()
            self._check_slip()
            self._steps += 1
            self.time = self._steps * self.control_period

    # ---------------------------------------------------------------------------- state
    def link_poses(self) -> dict[str, np.ndarray]:
        """World pose of every visual key."""
        poses = {"tray/box": np.eye(4)}
        T_ph = self.T_world_phantom()
        T_n = self.T_world_needle()
        for v in self.visuals():
            if v.name == "phantom":
                poses[v.key] = T_ph
            elif v.name == "needle":
                poses[v.key] = T_n
        for name, arm in self._robots.items():
            F = arm.link_frames_world()
            mf = self.marker_finger(name)
            of = FINGER_LINKS[1] if mf == FINGER_LINKS[0] else FINGER_LINKS[0]
            poses[f"{name}/shaft"] = F[3]
            poses[f"{name}/wrist"] = F[4]
            for part in ARM_PARTS_MARKER_SIDE:
                poses[f"{name}/{part}"] = F[mf]
            for part in ARM_PARTS_OTHER_SIDE:
                poses[f"{name}/{part}"] = F[of]
        return poses

    def snapshot(self) -> WorldState:
        """Frozen pure-data state: time, every visual's world pose, encoder joints, jaw openings."""
        self._claim()
        return WorldState.make(t=self.time, link_poses=self.link_poses(),
                               joints={n: r.measured_jp() for n, r in self._robots.items()},
                               jaws={n: r.jaw.measured_jp() for n, r in self._robots.items()},
                               T_world_cam=self._T_world_cam)

    def visuals(self) -> list[BodyVisual]:
        if self._visuals is None:
            self._visuals = suture_visuals(self.spec.suture, RAVEN_ROBOTS)
        return list(self._visuals)


__all__ = ["SutureWorld", "SutureTruth", "TissueTruth", "NeedleEvent", "trial_suture_spec", "arm_placements",
           "GRASPER"]
