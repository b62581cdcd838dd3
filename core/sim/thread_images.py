"""Synthetic stereo images of a suture thread with exact ground truth (paper 002, §IV-A data).

A rectified stereo pair (640×480, f = 860 px, baseline 5 mm, as a dVRK endoscope) looks at a
smooth random tissue surface 60–150 mm away. A thread of a given length (110 or 190 mm) and
diameter (0.2–0.4 mm) lies on that surface: curved, or with one or two self-crossings, where
the upper strand rests on the lower one (its centre lifted by one diameter). Distractors: a
silver curved needle lying on the tissue, a tool shaft above it, dark thread-like vessels in the
texture and specular (wet) spots. Everything is rendered by projection with numpy/OpenCV:

* the tissue: per pixel, the camera ray is intersected with the height field Z = h(X, Y) by
  fixed-point iteration; colour from a procedural texture in surface coordinates (so both
  cameras see the same tissue), lit by a point light between the lenses (Lambert + Phong
  specular, the specular term modulated by a wetness map: the spots move with the viewpoint);
* the thread (and the needle): a tube around a dense 3D centreline. Each projected centreline
  segment is rasterised in a small window; per pixel the distance d to the projected segment,
  the projected radius r_px = f·r/Z and the depth are interpolated; a z-buffer keeps the nearest
  strand, so the upper strand occludes the lower one at a crossing; shading across the tube
  from d/r_px (cylinder normal).

Ground-truth mask (both images): a pixel is thread iff its centre lies inside the projected tube
footprint, |d| ≤ r_px — equivalently, the thread covers at least half of that pixel across its
width (for r_px ≥ 0.5 the 1-D box coverage is ≥ 0.5 exactly when |d| ≤ r_px). With the
generator's ranges r_px ≥ 860·0.1 mm / 150 mm ≈ 0.57 px, so the mask is 1–6 px wide and
8-connected along the whole thread; r_px is floored at 0.5 px should a caller ask for thinner.
Both strands are thread at a crossing (the mask is their union). Distractors never overlap the
thread (their placement is redrawn), so the whole thread is visible in both images.

Placement: the planar curve comes from its curvature κ(s) (smooth waves plus a ≈ 2π turn per
wanted loop), rejected until it has exactly the wanted number of crossings, each at ≥ 35° and
≥ 12 mm from the ends and from each other, with non-adjacent parts ≥ 1.5 mm apart elsewhere. The
depth of the curve's centre is drawn uniformly between the nearest depth at which the curve fits
both images (but ≥ 68 mm) and 138 mm (a 190 mm thread rarely fits nearer than ~100 mm). The curve is draped
on the surface, its centre one radius above it, and scaled until the 3D polyline is exactly ``length`` long (to 0.1 µm).

Seeds: every sample is a pure function of ``(seed, shape, length, options)``. Assent's thread
U-Net trains on seeds below 1_000_000 and is evaluated on seeds from 1_000_000 on
(:data:`HELD_OUT_SEED_START`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import cv2
import numpy as np

from core.geometry.camera import StereoCameraModel
from core.geometry.polyline import resample, self_crossings

#: Assent's dVRK-like endoscope: 640×480, f = 860 px, baseline 5 mm.
DEFAULT_CAMERA = StereoCameraModel(width=640, height=480, fx=860.0, fy=860.0, cx=320.0, cy=240.0,
                                   baseline=0.005)
SHAPES = ("curved", "one_crossing", "two_crossings")
N_CROSSINGS = {"curved": 0, "one_crossing": 1, "two_crossings": 2}
LENGTHS = (0.11, 0.19)
#: Seeds ≥ this are held out: never used for training Assent's thread U-Net.
HELD_OUT_SEED_START = 1_000_000
DEPTH_RANGE = (0.060, 0.150)      # m, thread points from the camera
DIAMETER_RANGE = (0.0002, 0.0004)  # m
CURVE_STEP = 0.00025               # m, spacing of ThreadSample.curve
_MARGIN_PX = 16.0
#: The tissue kinds of the texture, and how often each is drawn.
TISSUES = ("mucosa", "muscle", "fat", "phantom")
TISSUE_P = (0.35, 0.3, 0.15, 0.2)


@dataclass(frozen=True, kw_only=True)
class ThreadSample:
    """One rendered stereo pair with its ground truth (SI units, left camera frame).

    left, right: H×W×3 uint8 RGB.  mask_left, mask_right: H×W bool thread masks (see module doc).
    curve: N×3 thread centreline (m), ordered from the cut tip, spacing ≈ ``CURVE_STEP``; its
    polyline length equals ``length``.  normals: N×3 unit normals of the resting surface under
    each curve point, pointing towards the camera.  tip_left, tip_right: (u, v) pixels of the
    cut tip (curve[0]) in each image.  index_left, index_right: H×W int32, index into ``curve``
    of the visible (top) strand at each mask pixel, −1 elsewhere.  crossings: K×2 arc lengths
    (m from the tip) of the lower and the upper strand at each self-crossing.  tissue: the
    background's kind, one of :data:`TISSUES` (with ``low_contrast`` its colour is moved next to
    the thread's, whatever the kind).
    """

    seed: int
    shape: str
    length: float
    diameter: float
    camera: StereoCameraModel
    left: np.ndarray
    right: np.ndarray
    mask_left: np.ndarray
    mask_right: np.ndarray
    curve: np.ndarray
    normals: np.ndarray
    tip_left: np.ndarray
    tip_right: np.ndarray
    index_left: np.ndarray
    index_right: np.ndarray
    crossings: np.ndarray
    distractors: tuple[str, ...]
    tissue: str

    @property
    def n_crossings(self) -> int:
        return int(self.crossings.shape[0])


# ----------------------------------------------------------------------------- the surface

@dataclass(frozen=True, kw_only=True)
class _Surface:
    """Height field Z = z0 + gx·X + gy·Y + Σ A_k sin(k_k·(X, Y) + φ_k) + Σ bumps (m)."""

    z0: float
    gx: float
    gy: float
    waves: np.ndarray   # K×4: A, kx, ky, phi
    bumps: np.ndarray   # M×4: A, X, Y, sigma

    def height(self, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Z and its partial derivatives dZ/dX, dZ/dY."""
        Z = self.z0 + self.gx * X + self.gy * Y
        hx = np.full_like(Z, self.gx)
        hy = np.full_like(Z, self.gy)
        for A, kx, ky, ph in self.waves:
            arg = kx * X + ky * Y + ph
            Z = Z + A * np.sin(arg)
            c = A * np.cos(arg)
            hx = hx + c * kx
            hy = hy + c * ky
        for A, bx, by, sg in self.bumps:
            g = A * np.exp(-((X - bx) ** 2 + (Y - by) ** 2) / (2 * sg**2))
            Z = Z + g
            hx = hx - g * (X - bx) / sg**2
            hy = hy - g * (Y - by) / sg**2
        return Z, hx, hy

    def point_normal(self, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface points (…×3) and unit normals towards the camera (…×3)."""
        Z, hx, hy = self.height(X, Y)
        n = np.stack([hx, hy, -np.ones_like(Z)], axis=-1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return np.stack([X, Y, Z], axis=-1), n

    def intersect(self, origin_x: float, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
        """Depth Z where the ray (origin_x, 0, 0) + Z·(xn, yn, 1) meets the surface."""
        Z = np.full_like(xn, self.z0)
        for _ in range(8):  # contraction: |∇h|·|(xn, yn)| < 0.5 for the generator's surfaces
            Z = self.depth(origin_x + Z * xn, Z * yn)
        return Z

    def depth(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Z only (what :meth:`height` returns first)."""
        Z = self.z0 + self.gx * X + self.gy * Y
        for A, kx, ky, ph in self.waves:
            Z = Z + A * np.sin(kx * X + ky * Y + ph)
        for A, bx, by, sg in self.bumps:
            Z = Z + A * np.exp(-((X - bx) ** 2 + (Y - by) ** 2) / (2 * sg**2))
        return Z


def _random_surface(rng: np.random.Generator, z0: float, centre: np.ndarray) -> _Surface:
    gx, gy = rng.uniform(-0.3, 0.3, size=2)
    waves = []
    for _ in range(rng.integers(2, 5)):
        lam = rng.uniform(0.02, 0.08)
        ang = rng.uniform(0, np.pi)
        k = 2 * np.pi / lam
        A = rng.uniform(0.2, 1.0) * 0.06 / k  # slope ≤ 0.06 per wave
        waves.append([A, k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi)])
    bumps = []
    for _ in range(rng.integers(0, 3)):
        sg = rng.uniform(0.006, 0.015)
        bumps.append([rng.uniform(-1, 1) * 0.12 * sg, centre[0] + rng.normal(0, 0.02),
                      centre[1] + rng.normal(0, 0.015), sg])
    # z0 is the depth at the curve centre: remove the plane and waves there
    s = _Surface(z0=0.0, gx=gx, gy=gy, waves=np.array(waves).reshape(-1, 4), bumps=np.array(bumps).reshape(-1, 4))
    zc = s.height(np.array([centre[0]]), np.array([centre[1]]))[0][0]
    return _Surface(z0=z0 - zc, gx=gx, gy=gy, waves=s.waves, bumps=s.bumps)


# ----------------------------------------------------------------------------- the thread curve

def _turning_curve(rng: np.random.Generator, length: float, n_loops: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A planar curve of arc length ``length`` from its curvature κ(s): smooth waves plus one
    Gaussian turn of ≈ ±2π per wanted loop (each loop makes one self-crossing). Returns the
    n×2 points (m) and the arc lengths."""
    s = np.linspace(0.0, length, n)
    u = s / length
    kappa = np.zeros(n)
    amp = 1.0 / rng.uniform(0.012, 0.03)  # 1/m
    for f in rng.uniform(0.5, 3.5, size=3):
        kappa += rng.uniform(-1, 1) * amp * np.sin(2 * np.pi * f * u + rng.uniform(0, 2 * np.pi))
    kappa += rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.6) * np.pi / length  # a net turn of 90°–290°
    if n_loops:
        centres = np.sort(rng.uniform(0.2, 0.8, size=n_loops))
        if n_loops == 2 and centres[1] - centres[0] < 0.25:
            centres = np.array([0.32, 0.68]) + rng.uniform(-0.06, 0.06, size=2)
        for c in centres:
            sig = rng.uniform(0.05, 0.09)
            turn = rng.choice([-1.0, 1.0]) * 2 * np.pi * rng.uniform(1.0, 1.2)
            kappa += turn / (sig * length * np.sqrt(2 * np.pi)) * np.exp(-0.5 * ((u - c) / sig) ** 2)
    ds = s[1] - s[0]
    theta = rng.uniform(0, 2 * np.pi) + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    d = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    xy = np.concatenate([[np.zeros(2)], np.cumsum(0.5 * (d[1:] + d[:-1]) * ds, axis=0)])
    return xy, s


def _acceptable(xy: np.ndarray, s: np.ndarray, crossings, min_gap: float) -> bool:
    """Crossings at ≥ 35° and ≥ 12 mm from each other and from the ends; elsewhere non-adjacent
    parts of the thread stay ≥ ``min_gap`` apart (so a crossing is never confused with a touch)."""
    L = s[-1]
    cs = [(s[i] + ti * (s[i + 1] - s[i]), s[j] + tj * (s[j + 1] - s[j]), i, j) for i, ti, j, tj in crossings]
    for sa, sb, i, j in cs:
        if min(sa, sb, L - sa, L - sb) < 0.012:
            return False
        ta = xy[i + 1] - xy[i]
        tb = xy[j + 1] - xy[j]
        c = abs(ta @ tb) / (np.linalg.norm(ta) * np.linalg.norm(tb))
        if c > np.cos(np.radians(35)):
            return False
    pos = sorted([x for sa, sb, _, _ in cs for x in (sa, sb)])
    if any(b_ - a_ < 0.012 for a_, b_ in zip(pos, pos[1:])):
        return False
    sub = slice(None, None, 1)
    P, S = xy[sub], s[sub]
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    far = np.abs(S[:, None] - S[None]) > 0.008
    near_cross = np.zeros_like(far)
    for sa, sb, _, _ in cs:
        na = np.abs(S - sa) < 0.006
        nb = np.abs(S - sb) < 0.006
        near_cross |= (na[:, None] & nb[None]) | (nb[:, None] & na[None])
    return not np.any(far & ~near_cross & (D < min_gap))


# ----------------------------------------------------------------------------- rasterising tubes

@dataclass(frozen=True, kw_only=True)
class _TubeRaster:
    coverage: np.ndarray  # H×W float, max 1-D box coverage across the tube
    inside: np.ndarray    # H×W bool, pixel centre within the footprint (|d| ≤ r_px)
    index: np.ndarray     # H×W int32, centreline vertex of the nearest (top) strand, −1 if none
    across: np.ndarray    # H×W float, d / r_px of the top strand (0 on the axis)
    depth: np.ndarray     # H×W float, depth of the top strand's surface, inf if none


def _raster_tube(camera: StereoCameraModel, centre: np.ndarray, radius: float, right: bool) -> _TubeRaster:
    """Rasterise a tube of radius ``radius`` (m) around an N×3 centreline (left camera frame)."""
    H, W = camera.height, camera.width
    uv = camera.project(centre, right=right)
    Z = centre[:, 2]
    r_px = np.maximum(camera.fx * radius / Z, 0.5)
    a, b = uv[:-1], uv[1:]
    ra, za = 0.5 * (r_px[:-1] + r_px[1:]), 0.5 * (Z[:-1] + Z[1:])
    R = int(np.ceil(r_px.max() + 1.0 + np.linalg.norm(b - a, axis=1).max()))
    off = np.arange(-R, R + 1)
    ox, oy = np.meshgrid(off, off)
    base = np.floor(a).astype(int)
    px = base[:, None, 0] + ox.ravel()[None]  # S×K
    py = base[:, None, 1] + oy.ravel()[None]
    ab = b - a
    L2 = np.maximum((ab**2).sum(1), 1e-12)
    t = np.clip(((px - a[:, None, 0]) * ab[:, None, 0] + (py - a[:, None, 1]) * ab[:, None, 1]) / L2[:, None], 0, 1)
    dx = px - (a[:, None, 0] + t * ab[:, None, 0])
    dy = py - (a[:, None, 1] + t * ab[:, None, 1])
    d = np.sqrt(dx**2 + dy**2)
    r = ra[:, None]
    cov = np.clip(np.minimum(d + 0.5, r) - np.maximum(d - 0.5, -r), 0.0, 1.0)
    ok = (cov > 0) & (px >= 0) & (px < W) & (py >= 0) & (py < H)
    seg = np.broadcast_to(np.arange(len(a))[:, None], px.shape)[ok]
    flat = (py * W + px)[ok]
    q = np.minimum(d[ok] / np.broadcast_to(r, d.shape)[ok], 1.0)
    zs = np.broadcast_to(za[:, None], px.shape)[ok] - radius * np.sqrt(1 - q**2)
    tt = t[ok]
    covs = cov[ok]
    coverage = np.zeros(H * W)
    np.maximum.at(coverage, flat, covs)
    inside = np.zeros(H * W, bool)
    inside[flat[d[ok] <= np.broadcast_to(r, d.shape)[ok]]] = True
    if flat.size == 0:  # the tube is outside this image
        return _TubeRaster(coverage=np.zeros((H, W)), inside=np.zeros((H, W), bool),
                           index=np.full((H, W), -1, np.int32), across=np.zeros((H, W)),
                           depth=np.full((H, W), np.inf))
    order = np.lexsort((zs, flat))
    first = order[np.concatenate([[True], np.diff(flat[order]) != 0])]
    index = np.full(H * W, -1, np.int32)
    index[flat[first]] = (seg[first] + np.round(tt[first])).astype(np.int32)
    across = np.zeros(H * W)
    across[flat[first]] = q[first]
    depth = np.full(H * W, np.inf)
    depth[flat[first]] = zs[first]
    return _TubeRaster(coverage=coverage.reshape(H, W), inside=inside.reshape(H, W), index=index.reshape(H, W),
                       across=across.reshape(H, W), depth=depth.reshape(H, W))


def _densify(curve: np.ndarray, camera: StereoCameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Centreline resampled so that consecutive points are ≤ 0.5 px apart in the image;
    returns the points and the (fractional) index into ``curve`` of each."""
    step = 0.5 * curve[:, 2].min() / camera.fx
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    k = max(int(np.ceil(seg.max() / step)), 1)
    f = np.linspace(0, len(curve) - 1, (len(curve) - 1) * k + 1)
    i = np.minimum(np.floor(f).astype(int), len(curve) - 2)
    w = (f - i)[:, None]
    return curve[i] * (1 - w) + curve[i + 1] * w, f


# ----------------------------------------------------------------------------- appearance

def _noise(rng: np.random.Generator, shape: tuple[int, int], cells: float) -> np.ndarray:
    """Smooth value noise in [−1, 1]: a random grid of ≈ ``cells`` per side, bicubic upsampled."""
    gh = max(int(cells * shape[0] / max(shape)), 2) + 2
    gw = max(int(cells * shape[1] / max(shape)), 2) + 2
    g = rng.uniform(-1, 1, size=(gh, gw)).astype(np.float32)
    return np.clip(cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC), -1, 1)


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    px = np.uint8([[[int(h / 2) % 180, int(s * 255), int(v * 255)]]])
    return cv2.cvtColor(px, cv2.COLOR_HSV2RGB)[0, 0].astype(float) / 255.0


@dataclass(frozen=True, kw_only=True)
class _Texture:
    rgb: np.ndarray      # H×W×3 float albedo over the lateral (X, Y) domain
    wet: np.ndarray      # H×W float specular strength
    x0: float
    y0: float
    res: float           # m per texel

    def sample(self, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mx = ((X - self.x0) / self.res).astype(np.float32)
        my = ((Y - self.y0) / self.res).astype(np.float32)
        rgb = cv2.remap(self.rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        wet = cv2.remap(self.wet, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return rgb, wet


# thread colours (hue °, saturation, value): violet, blue, black, green, undyed, dark violet
_THREAD_COLOURS = np.array([[270, 0.6, 0.45], [220, 0.8, 0.5], [0, 0.0, 0.08], [150, 0.6, 0.35], [45, 0.15, 0.9],
                            [250, 0.5, 0.25]])


def check_tissues(tissues) -> tuple[str, ...] | None:
    """``tissues`` as a tuple of :data:`TISSUES` kinds (None stays None: all kinds); a ValueError
    that names the unknown ones otherwise."""
    if tissues is None:
        return None
    tissues = tuple(tissues)
    bad = [k for k in tissues if k not in TISSUES]
    if bad or not tissues:
        raise ValueError(f"tissues must be a non-empty choice of {', '.join(TISSUES)}; got "
                         + (f"unknown kind(s) {bad}" if bad else "none"))
    return tissues


def _tissue_kind(u: float, tissues: tuple[str, ...] | None) -> str:
    """The kind that the uniform draw ``u`` ∈ [0, 1) picks from :data:`TISSUES` with
    :data:`TISSUE_P`. With ``tissues``, a pick among them is kept, and a pick outside them is
    replaced by one of them, drawn with the renormalised probabilities from where ``u`` lies within
    the pick's interval — so each allowed kind comes with probability p_k / Σ p_allowed."""
    cdf = np.concatenate([[0.0], np.cumsum(TISSUE_P)])
    i = min(int(np.searchsorted(cdf, u, side="right")) - 1, len(TISSUES) - 1)
    if tissues is None or TISSUES[i] in tissues:
        return TISSUES[i]
    kinds = [k for k in TISSUES if k in tissues]
    sub = np.cumsum([TISSUE_P[TISSUES.index(k)] for k in kinds])
    w = (u - cdf[i]) / (cdf[i + 1] - cdf[i])
    return kinds[min(int(np.searchsorted(sub / sub[-1], w, side="right")), len(kinds) - 1)]


def random_tissue_texture(rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float,
                    near: tuple[float, float] | None = None,
                    tissues: tuple[str, ...] | None = None) -> tuple[_Texture, str]:
    """A tissue albedo + wetness map and its kind; ``near`` = (hue °, saturation) forces a phantom of
    about that colour (hue ± 20°, saturation ± 0.15), the draws from ``rng`` staying the same;
    ``tissues`` restricts the kind drawn to those (see :func:`_tissue_kind`)."""
    res = 0.0001
    W = int(np.ceil((x1 - x0) / res)) + 2
    H = int(np.ceil((y1 - y0) / res)) + 2
    shape = (H, W)
    kind = _tissue_kind(float(rng.random()), tissues)
    hue = {"mucosa": rng.uniform(345, 375), "muscle": rng.uniform(350, 370), "fat": rng.uniform(25, 45),
           "phantom": rng.uniform(0, 360)}[kind] % 360
    sat = rng.uniform(0.25, 0.55) if kind == "fat" else rng.uniform(0.35, 0.8)
    val = rng.uniform(0.55, 0.9)
    if near is not None:  # the same draws, then the base colour moved next to the thread's
        hue = (near[0] + (hue % 40) - 20) % 360  # the drawn hue, folded, as a ±20° offset
        sat = float(np.clip(near[1] + (sat - 0.575) * (0.15 / 0.225), 0.05, 0.9))
    base = _hsv_to_rgb(hue, sat, val)
    alt = _hsv_to_rgb((hue + rng.uniform(-25, 25)) % 360, np.clip(sat + rng.uniform(-0.25, 0.2), 0.1, 1),
                      np.clip(val + rng.uniform(-0.3, 0.1), 0.2, 1))
    span = max(x1 - x0, y1 - y0)
    blend = 0.5 + 0.5 * _noise(rng, shape, span / rng.uniform(0.008, 0.02))
    rgb = base[None, None] * (1 - blend[..., None]) + alt[None, None] * blend[..., None]
    fine = 0.12 * _noise(rng, shape, span / rng.uniform(0.0008, 0.002)) + 0.1 * _noise(rng, shape, span / 0.004)
    rgb = rgb * (1 + rng.uniform(0.5, 1.5) * fine[..., None])
    if kind == "muscle":  # fibres: stretched noise
        ang = rng.uniform(0, 180)
        fib = _noise(rng, (H, W), span / 0.0015)
        k = cv2.getRotationMatrix2D((W / 2, H / 2), ang, 1.0)
        fib = cv2.warpAffine(cv2.resize(cv2.resize(fib, (W // 8 + 1, H)), (W, H)), k, (W, H),
                             borderMode=cv2.BORDER_REFLECT)
        rgb = rgb * (1 + 0.15 * fib[..., None])
    # vessels: dark-red smooth curves, some as thin as the thread
    canvas = np.zeros((H, W), np.float32)
    for _ in range(rng.integers(2, 12)):
        n_pts = 40
        p = np.array([rng.uniform(0, W), rng.uniform(0, H)])
        heading = rng.uniform(0, 2 * np.pi)
        step = rng.uniform(0.001, 0.003) / res
        pts = []
        for _ in range(n_pts):
            pts.append(p.copy())
            heading += rng.normal(0, 0.25)
            p = p + step * np.array([np.cos(heading), np.sin(heading)])
        width = max(int(round(rng.uniform(0.00015, 0.0012) / res)), 1)
        cv2.polylines(canvas, [np.round(np.array(pts) * 16).astype(np.int32)], False, float(rng.uniform(0.3, 0.9)),
                      width, cv2.LINE_AA, shift=4)
    canvas = cv2.GaussianBlur(canvas, (0, 0), 1.0)
    vessel = np.array([0.45, 0.05, 0.12]) * rng.uniform(0.5, 1.0)
    rgb = rgb * (1 - canvas[..., None]) + vessel[None, None] * canvas[..., None]
    wet = np.clip(rng.uniform(0.2, 0.8) + 0.8 * _noise(rng, shape, span / rng.uniform(0.003, 0.01)), 0, 1)
    return _Texture(rgb=np.clip(rgb, 0, 1).astype(np.float32), wet=wet.astype(np.float32), x0=x0, y0=y0,
                    res=res), kind


@dataclass(frozen=True, kw_only=True)
class _Lighting:
    light: np.ndarray    # light position, left camera frame (m)
    gain: float
    ambient: float
    shininess: float
    specular: float
    tint: np.ndarray     # RGB multiplier (colour temperature)
    vignette: float


def _shade(P: np.ndarray, n: np.ndarray, eye: np.ndarray, light: _Lighting, albedo: np.ndarray,
           spec: np.ndarray, shininess: float, z_ref: float) -> np.ndarray:
    """Lambert + Phong (Blinn) for a point light near the lenses; falloff 1/dist²."""
    Lv = light.light - P
    dist = np.linalg.norm(Lv, axis=-1, keepdims=True)
    Ld = Lv / dist
    V = eye - P
    V /= np.linalg.norm(V, axis=-1, keepdims=True)
    Hh = Ld + V
    Hh /= np.linalg.norm(Hh, axis=-1, keepdims=True)
    ndl = np.clip((n * Ld).sum(-1, keepdims=True), 0, 1)
    ndh = np.clip((n * Hh).sum(-1, keepdims=True), 0, 1)
    fall = (z_ref / dist) ** 2
    col = albedo * light.tint * (light.ambient + (1 - light.ambient) * ndl) * fall * light.gain
    return col + spec[..., None] * ndh**shininess * fall * light.gain


# ----------------------------------------------------------------------------- the sample

def _seed_rng(seed: int, shape: str, length: float) -> np.random.Generator:
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    tag = zlib.crc32(f"{shape}:{length:.6f}".encode())
    return np.random.default_rng([int(seed), tag])


def _place_curve(rng, camera, length, n_loops, diameter):
    """Draw a planar curve meeting the crossing rules, a depth and a surface on which its
    draped, length-corrected 3D centreline fits inside both images. Returns
    (surface, centreline N×3, normals N×3, crossings K×2)."""
    r = diameter / 2
    fov_x = (camera.width - 2 * _MARGIN_PX - camera.fx * camera.baseline / DEPTH_RANGE[0]) / camera.fx
    fov_y = (camera.height - 2 * _MARGIN_PX) / camera.fy
    z_min, z_max = DEPTH_RANGE[0] + 0.008, DEPTH_RANGE[1] - 0.012
    for _ in range(2000):
        xy, s = _turning_curve(rng, length, n_loops, 240)
        lo, hi = xy.min(0), xy.max(0)
        ext = hi - lo
        z_need = 1.15 * max(ext[0] / fov_x, ext[1] / fov_y)
        if z_need > z_max:
            continue
        cr = self_crossings(xy)
        if len(cr) != n_loops or not _acceptable(xy, s, cr, min_gap=max(1.5e-3, 5 * diameter)):
            continue
        z0 = rng.uniform(max(z_min, z_need), z_max)  # the depth at which this curve fits, or farther
        # centre the curve around a random point of the view
        slack = np.maximum(np.array([fov_x, fov_y]) * z0 / 1.15 - ext, 0) / 2
        centre = np.array([camera.baseline / 2, 0.0]) + rng.uniform(-1, 1, 2) * slack
        xy0 = xy - (lo + hi) / 2 + centre
        surface = _random_surface(rng, z0, centre)
        crossing_s = np.array([(s[i] + ti * (s[i + 1] - s[i]), s[j] + tj * (s[j + 1] - s[j])) for i, ti, j, tj in cr])
        over = rng.integers(0, 2, size=len(cr))  # which pass lies on top: 0 → first pass (nearer the tip)
        scale = 1.0
        for _ in range(8):  # scale the planar curve until the draped 3D polyline has the wanted length
            fine, sf = resample(centre + (xy0 - centre) * scale, CURVE_STEP * scale, min_segments=2)
            sf = sf / scale  # arc length of the unscaled planar curve
            P, n = surface.point_normal(fine[:, 0], fine[:, 1])
            lift = np.full(len(sf), r)
            for (sa, sb), o in zip(crossing_s, over):
                u = np.clip(np.abs(sf - (sa if o == 0 else sb)) / 0.003, 0, 1)
                lift += 2 * r * 0.5 * (1 + np.cos(np.pi * u))  # the upper strand rests on the lower
            draped = P + lift[:, None] * n
            s3 = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(draped, axis=0), axis=1))])
            curve, _ = resample(draped, CURVE_STEP, min_segments=2)
            L3 = np.linalg.norm(np.diff(curve, axis=0), axis=1).sum()
            if abs(L3 - length) < 1e-7:
                break
            scale *= length / L3
        if abs(L3 - length) > 1e-6:
            continue
        if curve[:, 2].min() < DEPTH_RANGE[0] or curve[:, 2].max() > DEPTH_RANGE[1]:
            continue
        ok = True
        for right in (False, True):
            uv = camera.project(curve, right=right)
            if (uv.min(0) < _MARGIN_PX).any() or uv[:, 0].max() > camera.width - _MARGIN_PX \
                    or uv[:, 1].max() > camera.height - _MARGIN_PX:
                ok = False
        if not ok:
            continue
        # normals of the resting surface under each final curve point
        Xs, Ys = curve[:, 0], curve[:, 1]
        _, normals = surface.point_normal(Xs, Ys)
        c3 = np.interp(crossing_s.ravel(), sf, s3 * (length / s3[-1])).reshape(-1, 2)
        crossings = np.array([[c[1], c[0]] if o == 0 else [c[0], c[1]] for c, o in zip(c3, over)]).reshape(-1, 2)
        return surface, curve, normals, crossings
    raise RuntimeError("could not place a thread in 2000 tries")  # pragma: no cover


def _needle(rng, surface: _Surface, thread_xy: np.ndarray, view_xy: tuple[np.ndarray, np.ndarray]):
    """A 3/8-circle needle (radius 4–8 mm, wire 0.6–1.0 mm) lying on the tissue, away from the thread."""
    R = rng.uniform(0.004, 0.008)
    wire = rng.uniform(0.0003, 0.0005)
    lo, hi = view_xy
    for _ in range(30):
        c = rng.uniform(lo, hi)
        a0 = rng.uniform(0, 2 * np.pi)
        ang = a0 + np.linspace(0, 0.75 * np.pi, 200)
        xy = c + R * np.stack([np.cos(ang), np.sin(ang)], 1)
        dmin = np.min(np.linalg.norm(xy[::5, None] - thread_xy[None, ::4], axis=-1))
        if dmin < 0.003:
            continue
        P, n = surface.point_normal(xy[:, 0], xy[:, 1])
        return P + (wire + 0.0002 * np.sin(np.linspace(0, np.pi, len(xy))))[:, None] * n, wire
    return None


def render_thread_sample(seed: int, *, shape: str = "curved", length: float = 0.11,
                         diameter: float | None = None, distractors: bool = True, low_contrast: bool = False,
                         tissues: tuple[str, ...] | None = None, grey: bool = False,
                         camera: StereoCameraModel = DEFAULT_CAMERA) -> ThreadSample:
    """Render one stereo thread scene, deterministic in (seed, shape, length, options).

    Args:
        seed: non-negative integer (≥ ``HELD_OUT_SEED_START`` is held out from training).
        shape: ``"curved"``, ``"one_crossing"`` or ``"two_crossings"``.
        length: thread length (m), 0.05–0.20 (the issue's 0.11 and 0.19).
        diameter: thread diameter (m), 0.1–0.5 mm; drawn from 0.2–0.4 mm when None.
        distractors: add the needle / tool shaft (vessels and specular spots always exist).
        low_contrast: a training-data option: the tissue becomes a phantom of nearly the thread's
            colour (hue within about 20°, saturation within 0.15) — the rare case the segmentation
            misses; the thread's colour is drawn apart (seed only), every other draw (curve,
            surface, vessels, light, distractors) is as without it, so the masks are the same.
        tissues: kinds of :data:`TISSUES` the background may be (None: all). The kind comes from
            the same draw, so ``tissues`` holding the seed's own kind changes nothing; otherwise
            the curve, surface and masks are the seed's and the texture (and, where the fibres
            of muscle come or go, the draws after it: light, thread colour, distractors) differ.
            For training on some backgrounds and testing on unseen ones (paper 002, Table II).
        grey: grey on grey: the tissue nearly grey (saturation 0.05–0.15) and the thread grey, its
            brightness 15–35 % above or below the tissue's mean albedo (a draw of its own, seed only);
            with a small ``diameter`` (0.1–0.15 mm) the thread is 1–2 px wide and faint — at the
            image's resolution limit, where a segmentation finds it in dashes. Every other draw is
            as without it, so the masks are the same; not together with ``low_contrast``.
    """
    if shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    if not (0.05 <= float(length) <= 0.20):
        raise ValueError(f"length must be in [0.05, 0.20] m, got {length!r}")
    if diameter is not None and not (0.0001 <= diameter <= 0.0005):
        raise ValueError(f"diameter must be in [0.1, 0.5] mm (given in m), got {diameter!r}")
    tissues = check_tissues(tissues)
    if grey and low_contrast:
        raise ValueError("grey and low_contrast are two different tissue colourings: choose one")
    length = float(length)
    rng = _seed_rng(seed, shape, length)
    dia = float(diameter) if diameter is not None else float(rng.uniform(*DIAMETER_RANGE))
    surface, curve, normals, crossings = _place_curve(rng, camera, length, N_CROSSINGS[shape], dia)
    H, W = camera.height, camera.width

    # per-pixel surface points of both cameras: rays met on a 4-px grid, depth and normal
    # interpolated bilinearly (the surface's shortest wavelength, 20 mm, spans ≥ 110 px)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    xn, yn = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    g = 4
    uc, vc = np.meshgrid(np.arange(0, W + g, g, dtype=float), np.arange(0, H + g, g, dtype=float))
    xc, yc = (uc - camera.cx) / camera.fx, (vc - camera.cy) / camera.fy
    mx, my = (u / g).astype(np.float32), (v / g).astype(np.float32)
    views = []
    for right in (False, True):
        ox = camera.baseline if right else 0.0
        Zc = surface.intersect(ox, xc, yc)
        nc = surface.point_normal(ox + Zc * xc, Zc * yc)[1]
        Z = cv2.remap(Zc.astype(np.float32), mx, my, cv2.INTER_LINEAR).astype(float)
        n = cv2.remap(nc.astype(np.float32), mx, my, cv2.INTER_LINEAR).astype(float)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        P = np.stack([ox + Z * xn, Z * yn, Z], axis=-1)
        views.append((P, n, np.array([ox, 0.0, 0.0])))
    allP = np.concatenate([views[0][0].reshape(-1, 3), views[1][0].reshape(-1, 3)])
    # low contrast: the thread's colour from a draw of its own, the tissue's next to it
    thread_hsv = (_THREAD_COLOURS[int(np.random.default_rng([int(seed), 11]).integers(len(_THREAD_COLOURS)))]
                  if low_contrast else None)
    near = None if thread_hsv is None else (thread_hsv[0], thread_hsv[1])
    if grey:  # a phantom of saturation 0.05–0.15 (the `near` fold around saturation 0)
        near = (0.0, 0.0)
    tex, tissue = random_tissue_texture(rng, allP[:, 0].min() - 0.002, allP[:, 1].min() - 0.002,
                                  allP[:, 0].max() + 0.002, allP[:, 1].max() + 0.002,
                                  near=near, tissues=tissues)
    light = _Lighting(light=np.array([camera.baseline / 2 + rng.uniform(-0.004, 0.004), rng.uniform(-0.004, 0.004), 0.0]),
                      gain=rng.uniform(0.75, 1.25), ambient=rng.uniform(0.15, 0.4), shininess=rng.uniform(30, 150),
                      specular=rng.uniform(0.1, 0.5), tint=np.array([1.0, rng.uniform(0.92, 1.02), rng.uniform(0.85, 1.05)]),
                      vignette=rng.uniform(0.1, 0.45))
    z_ref = float(np.median(curve[:, 2]))
    drawn = rng.choice(_THREAD_COLOURS)              # drawn either way: the later draws stay the same
    thread_rgb = _hsv_to_rgb(*(drawn if thread_hsv is None else thread_hsv))
    thread_rgb = np.clip(thread_rgb * rng.uniform(0.8, 1.2), 0, 1)
    thread_spec = rng.uniform(0.05, 0.4)
    if grey:  # grey on grey, from a draw of its own: the later draws stay the same
        g_rng = np.random.default_rng([int(seed), 17])
        contrast = g_rng.uniform(0.15, 0.35) * g_rng.choice([-1.0, 1.0])
        thread_rgb = np.full(3, float(np.clip(tex.rgb.mean() * (1.0 + contrast), 0.02, 1.0)))

    # distractors, in the surface's lateral coordinates
    lo = allP[:, :2].min(0)
    hi = allP[:, :2].max(0)
    tubes = []  # (centreline, radius, albedo, spec, shininess)
    names = []
    if distractors and rng.random() < 0.7:
        nd = _needle(rng, surface, curve[:, :2], (lo + 0.004, hi - 0.004))
        if nd is not None:
            tubes.append((nd[0], nd[1], np.array([0.55, 0.56, 0.6]) * rng.uniform(0.7, 1.1), 1.5, 60.0))
            names.append("needle")
    shaft = None
    if distractors and rng.random() < 0.6:
        near = [cv2.dilate(_raster_tube(camera, curve, dia / 2, right).inside.astype(np.uint8),
                           np.ones((11, 11), np.uint8)) > 0 for right in (False, True)]
        for _ in range(10):
            tip_uv = rng.uniform([40, 40], [W - 40, H - 40])
            zs = surface.intersect(0.0, np.array([(tip_uv[0] - camera.cx) / camera.fx]),
                                   np.array([(tip_uv[1] - camera.cy) / camera.fy]))[0]
            tip = camera.backproject(tip_uv, zs - rng.uniform(0.006, 0.02))[0]
            ang = rng.uniform(0, 2 * np.pi)
            direction = np.array([np.cos(ang), np.sin(ang), -rng.uniform(0.3, 0.9)])
            cand = dict(tip=tip, direction=direction / np.linalg.norm(direction), radius=0.004,
                        steel=rng.uniform(0.008, 0.014))
            ms = [_raster_shaft(camera, cand, right)[0] for right in (False, True)]
            if not (ms[0] & near[0]).any() and not (ms[1] & near[1]).any() and ms[0].mean() < 0.25:
                shaft = cand
                names.append("tool_shaft")
                break

    images, masks, indices, tips = [], [], [], []
    noise_sigma = rng.uniform(1.0, 4.0) / 255
    blur_sigma = rng.uniform(0.3, 0.7)
    noise_seed = rng.integers(0, 2**63)
    for view_i, (P, n, eye) in enumerate(views):
        right = view_i == 1
        albedo, wet = tex.sample(P[..., 0], P[..., 1])
        img = _shade(P, n, eye, light, albedo, wet * light.specular, light.shininess, z_ref)
        for cl, rad, alb, spec, shin in tubes:
            img = _composite_tube(img, camera, cl, rad, alb, spec, shin, right, eye, light, z_ref)[0]
        if shaft is not None:
            img = _composite_shaft(img, camera, shaft, right, eye, light, z_ref)
        img, rast = _composite_tube(img, camera, curve, dia / 2, thread_rgb, thread_spec, 30.0, right, eye,
                                    light, z_ref)
        rr = np.hypot((u - camera.cx) / camera.width, (v - camera.cy) / camera.width)
        img = img * (1 - light.vignette * (rr / 0.6) ** 2)[..., None]
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur_sigma)
        img = img + np.random.default_rng([int(noise_seed), view_i]).normal(0, noise_sigma, img.shape)
        images.append(np.clip(np.round(img * 255), 0, 255).astype(np.uint8))
        masks.append(rast.inside)
        indices.append(np.where(rast.inside, rast.index, -1).astype(np.int32))
        tips.append(camera.project(curve[:1], right=right)[0])
    return ThreadSample(seed=int(seed), shape=shape, length=length, diameter=dia, camera=camera,
                        left=images[0], right=images[1], mask_left=masks[0], mask_right=masks[1],
                        curve=curve, normals=normals, tip_left=tips[0], tip_right=tips[1],
                        index_left=indices[0], index_right=indices[1], crossings=crossings,
                        distractors=tuple(names), tissue=tissue)


def _composite_tube(img, camera, centre, radius, albedo, spec, shininess, right, eye, light, z_ref):
    """Draw a shaded tube over ``img`` (H×W×3 float); returns the image and the raster (indices
    into ``centre``)."""
    dense, frac = _densify(centre, camera)
    rast = _raster_tube(camera, dense, radius, right)
    sel = rast.index >= 0
    if not sel.any():
        return img, rast
    idx = rast.index[sel]
    P = dense[idx]
    # cylinder normal: towards the eye, tilted across the tube by asin(d / r_px)
    t = np.gradient(dense, axis=0)[idx]
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    view = eye - P
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    side = np.cross(t, view)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
    front = np.cross(side, t)
    q = rast.across[sel][:, None]
    uvp = camera.project(P, right=right)
    ys, xs = np.nonzero(sel)
    sp = _side_px(camera, P, side, right)
    sign = np.sign((xs - uvp[:, 0]) * sp[:, 0] + (ys - uvp[:, 1]) * sp[:, 1])[:, None]
    nrm = front * np.sqrt(1 - q**2) + side * sign * q
    col = _shade(P + radius * nrm, nrm, eye, light, np.broadcast_to(albedo, P.shape), np.full(len(P), spec),
                 shininess, z_ref)
    cov = rast.coverage[sel][:, None]
    out = img.copy()
    out[sel] = out[sel] * (1 - cov) + col * cov
    frac_index = np.round(frac[rast.index]).astype(np.int32)
    rast = _TubeRaster(coverage=rast.coverage, inside=rast.inside, across=rast.across, depth=rast.depth,
                       index=np.where(sel, frac_index, -1).astype(np.int32))
    return out, rast


def _side_px(camera, P, side, right):
    return camera.project(P + 1e-4 * side, right=right) - camera.project(P, right=right)


def _raster_shaft(camera, shaft, right):
    """Per-pixel silhouette of the tool shaft (a 4 mm-radius cylinder from its tip away from the
    tissue, 0.2 m long): (mask, fraction across, axis position (m from tip))."""
    H, W = camera.height, camera.width
    a3 = shaft["tip"]
    b3 = a3 + 0.2 * shaft["direction"]
    if b3[2] < 0.005:  # clip where the shaft passes behind the lens plane
        t = (a3[2] - 0.005) / (a3[2] - b3[2])
        b3 = a3 + t * (b3 - a3)
    a, b = camera.project(np.stack([a3, b3]), right=right)
    rmax = camera.fx * shaft["radius"] / min(a3[2], b3[2]) + 2
    x0, x1 = int(np.clip(min(a[0], b[0]) - rmax, 0, W)), int(np.clip(max(a[0], b[0]) + rmax + 1, 0, W))
    y0, y1 = int(np.clip(min(a[1], b[1]) - rmax, 0, H)), int(np.clip(max(a[1], b[1]) + rmax + 1, 0, H))
    inside_full = np.zeros((H, W), bool)
    q_full = np.zeros((H, W))
    along_full = np.zeros((H, W))
    if x1 <= x0 or y1 <= y0:
        return inside_full, q_full, along_full
    u, v = np.meshgrid(np.arange(x0, x1, dtype=float), np.arange(y0, y1, dtype=float))
    ab = b - a
    t = np.clip(((u - a[0]) * ab[0] + (v - a[1]) * ab[1]) / max(ab @ ab, 1e-9), 0, 1)
    d = np.hypot(u - (a[0] + t * ab[0]), v - (a[1] + t * ab[1]))
    Zt = a3[2] + t * (b3[2] - a3[2])
    r_px = camera.fx * shaft["radius"] / Zt
    inside = d <= r_px
    inside_full[y0:y1, x0:x1] = inside
    q_full[y0:y1, x0:x1] = np.where(inside, d / r_px, 0)
    along_full[y0:y1, x0:x1] = t * np.linalg.norm(b3 - a3)
    return inside_full, q_full, along_full


def _composite_shaft(img, camera, shaft, right, eye, light, z_ref):
    inside, q, along = _raster_shaft(camera, shaft, right)
    if not inside.any():
        return img
    q = q[inside]
    steel = along[inside] < shaft["steel"]
    alb = np.where(steel[:, None], np.array([0.6, 0.6, 0.62]), np.array([0.08, 0.08, 0.09]))
    diff = alb * light.tint * (0.25 + 0.75 * np.sqrt(1 - q**2))[:, None] * light.gain
    spec = np.where(steel, 0.8, 0.25) * np.exp(-((q - 0.3) / 0.15) ** 2)
    out = img.copy()
    out[inside] = diff + spec[:, None] * light.gain
    return out


def dashed_mask(mask: np.ndarray, index: np.ndarray, curve: np.ndarray, camera: StereoCameraModel, *,
                right: bool = False, rng: np.random.Generator | int = 0, gap_px: tuple[float, float] = (2.0, 8.0),
                period_px: tuple[float, float] = (10.0, 30.0)) -> np.ndarray:
    """A ground-truth thread mask cut into dashes, as a 1–2 px thread at the image's resolution
    limit is segmented: along the thread's projected arc length (from ``index``, the curve vertex
    of each mask pixel, e.g. ``ThreadSample.index_left``), gaps of ``gap_px`` (uniform) start every
    ``period_px`` (uniform, gap included) and every mask pixel in a gap is dropped. At a crossing
    each strand is cut on its own arc length (the visible strand's pixels carry its index)."""
    mask = np.asarray(mask, dtype=bool)
    index = np.asarray(index)
    if mask.shape != index.shape:
        raise ValueError(f"mask {mask.shape} and index {index.shape} differ in shape")
    if not (0 < gap_px[0] <= gap_px[1] < period_px[0] <= period_px[1]):
        raise ValueError(f"need 0 < gap ≤ gap_max < period ≤ period_max, got gap {gap_px}, period {period_px}")
    rng = np.random.default_rng(rng)
    uv = camera.project(curve, right=right)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])
    starts, gaps, s = [], [], float(rng.uniform(0.0, period_px[1]))
    while s < arc[-1]:
        starts.append(s)
        gaps.append(float(rng.uniform(*gap_px)))
        s += float(rng.uniform(*period_px))
    starts, gaps = np.array(starts), np.array(gaps)
    out = mask.copy()
    on = mask & (index >= 0)
    a = arc[np.clip(index[on], 0, len(arc) - 1)]
    k = np.searchsorted(starts, a, side="right") - 1
    in_gap = (k >= 0) & (a - starts[np.maximum(k, 0)] < gaps[np.maximum(k, 0)])
    rr, cc = np.nonzero(on)
    out[rr[in_gap], cc[in_gap]] = False
    return out


def render_random_thread_sample(seed: int, **kwargs) -> ThreadSample:
    """A sample whose shape and length (110/190 mm) are drawn from ``seed`` as well: the mix used
    for training and evaluating the segmentation."""
    r = np.random.default_rng([int(seed), 7])
    return render_thread_sample(seed, shape=SHAPES[int(r.integers(0, 3))], length=LENGTHS[int(r.integers(0, 2))],
                                **kwargs)
