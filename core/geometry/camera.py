"""The rectified stereo pinhole camera and the stereo frame it produces.

Camera frames follow OpenCV: +z forward, +x right, +y down; pixels (u, v) with u to the right.
The right camera sits at +``baseline`` along the left camera's x axis, so a point at depth Z has
disparity d = u_left − u_right = fx·b / Z (paper 003: Z = f_c·b / d).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True, kw_only=True)
class StereoCameraModel:
    """Intrinsics of a rectified stereo pair (pixels) and its baseline (m)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float

    @property
    def K(self) -> np.ndarray:
        """3×3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def P_left(self) -> np.ndarray:
        """3×4 projection matrix of the left camera (its own frame is the reference)."""
        return self.K @ np.hstack([np.eye(3), np.zeros((3, 1))])

    @property
    def P_right(self) -> np.ndarray:
        """3×4 projection matrix of the right camera, expressed in the left camera frame."""
        return self.K @ np.hstack([np.eye(3), np.array([[-self.baseline], [0.0], [0.0]])])

    def project(self, points_cam: np.ndarray, right: bool = False) -> np.ndarray:
        """N×3 points in the left camera frame (m) → N×2 pixels (u, v) in the left/right image."""
        P = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        x = P[:, 0] - (self.baseline if right else 0.0)
        return np.stack([self.fx * x / P[:, 2] + self.cx, self.fy * P[:, 1] / P[:, 2] + self.cy], axis=1)

    def backproject(self, uv: np.ndarray, Z: np.ndarray | float) -> np.ndarray:
        """Pixels (u, v) in the left image and depths Z (m) → N×3 points in the left camera frame."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        Z = np.broadcast_to(np.asarray(Z, dtype=float), (uv.shape[0],))
        X = (uv[:, 0] - self.cx) * Z / self.fx
        Y = (uv[:, 1] - self.cy) * Z / self.fy
        return np.stack([X, Y, Z], axis=1)

    def depth_from_disparity(self, d: np.ndarray | float) -> np.ndarray:
        """Z = fx·b / d (m); non-positive disparities give NaN."""
        d = np.asarray(d, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(d > 0, self.fx * self.baseline / d, np.nan)

    def disparity_from_depth(self, Z: np.ndarray | float) -> np.ndarray:
        """d = fx·b / Z (px)."""
        return self.fx * self.baseline / np.asarray(Z, dtype=float)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("width", "height", "fx", "fy", "cx", "cy", "baseline")}


@dataclass(frozen=True, kw_only=True)
class StereoFrame:
    """One rectified stereo capture.

    ``left``/``right`` are H×W×3 uint8 RGB (``right`` is None in a display-only frame: the live
    image while a step moves, :meth:`core.sim.render.StereoRenderer.render_left`). ``depth`` (m, left camera, z-depth) and
    ``segmentation`` (H×W int32 body/label ids) are simulator ground truth, for metrics and
    training only: perception must never read them. ``labels`` maps names (``"flap"``,
    ``"background"``, ``"tool"``, …) to the ids used in ``segmentation``.
    """

    left: np.ndarray
    right: np.ndarray | None
    camera: StereoCameraModel
    T_world_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    t: float = 0.0
    depth: np.ndarray | None = None
    segmentation: np.ndarray | None = None
    labels: dict[str, int] = field(default_factory=dict)

    def mask(self, label: str) -> np.ndarray:
        """Ground-truth boolean mask of a labelled thing in the left image."""
        if self.segmentation is None or label not in self.labels:
            raise KeyError(f"frame has no ground-truth segmentation for {label!r}")
        return self.segmentation == self.labels[label]


def triangulate(camera: StereoCameraModel, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """N×3 points (m, left camera frame) from N paired pixels (``cv2.triangulatePoints``); a pair
    that meets at infinity or behind the camera gives a row of NaN."""
    L = np.asarray(uv_left, dtype=float).reshape(-1, 2)
    R = np.asarray(uv_right, dtype=float).reshape(-1, 2)
    if len(L) != len(R):
        raise ValueError(f"need as many left as right pixels, got {len(L)} and {len(R)}")
    if len(L) == 0:
        return np.zeros((0, 3))
    Xh = cv2.triangulatePoints(camera.P_left, camera.P_right, np.ascontiguousarray(L.T), np.ascontiguousarray(R.T))
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (Xh[:3] / Xh[3]).T
    X[~np.isfinite(X).all(axis=1) | (X[:, 2] <= 0)] = np.nan
    return X
