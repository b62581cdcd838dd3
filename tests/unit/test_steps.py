"""The step state machine and the retraction executors, with a small fake robot (a fake, not a mock):
a velocity-limited Cartesian point robot that tracks ``servo_cp`` setpoints and stops on ``hold()``."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry.camera import StereoCameraModel
from core.geometry.se3 import inv_T, make_T
from core.planning.retraction import in_bounds, plan_retraction
from core.tasks.retraction import ApproachExecutor, ExecContext, ExecutionConfig, RetractExecutor, steps
from core.tasks.steps import IllegalTransition, Step, StepKind, StepState, ack_refusal

CAM = StereoCameraModel(width=640, height=480, fx=863.0, fy=863.0, cx=320.0, cy=240.0, baseline=0.005)
DT = 0.005


class FakeJaw:
    def __init__(self) -> None:
        self.angle = 0.0

    def open(self):
        self.angle = np.radians(60)
        return self.angle

    def close(self):
        self.angle = 0.0
        return self.angle

    def measured_jp(self):
        return np.array([self.angle])


class FakeRobot:
    """Cartesian robot: the tip moves toward the setpoint at ≤ ``v_max`` (m/s) per ``step``;
    setpoints farther than ``reach`` (m) from the base origin are clamped onto that sphere."""

    def __init__(self, T0: np.ndarray, v_max: float = 0.05, reach: float = 1.0) -> None:
        self.T = np.array(T0, float)
        self.target = self.T.copy()
        self.v_max, self.reach = v_max, reach
        self.jaw = FakeJaw()
        self.holds = 0

    def measured_cp(self):
        return self.T.copy()

    def setpoint_cp(self):
        return self.target.copy()

    def servo_cp(self, T):
        T = np.array(T, float)
        r = np.linalg.norm(T[:3, 3])
        if r > self.reach:
            T[:3, 3] *= self.reach / r
        self.target = T
        return T.copy()

    def hold(self):
        self.holds += 1
        self.target = self.T.copy()

    def step(self, dt: float) -> None:
        d = self.target[:3, 3] - self.T[:3, 3]
        n = np.linalg.norm(d)
        step = min(n, self.v_max * dt)
        if n > 0:
            self.T[:3, 3] += d / n * step
        self.T[:3, :3] = self.target[:3, :3]


# camera 12 cm above the base origin, looking down (z_cam = −z_base), slightly rotated
T_BASE_CAM = make_T(Rotation.from_euler("xz", [180, 20], degrees=True).as_matrix(), [0.01, -0.02, 0.12])


def a_plan():
    mask = np.zeros((480, 640), bool)
    mask[:, :250] = True
    return plan_retraction(mask, CAM.disparity_from_depth(np.where(mask, 0.09, 0.10)), CAM)


def ctx(robot, t, may_move=False):
    return ExecContext.single(robot, t=t, dt=DT, T_base_cam=T_BASE_CAM, may_move=may_move)


def run(executor, robot, t0=0.0, n=20000, may_move=lambda i: False, on_tick=None):
    t = t0
    for i in range(n):
        status, reason = executor.tick(ctx(robot, t, may_move(i)))
        if on_tick:
            on_tick(i, robot)
        if status != "running":
            return status, reason, t
        robot.step(DT)
        t += DT
    return "running", "", t


# ----------------------------------------------------------------------------- state machine

def test_the_legal_path_and_refused_transitions_leave_the_state_unchanged():
    s = Step(id="approach", name="approach", kind=StepKind.ACKNOWLEDGE, digest="abc")
    for bad in (StepState.EXECUTING, StepState.DONE, StepState.FAILED):
        with pytest.raises(IllegalTransition):
            s.advance(bad, 0.0)
        assert s.state is StepState.PLANNED
    s.advance(StepState.AWAITING_ACK, 1.0)
    s.advance(StepState.EXECUTING, 2.5)
    s.advance(StepState.DONE, 4.0, "ok")
    assert (s.t_awaiting, s.t_started, s.t_ended, s.reason) == (1.0, 2.5, 4.0, "ok")
    for bad in StepState:
        with pytest.raises(IllegalTransition):
            s.advance(bad, 5.0)
        assert s.state is StepState.DONE


def test_an_automatic_step_goes_from_planned_to_executing_and_never_awaits():
    auto = Step(id="descend", name="descend", kind=StepKind.AUTOMATIC, digest="abc")
    with pytest.raises(IllegalTransition, match="automatic"):
        auto.advance(StepState.AWAITING_ACK, 0.0)
    assert auto.state is StepState.PLANNED
    auto.advance(StepState.EXECUTING, 1.0)
    auto.advance(StepState.DONE, 2.0)
    assert (auto.t_awaiting, auto.t_started, auto.view()["kind"]) == (None, 1.0, "automatic")
    ack = Step(id="approach", name="approach", kind=StepKind.HOLD_TO_RUN, digest="abc")
    with pytest.raises(IllegalTransition):          # only automatic steps skip the acknowledgement
        ack.advance(StepState.EXECUTING, 0.0)
    assert ack.state is StepState.PLANNED
    assert "not awaiting" in ack_refusal([auto, ack], "descend", "abc")


def test_ack_refusal_rules():
    plan = a_plan()
    approach, retract = steps(plan)
    assert (approach.kind, retract.kind) == (StepKind.ACKNOWLEDGE, StepKind.HOLD_TO_RUN)
    assert approach.digest == retract.digest == plan.digest
    all_steps = [approach, retract]
    assert "not awaiting" in ack_refusal(all_steps, "approach", plan.digest)       # still planned
    approach.advance(StepState.AWAITING_ACK, 0.0)
    assert ack_refusal(all_steps, "approach", plan.digest) is None
    assert "unknown step" in ack_refusal(all_steps, "nope", plan.digest)
    r = ack_refusal(all_steps, "retract", plan.digest)
    assert "not awaiting" in r and "'approach' is awaiting" in r
    assert "not the plan shown" in ack_refusal(all_steps, "approach", "0123456789abcdef")
    assert approach.state is StepState.AWAITING_ACK and retract.state is StepState.PLANNED


# ----------------------------------------------------------------------------- executors

def start_pose():
    return T_BASE_CAM @ make_T(Rotation.from_euler("y", 25, degrees=True).as_matrix(), [0.0, 0.0, 0.05])


def test_approach_follows_alg1_above_align_open_descend_and_ends_at_the_contact_pose():
    plan, robot = a_plan(), FakeRobot(start_pose())
    ex = ApproachExecutor(plan, ExecutionConfig(tool_reach=0.0))
    ex.start(ctx(robot, 0.0))
    seen: list[tuple[str, np.ndarray, float]] = []
    status, reason, _ = run(ex, robot, on_tick=lambda i, r: seen.append((ex.phase, inv_T(T_BASE_CAM) @ r.T, r.jaw.angle)))
    assert status == "done", reason
    T_cam = inv_T(T_BASE_CAM) @ robot.T
    assert np.linalg.norm(T_cam[:3, 3] - plan.T_cam_contact[:3, 3]) < 1e-3
    # aligned with the camera's z (Alg. 1 line 10); the roll about it is the robot's choice
    assert np.arccos(np.clip(T_cam[:3, 2] @ np.array([0.0, 0.0, 1.0]), -1, 1)) < 0.035
    phases = [p for p, _, _ in seen]
    assert [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]] == ["above", "align", "open", "descend"]
    # the descent is along the camera's z: X, Y stay at the approach point's; jaws open throughout
    descent = [(T, jaw) for p, T, jaw in seen if p == "descend"]
    xy = np.array([T[:2, 3] for T, _ in descent])
    assert np.abs(xy - plan.T_cam_approach[:2, 3]).max() < 1e-3
    assert all(jaw > 0 for _, jaw in descent)
    # during the alignment the tool is already above the flap (0.9 · Z_CT from the camera)
    align_z = [T[2, 3] for p, T, _ in seen if p == "align"]
    assert np.allclose(align_z, plan.T_cam_approach[2, 3], atol=1e-3)


def test_approach_fails_when_the_robot_cannot_reach_and_says_so():
    plan = a_plan()
    robot = FakeRobot(start_pose(), reach=0.05)
    ex = ApproachExecutor(plan, ExecutionConfig(tool_reach=0.0))
    ex.start(ctx(robot, 0.0))
    status, reason, _ = run(ex, robot)
    assert status == "failed" and "cannot reach" in reason


def contact_robot(plan):
    return FakeRobot(T_BASE_CAM @ plan.T_cam_contact)


def test_retract_does_not_move_without_the_pedal():
    plan = a_plan()
    robot = contact_robot(plan)
    T0 = robot.T.copy()
    ex = RetractExecutor(plan, ExecutionConfig(tool_reach=0.0))
    ex.start(ctx(robot, 0.0))
    status, _, _ = run(ex, robot, n=400, may_move=lambda i: False)
    assert status == "running"
    np.testing.assert_array_equal(robot.T, T0)
    np.testing.assert_array_equal(robot.target, T0)


def test_retract_moves_while_held_stops_within_one_period_on_release_and_resumes():
    plan, cfg = a_plan(), ExecutionConfig(tool_reach=0.0)
    robot = contact_robot(plan)
    ex = RetractExecutor(plan, cfg)
    ex.start(ctx(robot, 0.0))
    held = lambda i: i < 100 or i >= 150                     # noqa: E731 - release for 50 ticks
    track: list[np.ndarray] = []
    status, reason, _ = run(ex, robot, may_move=held, on_tick=lambda i, r: track.append(r.T[:3, 3].copy()))
    assert status == "done" and "cropped by 5 %" in reason
    track = np.array(track)
    step = np.linalg.norm(np.diff(track, axis=0), axis=1)
    # tick 100 is the first without the pedal: from then on the tool does not move until tick 150
    assert step[100:149].max() < 1e-12
    assert step[:99].min() == pytest.approx(cfg.retract_speed * DT, rel=1e-6)
    assert step[150:].max() > 0
    # ends at the final position, and never left the cropped bounds on the way
    T_cam = inv_T(T_BASE_CAM) @ robot.T
    assert np.linalg.norm(T_cam[:3, 3] - plan.T_cam_final[:3, 3]) < 1e-3
    cam_pts = (inv_T(T_BASE_CAM)[:3, :3] @ track.T).T + inv_T(T_BASE_CAM)[:3, 3]
    assert in_bounds(CAM.project(cam_pts), plan.bounds_px, tol=1e-3).all()
