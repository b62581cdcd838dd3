"""Test-data renderer for the suturing perception (paper 001 §II-E): stereo images of the
colour-coded needle grasper holding a needle, and of the marked tissue phantom.

Pure numpy/OpenCV, no physics engine: the scene is a handful of planar polygons, a needle arc and
a few discs, projected with the rectified pinhole pair and painted back to front (back faces
culled; the needle under the grasper body, markers on top). Edges are anti-aliased
(``cv2.LINE_AA`` with 1/16-pixel vertex precision), then the image is blurred (Gaussian,
``blur_sigma`` px) and Gaussian pixel noise (``noise_sigma`` grey levels) is added.

The camera is the paper's 644×482 stereo camera (Blackfly BFLY-U3-13S2C, downsampled). Its lens
and baseline are not given; :func:`paper_camera` assumes f = 820 px (a 6 mm lens on the 2×2
binned 3.75 µm pixels) and a 35 mm baseline. Units: m, rad; images H×W×3 uint8 RGB.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from scipy.special import ndtri

from core.geometry.camera import StereoCameraModel, StereoFrame
from core.geometry.se3 import make_T, transform_points
from core.perception.needle_pose import GrasperGeometry

_SHIFT = 4  # 1/16 px vertex precision for cv2 drawing
TISSUE_RGB = (205, 150, 140)
GREEN_RGB = (40, 190, 70)
BLUE_RGB = (40, 90, 215)
YELLOW_RGB = (235, 215, 40)
RED_RGB = (215, 30, 30)
WOUND_RGB = (95, 25, 35)
BODY_RGB = (75, 75, 80)
NEEDLE_RGB = (175, 175, 180)
OCCLUDER_RGB = (120, 120, 125)


def paper_camera() -> StereoCameraModel:
    """The 644×482 stereo camera of the experiments (f and baseline assumed, see module doc)."""
    return StereoCameraModel(width=644, height=482, fx=820.0, fy=820.0, cx=321.5, cy=240.5, baseline=0.035)


@dataclass(frozen=True, kw_only=True)
class RenderConfig:
    noise_sigma: float = 2.5  # grey levels, Gaussian pixel noise
    blur_sigma: float = 0.7  # px, Gaussian blur (optics + demosaicing)


@dataclass(frozen=True, kw_only=True)
class GraspTruth:
    """Ground truth of a rendered grasper frame (camera frame, m)."""

    T_C_Gr: np.ndarray
    T_Gr_NC: np.ndarray
    T_C_NC: np.ndarray
    p_C_NT: np.ndarray  # needle tip


# --- drawing helpers --------------------------------------------------------------------------

class _View:
    """One camera's canvas. ``ss`` > 1 renders at ss× resolution without anti-aliasing and
    area-averages down (true coverage: edges in place); ``ss`` = 1 uses ``cv2.LINE_AA``, which
    dilates fills by ≈ 0.7 px on every side (harmless for centroids, not for edge positions)."""

    def __init__(self, camera: StereoCameraModel, right: bool, background: np.ndarray, ss: int = 1) -> None:
        self.camera, self.right, self.ss = camera, right, ss
        self.centre = np.array([camera.baseline if right else 0.0, 0.0, 0.0])
        self.img = background.copy() if ss == 1 else cv2.resize(
            background, (camera.width * ss, camera.height * ss), interpolation=cv2.INTER_NEAREST)
        self.line = cv2.LINE_AA if ss == 1 else cv2.LINE_8

    def uv(self, P: np.ndarray) -> np.ndarray:
        """Canvas coordinates (OpenCV: integer = pixel centre) of 3-D points."""
        return self.camera.project(P, right=self.right) * self.ss + (self.ss - 1) / 2

    def poly(self, P: np.ndarray, rgb, shade: float = 1.0) -> None:
        pts = np.round(self.uv(P) * (1 << _SHIFT)).astype(np.int32)
        cv2.fillPoly(self.img, [pts], tuple(float(c * shade) for c in rgb), lineType=self.line, shift=_SHIFT)

    def polyline(self, P: np.ndarray, rgb, width_m: float) -> None:
        Z = float(np.mean(P[:, 2]))
        t = max(1, int(round(2 * width_m * self.camera.fx * self.ss / Z)))
        pts = np.round(self.uv(P) * (1 << _SHIFT)).astype(np.int32)
        cv2.polylines(self.img, [pts], False, tuple(float(c) for c in rgb), thickness=t, lineType=self.line, shift=_SHIFT)

    def disc(self, c: np.ndarray, radius_m: float, rgb) -> None:
        uv = self.uv(c)[0]
        r = radius_m * self.camera.fx * self.ss / c[2]
        cv2.circle(self.img, tuple(int(v) for v in np.round(uv * (1 << _SHIFT))), int(round(r * (1 << _SHIFT))),
                   tuple(float(v) for v in rgb), thickness=-1, lineType=self.line, shift=_SHIFT)

    def result(self) -> np.ndarray:
        if self.ss == 1:
            return self.img
        return cv2.resize(self.img, (self.camera.width, self.camera.height), interpolation=cv2.INTER_AREA)

    def facing(self, normal: np.ndarray, point: np.ndarray) -> float:
        """cos of the angle between a face normal and the direction to the camera (> 0: visible)."""
        v = self.centre - point
        return float(normal @ v / np.linalg.norm(v))


#: standard-normal quantiles of 65536 equiprobable bins: Gaussian pixel noise by table look-up of
#: uniform 16-bit draws (2× faster than ``Generator.standard_normal``, same distribution to 1/65536)
_NORMAL_TABLE = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)


def _finish(img: np.ndarray, rng: np.random.Generator, cfg: RenderConfig) -> np.ndarray:
    f = img.astype(np.float32)
    if cfg.blur_sigma > 0:
        f = cv2.GaussianBlur(f, (0, 0), cfg.blur_sigma)
    f += np.float32(cfg.noise_sigma) * _NORMAL_TABLE[rng.integers(0, 65536, f.shape, dtype=np.uint16)]
    return np.clip(np.round(f), 0, 255).astype(np.uint8)


def tissue_background(camera: StereoCameraModel, rng: np.random.Generator) -> np.ndarray:
    """A smooth, blotchy tissue-coloured background (H×W×3 uint8)."""
    field = rng.normal(0.0, 1.0, (6, 8, 3)).astype(np.float32)
    field = cv2.resize(field, (camera.width, camera.height), interpolation=cv2.INTER_CUBIC)
    img = np.asarray(TISSUE_RGB, dtype=np.float32) + 8.0 * field
    return np.clip(img, 0, 255).astype(np.uint8)


def _box(lo: np.ndarray, hi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Six faces (4 corners, outward normal) of an axis-aligned box."""
    faces = []
    for axis in range(3):
        for side, n in ((lo, -1.0), (hi, 1.0)):
            a, b = [k for k in range(3) if k != axis]
            corners = []
            for sa, sb in ((0, 0), (1, 0), (1, 1), (0, 1)):
                p = np.empty(3)
                p[axis] = side[axis]
                p[a] = (lo, hi)[sa][a]
                p[b] = (lo, hi)[sb][b]
                corners.append(p)
            normal = np.zeros(3)
            normal[axis] = n
            faces.append((np.array(corners), normal))
    return faces


def _square(centre: np.ndarray, side: float) -> np.ndarray:
    h = side / 2
    return centre + np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]]) + [0, 0, 1e-5]


# --- the needle grasper -----------------------------------------------------------------------

def needle_arc_NC(radius: float, shape: float = 0.5, n: int = 120) -> np.ndarray:
    """Points of the needle in its centre frame NC: tip P on +x_NC, body toward −ψ (m)."""
    psi = np.linspace(-2 * np.pi * shape, 0.0, n)
    return radius * np.column_stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)])


def random_grasp(rng: np.random.Generator, camera: StereoCameraModel | None = None,
                 geometry: GrasperGeometry = GrasperGeometry()) -> GraspTruth:
    """A random grasper pose in view (13–17 cm away, marker face tilted ≤ 35° from facing the
    camera) holding the needle with its tip 60°–150° around the circle from the grasp."""
    camera = camera or paper_camera()
    for _ in range(1000):
        axis = rng.normal(size=3)
        axis[2] = 0.0
        tilt = Rotation.from_rotvec(np.radians(rng.uniform(0, 35)) * axis / np.linalg.norm(axis))
        R = (tilt * Rotation.from_euler("x", np.pi) * Rotation.from_euler("z", rng.uniform(0, 2 * np.pi))).as_matrix()
        T_C_Gr = make_T(R, [rng.uniform(-0.02, 0.02), rng.uniform(-0.015, 0.015), rng.uniform(0.13, 0.17)])
        phi = rng.uniform(np.radians(60), np.radians(150))
        T_Gr_NC = make_T(Rotation.from_euler("z", phi).as_matrix(), [geometry.d_x, 0.0, -geometry.d_z])
        truth = _grasp_truth(T_C_Gr, T_Gr_NC, geometry)
        P = np.vstack([transform_points(T_C_Gr, np.vstack([geometry.body_min, geometry.body_max])),
                       transform_points(truth.T_C_NC, needle_arc_NC(geometry.needle_radius))])
        if _in_view(camera, P, margin=15):
            return truth
    raise RuntimeError("no grasp configuration in view after 1000 draws")  # pragma: no cover


def _grasp_truth(T_C_Gr: np.ndarray, T_Gr_NC: np.ndarray, geometry: GrasperGeometry) -> GraspTruth:
    T_C_NC = T_C_Gr @ T_Gr_NC
    tip = transform_points(T_C_NC, np.array([geometry.needle_radius, 0.0, 0.0]))
    return GraspTruth(T_C_Gr=T_C_Gr, T_Gr_NC=T_Gr_NC, T_C_NC=T_C_NC, p_C_NT=tip)


def _in_view(camera: StereoCameraModel, P: np.ndarray, margin: float) -> bool:
    for right in (False, True):
        uv = camera.project(P, right=right)
        if (uv < margin).any() or (uv[:, 0] > camera.width - margin).any() or (uv[:, 1] > camera.height - margin).any():
            return False
    return True


def render_grasper(camera: StereoCameraModel, T_C_Gr: np.ndarray, T_Gr_NC: np.ndarray, rng: np.random.Generator,
                   geometry: GrasperGeometry = GrasperGeometry(), cfg: RenderConfig = RenderConfig(),
                   occluded: bool = False, background: np.ndarray | None = None, t: float = 0.0,
                   marker_offsets: np.ndarray | None = None) -> tuple[StereoFrame, GraspTruth]:
    """Render the grasper, its four markers, the needle and its yellow tip in both cameras.

    ``occluded`` puts a grey instrument-coloured disc 10 mm in front of the markers (as when
    another instrument passes over them). ``marker_offsets`` (4×3, m, in Gr: green, green, blue,
    blue) displaces the markers from their CAD places in the marker face plane, as a manual
    installation error. Returns the frame and its ground truth.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng must be a numpy.random.Generator")
    truth = _grasp_truth(np.asarray(T_C_Gr, dtype=float), np.asarray(T_Gr_NC, dtype=float), geometry)
    bg = tissue_background(camera, rng) if background is None else background
    R = truth.T_C_Gr[:3, :3]
    arc = transform_points(truth.T_C_NC, needle_arc_NC(geometry.needle_radius))
    faces = [(transform_points(truth.T_C_Gr, c), R @ n) for c, n in _box(geometry.body_min, geometry.body_max)]
    centres = np.vstack([geometry.green, geometry.blue])
    if marker_offsets is not None:
        centres = centres + np.asarray(marker_offsets, dtype=float).reshape(4, 3) * [1.0, 1.0, 0.0]
    markers = [(transform_points(truth.T_C_Gr, _square(c, geometry.marker_side)), rgb)
               for c, rgb in zip(centres, (GREEN_RGB, GREEN_RGB, BLUE_RGB, BLUE_RGB))]
    images = []
    for right in (False, True):
        v = _View(camera, right, bg)
        v.polyline(arc, NEEDLE_RGB, 0.0004)
        v.disc(truth.p_C_NT, 0.0007, YELLOW_RGB)
        for corners, n in faces:
            c = v.facing(n, corners.mean(axis=0))
            if c > 0:
                v.poly(corners, BODY_RGB, 0.6 + 0.4 * c)
        for corners, rgb in markers:
            v.poly(corners, rgb, 0.75 + 0.25 * v.facing(R[:, 2], corners.mean(axis=0)))
        if occluded:
            centre = transform_points(truth.T_C_Gr, np.vstack([geometry.green, geometry.blue]).mean(axis=0))
            centre = centre * (1 - 0.010 / np.linalg.norm(centre))
            ring = centre + 0.008 * np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 40)),
                                                     np.sin(np.linspace(0, 2 * np.pi, 40)), np.zeros(40)])
            v.poly(ring, OCCLUDER_RGB)
        images.append(_finish(v.result(), rng, cfg))
    return StereoFrame(left=images[0], right=images[1], camera=camera, t=t), truth


# --- the tissue phantom (§II-E.2) -------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class PhantomTruth:
    """Ground truth of a rendered phantom (camera frame, m, rad). Per stitch k (two pairs):
    I_d[k], O_d[k], E_i[k], E_o[k] (3,), w_w[k] = ‖E_i − E_o‖, T_C_S[k] (4×4)."""

    gamma: float
    T_C_T: np.ndarray  # phantom frame: X toward the entry side, Y out of the tissue, Z along the wound
    edge_dots: np.ndarray  # 5×3
    I_d: np.ndarray
    O_d: np.ndarray
    E_i: np.ndarray
    E_o: np.ndarray
    w_w: np.ndarray
    T_C_S: np.ndarray


def _wound_half_width(z: np.ndarray, s_edge: float, half_length: float) -> np.ndarray:
    """Surface half-width of the wound along each flank: a superellipse, flat in the middle."""
    return s_edge * np.clip(1.0 - np.abs(z / half_length) ** 6, 0.0, 1.0) ** (1 / 6)


def render_phantom(camera: StereoCameraModel, rng: np.random.Generator, gamma: float | None = None,
                   w_w: float | None = None, b: float | None = None, cfg: RenderConfig = RenderConfig()
                   ) -> tuple[StereoFrame, PhantomTruth]:
    """A tissue phantom with a wound on a crest of interior angle γ (Fig. 3: the flanks fall away
    from the wound by (π − γ)/2 each), five red dots across the front edge (two per flank and one
    on the crest), two red entry/exit pairs across the wound at z = ±6 mm, and the dark wound.

    Random draws (when not given): γ ∈ [140°, 180°], w_w ∈ [3, 6] mm, b ∈ [3, 5] mm; the phantom
    13–17 cm away, tilted ≤ 15°, the wound within ±30° of the image's vertical, entry side right.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng must be a numpy.random.Generator")
    gamma = float(rng.uniform(np.radians(140), np.pi)) if gamma is None else float(gamma)
    w_w = float(rng.uniform(0.003, 0.006)) if w_w is None else float(w_w)
    b = float(rng.uniform(0.003, 0.005)) if b is None else float(b)
    if not (np.radians(90) <= gamma <= np.pi) or w_w <= 0 or b <= 0:
        raise ValueError(f"need 90° ≤ γ ≤ 180°, w_w > 0, b > 0; got γ={np.degrees(gamma):.1f}°, w_w={w_w}, b={b}")
    beta = (np.pi - gamma) / 2
    u_in, u_out = np.array([np.cos(beta), -np.sin(beta), 0.0]), np.array([-np.cos(beta), -np.sin(beta), 0.0])
    ez = np.array([0.0, 0.0, 1.0])
    half_len, z_edge, z_stitch, s_max, z_lo, z_hi = 0.015, -0.021, (-0.006, 0.006), 0.024, -0.024, 0.024
    s_edge = w_w / (2 * np.cos(beta))

    def on(u, s, z):  # point on a flank at surface distance s from the crest, position z along it
        return np.outer(np.atleast_1d(s), u) + np.outer(np.atleast_1d(z), ez)

    R0 = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # X→x_cam, Y→−z_cam, Z→y_cam
    corners = np.array([[sx * s_max * np.cos(beta), -s_max * np.sin(beta), z] for sx in (-1, 1) for z in (z_lo, z_hi)])
    for _ in range(1000):
        tilt_axis = rng.normal(size=3)
        tilt_axis[2] = 0.0
        R_cam = (Rotation.from_rotvec(np.radians(rng.uniform(0, 15)) * tilt_axis / np.linalg.norm(tilt_axis))
                 * Rotation.from_euler("z", rng.uniform(-np.radians(30), np.radians(30)))).as_matrix()
        T_C_T = make_T(R_cam @ R0, [camera.baseline / 2 + rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01),
                                    rng.uniform(0.13, 0.17)])
        if _in_view(camera, transform_points(T_C_T, corners), margin=5):
            break
    else:  # pragma: no cover
        raise RuntimeError("no phantom pose in view after 1000 draws")

    edge = np.vstack([on(u_out, 0.014, z_edge), on(u_out, 0.007, z_edge), on(u_in, 0.0, z_edge),
                      on(u_in, 0.007, z_edge), on(u_in, 0.014, z_edge)])
    zs = np.array(z_stitch)
    s_wk = _wound_half_width(zs, s_edge, half_len)
    I_d, O_d = on(u_in, s_edge + b, zs), on(u_out, s_edge + b, zs)
    E_i, E_o = np.vstack([on(u_in, s, z) for s, z in zip(s_wk, zs)]), np.vstack([on(u_out, s, z) for s, z in zip(s_wk, zs)])
    T_T_S = [make_T(np.eye(3), (I + O) / 2) for I, O in zip(I_d, O_d)]
    tc = lambda P: transform_points(T_C_T, P)  # noqa: E731
    truth = PhantomTruth(gamma=gamma, T_C_T=T_C_T, edge_dots=tc(edge), I_d=tc(I_d), O_d=tc(O_d), E_i=tc(E_i),
                         E_o=tc(E_o), w_w=np.linalg.norm(E_i - E_o, axis=1), T_C_S=np.stack([T_C_T @ T for T in T_T_S]))

    zz = np.linspace(-half_len, half_len, 121)
    s_w = _wound_half_width(zz, s_edge, half_len)
    flanks = []
    for u in (u_in, u_out):
        quad = tc(np.vstack([on(u, 0.0, z_lo), on(u, s_max, z_lo), on(u, s_max, z_hi), on(u, 0.0, z_hi)]))
        n = T_C_T[:3, :3] @ np.cross(ez, u) * (1 if u is u_in else -1)
        wound = tc(np.vstack([on(u, s_w, zz), on(u, np.zeros_like(zz), zz)[::-1]]))
        flanks.append((quad, n, wound, u))
    circle = np.column_stack([np.cos(np.linspace(0, 2 * np.pi, 32)), np.sin(np.linspace(0, 2 * np.pi, 32))])
    r_dot = 0.0008
    dots = []  # (polygon on a flank, flank index): the crest dot is split over both flanks
    for s, z, k in [(0.014, z_edge, 1), (0.007, z_edge, 1), (0.007, z_edge, 0), (0.014, z_edge, 0)] + \
                   [(s_edge + b, z, k) for z in zs for k in (0, 1)]:
        u = (u_in, u_out)[k]
        dots.append((tc(on(u, s + r_dot * circle[:, 0], z + r_dot * circle[:, 1])), k))
    for k in (0, 1):
        half = circle[circle[:, 0] >= -1e-9]
        half = half[np.argsort(np.arctan2(half[:, 1], half[:, 0]))]
        u = (u_in, u_out)[k]
        dots.append((tc(np.vstack([on(u, r_dot * half[:, 0], z_edge + r_dot * half[:, 1]), on(u, 0.0, z_edge)])), k))

    bg = tissue_background(camera, rng)
    grey = bg.astype(np.float32).mean(axis=2, keepdims=True) - 70.0
    dark = np.clip(np.repeat(grey, 3, axis=2) + [0, 5, 15], 0, 255).astype(np.uint8)  # the grey-blue tray
    images = []
    for right in (False, True):
        v = _View(camera, right, dark, ss=4)
        for quad, n, _wound, _u in flanks:
            c = v.facing(n, quad.mean(axis=0))
            if c > 0:
                v.poly(quad, TISSUE_RGB, 0.8 + 0.2 * c)
        for quad, n, wound, _u in flanks:
            if v.facing(n, quad.mean(axis=0)) > 0:
                v.poly(wound, WOUND_RGB)
        for poly, k in dots:
            if v.facing(flanks[k][1], poly.mean(axis=0)) > 0:
                v.poly(poly, RED_RGB)
        images.append(_finish(v.result(), rng, cfg))
    return StereoFrame(left=images[0], right=images[1], camera=camera), truth
