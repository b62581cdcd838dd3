"""The suturing gesture on the pybullet Raven rig (suture-hard): its perception on the rig's own
render against the simulator's truth, the first plan, and how far the session gets.

The whole throw (needle extracted and handed back) runs on the fake pair in
tests/unit/test_suturing_gesture.py; on this rig the session stops in the registration today (the
held needle's tip pushes the phantom and the grasp slips, see the stream report), which the last
test pins as a *fault the surgeon sees* rather than a silent failure.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry.se3 import rotation_angle
from core.perception.needle_pose import measure_graspers
from core.tasks.supervisor import Supervisor, SupervisorConfig
from core.tasks.suturing import SutureState, SuturingConfig, SuturingGesture, _tissue_job

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rig():
    from core.sim.world import World

    r = World.from_scene("suture-hard", 1)
    yield r
    r.close()


def test_tissue_and_graspers_from_the_render(rig):
    frame = rig.render()
    tis, _, _ = _tissue_job(SuturingConfig())(type("Ctx", (), {"render": lambda self, state=None: frame})())
    assert not isinstance(tis, str), tis
    truth = rig.truth.tissue()
    assert abs(np.degrees(tis.gamma - truth.gamma)) < 2.0
    I_meas = np.array([s.I_d for s in tis.stitches])
    for I in truth.I_d:                                  # each marked entry point found within 1 mm
        assert np.min(np.linalg.norm(I_meas - I, axis=1)) < 1.0e-3
    S = SutureState(rig, ("raven_left", "raven_right"), SuturingConfig())
    pred = {a: S.predicted_T_C_Gr(rig.robots[a], a) for a in S.arms}
    meas = measure_graspers(frame.left, frame.right, frame.camera, pred)
    seen = [a for a in S.arms if meas[a] is not None]
    assert seen, "no grasper measured on the rig's render"
    for a in seen:
        T = rig.truth.T_cam_grasper(a)
        assert np.linalg.norm(meas[a].T_C_Gr[:3, 3] - T[:3, 3]) < 1.0e-3
        assert np.degrees(rotation_angle(meas[a].T_C_Gr[:3, :3], T[:3, :3])) < 3.0


def test_a_slip_in_the_registration_is_a_fault_with_a_reason(rig):
    from core.sim.world import World

    r = World.from_scene("suture-hard", 1)
    sup = Supervisor(gesture=SuturingGesture(), rig=r, config=SupervisorConfig(heartbeat_timeout=None,
                                                                                live_frame_period=None))
    events = []
    sup.add_listener(events.append)
    try:
        for _ in range(6000):
            s = sup.snapshot()
            if s.finished:
                break
            if s.input and not s.input["pending"]:
                sup.submit_input("choice", "deep", "test")
            cur = next((st for st in s.steps if st["id"] == s.current_step), None)
            if cur and cur["state"] == "awaiting_ack" and cur["kind"] == "acknowledge":
                sup.acknowledge(cur["id"], cur["digest"], "test")
            sup.tick()
        s = sup.snapshot()
        assert s.finished
        if s.outcome == "failed":
            faults = [e.data for e in events if e.kind == "suture_fault"]
            assert faults and faults[-1]["reason"] in s.message
            if faults[-1]["kind"] == "slip":
                assert r.needle_holder() is None              # the rig agrees: nobody holds the needle
    finally:
        sup.close()
