"""The real Supervisor's rules, on a fake rig (no pybullet) with a fake gesture (tests/fakes.py):
acknowledgement only for the awaiting step with its digest, hold-to-run only while held after a
fresh press, release / lost connection / stale heartbeat halting within one control period, the
emergency stop in every phase, abort, inputs, interlocks, robot faults, failing programs."""

from __future__ import annotations

import concurrent.futures
import time

import numpy as np
import pytest

from core.tasks.gesture import AskInput, InputRefused, Interrupted, Metrics, Outcome, Perceive, Propose, Record, Run
from core.tasks.steps import AckRefused, Step, StepKind
from core.tasks.supervisor import Supervisor, SupervisorConfig
from tests.fakes import FakeRig, HoldLine, MoveTo, ProgramGesture, ReachGesture, ReachPlan

CFG = SupervisorConfig(live_frame_period=None, heartbeat_timeout=0.2)
STILL = 1e-12          # m: "did not move"


def session(click: bool = True, config: SupervisorConfig = CFG, **kw):
    rig = FakeRig("reach-a", seed=4)
    sup = Supervisor(gesture=ReachGesture(click=click, **kw), rig=rig, config=config)
    events: list = []
    sup.add_listener(events.append)
    return sup, rig, events


def tip(rig) -> np.ndarray:
    return rig.arm.p.copy()


def ticks(sup, n: int, heartbeat: bool = True) -> None:
    for _ in range(n):
        if heartbeat:
            sup.heartbeat("test")
        sup.tick()


def step_of(sup, step_id: str) -> dict:
    return next(s for s in sup.snapshot().steps if s["id"] == step_id)


def until(sup, pred, max_ticks: int = 4000, heartbeat: bool = True) -> None:
    for _ in range(max_ticks):
        if pred(sup.snapshot()):
            return
        ticks(sup, 1, heartbeat)
    raise AssertionError(f"not reached: {sup.snapshot().phase} {sup.snapshot().message}")


def click_target(sup, rig, offset=(3.0, -2.0)):
    fut = sup.submit_input("click", rig.target_uv + np.asarray(offset), "test")
    sup.tick()
    return fut


def to_approach(sup, rig):
    """Click near the target: the plan is proposed and the approach awaits acknowledgement."""
    sup.tick()
    assert sup.snapshot().phase == "awaiting_input"
    fut = click_target(sup, rig)
    assert fut.result(timeout=0)[0] == "plan"
    assert step_of(sup, "approach")["state"] == "awaiting_ack"


def to_retract(sup, rig):
    to_approach(sup, rig)
    sup.acknowledge("approach", step_of(sup, "approach")["digest"], "test")
    until(sup, lambda s: s.current_step == "retract" and s.steps[2]["state"] == "awaiting_ack")
    assert step_of(sup, "descend")["state"] == "done"


# ----------------------------------------------------------------------------- acknowledgement

def test_only_the_awaiting_step_with_its_digest_is_acknowledged_and_refusals_change_nothing():
    sup, rig, events = session()
    to_approach(sup, rig)
    digest = step_of(sup, "approach")["digest"]
    assert digest == sup.plan.digest == sup.snapshot().plan["digest"]
    p0, servos = tip(rig), rig.arm.servos
    for step_id, d, why in (("retract", digest, "not awaiting"), ("descend", digest, "not awaiting"),
                            ("approach", "0" * 16, "not the plan shown"), ("nope", digest, "unknown step")):
        with pytest.raises(AckRefused, match=why):
            sup.acknowledge(step_id, d, "test")
    sup.pedal(True, "test")                     # a press does not acknowledge an acknowledge step
    ticks(sup, 50)
    assert [s["state"] for s in sup.snapshot().steps] == ["awaiting_ack", "planned", "planned"]
    assert np.linalg.norm(tip(rig) - p0) < STILL and rig.arm.servos == servos
    assert sum(e.kind == "ack_refused" for e in events) == 4
    sup.pedal(False, "test")
    sup.acknowledge("approach", digest, "console")
    sup.tick()                                  # events reach the listeners at the end of a tick
    ack = next(e for e in events if e.kind == "ack")
    assert ack.data["source"] == "console" and ack.data["digest"] == digest and ack.data["latency_s"] >= 0
    # the approach runs, then the automatic step with no acknowledgement of its own, then the
    # hold-to-run step waits for a fresh press
    until(sup, lambda s: s.steps[2]["state"] == "awaiting_ack")
    states = {e.step_id: [] for e in events if e.kind == "step_state"}
    for e in events:
        if e.kind == "step_state":
            states[e.step_id].append(e.data["to"])
    assert states["descend"] == ["executing", "done"]          # planned → executing: never awaited
    assert np.linalg.norm(tip(rig) - sup.plan.T_cam_contact[:3, 3]) < 5e-4


def test_an_acknowledgement_from_another_thread_is_checked_at_once():
    sup, rig, _ = session()
    to_approach(sup, rig)
    digest = step_of(sup, "approach")["digest"]
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        with pytest.raises(AckRefused):
            pool.submit(sup.acknowledge, "approach", digest[::-1], "other-thread").result()
        pool.submit(sup.acknowledge, "approach", digest, "other-thread").result()
    assert step_of(sup, "approach")["state"] == "executing"


# ----------------------------------------------------------------------------- hold to run

def test_hold_to_run_needs_a_fresh_press_and_moves_only_while_held():
    sup, rig, events = session()
    to_approach(sup, rig)
    sup.pedal(True, "test")                   # held before the hold-to-run step: does not count
    sup.acknowledge("approach", step_of(sup, "approach")["digest"], "test")
    until(sup, lambda s: s.steps[2]["state"] == "awaiting_ack")
    p0 = tip(rig)
    ticks(sup, 40)
    assert np.linalg.norm(tip(rig) - p0) < STILL and step_of(sup, "retract")["state"] == "awaiting_ack"
    sup.pedal(False, "test")
    sup.pedal(True, "test")                   # fresh press: acknowledges and moves
    ticks(sup, 40)
    assert step_of(sup, "retract")["state"] == "executing" and sup.snapshot().moving
    moved = np.linalg.norm(tip(rig) - p0)
    assert moved == pytest.approx(40 * 0.004 * sup.control_period, rel=0.05)
    sup.pedal(False, "test")
    sup.tick()
    p1 = tip(rig)
    ticks(sup, 40)
    assert np.linalg.norm(tip(rig) - p1) < STILL and not sup.snapshot().moving
    sup.pedal(True, "test")                   # a new press resumes
    until(sup, lambda s: s.finished)
    snap = sup.snapshot()
    assert snap.outcome == "done" and [s["state"] for s in snap.steps] == ["done"] * 3
    assert np.linalg.norm(tip(rig) - sup.plan.T_cam_final[:3, 3]) < 1e-6
    assert snap.metrics["travel_m"] == pytest.approx(0.01, abs=1e-6)
    assert snap.measurements == ({"label": "travel", "value": pytest.approx(10.0, abs=1e-3), "unit": "mm",
                                  "digits": 1},)
    assert [e.kind for e in events][-2:] == ["metrics", "session_ended"]


@pytest.mark.parametrize("stop", ["release", "connection_lost", "heartbeat"])
def test_release_lost_connection_and_stale_heartbeat_halt_within_one_control_period(stop):
    sup, rig, events = session()
    to_retract(sup, rig)
    sup.pedal(True, "test")
    ticks(sup, 20)
    assert sup.snapshot().moving
    if stop == "release":
        sup.pedal(False, "test")
    elif stop == "connection_lost":
        sup.connection_lost("test")
    else:                                     # heartbeats stop: no tick carries the tool past the timeout
        sup.heartbeat("test")                 # the last one
        t_last = sup.now()
        while sup.now() + sup.control_period <= t_last + CFG.heartbeat_timeout + 1e-9:
            sup.tick()                        # the ticks that end by the timeout move the tool
    p0 = tip(rig)
    sup.tick()                                # the one control period (starts at the timeout at the latest)
    p = tip(rig)
    assert np.linalg.norm(p - p0) < STILL, stop  # held from the start of that tick: it did not move the tool
    ticks(sup, 30, heartbeat=stop != "heartbeat")
    assert np.linalg.norm(tip(rig) - p) < STILL, stop
    assert not sup.snapshot().moving and step_of(sup, "retract")["state"] == "executing"
    if stop != "release":
        assert any(e.kind == "halt" for e in events)
    # the snapshot names the cause of the halt (the page says it) until the tool moves again
    cause = {"release": "released", "connection_lost": "connection_lost", "heartbeat": "heartbeat_lost"}[stop]
    halt = sup.snapshot().halt
    assert halt["cause"] == cause and halt["source"] == ("supervisor" if stop == "heartbeat" else "test")
    assert next(e for e in events if e.kind == "halt").data["cause"] == cause
    ticks(sup, 30)                            # heartbeats back, pedal still down: a new press is needed
    assert np.linalg.norm(tip(rig) - p) < STILL and sup.snapshot().halt["cause"] == cause
    sup.pedal(False, "test")
    sup.pedal(True, "test")
    ticks(sup, 3)
    assert sup.snapshot().moving and sup.snapshot().halt is None
    sup.emergency_stop("key:Escape@page-b")
    sup.tick()
    assert sup.snapshot().halt == {"cause": "estop", "reason": "emergency stop by key:Escape@page-b",
                                   "source": "key:Escape@page-b", "t": sup.snapshot().halt["t"]}


def test_a_heartbeat_counts_as_lost_heartbeat_margin_before_the_timeout():
    """The tick whose heartbeat age passes timeout − period − margin holds the tool; the ticks
    before it move it (the margin covers the last heartbeat's delivery and a late tick)."""
    cfg = SupervisorConfig(live_frame_period=None, heartbeat_timeout=0.2, heartbeat_margin=0.03)
    sup, rig, events = session(config=cfg)
    to_retract(sup, rig)
    sup.pedal(True, "test")
    ticks(sup, 20)
    sup.heartbeat("test")
    t_last = sup.now()
    limit = cfg.heartbeat_timeout - sup.control_period - cfg.heartbeat_margin
    moved_at = []
    while sup.now() - t_last <= limit + 1e-9:
        p0 = tip(rig)
        t_tick = sup.now()
        sup.tick()
        moved_at.append(np.linalg.norm(tip(rig) - p0) > STILL)
    assert all(moved_at) and len(moved_at) >= 30        # it moved until the limit …
    p0 = tip(rig)
    sup.tick()                                          # … and the first tick past it holds
    assert np.linalg.norm(tip(rig) - p0) < STILL and not sup.snapshot().moving
    lost = next(e for e in events if e.kind == "heartbeat_lost")
    assert limit < lost.data["age_s"] <= limit + sup.control_period + 1e-9
    halt = next(e for e in events if e.kind == "halt")   # when the tool's last motion began (ends a period later)
    assert halt.data["cause"] == "heartbeat_lost" and halt.data["t_last_motion"] == pytest.approx(t_tick, abs=1e-9)
    with pytest.raises(ValueError, match="heartbeat_margin"):
        SupervisorConfig(heartbeat_timeout=0.2, heartbeat_margin=0.2)


# ----------------------------------------------------------------------------- e-stop, abort

PHASES = ["perceiving", "awaiting_input", "awaiting_ack", "executing_ack", "executing_automatic",
          "executing_hold", "finished"]


def reach_phase(sup, rig, phase: str) -> None:
    if phase == "perceiving":                 # a session without a click: perceiving from the start
        return
    sup.tick()
    if phase == "awaiting_input":
        return
    click_target(sup, rig)
    if phase == "awaiting_ack":
        return
    sup.acknowledge("approach", step_of(sup, "approach")["digest"], "test")
    ticks(sup, 3)
    if phase == "executing_ack":
        assert step_of(sup, "approach")["state"] == "executing" and sup.snapshot().moving
        return
    until(sup, lambda s: s.steps[1]["state"] == "executing")
    ticks(sup, 2)
    if phase == "executing_automatic":
        return
    until(sup, lambda s: s.steps[2]["state"] == "awaiting_ack")
    sup.pedal(True, "test")
    ticks(sup, 5)
    if phase == "executing_hold":
        assert sup.snapshot().moving
        return
    until(sup, lambda s: s.finished)


@pytest.mark.parametrize("phase", PHASES)
def test_emergency_stop_in_every_phase_holds_every_robot_and_ends_the_session(phase):
    sup, rig, events = session(click=phase != "perceiving")
    reach_phase(sup, rig, phase)
    assert sup.snapshot().phase == {"executing_ack": "executing", "executing_automatic": "executing",
                                    "executing_hold": "executing"}.get(phase, phase)
    done_before = sup.snapshot().finished
    holds = rig.arm.holds
    sup.emergency_stop("key:Escape")
    sup.tick()
    p = tip(rig)
    ticks(sup, 30)
    snap = sup.snapshot()
    assert np.linalg.norm(tip(rig) - p) < STILL and not snap.moving
    assert snap.estopped and snap.finished and rig.arm.holds > holds
    assert any(e.kind == "estop" for e in events)
    if done_before:
        assert snap.outcome == "done"        # an ended session keeps its outcome
        return
    assert snap.outcome == "emergency_stop" and "emergency stop by key:Escape" in snap.message
    assert all(s["state"] in ("done", "aborted") for s in snap.steps)
    with pytest.raises(AckRefused, match="finished"):
        sup.acknowledge("approach", "x", "test")
    if phase.startswith("executing"):
        assert "travel_m" in snap.metrics    # the gesture still measured after the interruption


def test_abort_aborts_the_current_and_later_steps():
    sup, rig, events = session()
    reach_phase(sup, rig, "executing_ack")
    sup.abort("button")
    ticks(sup, 2)
    p = tip(rig)
    ticks(sup, 20)
    snap = sup.snapshot()
    assert np.linalg.norm(tip(rig) - p) < STILL
    assert snap.outcome == "aborted" and not snap.estopped and snap.message == "aborted by button"
    assert [s["state"] for s in snap.steps] == ["aborted"] * 3
    assert all(s["reason"] == "aborted by button" for s in snap.steps)
    assert [e.kind for e in events][-1] == "session_ended"


# ----------------------------------------------------------------------------- inputs

def test_a_click_is_refused_when_none_is_awaited():
    sup, rig, _ = session(click=False)      # this session asks for no click
    with pytest.raises(InputRefused, match="no click is awaited"):
        sup.submit_input("click", tuple(rig.target_uv), "test")
    sup, rig, _ = session()
    to_approach(sup, rig)
    with pytest.raises(InputRefused, match="no click is awaited"):
        sup.submit_input("click", tuple(rig.target_uv), "test")
    with pytest.raises(InputRefused, match="no choice is awaited"):
        sup.submit_input("choice", "deep", "test")
    assert step_of(sup, "approach")["state"] == "awaiting_ack"


def test_a_click_is_answered_with_a_refusal_or_the_plan():
    sup, rig, events = session()
    sup.tick()
    snap = sup.snapshot()
    assert snap.phase == "awaiting_input" and snap.input["kind"] == "click" and snap.input["error"] is None
    # off the image: refused at once, the click is still awaited
    fut = sup.submit_input("click", (-5.0, 30.0), "test")
    assert fut.result(timeout=0)[0] == "refused" and "off the left image" in fut.result()[1]
    # far from the target: the gesture refuses it (after perceiving), and asks again
    far = rig.target_uv + [35.0, 0.0]
    fut = sup.submit_input("click", far if far[0] < 160 else rig.target_uv - [35.0, 0.0], "test")
    with pytest.raises(InputRefused, match="already being answered"):
        sup.submit_input("click", tuple(rig.target_uv), "test")
    sup.tick()
    kind, reason = fut.result(timeout=0)
    assert kind == "refused" and "no target near the click" in reason
    snap = sup.snapshot()
    assert snap.phase == "awaiting_input" and snap.input["error"] == reason and snap.plan is None
    # near: the plan, with the click bound into its digest
    fut = click_target(sup, rig, offset=(2.0, 1.0))
    kind, plan = fut.result(timeout=0)
    assert kind == "plan" and plan["digest"] == sup.plan.digest
    assert plan["click_px"] == pytest.approx(list(rig.target_uv + [2.0, 1.0]))
    other = ReachPlan(**{**{k: getattr(sup.plan, k) for k in ("target_px", "p_target", "T_cam_above",
                                                                "T_cam_contact", "T_cam_final")},
                         "click_px": rig.target_uv})
    assert other.digest != sup.plan.digest
    kinds = [e.kind for e in events]
    assert kinds.count("input") == 2 and kinds.count("input_refused") == 2 and "plan" in kinds
    view = sup.snapshot().view
    assert {p["id"] for p in view["primitives"]} >= {"target", "click", "push", "contact", "bounds", "target_region"}


def test_a_pending_click_is_refused_when_the_session_is_stopped():
    sup, rig, _ = session()
    sup.tick()
    fut = sup.submit_input("click", tuple(rig.target_uv), "test")
    sup.emergency_stop("test")
    sup.tick()
    with pytest.raises(InputRefused):
        fut.result(timeout=0)
    assert sup.snapshot().outcome == "emergency_stop"


# ----------------------------------------------------------------------------- interlocks

def test_an_interlock_stops_motion_and_refuses_acknowledgements_and_inputs():
    sup, rig, events = session()
    sup.tick()
    sup.set_interlock("audit", "audit log cannot be written")
    with pytest.raises(InputRefused, match="audit log cannot be written"):
        sup.submit_input("click", tuple(rig.target_uv), "test")
    sup.set_interlock("audit", None)
    to_retract_from_input(sup, rig)
    sup.pedal(True, "test")
    ticks(sup, 10)
    assert sup.snapshot().moving
    sup.set_interlock("audit", "audit log cannot be written")
    assert sup.snapshot().interlocks == {"audit": "audit log cannot be written"}
    sup.tick()
    p = tip(rig)
    ticks(sup, 30)
    assert np.linalg.norm(tip(rig) - p) < STILL and not sup.snapshot().moving
    sup.set_interlock("audit", None)
    ticks(sup, 30)                            # cleared, but the pedal press is stale: still halted
    assert np.linalg.norm(tip(rig) - p) < STILL
    sup.pedal(False, "test")
    sup.pedal(True, "test")
    ticks(sup, 10)
    assert np.linalg.norm(tip(rig) - p) > 1e-5
    assert [e.data["set"] for e in events if e.kind == "interlock"] == [True, False, True, False]


def to_retract_from_input(sup, rig):
    fut = click_target(sup, rig)
    assert fut.result(timeout=0)[0] == "plan"
    sup.acknowledge("approach", step_of(sup, "approach")["digest"], "test")
    until(sup, lambda s: s.steps[2]["state"] == "awaiting_ack")


def test_an_interlock_refuses_the_acknowledgement_and_interrupts_an_executing_step():
    sup, rig, _ = session()
    to_approach(sup, rig)
    digest = step_of(sup, "approach")["digest"]
    sup.set_interlock("audit", "disk full")
    with pytest.raises(AckRefused, match="disk full"):
        sup.acknowledge("approach", digest, "test")
    assert step_of(sup, "approach")["state"] == "awaiting_ack"
    sup.set_interlock("audit", None)
    sup.acknowledge("approach", digest, "test")
    ticks(sup, 5)
    assert sup.snapshot().moving
    sup.set_interlock("audit", "disk full")
    sup.tick()
    p = tip(rig)
    ticks(sup, 20)
    snap = sup.snapshot()
    assert np.linalg.norm(tip(rig) - p) < STILL
    assert snap.finished and snap.outcome == "aborted" and "disk full" in snap.message
    assert [s["state"] for s in snap.steps] == ["aborted"] * 3


# ----------------------------------------------------------------------------- faults, failures

def test_a_robot_fault_fails_the_step_with_its_reason_and_ends_the_session():
    sup, rig, events = session()
    reach_phase(sup, rig, "executing_ack")
    rig.arm.fault("joint 3 encoder lost")
    sup.tick()
    snap = sup.snapshot()
    assert snap.finished and snap.outcome == "failed"
    assert snap.faults == {"arm": "joint 3 encoder lost"} and "joint 3 encoder lost" in snap.message
    approach = step_of(sup, "approach")
    assert approach["state"] == "failed" and "joint 3 encoder lost" in approach["reason"]
    assert [s["state"] for s in snap.steps[1:]] == ["aborted", "aborted"]
    assert any(e.kind == "fault" and e.data == {"robot": "arm", "reason": "joint 3 encoder lost"} for e in events)
    p = tip(rig)
    ticks(sup, 10)
    assert np.linalg.norm(tip(rig) - p) < STILL


def test_a_dead_renderer_is_a_fault_the_step_fails_and_the_robot_holds():
    """The render process dying mid-step (the live view stops): the surgeon no longer sees the
    scene, so the tool holds, the step fails with the reason and the fault is recorded."""
    from dataclasses import replace

    from core.tasks.supervisor import VIEW_FAULT

    sup, rig, events = session(config=replace(CFG, live_frame_period=0.05))
    reach_phase(sup, rig, "executing_ack")
    assert sup.latest_frame() is not None and not sup.snapshot().finished

    def died(state):
        raise RuntimeError("render process died")

    for r in rig.renderers:
        r.render = died
    ticks(sup, 10)
    snap = sup.snapshot()
    assert snap.finished and snap.outcome == "failed" and "render process died" in snap.message
    assert set(snap.faults) == {VIEW_FAULT} and "render process died" in snap.faults[VIEW_FAULT]
    approach = step_of(sup, "approach")
    assert approach["state"] == "failed" and "render process died" in approach["reason"]
    assert [e.data["robot"] for e in events if e.kind == "fault"] == [VIEW_FAULT]
    p = tip(rig)
    ticks(sup, 10)
    assert np.linalg.norm(tip(rig) - p) < STILL


def test_a_failing_executor_fails_its_step_and_the_robot_holds():
    sup, rig, events = session()
    to_approach(sup, rig)
    sup.acknowledge("approach", step_of(sup, "approach")["digest"], "test")
    ticks(sup, 3)
    rig.arm.operating_state = "PAUSED"       # servo_cp now raises inside the executor
    sup.tick()
    snap = sup.snapshot()
    assert step_of(sup, "approach")["state"] == "failed" and "command refused" in step_of(sup, "approach")["reason"]
    assert snap.outcome == "failed" and snap.finished
    assert any(e.kind == "error" and "executor" in e.data["where"] for e in events)


def test_a_program_that_raises_ends_the_session_failed_with_the_error_recorded():
    def program(rig):
        yield Record("detection", {"n": 1})
        raise ZeroDivisionError("the planner divided by zero")

    rig = FakeRig()
    sup = Supervisor(gesture=ProgramGesture(program), rig=rig, config=CFG)
    events: list = []
    sup.add_listener(events.append)
    sup.tick()
    snap = sup.snapshot()
    assert snap.finished and snap.outcome == "failed" and "divided by zero" in snap.message
    err = next(e for e in events if e.kind == "error")
    assert "ZeroDivisionError" in err.data["error"] and "Traceback" in err.data["traceback"]
    assert events[-1].kind == "session_ended" and events[-1].data["outcome"] == "failed"
    sup.close()
    assert rig.closed


def test_a_failing_perception_job_is_thrown_into_the_program_and_fails_the_session():
    sup, rig, events = session(click=False, fail_job=True)
    sup.tick()
    snap = sup.snapshot()
    assert snap.outcome == "failed" and snap.message.startswith("perception failed: the detector's weights")
    assert next(e for e in events if e.kind == "error").data["where"] == "perception"


def test_automatic_steps_need_a_done_step_before_them_and_nothing_runs_after_an_interruption():
    plan = ReachPlan(target_px=np.array([80.0, 60.0]), click_px=None, p_target=np.array([0.0, 0.0, 0.1]),
                     T_cam_above=np.eye(4), T_cam_contact=np.eye(4), T_cam_final=np.eye(4))
    seen = []

    def program(rig):
        steps = [Step(id="auto", name="auto", kind=StepKind.AUTOMATIC, digest=plan.digest),
                 Step(id="ack", name="ack", kind=StepKind.ACKNOWLEDGE, digest=plan.digest)]
        yield Propose(plan, steps)
        try:
            yield Run("auto", MoveTo(np.eye(4)))
        except RuntimeError as e:
            seen.append(str(e))
        try:
            yield Run("ack", MoveTo(plan.T_cam_above))
        except Interrupted as stop:
            seen.append(stop.outcome)
        yield Metrics({"after": 1.0})
        yield Run("ack", HoldLine(np.eye(4), np.eye(4)))     # after the interruption: the program is closed
        seen.append("not reached")
        return Outcome("done")

    rig = FakeRig()
    sup = Supervisor(gesture=ProgramGesture(program), rig=rig, config=CFG)
    events: list = []
    sup.add_listener(events.append)
    sup.tick()
    assert "must follow a step of the same plan that is done" in seen[0]
    assert step_of(sup, "ack")["state"] == "awaiting_ack"
    assert step_of(sup, "auto")["state"] == "aborted" and "skipped" in step_of(sup, "auto")["reason"]
    sup.abort("test")
    sup.tick()
    snap = sup.snapshot()
    assert seen[1:] == ["aborted"] and snap.outcome == "aborted" and snap.metrics == {"after": 1.0}
    assert any(e.kind == "error" and "after the session was interrupted" in e.data["error"] for e in events)


def test_reserved_event_kinds_and_bad_effects_are_thrown_back_into_the_program():
    caught = []

    def program(rig):
        for bad in (Record("ack", {}), "not an effect"):
            try:
                yield bad
            except (ValueError, TypeError) as e:
                caught.append(type(e).__name__)
        click = yield AskInput("choice", "deep or point?", options=("deep", "point"))
        return Outcome("done", click.value)

    rig = FakeRig()
    sup = Supervisor(gesture=ProgramGesture(program), rig=rig, config=CFG)
    sup.tick()
    assert caught == ["ValueError", "TypeError"]
    fut = sup.submit_input("choice", "shallow", "test")
    assert fut.result(timeout=0)[0] == "refused" and "not one of the options" in fut.result()[1]
    sup.submit_input("choice", "deep", "test")
    sup.tick()
    assert sup.snapshot().outcome == "done" and sup.snapshot().message == "deep"


def test_close_ends_a_running_session_without_further_measurements_and_closes_rig_and_renderer():
    sup, rig, events = session()
    reach_phase(sup, rig, "executing_hold")
    sup.close()
    snap = sup.snapshot()
    kinds = [e.kind for e in events]
    assert kinds[-1] == "session_ended" and events[-1].data["outcome"] == "aborted"
    assert "metrics" not in kinds[kinds.index("step_state", len(kinds) - 6):]
    assert rig.closed and all(r.closed for r in rig.renderers) and not snap.moving
    sup.close()                               # idempotent


def test_perception_runs_on_the_worker_thread_and_the_tick_does_not_wait_for_it():
    import threading

    gate = threading.Event()
    where = []

    def program(rig):
        def job(ctx):
            where.append(threading.current_thread().name)
            gate.wait(5)
            return ctx.render()
        frame = yield Perceive(job, "slow perception")
        return Outcome("done", f"{frame.left.shape}")

    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="perception")
    rig = FakeRig()
    sup = Supervisor(gesture=ProgramGesture(program), rig=rig, executor=pool, config=CFG)
    try:
        for _ in range(20):
            sup.tick()                        # returns while the job waits
        assert sup.snapshot().phase == "perceiving" and rig.time == pytest.approx(20 * rig.control_period)
        gate.set()
        end = time.monotonic() + 10           # the worker renders in its own time: tick until it is done
        while not sup.snapshot().finished and time.monotonic() < end:
            sup.tick()
            time.sleep(0.001)
        assert where[0].startswith("perception") and sup.snapshot().message == "(120, 160, 3)"
        assert sup.latest_frame() is not None
    finally:
        sup.close()
        pool.shutdown()


def test_a_scripted_surgeon_clicks_acknowledges_and_holds_through_the_whole_gesture():
    from core.tasks.scripted import ScriptedSurgeon, run_session

    sup, rig, events = session()
    surgeon = ScriptedSurgeon(reaction=0.1)
    surgeon.click = lambda snap: tuple(rig.target_uv + (30.0 if not surgeon.answers else 1.0))
    snap = run_session(sup, surgeon, max_time=30.0)
    assert snap.outcome == "done" and [s["state"] for s in snap.steps] == ["done"] * 3
    assert [f.result(timeout=0)[0] for f in surgeon.answers] == ["refused", "plan"]
    assert [a[0] for a in surgeon.acks] == ["approach"]          # the automatic step needed nothing
    assert snap.metrics["travel_m"] == pytest.approx(0.01, abs=1e-6)


# ----------------------------------------------------------------------------- stale plans

def stale_session(period: float | None):
    return session(click=False, config=SupervisorConfig(live_frame_period=None, heartbeat_timeout=0.2,
                                                        recheck_period=period), stale_px=2.0)


def test_a_scene_moved_while_the_plan_awaits_its_ack_withdraws_it_refuses_its_ack_and_nothing_moves():
    sup, rig, events = stale_session(period=0.05)
    until(sup, lambda s: s.phase == "awaiting_ack")
    old = step_of(sup, "approach")["digest"]
    ticks(sup, 30)                                         # unchanged scene: rechecks pass, the plan stands
    assert sup.gesture.rechecks >= 3 and step_of(sup, "approach")["state"] == "awaiting_ack"
    p0, servos0 = tip(rig), rig.arm.servos
    rig.disturb((0.003, 0.0))                              # the target slides 3 mm: 6 px (tolerance 2 px)
    until(sup, lambda s: s.withdrawn is not None)
    withdrawn = [e for e in events if e.kind == "plan_withdrawn"]
    assert len(withdrawn) == 1 and withdrawn[0].data["digest"] == old
    assert "moved 6.0 px" in withdrawn[0].data["reason"]
    with pytest.raises(AckRefused, match="withdrawn"):
        sup.acknowledge("approach", old, "test")
    until(sup, lambda s: s.phase == "awaiting_ack")       # a fresh plan, of the target where it is now
    fresh = step_of(sup, "approach")["digest"]
    assert fresh != old
    assert np.allclose(sup.plan.target_px, rig.target_uv, atol=0.5)
    assert np.array_equal(tip(rig), p0) and rig.arm.servos == servos0, "a withdrawn plan moved the arm"
    sup.acknowledge("approach", fresh, "test")
    until(sup, lambda s: step_of(sup, "approach")["state"] == "done")
    assert np.linalg.norm(tip(rig) - sup.plan.T_cam_above[:3, 3]) < 1e-3


def test_the_recheck_after_the_ack_holds_the_step_and_a_moved_scene_withdraws_the_plan_before_it_moves():
    sup, rig, events = stale_session(period=None)          # no rechecks while waiting: only the one after the ack
    until(sup, lambda s: s.phase == "awaiting_ack")
    assert sup.gesture.rechecks == 0
    old = step_of(sup, "approach")["digest"]
    rig.disturb((0.0, -0.0025))
    sup.acknowledge("approach", old, "test")               # accepted: the plan is not yet known to be stale
    assert "re-checking" in sup.snapshot().message
    until(sup, lambda s: s.withdrawn is not None)
    assert rig.arm.servos == 0, "the step moved before its recheck"
    assert {e.data["to"] for e in events if e.kind == "step_state" and e.step_id == "approach"} >= {"aborted"}
    assert sup.snapshot().plan is None or sup.snapshot().plan["digest"] != old


def test_an_unchanged_scene_passes_the_recheck_after_the_ack_and_the_step_runs():
    sup, rig, events = stale_session(period=None)
    until(sup, lambda s: s.phase == "awaiting_ack")
    sup.acknowledge("approach", step_of(sup, "approach")["digest"], "test")
    until(sup, lambda s: step_of(sup, "approach")["state"] == "done")
    assert sup.gesture.rechecks == 1 and not [e for e in events if e.kind == "plan_withdrawn"]


def test_recheck_steps_must_name_proposed_steps():
    plan = ReachPlan(target_px=np.zeros(2), click_px=None, p_target=np.zeros(3), T_cam_above=np.eye(4),
                     T_cam_contact=np.eye(4), T_cam_final=np.eye(4))
    steps = [Step(id="approach", name="approach", kind=StepKind.ACKNOWLEDGE, digest=plan.digest)]
    with pytest.raises(ValueError, match="not proposed"):
        Propose(plan, steps, recheck=lambda ctx: None, recheck_steps=("retract",))
    assert Propose(plan, steps, recheck=lambda ctx: None).recheck_steps == ("approach",)


# ----------------------------------------------------------------------------- plan edits

def edit_and_wait(sup, digest, value, source="surgeon"):
    fut = sup.edit_plan(digest, value, source)
    for _ in range(10):
        if fut.done():
            break
        ticks(sup, 1)
    return fut.result(timeout=0)


def test_an_edited_plan_gets_a_new_digest_the_old_ack_is_refused_and_the_ack_binds_to_the_edit():
    sup, rig, events = session()
    to_approach(sup, rig)
    old = step_of(sup, "approach")["digest"]
    target = sup.plan.target_px + [4.0, -3.0]
    kind, plan = edit_and_wait(sup, old, {"target_px": target.tolist()})
    assert kind == "plan" and plan["digest"] != old
    assert np.allclose(plan["target_px"], target)
    assert step_of(sup, "approach")["state"] == "awaiting_ack" and step_of(sup, "approach")["digest"] == plan["digest"]
    with pytest.raises(AckRefused, match="withdrawn"):
        sup.acknowledge("approach", old, "test")
    edited = [e for e in events if e.kind == "plan_edited"]
    assert len(edited) == 1 and edited[0].data["from_digest"] == old and edited[0].data["to_digest"] == plan["digest"]
    assert edited[0].data["edit"] == {"target_px": target.tolist()} and edited[0].data["source"] == "surgeon"
    assert [e.data["digest"] for e in events if e.kind == "plan"] == [old, plan["digest"]]   # both plans stored
    sup.acknowledge("approach", plan["digest"], "test")
    until(sup, lambda s: step_of(sup, "approach")["state"] == "done")
    assert np.linalg.norm(tip(rig) - sup.plan.T_cam_above[:3, 3]) < 1e-3


def test_an_edit_the_rules_refuse_or_of_the_wrong_form_or_a_stale_digest_changes_nothing():
    sup, rig, events = session()
    to_approach(sup, rig)
    digest = step_of(sup, "approach")["digest"]
    far = (sup.plan.target_px + [40.0, 0.0]).tolist()
    kind, reason = edit_and_wait(sup, digest, {"target_px": far})
    assert kind == "refused" and "px from the target seen" in reason
    with pytest.raises(ValueError, match="target_px"):
        sup.edit_plan(digest, {"target_px": [1.0]}, "surgeon")
    with pytest.raises(ValueError, match="reach plan edit"):
        sup.edit_plan(digest, {"GP": [1.0, 2.0]}, "surgeon")
    with pytest.raises(InputRefused, match="not the plan shown"):
        sup.edit_plan("0123456789abcdef", {"target_px": sup.plan.target_px.tolist()}, "surgeon")
    assert step_of(sup, "approach")["digest"] == digest and step_of(sup, "approach")["state"] == "awaiting_ack"
    assert rig.arm.servos == 0 and not [e for e in events if e.kind == "plan_edited"]
    assert [e.data["reason"] for e in events if e.kind == "edit_refused"][0] == reason
    sup.acknowledge("approach", digest, "test")                  # the plan that was shown still runs
    with pytest.raises(InputRefused, match="already acknowledged"):
        sup.edit_plan(digest, {"target_px": sup.plan.target_px.tolist()}, "surgeon")
