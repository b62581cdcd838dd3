"""detect_thread (frame + click → thread, 3D curve, grasp, plan, or a refusal with its reason) and
the vision check's inputs (eq. 20), on generated stereo pairs with a fake segmenter that returns
the render's exact masks (the U-Net itself is tested in tests/sim/test_thread_model.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.geometry.camera import StereoFrame
from core.perception.thread_pipeline import ThreadDetection, ThreadRefusal, detect_thread, simi_observe, simi_reference
from core.planning.thread_grasp import grasped
from core.sim.thread_images import render_thread_sample


class ExactMasks:
    """A fake segmenter: the render's ground-truth mask of whichever of its two images it is given."""

    def __init__(self, sample, left=None, right=None):
        self.by_image = {sample.left.tobytes(): sample.mask_left if left is None else left,
                         sample.right.tobytes(): sample.mask_right if right is None else right}

    def __call__(self, image):
        return self.by_image[np.ascontiguousarray(image).tobytes()]


@pytest.fixture(scope="module")
def sample():
    return render_thread_sample(2_000_500, shape="one_crossing", length=0.11)


def _frame(s) -> StereoFrame:
    return StereoFrame(left=s.left, right=s.right, camera=s.camera)


def test_detect_thread_returns_the_thread_its_3d_curve_grasp_and_plan(sample):
    s = sample
    d = detect_thread(_frame(s), s.tip_left + np.array([5.0, -5.0]), ExactMasks(s))
    assert isinstance(d, ThreadDetection)
    assert abs(d.thread.length - s.length) < 0.002                               # 3D length within 2 mm
    assert np.linalg.norm(d.left.pixels[0] - s.tip_left) < 2.0
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(s.curve, axis=0), axis=1))])
    g_true = s.curve[int(np.searchsorted(arc, 0.025))]
    assert np.linalg.norm(d.grasp.X_g - g_true) < 0.0015                           # 25 mm from the tip
    assert len(d.plan.trials) == 25
    k = d.pixels_tip_to_grasp
    assert np.linalg.norm(k[0] - d.left.pixels[0]) < 1e-9
    assert np.linalg.norm(k[-1] - s.camera.project(d.grasp.X_g[None])[0]) < 3.0    # ends at the grasp point
    assert {"segment", "trace", "reconstruct", "grasp", "total"} <= set(d.timings_ms)


@pytest.mark.parametrize("click,stage,words", [
    ((700.0, 100.0), "input", "outside"),
    ((np.nan, 3.0), "input", "finite"),
    ("here", "input", "pixels"),
])
def test_bad_clicks_are_refused_with_the_reason(sample, click, stage, words):
    r = detect_thread(_frame(sample), click, ExactMasks(sample))
    assert isinstance(r, ThreadRefusal) and r.stage == stage and words in r.reason


def test_a_click_far_from_the_thread_or_a_lost_thread_is_refused_with_the_reason(sample):
    s = sample
    far = np.array([5.0, 5.0]) if np.hypot(*(s.tip_left - 5)) > 100 else np.array([630.0, 470.0])
    r = detect_thread(_frame(s), far, ExactMasks(s))
    assert isinstance(r, ThreadRefusal) and r.stage == "trace_left" and "no thread end within" in r.reason
    empty = np.zeros_like(s.mask_left)
    r = detect_thread(_frame(s), s.tip_left, ExactMasks(s, right=empty))
    assert isinstance(r, ThreadRefusal) and r.stage == "segmentation" and "right image" in r.reason
    half = s.mask_right & (np.arange(s.mask_right.shape[1])[None] < s.tip_right[0] + 40)   # the right thread cut short
    r = detect_thread(_frame(s), s.tip_left, ExactMasks(s, right=half))
    assert isinstance(r, ThreadRefusal) and r.stage == "reconstruct" and "differ too much" in r.reason


# ----------------------------------------------------------------------------- SIMI inputs

class BlueThread:
    """A fake segmenter of the scene below: the thread is the saturated blue pixels."""

    def __call__(self, image):
        im = image.astype(int)
        return (im[..., 2] > 150) & (im[..., 0] < 90) & (im[..., 1] < 90)


def _scene(thread_shift: float = 0.0, tool: tuple[int, int, int] | None = None, seed: int = 0) -> np.ndarray:
    """Textured pink tissue with a blue thread along a gentle arc; the thread moved across by
    ``thread_shift`` px (carried away when large), a grey tool disc (centre u, v, radius) on top."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 1, (480, 640)).astype(np.float32), (0, 0), 3.0)
    img = np.stack([200 + 40 * tex, 120 + 30 * tex, 130 + 30 * tex], axis=-1)
    u = np.arange(150, 450, dtype=float)
    v = 240 + 30 * np.sin(u / 60.0) + thread_shift
    pts = np.round(np.stack([u, v], axis=1) * 16).astype(np.int32)
    img = np.clip(img, 0, 255).astype(np.uint8)
    cv2.polylines(img, [pts], False, (40, 40, 220), 3, cv2.LINE_AA, shift=4)
    if tool is not None:
        cv2.circle(img, tool[:2], tool[2], (150, 150, 155), -1)
    return img


def _frame_of(img):
    s = render_thread_sample(2_000_501)     # only its camera
    return StereoFrame(left=img, right=img, camera=s.camera)


def _reference():
    u = np.arange(150, 300, dtype=float)                       # the tip (u = 150) to the grasp point
    return np.stack([u, 240 + 30 * np.sin(u / 60.0)], axis=1)


def test_simi_reads_a_thread_that_stayed_as_not_grasped_and_one_carried_away_as_grasped():
    seg = BlueThread()
    ref = simi_reference(_frame_of(_scene()), _reference(), seg)
    stayed = simi_observe(ref, _frame_of(_scene(seed=0)), seg)
    nudged = simi_observe(ref, _frame_of(_scene(thread_shift=1.5)), seg)      # the jaws touched it
    carried = simi_observe(ref, _frame_of(_scene(thread_shift=60.0)), seg)
    assert stayed.simi > 0.95 and not grasped(stayed.simi)
    assert nudged.simi > 0.8 and not grasped(nudged.simi)
    assert carried.simi < 0.0 and grasped(carried.simi)
    assert stayed.occluded == 0.0 and not stayed.undetermined


def test_a_tool_entering_the_patch_does_not_read_as_a_grasp():
    seg = BlueThread()
    ref = simi_reference(_frame_of(_scene()), _reference(), seg)
    # the empty jaws over the grasp end of the patch: the thread under them is hidden, not gone
    tool = simi_observe(ref, _frame_of(_scene(tool=(280, 250, 45))), seg)
    assert tool.occluded > 0.15 and not tool.undetermined
    assert tool.simi > 0.8 and not grasped(tool.simi)
    # the image-patch SIMI the plan had before (simi_patch) reads that as a move
    from core.planning.thread_grasp import simi_patch
    assert simi_patch(_scene(), _scene(tool=(280, 250, 45)), _reference()) < 0.9
    # the tool over the whole patch: nothing to judge, never a grasp
    covered = simi_observe(ref, _frame_of(_scene(tool=(225, 245, 140))), seg)
    assert covered.undetermined and covered.simi == 1.0 and not grasped(covered.simi)
    # carried away with the tool still in the patch: a grasp
    both = simi_observe(ref, _frame_of(_scene(thread_shift=60.0, tool=(280, 250, 45))), seg)
    assert grasped(both.simi)


def _shaft_scene(thread_shift: float = 0.0, lost_px: int = 0, edge_u: int = 230) -> np.ndarray:
    """:func:`_scene` with a grey shaft over u ≥ ``edge_u`` and the thread's ``lost_px`` just
    beside the shaft's edge painted over with the tissue — the network losing the thread along
    the tool's edge, as on the bench's seed 5 000 021."""
    img = _scene(thread_shift=thread_shift)
    if lost_px:
        clean = _scene(thread_shift=1e3)                      # the same tissue with the thread out of view
        img[:, edge_u - lost_px:edge_u] = clean[:, edge_u - lost_px:edge_u]
    img[150:400, edge_u:] = (150, 150, 155)
    return img


def _shaft_mask(edge_u: int) -> np.ndarray:
    m = np.zeros((480, 640), bool)
    m[150:400, edge_u:] = True
    return m


def test_thread_lost_beside_the_tools_edge_is_hidden_where_the_kinematics_put_the_tool():
    """Bench seed 5 000 021's false grasp: the jaws closed beside the thread, the shaft ended over
    the patch and the thread was lost for a few pixels along its edge, where the ring of tissue
    around them reaches only partly onto the tool (its change averages under the threshold): those
    few pixels read as 'gone' and eq. 20 fell under 0.8. With the instrument's silhouette from the
    robot's kinematics (8 px off the rendered shaft, as the hand-eye error moves it), the pixels
    near the tool are hidden: not a grasp. A thread carried away still reads as a grasp."""
    seg = BlueThread()
    ref = simi_reference(_frame_of(_scene()), _reference(), seg)
    after = _frame_of(_shaft_scene(lost_px=10))
    blind = simi_observe(ref, after, seg)                        # without the kinematics: a false grasp
    assert blind.occluded > 0.3 and not blind.undetermined and grasped(blind.simi)
    tool = _shaft_mask(238)                                      # predicted 8 px into the shaft
    seen = simi_observe(ref, after, seg, tool=tool)
    assert not seen.undetermined and seen.simi > 0.95 and not grasped(seen.simi)
    assert seen.occluded > blind.occluded
    # the thread carried away with the shaft still over the patch: a grasp, with the tool known
    carried = simi_observe(ref, _frame_of(_shaft_scene(thread_shift=60.0)), seg, tool=tool)
    assert not carried.undetermined and carried.simi < -0.9 and grasped(carried.simi)
    # the shaft over most of the patch and the thread carried away (5 000 021's true grasp at trial
    # 15): the pixels near the tool are suspect, not hidden — the rest, all gone, still say grasped
    wide = simi_observe(ref, _frame_of(_shaft_scene(thread_shift=60.0, edge_u=205)), seg, tool=_shaft_mask(213))
    assert wide.judged < 0.3 * len(ref.pixels) and not wide.undetermined and grasped(wide.simi)
    # a tool silhouette of the wrong size is refused, not read
    with pytest.raises(ValueError, match="tool mask"):
        simi_observe(ref, after, seg, tool=tool[:200])


def test_simi_inputs_refuse_what_they_cannot_use():
    seg = BlueThread()
    with pytest.raises(ValueError, match="two finite"):
        simi_reference(_frame_of(_scene()), np.array([[1.0, np.nan]]), seg)
    ref = simi_reference(_frame_of(_scene()), _reference(), seg)
    with pytest.raises(ValueError, match="does not contain"):
        simi_observe(ref, _frame_of(_scene()[:200, :200]), seg)


def _loop_cut_pair(gap_px: float):
    """Synthetic one-crossing thread (tests/unit/_thread_curves) whose loop lost ``gap_px`` of its
    first arm just after the crossing, in both images: (frame, fake segmenter, click, true length)."""
    from tests.unit._thread_curves import CAMERA, draw_mask, synth_curve

    P, thick, _ = synth_curve(0, "one_crossing", 0.11)
    masks = []
    for right in (False, True):
        truth = CAMERA.project(P, right=right)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))])
        far = np.abs(np.arange(len(P))[:, None] - np.arange(len(P))[None]) > 100
        d = np.where(far, np.linalg.norm(truth[:, None] - truth[None], axis=2), np.inf)
        i = min(np.unravel_index(np.argmin(d), d.shape))
        lost = (arc > arc[i] + 4.0) & (arc < arc[i] + 4.0 + gap_px)
        masks.append(draw_mask(P, thick, right=right) & ~draw_mask(P[lost], thick + 0.0004, right=right))
    left, right = np.zeros((480, 640, 3), np.uint8), np.full((480, 640, 3), 1, np.uint8)

    class Masks:
        def __call__(self, image):
            return masks[int(image[0, 0, 0])]

    length = float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())
    return StereoFrame(left=left, right=right, camera=CAMERA), Masks(), CAMERA.project(P[:1])[0] + 5.0, length


def test_a_thread_untraced_beyond_the_grasp_point_is_planned_and_says_so_nearer_it_is_refused():
    """The coverage check in detect_thread: the loop both images skip lies beyond the grasp point
    (25 mm from the tip; the crossing is about half-way): the plan stands on the whole tip-to-grasp
    stretch, and the detection says the thread is not traced whole (its length is the traced part's).
    With the grasp point beyond the skipped loop, the grasp point's arc length would be wrong:
    refused, with the coverage reason."""
    from dataclasses import replace

    from core.perception.thread_pipeline import ThreadPipelineConfig

    frame, seg, click, length = _loop_cut_pair(41.0)
    d = detect_thread(frame, click, seg)
    assert isinstance(d, ThreadDetection), d
    assert d.untraced.startswith("beyond the grasp point: left image: the traced thread leaves")
    assert d.thread.length < 0.8 * length
    far = ThreadPipelineConfig(grasp=replace(ThreadPipelineConfig().grasp, grasp_distance=0.07))
    r = detect_thread(frame, click, seg, far)
    assert isinstance(r, ThreadRefusal) and r.stage == "trace_coverage"
    assert "untraced" in r.reason and "left image" in r.reason
    f2, s2, c2, _ = _loop_cut_pair(26.0)                       # a gap the loop splice bridges: whole
    whole = detect_thread(f2, c2, s2)
    assert isinstance(whole, ThreadDetection) and whole.untraced == ""
    assert abs(whole.thread.length - length) < 0.03 * length
