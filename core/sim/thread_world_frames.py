"""Stereo frames of the pybullet thread world with ground truth from the bodies' state.

:func:`render_thread_frame` builds the thread world of :func:`~core.sim.thread_scenes.sample_thread_scene`
(seed), lets the thread settle (it lies in its rest shape; the physics runs until the chain is
at rest and asleep, or ``settle`` seconds), renders the stereo pair with the world's endoscope
and returns a :class:`~core.sim.thread_images.ThreadSample` — the same record the image
generator gives, so the thread U-Net's training and evaluation code reads either:

* ``curve``: the chain's centreline (link joints, cut tip first, from the links' poses after
  the physics), resampled every ``CURVE_STEP`` (0.25 mm), in the true left-camera frame (m);
  ``length`` is the resampled polyline's length (as the generator's);
* ``mask_left`` / ``mask_right``: the renderer's segmentation (pixels whose centre the thread's
  silhouette covers — the generator's definition of a thread pixel);
* ``index_left`` / ``index_right``: for each thread pixel, the index into ``curve`` of the
  nearest centreline sample of the link seen there (from the render's per-body segmentation);
* ``tip_left`` / ``tip_right``: the cut tip projected by the true camera; ``normals``: the
  tissue's normals under the curve, towards the camera; ``crossings``: (lower, upper) arc
  lengths of each self-crossing of the curve's left-image projection, the upper strand being
  the nearer one; ``distractors``: ``("tool_shaft",)`` when the tool is in the left image.

``camera`` is the true camera model. With ``calibration=True`` the scene keeps its calibration
error and the images are those a gesture would see (the curve stays the truth); by default the
scene's calibration section is dropped (a perfectly calibrated rig) — the images are the same
either way, only ``world.camera`` differs. Seeds from ``HELD_OUT_SEED_START`` (1 000 000) on are
held out, as in the generator.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from core.geometry.polyline import resample, self_crossings
from core.geometry.se3 import transform_points
from core.sim.thread_images import CURVE_STEP, HELD_OUT_SEED_START, ThreadSample

__all__ = ["render_thread_frame", "thread_ground_truth", "HELD_OUT_SEED_START"]


def render_thread_frame(seed: int, *, settle: float = 1.0, calibration: bool = False, renderer=None,
                        spec=None) -> ThreadSample:
    """One stereo frame of the thread world drawn from ``seed`` with its ground truth.

    Args:
        seed: non-negative integer; the scene (:func:`sample_thread_scene`) and the World's
            trial draws come from it.
        settle: most simulated seconds of physics before the frame (it stops as soon as the
            thread is asleep; 0: the thread as laid out).
        calibration: keep the scene's calibration error model (see module docstring).
        renderer: a :class:`~core.sim.render.StereoRenderer` to reuse (it is switched to this
            scene); None: one is made and closed here.
        spec: render this thread scene instead of the sampled one (``seed`` still seeds the World).
    """
    from core.sim.render import StereoRenderer
    from core.sim.thread_scenes import sample_thread_scene
    from core.sim.world import World

    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not settle >= 0:
        raise ValueError(f"settle must be non-negative (s), got {settle!r}")
    spec = sample_thread_scene(int(seed)) if spec is None else spec
    if spec.thread is None:
        raise ValueError(f"scene {spec.name!r} has no thread")
    if not calibration:
        spec = replace(spec, calibration=None)
    with World(spec, seed=int(seed)) as world:
        for _ in range(int(round(settle / world.control_period / 10))):
            if world.thread.sleeping():
                break
            world.step(10)
        state = world.snapshot()
        points = world.thread_points_cam()
        own = renderer is None
        if own:
            renderer = StereoRenderer(world.spec, visuals=world.visuals())
        else:
            renderer.set_scene(world.spec, visuals=world.visuals())
        try:
            lab = renderer.render_labelled(state)
        finally:
            if own:
                renderer.close()
        return thread_ground_truth(world.spec, points, lab, seed=int(seed))


def thread_ground_truth(spec, points_cam: np.ndarray, lab, *, seed: int) -> ThreadSample:
    """The :class:`ThreadSample` of a labelled render (``StereoRenderer.render_labelled``) of a
    thread world whose chain joints are ``points_cam`` ((n + 1)×3, true camera frame)."""
    from core.sim.render import camera_model
    from core.sim.thread_body import tissue_normal

    cam = camera_model(spec)
    f = lab.frame
    curve, s = resample(np.asarray(points_cam, dtype=float), CURVE_STEP, min_segments=2)
    n_links = len(points_cam) - 1
    link_of_sample = np.minimum((s / (s[-1] / n_links)).astype(int), n_links - 1)
    T_wc = np.asarray(f.T_world_cam, dtype=float)
    P_w = transform_points(T_wc, curve)
    nw = tissue_normal(spec.tissue, P_w[:, 0], P_w[:, 1])
    normals = nw @ T_wc[:3, :3]                              # world → camera (rotation only)
    normals *= np.where((normals * curve).sum(1) > 0, -1.0, 1.0)[:, None]   # towards the camera
    thread_id = f.labels["thread"]
    link_keys = {i: int(k.split("link")[1]) for i, k in enumerate(lab.keys) if k.startswith("thread/link")}
    masks, indices, tips = [], [], []
    for right, seg, body in ((False, f.segmentation, lab.body_left), (True, lab.segmentation_right, lab.body_right)):
        mask = seg == thread_id
        index = np.full(mask.shape, -1, dtype=np.int32)
        uv = cam.project(curve, right=right)
        vs, us = np.nonzero(mask)
        links = np.array([link_keys.get(int(b), -1) for b in body[vs, us]], dtype=int)
        for k in np.unique(links):
            sel = np.nonzero(links == k)[0]
            cand = np.nonzero(link_of_sample == k)[0] if k >= 0 else np.arange(len(curve))
            d = (us[sel, None] - uv[cand, 0][None]) ** 2 + (vs[sel, None] - uv[cand, 1][None]) ** 2
            index[vs[sel], us[sel]] = cand[np.argmin(d, axis=1)]
        masks.append(mask)
        indices.append(index)
        tips.append(uv[0])
    crossings = _crossings_from_curve(cam, curve, s)
    tool = bool((f.segmentation == f.labels["tool"]).any())
    length = float(np.linalg.norm(np.diff(curve, axis=0), axis=1).sum())
    return ThreadSample(seed=int(seed), shape=spec.thread.shape, length=length, diameter=spec.thread.diameter,
                        camera=cam, left=f.left, right=f.right, mask_left=masks[0], mask_right=masks[1], curve=curve,
                        normals=normals, tip_left=tips[0], tip_right=tips[1], index_left=indices[0],
                        index_right=indices[1], crossings=crossings, distractors=("tool_shaft",) if tool else (),
                        tissue=spec.tissue.kind)


def _crossings_from_curve(cam, curve: np.ndarray, s: np.ndarray) -> np.ndarray:
    """K×2 (lower, upper) arc lengths of the self-crossings of the curve's left-image projection."""
    step = max(1, int(round(0.001 / CURVE_STEP)))           # 1 mm polyline for the search
    idx = np.arange(0, len(curve), step)
    if idx[-1] != len(curve) - 1:
        idx = np.append(idx, len(curve) - 1)
    uv = cam.project(curve[idx])
    out = []
    for i, ti, j, tj in self_crossings(uv):
        sa = s[idx[i]] + ti * (s[idx[i + 1]] - s[idx[i]])
        sb = s[idx[j]] + tj * (s[idx[j + 1]] - s[idx[j]])
        za = np.interp(sa, s, curve[:, 2])
        zb = np.interp(sb, s, curve[:, 2])
        out.append((sb, sa) if za < zb else (sa, sb))          # the nearer pass is the upper one
    return np.array(sorted(out, key=lambda c: min(c)), dtype=float).reshape(-1, 2)
