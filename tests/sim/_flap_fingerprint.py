"""Fingerprints of the retraction (flap) scenes: rest renders of the three scene files, and a
World of flap-left seed 0 driven through a short scripted motion (poses and renders hashed).

``python -m tests.sim._flap_fingerprint OUT.json`` records them; ``test_flap_scenes_unchanged``
compares against ``tests/sim/data/flap_fingerprint.json``, recorded with the code before thread
scenes existed (commit 35f2b86), so the retraction figures stay valid bit for bit.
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
