"""Issue 14 for the suturing gesture: the surgeon edits a throw plan's entry and exit points (parts 3),
a throw plan goes stale when the tissue shifts (part 4) — the needle path through given points, then
the whole gesture on the fake Raven pair (tests/suture_fakes.py: real kinematics, rendered marks)."""

from __future__ import annotations

import numpy as np
import pytest

from core.planning.needle_path import CTX, XI_DEEP, TissueGeometry, plan_fixed, plan_through
from core.tasks.steps import AckRefused
from core.tasks.supervisor import Supervisor, SupervisorConfig
from core.tasks.suturing import SuturingGesture, throw_edit_form
from tests.suture_fakes import FakeSutureRig, answer_suture, edit_shown_plan

TISSUE = TissueGeometry(gamma=np.radians(152.0), l_io=0.0132, w_w=0.0046)


def test_the_path_through_the_optimum_points_is_the_optimum_and_an_edited_entry_is_where_asked():
    opt = plan_fixed(TISSUE, CTX, XI_DEEP)
    same = plan_through(TISSUE, CTX, XI_DEEP, opt.r_s.e_in, opt.r_s.e_out)
    assert same.feasible
    assert abs(same.s0 - opt.s0) < 1e-9 and abs(same.l0 - opt.l0) < 1e-9          # m
    moved = plan_through(TISSUE, CTX, XI_DEEP, opt.r_s.e_in - 0.002, opt.r_s.e_out)
    assert moved.feasible
    assert moved.r_s.e_in == pytest.approx(opt.r_s.e_in - 0.002, abs=1e-9)
    assert moved.r_s.e_out == pytest.approx(opt.r_s.e_out, abs=1e-9)
    assert np.all(moved.upsilon <= 0) and moved.objective > opt.objective        # feasible, not optimal
    # both points on the circle, at the needle's radius from its centre
    path = moved.path
    for P in (path.entry, path.exit):
        assert np.linalg.norm(P - path.centre) == pytest.approx(CTX.r, abs=1e-9)


def test_a_path_that_breaks_the_constraints_is_refused_with_the_constraint():
    opt = plan_fixed(TISSUE, CTX, XI_DEEP)
    wound = plan_through(TISSUE, CTX, XI_DEEP, TISSUE.b + 0.0005, opt.r_s.e_out)     # entry in the wound
    assert not wound.feasible and "entry_on_tissue" in wound.violated
    assert "the entry point falls inside the wound" in wound.reason
    wide = plan_through(TISSUE, CTX, XI_DEEP, -0.030, -0.030)                        # farther apart than d_c
    assert not wide.feasible and "more than the needle diameter" in wide.reason
    with pytest.raises(ValueError, match="finite"):
        plan_through(TISSUE, CTX, XI_DEEP, float("nan"), 0.0)


def test_an_edit_of_the_wrong_form_is_refused_saying_what_is_wrong():
    assert throw_edit_form({"entry_px": [300, 200.5]})["entry_px"].tolist() == [300.0, 200.5]
    for bad, why in (({}, "names entry_px"), ({"GP_px": [1, 2]}, "names entry_px"),
                     ({"entry_px": [1, 2], "e_in_mm": 1.0}, "names entry_px"), ({"entry_px": [1]}, "two finite"),
                     ({"exit_px": [1, float("inf")]}, "two finite"), ({"e_out_mm": "deep"}, "finite number")):
        with pytest.raises(ValueError, match=why):
            throw_edit_form(bad)


# ----------------------------------------------------------------------------- the gesture on the fake pair

CFG = SupervisorConfig(heartbeat_timeout=None, live_frame_period=None, recheck_period=0.3)


def _throw_plan_awaiting_ack(seed: int = 3):
    """The fake pair through the registration to the first throw's plan, awaiting its acknowledgement."""
    rig = FakeSutureRig(seed)
    sup = Supervisor(gesture=SuturingGesture(), rig=rig, config=CFG)
    events: list = []
    sup.add_listener(events.append)
    for _ in range(3000):
        s = sup.snapshot()
        if (s.plan or {}).get("kind") == "suturing-throw" and s.phase == "awaiting_ack":
            return rig, sup, events
        assert not s.finished, s.message
        answer_suture(sup, s)
        sup.tick()
    raise AssertionError("no throw plan awaiting acknowledgement")


def _edit(sup, value):
    return edit_shown_plan(sup, value, 500)


def _joints(rig) -> dict:
    return {n: r.measured_jp().copy() for n, r in rig.robots.items()}


def _entry_uv(plan, cam) -> np.ndarray:
    return cam.project(plan.cam(plan.needle_plan.path.entry)[None])[0]


def test_the_surgeon_drags_the_entry_point_and_the_acknowledgement_binds_to_the_edited_plan():
    rig, sup, events = _throw_plan_awaiting_ack()
    try:
        cam, first = rig.camera, sup.plan
        q0 = _joints(rig)
        view = {p["id"]: p for p in sup.snapshot().view["primitives"]}
        assert view["I_a-1"]["edit"] == "entry_px" and view["O_a-1"]["edit"] == "exit_px"
        uv = _entry_uv(first, cam)
        # refused, each with its reason, and the plan shown is unchanged
        for value, why in (({"entry_px": (uv + [0.0, 40.0]).tolist()}, "px from the entry surface's line"),
                           ({"e_in_mm": first.tissue.b * 1e3 + 1.0}, "the entry point falls inside the wound"),
                           ({"e_in_mm": -200.0}, "more than the needle diameter")):
            kind, reason = _edit(sup, value)
            assert kind == "refused" and why in reason, reason
            assert sup.plan is first
        assert sum(e.kind == "edit_refused" for e in events) == 3
        # dragged 15 px outward along the image: placed on the entry surface's line, re-planned
        drop = uv + [-15.0, 0.0]
        kind, body = _edit(sup, {"entry_px": drop.tolist()})
        assert kind == "plan", body
        edited = sup.plan
        assert edited.digest == body["digest"] != first.digest
        got = _entry_uv(edited, cam)
        assert np.linalg.norm(got - drop) < 4.0            # px: the drop, taken onto the line in the needle plane
        assert edited.needle_plan.r_s.e_in < first.needle_plan.r_s.e_in - 0.001         # ≥ 1 mm farther out
        assert edited.needle_plan.r_s.e_out == pytest.approx(first.needle_plan.r_s.e_out, abs=1e-9)
        [ev] = [e.data for e in events if e.kind == "plan_edited"]
        assert ev["from_digest"] == first.digest and ev["to_digest"] == edited.digest
        assert [e.data["digest"] for e in events if e.kind == "plan"][-2:] == [first.digest, edited.digest]
        # then the exit, in mm: the entry stays where the surgeon put it
        kind, body = _edit(sup, {"e_out_mm": first.needle_plan.r_s.e_out * 1e3 - 1.0})
        assert kind == "plan", body
        both = sup.plan
        assert both.needle_plan.r_s.e_in == pytest.approx(edited.needle_plan.r_s.e_in, abs=1e-9)
        assert both.needle_plan.r_s.e_out == pytest.approx(first.needle_plan.r_s.e_out - 0.001, abs=1e-9)
        with pytest.raises(AckRefused):
            sup.acknowledge("enter-1", first.digest, "test")
        with pytest.raises(AckRefused):
            sup.acknowledge("enter-1", edited.digest, "test")
        for _ in range(20):
            sup.tick()
        for n, q in _joints(rig).items():
            assert np.array_equal(q, q0[n]), f"{n} moved before the edited plan was acknowledged"
        sup.acknowledge("enter-1", both.digest, "test")
        for _ in range(200):
            if sup.snapshot().steps[0]["state"] == "executing":
                break
            sup.tick()
        assert sup.snapshot().steps[0]["state"] == "executing"
        with pytest.raises(Exception, match="already acknowledged"):     # no edit once a step is acknowledged
            sup.edit_plan(both.digest, {"e_in_mm": -5.0}, "surgeon")
    finally:
        sup.close()


def test_a_tissue_shift_before_the_ack_withdraws_the_plan_and_a_fresh_plan_is_proposed():
    rig, sup, events = _throw_plan_awaiting_ack()
    try:
        first = sup.plan
        q0 = _joints(rig)
        for _ in range(120):                               # 1.2 s: four rechecks of the undisturbed scene
            sup.tick()
        assert sup.snapshot().withdrawn is None and sup.plan is first
        rig.disturb((0.003, 0.0))                           # the phantom slid 3 mm across the wound
        for _ in range(200):
            s = sup.snapshot()
            if s.withdrawn is not None:
                break
            sup.tick()
        assert s.withdrawn is not None and s.withdrawn["digest"] == first.digest
        assert "the tissue moved" in s.withdrawn["reason"]
        with pytest.raises(AckRefused, match="withdrawn"):
            sup.acknowledge("enter-1", first.digest, "test")
        for _ in range(300):
            s = sup.snapshot()
            if s.plan is not None and s.plan["digest"] != first.digest and s.phase == "awaiting_ack":
                break
            sup.tick()
        fresh = sup.plan
        assert fresh.digest != first.digest and fresh.index == 1
        moved = np.linalg.norm(fresh.cam(fresh.needle_plan.path.entry) - first.cam(first.needle_plan.path.entry))
        assert 0.002 < moved < 0.004                       # m: the fresh plan's entry moved with the tissue
        for n, q in _joints(rig).items():
            assert np.array_equal(q, q0[n]), f"{n} moved while the plan was stale"
        assert sum(e.kind == "plan_withdrawn" for e in events) == 1
    finally:
        sup.close()


# ----------------------------------------------------------------------------- the tissue's motion from its marks

def _hide(frame, points, camera):
    """The marks at ``points`` (camera frame) covered in both images, as an instrument over them would."""
    import cv2

    out = []
    for img, right in ((frame.left, False), (frame.right, True)):
        img = img.copy()
        for uv in camera.project(np.atleast_2d(points), right=right):
            u, v = int(round(uv[0])), int(round(uv[1]))
            cv2.circle(img, (u, v), 9, (90, 90, 95), -1)                # the grey of a tool shaft
        out.append(img)
    return out


def test_the_tissue_motion_from_the_marks_in_view_and_the_tissue_carried_by_it():
    from core.perception.tissue_tracking import carry_tissue, mark_points, track_marks, track_tissue

    rig = FakeSutureRig(3)
    cam = rig.camera
    f0 = rig.render()
    tis = track_tissue(f0.left, f0.right, cam, entry_side="left")
    ref = mark_points(tis)
    still = track_marks(f0.left, f0.right, cam, ref)
    assert len(still.matched) == 9 and still.moved(ref).max() < 1e-6                   # m
    T0 = rig.phantom["T_C_T"].copy()
    rig.disturb((0.002, 0.0))                                       # 2 mm across the wound
    shift = rig.phantom["T_C_T"][:3, 3] - T0[:3, 3]
    f1 = rig.render()
    m = track_marks(f1.left, f1.right, cam, ref)
    assert len(m.matched) == 9
    carried = ref @ m.T[:3, :3].T + m.T[:3, 3]
    assert np.abs(np.linalg.norm(carried - ref - shift, axis=1)).max() < 0.15e-3      # m, against the truth
    # stitch 1's entry mark hidden by an instrument: the other eight give the same motion
    left, right = _hide(f1, carried[5], cam)
    m8 = track_marks(left, right, cam, ref)
    assert len(m8.matched) == 8 and 5 not in m8.matched
    assert np.abs(m8.moved(ref) - m.moved(ref)).max() < 0.1e-3
    assert len(track_marks(*_hide(f1, carried[[0, 3, 5, 7]], cam), cam, ref).matched) == 5
    with pytest.raises(ValueError, match="only 4 of the 9 marks"):
        track_marks(*_hide(f1, carried[[0, 3, 5, 7, 8]], cam), cam, ref)
    # the plan's tissue carried by that motion ≈ the tissue tracked on the shifted render
    again = track_tissue(f1.left, f1.right, cam, entry_side="left")
    moved = carry_tissue(tis, m8.T, cam)
    for a, b in zip(moved.stitches, again.stitches):
        for name in ("I_d", "O_d", "E_i", "E_o"):
            assert np.linalg.norm(getattr(a, name) - getattr(b, name)) < 0.2e-3, name          # m
        assert np.linalg.norm(a.T_C_S[:3, 3] - b.T_C_S[:3, 3]) < 0.2e-3
    assert moved.gamma == tis.gamma and moved.stitches[0].l_io == tis.stitches[0].l_io
