"""Fingerprints of the retraction (flap) scenes: rest renders of the three scene files, and a
World of flap-left seed 0 driven through a short scripted motion (poses and renders hashed).

``python -m tests.sim._flap_fingerprint OUT.json`` records them (``ASSENT_RENDERER=egl`` / ``tiny``);
``test_flap_scenes_render_and_step_bit_for_bit_as_before_thread_scenes`` compares against
``tests/sim/data/flap_fingerprint.json``.

History of the recording:

* commit 35f2b86 (before thread scenes existed): everything.
* issue 16 (two PSMs): the rest renders ("rest") still hash as recorded at 35f2b86, on both
  backends — the second PSM is parked outside the view. The World part ("world_*") was recorded
  again, deliberately: (1) the rig has psm2, whose joint motors Bullet solves in the same
  multibody solver pass as psm1's and the flap's contacts; the pass stops on the pooled residual,
  so once the tool touches the flap its contacts settle differently by ~1 µm (measured: flap poses
  1.5 µm, psm1 joints 7e-13 rad apart after 30 steps of the scripted motion, identical before
  contact); (2) the PSMs' wrist-yaw link now has its inertia in the flap worlds too (q6 moves: the
  open jaws spread across the push); (3) with more bodies in the scene the EGL renderer resolves the
  coincident end walls of neighbouring flap segments differently (159 pixels of "world_t0" change
  colour, its depth and segmentation are unchanged; the tiny renderer's is unchanged).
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
        out["world_poses"] = {k: _h(v) for k, v in sorted(s.link_poses.items())}
        out["world_joints"] = {k: _h(v) for k, v in sorted(s.joints.items())}
        out["world_t1"] = _frame(w.render())
    return out


if __name__ == "__main__":
    fp = fingerprint()
    with open(sys.argv[1], "w") as f:
        json.dump({os.environ.get("ASSENT_RENDERER", "auto"): fp}, f, indent=1)
    print(json.dumps(fp, indent=1)[:800])
