"""Issue 14 parts 3–4 for the suturing gesture on the pybullet Raven rig (suture-hard seed 7 000 000,
one session): the first throw's plan awaits its acknowledgement; undisturbed, its rechecks keep it;
the surgeon's edits of its entry point off the tissue line or into the wound are refused with the
reason and nothing moves; an entry dragged outward is re-planned (a new digest; the old one's ack
refused), and the edited entry lies on the true entry flank where it was dropped; then the phantom
slides 3 mm: the plan is withdrawn with the reason, its ack refused, nothing moves, and a fresh plan
of the tissue where it is now is proposed."""

from __future__ import annotations

import numpy as np
import pytest

from core.tasks.steps import AckRefused
from core.tasks.supervisor import Supervisor, SupervisorConfig
from core.tasks.suturing import SuturingGesture
from tests.suture_fakes import answer_suture, edit_shown_plan

pytestmark = pytest.mark.slow

CONFIG = SupervisorConfig(heartbeat_timeout=None, live_frame_period=None, recheck_period=0.5)


def _joints(rig) -> dict:
    return {n: (np.asarray(r.measured_jp(), float).copy(), rig.truth.q_true(n).copy()) for n, r in rig.robots.items()}


def _unmoved(rig, q0) -> None:
    for n, (enc, true) in _joints(rig).items():
        assert np.allclose(enc, q0[n][0], atol=1e-9), f"{n}'s encoders moved"
        assert np.allclose(true, q0[n][1], atol=1e-4), f"{n} moved"          # rad, m (the cable's settling)


def _ticks(sup, seconds: float, until=None):
    for _ in range(int(seconds / sup.control_period)):
        s = sup.snapshot()
        if until is not None and until(s):
            return s
        sup.tick()
    return sup.snapshot()


def _edit(sup, value):
    return edit_shown_plan(sup, value, 2000)


def _entry(plan) -> np.ndarray:
    return plan.cam(plan.needle_plan.path.entry)


def test_suture_entry_edited_then_the_tissue_shifts_before_the_ack():
    from core.sim.world import World

    rig = World.from_scene("suture-hard", 7_000_000)
    sup = Supervisor(gesture=SuturingGesture(), rig=rig, config=CONFIG)
    events: list = []
    sup.add_listener(events.append)
    try:
        for _ in range(int(20.0 / rig.control_period)):
            s = sup.snapshot()
            if s.finished or ((s.plan or {}).get("kind") == "suturing-throw" and s.phase == "awaiting_ack"):
                break
            answer_suture(sup, s)
            sup.tick()
        assert s.current_step == "enter-1" and s.phase == "awaiting_ack", s.message
        first, cam = sup.plan, rig.camera
        q0 = _joints(rig)
        # undisturbed: three rechecks keep the plan (the arms hide a mark; the others are seen again)
        s = _ticks(sup, 1.6)
        assert s.withdrawn is None and sup.plan is first
        # refused edits: off the entry flank's line in the needle plane, into the wound
        uv = cam.project(_entry(first)[None])[0]
        kind, reason = _edit(sup, {"entry_px": (uv + [0.0, 40.0]).tolist()})
        assert kind == "refused" and "px from the entry surface's line" in reason
        kind, reason = _edit(sup, {"e_in_mm": first.tissue.b * 1e3 + 1.0})
        assert kind == "refused" and "the entry point falls inside the wound" in reason
        assert sup.plan is first and sum(e.kind == "edit_refused" for e in events) == 2
        _unmoved(rig, q0)
        # the entry dragged 20 px outward: re-planned through it
        drop = uv + [-20.0, 0.0]
        kind, body = _edit(sup, {"entry_px": drop.tolist()})
        assert kind == "plan", body
        edited = sup.plan
        assert edited.digest == body["digest"] != first.digest
        with pytest.raises(AckRefused):
            sup.acknowledge("enter-1", first.digest, "test")
        P = _entry(edited)
        assert np.linalg.norm(cam.project(P[None])[0] - drop) < 5.0      # px: the drop, onto the needle plane's line
        truth = rig.truth.tissue()
        n = np.cross(truth.I_d[1] - truth.I_d[0], truth.E_i[0] - truth.I_d[0])
        n /= np.linalg.norm(n)
        # m: on the true entry flank (the flank as the planner models it from the marks: 0.3 mm off here)
        assert abs((P - truth.I_d[0]) @ n) < 0.75e-3
        assert np.linalg.norm(P - _entry(first)) > 2e-3                  # m: moved there, away from the optimum
        _unmoved(rig, q0)
        # the phantom slides 3 mm across the wound before the acknowledgement
        rig.disturb((0.003, 0.0))
        s = _ticks(sup, 2.0, until=lambda s: s.withdrawn is not None)
        assert s.withdrawn is not None and s.withdrawn["digest"] == edited.digest, s.message
        assert "the tissue moved" in s.withdrawn["reason"]
        with pytest.raises(AckRefused, match="withdrawn"):
            sup.acknowledge("enter-1", edited.digest, "test")
        s = _ticks(sup, 3.0, until=lambda s: s.plan is not None and s.phase == "awaiting_ack")
        fresh = sup.plan
        assert fresh is not None and fresh.digest not in (first.digest, edited.digest), s.message
        assert 2e-3 < np.linalg.norm(_entry(fresh) - _entry(first)) < 4e-3   # m: planned on the tissue where it is now
        _unmoved(rig, q0)
        again = [e.data for e in events if e.kind == "detection" and e.data.get("replan")]
        assert len(again) == 1 and again[0]["throw"] == 1, again
        kinds = [e.kind for e in events]
        assert kinds.count("plan_withdrawn") == 1 and kinds.count("plan_edited") == 1
    finally:
        sup.close()
