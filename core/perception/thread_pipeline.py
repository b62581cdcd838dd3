"""Thread detection from one stereo frame and a click near the cut tip (paper 002 §III-A–E, Fig. 2).

:func:`detect_thread` is the perception job of the thread-grasp gesture: both images segmented
(§III-B), both pixel sequences traced from the click (eq. 4), the 3D thread reconstructed by SSP
(Alg. 1), the grasp pose (eq. 10–19) and the trial plan (Alg. 2) computed. It never raises on what
the surgeon or the scene can cause — a click off the image or far from any thread, a thread the
segmentation lost, sequences that do not pair — but returns a :class:`ThreadRefusal` whose
``reason`` says what was wrong (for the gesture's ``Refuse``) and at which ``stage``.

:func:`simi_reference` / :func:`simi_observe` give the vision check of Alg. 2 (eq. 20) what it
compares: the thread's left-image pixels from the tip to the grasp point before a trial's
TRANSVERSE move, and whether the thread is still there after it. A tool that enters the patch
must not read as a grasp: the pixels it hides are left out of both vectors (see
:func:`simi_observe`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from core.geometry.camera import StereoCameraModel, StereoFrame
from core.perception.thread3d import SSPConfig, Thread3D, reconstruct
from core.perception.thread_trace import (
    ThreadTrace,
    TraceConfig,
    TraceCoverageError,
    prepare_mask,
    sequences_agree,
    trace_stereo,
    trace_thread,
)
from core.planning.thread_grasp import GraspConfig, GraspTrialPlan, ThreadGrasp, grasp_pose, plan_trials, simi


@dataclass(frozen=True, kw_only=True)
class ThreadPipelineConfig:
    """Settings of :func:`detect_thread` (SI units; pixels where said)."""

    trace: TraceConfig = field(default_factory=TraceConfig)
    ssp: SSPConfig = field(default_factory=SSPConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    depth_range: tuple[float, float] = (0.02, 0.5)   #: plausible thread depths (m): bounds the right tip's disparity
    seed: int = 0                                     #: eq. 5's sampling and the grasp's initial jZ


@dataclass(frozen=True, kw_only=True)
class ThreadDetection:
    """Everything one frame gave: masks, both sequences (eq. 4), the 3D thread (Alg. 1), the grasp
    pose (eq. 10–19) and the trial plan (Alg. 2). ``pixels_tip_to_grasp``: ˡX_{1∼g}, the left
    sequence from the tip to the grasp point (the reference of eq. 20). ``timings_ms``: segment,
    trace, reconstruct, grasp and total (ms)."""

    click_uv: np.ndarray
    mask_left: np.ndarray
    mask_right: np.ndarray
    left: ThreadTrace
    right: ThreadTrace
    thread: Thread3D
    grasp: ThreadGrasp
    plan: GraspTrialPlan
    pixels_tip_to_grasp: np.ndarray
    timings_ms: dict
    #: when the traced thread leaves part of the segmented one out beyond the grasp point (the
    #: coverage check's reason): the plan stands — the tip-to-grasp stretch it rests on is whole —
    #: but ``thread.length`` is the traced part only and must not be read as the thread's length
    untraced: str = ""


@dataclass(frozen=True, kw_only=True)
class ThreadRefusal:
    """No thread plan from this frame and click: ``reason`` (for the surgeon) and the ``stage``
    that refused ("input", "segmentation", "trace_left", "trace_right", "trace_coverage" — the traced
    thread leaves part of the segmented one out —, "reconstruct", "grasp")."""

    reason: str
    stage: str
    timings_ms: dict


def _check_frame(frame: StereoFrame) -> None:
    for name in ("left", "right"):
        im = np.asarray(getattr(frame, name))
        if im.ndim != 3 or im.shape[2] != 3 or im.dtype != np.uint8:
            raise ValueError(f"frame.{name} must be H×W×3 uint8 RGB, got shape {im.shape} dtype {im.dtype}")
    if frame.left.shape != frame.right.shape:
        raise ValueError(f"the frame's images differ in size: {frame.left.shape} and {frame.right.shape}")
    if not isinstance(frame.camera, StereoCameraModel):
        raise ValueError("frame.camera must be a StereoCameraModel")


def _click(click_uv, camera: StereoCameraModel) -> tuple[np.ndarray | None, str | None]:
    try:
        c = np.asarray(click_uv, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None, f"the click must be (u, v) pixels, got {click_uv!r}"
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        return None, f"the click must be two finite pixel coordinates (u, v), got {click_uv!r}"
    if not (0 <= c[0] < camera.width and 0 <= c[1] < camera.height):
        return None, (f"the click ({c[0]:.0f}, {c[1]:.0f}) lies outside the {camera.width}×{camera.height} "
                      "left image")
    return c, None


def detect_thread(frame: StereoFrame, click_uv, segmenter, cfg: ThreadPipelineConfig | None = None, *,
                  T_r_c: np.ndarray | None = None) -> ThreadDetection | ThreadRefusal:
    """Segment both images with ``segmenter`` (a :class:`~core.perception.thread_seg.ThreadSegmenter`
    or any callable image → bool mask; e.g. :func:`~core.perception.thread_seg.load_fast_segmenter`),
    trace from ``click_uv`` (left-image pixels near the cut tip), reconstruct, grasp (in the frame of
    ``T_r_c`` = ʳT_c when given, else the camera's) and plan. Reads only ``frame.left``,
    ``frame.right`` and ``frame.camera`` (never the simulator's ground truth). Returns a
    :class:`ThreadDetection`, or a :class:`ThreadRefusal` with the reason."""
    cfg = cfg or ThreadPipelineConfig()
    _check_frame(frame)
    t = {}
    t0 = time.perf_counter()

    def refuse(stage: str, reason: str) -> ThreadRefusal:
        t["total"] = (time.perf_counter() - t0) * 1e3
        return ThreadRefusal(reason=reason, stage=stage, timings_ms=dict(t))

    cam = frame.camera
    click, why = _click(click_uv, cam)
    if why:
        return refuse("input", why)
    if hasattr(segmenter, "pair"):
        ml, mr = segmenter.pair(frame.left, frame.right)
    else:
        ml, mr = (np.asarray(segmenter(im), dtype=bool) for im in (frame.left, frame.right))
    t1 = time.perf_counter()
    t["segment"] = (t1 - t0) * 1e3
    if not ml.any():
        return refuse("segmentation", "no thread was found in the left image")
    if not mr.any():
        return refuse("segmentation", "no thread was found in the right image")
    stage = "trace_left"
    try:
        prep_left = prepare_mask(ml, cfg.trace)                # once: the walk and the coverage check share it
        left = trace_thread(ml, click, cfg.trace, prepared=prep_left)
        stage = "trace_right"
        left, right = trace_stereo(ml, mr, click, camera=cam, depth_range=cfg.depth_range, cfg=cfg.trace, left=left,
                                   prepared=(prep_left, None))
        short = None
    except TraceCoverageError as e:
        if e.left is None or not sequences_agree(e.left.S, e.right.S):
            return refuse("trace_coverage", str(e))
        left, right, short = e.left, e.right, e            # judged below: beyond the grasp point or not
    except ValueError as e:
        return refuse(stage, f"{'left' if stage == 'trace_left' else 'right'} image: {e}")
    t2 = time.perf_counter()
    t["trace"] = (t2 - t1) * 1e3
    try:
        thread = reconstruct(cam, left.pixels, right.pixels, cfg.ssp, rng=cfg.seed)
    except ValueError as e:
        return refuse("reconstruct", str(e))
    t3 = time.perf_counter()
    t["reconstruct"] = (t3 - t2) * 1e3
    try:
        g = grasp_pose(thread.points, T_r_c=T_r_c, cfg=cfg.grasp, rng=cfg.seed)
        plan = plan_trials(g, cfg.grasp)
    except ValueError as e:
        return refuse("grasp", str(e))
    t4 = time.perf_counter()
    t["grasp"] = (t4 - t3) * 1e3
    t["total"] = (t4 - t0) * 1e3
    k = int(np.argmin(np.linalg.norm(thread.points - g.X_g, axis=1)))
    k_g = int(thread.key_index[k])
    tip_to_g = left.pixels[: k_g + 1]
    untraced = ""
    if short is not None:
        # the part the walk left out must lie beyond the grasp point (with a margin of the jaws'
        # length) in both images: a piece attached nearer the tip (a loop skipped between tip and
        # grasp point) would put the grasp point at the wrong arc length
        from_l, from_r = short.untraced_from()
        margin = cfg.grasp.l_jaw * cam.fx / max(float(g.X_g[2]), 1e-6)
        if min(from_l, from_r * left.S / max(right.S, 1)) <= k_g + margin:
            return refuse("trace_coverage", str(short))
        untraced = f"beyond the grasp point: {short}"
    return ThreadDetection(click_uv=click, mask_left=ml, mask_right=mr, left=left, right=right, thread=thread,
                           grasp=g, plan=plan, pixels_tip_to_grasp=tip_to_g, timings_ms=t, untraced=untraced)


# ----------------------------------------------------------------------------- SIMI inputs (eq. 20)

@dataclass(frozen=True, kw_only=True)
class SimiReference:
    """What a trial's vision check keeps from before its TRANSVERSE move (t_i): ˡX_{1∼g}^{t_i}
    (K×2 u, v), the left image (RGB, float) and the thread mask in the box around them (``box`` =
    u0, v0, u1, v1, pixels)."""

    pixels: np.ndarray
    box: tuple[int, int, int, int]
    rgb: np.ndarray
    mask: np.ndarray


@dataclass(frozen=True, kw_only=True)
class SimiObservation:
    """Eq. 20's two vectors over the reference pixels a tool does not hide: ``reference`` (the
    thread at t_i: ones) and ``current`` (how much of the thread lies at each of them at t_{i+1},
    in [0, 1]); ``simi`` = eq. 20 of the two (1.0 when too few pixels can be judged: no evidence of
    a move is never a grasp); ``occluded``: the fraction of reference pixels left out as hidden."""

    reference: np.ndarray
    current: np.ndarray
    occluded: float
    judged: int
    simi: float
    undetermined: bool


#: how near the instrument's predicted silhouette (px) a reference pixel that lost its thread is
#: left out of eq. 20 as hidden: the network loses the thread up to ~10 px from the shaft's edge,
#: and the hand-eye registration moves the predicted silhouette by 6–22 px against the rendered
#: one on the bench's scenes (its error model, core.sim.calibration)
TOOL_MARGIN_PX = 25.0


def _near(mask: np.ndarray, pixels: np.ndarray, margin_px: float, shape: tuple[int, int]) -> np.ndarray:
    """Per pixel (K×2 u, v): whether it lies within ``margin_px`` of ``mask`` (H×W bool)."""
    m = np.asarray(mask, dtype=bool)
    if m.shape != tuple(shape):
        raise ValueError(f"the tool mask is {m.shape[1]}×{m.shape[0]}, the image {shape[1]}×{shape[0]}")
    if not m.any():
        return np.zeros(len(pixels), dtype=bool)
    d = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 3)
    iu = np.clip(np.round(pixels[:, 0]).astype(int), 0, m.shape[1] - 1)
    iv = np.clip(np.round(pixels[:, 1]).astype(int), 0, m.shape[0] - 1)
    return d[iv, iu] <= margin_px


def _box(pixels: np.ndarray, shape: tuple[int, int], margin: int) -> tuple[int, int, int, int]:
    H, W = shape
    u0, v0 = np.floor(pixels.min(axis=0)).astype(int) - margin
    u1, v1 = np.ceil(pixels.max(axis=0)).astype(int) + margin + 1
    return max(int(u0), 0), max(int(v0), 0), min(int(u1), W), min(int(v1), H)


def _segment_box(segmenter, image: np.ndarray, box: tuple[int, int, int, int], halo: int = 16) -> np.ndarray:
    """The thread mask inside ``box``, segmented on the box grown by ``halo`` (context for the
    network) and cut back."""
    H, W = image.shape[:2]
    u0, v0, u1, v1 = box
    U0, V0, U1, V1 = max(u0 - halo, 0), max(v0 - halo, 0), min(u1 + halo, W), min(v1 + halo, H)
    crop = image[V0:V1, U0:U1]
    if min(crop.shape[:2]) < 16:
        crop = np.pad(crop, ((0, max(16 - crop.shape[0], 0)), (0, max(16 - crop.shape[1], 0)), (0, 0)), mode="edge")
    m = np.asarray(segmenter(crop), dtype=bool)
    return m[v0 - V0:v1 - V0, u0 - U0:u1 - U0]


def simi_reference(frame: StereoFrame, pixels_1_to_g, segmenter, *, margin_px: int = 12) -> SimiReference:
    """The reference of eq. 20 at t_i from the left image of ``frame`` and ˡX_{1∼g}^{t_i}
    (:attr:`ThreadDetection.pixels_tip_to_grasp`, or the same pixels re-found on a later frame)."""
    px = np.asarray(pixels_1_to_g, dtype=float).reshape(-1, 2)
    if len(px) < 2 or not np.all(np.isfinite(px)):
        raise ValueError("SIMI needs at least two finite thread pixels between the tip and the grasp point")
    img = np.asarray(frame.left)
    box = _box(px, img.shape[:2], margin_px)
    if box[2] <= box[0] or box[3] <= box[1]:
        raise ValueError("the tip-to-grasp pixels lie outside the image")
    u0, v0, u1, v1 = box
    return SimiReference(pixels=px, box=box, rgb=img[v0:v1, u0:u1].astype(np.float32),
                         mask=_segment_box(segmenter, img, box))


def _distance_and_change(ref: SimiReference, frame: StereoFrame, segmenter,
                         ring_px: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per reference pixel: the distance to the nearest thread pixel of the new left image (px,
    segmented in the reference box) and how much the tissue changed in a ring ``ring_px`` around
    the old thread (largest channel's change, of 255, averaged over the ring)."""
    img = np.asarray(frame.left)
    u0, v0, u1, v1 = ref.box
    if img.shape[0] < v1 or img.shape[1] < u1:
        raise ValueError(f"the frame ({img.shape[1]}×{img.shape[0]}) does not contain the reference box {ref.box}")
    rgb = img[v0:v1, u0:u1].astype(np.float32)
    mask = _segment_box(segmenter, img, ref.box)
    dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 3)
    old = ref.mask.astype(np.uint8)
    inner = cv2.dilate(old, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ring_px[0] + 1,) * 2))
    outer = cv2.dilate(old, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ring_px[1] + 1,) * 2))
    ring = ((outer > 0) & (inner == 0)).astype(np.float32)
    moved = np.abs(rgb - ref.rgb).max(axis=2) * ring
    k = 2 * ring_px[1] + 1
    local = cv2.boxFilter(moved, -1, (k, k), normalize=False) / np.maximum(
        cv2.boxFilter(ring, -1, (k, k), normalize=False), 1e-6)
    uv = ref.pixels - np.array([u0, v0], dtype=float)
    iu = np.clip(np.round(uv[:, 0]).astype(int), 0, u1 - u0 - 1)
    iv = np.clip(np.round(uv[:, 1]).astype(int), 0, v1 - v0 - 1)
    return dist[iv, iu].astype(float), local[iv, iu].astype(float)


def thread_displacement(ref: SimiReference, frame: StereoFrame, segmenter, *, ring_px: tuple[int, int] = (4, 10),
                        change: float = 25.0, hidden_px: float = 1.5, min_judged: float = 0.3) -> float | None:
    """How far the thread between its tip and the grasp point has moved since ``ref`` (px): the
    median distance from its reference pixels to the thread seen now, over the pixels a tool does
    not hide (hidden: the tissue around changed by more than ``change`` and no thread within
    ``hidden_px``, as :func:`simi_observe`). None when fewer than ``min_judged`` can be judged."""
    dist, local = _distance_and_change(ref, frame, segmenter, ring_px)
    keep = ~((local > change) & (dist > hidden_px))
    if keep.sum() < max(min_judged * len(dist), 2):
        return None
    return float(np.median(dist[keep]))


def simi_observe(ref: SimiReference, frame: StereoFrame, segmenter, *, reach_px: float = 3.0,
                 ring_px: tuple[int, int] = (4, 10), change: float = 25.0,
                 min_judged: float = 0.3, tool: np.ndarray | None = None,
                 tool_margin_px: float = TOOL_MARGIN_PX, min_away: float = 0.1) -> SimiObservation:
    """Eq. 20's inputs at t_{i+1} (after TRANSVERSE) against ``ref`` (t_i).

    ``current``: per reference pixel, the thread mask of the new left image (segmented in the same
    box) blurred to its presence within ``reach_px`` (1 on the thread, falling to 0 at
    ``reach_px``), so a thread nudged by a pixel or two by the jaws is still there — only a moved
    thread (grasped and carried 30 mm) is gone. A tool entering the box hides the thread *and*
    changes the tissue around it; the thread leaving changes only its own footprint. So a reference
    pixel whose surroundings — a ring ``ring_px`` away from the old thread mask — changed by more
    than ``change`` levels (of 255, the largest channel's change, averaged over the ring), and
    where no thread is seen now, is hidden and left
    out of both vectors. With fewer than ``min_judged`` of the pixels left, the check is
    ``undetermined`` and SIMI is 1 (not grasped).

    ``tool``: where the instrument is in the left image (H×W bool), predicted from the robot's
    measured joints through its hand-eye registration and the camera model (the gesture's
    :func:`~core.tasks.thread_grasp.tool_in_view`). Reference pixels within ``tool_margin_px`` of
    it where no thread is seen now are left out too: beside the tool's edge the ring reaches only
    partly onto it, its change averages under ``change``, and the network loses the thread there
    (bench seed 5 000 021: five pixels lost along the shaft's edge read a closed-beside-the-thread
    trial as SIMI 0.72, a grasp). The margin covers that and the registration's error (see
    :data:`TOOL_MARGIN_PX`). Those pixels are *suspect*, not hidden: whether enough of the thread
    can be judged is still the ring's (``min_judged``); SIMI is then taken over the pixels away
    from the tool, of which at least ``min_away`` must be left. A grasped thread is carried away
    from all its pixels, those away from the tool too (5 000 021's true grasp at trial 15: 30 % of
    the pixels away from the tool, all gone — with the margin counted as hidden it read
    undetermined, and the thread was let go)."""
    dist, local = _distance_and_change(ref, frame, segmenter, ring_px)
    cur = np.clip(1.0 - dist / reach_px, 0.0, 1.0)
    hidden = (local > change) & (cur < 0.5)
    ring_judged = int((~hidden).sum())
    if tool is not None:
        near_tool = _near(tool, ref.pixels, tool_margin_px, np.asarray(frame.left).shape[:2])
        hidden |= near_tool & (cur < 0.5)
    keep = ~hidden
    a, b = np.ones(int(keep.sum())), cur[keep]
    judged = int(keep.sum())
    undetermined = ring_judged < max(min_judged * len(cur), 2) or judged < max(min_away * len(cur), 2)
    s = 1.0 if undetermined else simi(a, b)
    return SimiObservation(reference=a, current=b, occluded=float(hidden.mean()), judged=judged, simi=float(s),
                           undetermined=bool(undetermined))
