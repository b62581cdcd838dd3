"""The suture thread as a physical body on a smooth tissue surface (paper 002's scenes, in pybullet).

Tissue
------
A static height field z = h(x, y) (:class:`~core.sim.scenes.TissueSpec`: a tilt, a few long
waves and Gaussian bumps — the same family of surfaces as the thread generator's), meshed on a
4 mm lattice (chord error against h below 0.05 mm for these surfaces). The one mesh is rendered
(textured with :mod:`core.sim.thread_images`' procedural texture of the tissue kind, imported,
drawn at 0.1 mm per texel) and collides as a concave triangle mesh (the World inflates its
triangles by a 0.5 mm margin and lowers it by as much, so that the colliding surface is the
drawn one while a thin thread dragged over it cannot tunnel under a triangle). Why a 4 mm
lattice: the cost of a capsule–mesh contact grows with the triangles under it (2 mm: ×2).

Thread
------
A chain of ``n = round(length / link_length)`` rigid capsules of the thread's radius, each a
maximal-coordinate rigid body (``useMaximalCoordinates``: Bullet's fast rigid-body solver),
joined end to end by point-to-point constraints (free bending and twisting: a suture has no
shape memory worth modelling; on tissue its shape is held by friction). The rest shape: the
scene's planar path draped on the tissue (centre one radius above h along the normal; the upper
pass of each self-crossing lifted by one diameter over ±3 mm, so it rests on the lower one),
then cut into ``n`` equal chords — the chain's 3D length is the thread's length exactly.
Neighbouring links do not collide with each other; any two others do (a crossing's upper strand
lies on the lower one and stays there). The far end is stitched to the tissue (a
point-to-point constraint to a static point, its force bounded by ``anchor_force``) when
``anchored``. The tool touches the thread only through a grasp (:mod:`core.sim.grasp`): the
jaws pass through it — a jaw sweeping the thread aside or inward would widen the grasp's capture
far beyond the ±1 mm that paper 002's trial offsets (1 mm apart) imply.

Physical parameters (:class:`~core.sim.scenes.ThreadSpec`): 2 mm links (55 for 110 mm, 95 for
190 mm); mass per length 0.02 kg/m (real sutures ≈ 1e-4 kg/m: scaled up for the solver;
quasi-static motion on tissue does not depend on it, friction and weight scale together);
isotropic link inertia m·l²/12 (a capsule's own axial inertia, 10⁻⁴ of that, lets the links spin
up in the solver); Coulomb friction 0.8 with the tissue; rolling friction 0.1 mm (a capsule
would otherwise roll down a 14° slope); velocity damping 0.5 /s. The World solves the chain's
joints with ERP 0.9 (at Bullet's 0.2 a dragged chain lags ≈ v·dt/ERP per joint: 5 % stretch at
10 mm/s; at 0.9, 0.25 %) and 15 solver iterations. Sleeping (:meth:`ThreadBody.update_sleep`):
a thread at rest and not held is deactivated, and then costs nothing to step; a grasp wakes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from core.geometry.polyline import resample, self_crossings
from core.geometry.se3 import make_T
from core.sim.scenes import ThreadSpec, TissueSpec
from core.sim.thread_images import random_tissue_texture

#: width (m, each side) of the lift of a crossing's upper pass
CROSSING_HALF_WIDTH = 0.003
#: a link slower than this (m/s) for REST_TIME (s) is at rest; a thread at rest sleeps
REST_SPEED = 0.003
REST_TIME = 0.3
#: texture resolution of the thread generator's textures (m per texel)
TEXTURE_RES = 0.0001


# ----------------------------------------------------------------------------------- tissue
def tissue_height(t: TissueSpec, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """h(x, y) and its partial derivatives (m, world frame)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    z = t.tilt[0] * x + t.tilt[1] * y
    zx = np.full_like(z, t.tilt[0])
    zy = np.full_like(z, t.tilt[1])
    for A, kx, ky, ph in t.waves:
        arg = kx * x + ky * y + ph
        z = z + A * np.sin(arg)
        zx = zx + A * kx * np.cos(arg)
        zy = zy + A * ky * np.cos(arg)
    for B, bx, by, sg in t.bumps:
        g = B * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2 * sg**2))
        z = z + g
        zx = zx - g * (x - bx) / sg**2
        zy = zy - g * (y - by) / sg**2
    return z, zx, zy


def tissue_normal(t: TissueSpec, x, y) -> np.ndarray:
    """Unit surface normals (…×3), pointing up (out of the tissue)."""
    _, zx, zy = tissue_height(t, x, y)
    n = np.stack([-zx, -zy, np.ones_like(zx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def tissue_bounds(t: TissueSpec) -> tuple[float, float, float, float]:
    cx, cy = t.centre_xy
    ex, ey = t.extent
    return cx - ex / 2, cy - ey / 2, cx + ex / 2, cy + ey / 2


@dataclass(frozen=True)
class TissueMesh:
    vertices: np.ndarray     # V×3, world
    faces: np.ndarray        # F×3
    uvs: np.ndarray          # V×2 texture coordinates
    normals: np.ndarray      # V×3


def tissue_mesh(t: TissueSpec) -> TissueMesh:
    """The lattice mesh of the height field (world frame), with texture coordinates."""
    x0, y0, x1, y1 = tissue_bounds(t)
    nx = int(np.ceil((x1 - x0) / t.grid)) + 1
    ny = int(np.ceil((y1 - y0) / t.grid)) + 1
    X, Y = np.meshgrid(np.linspace(x0, x1, nx), np.linspace(y0, y1, ny))
    Z = tissue_height(t, X, Y)[0]
    V = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    W, H = _texture_size(t)
    uv = np.stack([((X - x0) / TEXTURE_RES + 0.5) / W, ((Y - y0) / TEXTURE_RES + 0.5) / H], axis=-1).reshape(-1, 2)
    return TissueMesh(vertices=V, faces=F, uvs=uv, normals=tissue_normal(t, X, Y).reshape(-1, 3))


def _texture_size(t: TissueSpec) -> tuple[int, int]:
    x0, y0, x1, y1 = tissue_bounds(t)
    return int(np.ceil((x1 - x0) / TEXTURE_RES)) + 2, int(np.ceil((y1 - y0) / TEXTURE_RES)) + 2


def tissue_texture_image(t: TissueSpec) -> np.ndarray:
    """S×S×3 uint8 albedo of the tissue: the thread generator's texture of ``t.kind`` (vessels,
    mottling, muscle fibres, …), drawn from ``t.texture_seed`` at 0.1 mm per texel over the
    tissue's extent, resampled to a power-of-two side S (the mesh's texture coordinates are
    fractions of the extent)."""
    x0, y0, x1, y1 = tissue_bounds(t)
    rng = np.random.default_rng([int(t.texture_seed) & 0x7FFFFFFF, 0x7155])
    tex, kind = random_tissue_texture(rng, x0, y0, x1, y1, tissues=(t.kind,))
    assert kind == t.kind
    img = np.clip(np.rint(tex.rgb * 255.0), 0, 255).astype(np.uint8)
    # the EGL renderer draws a texture whose sides are not powers of two without its colours
    side = 1 << int(np.ceil(np.log2(max(img.shape[:2]))))
    return cv2.resize(img, (side, side), interpolation=cv2.INTER_LINEAR)


# ------------------------------------------------------------------------------ rest shape
def path_crossings(path_xy: np.ndarray, step: float = 0.0005) -> np.ndarray:
    """Self-crossings of a planar path as K×2 arc lengths (first pass, second pass), in order
    of the first pass (m from the path's start)."""
    P, s = resample(np.asarray(path_xy, dtype=float), step, min_segments=2)
    out = []
    for i, ti, j, tj in self_crossings(P):
        out.append((s[i] + ti * (s[i + 1] - s[i]), s[j] + tj * (s[j + 1] - s[j])))
    return np.array(sorted(out), dtype=float).reshape(-1, 2)


def _equal_chords(C: np.ndarray, chord: float, n: int) -> np.ndarray:
    """n + 1 points along the dense polyline C (from C[0]) with consecutive distances exactly
    ``chord``."""
    out = [C[0]]
    p, i = C[0], 0
    for _ in range(n):
        while i + 1 < len(C) and np.linalg.norm(C[i + 1] - p) < chord:
            i += 1
        if i + 1 >= len(C):
            raise ValueError("the thread's path is too short for its length")
        a, b = C[i], C[i + 1]                 # |a − p| < chord ≤ |b − p|: solve |a + u(b − a) − p| = chord
        d, e = b - a, a - p
        A, B, Cc = d @ d, 2 * d @ e, e @ e - chord**2
        u = (-B + np.sqrt(max(B * B - 4 * A * Cc, 0.0))) / (2 * A)
        p = a + u * d
        out.append(p)
    return np.array(out)


def thread_rest_points(thread: ThreadSpec, tissue: TissueSpec) -> np.ndarray:
    """(n + 1)×3 joint points of the chain at rest (world, m), cut tip first (see module doc)."""
    r = thread.diameter / 2
    n = max(int(round(thread.length / thread.link_length)), 2)
    P, s = resample(np.asarray(thread.path_xy, dtype=float), 0.0001, min_segments=2)
    lift = np.full(len(s), r)
    for (sa, sb), o in zip(path_crossings(thread.path_xy), thread.over):
        u = np.clip(np.abs(s - (sa if o == 0 else sb)) / CROSSING_HALF_WIDTH, 0.0, 1.0)
        lift += 2 * r * 0.5 * (1.0 + np.cos(np.pi * u))
    z = tissue_height(tissue, P[:, 0], P[:, 1])[0]
    C = np.stack([P[:, 0], P[:, 1], z], axis=1) + lift[:, None] * tissue_normal(tissue, P[:, 0], P[:, 1])
    return _equal_chords(C, thread.length / n, n)


def link_poses_from_points(points: np.ndarray) -> list[np.ndarray]:
    """4×4 pose of each link: origin at the segment's middle, z along it (tip → far end)."""
    out = []
    for a, b in zip(points[:-1], points[1:]):
        z = (b - a) / np.linalg.norm(b - a)
        x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        out.append(make_T(np.stack([x, np.cross(z, x), z], axis=1), (a + b) / 2))
    return out


# --------------------------------------------------------------------------- the body
class ThreadBody:
    """The thread's links in a pybullet client (see module docstring)."""

    def __init__(self, client: int, thread: ThreadSpec, tissue: TissueSpec):
        self._c = c = client
        self.spec = thread
        self.radius = thread.diameter / 2
        pts = thread_rest_points(thread, tissue)
        self.n = len(pts) - 1
        self.link_length = seg = thread.length / self.n
        col = pb.createCollisionShape(pb.GEOM_CAPSULE, radius=self.radius, height=seg, physicsClientId=c)
        m = thread.mass_per_length * seg
        self.uids: list[int] = []
        for T in link_poses_from_points(pts):
            uid = pb.createMultiBody(m, col, -1, basePosition=T[:3, 3].tolist(),
                                     baseOrientation=Rotation.from_matrix(T[:3, :3]).as_quat().tolist(),
                                     useMaximalCoordinates=True, physicsClientId=c)
            # isotropic inertia m·l²/12: a capsule's own axial inertia (m·r²/2, 10⁻⁴ of it) lets the
            # links spin up in the solver; mass and inertia together (inertia alone gives NaN)
            pb.changeDynamics(uid, -1, mass=m, localInertiaDiagonal=[m * seg * seg / 12] * 3,
                              lateralFriction=thread.friction, rollingFriction=thread.rolling_friction,
                              spinningFriction=thread.rolling_friction, linearDamping=thread.damping,
                              angularDamping=thread.damping, activationState=pb.ACTIVATION_STATE_ENABLE_SLEEPING,
                              sleepThreshold=1e-6, physicsClientId=c)
            self.uids.append(uid)
        self.joints = []
        for a, b in zip(self.uids[:-1], self.uids[1:]):
            self.joints.append(pb.createConstraint(a, -1, b, -1, pb.JOINT_POINT2POINT, [0, 0, 0], [0, 0, seg / 2],
                                                   [0, 0, -seg / 2], physicsClientId=c))
            pb.setCollisionFilterPair(a, b, -1, -1, 0, physicsClientId=c)
        self.anchor: int | None = None
        self.stitch: int | None = None
        if thread.anchored:                   # to a static point (pybullet joins rigid bodies, not the world)
            self.stitch = stitch = pb.createMultiBody(0, -1, -1, basePosition=pts[-1].tolist(),
                                                      useMaximalCoordinates=True, physicsClientId=c)
            self.anchor = pb.createConstraint(self.uids[-1], -1, stitch, -1, pb.JOINT_POINT2POINT, [0, 0, 0],
                                              [0, 0, seg / 2], [0, 0, 0], physicsClientId=c)
            pb.changeConstraint(self.anchor, maxForce=thread.anchor_force, physicsClientId=c)
        self.anchor_point = pts[-1].copy()
        self.asleep = False
        self._rest_time = 0.0

    def ignore_collisions_with(self, body: int) -> None:
        """The thread and every link of ``body`` (a tool) pass through each other."""
        c = self._c
        links = [-1] + list(range(pb.getNumJoints(body, physicsClientId=c)))
        for uid in self.uids:
            for j in links:
                pb.setCollisionFilterPair(uid, body, -1, j, 0, physicsClientId=c)

    # ----------------------------------------------------------------------- state
    def link_poses(self) -> list[np.ndarray]:
        """World pose of each link (origin at its middle, z along it)."""
        out = []
        for uid in self.uids:
            p, q = pb.getBasePositionAndOrientation(uid, physicsClientId=self._c)
            out.append(make_T(Rotation.from_quat(q).as_matrix(), p))
        return out

    def points(self, poses: list[np.ndarray] | None = None) -> np.ndarray:
        """(n + 1)×3 centreline through the joints (world, m), cut tip first: each joint is the
        mean of the two link ends it joins (they coincide up to the constraint's error)."""
        poses = self.link_poses() if poses is None else poses
        return points_from_link_poses(poses, self.link_length)

    def slide(self, dx: float, dy: float, tissue: TissueSpec) -> None:
        """Move the thread (every link and its stitch) by (dx, dy) along the table, each point
        following the tissue surface's height (a disturbance of the scene; m)."""
        c = self._c

        def moved(p) -> list[float]:
            z_old = float(tissue_height(tissue, p[0], p[1])[0])
            z_new = float(tissue_height(tissue, p[0] + dx, p[1] + dy)[0])
            return [p[0] + dx, p[1] + dy, p[2] + z_new - z_old]

        for uid in self.uids:
            p, q = pb.getBasePositionAndOrientation(uid, physicsClientId=c)
            pb.resetBasePositionAndOrientation(uid, moved(p), q, physicsClientId=c)
        if self.stitch is not None:
            p, q = pb.getBasePositionAndOrientation(self.stitch, physicsClientId=c)
            pb.resetBasePositionAndOrientation(self.stitch, moved(p), q, physicsClientId=c)
        self.anchor_point = np.asarray(moved(self.anchor_point), float)

    def max_speed(self) -> float:
        """Largest linear speed of any link (m/s)."""
        return max(float(np.linalg.norm(pb.getBaseVelocity(u, physicsClientId=self._c)[0])) for u in self.uids)

    def sleeping(self) -> bool:
        """Whether the thread is asleep (see :meth:`update_sleep`)."""
        return self.asleep

    def wake(self) -> None:
        for u in self.uids:
            pb.changeDynamics(u, -1, activationState=pb.ACTIVATION_STATE_WAKE_UP, physicsClientId=self._c)
        self.asleep = False
        self._rest_time = 0.0

    def sleep(self) -> None:
        """Deactivate every link: Bullet skips them in the solver and in the narrow phase."""
        for u in self.uids:
            pb.resetBaseVelocity(u, [0, 0, 0], [0, 0, 0], physicsClientId=self._c)
            pb.changeDynamics(u, -1, activationState=pb.ACTIVATION_STATE_SLEEP, physicsClientId=self._c)
        self.asleep = True

    def update_sleep(self, dt: float, held: bool) -> None:
        """Sleeping by the thread's own rule (Bullet's needs the angular velocity below the same
        threshold as the linear one, which a chain of 0.3 mm links jittering at ≈ 1 rad/s never
        meets): every link slower than ``REST_SPEED`` for ``REST_TIME`` while nothing holds the
        thread → asleep until a grasp wakes it. ``dt``: time since the last call (s)."""
        if held:
            if self.asleep:
                self.wake()
            self._rest_time = 0.0
            return
        if self.asleep:
            return
        if self.max_speed() < REST_SPEED:
            self._rest_time += dt
            if self._rest_time >= REST_TIME:
                self.sleep()
        else:
            self._rest_time = 0.0


def points_from_link_poses(poses, link_length: float) -> np.ndarray:
    """Joint points (n + 1)×3 from link poses (see :meth:`ThreadBody.points`)."""
    P = np.array([np.asarray(T)[:3, 3] for T in poses])
    Z = np.array([np.asarray(T)[:3, 2] for T in poses])
    starts, ends = P - Z * link_length / 2, P + Z * link_length / 2
    mid = 0.5 * (ends[:-1] + starts[1:])
    return np.concatenate([starts[:1], mid, ends[-1:]])


__all__ = ["ThreadBody", "TissueMesh", "tissue_height", "tissue_normal", "tissue_mesh", "tissue_bounds",
           "tissue_texture_image", "thread_rest_points", "link_poses_from_points", "points_from_link_poses",
           "path_crossings", "CROSSING_HALF_WIDTH", "REST_SPEED", "REST_TIME"]
