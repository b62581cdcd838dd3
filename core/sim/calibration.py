"""Calibration error as on the real robot (paper 002 §III-E, Table IV: E3).

On the dVRK the grasp point computed from the stereo images misses the true one by E3 = 1–12 mm
(mean 7.2 mm, 26.5 % of the 49 grasps above 10 mm), mostly in depth ("larger errors may happen
in the suture's depth estimation, which results from the short baseline"): the hand-eye
calibration ʳT_c (Tsai's method on stereo-triangulated tool positions) inherits the stereo
depth error, and the camera model has its own. The simulated rig reproduces both
(:class:`~core.sim.scenes.CalibrationSpec`, a scene setting, drawn once per trial from the
World's seed):

* hand-eye: ``T_cam_base_estimate = Δ·T_cam_base_true`` with Δ = (R(ω), t) in the camera frame:
  t_z (the optical axis) of magnitude U(``depth_mm``) and random sign, t_x, t_y ~ N(0,
  ``lateral_mm``), ω ~ N(0, ``rotation_deg``) per axis;
* stereo: the model the perception triangulates with has fx, fy scaled by (1 + ε_f), ε_f ~
  N(0, ``focal_rel``) (depth only: Z' = (1 + ε_f)·Z, X and Y unchanged), cx, cy shifted by
  N(0, ``principal_px``) and the baseline scaled by (1 + ε_b), ε_b ~ N(0, ``baseline_rel``);
  the renderer keeps the true model.

A target X̂ planned in the camera frame goes to ʳT_c,est·X̂ = ʳT_c·Δ⁻¹·X̂ while the truth is at
ʳT_c·X, so

    E3 = ‖Δ⁻¹·X̂ − X‖                                                                      (1)

(rigid maps keep norms). :func:`perfect_perception_e3` evaluates (1) for a perfect perception:
X̂ is the true grasp point projected by the true camera and triangulated with the perceived
model. The default setting gives, over the sampled thread scenes' seeds 0–199, the figures of
:func:`e3_statistics` (see the module's test and the issue note).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry.camera import StereoCameraModel
from core.geometry.se3 import inv_T, make_T, transform_points
from core.sim.scenes import CalibrationSpec, SceneSpec

#: paper 002 Table IV: E3 of the 49 successful grasps (mm): mean, share above 10 mm
PAPER_E3_MEAN_MM = 7.22
PAPER_E3_SHARE_ABOVE_10MM = 13 / 49


@dataclass(frozen=True, kw_only=True)
class CalibrationError:
    """One trial's drawn calibration error (SI units)."""

    delta: np.ndarray            # Δ, 4×4: T_cam_base_estimate = Δ·T_cam_base_true
    focal_scale: float           # perceived fx, fy = true·focal_scale
    principal_shift: np.ndarray  # perceived (cx, cy) − true (px)
    baseline_scale: float        # perceived baseline = true·baseline_scale

    def perceived_camera(self, true: StereoCameraModel) -> StereoCameraModel:
        return StereoCameraModel(width=true.width, height=true.height, fx=true.fx * self.focal_scale,
                                 fy=true.fy * self.focal_scale, cx=true.cx + float(self.principal_shift[0]),
                                 cy=true.cy + float(self.principal_shift[1]),
                                 baseline=true.baseline * self.baseline_scale)


def _truncated_normal(rng: np.random.Generator, sigma: float, k: float, n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        x = rng.standard_normal()
        while abs(x) > k:
            x = rng.standard_normal()
        out[i] = x
    return out * sigma


def draw_calibration_error(spec: SceneSpec | CalibrationSpec, trial: int | None = None) -> CalibrationError:
    """The error of one trial: from ``spec.calibration`` (or a CalibrationSpec) and the trial
    seed (``trial``, else the spec's ``calibration.trial``, else 0)."""
    cal = spec.calibration if isinstance(spec, SceneSpec) else spec
    if not isinstance(cal, CalibrationSpec):
        raise ValueError("draw_calibration_error needs a scene with a calibration section or a CalibrationSpec")
    seed = trial if trial is not None else (cal.trial if cal.trial is not None else 0)
    rng = np.random.default_rng([int(seed) & 0x7FFFFFFF, 0xE3])
    k = cal.truncate
    depth = rng.uniform(*cal.depth_mm) * rng.choice([-1.0, 1.0])
    lateral = _truncated_normal(rng, cal.lateral_mm, k, 2)
    rot = np.radians(_truncated_normal(rng, cal.rotation_deg, k, 3))
    focal = 1.0 + float(_truncated_normal(rng, cal.focal_rel, k, 1)[0])
    principal = _truncated_normal(rng, cal.principal_px, k, 2)
    baseline = 1.0 + float(_truncated_normal(rng, cal.baseline_rel, k, 1)[0])
    t = np.array([lateral[0], lateral[1], depth]) * 1e-3
    return CalibrationError(delta=make_T(Rotation.from_rotvec(rot).as_matrix(), t), focal_scale=focal,
                            principal_shift=principal, baseline_scale=baseline)


def perceived_point(X_cam: np.ndarray, true: StereoCameraModel, perceived: StereoCameraModel) -> np.ndarray:
    """Where a perfect stereo perception puts the points X (N×3, true camera frame): their true
    projections triangulated with the perceived model (Z = f·b/d, X = (u − cx)·Z/f, …)."""
    X = np.asarray(X_cam, dtype=float).reshape(-1, 3)
    ul, ur = true.project(X), true.project(X, right=True)
    d = ul[:, 0] - ur[:, 0]
    Z = perceived.fx * perceived.baseline / d
    return np.stack([(ul[:, 0] - perceived.cx) * Z / perceived.fx, (ul[:, 1] - perceived.cy) * Z / perceived.fy, Z],
                    axis=1)


def grasp_point_error(err: CalibrationError, X_true_cam: np.ndarray, X_planned_cam: np.ndarray) -> float:
    """E3 (eq. 1, m): the distance between where the robot goes for the planned point and the truth."""
    return float(np.linalg.norm(transform_points(inv_T(err.delta), np.asarray(X_planned_cam, float).reshape(1, 3))[0]
                                - np.asarray(X_true_cam, float).reshape(3)))


def true_grasp_point_cam(spec: SceneSpec, distance: float = 0.025) -> np.ndarray:
    """The thread's point ``distance`` along it from the cut tip, at rest, in the true camera
    frame (m) — the scene as built (a World gives the same from its body's state)."""
    from core.sim.thread_body import thread_rest_points

    if spec.thread is None:
        raise ValueError(f"scene {spec.name!r} has no thread")
    P = transform_points(inv_T(spec.T_world_cam()), thread_rest_points(spec.thread, spec.tissue))
    return point_along(P, distance)


def point_along(points: np.ndarray, distance: float) -> np.ndarray:
    """The point at arc length ``distance`` along a polyline (N×3)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if not 0 <= distance <= s[-1]:
        raise ValueError(f"distance {distance!r} m is outside the polyline (length {s[-1]:.4f} m)")
    return np.array([np.interp(distance, s, points[:, k]) for k in range(3)])


def perfect_perception_e3(spec: SceneSpec, trial: int, distance: float = 0.025) -> float:
    """E3 (m) that a perfect perception would give in a thread scene for one trial: the true
    grasp point through the perceived camera model and the estimated hand-eye vs the truth."""
    from core.sim.render import camera_model

    if spec.calibration is None:
        raise ValueError(f"scene {spec.name!r} has no calibration error model")
    err = draw_calibration_error(spec, trial)
    true = camera_model(spec)
    X = true_grasp_point_cam(spec, distance)
    return grasp_point_error(err, X, perceived_point(X, true, err.perceived_camera(true))[0])


def e3_statistics(seeds, distance: float = 0.025) -> dict:
    """E3 of a perfect perception over sampled thread scenes (scene and trial from each seed):
    ``{"n", "mean_mm", "median_mm", "sd_mm", "share_above_10mm", "max_mm", "values_mm"}``."""
    from core.sim.thread_scenes import sample_thread_scene

    v = np.array([perfect_perception_e3(sample_thread_scene(int(s)), int(s), distance) for s in seeds]) * 1e3
    return {"n": int(v.size), "mean_mm": float(v.mean()), "median_mm": float(np.median(v)), "sd_mm": float(v.std()),
            "share_above_10mm": float((v > 10).mean()), "max_mm": float(v.max()), "values_mm": v.tolist()}


__all__ = ["CalibrationError", "draw_calibration_error", "perceived_point", "grasp_point_error",
           "true_grasp_point_cam", "point_along", "perfect_perception_e3", "e3_statistics",
           "PAPER_E3_MEAN_MM", "PAPER_E3_SHARE_ABOVE_10MM"]
