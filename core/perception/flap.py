"""Tissue-flap detection of paper 003 §II-A/D: stereo pair → colour depth map → U-Net → mask.

The pipeline of :func:`detect_flap`:

1. SGBM disparity d (px) of the rectified pair and its colour depth map, the DM
   (:mod:`core.perception.stereo`, paper 003 §II-A/B);
2. the DM resized to the network's input (64×64 in the paper; the shipped model's size is in its
   metadata) and fed to the shared U-Net (:mod:`core.perception.unet`), whose sigmoid output is
   the per-pixel likelihood of a tissue flap;
3. the likelihood resized back to the left image's full resolution and binarised: pixels with a
   confidence below 80 % are background (paper 003 §II-D, to limit false positives);
4. connected flap regions smaller than ``min_area`` (a fraction of the image) are dropped as
   noise, and — where the model sets ``min_relief`` (m) — so are regions that do not stand out of
   the background by that much: a flap is tissue lying on the background, so its median height
   above the plane fitted to the rest of the background's disparity
   (:func:`core.perception.background.background_plane`) must reach ``min_relief`` (issue 16:
   the U-Net alone answered "flap" on a third of flap-free views, mostly a tilted background nearer
   the camera on one side). Where the caller knows where its instruments are (their silhouettes
   predicted from kinematics, registration and camera model), those pixels, grown by
   ``instrument_margin``, count neither for a region's area, nor its relief, nor the background
   plane: the U-Net's "flap" on an instrument stands far out of the background, and an instrument
   left in the background tilts the plane. When no region is left the answer is
   :class:`NothingDetected` ("no tissue flap detected", with what was dropped and why).

The figures returned for planning are the median disparities (px) and depths Z = f·b/d (m)
over the flap and over the rest of the image (background), on valid disparities only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from core.geometry.camera import StereoFrame
from core.perception.stereo import StereoConfig, colour_depth_map, compute_disparity
from core.perception.unet import UNet, load_unet

NO_FLAP_MESSAGE = "no tissue flap detected"
#: paper 003 §II-D: "pixels with a confidence value below 80% are classified as background"
PAPER_THRESHOLD = 0.8
DEFAULT_MODEL_PATH = Path(__file__).resolve().parents[2] / "models" / "flap_unet.pt"


@dataclass(frozen=True, kw_only=True)
class FlapDetection:
    """A detected tissue flap in the left image.

    mask: H×W bool flap pixels; probability: H×W float32 U-Net likelihood in [0, 1];
    disparity: H×W float32 (px, full resolution, NaN = no match); depth_map: the DM fed to the
    network (H×W×3 uint8 RGB); flap_fraction: flap pixels / image pixels;
    d_flap, d_background: median disparities (px); Z_flap, Z_background: the depths f·b/d (m).
    """

    mask: np.ndarray
    probability: np.ndarray
    disparity: np.ndarray
    depth_map: np.ndarray
    threshold: float
    flap_fraction: float
    d_flap: float
    d_background: float
    Z_flap: float
    Z_background: float


@dataclass(frozen=True, kw_only=True)
class NothingDetected:
    """No flap region survived the threshold, the minimum area and the relief rule; ``dropped``:
    the candidate regions set aside, each ``{"area": fraction, "relief_m": height or None, "why": …}``."""

    message: str = NO_FLAP_MESSAGE
    probability: np.ndarray
    disparity: np.ndarray
    depth_map: np.ndarray
    threshold: float
    dropped: tuple = ()


def prepare_input(depth_map: np.ndarray, input_size: tuple[int, int]) -> torch.Tensor:
    """DM (H×W×3 uint8 RGB) → 1×3×h×w float tensor in [0, 1] at ``input_size = (w, h)``."""
    if depth_map.ndim != 3 or depth_map.shape[2] != 3 or depth_map.dtype != np.uint8:
        raise ValueError(f"depth map must be H×W×3 uint8, got {depth_map.shape} {depth_map.dtype}")
    small = cv2.resize(depth_map, tuple(input_size), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(small.transpose(2, 0, 1))).float().div_(255.0)[None]


@dataclass(frozen=True, kw_only=True)
class FlapModel:
    """The flap U-Net with what its pipeline needs: input size (w, h), stereo settings, threshold.

    ``min_area`` is the smallest flap region kept, as a fraction of the image; ``min_relief`` (m)
    the least median height above the background a region needs (0: no relief rule);
    ``instrument_margin`` (px) how far the instruments' predicted silhouettes are grown before
    those pixels are set aside (:meth:`regions`).
    """

    net: UNet
    input_size: tuple[int, int]
    stereo: StereoConfig
    threshold: float = PAPER_THRESHOLD
    min_area: float = 0.005
    min_relief: float = 0.0
    instrument_margin: float = 0.0
    metadata: dict | None = None

    def __post_init__(self) -> None:
        m = self.net.multiple
        w, h = self.input_size
        if w % m or h % m:
            raise ValueError(f"input size {w}×{h} must be a multiple of {m} for this U-Net")
        if not (0.0 < self.threshold < 1.0):
            raise ValueError(f"threshold must be in (0, 1), got {self.threshold}")
        if not (0.0 <= self.min_area < 1.0 and self.min_relief >= 0.0 and self.instrument_margin >= 0.0):
            raise ValueError(f"min_area must be in [0, 1), min_relief ≥ 0 m and instrument_margin ≥ 0 px, got "
                             f"{self.min_area}, {self.min_relief}, {self.instrument_margin}")

    @classmethod
    def load(cls, path: str | Path = DEFAULT_MODEL_PATH, *, threshold: float | None = None,
             min_area: float | None = None, min_relief: float | None = None,
             instrument_margin: float | None = None) -> FlapModel:
        """Read weights written by ``assent train flap`` (``save_unet`` with the pipeline in metadata);
        ``threshold``, ``min_area``, ``min_relief``, ``instrument_margin`` override the metadata's."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"flap model not found: {path}")
        net, meta = load_unet(path)
        if "input_size" not in meta:
            raise ValueError(f"{path} has no 'input_size' in its metadata: not a flap model")
        stereo = StereoConfig(**meta.get("stereo", {}))
        return cls(net=net, input_size=tuple(meta["input_size"]), stereo=stereo,
                   threshold=meta.get("threshold", PAPER_THRESHOLD) if threshold is None else threshold,
                   min_area=meta.get("min_area", 0.005) if min_area is None else min_area,
                   min_relief=meta.get("min_relief", 0.0) if min_relief is None else min_relief,
                   instrument_margin=(meta.get("instrument_margin_px", 0.0) if instrument_margin is None
                                      else instrument_margin), metadata=meta)

    def predict(self, depth_map: np.ndarray) -> np.ndarray:
        """Per-pixel flap likelihood (H×W float32 in [0, 1]) at the DM's own resolution."""
        h, w = depth_map.shape[:2]
        with torch.inference_mode():
            p = torch.sigmoid(self.net(prepare_input(depth_map, self.input_size)))[0, 0].numpy()
        return np.clip(cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR), 0.0, 1.0)

    def segment(self, probability: np.ndarray, disparity: np.ndarray | None = None,
                focal_baseline: float | None = None, instruments: np.ndarray | None = None) -> np.ndarray:
        """Binarise at the threshold, drop regions smaller than ``min_area`` and — with the
        ``disparity`` (px) and f·b (px·m) — those standing less than ``min_relief`` out of the
        background (H×W bool). See :meth:`regions` for the reasons and ``instruments``."""
        return self.regions(probability, disparity, focal_baseline, instruments)[0]

    def instrument_zone(self, instruments: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
        """The instruments' predicted silhouettes (H×W bool, or None: none) grown by
        ``instrument_margin`` pixels (the registration's error): pixels that are neither flap nor
        background to the area and relief tests."""
        if instruments is None:
            return np.zeros(shape, dtype=bool)
        zone = np.asarray(instruments, dtype=bool)
        if zone.shape != tuple(shape):
            raise ValueError(f"instruments mask {zone.shape} and likelihood {tuple(shape)} differ in shape")
        r = int(round(self.instrument_margin))
        if r > 0 and zone.any():
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            zone = cv2.dilate(zone.astype(np.uint8), k).astype(bool)
        return zone

    def regions(self, probability: np.ndarray, disparity: np.ndarray | None = None,
                focal_baseline: float | None = None,
                instruments: np.ndarray | None = None) -> tuple[np.ndarray, tuple[dict, ...]]:
        """(mask, dropped): :meth:`segment`'s mask and the candidate regions it set aside.

        ``instruments``: where the instruments are predicted in the image (H×W bool, from each arm's
        kinematics, registration and the camera model: ``core.planning.retraction_arms.instruments_in_view``).
        Grown by ``instrument_margin`` (:meth:`instrument_zone`), those pixels count neither for a
        region's area nor for its relief, nor for the background plane: the U-Net's "flap" on the
        instrument (it stands out of the background too) is not a flap. A kept region's mask is the
        U-Net's, whole."""
        mask = (probability >= self.threshold).astype(np.uint8)
        zone = self.instrument_zone(instruments, mask.shape)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        keep = np.zeros(n, dtype=bool)
        areas = stats[:, cv2.CC_STAT_AREA] / mask.size
        if zone.any():
            outside = np.bincount(labels[~zone], minlength=n) / mask.size
        else:
            outside = areas
        keep[1:] = outside[1:] >= self.min_area
        dropped = [{"area": float(areas[i]), "relief_m": None,
                    "why": (f"smaller than {self.min_area:.1%} of the image" if areas[i] < self.min_area else
                            f"the instrument: {outside[i]:.1%} of the image outside its predicted silhouette, "
                            f"less than {self.min_area:.1%}")}
                   for i in range(1, n) if not keep[i] and areas[i] >= 0.001]
        if self.min_relief > 0 and disparity is not None and focal_baseline is not None and keep.any():
            candidates = keep[labels]
            for i in np.nonzero(keep)[0]:
                h = region_relief(disparity, (labels == i) & ~zone, ~candidates & ~zone, focal_baseline)
                if h is None or h < self.min_relief:
                    keep[i] = False
                    dropped.append({"area": float(areas[i]), "relief_m": h,
                                    "why": ("no background plane or no disparity to measure its relief" if h is None
                                            else f"stands {h * 1e3:.1f} mm out of the background, less than "
                                                 f"{self.min_relief * 1e3:.1f} mm")})
        return keep[labels], tuple(dropped)


def region_relief(disparity: np.ndarray, region: np.ndarray, background: np.ndarray,
                  focal_baseline: float) -> float | None:
    """Median height (m, toward the camera) of ``region`` above the plane fitted to the
    ``background``'s disparity: Z_plane − Z over the region's valid disparities (Z = f·b/d); None
    when there is no plane or fewer than 50 valid disparities in the region."""
    from core.perception.background import background_plane, plane_disparity

    coef = background_plane(disparity, background)
    v, u = np.nonzero(region)
    d = np.asarray(disparity, dtype=float)[v, u]
    ok = np.isfinite(d) & (d > 0)
    if coef is None or ok.sum() < 50:
        return None
    dp = plane_disparity(coef, np.stack([u[ok], v[ok]], axis=1))
    good = dp > 0
    if good.sum() < 50:
        return None
    return float(np.median(focal_baseline / dp[good] - focal_baseline / d[ok][good]))


def flap_depths(mask: np.ndarray, disparity: np.ndarray, camera) -> tuple[float, float, float, float]:
    """Median disparities (px) over the flap and the rest, and their depths Z = f·b/d (m).

    Only valid (finite, positive) disparities count; NaN where a region has none.
    """
    ok = np.isfinite(disparity) & (disparity > 0)
    d_flap = float(np.median(disparity[mask & ok])) if (mask & ok).any() else float("nan")
    d_bg = float(np.median(disparity[~mask & ok])) if (~mask & ok).any() else float("nan")
    fb = camera.fx * camera.baseline
    return d_flap, d_bg, fb / d_flap, fb / d_bg


def detect_flap(frame: StereoFrame, model: FlapModel,
                instruments: np.ndarray | None = None) -> FlapDetection | NothingDetected:
    """Paper 003 §II-A: find the tissue flap in the left image of a rectified stereo frame.

    Reads only the images and the camera model (never the simulator's ground truth);
    ``instruments``: the instruments' predicted silhouettes in the left image (H×W bool, see
    :meth:`FlapModel.regions`), from the robots' kinematics and registrations.
    """
    if not isinstance(frame, StereoFrame):
        raise ValueError(f"detect_flap needs a StereoFrame, got {type(frame).__name__}")
    if not isinstance(model, FlapModel):
        raise ValueError(f"detect_flap needs a FlapModel (FlapModel.load(path)), got {type(model).__name__}")
    disparity = compute_disparity(frame.left, frame.right, frame.camera, model.stereo)
    dm = colour_depth_map(disparity, frame.camera, model.stereo)
    probability = model.predict(dm)
    mask, dropped = model.regions(probability, disparity, frame.camera.fx * frame.camera.baseline, instruments)
    if not mask.any():
        return NothingDetected(probability=probability, disparity=disparity, depth_map=dm,
                               threshold=model.threshold, dropped=dropped)
    d_flap, d_bg, Z_flap, Z_bg = flap_depths(mask, disparity, frame.camera)
    return FlapDetection(mask=mask, probability=probability, disparity=disparity, depth_map=dm,
                         threshold=model.threshold, flap_fraction=float(mask.mean()),
                         d_flap=d_flap, d_background=d_bg, Z_flap=Z_flap, Z_background=Z_bg)


def seen_past_occluders(then: FlapDetection, now: FlapDetection, *, nearer_px: float = 1.5,
                        dilate_px: int = 5) -> tuple[np.ndarray, np.ndarray, float]:
    """The flap seen ``now``, with what an occluder that arrived since ``then`` hides filled in from
    ``then`` (stale plans, issue 14): ``(mask, disparity, occluded)``.

    A pixel is newly occluded where its disparity grew by more than ``nearer_px`` (something came
    nearer the camera) or it lost its stereo match, and the network does not call it flap now (an
    instrument, not the flap sliding over the background), grown by ``dilate_px`` pixels; there the
    mask and the disparity of ``then`` stand in. ``occluded``: the fraction of the image so filled."""
    d0, d1 = np.asarray(then.disparity, np.float32), np.asarray(now.disparity, np.float32)
    nearer = (~np.isfinite(d1) & np.isfinite(d0)) | (np.nan_to_num(d1 - d0, nan=0.0) > nearer_px)
    occluded = nearer & ~now.mask
    if dilate_px > 0 and occluded.any():
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        occluded = cv2.dilate(occluded.astype(np.uint8), k).astype(bool)
    mask = np.where(occluded, then.mask, now.mask)
    disparity = np.where(occluded, d0, d1)
    return mask, disparity, float(occluded.mean())
