"""Coloured markers in a rectified stereo pair (paper 001 §II-E): HSV segmentation, contour
centroids, left/right pairing and triangulation with OpenCV.

The paper: "color segmentation filters in HSV … the contours of markers are obtained, and the
centers of the contours are selected as the pixel positions of the markers. The corresponding
markers in the left and the right images are paired and … triangulated." Images are H×W×3 uint8
RGB; hue follows OpenCV (0–180); points are in the left camera frame (m).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from core.geometry.camera import StereoCameraModel, triangulate


@dataclass(frozen=True, kw_only=True)
class HSVRange:
    """A colour class: hue in [h_lo, h_hi] (OpenCV units, wraps through 0 when h_lo > h_hi),
    saturation ≥ s_min, value in [v_min, v_max]."""

    h_lo: int
    h_hi: int
    s_min: int
    v_min: int
    v_max: int = 255


#: the marker colours of the needle grasper and the tissue phantom
GREEN = HSVRange(h_lo=45, h_hi=80, s_min=110, v_min=70)
BLUE = HSVRange(h_lo=100, h_hi=130, s_min=110, v_min=70)
YELLOW = HSVRange(h_lo=20, h_hi=38, s_min=110, v_min=110)
RED = HSVRange(h_lo=172, h_hi=8, s_min=150, v_min=140)
WOUND = HSVRange(h_lo=165, h_hi=12, s_min=100, v_min=20, v_max=120)


@dataclass(frozen=True, kw_only=True)
class Blobs:
    """Contour centroids (N×2 pixels, u right, v down) and contour areas (px²) in one image."""

    uv: np.ndarray
    area: np.ndarray


@dataclass(frozen=True, kw_only=True)
class StereoPoints:
    """Paired blob centroids in both images and their triangulated 3-D points (left camera, m)."""

    uv_left: np.ndarray
    uv_right: np.ndarray
    points: np.ndarray


def to_hsv(rgb: np.ndarray) -> np.ndarray:
    """H×W×3 uint8 RGB → HSV (OpenCV: H in 0–180, S and V in 0–255)."""
    return cv2.cvtColor(_rgb(rgb), cv2.COLOR_RGB2HSV)


def segment(hsv: np.ndarray, colour: HSVRange) -> np.ndarray:
    """Boolean H×W mask of the pixels of one colour class in an HSV image (:func:`to_hsv`)."""
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    hue = (h >= colour.h_lo) & (h <= colour.h_hi) if colour.h_lo <= colour.h_hi else (h >= colour.h_lo) | (h <= colour.h_hi)
    return hue & (s >= colour.s_min) & (v >= colour.v_min) & (v <= colour.v_max)


def blob_centroids(mask: np.ndarray, min_area: float = 4.0, rgb: np.ndarray | None = None) -> Blobs:
    """Centres of the external contours of a mask (``cv2.findContours``), largest first;
    contours smaller than ``min_area`` px² are dropped as noise.

    Without ``rgb`` the centre is the contour's own centroid (``cv2.moments``), which the pixel
    grid quantises by up to a few tenths of a pixel on 2 mm markers. With ``rgb`` it is refined
    to the coverage-weighted centroid around the contour (:func:`coverage_centroid`).
    """
    mask = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    uv, area = [], []
    for c in contours:
        m = cv2.moments(c)
        if m["m00"] >= min_area:
            centre = (m["m10"] / m["m00"], m["m01"] / m["m00"])
            if rgb is not None:
                centre = coverage_centroid(rgb, c, centre)
            uv.append(centre)
            area.append(m["m00"])
    order = np.argsort(area)[::-1]
    return Blobs(uv=np.asarray(uv, dtype=float).reshape(-1, 2)[order], area=np.asarray(area, dtype=float)[order])


def coverage_centroid(rgb: np.ndarray, contour: np.ndarray, fallback: tuple[float, float], pad: int = 6
                      ) -> tuple[float, float]:
    """Sub-pixel centre of one blob: every pixel near the contour is unmixed into its coverage
    α = (c − c_bg)·(c_fg − c_bg)/‖c_fg − c_bg‖² (c_fg: median colour inside the eroded blob,
    c_bg: median colour of the surrounding ring), and the α-weighted centroid is returned."""
    H, W = rgb.shape[:2]
    x, y, w, h = cv2.boundingRect(contour)
    x0, y0, x1, y1 = max(x - pad, 0), max(y - pad, 0), min(x + w + pad, W), min(y + h + pad, H)
    inside = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.drawContours(inside, [contour], -1, 1, thickness=-1, offset=(-x0, -y0))
    core = cv2.erode(inside, np.ones((3, 3), np.uint8))
    near = cv2.dilate(inside, np.ones((5, 5), np.uint8))
    ring = cv2.dilate(inside, np.ones((9, 9), np.uint8)) - near
    roi = rgb[y0:y1, x0:x1].astype(np.float32)
    if core.sum() == 0:
        core = inside
    if ring.sum() < 4:
        return fallback
    c_fg, c_bg = np.median(roi[core > 0], axis=0), np.median(roi[ring > 0], axis=0)
    d = c_fg - c_bg
    if d @ d < 100.0:  # less than 10 grey levels of contrast: nothing to unmix
        return fallback
    alpha = np.clip(((roi - c_bg) @ d) / (d @ d), 0.0, 1.0) * near
    total = alpha.sum()
    if total <= 0:
        return fallback
    vs, us = np.mgrid[y0:y1, x0:x1]
    return float((alpha * us).sum() / total), float((alpha * vs).sum() / total)


def pair_stereo(uv_left: np.ndarray, uv_right: np.ndarray, camera: StereoCameraModel,
                max_dv: float = 3.0, depth_range: tuple[float, float] = (0.03, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Pair left and right centroids of one colour class (rectified pair: same row, d > 0).

    Candidates must lie within ``max_dv`` px of the same row and have a disparity that puts
    them inside ``depth_range`` (m). Among those, the assignment minimising
    ``|Δv| + |d − d̃|/10`` (d̃: median candidate disparity; it separates points on the same row)
    is found with the Hungarian method. Returns index arrays into the left and right sets.
    """
    L, R = np.asarray(uv_left, dtype=float).reshape(-1, 2), np.asarray(uv_right, dtype=float).reshape(-1, 2)
    if len(L) == 0 or len(R) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    dv = np.abs(L[:, None, 1] - R[None, :, 1])
    d = L[:, None, 0] - R[None, :, 0]
    d_min, d_max = camera.disparity_from_depth(depth_range[1]), camera.disparity_from_depth(depth_range[0])
    ok = (dv <= max_dv) & (d >= d_min) & (d <= d_max)
    if not ok.any():
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    d_med = float(np.median(d[ok]))
    big = 1e6
    cost = np.where(ok, dv + np.abs(d - d_med) / 10.0, big)
    il, ir = linear_sum_assignment(cost)
    keep = cost[il, ir] < big
    return il[keep], ir[keep]


def stereo_points(hsv_left: np.ndarray, hsv_right: np.ndarray, camera: StereoCameraModel, colour: HSVRange,
                  min_area: float = 4.0, max_dv: float = 3.0, rgb: tuple[np.ndarray, np.ndarray] | None = None
                  ) -> StereoPoints:
    """Segment one colour in both HSV images, pair the centroids and triangulate them.

    ``rgb`` = (left, right) RGB images refines every centroid to sub-pixel (coverage-weighted).
    """
    rl, rr = (None, None) if rgb is None else rgb
    bl = blob_centroids(segment(hsv_left, colour), min_area, rl)
    br = blob_centroids(segment(hsv_right, colour), min_area, rr)
    il, ir = pair_stereo(bl.uv, br.uv, camera, max_dv=max_dv)
    uv_l, uv_r = bl.uv[il], br.uv[ir]
    return StereoPoints(uv_left=uv_l, uv_right=uv_r, points=triangulate(camera, uv_l, uv_r))


def _rgb(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"images must be H×W×3 uint8 RGB, got {img.shape} {img.dtype}")
    return img
