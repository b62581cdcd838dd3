"""Retraction planning of paper 003 (§II-E, Alg. 1, Figs. 7–8): flap mask + disparity → plan.

Features on the flap mask (left image, pixels (u, v)), Alg. 1 lines 3–5:

- CT, the centroid of the flap pixels; CB, the centroid of the background (non-flap) pixels;
- GP, the grasping point: where the line CT–CB crosses the flap's border (sub-pixel, found by
  marching from CT toward CB; the last flap→background crossing before CB).

3D, Alg. 1 line 6 (``get3DProjection``): Z = f·b / d (paper 003 §II-E; f in px, b in m, d in px)
with d the median valid disparity in a small window around the point, taken over pixels of the
point's own class (flap pixels for CT and GP, background pixels for CB), and X = (u − c_x)·Z/f_x,
Y = (v − c_y)·Z/f_y in the left camera frame (OpenCV axes, Fig. 7: X, Y parallel to the image,
Z the distance along the view).

Approach, Alg. 1 lines 7–13 and the list after Fig. 8:

- the tool's image position is the point 25 % of the way from GP toward CB — on the background
  side, just past the flap border;
- its height: the paper says both "Z = getQuote(CT)·1.1" (Alg. 1 line 8) and "0.9 times the
  distance between z_CT and the camera" (text). Z grows away from the camera (Fig. 7), so 1.1·Z_CT
  would lie beyond the flap surface, inside the tissue; the physically sensible reading is the
  text's: **Z_approach = 0.9 · Z_CT**, a little above the flap on the camera's side, "in such a way
  that it avoids contact with the tissue";
- the tool is aligned with the camera's z axis (instruments "approach the surgical area following
  the direction of the endoscopic view"), opens its jaws, and descends along z to the background
  depth ("Z = getQuote(CB)"), keeping X, Y. ``background_clearance`` (default 1 mm) keeps the
  tool's end that much above the estimated background (at Z ≈ 0.1 m one pixel of disparity is
  ≈ 2.3 mm): a tool commanded into the background would press on it instead of pushing the flap.
  The background's depth is read where the tool is, not at CB: the background's disparity is
  fitted as a plane in the image (:func:`core.perception.background.background_plane`; a plane's
  disparity is affine in u, v) and evaluated below the approach point and below the final
  position. With the camera looking square at the background (paper 003's bench) this is Z_CB
  everywhere; with a tilted view the depth at CB can lie millimetres below the background under
  the tool, and the tool would be sent into it. Without a usable fit, Z_CB.

Retraction direction (our decision where the paper is ambiguous): the tool starts on the
background side just past the flap border (between GP and CB) at background depth and moves along
the CT–CB line **in the direction CB → CT**, toward the flap and the image border, pushing the
flap's edge out of the centre — "the retraction is performed within the visible area by moving the
tissue towards the border of the image". The motion stays in the plane Z = Z_contact (the camera's
X–Y plane, Alg. 1 line 15 ``moveAlong(slope)``), where a straight 3D line images as the straight
pixel line of the same direction. The final position is where that line meets the image bounds
cropped by ``crop`` (5 % of the width/height on every side, §II "the boundaries correspond to the
full-size image cropped by 5 %"), projected at the background's depth there — less ``calibration_margin``
(3 mm at the tool's depth, ≈ 26 px at 0.1 m): the robot moves through an *estimated* hand-eye
transform, and the tool must stay inside the cropped bounds even where the estimate is off. (Alg. 1 line 14's
``toolVisible() ∨ commandPressed()`` reads as a garbled ∧: the motion runs while the pedal is held
and the tool is inside the bounds.) The line runs from the contact point to the final position,
both at the background's depth less the clearance: in the camera's X–Y plane when the background
faces the camera, along the background when it is tilted.

No flap pixels → :class:`NoPlan` with "no tissue flap detected" (Alg. 1 line 1). A plan is a frozen
:class:`RetractionPlan` whose ``digest`` hashes its numbers: an acknowledgement must name it.

Which arm (issue 16): on a rig with two PSMs :func:`with_arm` adds the choice of
:func:`core.planning.retraction_arms.choose_arm` — the arm whose instrument, projected at the
planned final pose, leaves the most background and ROI visible — to the plan (``arm``,
``arm_choice``, in the digest and the view).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import cv2
import numpy as np

from core.geometry.camera import StereoCameraModel
from core.geometry.se3 import make_T
from core.perception.background import background_plane, plane_disparity

NO_FLAP_MESSAGE = "no tissue flap detected"


@dataclass(frozen=True, kw_only=True)
class RetractionConfig:
    """Planner settings (paper 003 §II-E). Lengths in metres, windows in pixels.

    approach_fraction: the tool's image position, as a fraction of GP→CB (0.25).
    approach_depth_factor: Z_approach = factor · Z_CT (0.9: above the flap, camera side).
    crop: margin of the allowed image region on each side, as a fraction of width/height (0.05).
    background_clearance: the contact point sits this far above the background depth (m).
    calibration_margin: the retraction ends this far (m, at the tool's depth) inside the cropped
        bounds, so that a tool off its plan by up to the hand-eye calibration error (dVRK: 2–3 mm)
        still never leaves them.
    depth_window: half-size (px) of the window whose median disparity gives a point's depth.
    border_step: sampling step (px) of the march from CT toward CB that finds GP.
    edit_border_px: a grasping point the surgeon moved must lie this close to the flap's border (px);
        it is placed on the border pixel nearest to it.
    edit_max_turn: a retraction direction the surgeon turned must stay within this angle of CB → CT
        (rad; 90°: it still pushes the flap toward the border, not over the background).
    """

    approach_fraction: float = 0.25
    approach_depth_factor: float = 0.9
    crop: float = 0.05
    background_clearance: float = 0.001
    calibration_margin: float = 0.003
    depth_window: int = 7
    border_step: float = 0.25
    edit_border_px: float = 10.0
    edit_max_turn: float = np.pi / 2

    def __post_init__(self) -> None:
        if not 0.0 < self.approach_fraction < 1.0:
            raise ValueError(f"approach_fraction must be in (0, 1), got {self.approach_fraction}")
        if not 0.0 < self.approach_depth_factor < 1.0:
            raise ValueError(f"approach_depth_factor must be in (0, 1) (closer to the camera than the flap), "
                             f"got {self.approach_depth_factor}")
        if not 0.0 <= self.crop < 0.5:
            raise ValueError(f"crop must be in [0, 0.5), got {self.crop}")
        if self.background_clearance < 0:
            raise ValueError(f"background_clearance must be ≥ 0 m, got {self.background_clearance}")
        if self.calibration_margin < 0:
            raise ValueError(f"calibration_margin must be ≥ 0 m, got {self.calibration_margin}")
        if self.depth_window < 0 or self.border_step <= 0:
            raise ValueError("depth_window must be ≥ 0 and border_step > 0")


@dataclass(frozen=True, kw_only=True)
class FlapFeatures:
    """CT, CB, GP in pixels (u, v) of the left image (paper 003 Fig. 8)."""

    CT: np.ndarray
    CB: np.ndarray
    GP: np.ndarray


@dataclass(frozen=True, kw_only=True)
class NoPlan:
    """Nothing to retract (or no usable plan): the reason for the surgeon."""

    message: str


@dataclass(frozen=True, kw_only=True)
class RetractionPlan:
    """A planned retraction, in the left camera frame (metres) and the left image (pixels).

    flap_mask: H×W bool; CT, CB, GP, approach_px, final_px: pixels (u, v);
    p_CT, p_CB, p_GP: 3D points (m); Z_CT, Z_CB, Z_GP: depths Z = f·b/d (m);
    T_cam_approach: 4×4 tool pose above the flap (Z = 0.9·Z_CT), tool z along camera z;
    T_cam_contact: the same X, Y at background depth (less the clearance);
    direction_cam: unit retraction direction (CB → CT in the image; contact point → final position);
    T_cam_final: where the tool stops: the line's exit from the cropped image bounds;
    bounds_px: (u_min, v_min, u_max, v_max) of the cropped image; margin_px: the calibration margin
    in pixels at the tool's depth (the line ends that far inside bounds_px); digest: hash of all the numbers.
    """

    flap_mask: np.ndarray
    camera: StereoCameraModel
    CT: np.ndarray
    CB: np.ndarray
    GP: np.ndarray
    approach_px: np.ndarray
    final_px: np.ndarray
    Z_CT: float
    Z_CB: float
    Z_GP: float
    p_CT: np.ndarray
    p_CB: np.ndarray
    p_GP: np.ndarray
    T_cam_approach: np.ndarray
    T_cam_contact: np.ndarray
    direction_cam: np.ndarray
    T_cam_final: np.ndarray
    bounds_px: np.ndarray
    margin_px: float = 0.0
    arm_choice: object | None = None     # core.planning.retraction_arms.ArmChoice (None: the main robot)
    digest: str = field(default="")

    def __post_init__(self) -> None:
        for name in ("CT", "CB", "GP", "approach_px", "final_px", "p_CT", "p_CB", "p_GP", "T_cam_approach",
                     "T_cam_contact", "direction_cam", "T_cam_final", "bounds_px", "flap_mask"):
            arr = np.array(getattr(self, name), copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "digest", self.compute_digest())

    def compute_digest(self) -> str:
        """sha256 (first 16 hex digits) of the plan's numbers, rounded to 1e-9, and of the mask."""
        h = hashlib.sha256()
        for name in ("CT", "CB", "GP", "approach_px", "final_px", "p_CT", "p_CB", "p_GP", "T_cam_approach",
                     "T_cam_contact", "direction_cam", "T_cam_final", "bounds_px"):
            h.update(name.encode())
            h.update(np.round(np.asarray(getattr(self, name), dtype=np.float64), 9).tobytes())
        h.update(np.round(np.array([self.Z_CT, self.Z_CB, self.Z_GP, self.margin_px]), 9).tobytes())
        h.update(np.packbits(self.flap_mask).tobytes())
        h.update(repr(sorted(self.camera.to_dict().items())).encode())
        if self.arm_choice is not None:
            h.update(repr(self.arm_choice.to_dict()).encode())
        return h.hexdigest()[:16]

    @property
    def arm(self) -> str | None:
        """The PSM that retracts (None: the gesture's main robot; the plan was made without a choice)."""
        return None if self.arm_choice is None else self.arm_choice.arm

    @property
    def retraction_length(self) -> float:
        """Distance from the contact point to the final position (m)."""
        return float(np.linalg.norm(self.T_cam_final[:3, 3] - self.T_cam_contact[:3, 3]))

    def to_dict(self) -> dict:
        """JSON-able plan: metres and pixels; millimetres only under ``display``."""
        def lst(a):
            return np.round(np.asarray(a, dtype=float), 6).tolist()

        return {
            "digest": self.digest,
            "CT_px": lst(self.CT), "CB_px": lst(self.CB), "GP_px": lst(self.GP),
            "approach_px": lst(self.approach_px), "final_px": lst(self.final_px), "bounds_px": lst(self.bounds_px),
            "margin_px": round(float(self.margin_px), 6),
            "Z_CT_m": round(self.Z_CT, 6), "Z_CB_m": round(self.Z_CB, 6), "Z_GP_m": round(self.Z_GP, 6),
            "p_CT_cam_m": lst(self.p_CT), "p_CB_cam_m": lst(self.p_CB), "p_GP_cam_m": lst(self.p_GP),
            "T_cam_approach": lst(self.T_cam_approach), "T_cam_contact": lst(self.T_cam_contact),
            "T_cam_final": lst(self.T_cam_final), "direction_cam": lst(self.direction_cam),
            "flap_fraction": round(float(self.flap_mask.mean()), 6),
            "arm": self.arm,
            "arm_choice": None if self.arm_choice is None else self.arm_choice.to_dict(),
            "display": {
                "depth_CT_mm": round(self.Z_CT * 1e3, 1),
                "depth_CB_mm": round(self.Z_CB * 1e3, 1),
                "depth_GP_mm": round(self.Z_GP * 1e3, 1),
                "approach_depth_mm": round(float(self.T_cam_approach[2, 3]) * 1e3, 1),
                "approach_above_flap_mm": round((self.Z_CT - float(self.T_cam_approach[2, 3])) * 1e3, 1),
                "descent_mm": round(float(self.T_cam_contact[2, 3] - self.T_cam_approach[2, 3]) * 1e3, 1),
                "retraction_length_mm": round(self.retraction_length * 1e3, 1),
                "GP_to_CB_mm": round(float(np.linalg.norm(self.p_CB - self.p_GP)) * 1e3, 1),
            },
        }

    def view(self):
        """The plan as drawing primitives (:mod:`core.tasks.view`): the flap mask, the crop bounds,
        CT, CB, GP (pixels and 3D), the approach point, the tool path and the retraction arrow, the
        final position, and the figures of :meth:`to_dict`'s ``display`` in millimetres."""
        from core.tasks.view import Arrow, Figure, Mask, PlanView, Point, Polyline

        u0, v0, u1, v1 = (float(x) for x in self.bounds_px)
        p_approach, p_contact, p_final = (np.asarray(T)[:3, 3] for T in (self.T_cam_approach, self.T_cam_contact,
                                                                         self.T_cam_final))
        d = self.to_dict()["display"]
        labels = {"depth_CT_mm": "depth CT", "depth_CB_mm": "depth CB", "depth_GP_mm": "depth GP",
                  "approach_depth_mm": "approach depth", "approach_above_flap_mm": "approach above flap",
                  "descent_mm": "descent", "retraction_length_mm": "retraction length", "GP_to_CB_mm": "GP → CB"}
        figures = [Figure(label=labels[k], value=v, unit="mm") for k, v in d.items()]
        arm_prims = []
        if self.arm_choice is not None:
            c = self.arm_choice
            for p in c.predictions:
                mark = " (chosen)" if p.arm == c.arm else ""
                if p.reachable:
                    figures += [
                        Figure(label=f"predicted visible background at the end, whole image, {p.arm}{mark}",
                               value=100 * p.visible_whole, unit="%"),
                        Figure(label=f"predicted visible background at the end, central ROI, {p.arm}{mark}",
                               value=100 * p.visible_roi, unit="%"),
                        Figure(label=f"predicted instrument cover of the ROI, {p.arm}{mark}",
                               value=100 * p.tool_roi_fraction, unit="%")]
                else:
                    figures.append(Figure(label=f"{p.arm} cannot reach the plan: {p.reason}", value=None))
            figures.append(Figure(label=f"arm: {c.arm} — {c.reason}", value=None))
            chosen = c.prediction()
            arm_prims.append(Mask(id="tool_final", label=f"{c.arm} at the end (predicted)", array=chosen.tool_mask,
                                  color_rgba=(200, 200, 210, 120)))
            for p in c.predictions:
                if p.arm != c.arm and p.reachable:
                    arm_prims.append(Mask(id=f"tool_final_{p.arm}", label=f"{p.arm} at the end, not chosen (predicted)",
                                          array=p.tool_mask, color_rgba=(255, 140, 60, 60)))
        return PlanView(primitives=(
            Mask(id="flap_mask", label="flap mask", array=self.flap_mask, color_rgba=(80, 200, 255, 110)),
            Polyline(id="bounds", label="bounds −5 %", uv=[[u0, v0], [u1, v0], [u1, v1], [u0, v1]], closed=True,
                     dashed=True, color=(220, 230, 240)),
            Polyline(id="CT_CB", label="CT → CB", uv=[self.CT, self.CB], dashed=True, color=(200, 200, 200)),
            Polyline(id="tool_path", label="tool path", xyz_cam=[p_approach, p_contact, p_final],
                     color=(90, 170, 255)),
            Arrow(id="direction", label="retraction", uv=[self.approach_px, self.final_px],
                  xyz_cam=[p_contact, p_final], color=(230, 120, 255)),
            Point(id="CT", label="CT", uv=self.CT, xyz_cam=self.p_CT, color=(255, 196, 0)),
            Point(id="CB", label="CB", uv=self.CB, xyz_cam=self.p_CB, color=(60, 200, 120)),
            Point(id="GP", label="GP", uv=self.GP, xyz_cam=self.p_GP, color=(255, 80, 80), edit="GP_px"),
            Point(id="approach", label="approach", uv=self.approach_px, xyz_cam=p_approach, color=(90, 170, 255),
                  marker="ring"),
            Point(id="final", label="final", uv=self.final_px, xyz_cam=p_final, color=(230, 120, 255),
                  marker="diamond", edit="final_px"),
            *arm_prims,
        ), figures=tuple(figures))


def _check_mask(mask: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.size == 0:
        raise ValueError(f"flap mask must be a non-empty H×W array, got shape {mask.shape}")
    if mask.dtype != bool:
        raise ValueError(f"flap mask must be boolean, got {mask.dtype}")
    return mask


def flap_features(mask: np.ndarray, border_step: float = 0.25) -> FlapFeatures | NoPlan:
    """CT, CB and GP of a boolean flap mask (paper 003 Alg. 1 lines 3–5, Fig. 8)."""
    mask = _check_mask(mask)
    if not mask.any():
        return NoPlan(message=NO_FLAP_MESSAGE)
    if mask.all():
        return NoPlan(message="the flap covers the whole image: no background to retract toward")
    h, w = mask.shape
    cols, rows = mask.sum(axis=0, dtype=np.int64), mask.sum(axis=1, dtype=np.int64)   # per column / row
    n_flap, n_bg = int(cols.sum()), h * w - int(cols.sum())
    u_idx, v_idx = np.arange(w, dtype=float), np.arange(h, dtype=float)
    su, sv = float(cols @ u_idx), float(rows @ v_idx)
    CT = np.array([su / n_flap, sv / n_flap])
    CB = np.array([(h * u_idx.sum() - su) / n_bg, (w * v_idx.sum() - sv) / n_bg])
    GP = _border_crossing(mask, CT, CB, border_step)
    if GP is None:
        return NoPlan(message="flap border not found on the line CT–CB")
    return FlapFeatures(CT=CT, CB=CB, GP=GP)


def _inside(mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    iu = np.clip(np.rint(pts[:, 0]).astype(int), 0, w - 1)
    iv = np.clip(np.rint(pts[:, 1]).astype(int), 0, h - 1)
    return mask[iv, iu]


def _border_crossing(mask: np.ndarray, CT: np.ndarray, CB: np.ndarray, step: float) -> np.ndarray | None:
    """Last flap → background transition on the segment CT → CB (midpoint of the two samples)."""
    length = float(np.linalg.norm(CB - CT))
    if length < step:
        return None
    s = np.arange(0.0, length + step, step) / length
    s = s[s <= 1.0]
    pts = CT[None, :] + s[:, None] * (CB - CT)[None, :]
    flap = _inside(mask, pts)
    exits = np.nonzero(flap[:-1] & ~flap[1:])[0]
    if exits.size == 0:
        return None
    i = exits[-1]
    return 0.5 * (pts[i] + pts[i + 1])


def _nearest_border(mask: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, float]:
    """The flap's border pixel (a flap pixel with a background 4-neighbour) nearest to ``uv``, and
    its distance (px; inf without a border)."""
    m = mask.astype(np.uint8)
    inner = cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)), borderType=cv2.BORDER_REPLICATE)
    vv, uu = np.nonzero(m.astype(bool) & ~inner.astype(bool))
    if uu.size == 0:
        return np.asarray(uv, dtype=float), float("inf")
    d2 = (uu - uv[0]) ** 2 + (vv - uv[1]) ** 2
    i = int(np.argmin(d2))
    return np.array([uu[i], vv[i]], dtype=float), float(np.sqrt(d2[i]))


def _window_disparity(disparity: np.ndarray, cls: np.ndarray, uv: np.ndarray, r: int) -> float:
    h, w = disparity.shape
    u, v = int(round(uv[0])), int(round(uv[1]))
    for radius in (r, 2 * r + 1, 4 * r + 3):
        u0, u1 = max(0, u - radius), min(w, u + radius + 1)
        v0, v1 = max(0, v - radius), min(h, v + radius + 1)
        d = disparity[v0:v1, u0:u1][cls[v0:v1, u0:u1]]
        d = d[np.isfinite(d) & (d > 0)]
        if d.size:
            return float(np.median(d))
    return float("nan")


def _class_disparity(disparity: np.ndarray, cls: np.ndarray) -> float:
    d = disparity[cls]
    d = d[np.isfinite(d) & (d > 0)]
    return float(np.median(d)) if d.size else float("nan")


def _exit_distance(p: np.ndarray, direction: np.ndarray, bounds: np.ndarray) -> float:
    """Largest s ≥ 0 with p + s·direction inside the box (u_min, v_min, u_max, v_max)."""
    s = np.inf
    for axis, (lo, hi) in enumerate(((bounds[0], bounds[2]), (bounds[1], bounds[3]))):
        if direction[axis] > 1e-12:
            s = min(s, (hi - p[axis]) / direction[axis])
        elif direction[axis] < -1e-12:
            s = min(s, (lo - p[axis]) / direction[axis])
    return float(max(s, 0.0))


def crop_bounds(camera: StereoCameraModel, crop: float) -> np.ndarray:
    """(u_min, v_min, u_max, v_max) of the image cropped by ``crop`` on every side (px)."""
    return np.array([crop * camera.width, crop * camera.height,
                     (1.0 - crop) * camera.width, (1.0 - crop) * camera.height])


def in_bounds(uv: np.ndarray, bounds: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """Whether pixels (N×2) lie inside the cropped bounds (to ``tol`` px)."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    return ((uv[:, 0] >= bounds[0] - tol) & (uv[:, 0] <= bounds[2] + tol)
            & (uv[:, 1] >= bounds[1] - tol) & (uv[:, 1] <= bounds[3] + tol))


def plan_retraction(mask: np.ndarray, disparity: np.ndarray, camera: StereoCameraModel,
                    cfg: RetractionConfig = RetractionConfig(), *, GP=None, direction_px=None
                    ) -> RetractionPlan | NoPlan:
    """Paper 003 Alg. 1: the retraction plan for a flap ``mask`` (H×W bool) and ``disparity`` (H×W px).

    ``GP`` / ``direction_px``: the surgeon's edit of the grasping point (u, v px; it must lie within
    ``cfg.edit_border_px`` of the flap's border, and is moved onto it) and of the retraction direction in the image (a
    vector; within ``cfg.edit_max_turn`` of CB → CT); everything else is planned as Alg. 1 does.
    Returns :class:`NoPlan` with a message for the surgeon when there is nothing (sensible) to do
    (or the edit breaks a rule); raises ValueError for malformed input.
    """
    mask = _check_mask(mask)
    disparity = np.asarray(disparity, dtype=float)
    if disparity.shape != mask.shape:
        raise ValueError(f"disparity {disparity.shape} and mask {mask.shape} must have the same shape")
    if mask.shape != (camera.height, camera.width):
        raise ValueError(f"mask is {mask.shape[1]}×{mask.shape[0]} but the camera is {camera.width}×{camera.height}")
    feats = flap_features(mask, cfg.border_step)
    if isinstance(feats, NoPlan):
        return feats
    CT, CB = feats.CT, feats.CB
    if GP is None:
        GP = feats.GP
    else:
        GP = np.asarray(GP, dtype=float).reshape(-1)
        on, off = _nearest_border(mask, GP)
        if off > cfg.edit_border_px:
            return NoPlan(message=f"the grasping point ({GP[0]:.0f}, {GP[1]:.0f}) px is {off:.0f} px from the flap's "
                                  f"border (at most {cfg.edit_border_px:.0f} px)")
        GP = on

    background = ~mask
    d_CT = _window_disparity(disparity, mask, CT, cfg.depth_window)
    d_GP = _window_disparity(disparity, mask, GP, cfg.depth_window)
    d_CB = _window_disparity(disparity, background, CB, cfg.depth_window)
    if not (np.isfinite(d_CT) and np.isfinite(d_GP)):      # fall back to the whole class's median
        d_flap_all = _class_disparity(disparity, mask)
        d_CT = d_CT if np.isfinite(d_CT) else d_flap_all
        d_GP = d_GP if np.isfinite(d_GP) else d_flap_all
    if not np.isfinite(d_CB):
        d_CB = _class_disparity(disparity, background)
    if not all(np.isfinite(x) and x > 0 for x in (d_CT, d_GP, d_CB)):
        return NoPlan(message="no valid disparity on the flap or the background: cannot place the tool in 3D")
    Z_CT, Z_GP, Z_CB = (float(camera.depth_from_disparity(d)) for d in (d_CT, d_GP, d_CB))
    approach_px = GP + cfg.approach_fraction * (CB - GP)
    plane = background_plane(disparity, background)

    def background_depth(uv: np.ndarray) -> float:
        """The background's depth (m) below pixel ``uv``: the fitted plane, else Z_CB."""
        if plane is not None:
            d = float(plane_disparity(plane, uv)[0])
            if np.isfinite(d) and d > 0:
                return float(camera.depth_from_disparity(d))
        return Z_CB

    Z_contact = background_depth(approach_px) - cfg.background_clearance
    Z_approach = cfg.approach_depth_factor * Z_CT
    if not Z_approach < Z_contact:
        return NoPlan(message=f"the flap (Z_CT = {Z_CT * 1e3:.1f} mm) is not in front of the background "
                              f"(Z_CB = {Z_CB * 1e3:.1f} mm): no approach above it")

    bounds = crop_bounds(camera, cfg.crop)
    margin_px = cfg.calibration_margin * camera.fx / Z_contact
    limit = bounds + np.array([margin_px, margin_px, -margin_px, -margin_px])
    if limit[0] >= limit[2] or limit[1] >= limit[3] or not in_bounds(approach_px, limit)[0]:
        return NoPlan(message="the approach point lies outside the image bounds cropped by "
                              f"{cfg.crop * 100:.0f} %")
    du = CT - CB                      # retraction in the image: CB → CT, toward the flap and the border
    du = du / np.linalg.norm(du)
    if direction_px is not None:
        edited = np.asarray(direction_px, dtype=float).reshape(-1)
        turn = float(np.arccos(np.clip(edited @ du / np.linalg.norm(edited), -1.0, 1.0)))
        if turn > cfg.edit_max_turn:
            return NoPlan(message=f"the retraction direction is {np.degrees(turn):.0f}° from CB → CT (at most "
                                  f"{np.degrees(cfg.edit_max_turn):.0f}°): it would not push the flap toward the border")
        du = edited / np.linalg.norm(edited)
    final_px = approach_px + _exit_distance(approach_px, du, limit) * du

    p_contact = camera.backproject(approach_px, Z_contact)[0]
    p_final = camera.backproject(final_px, background_depth(final_px) - cfg.background_clearance)[0]
    p_approach = np.array([p_contact[0], p_contact[1], Z_approach])
    direction = p_final - p_contact
    direction /= np.linalg.norm(direction)
    # tool frame: z along the camera's z (the view direction), x along the retraction direction's
    # image-plane part (the open jaws then spread across the push, along y)
    z_t = np.array([0.0, 0.0, 1.0])
    x_t = np.array([direction[0], direction[1], 0.0]) / np.linalg.norm(direction[:2])
    R = np.column_stack([x_t, np.cross(z_t, x_t), z_t])
    return RetractionPlan(
        flap_mask=mask, camera=camera, CT=CT, CB=CB, GP=GP, approach_px=approach_px, final_px=final_px,
        Z_CT=Z_CT, Z_CB=Z_CB, Z_GP=Z_GP,
        p_CT=camera.backproject(CT, Z_CT)[0], p_CB=camera.backproject(CB, Z_CB)[0],
        p_GP=camera.backproject(GP, Z_GP)[0],
        T_cam_approach=make_T(R, p_approach), T_cam_contact=make_T(R, p_contact), direction_cam=direction,
        T_cam_final=make_T(R, p_final), bounds_px=bounds, margin_px=margin_px)


def with_arm(plan: RetractionPlan, arms, cfg_tie: float = 0.005) -> RetractionPlan | NoPlan:
    """``plan`` with the arm that leaves the most background visible at its end
    (:func:`core.planning.retraction_arms.choose_arm` over ``arms``, a list of ``ArmModel``), or
    :class:`NoPlan` when no arm can reach it."""
    from dataclasses import replace

    from core.planning.retraction_arms import choose_arm

    choice = choose_arm(list(arms), plan, plan.camera, tie=cfg_tie)
    if isinstance(choice, str):
        return NoPlan(message=choice)
    return replace(plan, arm_choice=choice)
