"""Visible background, the retraction metric of paper 003 §III (Fig. 12).

The paper counts the visible (green checkerboard) background pixels before and after the
retraction and compares them with an image where no tissue occludes the scene, over the whole
image and over a central region of interest: "a rectangle placed at the image centre with width
and height of half the entire frame". Here the background pixels come from the simulator's
ground-truth segmentation (anything in front of the background — flap, tool — occludes it), and
the reference is the background seen with nothing in front of it: by default every pixel of the
image (the scenes' background fills the view), or an explicit ``reference`` mask.

Paper 003's own instrument is an HSV filter counting the green pixels of a checkerboard laid on
the background (§III-A, Fig. 10b): :func:`hsv_green` is that filter on an RGB image, and
:func:`mask_agreement` says how far a measured mask agrees with a ground-truth one.

Fractions are in [0, 1]; gains are reported in percentage points by :func:`gain_points`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, kw_only=True)
class VisibleBackground:
    """Visible background as a fraction of the reference, for the whole image and the central ROI."""

    whole: float
    roi: float

    def as_dict(self, prefix: str) -> dict[str, float]:
        return {f"visible_{prefix}_whole": self.whole, f"visible_{prefix}_roi": self.roi}


def central_roi(height: int, width: int) -> tuple[slice, slice]:
    """Rows and columns of the centred rectangle of half the width and half the height."""
    if height < 2 or width < 2:
        raise ValueError(f"image too small for a central ROI: {width}×{height}")
    h2, w2 = height // 2, width // 2
    v0, u0 = (height - h2) // 2, (width - w2) // 2
    return slice(v0, v0 + h2), slice(u0, u0 + w2)


def visible_background(background: np.ndarray, reference: np.ndarray | None = None) -> VisibleBackground:
    """Fractions of the reference background that are visible, whole image and central ROI.

    background: H×W bool, pixels where the background is visible (ground truth).
    reference: H×W bool, pixels where the background is visible with no tissue in front of it
        (default: all pixels).
    """
    bg = np.asarray(background)
    if bg.ndim != 2 or bg.dtype != bool:
        raise ValueError(f"background must be an H×W bool mask, got {bg.shape} {bg.dtype}")
    ref = np.ones_like(bg) if reference is None else np.asarray(reference)
    if ref.shape != bg.shape or ref.dtype != bool:
        raise ValueError(f"reference must be an H×W bool mask like background {bg.shape}, got {ref.shape} {ref.dtype}")
    rows, cols = central_roi(*bg.shape)
    n_whole, n_roi = int(ref.sum()), int(ref[rows, cols].sum())
    if n_whole == 0 or n_roi == 0:
        raise ValueError("reference has no background pixels (in the image or in its central ROI)")
    return VisibleBackground(whole=float((bg & ref).sum()) / n_whole,
                             roi=float((bg & ref)[rows, cols].sum()) / n_roi)


def gain_points(before: VisibleBackground, after: VisibleBackground) -> dict[str, float]:
    """Gains after − before in percentage points, whole image and ROI."""
    return {"gain_whole_pp": 100.0 * (after.whole - before.whole), "gain_roi_pp": 100.0 * (after.roi - before.roi)}


#: the HSV filter's green (OpenCV's HSV: hue 0–180, saturation and value 0–255)
GREEN_HUE = (40, 85)
GREEN_MIN_SATURATION = 90
GREEN_MIN_VALUE = 35


def hsv_green(rgb: np.ndarray, hue: tuple[int, int] = GREEN_HUE, min_saturation: int = GREEN_MIN_SATURATION,
              min_value: int = GREEN_MIN_VALUE) -> np.ndarray:
    """Paper 003 §III-A: the pixels an HSV filter counts as the checkerboard's green (H×W bool) in
    an H×W×3 uint8 RGB image: hue within ``hue``, saturation ≥ ``min_saturation``, value ≥ ``min_value``."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"hsv_green needs an H×W×3 uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    lo = np.array([hue[0], min_saturation, min_value], np.uint8)
    hi = np.array([hue[1], 255, 255], np.uint8)
    return cv2.inRange(hsv, lo, hi) > 0


def mask_agreement(measured: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """How far a measured mask agrees with the ground truth (both H×W bool): ``iou`` (|A∩B| / |A∪B|,
    1 when both are empty) and ``pixel_agreement`` (the fraction of pixels where they agree)."""
    a, b = np.asarray(measured), np.asarray(truth)
    if a.shape != b.shape or a.dtype != bool or b.dtype != bool or a.ndim != 2:
        raise ValueError(f"mask_agreement needs two H×W bool masks of one shape, got {a.shape} {a.dtype}, "
                         f"{b.shape} {b.dtype}")
    union = int((a | b).sum())
    return {"iou": float((a & b).sum()) / union if union else 1.0, "pixel_agreement": float((a == b).mean())}
