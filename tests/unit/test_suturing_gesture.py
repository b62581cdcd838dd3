"""The suturing gesture's program, executors and faults on the fake Raven-pair rig (tests/suture_fakes.py):
real kinematics, the cable error, rendered markers; no pybullet."""

from __future__ import annotations

import numpy as np
import pytest

from core.tasks.steps import AckRefused
from core.tasks.supervisor import Supervisor, SupervisorConfig
from core.tasks.suturing import PRESETS, SuturingGesture, parse_throws, preset_xi
from tests.suture_fakes import FakeSutureRig

CFG = SupervisorConfig(heartbeat_timeout=None, live_frame_period=None)


def test_inputs_refused_with_a_reason():
    assert preset_xi("deep") is PRESETS["deep"]
    with pytest.raises(ValueError, match="unknown suture preset 'shallow'"):
        preset_xi("shallow")
    assert parse_throws("2", 2) == 2
    with pytest.raises(ValueError, match="at least one throw"):
        parse_throws("0", 2)
    with pytest.raises(ValueError, match="marks only 2 entry/exit pairs"):
        parse_throws(3, 2)
    with pytest.raises(ValueError, match="whole number"):
        parse_throws("two", 2)


class Surgeon:
    """Answers inputs, acknowledges each step, holds the pedal through hold-to-run steps; logs the
    simulator's needle truth per tick (for the checks only)."""

    def __init__(self, sup: Supervisor, rig: FakeSutureRig, preset: str = "deep", hook=None) -> None:
        self.sup, self.rig, self.preset, self.hook = sup, rig, preset, hook
        self.truth: list[tuple[float, str, np.ndarray]] = []
        self.events: list = []
        sup.add_listener(self.events.append)

    def run(self, max_ticks: int = 6000):
        sup = self.sup
        for _ in range(max_ticks):
            s = sup.snapshot()
            if s.finished:
                return s
            if s.input and not s.input["pending"]:
                sup.submit_input("choice", self.preset if self.preset in s.input["options"] else "1", "test")
            cur = next((st for st in s.steps if st["id"] == s.current_step), None)
            if cur and cur["state"] == "awaiting_ack":
                if cur["kind"] == "acknowledge":
                    sup.acknowledge(cur["id"], cur["digest"], "test")
                elif cur["kind"] == "hold_to_run" and not s.pedal_held:
                    sup.pedal(True, "test")
            if cur and cur["state"] == "executing":
                self.truth.append((self.rig.time, cur["id"], self.rig.truth.T_cam_needle()))
                if self.hook is not None:
                    self.hook(self, cur)
            sup.tick()
        return sup.snapshot()

    def of(self, kind: str) -> list:
        return [e for e in self.events if e.kind == kind]


def _session(seed: int = 3, **cfg):
    rig = FakeSutureRig(seed)
    g = SuturingGesture(**cfg)
    return rig, g, Supervisor(gesture=g, rig=rig, config=CFG)


def _until(sup: Supervisor, cond, n: int = 3000):
    for _ in range(n):
        if cond(sup.snapshot()):
            return sup.snapshot()
        sup.tick()
    raise AssertionError("condition never met")


def test_refused_choice_and_stale_ack_move_nothing():
    rig, g, sup = _session()
    s = _until(sup, lambda s: s.input is not None)
    q0 = {n: r.measured_jp().copy() for n, r in rig.robots.items()}
    assert s.input["options"] == ["deep", "point"]
    out = sup.submit_input("choice", "shallow", "test").result()
    assert out[0] == "refused" and "not one of the options" in out[1]
    plan = sup.submit_input("choice", "deep", "test")
    s = _until(sup, lambda s: s.plan is not None)
    assert plan.result()[0] == "plan" and s.plan["preset"] == "deep"
    with pytest.raises(AckRefused, match="plan digest"):
        sup.acknowledge("grasp-needle", "0" * 16, "test")
    with pytest.raises(AckRefused):
        sup.acknowledge("register-2", s.plan["digest"], "test")
    for _ in range(20):
        sup.tick()
    for n, r in rig.robots.items():
        assert np.array_equal(r.measured_jp(), q0[n]), f"{n} moved on a refused input or a stale ack"
    sup.close()


@pytest.mark.slow
def test_one_throw_on_the_fake_pair():
    rig, g, sup = _session()
    surgeon = Surgeon(sup, rig)
    s = surgeon.run()
    assert s.outcome == "done", s.message
    assert rig.needle_holder() == "raven_left"            # handed back to the inserting arm
    plan = sup.plan
    [throw] = surgeon.of("throw")
    row = throw.data
    # the measured needle trajectory (markers → Kalman) against the simulator's truth at those times
    truth = {round(t, 6): T for t, _, T in surgeon.truth}
    errs = [np.linalg.norm(np.array(p["centre"]) - truth[round(p["t"], 6)][:3, 3])
            for p in row["trajectory"] if round(p["t"], 6) in truth]
    assert len(errs) > 20
    assert np.sqrt(np.mean(np.square(errs))) < 1.0e-3
    # the vision-servoed needle centre stays on the planned fixed centre during the stitch
    c_des = plan.cam(plan.needle_plan.path.centre)
    st = np.array([np.linalg.norm(T[:3, 3] - c_des) for _, sid, T in surgeon.truth if sid.startswith("stitch")])
    assert np.sqrt(np.mean(st ** 2)) < 1.5e-3
    # the executed suture, measured from the trajectory, beside the plan
    assert row["measured"] is not None
    for k in ("e_in", "e_out", "d_h"):
        assert abs(row["errors"][k]) < 1.0, (k, row["errors"])
    # s_n is x of the deepest tip sample: on the flat bottom of the arc 0.05 mm of depth noise moves it
    # by about √(2·0.05·r) ≈ 1.2 mm
    assert abs(row["errors"]["s_n"]) < 3.0, row["errors"]
    for k in ("beta_in", "beta_out"):
        assert abs(row["errors"][k]) < 3.0, (k, row["errors"])
    assert s.metrics["throws_done"] == 1 and s.metrics["vision_iterations"]
    sup.close()


@pytest.mark.slow
def test_needle_slip_halts_with_a_reason():
    def slip(surgeon, cur):
        if cur["id"] == "stitch-1" and not getattr(surgeon, "slipped", False) and surgeon.rig.time > 0:
            n = sum(1 for _, sid, _ in surgeon.truth if sid == "stitch-1")
            if n == 30:
                surgeon.rig.slip()
                surgeon.slipped = True
                surgeon.servos = {k: r.servos for k, r in surgeon.rig.robots.items()}

    rig, g, sup = _session()
    surgeon = Surgeon(sup, rig, hook=slip)
    s = surgeon.run()
    assert s.outcome == "failed" and "slipped" in s.message
    [fault] = surgeon.of("suture_fault")
    assert fault.data["kind"] == "slip" and fault.data["step"] == "stitch-1"
    assert {k: r.servos for k, r in rig.robots.items()} == surgeon.servos   # nothing commanded after the slip
    sup.close()


@pytest.mark.slow
def test_markers_occluded_past_the_bridge():
    def hide(surgeon, cur):
        if cur["id"] == "stitch-1":
            surgeon.rig.occluded.add("raven_left")

    rig, g, sup = _session()
    surgeon = Surgeon(sup, rig, hook=hide)
    s = surgeon.run()
    assert s.outcome == "failed" and "bridge" in s.message, s.message
    [fault] = surgeon.of("suture_fault")
    assert fault.data["kind"] == "occlusion"
    sup.close()


def test_target_outside_the_workspace_is_refused_before_anything_moves():
    rig, g, sup = _session(lift=0.5)                    # lifting the needle 0.5 m: beyond the extracting arm
    surgeon = Surgeon(sup, rig)
    s = surgeon.run()
    assert s.outcome == "failed" and "outside raven_right's workspace" in s.message, s.message
    [fault] = surgeon.of("suture_fault")
    assert fault.data["kind"] == "workspace"
    assert not any(e.data.get("to") == "executing" and str(e.step_id).startswith("enter") for e in surgeon.of("step_state"))
    sup.close()


def test_plan_view_drawn_in_3d_and_on_the_image():
    """The throw plan's view goes through the generic 3D nodes and image overlay: tip sweep, fixed
    centre, I_d/O_d, entry/exit directions, stitch frame; figures in mm and degrees; its digest binds
    the preset."""
    from core.perception.tissue_tracking import track_tissue
    from core.tasks.suturing import SutureState, SuturingConfig, make_throw_plan
    from server.overlay import plan_overlay
    from server.view3d import plan_nodes

    rig = FakeSutureRig(3)
    frame = rig.render()
    tis = track_tissue(frame.left, frame.right, frame.camera, entry_side="left")
    cfg = SuturingConfig()
    S = SutureState(rig, ("raven_left", "raven_right"), cfg)
    for a in S.arms:                                     # registration as measured: here the truth (a unit test)
        S.T_C_B[a] = rig.truth.T_cam_base(a)
    S.T_Gr_NC["raven_left"] = rig._T_Gr_NC["raven_left"]
    home = rig.truth.T_cam_needle()
    plans = {p: make_throw_plan(1, p, tis, 0, S, rig.robots, rig.camera, home, cfg) for p in ("deep", "point")}
    assert plans["deep"].digest != plans["point"].digest
    assert plans["deep"].needle_plan.r_s.d_h > plans["point"].needle_plan.r_s.d_h      # the presets differ as §IV says
    view = plans["deep"].view()
    nodes = {n["id"]: n for n in plan_nodes(view.to_json())}
    assert nodes["tip-sweep-1"]["kind"] == "segments" and len(nodes["tip-sweep-1"]["points"]) >= 60
    assert nodes["centre-1"]["kind"] == "sphere" and nodes["S-1"]["kind"] == "frame"
    assert {"I_d-1", "O_d-1", "entry-dir-1", "exit-dir-1"} <= set(nodes)
    ov = plan_overlay(view, rig.camera)
    uv = np.array(ov["points"]["I_d-1"])
    assert np.linalg.norm(uv - rig.camera.project(plans["deep"].I_d[None])[0]) < 0.01
    units = {f["label"].split(" (")[0]: f["unit"] for f in ov["figures"]}
    assert units["bite depth d_h"] == "mm" and units["entry angle β_in"] == "°"
