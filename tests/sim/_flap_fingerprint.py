"""Fingerprints of the retraction (flap) scenes: rest renders of the three scene files and the
World of flap-left seed 0 at rest (hashed, bit for bit), and that World after a short scripted
motion (numbers, compared within tolerances).

``python -m tests.sim._flap_fingerprint OUT.json`` records them (``ASSENT_RENDERER=egl`` / ``tiny``);
the test in test_world.py compares against ``tests/sim/data/flap_fingerprint.json``.

Why the motion is compared within tolerances, not hashed: float noise (another CPU's maths
kernels) must not fail it, while any change of the world's behaviour must — a 1e-9 m nudge of the
motion moves every pose by < 1e-8 m and flips no pixel of the segmentation, so poses within
1e-5 m, joints within 1e-5 and pixel counts per body within 0.1 % of the image are tight. (The CI
failure that led here was not the CPU: a thread world built earlier in the same process had left
Bullet's process-wide contact breaking threshold at 0.3 mm, which moved the flap by 94 µm; the
flap worlds now set it themselves, and test_world checks that order.)

History of the recording:

* commit 35f2b86 (before thread scenes existed): everything.
* issue 16 (two PSMs): the rest renders ("rest") still hash as recorded at 35f2b86, on both
  backends — the second PSM is parked outside the view. The World part ("world_*") was recorded
  again, deliberately: (1) the rig has psm2 (new bodies and joints in the snapshot), whose joint
  motors Bullet solves in the same multibody solver pass as psm1's and the flap's contacts; the
  pass stops on the pooled residual, so once the tool touches the flap its contacts settle
  differently by ~1 µm (measured: flap poses 1.5 µm, psm1 joints 7e-13 rad apart after 30 steps of
  the scripted motion, identical before contact); (2) the PSMs' wrist-yaw link now has its inertia
  in the flap worlds too (q6 moves: the open jaws spread across the push); (3) with more bodies in
  the scene the EGL renderer resolves the coincident end walls of neighbouring flap segments
  differently (159 pixels of "world_t0" change colour, its depth and segmentation are unchanged;
  the tiny renderer's "world_t0" is unchanged). Against the 35f2b86 recording, after the motion:
  psm1's q6 0.070 rad (2), the flap segments' pose entries ≤ 2e-4, ≤ 74 pixels per body; poses,
  joints and pixel counts per body recorded for both backends in main's format (psm2's included).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys

import numpy as np

SCENES = ("flap-left", "flap-right", "flap-bottom")


def _h(a) -> str:
    a = np.ascontiguousarray(a)
    return hashlib.sha256(str(a.dtype).encode() + str(a.shape).encode() + a.tobytes()).hexdigest()[:16]


def _frame(f) -> dict:
    return {"left": _h(f.left), "right": _h(f.right), "depth": _h(f.depth), "seg": _h(f.segmentation)}


def fingerprint() -> dict:
    from core.geometry.se3 import make_T
    from core.sim.render import StereoRenderer
    from core.sim.scenes import load_scene
    from core.sim.world import World

    out: dict = {"rest": {}}
    for name in SCENES:
        r = StereoRenderer(load_scene(name))
        out["rest"][name] = _frame(r.render())
        out["backend"] = r.backend
        r.close()
    with World.from_scene("flap-left", seed=0) as w:
        out["world_t0"] = _frame(w.render())
        T = w.psm.measured_cp().copy()
        T[:3, 3] += w.psm.T_world_base[:3, :3].T @ np.array([0.01, -0.005, -0.03])
        w.psm.jaw.open()
        w.psm.move_cp(T @ make_T(p=(0, 0, 0)), speed=0.04)
        w.step(120)
        s = w.snapshot()
        out["world_poses"] = {k: np.asarray(v, float)[:3, :4].round(9).ravel().tolist()
                              for k, v in sorted(s.link_poses.items())}
        out["world_joints"] = {k: np.asarray(v, float).round(9).tolist() for k, v in sorted(s.joints.items())}
        f = w.render()
        ids, counts = np.unique(f.segmentation, return_counts=True)
        out["world_t1_seg_counts"] = {str(i): int(c) for i, c in zip(ids, counts)}
        out["world_t1_depth_mean"] = round(float(np.nanmean(f.depth)), 9)
    return out


HASHED = ("rest", "backend", "world_t0")


def compare(now: dict, recorded: dict) -> list[str]:
    """Differences between two fingerprints beyond the tolerances above (empty when equal)."""
    bad = [f"{k} differs" for k in HASHED if now.get(k) != recorded.get(k)]
    for k in ("world_poses", "world_joints"):
        if now[k].keys() != recorded[k].keys():
            bad.append(f"{k}: bodies {sorted(now[k])} != {sorted(recorded[k])}")
            continue
        for name, v in now[k].items():
            d = float(np.abs(np.subtract(v, recorded[k][name])).max())
            if d > 1e-5:
                bad.append(f"{k}[{name}] moved by {d:.2e}")
    n = sum(recorded["world_t1_seg_counts"].values())
    for i in set(now["world_t1_seg_counts"]) | set(recorded["world_t1_seg_counts"]):
        d = abs(now["world_t1_seg_counts"].get(i, 0) - recorded["world_t1_seg_counts"].get(i, 0))
        if d > 1e-3 * n:
            bad.append(f"body {i} covers {d} pixels more or less after the motion")
    if abs(now["world_t1_depth_mean"] - recorded["world_t1_depth_mean"]) > 1e-5:
        bad.append("mean depth after the motion differs")
    return bad


if __name__ == "__main__":
    fp = fingerprint()
    with open(sys.argv[1], "w") as f:
        json.dump({os.environ.get("ASSENT_RENDERER", "auto"): fp}, f, indent=1)
    print(json.dumps(fp, indent=1)[:800])
