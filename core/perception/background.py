"""The background behind a flap as a plane in the image (paper 003's bench: a flap on a flat
printed background), from the stereo disparity: where the tool meets the background, and how far
a candidate flap stands out of it.

A plane in front of a rectified stereo camera has a disparity affine in the pixel coordinates
(d = f·b/Z, and 1/Z is affine in u, v over a plane), so a tilted background is three numbers that
can be evaluated anywhere — under the flap too.
"""

from __future__ import annotations

import numpy as np


def background_plane(disparity: np.ndarray, background: np.ndarray, step: int = 4, rounds: int = 3,
                     trim: float = 2.5, min_pixels: int = 200) -> np.ndarray | None:
    """The background's disparity as a plane in the image, d(u, v) = a·u + b·v + c (px), or None.

    Least squares on the valid disparities of ``background`` pixels (every ``step``-th row and
    column), refitted ``rounds`` times without the residuals beyond ``trim`` robust σ
    (1.4826·MAD); None with fewer than ``min_pixels`` samples.
    """
    d = np.asarray(disparity, dtype=float)[::step, ::step]
    m = np.asarray(background, dtype=bool)[::step, ::step] & np.isfinite(d) & (d > 0)
    vv, uu = np.nonzero(m)
    if uu.size < min_pixels:
        return None
    A = np.column_stack([uu * step, vv * step, np.ones(uu.size)]).astype(float)
    y = d[vv, uu]
    keep = np.ones(uu.size, dtype=bool)
    coef = None
    for _ in range(rounds):
        if keep.sum() < min_pixels:
            break
        coef = np.linalg.lstsq(A[keep], y[keep], rcond=None)[0]
        r = y - A @ coef
        sigma = 1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep])))) + 1e-6
        keep = np.abs(r) <= trim * sigma
    return coef


def plane_disparity(coef: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Disparity (px) of the plane ``coef`` = (a, b, c) of :func:`background_plane` at pixels ``uv`` (N×2)."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    return coef[0] * uv[:, 0] + coef[1] * uv[:, 1] + coef[2]
