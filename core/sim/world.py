"""The simulated dVRK rig (pybullet, DIRECT, one client per World): a retraction or a thread world.

``World.from_scene`` builds the scene's objects — a flap on a background plane (retraction; or
the plane alone, a scene without a flap) or a thread on a tissue surface (thread grasping,
:mod:`core.sim.thread_body`, grasped by the jaws through :mod:`core.sim.grasp`) — and its robots
(``world.robots`` by name: ``psm1``, ``psm2`` where the scene has it, ``ecm``).

Retraction bodies
-----------------
* **Background**: a static box whose top face is the plane z = 0 (friction 1.0; the flap's own
  friction coefficient then governs the contact).
* **Flap**: a physical multibody, never teleported. The outline of the scene's
  :class:`~core.sim.scenes.FlapSpec` is cut root → free edge into ``segments`` strips (see
  :func:`core.sim.bodies.flap_segments`), each a convex solid of tissue density; neighbouring
  strips are hinged about the flap's lateral axis at mid-thickness, and every hinge has a
  position motor toward 0 rad whose moment is bounded by ``hinge_moment`` (N·m) — a bending
  stiffness that yields under load, so the flap drapes and conforms instead of acting as one plate. The
  flap rests free on the background with Coulomb friction, like the silicone phantom laid on the
  printed background in paper 003 Fig. 1: the tool, lowered to the background depth beside the
  free edge, pushes it toward the image border and it slides, bends and partly leaves the view.
  This is stable at a 1 ms physics step (5 sub-steps per 5 ms control period).
* **PSMs**: the Large Needle Driver built from the DH chain (:class:`~core.sim.arms.SimPSM`).
  ``psm1``'s RCM is above the scene on the left (paper 003 Fig. 1: "the PSM is positioned on the
  left side of the surgical scene"), ``psm2``'s (the scene's ``psm2`` section) on the right, as the
  two PSMs of a dVRK; shafts aimed at the scene centre at q = 0, homes outside the view. Shaft,
  wrist, clevis and both jaws collide with the flap. Each draws its own hand-eye error.
* **ECM**: holds the stereo endoscope; its base is placed so that the left camera is exactly at
  the scene's camera pose (:func:`core.sim.bodies.ecm_placement`), looking down at the scene.

Thread bodies
-------------
* **Tissue**: a static textured height-field mesh (the thread U-Net's tissue kinds).
* **Thread**: a chain of capsule links resting on it (one or two self-crossings possible), the
  far end stitched; the tool passes through it, the jaws hold it by the grasp rule
  (:mod:`core.sim.grasp`, applied every control period); it sleeps when at rest.
* **PSM**, **ECM** as above; the PSM's workspace floor lies 1 mm below the tissue's lowest point.
  The clevis and shaft collide with the tissue, the jaw fingers sink into it (no collision: a
  rigid static tissue clamps closing fingers open, and a tool stopped dead at the surface slides
  sideways along its shaft).
  Physics: contact-breaking threshold 0.3 mm (Bullet's 2 cm default makes every link a contact
  candidate of many triangles), joint ERP 0.9 and ``thread.solver_iterations`` iterations.

Error model: ``world.psm.T_cam_base_estimate`` is the hand-eye calibration the executor plans
with; it differs from the truth by a seeded Δ (retraction: ≈0.5°, 1–2 mm, see
:class:`~core.sim.arms.SimPSM`; a scene with a ``calibration`` section: that model, see
:mod:`core.sim.calibration`, and the camera model ``world.camera`` the perception is given then
differs from the renderer's ``world.camera_true``). ``world.T_world_cam()``,
``world.T_cam_psm_base_true()``, ``world.thread_points()`` and ``world.true_grasp_point()`` give
the truth, for metrics only.

Threading rule: the World's client belongs to one thread — the first one that calls ``step``
or ``snapshot`` (``bind_to_current_thread()`` hands it over explicitly); other threads get
RuntimeError. In the owning thread a motion handle's ``wait()`` steps the world itself (tests);
a fixed-rate control loop instead calls ``step()`` once per period and never waits. Hand ``world.snapshot()`` (frozen, pure data)
to a rendering thread with its own :class:`~core.sim.render.StereoRenderer`. A scene + seed
is reproducible bit for bit. The World's ``seed`` draws the trial (:func:`trial_spec`: the flap
laid ≤ 1.5 mm / 2° off its scene pose, the tool's start jittered) and the hand-eye error;
``world.spec`` is the scene as laid out for this trial, ``world.scene_spec`` the file's. The
scene's own ``seed`` drives its textures.
"""

from __future__ import annotations

import contextlib
import threading

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from core.geometry.camera import StereoCameraModel, StereoFrame
from core.geometry.se3 import T_from_pq_xyzw, inv_T, make_T, transform_points
from core.robots.ecm import T_tip_cam_left
from core.sim.arms import SimECM, SimPSM
from core.sim.bodies import PSM_BODIES, BodyVisual, T_world_flap, WorldState, all_visuals, ecm_placement, flap_segments
from core.sim.render import StereoRenderer, camera_model, perceived_camera_model
from core.sim.scenes import BUILT_ROBOTS, SceneSpec, load_scene

#: pybullet link index → visual link of a PSM (keys "<body>/<link>", body from PSM_BODIES)
PSM_LINK_KEYS = {2: "shaft", 3: "housing", 4: "clevis", 6: "jaw1", 7: "jaw2"}


#: per-trial variation (paper 003 repeats each case five times with the phantom laid by hand and
#: the tool starting "from a random position"): flap shift (m) and turn (rad), tool start (rad, m)
TRIAL_FLAP_SHIFT = 0.0015
TRIAL_FLAP_TURN = np.radians(2.0)
TRIAL_TOOL_ANGLE = 0.05
TRIAL_TOOL_INSERTION = 0.005


def trial_spec(spec: SceneSpec, seed: int) -> SceneSpec:
    """The scene as laid out for one trial: the flap (or the thread) moved by ≤ 1.5 mm and turned
    by ≤ 2°, the tool's start joints jittered (±0.05 rad outer yaw/pitch, ±5 mm insertion), and
    the calibration error's trial seed set, all from ``seed``."""
    from dataclasses import replace

    rng = np.random.default_rng([int(seed) & 0x7FFFFFFF, 0x5CE])
    if spec.thread is not None:
        return _thread_trial_spec(spec, seed, rng)
    r, a = TRIAL_FLAP_SHIFT * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
    turn = rng.uniform(-TRIAL_FLAP_TURN, TRIAL_FLAP_TURN)
    flap = None
    if spec.flap is not None:
        root = (spec.flap.root_xy[0] + r * np.cos(a), spec.flap.root_xy[1] + r * np.sin(a))
        flap = replace(spec.flap, root_xy=(float(root[0]), float(root[1])), yaw=float(spec.flap.yaw + turn))
    dq = np.zeros(6)
    dq[:2] = rng.uniform(-TRIAL_TOOL_ANGLE, TRIAL_TOOL_ANGLE, 2)
    dq[2] = rng.uniform(-TRIAL_TOOL_INSERTION, TRIAL_TOOL_INSERTION)
    q_home = tuple(float(x) for x in np.asarray(spec.psm.q_home, float) + dq)
    spec = replace(spec, flap=flap if spec.flap is not None else None, psm=replace(spec.psm, q_home=q_home))
    if spec.psm2 is not None:     # drawn after everything psm1's scenes drew, which stay as they were
        dq2 = np.zeros(6)
        dq2[:2] = rng.uniform(-TRIAL_TOOL_ANGLE, TRIAL_TOOL_ANGLE, 2)
        dq2[2] = rng.uniform(-TRIAL_TOOL_INSERTION, TRIAL_TOOL_INSERTION)
        q2 = tuple(float(x) for x in np.asarray(spec.psm2.q_home, float) + dq2)
        spec = replace(spec, psm2=replace(spec.psm2, q_home=q2))
    return spec


def _thread_trial_spec(spec: SceneSpec, seed: int, rng: np.random.Generator) -> SceneSpec:
    from dataclasses import replace

    r, a = TRIAL_FLAP_SHIFT * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
    turn = rng.uniform(-TRIAL_FLAP_TURN, TRIAL_FLAP_TURN)
    P = np.asarray(spec.thread.path_xy, dtype=float)
    c = P.mean(axis=0)
    R = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    P = (P - c) @ R.T + c + r * np.array([np.cos(a), np.sin(a)])
    thread = replace(spec.thread, path_xy=tuple((float(x), float(y)) for x, y in P))
    dq = np.zeros(6)
    dq[:2] = rng.uniform(-TRIAL_TOOL_ANGLE, TRIAL_TOOL_ANGLE, 2)
    dq[2] = rng.uniform(-TRIAL_TOOL_INSERTION, TRIAL_TOOL_INSERTION)
    q_home = tuple(float(x) for x in np.asarray(spec.psm.q_home, float) + dq)
    cal = None if spec.calibration is None else replace(spec.calibration, trial=int(seed))
    return replace(spec, thread=thread, psm=replace(spec.psm, q_home=q_home), calibration=cal)


def _T_from_pq(p, q) -> np.ndarray:
    return T_from_pq_xyzw(p, q)


#: soft-tissue contact: a compliant contact (N/m, N·s/m) instead of Bullet's rigid contact with
#: error-correcting impulses, which would fling a rigid flap squeezed between jaw and background
FLAP_CONTACT_STIFFNESS = 3000.0
FLAP_CONTACT_DAMPING = 20.0

#: the thread's rest is checked every this many control periods (for sleeping)
SLEEP_CHECK_PERIODS = 10

#: collision margin of the thread worlds' tissue mesh (m): the triangles are inflated by it (a thin
#: thread dragged over bare triangles tunnels under them) and the mesh is lowered by it, so that
#: the colliding surface is the drawn one
TISSUE_MARGIN = 0.0005

#: inertia (kg·m²) given to every PSM's wrist-yaw link (≈ m·l²/12 of its 20 g, 9 mm): SimPSM's yaw link
#: (DH frame 6) has no collision shape, so pybullet gives it zero inertia and q6 would never move
WRIST_YAW_INERTIA = 1.4e-7
#: m, Bullet's default contact breaking threshold (gContactBreakingThreshold), set explicitly by
#: the flap worlds because the value is process-wide and the thread worlds change it
BULLET_CONTACT_BREAKING = 0.02

#: Bullet inflates convex hulls by a collision margin of about 1 mm (measured: a hull rests
#: 0.99 mm above a plane); the flap's hull is drawn in by that much top and bottom so that it
#: rests on, and is touched at, its visual surface.
HULL_MARGIN = 0.001


def _hull_points(seg) -> np.ndarray:
    """A coarse subset of a segment's mesh vertices for its convex collision hull (fast contacts):
    every row and every third column of the top grid, and the bottom grid's outline."""
    r, k = seg.n_rows, seg.n_cols
    top = seg.vertices[: r * k].reshape(r, k, 3)
    bot = seg.vertices[r * k: 2 * r * k].reshape(r, k, 3)
    cols = sorted(set(range(0, k, 3)) | {k - 1})
    top = top[:, cols].reshape(-1, 3) - [0.0, 0.0, HULL_MARGIN]
    bot = np.concatenate([bot[0], bot[-1], bot[:, 0], bot[:, -1]]) + [0.0, 0.0, HULL_MARGIN]
    return np.unique(np.concatenate([top, bot]), axis=0)


class SimRig:
    """What every simulated rig shares: its client's thread ownership (see the threading rule in
    the module docstring), a same-thread renderer, closing. A subclass sets ``spec``, ``time``,
    ``_c`` and provides ``step``, ``snapshot`` and ``visuals``."""

    control_period = 0.005           # s (≤ 10 ms, issue 2)
    physics_dt = 0.001               # s, fixed
    substeps = 5
    _c: int | None = None
    _owner: int | None = None
    _renderer: StereoRenderer | None = None

    @property
    def task(self) -> str:
        """The gesture kind this scene is built for (``SceneSpec.task``)."""
        return self.spec.task

    def _owned_by_caller(self) -> bool:
        return self._owner is None or self._owner == threading.get_ident()

    def _claim(self) -> None:
        me = threading.get_ident()
        if self._owner is None:
            self._owner = me
        elif self._owner != me:
            raise RuntimeError("this World is stepped by another thread; hand world.snapshot() to other threads")

    def bind_to_current_thread(self) -> None:
        """Hand the World to the calling thread (the previous owner must no longer touch it)."""
        self._owner = threading.get_ident()

    def render(self) -> StereoFrame:
        """Same-thread convenience: render the current state with a renderer owned by this World."""
        if self._renderer is None:
            self._renderer = StereoRenderer(self.spec, visuals=self.visuals())
        return self._renderer.render(self.snapshot())

    @property
    def render_backend(self) -> str | None:
        """"egl" or "tiny" once :meth:`render` has run (None before)."""
        return None if self._renderer is None else self._renderer.backend

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._c is not None:
            with contextlib.suppress(pb.error):
                pb.disconnect(physicsClientId=self._c)
            self._c = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def build_rig(name_or_spec: str | SceneSpec, seed: int = 0) -> SimRig:
    """The simulated rig of a scene: a :class:`World` (flap, thread) or, for a ``suturing``
    scene, a :class:`core.sim.suture_world.SutureWorld`."""
    spec = load_scene(name_or_spec) if isinstance(name_or_spec, str) else name_or_spec
    if not isinstance(spec, SceneSpec):
        raise ValueError("build_rig needs a scene name or a SceneSpec")
    if spec.suture is not None:
        from core.sim.suture_world import SutureWorld

        return SutureWorld(spec, seed)
    return World(spec, seed)


class World(SimRig):
    """One simulated scene (see module docstring)."""

    def __init__(self, spec: SceneSpec, seed: int = 0):
        if not isinstance(spec, SceneSpec):
            raise ValueError("World needs a SceneSpec")
        self.seed = int(seed)
        self.scene_spec = spec
        self.spec = trial_spec(spec, self.seed)
        self.time = 0.0
        self._steps = 0
        self._owner: int | None = None
        self._renderer: StereoRenderer | None = None
        self._visuals: list[BodyVisual] | None = None
        spec = self.spec
        if spec.suture is not None:
            raise ValueError(f"scene {spec.name!r} is a suturing rig: build it with World.from_scene or build_rig")
        missing = [r for r in spec.robots if r not in BUILT_ROBOTS]
        if missing or {"psm1", "ecm"} - set(spec.robots):
            raise ValueError(f"scene {spec.name!r} names robots {list(spec.robots)}; the simulated rig builds "
                             f"psm1 and the ecm, and psm2 where the scene places it ({list(BUILT_ROBOTS)}) today")
        self.thread = None
        self.grasp = None
        self.tissue_uid = None
        self.background_uid = None
        self.flap_uid = None
        c = self._c = pb.connect(pb.DIRECT)
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        if spec.thread is None:
            # contactBreakingThreshold is one global of the Bullet library, not of this client: a thread
            # world built earlier in the process would otherwise leave its own value here
            pb.setPhysicsEngineParameter(fixedTimeStep=self.physics_dt, numSubSteps=1, numSolverIterations=30,
                                         deterministicOverlappingPairs=1,
                                         contactBreakingThreshold=BULLET_CONTACT_BREAKING, physicsClientId=c)
            half = max(spec.background_size / 2, 0.25)          # the table reaches beyond the drawn plane
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[half, half, 0.005], physicsClientId=c)
            self.background_uid = pb.createMultiBody(0, col, -1, basePosition=[0, 0, -0.005], physicsClientId=c)
            pb.changeDynamics(self.background_uid, -1, lateralFriction=1.0, physicsClientId=c)
            if spec.flap is not None:
                self._build_flap()
            floor_z = 0.0
        else:
            floor_z = self._build_thread_world()
        T_eb, q_ecm = ecm_placement(spec)
        self.ecm = SimECM(client=c, T_world_base=T_eb, q0=q_ecm, world=self)
        self.psm = SimPSM(client=c, T_world_base=spec.psm.T_world_base(), q0=np.asarray(spec.psm.q_home, float),
                          jaw0=spec.psm.jaw_home, T_world_cam=self.T_world_cam(), seed=self.seed, world=self,
                          floor_z=floor_z)
        self.psm2: SimPSM | None = None
        if spec.psm2 is not None:
            self.psm2 = SimPSM(client=c, T_world_base=spec.psm2.T_world_base(),
                               q0=np.asarray(spec.psm2.q_home, float), jaw0=spec.psm2.jaw_home,
                               T_world_cam=self.T_world_cam(), seed=self.seed, world=self, floor_z=floor_z,
                               name="psm2", handeye_stream=2)
        self.camera_true: StereoCameraModel = camera_model(spec)
        #: the camera model the perception is given (the true one unless the scene has a calibration error)
        self.camera: StereoCameraModel = perceived_camera_model(spec)
        self.calibration_error = None
        if spec.calibration is not None:
            from core.sim.calibration import draw_calibration_error

            self.calibration_error = draw_calibration_error(spec)
            self.psm.handeye_error = self.calibration_error.delta
            self.psm.T_cam_base_estimate = self.calibration_error.delta @ self.psm._T_cam_base_true
        if self.thread is not None:
            from core.sim.grasp import JawGrasp

            self.thread.ignore_collisions_with(self.psm.uid)
            self.thread.ignore_collisions_with(self.ecm.uid)
            # the jaw fingers sink into the tissue (they do not collide with it; the clevis and
            # shaft do): a rigid static tissue clamps closing fingers open by its contacts, and a
            # tool stopped dead at the surface slides sideways along its shaft
            for j in (self.psm.n, self.psm.n + 1):
                pb.setCollisionFilterPair(self.psm.uid, self.tissue_uid, j, -1, 0, physicsClientId=c)
            pb.changeDynamics(self.psm.uid, 5, localInertiaDiagonal=[WRIST_YAW_INERTIA] * 3, physicsClientId=c)
            self.grasp = JawGrasp(c, self.psm, self.thread)
        else:          # the wrist yaw moves: the retraction spreads the open jaws across the push
            for arm in self.psms().values():
                pb.changeDynamics(arm.uid, 5, localInertiaDiagonal=[WRIST_YAW_INERTIA] * 3, physicsClientId=c)

    @property
    def robots(self) -> dict:
        """The rig's robots by name (``psm1``, ``psm2`` where the scene has it, ``ecm``), each behind
        the CRTK robot protocol."""
        out = {"psm1": self.psm}
        if self.psm2 is not None:
            out["psm2"] = self.psm2
        out["ecm"] = self.ecm
        return out

    def psms(self) -> dict:
        """The PSMs by robot name."""
        return {k: v for k, v in self.robots.items() if k in PSM_BODIES}

    # -------------------------------------------------------------------------- thread
    #: contact-breaking threshold of the thread worlds (m; Bullet's default is 0.02)
    THREAD_CONTACT_BREAKING = 0.0003
    #: error reduction of the thread worlds' joints (Bullet's default 0.2 lets a dragged chain stretch)
    THREAD_ERP = 0.9

    def _build_thread_world(self) -> float:
        """Tissue (static mesh, zero margin) and thread; returns the PSM's workspace floor (m)."""
        from core.sim.thread_body import ThreadBody, tissue_mesh

        c, spec = self._c, self.spec
        pb.setPhysicsEngineParameter(fixedTimeStep=self.physics_dt, numSubSteps=1,
                                     numSolverIterations=int(spec.thread.solver_iterations),
                                     deterministicOverlappingPairs=1,
                                     contactBreakingThreshold=self.THREAD_CONTACT_BREAKING, erp=self.THREAD_ERP,
                                     physicsClientId=c)
        m = tissue_mesh(spec.tissue)
        col = pb.createCollisionShape(pb.GEOM_MESH, vertices=m.vertices.tolist(), indices=m.faces.ravel().tolist(),
                                      flags=pb.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=c)
        self.tissue_uid = pb.createMultiBody(0, col, -1, basePosition=[0.0, 0.0, -TISSUE_MARGIN], physicsClientId=c)
        pb.changeDynamics(self.tissue_uid, -1, lateralFriction=spec.tissue.friction, collisionMargin=TISSUE_MARGIN,
                          physicsClientId=c)
        self.thread = ThreadBody(c, spec.thread, spec.tissue)
        return float(m.vertices[:, 2].min()) - 0.001

    def thread_points(self) -> np.ndarray:
        """True thread centreline (n + 1)×3 through the links' joints, world frame, cut tip first."""
        if self.thread is None:
            raise ValueError(f"scene {self.spec.name!r} has no thread")
        return self.thread.points()

    def thread_points_cam(self) -> np.ndarray:
        """:meth:`thread_points` in the true left-camera frame."""
        return transform_points(inv_T(self.T_world_cam()), self.thread_points())

    def true_grasp_point(self, distance: float = 0.025) -> np.ndarray:
        """The thread's point ``distance`` (m) along it from the cut tip, true camera frame."""
        from core.sim.calibration import point_along

        return point_along(self.thread_points_cam(), distance)

    def grasp_point_error(self, X_planned_cam: np.ndarray, distance: float = 0.025) -> float:
        """E3 (m, paper 002 Table IV): where the PSM goes for a grasp point planned in the camera
        frame — through its estimated hand-eye — against the true grasp point."""
        T_est = inv_T(self.psm.T_cam_base_estimate)
        T_true = inv_T(self.T_cam_psm_base_true())
        p = transform_points(T_est, np.asarray(X_planned_cam, float).reshape(1, 3))[0]
        q = transform_points(T_true, self.true_grasp_point(distance).reshape(1, 3))[0]
        return float(np.linalg.norm(p - q))

    @classmethod
    def from_scene(cls, name_or_spec: str | SceneSpec, seed: int = 0) -> SimRig:
        """The scene's rig (:func:`build_rig`): a World, or the suturing rig for a suturing scene."""
        return build_rig(name_or_spec, seed)

    # ---------------------------------------------------------------------------- flap
    def _build_flap(self) -> None:
        c, f = self._c, self.spec.flap
        segs = flap_segments(f)
        self.flap_segments = segs
        Tf = T_world_flap(f)
        cols = []
        for s in segs:
            cols.append(pb.createCollisionShape(pb.GEOM_MESH, vertices=_hull_points(s).tolist(), physicsClientId=c))
        lift = make_T(p=(0, 0, 1e-5))
        T0 = lift @ Tf @ segs[0].T_flap_link
        n = len(segs)
        self._flap_com0 = segs[0].com
        kw = {}
        if n > 1:
            kw = dict(linkMasses=[s.volume * f.density for s in segs[1:]], linkCollisionShapeIndices=cols[1:],
                      linkVisualShapeIndices=[-1] * (n - 1),
                      linkPositions=[[segs[i].s0 - segs[i - 1].s0, 0, 0] for i in range(1, n)],
                      linkOrientations=[[0, 0, 0, 1]] * (n - 1),
                      linkInertialFramePositions=[s.com.tolist() for s in segs[1:]],
                      linkInertialFrameOrientations=[[0, 0, 0, 1]] * (n - 1),
                      linkParentIndices=list(range(n - 1)), linkJointTypes=[pb.JOINT_REVOLUTE] * (n - 1),
                      linkJointAxis=[[0, 1, 0]] * (n - 1))
        self.flap_uid = pb.createMultiBody(baseMass=segs[0].volume * f.density, baseCollisionShapeIndex=cols[0],
                                           baseVisualShapeIndex=-1, basePosition=T0[:3, 3].tolist(),
                                           baseOrientation=Rotation.from_matrix(T0[:3, :3]).as_quat().tolist(),
                                           baseInertialFramePosition=segs[0].com.tolist(), physicsClientId=c, **kw)
        for j in range(-1, n - 1):
            pb.changeDynamics(self.flap_uid, j, lateralFriction=f.friction, rollingFriction=0.0, spinningFriction=0.0,
                              linearDamping=0.05, angularDamping=0.05, contactStiffness=FLAP_CONTACT_STIFFNESS,
                              contactDamping=FLAP_CONTACT_DAMPING, physicsClientId=c)
        if n > 1:
            pb.setJointMotorControlArray(self.flap_uid, list(range(n - 1)), pb.POSITION_CONTROL,
                                         targetPositions=[0.0] * (n - 1), forces=[f.hinge_moment] * (n - 1),
                                         positionGains=[0.3] * (n - 1), velocityGains=[1.0] * (n - 1),
                                         physicsClientId=c)

    # ------------------------------------------------------------------------- stepping
    def step(self, n: int = 1) -> None:
        """Advance ``n`` control periods (each: arm setpoints, then ``substeps`` physics steps)."""
        self._claim()
        for _ in range(int(n)):
            self.psm.update(self.control_period)
            self.ecm.update(self.control_period)
            if self.psm2 is not None:
                self.psm2.update(self.control_period)
            if self.grasp is not None:
                self.grasp.update(self.time)
                if self._steps % SLEEP_CHECK_PERIODS == 0:
                    self.thread.update_sleep(SLEEP_CHECK_PERIODS * self.control_period, self.grasp.holding)
            for _ in range(self.substeps):
                pb.stepSimulation(physicsClientId=self._c)
            self._steps += 1
            self.time = self._steps * self.control_period

    def disturb(self, offset) -> None:
        """Slide the scene's tissue object by ``offset`` (world x, y; m): the flap (its whole chain)
        or the thread (every link and its stitch, following the tissue surface). The disturbance a
        stale plan must be withdrawn for (issue 14); tests and benches call it between steps."""
        self._claim()
        dx, dy = (float(v) for v in offset)
        if self.thread is not None:
            self.thread.slide(dx, dy, self.spec.tissue)
        elif self.flap_uid is not None:
            p, q = pb.getBasePositionAndOrientation(self.flap_uid, physicsClientId=self._c)
            pb.resetBasePositionAndOrientation(self.flap_uid, [p[0] + dx, p[1] + dy, p[2]], q, physicsClientId=self._c)
        else:
            raise ValueError(f"scene {self.spec.name!r} has no flap or thread to move")

    # --------------------------------------------------------------------------- truth
    def T_world_cam(self) -> np.ndarray:
        """True left-camera pose (OpenCV axes) from the ECM's measured joints."""
        return self.ecm.T_world_base @ self.ecm.kin.fk(self.ecm.measured_jp()) @ T_tip_cam_left(self.spec.camera.baseline)

    def T_world_tool(self) -> np.ndarray:
        """True PSM tip pose (measured joints) in the world."""
        return self.psm.T_world_base @ self.psm.measured_cp()

    def T_cam_psm_base_true(self, name: str = "psm1") -> np.ndarray:
        """True pose of PSM ``name``'s base in the left camera frame (truth, for metrics)."""
        return inv_T(self.T_world_cam()) @ self.psms()[name].T_world_base

    def flap_link_poses(self) -> dict[str, np.ndarray]:
        c = self._c
        p, q = pb.getBasePositionAndOrientation(self.flap_uid, physicsClientId=c)
        out = {"flap/seg0": _T_from_pq(p, q) @ make_T(p=-self._flap_com0)}
        n = len(self.flap_segments) - 1
        states = pb.getLinkStates(self.flap_uid, list(range(n)), computeForwardKinematics=True, physicsClientId=c)
        for j, T in enumerate(T_from_pq_xyzw([ls[4] for ls in states], [ls[5] for ls in states])):
            out[f"flap/seg{j + 1}"] = T
        return out

    def snapshot(self) -> WorldState:
        """Frozen pure-data state: time, every link's world pose, joints, jaw (thread-safe to share)."""
        self._claim()
        if self.thread is None:
            poses = {"background/plane": np.eye(4)}
            if self.flap_uid is not None:
                poses.update(self.flap_link_poses())
        else:
            poses = {"tissue/surface": np.eye(4)}
            poses.update({f"thread/link{k}": T for k, T in enumerate(self.thread.link_poses())})
        for name, arm in self.psms().items():
            frames = arm.link_frames_world()
            for j, link in PSM_LINK_KEYS.items():
                poses[f"{PSM_BODIES[name]}/{link}"] = frames[j]
        poses["ecm/scope"] = self.ecm.link_frames_world()[3]
        return WorldState.make(t=self.time, link_poses=poses,
                               joints={name: r.measured_jp() for name, r in self.robots.items()},
                               jaws={name: r.jaw.measured_jp() for name, r in self.robots.items()
                                     if getattr(r, "jaw", None) is not None},
                               T_world_cam=self.T_world_cam())

    def visuals(self) -> list[BodyVisual]:
        """Every body's visual (drawn once by a viewer, then moved with ``snapshot().link_poses``)."""
        if self._visuals is None:
            self._visuals = all_visuals(self.spec)
        return list(self._visuals)

