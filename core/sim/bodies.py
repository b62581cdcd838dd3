"""What the simulator is made of, as pure data: body visuals, world snapshots, flap geometry.

* :class:`BodyVisual` — one rigid shape attached to one link (``key`` = "body/link"), with its
  offset in the link frame, colour, label and, for meshes, vertices/faces/uvs/normals and a
  texture. A viewer draws each once and afterwards only moves it to ``WorldState.link_poses[key]``.
* :class:`WorldState` — a frozen snapshot (time, every link's 4×4 world pose, joint positions,
  jaw angle) that can be handed to another thread; :class:`~core.sim.render.StereoRenderer`
  renders it in its own pybullet client.

The flap model (also used by :mod:`core.sim.world`): the flap is cut, root → free edge, into
``segments`` strips of its outline (see :mod:`core.sim.scenes`); each strip is a solid whose
top surface rounds off within ``rounding`` of the free edge and sides (a quarter-circle
profile from ``edge_thickness`` to ``thickness``); the strips are hinged to each other about
the flap's lateral axis at mid-thickness. Each strip's collision shape is the convex hull of
its mesh, its mass is density × volume.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np

from core.robots.dh import rot_z
from core.robots.ecm import SCOPE_RADIUS, ECMKinematics, T_tip_cam_left
from core.robots.psm import JAW_LENGTH, PITCH_TO_YAW, SHAFT_RADIUS, PSMKinematics
from core.sim.scenes import CHECKER_SQUARES, FlapSpec, SceneSpec
from core.sim.textures import background_texture, checkerboard_overlay, tissue_texture

#: segmentation ids of the labels (0 = nothing)
LABEL_IDS: Mapping[str, int] = MappingProxyType({"none": 0, "background": 1, "flap": 2, "tool": 3, "ecm": 4,
                                                "thread": 5, "needle": 6, "tissue": 7})


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, kw_only=True)
class BodyVisual:
    """A shape on a link. ``kind`` ∈ {"box", "cylinder", "mesh"}; sizes in metres."""

    name: str                          # body: "background", "flap", "tissue", "thread", "psm", "ecm"
    link: str                          # link within the body: "plane", "seg3", "surface", "link7", "jaw1", …
    kind: str
    label: str                         # segmentation label: "background", "flap", "thread", "tool", "ecm"
    rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    T_link_shape: np.ndarray = field(default_factory=lambda: _frozen(np.eye(4)))
    half_extents: tuple[float, float, float] | None = None   # box
    radius: float | None = None                               # cylinder (axis = shape z)
    length: float | None = None                               # cylinder
    vertices: np.ndarray | None = None                        # mesh: V×3 (shape frame)
    faces: np.ndarray | None = None                           # mesh: F×3 int
    uvs: np.ndarray | None = None                             # mesh: V×2
    normals: np.ndarray | None = None                         # mesh: V×3
    texture: np.ndarray | None = None                         # H×W×3 uint8 RGB, or None

    @property
    def key(self) -> str:
        return f"{self.name}/{self.link}"


@dataclass(frozen=True, kw_only=True)
class WorldState:
    """A pure-data snapshot of the world (safe to hand to another thread)."""

    t: float
    link_poses: Mapping[str, np.ndarray]     # "body/link" → 4×4 world pose
    joints: Mapping[str, np.ndarray]         # robot name ("psm1", "ecm", …) → measured joint positions
    jaws: Mapping[str, float]                # robot name → measured jaw opening (rad), robots with a jaw
    T_world_cam: np.ndarray                  # true left-camera pose

    @staticmethod
    def make(*, t: float, link_poses: Mapping[str, np.ndarray], joints: Mapping[str, np.ndarray],
             jaws: Mapping[str, float], T_world_cam) -> "WorldState":
        poses = MappingProxyType({k: _frozen(v) for k, v in link_poses.items()})
        return WorldState(t=float(t), link_poses=poses,
                          joints=MappingProxyType({k: _frozen(v) for k, v in joints.items()}),
                          jaws=MappingProxyType({k: float(v) for k, v in jaws.items()}),
                          T_world_cam=_frozen(T_world_cam))

    def replace_poses(self, link_poses: Mapping[str, np.ndarray]) -> "WorldState":
        """The same state with other link poses (e.g. a body hidden for a reference render)."""
        return WorldState.make(t=self.t, link_poses=link_poses, joints=self.joints, jaws=self.jaws,
                               T_world_cam=self.T_world_cam)


# ------------------------------------------------------------------------------ flap geometry
@dataclass(frozen=True, kw_only=True)
class FlapSegment:
    """One hinged strip of the flap. Mesh vertices are in the segment's link frame."""

    index: int
    s0: float
    s1: float
    T_flap_link: np.ndarray        # link frame (hinge line at s0, mid-thickness) in the flap frame
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    normals: np.ndarray
    volume: float
    com: np.ndarray                # centre of mass in the link frame
    n_rows: int                    # the top (and bottom) grid is n_rows × n_cols vertices
    n_cols: int


def T_world_flap(f: FlapSpec) -> np.ndarray:
    c, s = np.cos(f.yaw), np.sin(f.yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:2, 3] = f.root_xy
    return T


def _half_width(f: FlapSpec, s):
    return 0.5 * f.width * (1.0 - f.taper * np.asarray(s) / f.length)


def _v_range(f: FlapSpec, s: float) -> tuple[float, float] | None:
    """Lateral extent [v_min, v_max] of the outline at distance s from the root."""
    w = float(_half_width(f, s))
    we = float(_half_width(f, f.length))
    # S(v) ≥ s  ⇔  −(bulge/we²)·v² + skew·v + (L − s) ≥ 0
    A, B, C = -f.bulge / we**2, f.skew, f.length - s
    if abs(A) < 1e-12:
        if abs(B) < 1e-12:
            lo, hi = (-np.inf, np.inf) if C >= 0 else (None, None)
        else:
            r = -C / B
            lo, hi = (r, np.inf) if B > 0 else (-np.inf, r)
    else:
        disc = B * B - 4 * A * C
        if disc < 0:
            return None
        r1, r2 = (-B + np.sqrt(disc)) / (2 * A), (-B - np.sqrt(disc)) / (2 * A)
        lo, hi = min(r1, r2), max(r1, r2)
    if lo is None:
        return None
    lo, hi = max(lo, -w), min(hi, w)
    return (lo, hi) if hi > lo else None


def flap_extent(f: FlapSpec) -> float:
    """Largest s of the outline (the tip of the free edge)."""
    lo, hi = 0.0, f.length + f.bulge + abs(f.skew) * f.width + 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _v_range(f, mid) is not None else (lo, mid)
    return lo


def _boundary(f: FlapSpec, s_max: float, n: int = 240) -> np.ndarray:
    """The outline except the root edge as one ordered polyline in flap (s, v): up one side,
    over the free edge, down the other (sampled densely near the tip, where the edge is flat)."""
    t = np.linspace(0.0, 1.0, n)
    s = s_max * (1.0 - (1.0 - t) ** 3)
    lo, hi = [], []
    for si in s:
        r = _v_range(f, si)
        if r is not None:
            lo.append((si, r[0]))
            hi.append((si, r[1]))
    return np.array(lo + hi[::-1])


def _thickness(f: FlapSpec, s: np.ndarray, v: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    """Thickness (m): quarter-circle rounding from ``edge_thickness`` at the outline to
    ``thickness`` at ``rounding`` inside it."""
    P = np.stack([s.ravel(), v.ravel()], axis=1)
    a_, b_ = boundary[:-1], boundary[1:]
    ab = b_ - a_
    t = np.clip(((P[:, None, :] - a_[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0, 1)
    q = a_[None] + t[..., None] * ab[None]
    d = np.linalg.norm(P[:, None, :] - q, axis=-1).min(axis=1)
    x = np.clip(d / f.rounding, 0.0, 1.0)
    h = f.edge_thickness + (f.thickness - f.edge_thickness) * np.sqrt(1.0 - (1.0 - x) ** 2)
    return h.reshape(s.shape)


def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    n = np.zeros_like(V)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    for k in range(3):
        np.add.at(n, F[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def flap_segments(f: FlapSpec, nv: int = 25, ds: float = 0.002) -> list[FlapSegment]:
    """Cut the flap outline into ``f.segments`` hinged solids (see module docstring)."""
    s_max = flap_extent(f) * (1 - 1e-6)
    boundary = _boundary(f, s_max)
    tex_m = max(s_max, f.width) * 1.02
    cuts = np.linspace(0.0, s_max, int(f.segments) + 1)
    out = []
    for i in range(int(f.segments)):
        s0, s1 = cuts[i], cuts[i + 1]
        ns = max(3, int(np.ceil((s1 - s0) / ds)) + 1)
        S = np.linspace(s0, s1, ns)
        rows = [(si, _v_range(f, si)) for si in S]
        rows = [(si, r) for si, r in rows if r is not None]
        S = np.array([r[0] for r in rows])
        Vg = np.array([np.linspace(r[1][0], r[1][1], nv) for r in rows])
        Sg = np.repeat(S[:, None], nv, axis=1)
        H = _thickness(f, Sg, Vg, boundary)
        hinge_z = 0.5 * f.thickness
        top = np.stack([Sg - s0, Vg, H - hinge_z], axis=-1).reshape(-1, 3)
        bot = np.stack([Sg - s0, Vg, np.full_like(H, -hinge_z)], axis=-1).reshape(-1, 3)
        n_s = len(S)
        idx = np.arange(n_s * nv).reshape(n_s, nv)
        ring = np.array(list(idx[:, 0]) + list(idx[-1, 1:]) + list(idx[::-1, -1][1:]) + list(idx[0, ::-1][1:-1]))
        nr = len(ring)
        # top, bottom and the side wall have their own vertices so each is shaded with its own normals
        V = np.concatenate([top, bot, top[ring], bot[ring]])
        off_b, off_st, off_sb = n_s * nv, 2 * n_s * nv, 2 * n_s * nv + nr
        faces = []
        for a in range(n_s - 1):
            for b in range(nv - 1):
                p, q, r, t = idx[a, b], idx[a + 1, b], idx[a + 1, b + 1], idx[a, b + 1]
                faces += [(p, q, r), (p, r, t)]
                faces += [(p + off_b, r + off_b, q + off_b), (p + off_b, t + off_b, r + off_b)]
        for k in range(nr):
            a_, b_ = k, (k + 1) % nr
            faces += [(off_st + a_, off_sb + a_, off_sb + b_), (off_st + a_, off_sb + b_, off_st + b_)]
        F = np.array(faces, dtype=np.int64)
        c = V.mean(axis=0)
        fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        fc = V[F].mean(axis=1)
        top_or_bottom = np.arange(len(F)) < 4 * (n_s - 1) * (nv - 1)
        flip = np.where(top_or_bottom, False, ((fc - c) * fn).sum(axis=1) < 0)
        F[flip] = F[flip][:, ::-1]
        # volume & centroid by the divergence theorem (tetrahedra from the origin)
        v0, v1, v2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        vol6 = np.einsum("ij,ij->i", v0, np.cross(v1, v2))
        volume = float(vol6.sum() / 6.0)
        com = ((v0 + v1 + v2) * vol6[:, None]).sum(axis=0) / (4.0 * vol6.sum())
        Sv, Vv = V[:, 0] + s0, V[:, 1]
        uvs = np.stack([Sv / tex_m, Vv / tex_m + 0.5], axis=1)
        T = np.eye(4)
        T[:3, 3] = (s0, 0.0, hinge_z)
        out.append(FlapSegment(index=i, s0=float(s0), s1=float(s1), T_flap_link=T, vertices=V, faces=F, uvs=uvs,
                               normals=_vertex_normals(V, F), volume=abs(volume), com=com,
                               n_rows=n_s, n_cols=nv))
    return out


# ------------------------------------------------------------------------------------ visuals
PSM_LINKS = ("shaft", "housing", "clevis", "jaw1", "jaw2")
METAL = (0.62, 0.63, 0.66, 1.0)
DARK = (0.15, 0.15, 0.17, 1.0)


def _T(R=None, p=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


#: visual body name of each PSM (link keys "psm/shaft", "psm2/shaft", …; psm1 keeps its old name)
PSM_BODIES: Mapping[str, str] = MappingProxyType({"psm1": "psm", "psm2": "psm2"})


def psm_visuals(shaft_length: float = 0.35, name: str = "psm") -> list[BodyVisual]:
    """Large Needle Driver: shaft on DH frame 3, housing on 4, clevis on 5, jaws on 6 (∓ jaw/2).
    ``name``: the body's name (:data:`PSM_BODIES`)."""
    d4 = 0.4162
    rot_y90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])   # shape z → link x
    jaw_half = (0.0011, JAW_LENGTH / 2, 0.0018)
    return [
        BodyVisual(name=name, link="shaft", kind="cylinder", label="tool", rgba=METAL, radius=SHAFT_RADIUS,
                   length=shaft_length, T_link_shape=_frozen(_T(p=(0, 0, d4 - 0.008 - shaft_length / 2)))),
        BodyVisual(name=name, link="housing", kind="cylinder", label="tool", rgba=DARK, radius=SHAFT_RADIUS,
                   length=0.008, T_link_shape=_frozen(_T(p=(0, 0, -0.004)))),
        BodyVisual(name=name, link="clevis", kind="cylinder", label="tool", rgba=DARK, radius=0.0022,
                   length=PITCH_TO_YAW + 0.003, T_link_shape=_frozen(_T(rot_y90, (PITCH_TO_YAW / 2, 0, 0)))),
        BodyVisual(name=name, link="jaw1", kind="box", label="tool", rgba=METAL, half_extents=jaw_half,
                   T_link_shape=_frozen(_T(p=(jaw_half[0], jaw_half[1], 0)))),
        BodyVisual(name=name, link="jaw2", kind="box", label="tool", rgba=METAL, half_extents=jaw_half,
                   T_link_shape=_frozen(_T(p=(-jaw_half[0], jaw_half[1], 0)))),
    ]


def psm_link_poses(T_world_base: np.ndarray, q: np.ndarray, jaw: float, name: str = "psm") -> dict[str, np.ndarray]:
    """World poses of the PSM's visual links for joints q (6,) and jaw angle (rad); ``name``: the
    body's name (:data:`PSM_BODIES`)."""
    F = PSMKinematics().chain.frames(q)
    T6 = T_world_base @ F[5]
    return {
        f"{name}/shaft": T_world_base @ F[2],
        f"{name}/housing": T_world_base @ F[3],
        f"{name}/clevis": T_world_base @ F[4],
        f"{name}/jaw1": T6 @ _T(rot_z(-jaw / 2)),
        f"{name}/jaw2": T6 @ _T(rot_z(jaw / 2)),
    }


def ecm_visuals() -> list[BodyVisual]:
    """The endoscope: a dark scope on DH frame 4 that ends at the lenses."""
    return [BodyVisual(name="ecm", link="scope", kind="cylinder", label="ecm", rgba=DARK, radius=SCOPE_RADIUS,
                       length=0.30, T_link_shape=_frozen(_T(p=(0, 0, -0.151))))]


def ecm_link_poses(T_world_base: np.ndarray, q: np.ndarray) -> dict[str, np.ndarray]:
    return {"ecm/scope": T_world_base @ ECMKinematics().fk(q)}


def ecm_placement(spec: SceneSpec) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_ecm_base, q_ecm) that put the left camera exactly at ``spec.T_world_cam()``.

    The ECM's RCM sits ``ecm_rcm_distance`` behind the scope tip on the optical axis; q is
    (0, 0, insertion, 0), and the base is placed so that FK(q)·T_tip_cam_left is the camera.
    """
    kin = ECMKinematics()
    q = np.array([0.0, 0.0, spec.ecm_rcm_distance - (-(kin.chain.d_offset[2] + kin.chain.d_offset[3])), 0.0])
    T_world_tip = spec.T_world_cam() @ np.linalg.inv(T_tip_cam_left(spec.camera.baseline))
    return T_world_tip @ np.linalg.inv(kin.fk(q)), q


def scene_visuals(spec: SceneSpec) -> list[BodyVisual]:
    """The scene's objects: background plane and flap segments (textured meshes), or the
    tissue surface (textured mesh, label "background") and the thread's links (cylinders)."""
    if spec.thread is not None:
        return thread_scene_visuals(spec)
    half = spec.background_size / 2
    bg_tex = background_texture(spec.seed * 2 + 1, spec.background_rgb, vessels=spec.vessels, fat=spec.fat)
    if spec.checkerboard:
        bg_tex = checkerboard_overlay(bg_tex, CHECKER_SQUARES)
    V = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    out = [BodyVisual(name="background", link="plane", kind="mesh", label="background",
                      vertices=V, faces=np.array([[0, 1, 2], [0, 2, 3]]),
                      uvs=np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]),
                      normals=np.tile([0.0, 0.0, 1.0], (4, 1)), texture=bg_tex)]
    if spec.flap is None:
        return out
    flap_tex = tissue_texture(spec.seed * 2 + 2, spec.flap_rgb)
    for seg in flap_segments(spec.flap):
        out.append(BodyVisual(name="flap", link=f"seg{seg.index}", kind="mesh", label="flap", vertices=seg.vertices,
                              faces=seg.faces, uvs=seg.uvs, normals=seg.normals, texture=flap_tex))
    return out


def thread_scene_visuals(spec: SceneSpec) -> list[BodyVisual]:
    """Tissue mesh (its own texture, see :mod:`core.sim.thread_body`) and one cylinder per thread
    link, on the link's frame (middle of the link, z along it), ``diameter/2`` longer than the
    link so that the joints show no gap."""
    from core.sim.thread_body import thread_rest_points, tissue_mesh, tissue_texture_image

    m = tissue_mesh(spec.tissue)
    out = [BodyVisual(name="tissue", link="surface", kind="mesh", label="background", vertices=m.vertices,
                      faces=m.faces, uvs=m.uvs, normals=m.normals, texture=tissue_texture_image(spec.tissue))]
    th = spec.thread
    n = len(thread_rest_points(th, spec.tissue)) - 1
    rgba = tuple(c / 255.0 for c in th.rgb) + (1.0,)
    V, F, N = tube_mesh(th.diameter / 2, th.length / n + th.diameter / 2)
    for k in range(n):
        out.append(BodyVisual(name="thread", link=f"link{k}", kind="mesh", label="thread", rgba=rgba, vertices=V,
                              faces=F, uvs=np.zeros((len(V), 2)), normals=N))
    return out


def tube_mesh(radius: float, length: float, sides: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed cylinder along z, centred at the origin, as a mesh with radial normals (pybullet's
    own visual cylinders are drawn about 1 mm fatter than asked, which a 0.3 mm thread cannot
    afford)."""
    a = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    side = np.concatenate([np.c_[ring, np.full(sides, -length / 2)], np.c_[ring, np.full(sides, length / 2)]])
    V = np.concatenate([side, [[0.0, 0.0, -length / 2], [0.0, 0.0, length / 2]]])
    N = np.concatenate([np.c_[np.cos(a), np.sin(a), np.zeros(sides)]] * 2 + [[[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]])
    F = []
    for i in range(sides):
        j = (i + 1) % sides
        F += [(i, j, sides + j), (i, sides + j, sides + i), (2 * sides, j, i), (2 * sides + 1, sides + i, sides + j)]
    return V, np.array(F, dtype=np.int64), N


def all_visuals(spec: SceneSpec) -> list[BodyVisual]:
    """Every visual of a scene's world: background, flap, PSM, ECM, and the second PSM where the rig
    has one (last, so that the bodies before it keep their ids in a renderer). (A state without a
    PSM's poses — ``rest_state`` of a scene whose tool is not in view — renders without that tool.)"""
    out = scene_visuals(spec) + psm_visuals() + ecm_visuals()
    if spec.psm2 is not None:
        out += psm_visuals(name=PSM_BODIES["psm2"])
    return out


def rest_state(spec: SceneSpec) -> WorldState:
    """The scene as built, before any physics step: flap flat on the background (or the thread
    in its rest shape on the tissue), PSM at home."""
    if spec.thread is not None:
        from core.sim.thread_body import link_poses_from_points, thread_rest_points

        poses: dict[str, np.ndarray] = {"tissue/surface": np.eye(4)}
        for k, T in enumerate(link_poses_from_points(thread_rest_points(spec.thread, spec.tissue))):
            poses[f"thread/link{k}"] = T
    else:
        poses = {"background/plane": np.eye(4)}
        if spec.flap is not None:
            Tf = T_world_flap(spec.flap)
            for seg in flap_segments(spec.flap):
                poses[f"flap/seg{seg.index}"] = Tf @ seg.T_flap_link
    joints, jaws = {}, {}
    for robot, placement in spec.psms.items():
        q = np.asarray(placement.q_home, dtype=float)
        joints[robot], jaws[robot] = q, placement.jaw_home
        if placement.in_view:
            poses.update(psm_link_poses(placement.T_world_base(), q, placement.jaw_home, PSM_BODIES[robot]))
    T_eb, q_ecm = ecm_placement(spec)
    poses.update(ecm_link_poses(T_eb, q_ecm))
    joints["ecm"] = q_ecm
    return WorldState.make(t=0.0, link_poses=poses, joints=joints, jaws=jaws, T_world_cam=spec.T_world_cam())
