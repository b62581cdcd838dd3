"""The gesture interface: what a gesture is, what its program asks of the supervisor, what it gets back.

A gesture (one module per gesture in ``core/tasks/``) is a *program* the
:class:`~core.tasks.supervisor.Supervisor` drives, not code inside it. ``program(rig)`` is a
generator that yields effects and returns an :class:`Outcome`::

    res   = yield Perceive(job, "detecting …")        # job(ctx) on the perception worker → its result
    click = yield AskInput("click", "click the tip")  # → Input(kind, value, source, t)
    yield Refuse("no thread near the click")          # answer to that input; then AskInput again
    yield Propose(plan, steps, recheck=job)           # plan.digest / to_dict() / view(); steps await ack
    r     = yield Run("approach", executor)           # → StepResult("done" | "failed", reason)
    yield Record("trial", {...}, images)              # an event of the session
    yield Metrics({...}, figures)                     # merged into the snapshot's metrics
    return Outcome("done", "grasped")

On an emergency stop, abort, close, robot fault or an interlock during motion the supervisor halts
every robot, marks the steps aborted (failed for a fault) and *throws* :class:`Interrupted` into
the program at its current ``yield``. The program may catch it to ``Perceive`` / ``Metrics`` /
``Record`` (retraction measures the visible background after an abort) and return; a ``Run``,
``AskInput`` or ``Propose`` after an interruption closes the program. A program that raises ends
the session ``failed`` with the error recorded in an ``error`` event.

A plan can go stale: ``Propose(…, recheck=job)`` names a perception job that says why the scene
no longer matches the plan (or ``None``). The supervisor runs it while a guarded step awaits its
acknowledgement and once more just before that step moves; when it names a reason, the plan is
withdrawn (its acknowledgement refused) and :class:`PlanWithdrawn` is thrown into the program at its
``Run``, which perceives again and proposes a fresh plan. The surgeon may also edit a plan before
acknowledging it (``Propose(…, edit=fn)``): an accepted edit withdraws the plan the same way, with
the edited plan as the exception's ``replacement``, which the program proposes in its place.

Everything here is pure data (frozen dataclasses) and protocols: no threads, no pybullet.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from core.tasks.steps import Step, StepKind
from core.tasks.view import Figure, PlanView

__all__ = ["Gesture", "Plan", "Executor", "Effect", "Perceive", "AskInput", "Refuse", "Propose", "Run", "Record",
           "Metrics", "Outcome", "Interrupted", "PlanWithdrawn", "Input", "InputRefused", "StepResult", "ExecContext",
           "PerceiveContext", "INPUT_KINDS", "OUTCOMES", "PHASES_PERCEIVE", "click_value"]

#: the inputs a program may ask the surgeon for
INPUT_KINDS = ("click", "choice")
#: how a session ends
OUTCOMES = ("done", "failed", "nothing_detected", "aborted", "emergency_stop")
#: what the console shows while a perception job runs
PHASES_PERCEIVE = ("perceiving", "measuring")


# ----------------------------------------------------------------------------- effects

@dataclass(frozen=True)
class Perceive:
    """Run ``job(ctx)`` on the perception worker (``ctx``: :class:`PerceiveContext`); the program gets
    its return value back (an exception raised inside the job is thrown into the program)."""

    job: Callable[["PerceiveContext"], Any]
    label: str = "perceiving"
    phase: str = "perceiving"

    def __post_init__(self) -> None:
        if not callable(self.job):
            raise TypeError("Perceive needs a callable job(ctx)")
        if self.phase not in PHASES_PERCEIVE:
            raise ValueError(f"Perceive phase must be one of {PHASES_PERCEIVE}, got {self.phase!r}")


@dataclass(frozen=True)
class AskInput:
    """Wait for the surgeon: a ``click`` on the left image (value: ``(u, v)`` pixels) or a ``choice``
    among ``options`` (value: one of them). The program gets an :class:`Input` back."""

    kind: str
    prompt: str
    options: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.kind not in INPUT_KINDS:
            raise ValueError(f"input kind must be one of {INPUT_KINDS}, got {self.kind!r}")
        if self.kind == "choice" and not self.options:
            raise ValueError("a choice needs options")
        if self.options is not None:
            object.__setattr__(self, "options", tuple(str(o) for o in self.options))


@dataclass(frozen=True)
class Refuse:
    """The answer to the last input: refused, with the reason the surgeon is shown (REST: 422).
    The program yields it before asking again."""

    reason: str


@dataclass(frozen=True)
class Propose:
    """Show ``plan`` (its ``digest``, ``to_dict()`` and ``view()``) and make ``steps`` current; every
    step must carry the plan's digest. ``data`` is added to the ``plan`` event (e.g. timings).

    ``recheck``: a perception job ``job(ctx) -> str | None`` saying why the scene has moved beyond the
    gesture's tolerance since the plan was computed (``None``: it still holds); ``recheck_steps``:
    the steps it guards (default: every acknowledge and hold-to-run step) — while one awaits its
    acknowledgement the job runs every ``SupervisorConfig.recheck_period``, and once more after the
    acknowledgement, before the step moves.

    ``edit``: how the surgeon may edit the plan before acknowledging its first step:
    ``edit(value) -> job`` checks the edit's form at once (ValueError naming what is wrong) and
    returns a perception job ``job(ctx) -> Plan`` that re-plans with the same rules as the gesture's
    own plan, raising ValueError with the reason it refuses.
    """

    plan: "Plan"
    steps: tuple[Step, ...]
    data: Mapping[str, Any] = field(default_factory=dict)
    recheck: Callable[["PerceiveContext"], str | None] | None = None
    recheck_steps: tuple[str, ...] | None = None
    edit: Callable[[Any], Callable[["PerceiveContext"], Any]] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "steps", tuple(self.steps))
        if self.recheck is not None and not callable(self.recheck):
            raise TypeError("Propose recheck must be a callable job(ctx) -> reason | None")
        if self.edit is not None and not callable(self.edit):
            raise TypeError("Propose edit must be a callable edit(value) -> job(ctx) -> Plan")
        if self.recheck_steps is None:
            guarded = tuple(s.id for s in self.steps if s.kind is not StepKind.AUTOMATIC)
        else:
            guarded = tuple(str(x) for x in self.recheck_steps)
            unknown = sorted(set(guarded) - {s.id for s in self.steps})
            if unknown:
                raise ValueError(f"recheck_steps names steps that are not proposed: {unknown}")
        object.__setattr__(self, "recheck_steps", guarded)
        if not self.steps:
            raise ValueError("a proposal needs at least one step")
        ids = [s.id for s in self.steps]
        if len(set(ids)) != len(ids):
            raise ValueError(f"step ids must be unique, got {ids}")
        digest = getattr(self.plan, "digest", None)
        if not isinstance(digest, str) or not digest:
            raise ValueError("the plan needs a non-empty digest")
        for s in self.steps:
            if s.digest != digest:
                raise ValueError(f"step {s.id!r} carries digest {s.digest!r}, not the plan's {digest!r}")


@dataclass(frozen=True)
class Run:
    """Run one of the proposed steps with ``executor`` (see :class:`Executor`). Acknowledge steps wait
    for an acknowledgement with the plan's digest, hold-to-run steps for a fresh pedal press,
    automatic steps start at once when the step run before them is done."""

    step_id: str
    executor: "Executor"


@dataclass(frozen=True)
class Record:
    """An event of the session (``trial``, ``simi``, ``detection``, ``grasp_error``…); ``images``
    (name → H×W×3 or H×W uint8) are stored as frames. The supervisor's own kinds are refused."""

    kind: str
    data: Mapping[str, Any] = field(default_factory=dict)
    images: Mapping[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class Metrics:
    """Measurements merged into the snapshot's metrics and emitted as a ``metrics`` event.
    ``figures``: how the console shows them (labels and units); ``images`` are stored as frames."""

    values: Mapping[str, Any]
    figures: tuple[Figure, ...] = ()
    images: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "figures", tuple(self.figures))


Effect = Perceive | AskInput | Refuse | Propose | Run | Record | Metrics


# ----------------------------------------------------------------------------- what comes back

@dataclass(frozen=True)
class Outcome:
    """What the program returns: ``outcome`` (one of :data:`OUTCOMES`), a message for the surgeon,
    and final metrics."""

    outcome: str
    message: str = ""
    metrics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {self.outcome!r}")


@dataclass(frozen=True)
class Input:
    """The surgeon's answer to an :class:`AskInput`: ``value`` is ``(u, v)`` (left-image pixels,
    floats) for a click, an option for a choice; ``t`` in the session clock's seconds."""

    kind: str
    value: Any
    source: str
    t: float


@dataclass(frozen=True)
class StepResult:
    """How a :class:`Run` ended: ``status`` ``"done"`` or ``"failed"``, with the executor's reason."""

    status: str
    reason: str = ""

    @property
    def done(self) -> bool:
        return self.status == "done"


class Interrupted(Exception):
    """Thrown into the program when the session is interrupted (emergency stop, abort, close, robot
    fault, interlock during motion): ``outcome`` is how the session will end, ``reason`` why."""

    def __init__(self, outcome: str, reason: str) -> None:
        super().__init__(f"{outcome}: {reason}")
        self.outcome, self.reason = outcome, reason


class PlanWithdrawn(Exception):
    """Thrown into the program at its ``Run`` when the plan is withdrawn (its steps aborted, an
    acknowledgement of its ``digest`` refused): the recheck found the scene moved (``reason`` says
    what moved; the program perceives again and proposes a fresh plan, or returns an Outcome), or
    the surgeon edited it (``replacement``: the edited plan, which the program proposes instead)."""

    def __init__(self, reason: str, digest: str = "", replacement: Any = None) -> None:
        super().__init__(reason)
        self.reason, self.digest, self.replacement = reason, digest, replacement


class InputRefused(Exception):
    """An input that was not taken (no input of that kind is awaited, an interlock is set, the
    session has ended): ``reason`` says why (the API answers 409 with it)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# ----------------------------------------------------------------------------- contexts

@dataclass(frozen=True, kw_only=True)
class ExecContext:
    """What an executor sees at one tick (control thread).

    t, dt: session time and control period (s); may_move: a hold-to-run step may move now (pedal
    held after a fresh press, heartbeat fresh, no interlock); robots: the rig's robots by name;
    T_base_cams: the camera pose in each robot's base frame *as the robot estimates it* (its
    registration, ``inv(robot.T_cam_base_estimate)``); main: the gesture's main robot, for the
    :attr:`robot` / :attr:`T_base_cam` shortcuts.
    """

    t: float
    dt: float
    may_move: bool
    robots: Mapping[str, Any]
    main: str
    T_base_cams: Mapping[str, np.ndarray]
    rig: Any = None
    #: ``submit(job) -> Future``: run ``job(PerceiveContext)`` on the perception worker (the rig's
    #: state now, rendered off the control thread) and poll the future in later ticks — how a
    #: vision-in-the-loop executor (paper 001's needle servo) sees the camera without blocking the
    #: control loop; None where no worker is given (an executor tested on its own)
    submit: Callable[[Callable[["PerceiveContext"], Any]], Any] | None = None

    @property
    def robot(self) -> Any:
        """The gesture's main robot."""
        return self.robots[self.main]

    @property
    def T_base_cam(self) -> np.ndarray:
        """The estimated camera pose in the main robot's base frame (4×4, m)."""
        return self.T_base_cams[self.main]

    def T_base_cam_of(self, name: str) -> np.ndarray:
        """The estimated camera pose in robot ``name``'s base frame (4×4, m)."""
        return self.T_base_cams[name]

    @classmethod
    def single(cls, robot: Any, *, t: float, dt: float, T_base_cam: np.ndarray, may_move: bool,
               name: str = "robot") -> "ExecContext":
        """A context with one robot (tests of an executor on its own)."""
        return cls(t=t, dt=dt, may_move=may_move, robots={name: robot}, main=name,
                   T_base_cams={name: np.asarray(T_base_cam, dtype=float)})


class PerceiveContext:
    """What a perception job sees (perception worker): ``state`` (``rig.snapshot()`` taken when the
    job was submitted), ``camera`` (the rig's stereo camera model) and :meth:`render`."""

    def __init__(self, state: Any, camera: Any, render: Callable[[Any], Any]) -> None:
        self.state, self.camera = state, camera
        self._render = render
        #: the frames of ``state`` rendered by this job (the last one becomes the live image)
        self.frames: list[Any] = []

    def render(self, state: Any = None) -> Any:
        """Render ``state`` (default: this job's state) to a ``StereoFrame`` on the worker's renderer.
        A render of the job's own state is what the console shows; one of a changed state (e.g. the
        tissue hidden for a reference image) is not."""
        frame = self._render(self.state if state is None else state)
        if state is None or state is self.state:
            self.frames.append(frame)
        return frame


# ----------------------------------------------------------------------------- protocols

@runtime_checkable
class Plan(Protocol):
    """A plan the surgeon acknowledges: ``digest`` hashes its numbers (an acknowledgement must name
    it), ``to_dict()`` is its JSON form (metres, pixels), ``view()`` its drawing primitives."""

    digest: str

    def to_dict(self) -> dict: ...

    def view(self) -> PlanView: ...


@runtime_checkable
class Executor(Protocol):
    """Moves the robots for one step, one control period at a time (control thread).

    ``start(ctx)`` once, then ``tick(ctx) -> (status, reason)`` every period until status is
    ``"done"`` or ``"failed"`` (``"running"`` meanwhile); ``halt(ctx)`` stops at once (hold-to-run
    release, interruption) and a later tick may resume. An optional ``moving`` attribute says
    whether it commanded motion in the last tick.
    """

    def start(self, ctx: ExecContext) -> None: ...

    def tick(self, ctx: ExecContext) -> tuple[str, str]: ...

    def halt(self, ctx: ExecContext) -> None: ...


@runtime_checkable
class Gesture(Protocol):
    """One supervised gesture. ``name`` is its task name (``retraction``, ``thread-grasp``);
    ``main_robot`` the rig robot it mainly moves (the console's tool display); ``versions()`` the
    models it loaded (``{"flap_unet": {"path": <repository-relative>, "sha256": …}}``)."""

    name: str
    main_robot: str

    def versions(self) -> dict: ...

    def program(self, rig: Any) -> Generator[Effect, Any, Outcome]: ...


def click_value(value: Any) -> tuple[float, float]:
    """A click's ``(u, v)`` as two finite floats; ValueError saying what is wrong otherwise."""
    try:
        u, v = (float(x) for x in value)
    except (TypeError, ValueError):
        raise ValueError(f"a click is two numbers (u, v), got {value!r}") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValueError(f"a click must be finite, got ({u}, {v})")
    return u, v
