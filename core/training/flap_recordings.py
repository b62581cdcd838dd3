"""Simulated endoscope *recordings* in the layout ``assent train flap --data DIR`` reads.

There are no real recordings in this project. To exercise the path a lab with its own endoscope
videos takes, this writes stand-ins: each recording is one randomised scene
(:func:`core.sim.scenes.sample_flap_scene` of its own seed; a share of them without any flap)
filmed for ``frames`` frames while the endoscope drifts slowly (a smooth random walk of a few
millimetres and degrees) and, where the scene has its tool in view, the tool moves — so frames of
one recording are alike, as consecutive video frames are, and a validation split must hold out
whole recordings. They are simulator renders, not real endoscope images, and say so in
``DIR/source.json``.

Layout (one folder per recording)::

    DIR/source.json                       what this is, how it was made
    DIR/<recording>/images/<frame>.png    the colour depth map (DM, paper 003 §II-A) of the frame
    DIR/<recording>/masks/<frame>.png     the flap label (255 flap, 0 not)
    DIR/<recording>/tools/<frame>.png     the instrument label (paper 003 labels tools too; optional)
    DIR/<recording>/disparity/<frame>.png SGBM disparity ×16, 16-bit (optional)
    DIR/<recording>/left/<frame>.jpg      the left image, for looking at (optional)

``python -m core.training.flap_recordings DIR --recordings 16 --frames 12 --seed 60001``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from core.bench.common import progress
from core.perception.stereo import StereoConfig, colour_depth_map, compute_disparity

#: recordings' scene seeds start here by default (apart from the U-Net's training and held-out seeds)
DEFAULT_SEED = 60001
#: share of the recordings whose scene has no flap
FLAP_FREE_SHARE = 0.25


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    z = target - eye
    z /= np.linalg.norm(z)
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    T[:3, 3] = eye
    return T


def recording_states(spec, frames: int, rng: np.random.Generator):
    """``frames`` world states of ``spec`` at rest: the endoscope drifting (eye and target random
    walks of ≈ 1 mm per frame, roll ≈ 0.5° per frame) and, when the tool is in view, its joints too."""
    from core.sim.bodies import WorldState, psm_link_poses, rest_state

    base = rest_state(spec)
    eye0, target0, up0 = (np.asarray(v, dtype=float) for v in (spec.camera.eye, spec.camera.target, spec.camera.up))
    q0 = np.asarray(spec.psm.q_home, dtype=float)
    eye, target, roll, q = eye0.copy(), target0.copy(), 0.0, q0.copy()
    out = []
    for k in range(frames):
        if k:
            eye += rng.normal(0.0, 0.001, 3)
            target[:2] += rng.normal(0.0, 0.001, 2)
            roll += rng.normal(0.0, np.radians(0.5))
            q += rng.normal(0.0, 1.0, 6) * np.array([0.01, 0.01, 0.002, 0.05, 0.03, 0.03])
        c, s = np.cos(roll), np.sin(roll)
        up = np.array([c * up0[0] - s * up0[1], s * up0[0] + c * up0[1], up0[2]])
        poses = dict(base.link_poses)
        if spec.psm.in_view:
            poses.update(psm_link_poses(spec.psm.T_world_base(), q, spec.psm.jaw_home))
        out.append(WorldState.make(t=k * 0.04, link_poses=poses, joints=base.joints, jaws=base.jaws,
                                   T_world_cam=_look_at(eye, target, up)))
    return out


def write_recordings(out_dir: str | Path, recordings: int, frames: int, seed: int = DEFAULT_SEED,
                     stereo: StereoConfig = StereoConfig()) -> Path:
    """Render ``recordings`` simulated recordings of ``frames`` frames into ``out_dir`` (see module
    docstring); recording ``i`` is scene seed ``seed + i``, flap-free when the seed's generator says so."""
    from core.sim.render import StereoRenderer
    from core.sim.scenes import replace, sample_flap_scene

    if recordings < 1 or frames < 1:
        raise ValueError(f"need at least one recording of one frame, got {recordings} × {frames}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    made = []
    for i in progress(range(recordings), "rendering recordings", total=recordings):
        rng = np.random.default_rng([seed + i, 0xF1A9])
        spec = sample_flap_scene(rng, name=f"recording-{seed + i}")
        flap_free = bool(rng.random() < FLAP_FREE_SHARE)
        if flap_free:
            spec = replace(spec, flap=None)
        name = f"rec{seed + i}"
        rec = out_dir / name
        for sub in ("images", "masks", "tools", "disparity", "left"):
            (rec / sub).mkdir(parents=True, exist_ok=True)
        renderer = StereoRenderer(spec)
        try:
            for k, state in enumerate(recording_states(spec, frames, rng)):
                frame = renderer.render(state)
                d = compute_disparity(frame.left, frame.right, frame.camera, stereo)
                stem = f"{k:04d}"
                Image.fromarray(colour_depth_map(d, frame.camera, stereo)).save(rec / "images" / f"{stem}.png")
                Image.fromarray((frame.mask("flap") * 255).astype(np.uint8)).save(rec / "masks" / f"{stem}.png")
                Image.fromarray((frame.mask("tool") * 255).astype(np.uint8)).save(rec / "tools" / f"{stem}.png")
                d16 = np.where(np.isfinite(d), np.clip(np.rint(d * 16), 1, 65535), 0).astype(np.uint16)
                cv2.imwrite(str(rec / "disparity" / f"{stem}.png"), d16)
                Image.fromarray(frame.left).save(rec / "left" / f"{stem}.jpg", quality=90)
        finally:
            renderer.close()
        made.append({"recording": name, "scene_seed": seed + i, "flap_free": flap_free,
                     "placement": None if flap_free else spec.flap.placement, "tool_in_view": spec.psm.in_view})
    (out_dir / "source.json").write_text(json.dumps({
        "what": "SIMULATED recordings (pybullet renders of randomised flap scenes), not real endoscope video: "
                "a stand-in for a lab's own recordings in the layout assent train flap --data reads",
        "made_by": f"python -m core.training.flap_recordings {out_dir} --recordings {recordings} --frames {frames} "
                   f"--seed {seed}",
        "scenes": "core.sim.scenes.sample_flap_scene(numpy.random.default_rng([seed + i, 0xF1A9])); "
                  f"{FLAP_FREE_SHARE:.0%} of the recordings without a flap",
        "frames": "the endoscope drifts ≈ 1 mm and 0.5° per frame, the tool (when in view) moves",
        "stereo": asdict(stereo), "focal_baseline_px_m": 863.0 * 0.005, "recordings": made}, indent=2))
    return out_dir


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="folder to write the recordings into")
    p.add_argument("--recordings", type=int, default=16)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--seed", type=int, default=DEFAULT_SEED)
    a = p.parse_args(argv)
    print(write_recordings(a.out, a.recordings, a.frames, a.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
