"""Procedural textures (numpy + OpenCV), generated from a seed: nothing is downloaded.

Both textures carry detail down to about one image pixel at working distance (0.15–0.3 mm per
texel), so that semi-global matching finds a disparity on the flap and on the background.

* :func:`tissue_texture` — the flap: a base colour modulated by multi-octave value noise
  (mottling), fine speckle and a few faint capillaries.
* :func:`background_texture` — a laparoscopic-looking field: red/pink parenchyma with value
  noise, yellow fat patches (thresholded low-frequency noise) and a branching vessel tree drawn
  as random walks with tapering width.
* :func:`checkerboard_overlay` — paper 003 Fig. 10b: a green checkerboard superimposed on the
  background, whose green squares its HSV filter counts (the squares keep the texture's
  brightness variation, so stereo matching still finds a disparity on them).
"""

from __future__ import annotations

import cv2
import numpy as np


def value_noise(rng: np.random.Generator, size: int, octaves: int = 7, persistence: float = 0.6,
                base_cells: int = 4) -> np.ndarray:
    """size×size float32 fractal value noise in [−1, 1] (bicubic-upsampled random grids)."""
    out = np.zeros((size, size), np.float32)
    amp, total, cells = 1.0, 0.0, base_cells
    for _ in range(octaves):
        grid = rng.standard_normal((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
        cells = min(cells * 2, size)
    out /= total
    return np.clip(out / (3 * out.std() + 1e-9), -1.0, 1.0)


def _draw_vessels(img: np.ndarray, rng: np.random.Generator, count: int, rgb, width_px: float,
                  alpha: float) -> None:
    size = img.shape[0]
    layer = img.copy()
    for _ in range(count):
        stack = [(rng.uniform(0, size, 2), rng.uniform(-np.pi, np.pi), width_px * rng.uniform(0.6, 1.4), 0)]
        while stack:
            p, heading, w, depth = stack.pop()
            pts = [p.copy()]
            for _ in range(int(rng.integers(20, 60))):
                heading += rng.normal(0, 0.18)
                p = p + 4.0 * np.array([np.cos(heading), np.sin(heading)])
                pts.append(p.copy())
                if depth < 3 and rng.random() < 0.04:
                    stack.append((p.copy(), heading + rng.choice([-1, 1]) * rng.uniform(0.4, 1.0), w * 0.65, depth + 1))
            poly = np.round(np.array(pts) * 16).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(layer, [poly], False, tuple(float(c) for c in rgb), max(1, int(round(w))),
                          lineType=cv2.LINE_AA, shift=4)
    img[:] = (1 - alpha) * img + alpha * layer


def tissue_texture(seed: int, rgb, size: int = 512) -> np.ndarray:
    """size×size×3 uint8 RGB tissue texture around the base colour ``rgb``."""
    rng = np.random.default_rng(seed)
    base = np.asarray(rgb, np.float32)
    mottle = value_noise(rng, size, octaves=5, persistence=0.55, base_cells=3)
    fine = value_noise(rng, size, octaves=3, persistence=0.7, base_cells=size // 8)
    speck = rng.standard_normal((size, size)).astype(np.float32)
    shade = 1.0 + 0.16 * mottle + 0.12 * fine + 0.07 * speck
    img = base[None, None, :] * shade[..., None]
    hue = value_noise(rng, size, octaves=3, base_cells=2)
    img[..., 1] += 12.0 * hue
    img[..., 2] += 8.0 * hue
    _draw_vessels(img, rng, count=4, rgb=base * np.array([0.75, 0.45, 0.45]), width_px=1.5, alpha=0.35)
    return np.clip(img, 0, 255).astype(np.uint8)


def background_texture(seed: int, rgb, size: int = 1024, vessels: int = 14, fat: float = 0.25) -> np.ndarray:
    """size×size×3 uint8 RGB laparoscopic background around the base colour ``rgb``."""
    rng = np.random.default_rng(seed)
    base = np.asarray(rgb, np.float32)
    coarse = value_noise(rng, size, octaves=6, persistence=0.6, base_cells=4)
    fine = value_noise(rng, size, octaves=3, persistence=0.7, base_cells=size // 8)
    speck = rng.standard_normal((size, size)).astype(np.float32)
    img = base[None, None, :] * (1.0 + 0.22 * coarse + 0.14 * fine + 0.08 * speck)[..., None]
    if fat > 0:
        f = value_noise(rng, size, octaves=4, persistence=0.5, base_cells=3)
        thr = np.quantile(f, 1.0 - fat)
        m = cv2.GaussianBlur(np.clip((f - thr) * 8, 0, 1).astype(np.float32), (0, 0), 3)
        fat_rgb = np.array([225, 190, 110], np.float32) * (1.0 + 0.12 * fine + 0.06 * speck)[..., None]
        img = img * (1 - m[..., None]) + fat_rgb * m[..., None]
    _draw_vessels(img, rng, count=vessels, rgb=(110, 20, 35), width_px=size / 180, alpha=0.75)
    _draw_vessels(img, rng, count=vessels // 2, rgb=(90, 40, 90), width_px=size / 260, alpha=0.5)
    return np.clip(img, 0, 255).astype(np.uint8)


#: the checkerboard's green (RGB at the texture's mean brightness)
CHECKER_GREEN = (40, 185, 70)


def checkerboard_overlay(img: np.ndarray, squares: int, rgb=CHECKER_GREEN) -> np.ndarray:
    """``img`` (size×size×3 uint8) with every other square of a ``squares``×``squares`` board made
    green: square (i, j) (column i, row j from the texture's first corner) is green when i + j is
    even; a green pixel is ``rgb`` scaled by the pixel's brightness relative to the image mean."""
    if img.ndim != 3 or img.shape[0] != img.shape[1] or img.shape[2] != 3:
        raise ValueError(f"checkerboard_overlay needs a square H×W×3 texture, got {img.shape}")
    if squares < 1:
        raise ValueError(f"squares must be ≥ 1, got {squares}")
    size = img.shape[0]
    idx = np.minimum((np.arange(size) * squares) // size, squares - 1)
    green = (idx[:, None] + idx[None, :]) % 2 == 0
    grey = img.astype(np.float32).mean(axis=2)
    shade = grey / max(float(grey.mean()), 1.0)
    out = img.astype(np.float32)
    out[green] = np.asarray(rgb, np.float32)[None, :] * shade[green][:, None]
    return np.clip(out, 0, 255).astype(np.uint8)


def checker_green_at(xy: np.ndarray, size: float, squares: int) -> np.ndarray:
    """Ground truth of :func:`checkerboard_overlay` on the background plane: whether the points
    ``xy`` (N×2, m, world frame; the plane is ``size`` m square, centred at the origin) lie on a
    green square. With an odd ``squares`` the answer is the same for any flip of the texture's axes."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    k = np.floor((xy + size / 2) / size * squares).astype(np.int64)
    inside = np.all((k >= 0) & (k < squares), axis=1)
    return inside & ((k[:, 0] + k[:, 1]) % 2 == 0)


def checkerboard_truth(frame, size: float, squares: int) -> np.ndarray:
    """Ground truth of the green squares seen in a rendered frame (H×W bool): pixels whose
    segmentation is the background and whose ray meets the background plane z = 0 (world) on a
    green square of :func:`checker_green_at`."""
    cam = frame.camera
    h, w = cam.height, cam.width
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    T = np.asarray(frame.T_world_cam, dtype=float)
    d = rays @ T[:3, :3].T
    o = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[:, 2]
    xy = o[None, :2] + t[:, None] * d[:, :2]
    green = checker_green_at(np.where(np.isfinite(xy), xy, 1e9), size, squares) & (t > 0)
    return green.reshape(h, w) & frame.mask("background")
