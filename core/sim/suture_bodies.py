"""The suturing rig's bodies as pure data (paper 001): phantom geometry, grasper CAD, visuals.

* :class:`PhantomGeometry` — the tissue phantom of Fig. 3 in its own frame T (as
  :func:`core.sim.needle_images.render_phantom`): X toward the entry side, Y out of the tissue,
  Z along the wound; two flat flanks meet at the wound's crest with interior angle γ (each falls
  away by β = (π − γ)/2); the wound is a dark strip of width w_w across the crest, flat in the
  middle; five red edge dots across the edge nearest the camera (two per flank, one split over
  the crest) and two I_d/O_d pairs across the wound, ``stitch_spacing`` apart, with
  b = (l_io − w_w) / (2 cos β) from each wound edge so that |I_d O_d| = l_io (the planner's
  :class:`~core.planning.needle_path.TissueGeometry`).
* The marker grasper (§II-D, Fig. 5) on a Raven needle driver: :data:`GRASPER` is
  :class:`core.perception.needle_pose.GrasperGeometry` (Gr, markers, slot), fixed to the
  end-effector frame E by :func:`T_E_Gr`: the fingers reach along x_E and close along y_E; the
  needle crosses the jaws along z_E in the slot ``grasp_x`` along the fingers, its plane normal to
  the fingers (a needle driver's grasp), its centre off to one side (+y_E on the left arm, −y_E on
  the right); the marker face (Gr's z) is the grasper's front, facing along x_E. The grasper body
  is split by the jaws' mid-plane y_E = 0 (x_Gr = slot_x) into two halves, one per finger: green 0
  and blue 0 ride on one finger (pybullet finger link 7 on both arms), green 1 and blue 1 on the
  other — so the markers give the grasper frame Gr when the jaws are closed.
* :func:`suture_visuals` — every visual (tray, phantom parts, needle, both arms' shaft, wrist,
  fingers, grasper halves and markers), keys "body/part" moved to ``WorldState.link_poses``.

Units: m, rad; colours as :mod:`core.sim.needle_images` (what the perception's HSV ranges expect).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry.se3 import make_T, transform_points
from core.perception.needle_pose import GrasperGeometry
from core.sim.bodies import BodyVisual, _frozen
from core.sim.needle_images import (
    BLUE_RGB,
    BODY_RGB,
    GREEN_RGB,
    NEEDLE_RGB,
    RED_RGB,
    TISSUE_RGB,
    WOUND_RGB,
    YELLOW_RGB,
    _wound_half_width,
    needle_arc_NC,
)
from core.sim.scenes import SutureSpec

GRASPER = GrasperGeometry()
#: m along the fingers (x_E) from the grasp axis to the needle slot
GRASP_X = 0.008
#: m, radius of the yellow needle-tip marker (as the test renderer's disc)
TIP_RADIUS = 0.0007
#: m, radius of the red dots
DOT_RADIUS = 0.0008
#: m, surface distances of the two edge dots on each flank from the crest (12 mm apart: each flank's
#: edge line, through its two dots, is what the tracker's γ rests on)
EDGE_DOTS = (0.005, 0.017)
#: m, thickness of the phantom's flank slabs below their surface
SLAB_THICKNESS = 0.010
#: m, marks (wound, dots, markers) sit this far above their surface so that they are drawn on top
MARK_LIFT = 0.00008
TRAY_RGB = (70, 78, 95)
SHAFT_RADIUS = 0.0042      # Raven large needle driver: 8.4 mm shaft
METAL = (0.62, 0.63, 0.66, 1.0)


def _rgba(rgb) -> tuple[float, float, float, float]:
    return tuple(c / 255.0 for c in rgb) + (1.0,)


def T_E_Gr(side: str = "left", geometry: GrasperGeometry = GRASPER, grasp_x: float = GRASP_X) -> np.ndarray:
    """The grasper frame Gr in arm ``side``'s end-effector frame E (closed jaws). The needle plane
    (∥ the marker face, z_Gr = x_E) is normal to the fingers and the needle crosses the jaws along
    ±z_E, as in a needle driver; the slot point (slot_x, 0, −d_z) of Gr lands at (grasp_x, 0, 0) on
    the fingers' axis, which splits the grasper body into two equal halves. The two arms carry
    different graspers (as the paper's, with and without endstop): the left arm's holds the needle's
    centre on its +y_E side (x_Gr = −y_E, y_Gr = −z_E), the right arm's on its −y_E side
    (x_Gr = y_E, y_Gr = z_E) — mounted so, both tool rolls stay inside ±180° while the left arm
    drives the needle through the stitch and the right arm extracts it, jaws toward the camera."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    m = 1.0 if side == "right" else -1.0
    R = np.array([[0.0, 0.0, 1.0], [m, 0.0, 0.0], [0.0, m, 0.0]])
    t = np.array([grasp_x, 0.0, 0.0]) - R @ np.array([geometry.slot_x, 0.0, -geometry.d_z])
    return make_T(R, t)


#: the side (sign of y_E) of each arm's grasper half that carries green 0 and blue 0 (x_Gr < slot_x)
MARKER_HALF_Y = {"left": 1.0, "right": -1.0}


def T_Gr_NC_slot(psi_g: float, flip: bool = False, geometry: GrasperGeometry = GRASPER) -> np.ndarray:
    """The needle centre frame NC in Gr when the needle's point at arc angle ``psi_g`` (rad, tip at
    0, body toward −ψ) lies in the slot; ``flip``: the needle turned over (NC z = −Gr z)."""
    if flip:
        R = np.array([[np.cos(psi_g), np.sin(psi_g), 0.0], [np.sin(psi_g), -np.cos(psi_g), 0.0], [0.0, 0.0, -1.0]])
    else:
        R = np.array([[np.cos(-psi_g), -np.sin(-psi_g), 0.0], [np.sin(-psi_g), np.cos(-psi_g), 0.0], [0.0, 0.0, 1.0]])
    return make_T(R, [geometry.d_x, 0.0, -geometry.d_z])


@dataclass(frozen=True, kw_only=True)
class PhantomGeometry:
    """The phantom in its frame T (see module docstring); all points 3-vectors or k×3 (m)."""

    gamma: float
    beta: float
    u_in: np.ndarray
    u_out: np.ndarray
    s_edge: float             # surface distance crest → wound edge in the stitches' middle
    b: float                  # surface distance wound edge → I_d (and → O_d)
    s_max: float              # flank extent from the crest
    z_lo: float
    z_hi: float
    wound_half_length: float
    z_edge: float             # where the edge dots lie along the wound axis
    z_stitch: np.ndarray      # (2,)
    I_d: np.ndarray           # 2×3
    O_d: np.ndarray
    E_i: np.ndarray
    E_o: np.ndarray
    edge_dots: np.ndarray     # 5×3, exit side first

    @staticmethod
    def from_spec(s: SutureSpec) -> "PhantomGeometry":
        beta = (np.pi - s.gamma) / 2
        u_in, u_out = np.array([np.cos(beta), -np.sin(beta), 0.0]), np.array([-np.cos(beta), -np.sin(beta), 0.0])
        s_edge = s.w_w / (2 * np.cos(beta))
        b = (s.l_io - s.w_w) / (2 * np.cos(beta))
        half = s.wound_length / 2
        z_edge = -(half + 0.006)
        zs = np.array([-s.stitch_spacing / 2, s.stitch_spacing / 2])
        s_max = max(0.024, s_edge + b + 0.008)

        def on(u, d, z):
            return np.outer(np.atleast_1d(d), u) + np.outer(np.atleast_1d(z), [0.0, 0.0, 1.0])

        s_w = _wound_half_width(zs, s_edge, half)
        a, b2 = EDGE_DOTS
        edge = np.vstack([on(u_out, b2, z_edge), on(u_out, a, z_edge), on(u_in, 0.0, z_edge),
                          on(u_in, a, z_edge), on(u_in, b2, z_edge)])
        return PhantomGeometry(gamma=float(s.gamma), beta=float(beta), u_in=u_in, u_out=u_out, s_edge=float(s_edge),
                               b=float(b), s_max=float(s_max), z_lo=z_edge - 0.003, z_hi=half + 0.009,
                               wound_half_length=half, z_edge=z_edge, z_stitch=zs,
                               I_d=on(u_in, s_edge + b, zs), O_d=on(u_out, s_edge + b, zs),
                               E_i=np.vstack([on(u_in, w, z) for w, z in zip(s_w, zs)]),
                               E_o=np.vstack([on(u_out, w, z) for w, z in zip(s_w, zs)]), edge_dots=edge)

    @property
    def depth(self) -> float:
        """How far the phantom reaches below its crest (m): the slabs' lowest corner."""
        return float(self.s_max * np.sin(self.beta) + SLAB_THICKNESS * np.cos(self.beta))

    def normal(self, side: str) -> np.ndarray:
        """Outward normal of a flank ("in" = entry side, "out")."""
        u = self.u_in if side == "in" else self.u_out
        n = np.cross([0.0, 0.0, 1.0], u) * (1.0 if side == "in" else -1.0)
        return n / np.linalg.norm(n)

    def T_T_slab(self, side: str) -> np.ndarray:
        """Pose of a flank slab's box centre in T (box axes: along the flank, normal, wound axis)."""
        u, n = (self.u_in, self.normal("in")) if side == "in" else (self.u_out, self.normal("out"))
        R = np.column_stack([u, n, [0.0, 0.0, 1.0]])
        if np.linalg.det(R) < 0:
            R[:, 0] = -R[:, 0]
        c = u * self.s_max / 2 - n * SLAB_THICKNESS / 2 + [0.0, 0.0, (self.z_lo + self.z_hi) / 2]
        return make_T(R, c)

    @property
    def slab_half_extents(self) -> tuple[float, float, float]:
        return (self.s_max / 2, SLAB_THICKNESS / 2, (self.z_hi - self.z_lo) / 2)

    def inside(self, P_T: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which points (k×3, frame T) lie inside the phantom grown by ``margin`` (m): below both
        flank surfaces, within its extent. The wound is a cut in the skin, not a gap: its points
        count as tissue."""
        P = np.atleast_2d(P_T)
        below = (P @ self.normal("in") < margin) & (P @ self.normal("out") < margin)
        depth_ok = P[:, 1] > -self.depth - margin
        along = (P[:, 2] >= self.z_lo - margin) & (P[:, 2] <= self.z_hi + margin)
        across = np.abs(P[:, 0]) <= self.s_max * np.cos(self.beta) + margin
        return below & depth_ok & along & across

    def T_T_S(self) -> np.ndarray:
        """The two stitch frames S in T (2×4×4): origin mid I_d O_d, x toward I_d, y out, z along."""
        out = []
        for I_d, O_d in zip(self.I_d, self.O_d):
            x = (I_d - O_d) / np.linalg.norm(I_d - O_d)
            y = np.array([0.0, 1.0, 0.0])
            out.append(make_T(np.column_stack([x, y, np.cross(x, y)]), (I_d + O_d) / 2))
        return np.stack(out)


def phantom_pose(s: SutureSpec, xy: tuple[float, float], yaw: float) -> np.ndarray:
    """T_world_T: the crest's middle at ``xy`` and the phantom's depth above the tray (z = 0),
    X_T = (cos yaw, sin yaw, 0), Y_T = world up."""
    g = PhantomGeometry.from_spec(s)
    x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    y = np.array([0.0, 0.0, 1.0])
    return make_T(np.column_stack([x, y, np.cross(x, y)]), [xy[0], xy[1], g.depth + 0.001])


# -------------------------------------------------------------------------------- meshes
def _mesh(name: str, link: str, label: str, rgb, V: np.ndarray, F: np.ndarray, normal: np.ndarray | None = None,
          T: np.ndarray | None = None, normals: np.ndarray | None = None) -> BodyVisual:
    N = normals if normals is not None else np.tile(normal, (len(V), 1))
    return BodyVisual(name=name, link=link, kind="mesh", label=label, rgba=_rgba(rgb), vertices=np.asarray(V, float),
                      faces=np.asarray(F, dtype=np.int64), uvs=np.zeros((len(V), 2)), normals=np.asarray(N, float),
                      T_link_shape=_frozen(np.eye(4) if T is None else T))


def _fan(P: np.ndarray) -> np.ndarray:
    """Faces of a convex polygon (k vertices) as a fan from vertex 0."""
    return np.array([(0, i, i + 1) for i in range(1, len(P) - 1)])


def _facing(V: np.ndarray, F: np.ndarray, n: np.ndarray) -> np.ndarray:
    """F with every face wound counter-clockwise seen from the side ``n`` points to."""
    F = np.array(F)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flip = fn @ n < 0
    F[flip] = F[flip][:, ::-1]
    return F


def sphere_mesh(radius: float, n: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A UV sphere (vertices, faces, normals) centred at the origin."""
    th, ph = np.linspace(0, np.pi, n + 1), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    N = np.array([[np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)] for t in th for p in ph])
    m = len(ph)
    F = []
    for i in range(n):
        for j in range(m):
            a, b, c, d = i * m + j, i * m + (j + 1) % m, (i + 1) * m + (j + 1) % m, (i + 1) * m + j
            F += [(a, d, c), (a, c, b)]
    V = radius * N
    F = np.array(F)
    keep = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1) > 1e-15
    F = F[keep]
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flip = (fn * V[F].mean(axis=1)).sum(axis=1) < 0
    F[flip] = F[flip][:, ::-1]
    return V, F, N


def arc_tube_mesh(points: np.ndarray, radius: float, sides: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tube of ``radius`` along a planar polyline in z = 0 (the needle wire), closed at both ends."""
    P = np.asarray(points, float)
    t = np.gradient(P, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    z = np.array([0.0, 0.0, 1.0])
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    V, N = [], []
    for p, ti in zip(P, t):
        nrm = np.cross(z, ti)
        for ang in a:
            d = np.cos(ang) * nrm + np.sin(ang) * z
            V.append(p + radius * d)
            N.append(d)
    k = len(P)
    F = []
    for i in range(k - 1):
        for j in range(sides):
            a0, a1, b0, b1 = i * sides + j, i * sides + (j + 1) % sides, (i + 1) * sides + j, (i + 1) * sides + (j + 1) % sides
            F += [(a0, b0, b1), (a0, b1, a1)]
    V += [P[0], P[-1]]
    N += [-t[0], t[-1]]
    c0, c1 = len(V) - 2, len(V) - 1
    for j in range(sides):
        F += [(c0, (j + 1) % sides, j), (c1, (k - 1) * sides + j, (k - 1) * sides + (j + 1) % sides)]
    V, F, N = np.array(V), np.array(F), np.array(N)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flip = (fn * N[F].mean(axis=1)).sum(axis=1) < 0
    F[flip] = F[flip][:, ::-1]
    return V, F, N


def phantom_visuals(g: PhantomGeometry) -> list[BodyVisual]:
    """Flank slabs (tissue), the wound on each flank, the nine red dots (the crest dot as two
    halves), keys "phantom/…", all in the phantom frame T (the tissue body's link)."""
    out = []
    hx, hy, hz = g.slab_half_extents
    for side in ("in", "out"):
        out.append(BodyVisual(name="phantom", link=f"slab_{side}", kind="box", label="tissue", rgba=_rgba(TISSUE_RGB),
                              half_extents=(hx, hy, hz), T_link_shape=_frozen(g.T_T_slab(side))))
    zz = np.linspace(-g.wound_half_length, g.wound_half_length, 61)
    s_w = _wound_half_width(zz, g.s_edge, g.wound_half_length)
    circle = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 24, endpoint=False)),
                              np.sin(np.linspace(0, 2 * np.pi, 24, endpoint=False))])
    for side, u in (("in", g.u_in), ("out", g.u_out)):
        n = g.normal(side)
        lift = MARK_LIFT * n
        V = np.vstack([np.outer(s_w, u) + np.outer(zz, [0, 0, 1]), np.outer(zz, [0, 0, 1]) - 0.0002 * u]) + lift
        F = [(i, i + 1, 61 + i + 1) for i in range(60)] + [(i, 61 + i + 1, 61 + i) for i in range(60)]
        out.append(_mesh("phantom", f"wound_{side}", "tissue", WOUND_RGB, V, _facing(V, F, n), n))
    a, b2 = EDGE_DOTS
    dots = [("out", b2, g.z_edge), ("out", a, g.z_edge), ("in", a, g.z_edge), ("in", b2, g.z_edge)]
    dots += [(side, g.s_edge + g.b, z) for z in g.z_stitch for side in ("in", "out")]
    for k, (side, d, z) in enumerate(dots):
        u, n = (g.u_in, g.normal("in")) if side == "in" else (g.u_out, g.normal("out"))
        V = np.outer(d + DOT_RADIUS * circle[:, 0], u) + np.outer(z + DOT_RADIUS * circle[:, 1], [0, 0, 1]) + 2 * MARK_LIFT * n
        out.append(_mesh("phantom", f"dot{k}", "tissue", RED_RGB, V, _facing(V, _fan(V), n), n))
    half = circle[circle[:, 0] >= -1e-9]
    half = half[np.argsort(np.arctan2(half[:, 1], half[:, 0]))]
    for side in ("in", "out"):
        u, n = (g.u_in, g.normal("in")) if side == "in" else (g.u_out, g.normal("out"))
        V = np.vstack([np.outer(DOT_RADIUS * half[:, 0], u) + np.outer(g.z_edge + DOT_RADIUS * half[:, 1], [0, 0, 1]),
                       [[0.0, 0.0, g.z_edge]]]) + 2 * MARK_LIFT * n
        out.append(_mesh("phantom", f"crest_{side}", "tissue", RED_RGB, V, _facing(V, _fan(V[::-1]), n), n))
    return out


def needle_points_NC(s: SutureSpec, n: int = 120) -> np.ndarray:
    """The needle's centreline in its centre frame NC (tip on +x_NC, body toward −ψ), m."""
    r = s.needle_arc_length / (2 * np.pi * s.needle_shape)
    return needle_arc_NC(r, s.needle_shape, n)


def needle_radius(s: SutureSpec) -> float:
    return float(s.needle_arc_length / (2 * np.pi * s.needle_shape))


def needle_visuals(s: SutureSpec) -> list[BodyVisual]:
    """The needle wire (a tube along the arc) and its yellow tip marker, keys "needle/…" in NC."""
    V, F, N = arc_tube_mesh(needle_points_NC(s, 96), s.needle_wire / 2)
    Vs, Fs, Ns = sphere_mesh(TIP_RADIUS)
    tip = make_T(p=[needle_radius(s), 0.0, 0.0])
    return [_mesh("needle", "wire", "needle", NEEDLE_RGB, V, F, normals=N),
            _mesh("needle", "tip", "needle", YELLOW_RGB, Vs, Fs, normals=Ns, T=tip)]


def arm_visuals(name: str, side: str) -> list[BodyVisual]:
    """A Raven arm's large needle driver with the marker grasper: shaft (on DH frame 4, ending at
    the wrist), wrist clevis (frame 5, along x₅ to the grasp axis), two finger stubs, the two
    grasper halves and the four markers (on the fingers, in E coordinates at closed jaws)."""
    T_EG = T_E_Gr(side)
    g = GRASPER
    rot_y90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    out = [BodyVisual(name=name, link="shaft", kind="cylinder", label="tool", rgba=METAL, radius=SHAFT_RADIUS,
                      length=0.30, T_link_shape=_frozen(make_T(p=(0, 0, -0.155)))),
           BodyVisual(name=name, link="wrist", kind="cylinder", label="tool", rgba=_rgba(BODY_RGB), radius=0.0025,
                      length=0.013, T_link_shape=_frozen(make_T(rot_y90, (0.0065, 0, 0))))]
    # the grasper halves, split at the jaws' mid-plane (Gr x = slot_x); body corners in Gr
    lo, hi = g.body_min.copy(), g.body_max.copy()
    halves = {"m": (lo, np.array([g.slot_x, hi[1], hi[2]])), "o": (np.array([g.slot_x, lo[1], lo[2]]), hi)}
    back = float((T_EG @ np.r_[0.0, 0.0, lo[2], 1.0])[0])          # the body's back face along x_E
    for which, (a, b) in halves.items():
        c = (a + b) / 2
        out.append(BodyVisual(name=name, link=f"grasper_{which}", kind="box", label="tool", rgba=_rgba(BODY_RGB),
                              half_extents=tuple((b - a) / 2), T_link_shape=_frozen(T_EG @ make_T(p=c))))
        y = 0.0012 * MARKER_HALF_Y[side] * (1.0 if which == "m" else -1.0)
        out.append(BodyVisual(name=name, link=f"finger_{which}", kind="box", label="tool", rgba=METAL,
                              half_extents=(back / 2, 0.0011, 0.0018),
                              T_link_shape=_frozen(make_T(p=(back / 2, y, 0.0)))))
    side = g.marker_side
    for k, (c, rgb) in enumerate(zip(np.vstack([g.green, g.blue]), (GREEN_RGB, GREEN_RGB, BLUE_RGB, BLUE_RGB))):
        T = T_EG @ make_T(p=c + [0.0, 0.0, MARK_LIFT])
        out.append(BodyVisual(name=name, link=f"marker{k}", kind="box", label="tool", rgba=_rgba(rgb),
                              half_extents=(side / 2, side / 2, MARK_LIFT / 2), T_link_shape=_frozen(T)))
    return out


#: which visual parts ride on which arm link: "shaft" on DH frame 4 (pybullet link 3), "wrist" on
#: frame 5 (link 4); the half with green 0 and blue 0 ("m", on the MARKER_HALF_Y side) on the
#: finger that opens toward that side, the other half on the other finger
ARM_PARTS_MARKER_SIDE = ("grasper_m", "finger_m", "marker0", "marker2")      # green 0, blue 0
ARM_PARTS_OTHER_SIDE = ("grasper_o", "finger_o", "marker1", "marker3")       # green 1, blue 1


def tray_visual() -> BodyVisual:
    return BodyVisual(name="tray", link="box", kind="box", label="background", rgba=_rgba(TRAY_RGB),
                      half_extents=(0.25, 0.25, 0.005), T_link_shape=_frozen(make_T(p=(0, 0, -0.005))))


def suture_visuals(s: SutureSpec, robots=("raven_left", "raven_right")) -> list[BodyVisual]:
    """Every visual of a suturing rig (tray, phantom, needle, both arms)."""
    out = [tray_visual()] + phantom_visuals(PhantomGeometry.from_spec(s)) + needle_visuals(s)
    for r in robots:
        out += arm_visuals(r, "left" if r == "raven_left" else "right")
    return out


def slot_point_E(side: str = "left", geometry: GrasperGeometry = GRASPER) -> np.ndarray:
    """The slot's point (where the needle is held) in E."""
    return transform_points(T_E_Gr(side, geometry), np.array([[geometry.slot_x, 0.0, -geometry.d_z]]))[0]
