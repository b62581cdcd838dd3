"""The robot protocol, with CRTK names (as the dVRK and Raven CRTK drivers use them).

``measured_*`` is what the encoders say, ``setpoint_*`` what the controller is tracking now;
``servo_*`` streams a setpoint (one per control period), ``move_*`` starts an interpolated
motion and returns a :class:`MotionHandle`. Cartesian poses ``*_cp`` are 4×4 tip poses in the
robot's base frame (for the dVRK arms: the remote centre of motion), metres and radians.

Every command returns what was actually sent after clamping to joint and workspace limits (a
:class:`JointCommand` / :class:`CartesianCommand`, or the handle's ``command``), so a caller
can see — and log — that a request was limited. Commands to a disabled or paused robot raise
RuntimeError, to a faulted one :class:`RobotFault`; malformed commands raise ValueError.

Operating states (CRTK ``operating_state``, as the dVRK and Raven CRTK drivers report them):
``DISABLED`` (powered off, brakes hold), ``ENABLED`` (follows commands), ``PAUSED`` (holds, refuses
motion until ``resume()``), ``FAULT`` (a safety check tripped: the arm holds where it is and
refuses motion until ``enable()`` resets it; ``fault_reason`` says why). A robot goes to FAULT
on its own checks — a joint tracking error beyond its tolerance, encoder and potentiometer
disagreeing, a command it cannot execute (no IK solution) or that holds NaN/inf.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np


class OperatingState(str, Enum):
    """CRTK operating states; a ``str`` enum, so ``state == "FAULT"`` holds."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    PAUSED = "PAUSED"
    FAULT = "FAULT"

    def __str__(self) -> str:
        return self.value


#: fault kinds a simulated robot can be made to suffer (``inject_fault``), for tests
FAULT_KINDS = ("tracking_error", "potentiometer", "ik_failure", "nan_command")


class RobotFault(RuntimeError):
    """A command refused because the robot is in FAULT (or the command put it there)."""

    def __init__(self, robot: str, reason: str):
        super().__init__(f"{robot} is in FAULT: {reason}; it holds and refuses motion until enable() resets it")
        self.robot = robot
        self.reason = reason


@dataclass(frozen=True, kw_only=True)
class JointState:
    """CRTK ``measured_js``: positions (rad/m), velocities, efforts (N·m / N)."""

    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


@dataclass(frozen=True, kw_only=True)
class JointCommand:
    """What a joint command actually sent."""

    requested: np.ndarray
    sent: np.ndarray
    clamped: np.ndarray          # bool per joint: a joint limit changed it

    @property
    def limited(self) -> bool:
        return bool(np.any(self.clamped))


@dataclass(frozen=True, kw_only=True)
class CartesianCommand:
    """What a Cartesian command actually sent: the reachable pose after clamping, and why."""

    requested: np.ndarray        # 4×4 requested tip pose (base frame)
    sent: np.ndarray             # 4×4 pose actually commanded = FK(q_sent)
    q_sent: np.ndarray
    joint_clamped: np.ndarray    # bool per joint
    workspace_clamped: bool      # the workspace limit (e.g. the floor) moved the target
    position_change: float       # |p_sent − p_requested| (m)

    @property
    def limited(self) -> bool:
        return bool(self.workspace_clamped or np.any(self.joint_clamped))


@runtime_checkable
class MotionHandle(Protocol):
    command: JointCommand | CartesianCommand

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the motion ends (True) or ``timeout`` seconds pass (False)."""

    def is_busy(self) -> bool: ...

    def cancel(self) -> None:
        """Stop the motion where it is (the setpoint freezes)."""


@runtime_checkable
class Jaw(Protocol):
    def measured_jp(self) -> float: ...

    def setpoint_jp(self) -> float: ...

    def move_jp(self, angle: float) -> MotionHandle: ...

    def open(self, angle: float | None = None) -> MotionHandle: ...

    def close(self) -> MotionHandle: ...


@runtime_checkable
class Robot(Protocol):
    name: str
    jaw: Jaw | None
    operating_state: OperatingState
    fault_reason: str | None

    def measured_js(self) -> JointState: ...

    def measured_jp(self) -> np.ndarray: ...

    def measured_cp(self) -> np.ndarray: ...

    def setpoint_jp(self) -> np.ndarray: ...

    def setpoint_cp(self) -> np.ndarray: ...

    def servo_jp(self, q: np.ndarray) -> JointCommand: ...

    def servo_cp(self, T: np.ndarray) -> CartesianCommand: ...

    def move_jp(self, q: np.ndarray) -> MotionHandle: ...

    def move_cp(self, T: np.ndarray) -> MotionHandle: ...

    def hold(self) -> None: ...

    def enable(self) -> None: ...

    def disable(self) -> None: ...

    def pause(self) -> None: ...

    def resume(self) -> None: ...

    def home(self) -> MotionHandle: ...

    @property
    def is_enabled(self) -> bool: ...
