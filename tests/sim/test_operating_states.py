"""CRTK operating states and fault detection of the simulated arms (issue 13 part 6, robot side).

Each fault kind is injected into the PSM of a real pybullet world; the arm's own checks must put
it in FAULT with a reason naming the joint and the figure, hold the tool where it was (within the
tracking tolerance, no drift), refuse motion, and come back only through ``enable()``.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.robots.base import OperatingState, RobotFault
from core.sim.world import World


@pytest.fixture(scope="module")
def world():
    w = World.from_scene("flap-left", 3)
    yield w
    w.close()


@pytest.fixture
def psm(world):
    arm = world.psm
    arm.enable()
    world.step(5)
    assert arm.operating_state == "ENABLED" and arm.fault_reason is None
    return arm


def _tip(arm):
    return np.asarray(arm.measured_cp())[:3, 3].copy()


def _assert_holds_and_refuses(world, arm, kind):
    assert arm.operating_state is OperatingState.FAULT and arm.operating_state == "FAULT"
    assert arm.faults[-1][0] == kind and arm.fault_reason.startswith("psm: ")
    p0 = _tip(arm)
    q = arm.measured_jp()
    with pytest.raises(RobotFault, match="FAULT"):
        arm.servo_jp(q + 0.05)
    with pytest.raises(RobotFault):
        arm.move_cp(arm.measured_cp())
    with pytest.raises(RobotFault):
        arm.jaw.open()
    world.step(40)
    assert np.linalg.norm(_tip(arm) - p0) < 2e-4  # holds where it faulted
    arm.enable()  # reset
    assert arm.operating_state == "ENABLED" and arm.fault_reason is None
    arm.servo_jp(arm.measured_jp())
    world.step(20)
    assert arm.operating_state == "ENABLED"


def test_no_fault_in_normal_motion(world, psm):
    T = psm.measured_cp()
    T[:3, 3] += [0.004, -0.003, 0.002]
    h = psm.move_cp(T, speed=0.02)
    for _ in range(400):
        world.step()
        if not h.is_busy():
            break
    assert not h.is_busy() and psm.operating_state == "ENABLED", psm.fault_reason
    pot = psm.measured_pot_jp() - psm.measured_jp()
    assert np.all(np.abs(pot) < psm.pot_tolerance / 10)  # a noisier second reading, well inside tolerance


def test_tracking_error_faults_and_holds(world, psm):
    psm.inject_fault("tracking_error", joint=2, offset=0.02)  # insertion jammed 20 mm off its setpoint
    for _ in range(psm.fault_periods - 1):
        world.step()
    assert psm.operating_state == "ENABLED"  # a transient does not trip it
    world.step(2)
    assert psm.operating_state == "FAULT"
    assert "joint 3 tracking error" in psm.fault_reason and "> 0.0100 m" in psm.fault_reason
    psm._jam.clear()  # the jam frees; the arm must still hold (not jump back to the old setpoint)
    _assert_holds_and_refuses(world, psm, "tracking_error")


def test_encoder_potentiometer_disagreement_faults(world, psm):
    psm.inject_fault("potentiometer", joint=0, offset=0.08)
    world.step(psm.fault_periods + 1)
    assert "joint 1 encoder and potentiometer disagree by 0.0" in psm.fault_reason and "> 0.0500 rad" in psm.fault_reason
    _assert_holds_and_refuses(world, psm, "potentiometer")


def test_ik_failure_is_refused_and_faults(world, psm):
    T06 = np.eye(4)
    T06[0, 3] = psm.kin.chain.a[5]  # the wrist-pitch point at the remote centre of motion: no solution
    T = T06 @ psm.kin.T_6_tip
    with pytest.raises(ValueError, match="FAULT"):
        psm.servo_cp(T)
    assert "IK failed" in psm.fault_reason
    _assert_holds_and_refuses(world, psm, "ik_failure")
    psm.inject_fault("ik_failure")  # injected: the next reachable pose fails too
    with pytest.raises(ValueError, match="injected"):
        psm.servo_cp(psm.measured_cp())
    _assert_holds_and_refuses(world, psm, "ik_failure")


def test_ik_failure_during_a_cartesian_motion_faults(world, psm):
    T = psm.measured_cp()
    T[:3, 3] += [0.0, 0.0, 0.01]
    h = psm.move_cp(T, speed=0.01)
    world.step(5)
    psm.inject_fault("ik_failure")
    world.step(1)
    assert psm.operating_state == "FAULT" and not h.is_busy()
    _assert_holds_and_refuses(world, psm, "ik_failure")


def test_nan_command_is_refused_and_faults(world, psm):
    q = psm.measured_jp()
    with pytest.raises(ValueError, match="finite"):
        psm.servo_jp(np.where(np.arange(6) == 4, np.nan, q))
    assert "non-finite" in psm.fault_reason
    _assert_holds_and_refuses(world, psm, "nan_command")
    T = psm.measured_cp()
    T[0, 3] = np.inf
    with pytest.raises(ValueError, match="finite"):
        psm.move_cp(T)
    _assert_holds_and_refuses(world, psm, "nan_command")
    psm.inject_fault("nan_command")  # a command corrupted on its way
    with pytest.raises(ValueError):
        psm.servo_jp(psm.measured_jp())
    _assert_holds_and_refuses(world, psm, "nan_command")


def test_pause_resume_disable(world, psm):
    psm.pause()
    assert psm.operating_state == "PAUSED"
    with pytest.raises(RuntimeError, match="paused"):
        psm.servo_jp(psm.measured_jp())
    psm.resume()
    assert psm.operating_state == "ENABLED"
    psm.disable()
    assert psm.operating_state == "DISABLED" and not psm.is_enabled
    with pytest.raises(RuntimeError, match="disabled"):
        psm.servo_jp(psm.measured_jp())
    psm.enable()
    assert psm.operating_state == "ENABLED"


def test_unknown_fault_kind_refused(psm):
    with pytest.raises(ValueError, match="known"):
        psm.inject_fault("gremlins")
    with pytest.raises(ValueError, match="joints"):
        psm.inject_fault("potentiometer", joint=9)
