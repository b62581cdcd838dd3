"""Small real implementations of the thread-grasp gesture's interfaces for unit tests (fakes, not mocks).

- :class:`FakeThreadRig`: no pybullet. A 160×120 stereo camera looks at a flat surface 0.1 m away
  on which a bright thread lies (a gentle curve, cut tip on the left); one pose-tracking robot
  ``psm1`` (tip frame: position at a bounded speed, orientation at a bounded rate) whose base is
  the camera frame *as it estimates it* (``T_cam_base_estimate`` = identity) while the truth is
  off by ``error`` (m, camera frame: the calibration error); a jaw that opens and closes at 2 rad/s.
  The grasp rule of the simulator, simplified: when the jaws close through 8° after being open
  beyond 15°, the thread is held if a thread point lies between the jaw faces (0–9.5 mm along the
  jaws from the pivot, within ``capture`` across them, within the fingers' 1.8 mm half width along
  the jaw axis); a held thread's tip-to-grasp part moves
  with the jaws; it is released when they open past 15°. The renderer draws the thread and, in
  dark grey, the tool (its jaws' disc and its shaft toward the top of the image).
- :class:`FakeThreadPerception` (the gesture's ``Perception``): the thread is the image's bright
  pixels, traced column by column from the end nearer the click, put at the surface's depth; the
  grasp pose and trials come from the real ``core.planning.thread_grasp``; SIMI (eq. 20, the real
  ``simi``) compares the reference pixels' thread presence before and after, leaving out pixels
  the dark tool covers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from core.geometry.camera import StereoCameraModel, StereoFrame
from core.geometry.se3 import inv_T, make_T, transform_points
from core.planning.thread_grasp import GraspConfig, grasp_pose, plan_trials, simi
from core.tasks.thread_grasp import Refusal, SimiCheck

CAMERA = StereoCameraModel(width=160, height=120, fx=200.0, fy=200.0, cx=80.0, cy=60.0, baseline=0.005)
SURFACE_Z = 0.10
JAW_LENGTH = 0.0095
FINGER_HALF_WIDTH = 0.0018
THREAD_RGB = (250, 250, 250)
TOOL_RGB = (20, 20, 20)


def thread_points(n: int = 240) -> np.ndarray:
    """The thread at rest (camera frame, m), cut tip first: u from 16 to 144 px, a gentle wave."""
    u = np.linspace(16.0, 144.0, n)
    v = 60.0 + 8.0 * np.sin((u - 16.0) / 128.0 * np.pi)
    X = (u - CAMERA.cx) * SURFACE_Z / CAMERA.fx
    Y = (v - CAMERA.cy) * SURFACE_Z / CAMERA.fy
    return np.stack([X, Y, np.full_like(X, SURFACE_Z)], axis=1)


class FakeJaw:
    V_MAX = 2.0

    def __init__(self, angle: float = np.radians(20.0)) -> None:
        self.angle = self.goal = float(angle)

    def measured_jp(self) -> float:
        return self.angle

    def move_jp(self, angle: float) -> None:
        self.goal = float(angle)

    def open(self, angle: float | None = None) -> None:
        self.move_jp(np.radians(60.0) if angle is None else angle)

    def close(self) -> None:
        self.move_jp(0.0)

    def update(self, dt: float) -> None:
        self.angle += float(np.clip(self.goal - self.angle, -self.V_MAX * dt, self.V_MAX * dt))


class FakePoseArm:
    """A tip-frame robot: ``servo_cp`` sets the target, ``update`` moves toward it (position at
    ``v_max``, orientation at ``w_max``); positions are clamped into ``box`` (m, base frame): a
    clamped command is what joint limits would do."""

    def __init__(self, T0: np.ndarray, error: np.ndarray, v_max: float = 0.12, w_max: float = 4.0,
                 box: tuple = ((-0.06, -0.05, 0.03), (0.06, 0.05, 0.115))) -> None:
        self.T = np.array(T0, dtype=float)
        self.target = self.T.copy()
        self.v_max, self.w_max = v_max, w_max
        self.box = (np.array(box[0]), np.array(box[1]))
        self.T_cam_base_estimate = np.eye(4)
        self.T_cam_base_true = make_T(p=np.asarray(error, dtype=float))
        self.T_world_base = make_T(p=(0.0, 0.0, 0.3))
        self.jaw = FakeJaw()
        self.operating_state = "ENABLED"
        self.fault_reason = None
        self.servos: list[np.ndarray] = []
        self.holds = 0

    def measured_cp(self) -> np.ndarray:
        return self.T.copy()

    def setpoint_cp(self) -> np.ndarray:
        return self.target.copy()

    def measured_jp(self) -> np.ndarray:
        return self.T[:3, 3].copy()

    def servo_cp(self, T) -> np.ndarray:
        if self.operating_state != "ENABLED":
            raise RuntimeError(f"arm is {self.operating_state}: command refused")
        T = np.array(T, dtype=float)
        T[:3, 3] = np.clip(T[:3, 3], *self.box)
        self.target = T
        self.servos.append(T.copy())
        return T

    def hold(self) -> None:
        self.holds += 1
        self.target = self.T.copy()
        self.jaw.goal = self.jaw.angle

    def update(self, dt: float) -> None:
        d = self.target[:3, 3] - self.T[:3, 3]
        n = float(np.linalg.norm(d))
        if n > 0:
            self.T[:3, 3] += d / n * min(n, self.v_max * dt)
        R0, R1 = self.T[:3, :3], self.target[:3, :3]
        from scipy.spatial.transform import Rotation

        w = Rotation.from_matrix(R0.T @ R1).as_rotvec()
        a = float(np.linalg.norm(w))
        if a > 0:
            self.T[:3, :3] = R0 @ Rotation.from_rotvec(w / a * min(a, self.w_max * dt)).as_matrix()
        self.jaw.update(dt)

    def T_cam_tip_true(self) -> np.ndarray:
        return self.T_cam_base_true @ self.T


@dataclass
class FakeGrasp:
    """The grasp rule (module docstring): ``holding`` is the simulator's truth."""

    capture: float = 0.0007
    holding: bool = False
    armed: bool = True
    events: list = field(default_factory=list)
    offset: np.ndarray | None = None        # held thread part − jaw centre (camera frame)


@dataclass(frozen=True)
class FakeThreadState:
    t: float
    T_cam_tip: np.ndarray
    jaw: float
    thread: np.ndarray
    T_world_cam: np.ndarray
    joints: dict = field(default_factory=dict)
    link_poses: dict = field(default_factory=dict)


@dataclass(frozen=True)
class FakeSpec:
    name: str
    task: str = "thread-grasp"


class FakeThreadRenderer:
    def __init__(self, texture: np.ndarray, tool_radius_px: float) -> None:
        self.texture, self.tool_radius_px = texture, tool_radius_px
        self.renders = 0

    def render(self, state: FakeThreadState) -> StereoFrame:
        self.renders += 1
        img = np.ascontiguousarray(self.texture.copy())
        uv = CAMERA.project(state.thread)
        cv2.polylines(img, [np.round(uv).astype(np.int32).reshape(-1, 1, 2)], False, THREAD_RGB, 2)
        c = state.T_cam_tip[:3, 3] + 0.5 * JAW_LENGTH * state.T_cam_tip[:3, 2]
        if c[2] > 0.01:
            cu, cv = CAMERA.project(c[None])[0]
            cv2.line(img, (int(round(cu)), int(round(cv))), (int(round(cu)) + 30, -10), TOOL_RGB, 7)
            cv2.circle(img, (int(round(cu)), int(round(cv))), int(round(self.tool_radius_px)), TOOL_RGB, -1)
        d = int(round(CAMERA.fx * CAMERA.baseline / SURFACE_Z))
        return StereoFrame(left=img, right=np.roll(img, -d, axis=1), camera=CAMERA, T_world_cam=state.T_world_cam,
                           t=state.t, depth=np.full((CAMERA.height, CAMERA.width), SURFACE_Z))

    def close(self) -> None:
        pass


class FakeThreadRig:
    """See the module docstring. ``error``: the calibration error (camera frame, m): the robot goes
    to X̂ − error when asked for X̂ through its estimate."""

    control_period = 0.005

    def __init__(self, *, error=(0.0, 0.0, 0.0), seed: int = 0, capture: float = 0.0007, task: str = "thread-grasp",
                 tool_radius_px: float = 5.0, name: str = "thread-fake") -> None:
        self.spec = FakeSpec(name=name, task=task)
        self.seed = int(seed)
        self.camera = CAMERA
        self.time = 0.0
        self.steps = 0
        self.T_world_cam = make_T(p=(0.0, 0.0, 0.3))
        home = make_T(np.diag([1.0, -1.0, -1.0]), (0.02, -0.025, 0.06))
        self.psm = FakePoseArm(home, -np.asarray(error, dtype=float))
        self.robots = {"psm1": self.psm}
        self.thread = thread_points()
        self.rest = self.thread.copy()
        self.grasp = FakeGrasp(capture=capture)
        rng = np.random.default_rng(seed)
        self.texture = rng.integers(60, 140, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8)
        self.tool_radius_px = tool_radius_px
        self.closed = False

    # the simulator's truth
    def true_grasp_point(self, distance: float = 0.025) -> np.ndarray:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.rest, axis=0), axis=1))])
        return np.array([np.interp(distance, s, self.rest[:, k]) for k in range(3)])

    def grasp_point_error(self, X_planned_cam, distance: float = 0.025) -> float:
        p = transform_points(inv_T(self.psm.T_cam_base_estimate), np.asarray(X_planned_cam, float).reshape(1, 3))[0]
        q = transform_points(inv_T(self.psm.T_cam_base_true), self.true_grasp_point(distance).reshape(1, 3))[0]
        return float(np.linalg.norm(p - q))

    def _jaw_centre(self) -> np.ndarray:
        T = self.psm.T_cam_tip_true()
        return T[:3, 3] + 0.5 * JAW_LENGTH * T[:3, 2]

    def _grasp_rule(self) -> None:
        g, angle = self.grasp, self.psm.jaw.measured_jp()
        if g.holding:
            if angle > np.radians(15.0):
                g.holding, g.armed, g.offset = False, True, None
                g.events.append((self.time, "release"))
            else:
                self.thread[: self._held] = self.rest[: self._held] + (self._jaw_centre() - self._grip0)
            return
        if angle > np.radians(15.0):
            g.armed = True
        if not (g.armed and angle < np.radians(8.0)):
            return
        g.armed = False
        T = self.psm.T_cam_tip_true()
        p = (self.thread - T[:3, 3]) @ T[:3, :3]          # thread in the tip frame
        inside = ((p[:, 2] >= 0) & (p[:, 2] <= JAW_LENGTH) & (np.abs(p[:, 1]) <= g.capture)
                  & (np.abs(p[:, 0]) <= FINGER_HALF_WIDTH))
        if not inside.any():
            g.events.append((self.time, "miss"))
            return
        k = int(np.flatnonzero(inside)[np.argmin(np.abs(p[inside, 1]))])
        g.holding = True
        self._held = min(len(self.thread), k + 10)
        self._grip0 = self._jaw_centre()
        g.events.append((self.time, "grasp", k))

    def step(self) -> None:
        self.psm.update(self.control_period)
        self._grasp_rule()
        self.steps += 1
        self.time = self.steps * self.control_period

    def snapshot(self) -> FakeThreadState:
        return FakeThreadState(t=self.time, T_cam_tip=self.psm.T_cam_tip_true(), jaw=self.psm.jaw.measured_jp(),
                               thread=self.thread.copy(), T_world_cam=self.T_world_cam.copy(),
                               joints={"psm1": self.psm.measured_jp()})

    def visuals(self) -> list:
        return []

    def make_renderer(self, process: bool = False) -> FakeThreadRenderer:
        return FakeThreadRenderer(self.texture, self.tool_radius_px)

    def close(self) -> None:
        self.closed = True


# ----------------------------------------------------------------------------- perception

@dataclass(frozen=True)
class _Trace:
    pixels: np.ndarray


@dataclass(frozen=True)
class _Thread:
    points: np.ndarray


@dataclass(frozen=True)
class FakeDetection:
    left: _Trace
    thread: _Thread
    grasp: object
    plan: object
    pixels_tip_to_grasp: np.ndarray
    mask_left: np.ndarray
    timings_ms: dict


def thread_mask(frame) -> np.ndarray:
    return np.asarray(frame.left).min(axis=2) >= 240


def tool_mask(frame) -> np.ndarray:
    return np.asarray(frame.left).max(axis=2) <= 30


class FakeThreadPerception:
    """See the module docstring. ``near_px``: how near the click a thread pixel must be."""

    def __init__(self, grasp: GraspConfig, near_px: float = 12.0) -> None:
        self.grasp, self.near_px = grasp, near_px
        self.detections = 0

    def detect(self, frame, click_uv, T_r_c):
        self.detections += 1
        mask = thread_mask(frame)
        vv, uu = np.nonzero(mask)
        if uu.size == 0:
            return Refusal(reason="no thread was found in the left image", stage="segmentation")
        d = np.hypot(uu - click_uv[0], vv - click_uv[1])
        if d.min() > self.near_px:
            return Refusal(reason=f"no thread near the click ({click_uv[0]:.0f}, {click_uv[1]:.0f}): the nearest "
                                  f"thread pixel is {d.min():.0f} px away", stage="trace_left")
        cols = np.unique(uu)
        px = np.array([[u, vv[uu == u].mean()] for u in cols], dtype=float)
        if abs(px[-1, 0] - click_uv[0]) < abs(px[0, 0] - click_uv[0]):
            px = px[::-1]
        P = np.stack([(px[:, 0] - CAMERA.cx) * SURFACE_Z / CAMERA.fx, (px[:, 1] - CAMERA.cy) * SURFACE_Z / CAMERA.fy,
                      np.full(len(px), SURFACE_Z)], axis=1)
        g = grasp_pose(P, T_r_c=T_r_c, cfg=self.grasp)
        plan = plan_trials(g, self.grasp)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
        k = int(np.searchsorted(s, self.grasp.grasp_distance))
        return FakeDetection(left=_Trace(px), thread=_Thread(P), grasp=g, plan=plan, pixels_tip_to_grasp=px[: k + 1],
                             mask_left=mask, timings_ms={"segment": 0.0})

    def simi_reference(self, frame, detection):
        return np.round(detection.pixels_tip_to_grasp).astype(int)

    def simi_observe(self, reference, frame, tool=None) -> SimiCheck:
        m = cv2.dilate(thread_mask(frame).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        hidden = tool_mask(frame)
        u, v = reference[:, 0], reference[:, 1]
        keep = ~hidden[v, u]
        if keep.sum() < max(0.3 * len(u), 2):
            return SimiCheck(simi=1.0, occluded=float(1 - keep.mean()), undetermined=True)
        return SimiCheck(simi=simi(np.ones(int(keep.sum())), m[v, u][keep].astype(float)),
                         occluded=float(1 - keep.mean()), undetermined=False)
