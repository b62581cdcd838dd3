"""Small real implementations of the rig and gesture interfaces for tests (fakes, not mocks).

- :class:`FakeRig`: no pybullet. One point robot ``arm`` whose base frame is the left camera
  frame; it tracks ``servo_cp`` setpoints at a bounded speed each ``step()`` and stops on
  ``hold()``; it has CRTK operating states (``fault(reason)`` puts it in ``FAULT``). A tiny
  synthetic stereo camera (160×120) looks at a flat textured surface 0.1 m away with one bright
  target disc (its place drawn from the seed); the tool is drawn as a dark dot.
- :class:`ReachGesture` (task ``reach``): asks for a click near the target (optional), finds the
  target in the rendered frame, proposes a plan, then runs an acknowledge step (``approach``: above
  the target), an automatic step (``descend``: onto it) and a hold-to-run step (``retract``: 10 mm
  along +x while the pedal is held); after an interruption it still measures how far the tool went.
  Its plan's recheck finds the target again and calls the plan stale when it moved more than
  ``stale_px``; :meth:`FakeRig.disturb` moves the target (a disturbance of the scene). The surgeon
  may edit the plan's ``target_px`` (``{"target_px": [u, v]}``) to within ``near_px`` of the target seen.
- :class:`ProgramGesture`: a gesture whose program is any generator function (edge cases).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from core.geometry.camera import StereoCameraModel, StereoFrame
from core.geometry.se3 import make_T
from core.tasks.gesture import (
    AskInput,
    Interrupted,
    Metrics,
    Outcome,
    Perceive,
    PlanWithdrawn,
    Propose,
    Record,
    Refuse,
    Run,
)
from core.tasks.steps import Step, StepKind
from core.tasks.view import Arrow, Figure, Frame, Mask, PlanView, Point, Polyline

CAMERA = StereoCameraModel(width=160, height=120, fx=200.0, fy=200.0, cx=80.0, cy=60.0, baseline=0.005)
SURFACE_Z = 0.10          # m, the surface in front of the camera
TARGET_RADIUS_PX = 6
SCENES = ("reach-a", "reach-b", "reach-c")


# ----------------------------------------------------------------------------- rig

class FakeArm:
    """A point robot (position only, identity orientation) in the camera's frame."""

    def __init__(self, p0=(0.0, 0.0, 0.06), v_max: float = 0.2, control_period: float = 0.005) -> None:
        self.p = np.array(p0, float)
        self.target = self.p.copy()
        self.v_max, self.dt = v_max, control_period
        self.T_cam_base_estimate = np.eye(4)
        self.T_world_base = make_T(p=(0.0, 0.0, 0.3))
        self.operating_state = "ENABLED"
        self.fault_reason: str | None = None
        self.holds = 0
        self.servos = 0

    def measured_cp(self) -> np.ndarray:
        return make_T(p=self.p)

    def setpoint_cp(self) -> np.ndarray:
        return make_T(p=self.target)

    def measured_jp(self) -> np.ndarray:
        return self.p.copy()

    def servo_cp(self, T) -> np.ndarray:
        if self.operating_state != "ENABLED":
            raise RuntimeError(f"arm is {self.operating_state}: command refused")
        p = np.clip(np.asarray(T, float)[:3, 3], [-0.05, -0.05, 0.04], [0.05, 0.05, 0.12])
        self.target = p
        self.servos += 1
        return make_T(p=p)

    def hold(self) -> None:
        self.holds += 1
        self.target = self.p.copy()

    def fault(self, reason: str) -> None:
        """What a driver reports when the arm faults (e.g. a joint limit or encoder error)."""
        self.operating_state, self.fault_reason = "FAULT", reason
        self.target = self.p.copy()

    def update(self) -> None:
        d = self.target - self.p
        n = float(np.linalg.norm(d))
        if n > 0:
            self.p = self.p + d / n * min(n, self.v_max * self.dt)


@dataclass(frozen=True)
class FakeState:
    t: float
    tool: np.ndarray
    T_world_cam: np.ndarray
    joints: dict = field(default_factory=dict)
    link_poses: dict = field(default_factory=dict)


@dataclass(frozen=True)
class FakeSpec:
    name: str
    task: str = "reach"


class FakeRenderer:
    """Draws the surface texture, the target disc and the tool's dot (at its true position); the
    right image is the left one shifted by the surface's disparity (a flat scene)."""

    def __init__(self, texture: np.ndarray, target_uv: np.ndarray) -> None:
        self.texture, self.target_uv = texture, target_uv
        self.renders = 0
        self.closed = False

    def render(self, state: FakeState) -> StereoFrame:
        self.renders += 1
        img = self.texture.copy()
        vv, uu = np.mgrid[0:CAMERA.height, 0:CAMERA.width]
        disc = (uu - self.target_uv[0]) ** 2 + (vv - self.target_uv[1]) ** 2 <= TARGET_RADIUS_PX ** 2
        img[disc] = (250, 250, 250)
        if state.tool[2] > 0:
            u, v = CAMERA.project(state.tool[None])[0]
            img[(uu - u) ** 2 + (vv - v) ** 2 <= 9] = (10, 10, 10)
        depth = np.full((CAMERA.height, CAMERA.width), SURFACE_Z)
        d = int(round(CAMERA.fx * CAMERA.baseline / SURFACE_Z))       # the flat surface's disparity (px)
        return StereoFrame(left=img, right=np.roll(img, -d, axis=1), camera=CAMERA, T_world_cam=state.T_world_cam,
                           t=state.t, depth=depth)

    def close(self) -> None:
        self.closed = True


class FakeRig:
    """The rig protocol subset the Supervisor uses, without pybullet (see the module docstring)."""

    control_period = 0.005

    def __init__(self, scene: str = "reach-a", seed: int = 0, task: str = "reach") -> None:
        self.spec = FakeSpec(name=scene, task=task)
        self.seed = int(seed)
        self.camera = CAMERA
        self.time = 0.0
        self.arm = FakeArm(control_period=self.control_period)
        self.robots = {"arm": self.arm}
        self.T_world_cam = make_T(p=(0.0, 0.0, 0.3))
        rng = np.random.default_rng(seed)
        self.texture = rng.integers(60, 140, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8)
        self.target_uv = np.array([rng.uniform(40, 120), rng.uniform(30, 90)])
        self.renderers: list[FakeRenderer] = []
        self.closed = False
        self.steps = 0

    def disturb(self, du: float, dv: float) -> None:
        """Move the target disc by (du, dv) pixels (what every renderer draws from now on)."""
        self.target_uv += np.array([du, dv], float)

    def step(self) -> None:
        self.arm.update()
        self.steps += 1
        self.time = self.steps * self.control_period

    def snapshot(self) -> FakeState:
        return FakeState(t=self.time, tool=self.arm.p.copy(), T_world_cam=self.T_world_cam.copy(),
                         joints={"arm": self.arm.p.copy()})

    def visuals(self) -> list:
        return []

    def make_renderer(self, process: bool = False) -> FakeRenderer:
        r = FakeRenderer(self.texture, self.target_uv)
        self.renderers.append(r)
        return r

    def close(self) -> None:
        self.closed = True


# ----------------------------------------------------------------------------- gesture

@dataclass(frozen=True, kw_only=True)
class ReachPlan:
    target_px: np.ndarray
    click_px: np.ndarray | None
    p_target: np.ndarray
    T_cam_above: np.ndarray
    T_cam_contact: np.ndarray
    T_cam_final: np.ndarray
    digest: str = ""

    def __post_init__(self) -> None:
        h = hashlib.sha256()
        for name in ("target_px", "click_px", "p_target", "T_cam_above", "T_cam_contact", "T_cam_final"):
            a = getattr(self, name)
            h.update(name.encode() + (b"-" if a is None else np.round(np.asarray(a, float), 9).tobytes()))
        object.__setattr__(self, "digest", h.hexdigest()[:16])

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.T_cam_final[:3, 3] - self.T_cam_contact[:3, 3]))

    def to_dict(self) -> dict:
        r = lambda a: None if a is None else np.round(np.asarray(a, float), 6).tolist()  # noqa: E731
        return {"digest": self.digest, "target_px": r(self.target_px), "click_px": r(self.click_px),
                "p_target_cam_m": r(self.p_target), "T_cam_final": r(self.T_cam_final), "length_m": self.length}

    def view(self) -> PlanView:
        vv, uu = np.mgrid[0:CAMERA.height, 0:CAMERA.width]
        disc = (uu - self.target_px[0]) ** 2 + (vv - self.target_px[1]) ** 2 <= (TARGET_RADIUS_PX + 2) ** 2
        prims = [Mask(id="target_region", label="target region", array=disc, color_rgba=(255, 200, 0, 90)),
                 Polyline(id="bounds", label="bounds", uv=[[8, 6], [152, 6], [152, 114], [8, 114]], closed=True,
                          dashed=True),
                 Point(id="target", label="target", uv=self.target_px, xyz_cam=self.p_target, color=(255, 80, 80)),
                 Arrow(id="push", label="push", xyz_cam=[self.T_cam_contact[:3, 3], self.T_cam_final[:3, 3]],
                       color=(230, 120, 255)),
                 Frame(id="contact", label="contact frame", T_cam=self.T_cam_contact, size_m=0.004)]
        if self.click_px is not None:
            prims.append(Point(id="click", label="click", uv=self.click_px, marker="cross", color=(90, 170, 255)))
        return PlanView(primitives=tuple(prims), figures=(
            Figure(label="target depth", value=self.p_target[2] * 1e3, unit="mm"),
            Figure(label="push length", value=self.length * 1e3, unit="mm")))


class MoveTo:
    """Acknowledge/automatic step: stream setpoints to ``T_cam_goal`` at ``speed`` (m/s), done on arrival."""

    def __init__(self, T_cam_goal: np.ndarray, speed: float = 0.05) -> None:
        self.T_cam_goal, self.speed = np.asarray(T_cam_goal, float), speed
        self.moving = False
        self.p: np.ndarray | None = None
        self.halts = 0

    def start(self, ctx) -> None:
        self.p = np.asarray(ctx.robot.setpoint_cp())[:3, 3].copy()

    def tick(self, ctx):
        goal = (ctx.T_base_cam @ self.T_cam_goal)[:3, 3]
        d = goal - self.p
        n = float(np.linalg.norm(d))
        self.p = self.p + d / n * min(n, self.speed * ctx.dt) if n > 0 else self.p
        ctx.robot.servo_cp(make_T(p=self.p))
        self.moving = n > 1e-9
        if float(np.linalg.norm(np.asarray(ctx.robot.measured_cp())[:3, 3] - goal)) < 2e-4:
            self.moving = False
            return "done", "arrived"
        return "running", ""

    def halt(self, ctx) -> None:
        self.halts += 1
        self.moving = False
        ctx.robot.hold()


class HoldLine:
    """Hold-to-run step: along the line to ``T_cam_final`` only while ``ctx.may_move``."""

    def __init__(self, T_cam_start: np.ndarray, T_cam_final: np.ndarray, speed: float = 0.004) -> None:
        self.a, self.b = np.asarray(T_cam_start, float)[:3, 3], np.asarray(T_cam_final, float)[:3, 3]
        self.length = float(np.linalg.norm(self.b - self.a))
        self.speed = speed
        self.s = 0.0
        self.moving = False
        self.halts = 0

    def start(self, ctx) -> None:
        self.s = 0.0

    def tick(self, ctx):
        if self.s >= self.length - 1e-12:
            self.halt(ctx)
            return "done", "end of the line"
        if not ctx.may_move:
            if self.moving:
                self.halt(ctx)
            return "running", ""
        self.s = min(self.length, self.s + self.speed * ctx.dt)
        p = self.a + (self.b - self.a) * (self.s / self.length)
        ctx.robot.servo_cp(ctx.T_base_cam @ make_T(p=p))
        self.moving = True
        return "running", ""

    def halt(self, ctx) -> None:
        self.halts += 1
        self.moving = False
        ctx.robot.hold()
        p = (np.linalg.inv(ctx.T_base_cam) @ np.asarray(ctx.robot.measured_cp()))[:3, 3]
        self.s = float(np.clip((p - self.a) @ (self.b - self.a) / self.length, 0.0, self.s))


def find_mask(frame: StereoFrame) -> np.ndarray:
    """The bright disc's pixels."""
    return np.asarray(frame.left).min(axis=2) >= 240


def find_target(frame: StereoFrame) -> np.ndarray | None:
    """The bright disc's centroid (pixels), or None when there is none."""
    bright = find_mask(frame)
    if bright.sum() < 10:
        return None
    vv, uu = np.nonzero(bright)
    return np.array([uu.mean(), vv.mean()])


class ReachGesture:
    """The fake gesture (see the module docstring). ``click``: ask for a click near the target first;
    ``near_px``: how near; ``fail_job``: the perception job raises (a broken model)."""

    name = "reach"
    main_robot = "arm"

    def __init__(self, *, click: bool = True, near_px: float = 15.0, fail_job: bool = False,
                 approach_speed: float = 0.05, retract_speed: float = 0.004, model_path=None,
                 stale_px: float | None = None) -> None:
        self.click, self.near_px, self.fail_job, self.stale_px = click, near_px, fail_job, stale_px
        self.rechecks = 0
        self.approach_speed, self.retract_speed = approach_speed, retract_speed
        self.results: list = []

    def versions(self) -> dict:
        return {"reach_detector": {"path": "tests/fakes.py", "sha256": None}}

    def _detect(self, click):
        def job(ctx):
            if self.fail_job:
                raise RuntimeError("the detector's weights are corrupt")
            frame = ctx.render()
            uv = find_target(frame)
            if uv is None:
                return "no target in view"
            if click is not None and float(np.linalg.norm(uv - np.asarray(click))) > self.near_px:
                return (f"no target near the click ({click[0]:.0f}, {click[1]:.0f}): the nearest is "
                        f"{np.linalg.norm(uv - np.asarray(click)):.0f} px away")
            Z = float(frame.depth[int(uv[1]), int(uv[0])])
            return uv, CAMERA.backproject(uv, Z)[0], frame
        return job

    def _recheck(self, plan: "ReachPlan"):
        def job(ctx):
            self.rechecks += 1
            uv = find_target(ctx.render())
            if uv is None:
                return "the target is gone"
            moved = float(np.linalg.norm(uv - plan.target_px))
            return f"the target moved {moved:.1f} px (tolerance {self.stale_px} px)" if moved > self.stale_px else None
        return job

    def _edit(self, seen: np.ndarray, click):
        def edit(value):
            if not isinstance(value, dict) or set(value) != {"target_px"}:
                raise ValueError(f"a reach plan edit is {{'target_px': [u, v]}}, got {value!r}")
            uv = np.asarray(value["target_px"], float).reshape(-1)
            if uv.shape != (2,) or not np.all(np.isfinite(uv)):
                raise ValueError("target_px must be two finite numbers")

            def job(ctx):
                off = float(np.linalg.norm(uv - seen))
                if off > self.near_px:
                    raise ValueError(f"the edited target is {off:.0f} px from the target seen (at most "
                                     f"{self.near_px:.0f} px)")
                return self._plan(uv, click)
            return job
        return edit

    @staticmethod
    def _plan(uv, click) -> "ReachPlan":
        Z = SURFACE_Z
        p = CAMERA.backproject(np.asarray(uv, float), Z)[0]
        return ReachPlan(target_px=np.asarray(uv, float), click_px=None if click is None else np.asarray(click, float),
                         p_target=p, T_cam_above=make_T(p=p - [0, 0, 0.015]), T_cam_contact=make_T(p=p - [0, 0, 0.003]),
                         T_cam_final=make_T(p=p - [0, 0, 0.003] + [0.01, 0, 0]))

    @staticmethod
    def _measure(ctx):
        return ctx.state.tool.copy()

    def program(self, rig):
        click = None
        if self.click:
            click = (yield AskInput("click", "click the target on the left image")).value
        edited = None
        while True:                                    # until a plan is run (a withdrawn plan: perceive again)
            if edited is None:
                while True:
                    found = yield Perceive(self._detect(click), "finding the target")
                    if not isinstance(found, str):
                        break
                    if click is None:
                        return Outcome("nothing_detected", found)
                    yield Refuse(found)
                    click = (yield AskInput("click", "click the target on the left image")).value
                uv, p, frame = found
                yield Record("detection", {"target_px": uv.tolist()},
                             images={"left": frame.left, "target_mask": (find_mask(frame) * 255).astype(np.uint8)})
                plan = self._plan(uv, click)
            else:
                plan, edited = edited, None
            steps = [Step(id="approach", name="approach", kind=StepKind.ACKNOWLEDGE, digest=plan.digest,
                          description="above the target"),
                     Step(id="descend", name="descend", kind=StepKind.AUTOMATIC, digest=plan.digest,
                          description="onto the target"),
                     Step(id="retract", name="retract", kind=StepKind.HOLD_TO_RUN, digest=plan.digest,
                          description="10 mm along +x while held")]
            yield Propose(plan, steps, recheck=None if self.stale_px is None else self._recheck(plan),
                          recheck_steps=("approach",), edit=self._edit(uv, click))
            outcome = Outcome("done", "reached")
            try:
                for step, ex in ((steps[0], MoveTo(plan.T_cam_above, self.approach_speed)),
                                 (steps[1], MoveTo(plan.T_cam_contact, self.approach_speed)),
                                 (steps[2], HoldLine(plan.T_cam_contact, plan.T_cam_final, self.retract_speed))):
                    result = yield Run(step.id, ex)
                    self.results.append((step.id, result))
                    if not result.done:
                        outcome = Outcome("failed", f"step '{step.name}' failed: {result.reason}")
                        break
            except PlanWithdrawn as stale:
                if stale.replacement is not None:      # the surgeon's edit: proposed in place of the plan
                    edited = stale.replacement
                    continue
                yield Record("message", {"message": f"plan withdrawn ({stale.reason}): finding the target again"})
                click = None
                continue
            except Interrupted as stop:
                outcome = Outcome(stop.outcome, stop.reason)
            break
        tool = yield Perceive(self._measure, "measuring", phase="measuring")
        travel = float(np.linalg.norm(tool - plan.T_cam_contact[:3, 3]))
        yield Metrics({"travel_m": travel}, figures=(Figure(label="travel", value=travel * 1e3, unit="mm"),))
        return outcome


class ProgramGesture:
    """A gesture running ``fn(rig)`` (a generator function) as its program."""

    name = "reach"
    main_robot = "arm"

    def __init__(self, fn: Callable[[Any], Any]) -> None:
        self.fn = fn

    def versions(self) -> dict:
        return {}

    def program(self, rig):
        return self.fn(rig)
