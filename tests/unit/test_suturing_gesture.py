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


# ----------------------------------------------------------------------------- joint limits and choices


def test_offset_arm_limits_are_in_encoder_coordinates():
    """The rig clamps commands in encoder coordinates (a real Raven's software limits): with a +0.25 rad
    wrist offset a pose whose true wrist is 1.70 rad (past the nominal ±π/2, encoder 1.45) is reached, one
    whose encoder wrist would be −1.70 (true −1.45) is refused."""
    from core.robots.raven import RavenArm
    from core.tasks.suturing import OffsetArm

    arm = RavenArm(side="left")
    off = np.array([0.0, 0.0, 0.0, 0.1, 0.25, -0.05])
    kin = OffsetArm(arm, off)
    q_true = np.array([0.1, np.radians(90), 0.36, 0.3, 1.70, 0.2])
    q = kin.ik(arm.fk(q_true), q_ref=q_true - off)
    assert np.allclose(q + off, q_true, atol=1e-6) and abs(q[4] - 1.45) < 1e-6
    with pytest.raises(ValueError, match="wrist"):
        arm.ik(arm.fk(q_true), q_ref=q_true)                    # the true joints themselves are past the limit
    q_bad = np.array([0.1, np.radians(90), 0.36, 0.3, -1.45, 0.2])   # encoder −1.70
    with pytest.raises(ValueError, match="wrist"):
        kin.ik(arm.fk(q_bad), q_ref=q_bad - off)


def _plan_state(seed: int = 3, offset_shift: dict | None = None):
    """The fake pair registered at its truth (a unit test of the plan), ``offset_shift``: arm → (joint,
    rad) added to that arm's registered joint offset."""
    from core.perception.tissue_tracking import track_tissue
    from core.tasks.suturing import OffsetArm, SutureState, SuturingConfig

    rig = FakeSutureRig(seed)
    frame = rig.render()
    tis = track_tissue(frame.left, frame.right, frame.camera, entry_side="left")
    cfg = SuturingConfig()
    S = SutureState(rig, ("raven_left", "raven_right"), cfg)
    for a in S.arms:
        S.T_C_B[a] = rig.truth.T_cam_base(a)
        off = rig.robots[a].cable.actual_jp() - rig.robots[a].cable.measured_jp()
        if a in (offset_shift or {}):
            j, d = offset_shift[a]
            off[j] += d
        S.kin[a] = OffsetArm(rig.robots[a].arm, off)
    S.T_Gr_NC["raven_left"] = rig._T_Gr_NC["raven_left"]
    return rig, tis, cfg, S


def _plan_joints(plan, S, rig):
    """Encoder joints of every grasper goal of a plan, chained per arm in execution order, without margin."""
    from core.geometry.se3 import inv_T
    from core.tasks.suturing import T_Gr_NC_at

    T_Gr_NC = {plan.inserting: S.T_Gr_NC[plan.inserting], plan.extracting: T_Gr_NC_at(plan.psi_extract, S.cfg.grasper)}
    q = {a: rig.robots[a].measured_jp().copy() for a in S.arms}
    out = {a: [] for a in S.arms}
    for step in ("enter", "stitch", "regrasp", "extract", "handoff"):
        for w in plan.waypoints[step]:
            for g in w.goals:
                if g.T is None:
                    continue
                T = g.T @ inv_T(T_Gr_NC[g.arm]) if g.carry else g.T
                q[g.arm] = S.kin[g.arm].ik(inv_T(S.T_C_B[g.arm]) @ T @ inv_T(S.T_E_Gr[g.arm]), q_ref=q[g.arm])
                out[g.arm].append(q[g.arm])
    return {a: np.array(v) for a, v in out.items()}


def test_the_chosen_plan_keeps_every_joint_inside_its_limits_on_the_fake_pair():
    """Every waypoint of the proposed throw (approach, stitch, regrasp, extraction, hand-off) keeps both
    arms' encoder joints ``limit_margin`` inside the limits through the registered offsets; the plan
    view says what was chosen and why."""
    from core.tasks.suturing import make_throw_plan

    rig, tis, cfg, S = _plan_state()
    plan = make_throw_plan(1, "deep", tis, 0, S, rig.robots, rig.camera, rig.truth.T_cam_needle(), cfg)
    m = np.asarray(cfg.limit_margin)
    for a, Q in _plan_joints(plan, S, rig).items():
        arm = rig.robots[a].arm
        assert len(Q) > 5
        assert np.all(Q >= arm.lower + m - 1e-9) and np.all(Q <= arm.upper - m + 1e-9), a
        lim = plan.choices["closest_to_limit"][a]
        s = np.minimum(Q - arm.lower, arm.upper - Q)
        assert abs(np.delete(s, 2, axis=1).min() - lim["slack_rad"]) < 1e-6
    labels = [f.label for f in plan.view().figures]
    assert "why" in labels and any(lb.startswith("extracting grasp ψ") for lb in labels)
    assert plan.to_dict()["choices"]["psi_candidates"] >= 2


def test_a_grasp_that_would_put_a_joint_past_its_limit_is_replaced_and_an_unreachable_throw_refused():
    """With the extracting arm's registered roll offset such that the grasp ranked best for the tip's
    visibility would take its roll 1° past the margin, the plan takes another grasp ψ whose every
    waypoint stays inside, and says so; 40° further no grasp and no stitch end keeps the roll's sweep
    inside its ±180° (nor may it wrap round mid-path) and the plan is refused with the reason."""
    from core.tasks.suturing import make_throw_plan

    rig, tis, cfg, S = _plan_state()
    home = rig.truth.T_cam_needle()
    base = make_throw_plan(1, "deep", tis, 0, S, rig.robots, rig.camera, home, cfg)
    assert base.choices["psi_extract_rank"] == 1 and base.choices["passed_over_count"] == 0
    arm = rig.robots["raven_right"].arm
    m = np.asarray(cfg.limit_margin)
    roll_min = _plan_joints(base, S, rig)["raven_right"][:, 3].min()
    shift = roll_min - (arm.lower[3] + m[3]) + np.radians(1.0)     # encoder roll = true − offset
    rig2, tis2, cfg2, S2 = _plan_state(offset_shift={"raven_right": (3, shift)})
    plan = make_throw_plan(1, "deep", tis2, 0, S2, rig2.robots, rig2.camera, home, cfg2)
    assert plan.choices["psi_extract_rank"] > 1 and plan.psi_extract != base.psi_extract
    assert plan.choices["passed_over_count"] >= 1
    assert "raven_right" in plan.choices["why"] and "roll" in plan.choices["why"]
    Q2 = _plan_joints(plan, S2, rig2)["raven_right"]
    assert np.all(Q2 >= arm.lower + m - 1e-9) and np.all(Q2 <= arm.upper - m + 1e-9)
    rig3, tis3, cfg3, S3 = _plan_state(offset_shift={"raven_right": (3, shift + np.radians(40.0))})
    with pytest.raises(ValueError, match="no stitch end or extracting grasp keeps both arms inside their joint limits"):
        make_throw_plan(1, "deep", tis3, 0, S3, rig3.robots, rig3.camera, home, cfg3)


def test_registration_leaves_out_a_mismeasured_sample():
    """Eq. 4–7 with the joint offsets from ten samples, one of them measured 30° off (on the rig: a grasper
    seen before its jaws settled): the plain fit's wrist offset is pulled off, the robust fit leaves that
    sample out and finds the offsets within 1° and the base within 1 mm."""
    from scipy.spatial.transform import Rotation

    from core.geometry.se3 import make_T
    from core.robots.raven import RavenArm
    from core.tasks.suturing import register_base_and_offsets, register_robust

    rng = np.random.default_rng(12)
    arm = RavenArm(side="left")
    off = np.array([0.01, -0.01, 0.008, 0.24, 0.25, -0.04])
    T_C_B0 = make_T(Rotation.from_rotvec([2.0, 0.3, -0.2]).as_matrix(), [0.02, -0.01, 0.3])
    T_C_B = T_C_B0 @ make_T(Rotation.from_rotvec([0.01, -0.015, 0.005]).as_matrix(), [0.002, -0.002, 0.001])
    q0 = np.array([0.1, np.radians(85), 0.36, 1.9, -1.1, 1.3])
    Q = q0 + rng.uniform(-1, 1, (10, 6)) * np.array([0.03, 0.03, 0.004, 0.12, 0.12, 0.12])
    T_C_E = np.stack([T_C_B @ arm.fk(q + off) for q in Q])
    for T in T_C_E:
        T[:3, 3] += rng.normal(0, 2e-4, 3)
    T_C_E[0, :3, :3] = Rotation.from_rotvec([0.0, np.radians(30), 0.0]).as_matrix() @ T_C_E[0, :3, :3]
    _, off_plain, _, _ = register_base_and_offsets(arm, Q, T_C_E, T_C_B0)
    T_fit, off_fit, _, rr, kept = register_robust(arm, Q, T_C_E, T_C_B0)
    assert not kept[0] and kept[1:].all()
    assert np.degrees(np.abs(off_fit - off)[[3, 4, 5]]).max() < 1.0 and np.degrees(rr) < 0.5
    assert np.degrees(np.abs(off_plain - off)[[3, 4, 5]]).max() > 2.0
    assert np.linalg.norm(T_fit[:3, 3] + T_fit[:3, :3] @ [0, 0, 0] - T_C_B[:3, 3]) < 5e-3


def test_bench_kinematic_estimate_of_the_needle_is_the_cable_error():
    """The bench's kinematic-only needle estimate (encoders + nominal registration + the grasp): on the
    cable-driven fake pair it misses the true needle centre by more than 10 mm (the error is real); fed
    the true base and the true joints it is the truth (the formula is right)."""
    from types import SimpleNamespace

    from core.bench.suture import kinematic_needle_estimate

    rig = FakeSutureRig(3)
    r = rig.robots["raven_left"]
    T_true = rig.truth.T_cam_needle()
    est = kinematic_needle_estimate(r, r.T_E_Gr, rig._T_Gr_NC["raven_left"])
    assert np.linalg.norm(est[:3, 3] - T_true[:3, 3]) > 0.010
    perfect = SimpleNamespace(T_cam_base_estimate=rig.truth.T_cam_base("raven_left"), arm=r.arm,
                              measured_jp=lambda: rig.truth.q_true("raven_left"))
    est = kinematic_needle_estimate(perfect, r.T_E_Gr, rig._T_Gr_NC["raven_left"])
    assert np.allclose(est, T_true, atol=1e-9)


def test_a_grasper_on_the_needle_is_not_taken_for_the_hidden_holder():
    """Two graspers on the needle (the regrasp): with the holder's markers hidden (under the tissue on
    the rig), the other grasper's markers lie on the needle circle with the tip too; they are that
    arm's, not the holder's (taken for the holder's, they moved its estimate by centimetres)."""
    from core.geometry.se3 import rotation_angle
    from core.perception.needle_pose import GrasperGeometry, measure_graspers
    from core.tasks.suturing import T_Gr_NC_at
    from tests.suture_fakes import FakeRenderer, FakeSutureState

    g = GrasperGeometry()
    rig = FakeSutureRig(seed=3)
    T_C_NC = rig.needle_T_C_NC()
    T = {"raven_left": T_C_NC @ np.linalg.inv(T_Gr_NC_at(-np.pi + 0.5, g)),
         "raven_right": T_C_NC @ np.linalg.inv(T_Gr_NC_at(-1.3, g))}
    for hidden in (frozenset(), frozenset({"raven_left"})):
        frame = FakeRenderer(rig).render(FakeSutureState(t=0.0, graspers=T, T_C_NC=T_C_NC, occluded=hidden))
        out = measure_graspers(frame.left, frame.right, frame.camera, T, g, tip_for="raven_left")
        assert out["raven_right"] is not None
        assert np.linalg.norm(out["raven_right"].T_C_Gr[:3, 3] - T["raven_right"][:3, 3]) < 1e-3
        assert rotation_angle(out["raven_right"].T_C_Gr[:3, :3], T["raven_right"][:3, :3]) < np.radians(5)
        if hidden:
            assert out["raven_left"] is None
        else:
            assert np.linalg.norm(out["raven_left"].T_C_Gr[:3, 3] - T["raven_left"][:3, 3]) < 1e-3


def test_the_tip_seen_moves_the_blind_carried_holder_onto_the_needle():
    """End of the stitch: the holder's markers unseen, its pose carried by the encoders from the last
    frame that saw them (here 2 mm off the truth). The needle tip seen in stereo moves the carried
    pose by its offset: the estimated tip is then the true one. A yellow point beyond the gate is
    not the tip (nothing changes); a frame that sees the markers again clears the correction."""
    from core.geometry.se3 import make_T, transform_points
    from core.tasks.suturing import SutureState, SuturingConfig

    rig = FakeSutureRig(seed=3)
    cfg = SuturingConfig()
    S = SutureState(rig, ("raven_left", "raven_right"), cfg)
    a = "raven_left"
    r = rig.robots[a]
    S.T_Gr_NC[a] = rig._T_Gr_NC[a]
    T_true = r.T_C_Gr_true()
    off = np.array([0.0015, -0.0012, 0.0006])                       # m: the carry's error (≈ 2 mm)
    S.tracks[a].T_C_Gr_seen, S.tracks[a].q_seen = make_T(T_true[:3, :3], T_true[:3, 3] + off), r.measured_jp()
    tip = rig.truth.needle_tip_cam()
    est_tip = lambda: transform_points(S.current_T_C_Gr(a) @ S.T_Gr_NC[a],  # noqa: E731
                                       np.array([[cfg.grasper.needle_radius, 0, 0]]))[0]
    assert np.linalg.norm(est_tip() - tip) == pytest.approx(np.linalg.norm(off), abs=1e-9)
    far = tip + np.array([0.0, 0.0, 0.008])                          # 8 mm: past the 5 mm gate
    assert not S.fix_blind(False, far[None], cfg.tip_gate)
    assert np.linalg.norm(est_tip() - tip) == pytest.approx(np.linalg.norm(off), abs=1e-9)
    assert S.fix_blind(False, np.vstack([far, tip]), cfg.tip_gate)  # the nearest within the gate
    assert np.linalg.norm(est_tip() - tip) < 1e-9
    assert S.within_blind_budget(a)                                 # the budget counts the carry, not the fix
    S.fix_blind(True, None, cfg.tip_gate)                           # the markers seen again: no correction
    assert np.linalg.norm(est_tip() - tip) == pytest.approx(np.linalg.norm(off), abs=1e-9)


def test_kinematic_steps_name_throw_steps():
    from core.tasks.suturing import THROW_STEPS, SuturingConfig

    assert SuturingConfig(kinematic_steps=("stitch",)).kinematic_steps == ("stitch",)
    with pytest.raises(ValueError, match="kinematic_steps must be among"):
        SuturingConfig(kinematic_steps=("stich",))
    assert THROW_STEPS == ("enter", "stitch", "regrasp", "extract", "handoff")


@pytest.mark.slow
def test_a_kinematic_stitch_after_the_vision_approach_misses_the_fixed_centre():
    """The bench's kinematic baseline along the vision run's trajectory: the approach and entry under
    vision, the stitch by inverse kinematics through the nominal registration (no vision). On the
    cable-driven fake pair the needle centre stays within 1.5 mm of the planned fixed centre under
    vision and is more than 15 mm off it through the kinematic stitch."""
    rig, g, sup = _session(kinematic_steps=("stitch",))
    surgeon = Surgeon(sup, rig)

    def stop(sv, cur):
        if cur["id"] == "regrasp-1":
            sv.sup.emergency_stop("test")

    surgeon.hook = stop
    surgeon.run()
    plan = sup.plan
    c = plan.cam(plan.needle_plan.path.centre)
    err = {k: [np.linalg.norm(T[:3, 3] - c) for _, sid, T in surgeon.truth if sid == k] for k in ("enter-1", "stitch-1")}
    assert len(err["stitch-1"]) > 50
    assert err["enter-1"][-1] < 1.5e-3                              # vision: the entry on the plan
    assert np.sqrt(np.mean(np.square(err["stitch-1"][len(err["stitch-1"]) // 4:]))) > 0.015
    sup.close()
