"""The supervisor: one session of one gesture on one rig, advanced one control period at a time.

The supervisor drives a gesture's *program* (:mod:`core.tasks.gesture`): it carries out the
effects the program yields — perception jobs, inputs, a plan and its steps, step executions,
records, metrics — and keeps what every gesture shares and what safety needs: the command queue,
the acknowledgement/digest rule, hold-to-run, heartbeats, the emergency stop, abort, interlocks,
robot faults, events and snapshots. It names no gesture, model or plan field.

Threads (design notes, "The supervisory loop"):

- the **control thread** calls :meth:`Supervisor.tick` at the fixed ``control_period``; it owns the
  rig (physics world, robots) and runs the program and the executors. ``tick`` never blocks on
  perception, rendering, I/O or a network: a perception job is submitted to ``executor`` and its
  result is picked up by a later tick when the future is done;
- the **perception worker** (``executor``: a single-worker ``ThreadPoolExecutor`` in the server)
  owns the renderer: every render runs there (in a child process, :mod:`core.tasks.render_process`,
  when an executor is given: pybullet holds the GIL while it renders). ``executor=None`` runs each
  job inline at submission, so a test drives a whole gesture deterministically, with no sleeps;
- **any thread** may call the commands (:meth:`acknowledge`, :meth:`pedal`, :meth:`heartbeat`,
  :meth:`connection_lost`, :meth:`emergency_stop`, :meth:`abort`, :meth:`submit_input`,
  :meth:`set_interlock`) and the views (:meth:`snapshot`, :meth:`world_state`,
  :meth:`latest_frame`). Commands are queued and applied at the start of the next tick, i.e.
  within one control period; :meth:`acknowledge`, :meth:`submit_input` and :meth:`set_interlock`
  are checked at once (a refused acknowledgement or input raises and changes nothing).

Listeners (:meth:`add_listener`) are called on the control thread, in event order, at the end of
each tick (and once from :meth:`close`); they must not block (the session store queues events to
its writer thread).

Safety rules enforced here:

- only the step awaiting acknowledgement can be acknowledged, only with the digest of its plan;
  an automatic step runs only when the step run before it in the same plan is done;
- a hold-to-run step moves only while the pedal is held after a press made while that step was
  current; release or :meth:`connection_lost` halts it (``executor.halt``) within one control
  period, and so does a missed heartbeat: a tick that would move the tool past
  ``config.heartbeat_timeout`` (less ``heartbeat_margin``) after the last heartbeat halts it
  instead (so it has stopped within one period of the timeout); a new press is needed to resume;
- :meth:`emergency_stop` works in every state: every robot holds, the current and remaining steps
  are aborted, the session ends; :meth:`abort` does the same without the emergency flag;
- while an interlock is set (:meth:`set_interlock`) nothing moves: hold-to-run halts, an executing
  acknowledge or automatic step is halted and the session interrupted, acknowledgements and inputs
  are refused with the interlock's reason;
- a robot whose ``operating_state`` is ``"FAULT"`` halts every robot, fails the executing step with
  the robot's ``fault_reason`` and ends the session ``failed``.

Times are seconds of ``clock()``; with ``clock=None`` the clock is the simulated time of the rig
(``rig.time``), so acknowledgement latencies and heartbeat ages are in simulated seconds.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import threading
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.geometry.se3 import inv_T
from core.tasks.gesture import (
    AskInput,
    ExecContext,
    Input,
    InputRefused,
    Interrupted,
    Metrics,
    Outcome,
    Perceive,
    PerceiveContext,
    PlanWithdrawn,
    Propose,
    Record,
    Refuse,
    Run,
    StepResult,
    click_value,
)
from core.tasks.steps import Acknowledgement, AckRefused, Step, StepKind, StepState, ack_refusal
from core.tasks.view import PlanView
from core.versions import software_versions

__all__ = ["Supervisor", "SupervisorConfig", "SupervisorSnapshot", "Event", "AckRefused", "InputRefused",
           "EVENT_KINDS", "HALT_CAUSES", "run_inline"]

#: the events the supervisor itself emits; a program's ``Record`` may use any other kind
#: (``detection``, ``trial``, ``simi``, ``message``, ``error``, …)
EVENT_KINDS = ("session_started", "plan", "step_state", "ack", "ack_refused", "pedal", "halt", "heartbeat_lost",
               "connection_lost", "estop", "abort", "trace", "metrics", "input", "input_refused", "interlock",
               "fault", "plan_withdrawn", "plan_edited", "edit_refused", "sim", "error", "message", "session_ended")
_RESERVED = frozenset(EVENT_KINDS) - {"error", "message"}

#: effects a program may yield in a row without waiting (a program that loops without waiting is a bug)
MAX_EFFECTS_PER_RESUME = 1000
#: the key of ``snapshot.faults`` (and a ``fault`` event's ``robot``) when the live render fails
VIEW_FAULT = "endoscope view"
_ERROR_SOURCE_PERCEPTION = "perception"
#: what ``snapshot.halt["cause"]`` names: the pedal released (by its source: a key, the button, a
#: page going away or hidden, control taken), the heartbeats stopped, the controlling connection
#: dropped, an interlock, the emergency stop (``source`` says by whom), an abort, a robot fault
HALT_CAUSES = ("released", "heartbeat_lost", "connection_lost", "interlock", "estop", "aborted", "fault")


@dataclass(frozen=True, kw_only=True)
class SupervisorConfig:
    """Settings of a session. Times in seconds.

    heartbeat_timeout: a hold-to-run step halts when the last heartbeat is older than this
        (``None``: heartbeats are not required — only for scripted use without a console).
    trace_period: period of ``trace`` events (tool pose, every robot's ``setpoint_jp``) while a step
        executes (20 Hz).
    live_frame_period: period of live renders for :meth:`latest_frame` (15 Hz: the pages must get ≥ 10
        frames/s while the tool moves, issue 15; ``None``: only the
        frames the gesture's perception jobs render — tests).
    state_period: period of the rig snapshots returned by :meth:`world_state`.
    render_process: render in a child process (:mod:`core.tasks.render_process`) — pybullet holds
        the GIL while it renders, which would stall the control thread; ``None``: a process when an
        executor is given, in the calling thread when inline (tests).
    recheck_period: how often a plan's recheck job (``Propose.recheck``) runs while a guarded step
        awaits its acknowledgement (``None``: only once, after the acknowledgement, before it moves).
    heartbeat_margin: how much earlier than the timeout a tick already counts the heartbeat as
        lost (s): the last heartbeat's delivery through the socket and a late control tick, which
        the server cannot see, come out of it. 40 ms: ``assent bench stop --ws`` (100 watching
        clients, 2-core machine) measured the last heartbeat's delivery at 5.5 ms typically but up to
        25 ms on an idle machine and 30–50 ms once per run under load, and ticks up to 3.3 ms late
        (2026-12-18). At the console's default 1 s timeout the tool halts 955 ms after the last
        heartbeat received, still nine heartbeats (every 100 ms) later.
    """

    heartbeat_timeout: float | None = 0.5
    trace_period: float = 0.05
    live_frame_period: float | None = 1 / 15
    state_period: float = 1.0 / 30.0
    render_process: bool | None = None
    recheck_period: float | None = 1.0
    heartbeat_margin: float = 0.04

    def __post_init__(self) -> None:
        if self.recheck_period is not None and self.recheck_period <= 0:
            raise ValueError(f"recheck_period must be positive or None, got {self.recheck_period}")
        if self.heartbeat_timeout is not None and self.heartbeat_timeout <= 0:
            raise ValueError(f"heartbeat_timeout must be positive or None, got {self.heartbeat_timeout}")
        if not 0.0 <= self.heartbeat_margin < (self.heartbeat_timeout or float("inf")):
            raise ValueError(f"heartbeat_margin must be ≥ 0 and below heartbeat_timeout, got {self.heartbeat_margin}")
        if self.trace_period <= 0 or self.state_period <= 0:
            raise ValueError("trace_period and state_period must be positive")
        if self.live_frame_period is not None and self.live_frame_period <= 0:
            raise ValueError("live_frame_period must be positive or None")


@dataclass(frozen=True, kw_only=True)
class Event:
    """Something that happened in a session. ``images`` (name → H×W×3 or H×W uint8) become files."""

    kind: str
    t: float
    step_id: str | None = None
    data: dict = field(default_factory=dict)
    images: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class SupervisorSnapshot:
    """A consistent, immutable view of the session for the console.

    steps: ``[{id, name, kind ('acknowledge' | 'hold_to_run' | 'automatic'), state, digest,
    description, ack, reason}]``; plan: the plan's JSON dict (``plan.to_dict()``) or None;
    view: the plan's drawing primitives (``PlanView.to_json()``) or None;
    phase: 'perceiving' | 'awaiting_input' | 'awaiting_ack' | 'executing' | 'measuring' | 'finished';
    input: the awaited input ``{kind, prompt, options, error, pending}`` or None;
    tool: the main robot's tool ``{"T_world_tool": 4×4 list (m, simulator truth) or None, "jaw": rad,
    "T_cam_tool_estimate": 4×4 list (the tool in the camera frame as the robot believes it)}``;
    metrics: what the program measured; measurements: how to show them (``Figure.to_json()``);
    interlocks: name → reason of every interlock set; faults: robot name → fault reason;
    withdrawn: the last plan withdrawn as stale ``{digest, reason, t}`` or None;
    outcome: None until decided, then 'done' | 'aborted' | 'emergency_stop' | 'failed' | 'nothing_detected';
    halt: why the tool last stopped, until it moves again — ``{cause, reason, source, t}`` with
    ``cause`` one of :data:`HALT_CAUSES` — or None.
    """

    t: float
    task: str
    scene: str
    seed: int
    phase: str
    steps: tuple[dict, ...]
    current_step: str | None
    plan: dict | None
    view: dict | None
    input: dict | None
    message: str
    tool: dict
    metrics: dict
    measurements: tuple[dict, ...]
    interlocks: dict
    faults: dict
    withdrawn: dict | None
    pedal_held: bool
    moving: bool
    estopped: bool
    finished: bool
    outcome: str | None
    halt: dict | None = None


class _InlineExecutor(concurrent.futures.Executor):
    """Runs each job at submission on the caller's thread (tests: deterministic, no sleeps)."""

    def submit(self, fn, /, *args, **kwargs):
        future: concurrent.futures.Future = concurrent.futures.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(exc)
        return future


@dataclass
class _Wait:
    """What the program waits for: a perception job, an input, or a step."""

    kind: str                                  # "perceive" | "input" | "run"
    effect: Any
    future: concurrent.futures.Future | None = None
    ctx: PerceiveContext | None = None
    step: Step | None = None


class _BadEffect(Exception):
    """An effect the supervisor cannot carry out: ``cause`` is thrown into the program."""

    def __init__(self, cause: BaseException) -> None:
        super().__init__(str(cause))
        self.cause = cause


class _CloseProgram(Exception):
    """The program asked for something it may no longer do (after an interruption): close it."""


class Supervisor:
    """One session: a rig, a gesture's program, its steps, and the surgeon's commands.

    Args:
        gesture: a :class:`~core.tasks.gesture.Gesture` (``name``, ``main_robot``, ``versions()``,
            ``program(rig)``).
        rig: what a scene builds (``robots`` by name, ``camera``, ``spec``, ``control_period``,
            ``time``, ``step()``, ``snapshot()``, ``visuals()``, ``close()``; optionally
            ``make_renderer(process=...)``). The supervisor owns it and closes it.
        executor: runs perception and rendering off the control thread; ``None`` = inline.
        clock: time source (s) for events, latencies and heartbeat ages; ``None`` = simulated time.
        config: :class:`SupervisorConfig`.

    :meth:`for_scene` builds gesture and rig from a task name, a scene and a seed.
    """

    def __init__(self, *, gesture: Any, rig: Any, executor: concurrent.futures.Executor | None = None,
                 clock: Callable[[], float] | None = None, config: SupervisorConfig = SupervisorConfig()) -> None:
        self.gesture, self.rig, self.config = gesture, rig, config
        self.task_name = str(gesture.name)
        spec = getattr(rig, "spec", None)
        self.scene_name = str(getattr(spec, "name", None) or type(rig).__name__)
        self.seed = int(getattr(rig, "seed", 0) or 0)
        self.control_period: float = float(rig.control_period)
        self._clock = clock if clock is not None else (lambda: float(self.rig.time))
        self._executor = executor if executor is not None else _InlineExecutor()
        self._renderer = None  # created on the perception worker, which owns it
        self._visuals = list(rig.visuals()) if hasattr(rig, "visuals") else []
        self._render_in_process = (executor is not None) if config.render_process is None else config.render_process
        self._robots: dict[str, Any] = dict(rig.robots)
        if not self._robots:
            raise ValueError("the rig has no robots")
        self._first_robot = next(iter(self._robots))

        self._lock = threading.RLock()
        self._commands: deque[tuple[str, float, Any, str]] = deque()
        self._listeners: list[Callable[[Event], None]] = []
        self._pending: list[Event] = []
        # the plan and its steps
        self._plan = None
        self._plan_dict: dict | None = None
        self._view: PlanView | None = None
        self._view_json: dict | None = None
        self._steps: list[Step] = []
        self._executors: dict[str, Any] = {}
        self._to_start: set[str] = set()
        self._fresh: set[str] = set()          # steps that started executing during this tick's program run
        self._last_run: Step | None = None
        # staleness: the plan's recheck job, the steps it guards, the one in flight, withdrawn digests
        self._recheck: Callable[[PerceiveContext], str | None] | None = None
        self._recheck_steps: frozenset[str] = frozenset()
        self._recheck_future: concurrent.futures.Future | None = None
        self._recheck_gate = False             # the job in flight was submitted after the acknowledgement
        self._t_last_recheck = -np.inf
        self._gate: set[str] = set()           # acknowledged steps waiting for a recheck before they move
        self._withdrawn: dict[str, str] = {}   # digest → why it was withdrawn
        self._last_withdrawn: dict | None = None
        # the surgeon's plan edits: how (Propose.edit), the one being re-planned, the answer awaited
        self._edit: Callable[[Any], Any] | None = None
        self._editing: tuple | None = None      # (job future, reply future, digest, value, source)
        self._edit_reply: concurrent.futures.Future | None = None
        # the program
        self._program = None
        self._wait: _Wait | None = None
        self._interrupt: Interrupted | None = None
        self._closing = False
        self._thrown: tuple[BaseException, str] | None = None
        # inputs
        self._input_future: concurrent.futures.Future | None = None
        self._input_received: Input | None = None
        self._input_error: str | None = None
        # safety state
        self._interlocks: dict[str, str] = {}
        self._faults: dict[str, str] = {}
        self._estopped = False
        self._pedal_held = False
        self._pedal_armed = False
        self._last_heartbeat: float | None = None
        self._moving = False
        self._halt: dict | None = None
        self._t_moved: float | None = None   # the last tick that moved the hold-to-run tool
        # what the console sees
        self._phase = "perceiving"
        self._message = "starting"
        self._outcome: str | None = None
        self._finished = False
        self._metrics: dict = {}
        self._measurements: dict[str, dict] = {}
        self._live: concurrent.futures.Future | None = None
        self._t_last_live = -np.inf
        self._t_last_trace = -np.inf
        self._t_last_state = -np.inf
        self._latest_frame = None
        self._world_state = rig.snapshot()
        self._closed = False
        self._tool = self._tool_view()

        t = self.now()
        camera = getattr(rig, "camera", None)
        self._emit("session_started", t, data={
            "task": self.task_name, "scene": self.scene_name, "seed": self.seed,
            "control_period_s": self.control_period, "main_robot": self._main, "robots": list(self._robots),
            "versions": {"software": software_versions(), "gesture": gesture.versions()},
            "camera": camera.to_dict() if hasattr(camera, "to_dict") else None})
        with self._lock:
            self._program = gesture.program(rig)
            self._resume(t)
            self._snapshot = self._build_snapshot(t)

    @classmethod
    def for_scene(cls, task: Any, scene: Any, seed: int, *, gesture_config: dict | None = None,
                  **kwargs: Any) -> "Supervisor":
        """A session of ``task`` (a task name from :mod:`core.tasks.registry`, or a gesture) on the
        simulated rig of ``scene`` (a scene name or ``SceneSpec``) with ``seed``.

        Raises ValueError for an unknown task or scene (naming the known ones) and for a scene built
        for another gesture kind (``SceneSpec.task``). ``kwargs`` go to the constructor.
        """
        from core.sim.world import World
        from core.tasks.registry import make_gesture

        gesture = make_gesture(task, **(gesture_config or {})) if isinstance(task, str) else task
        rig = World.from_scene(scene, seed)
        try:
            kind = getattr(getattr(rig, "spec", None), "task", None)
            if kind is not None and kind != gesture.name:
                name = getattr(rig.spec, "name", scene)
                raise ValueError(f"scene {name!r} is a {kind!r} scene; it cannot run task {gesture.name!r}")
            return cls(gesture=gesture, rig=rig, **kwargs)
        except BaseException:
            rig.close()
            raise

    @property
    def _main(self) -> str:
        """The gesture's main robot now (``gesture.main_robot``, read each time: a gesture may name
        the arm its plan chose), the rig's first robot when it names none of the rig's."""
        main = getattr(self.gesture, "main_robot", None)
        return main if main in self._robots else self._first_robot

    # ------------------------------------------------------------------ views
    def now(self) -> float:
        return float(self._clock())

    def snapshot(self) -> SupervisorSnapshot:
        """The latest immutable view (rebuilt after every tick and every accepted command checked at once)."""
        return self._snapshot

    def world_state(self):
        """The latest rig snapshot (``WorldState``: link poses, joints, jaws) for the 3D view."""
        return self._world_state

    def latest_frame(self):
        """The latest rendered ``StereoFrame`` (perception, live or measurement render), or None."""
        return self._latest_frame

    @property
    def plan(self):
        """The current plan object (the gesture's frozen plan) or None."""
        return self._plan

    @property
    def view(self) -> PlanView | None:
        """The current plan's drawing primitives (masks with their pixels), or None."""
        return self._view

    @property
    def robot(self):
        """The gesture's main robot."""
        return self._robots[self._main]

    @property
    def robots(self) -> dict:
        return dict(self._robots)

    @property
    def world(self):
        """The rig (kept under its old name: the simulated world)."""
        return self.rig

    def add_listener(self, fn: Callable[[Event], None]) -> None:
        """Call ``fn(event)`` for every later event, on the control thread. ``fn`` must not block."""
        with self._lock:
            self._listeners.append(fn)

    # --------------------------------------------------------------- commands
    def acknowledge(self, step_id: str, digest: str, source: str) -> None:
        """Acknowledge the step awaiting acknowledgement with the digest of the plan shown.

        Raises :class:`AckRefused` (and changes nothing) for any other step, an older or wrong
        digest, a finished session or while an interlock is set. Records the source and the
        latency since the step began awaiting.
        """
        with self._lock:
            t = self.now()
            withdrawn = self._withdrawn.get(digest)
            if withdrawn is not None:
                withdrawn = f"plan {digest!r} was withdrawn: {withdrawn}; acknowledge the fresh plan"
            reason = ("session is finished" if self._ended else self._interlock_reason()
                      or withdrawn or ack_refusal(self._steps, step_id, digest))
            if reason is not None:
                self._emit("ack_refused", t, step_id=step_id,
                           data={"reason": reason, "digest": digest, "source": source})
                raise AckRefused(reason)
            step = next(s for s in self._steps if s.id == step_id)
            self._accept_ack(step, source, t)
            self._snapshot = self._build_snapshot(t)

    def edit_plan(self, digest: str, value: Any, source: str) -> concurrent.futures.Future:
        """The surgeon's edit of the plan shown (digest ``digest``), before its first step is
        acknowledged. The Future resolves to ``("plan", plan_dict)`` — the edited plan, with a new
        digest, now awaiting acknowledgement — or ``("refused", reason)`` when the gesture's rules
        refuse it (nothing changes). Raises :class:`InputRefused` at once when no plan can be edited
        now (none shown, an older digest, a step already acknowledged, an edit already being checked,
        an interlock, a finished session) and ValueError for an edit of the wrong form."""
        with self._lock:
            t = self.now()
            current = getattr(self._plan, "digest", None)
            if self._ended:
                reason = "the session is finished"
            elif self._interlock_reason() is not None:
                reason = self._interlock_reason()
            elif current is None or self._edit is None:
                reason = "no plan that can be edited is shown"
            elif digest != current:
                was = self._withdrawn.get(digest)
                reason = (f"plan {digest!r} is not the plan shown (current digest {current!r})"
                          + (f": it was withdrawn ({was})" if was else ""))
            elif any(s.state not in (StepState.PLANNED, StepState.AWAITING_ACK) for s in self._steps):
                reason = "a step of this plan was already acknowledged: the plan can no longer be edited"
            elif self._editing is not None or any(c[0] == "edit" for c in self._commands):
                reason = "an edit of this plan is already being checked"
            else:
                reason = None
            if reason is not None:
                self._emit("edit_refused", t, None, {"reason": reason, "digest": digest, "source": source})
                raise InputRefused(reason)
            job = self._edit(value)                 # ValueError: the edit's form is wrong
            reply: concurrent.futures.Future = concurrent.futures.Future()
            self._commands.append(("edit", t, (digest, job, _jsonable_edit(value), reply), source))
            return reply

    def on_rig(self, fn: Callable[[Any], Any], source: str) -> concurrent.futures.Future:
        """Run ``fn(rig)`` on the control thread at the next tick (the rig belongs to it) and record a
        ``sim`` event: the simulator's own controls (e.g. ``World.disturb``), never a robot command."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._commands.append(("rig", self.now(), (fn, fut), source))
        return fut

    def pedal(self, pressed: bool, source: str) -> None:
        """Pedal (or hold key) pressed/released. A press acknowledges an awaiting hold-to-run step."""
        self._commands.append(("pedal", self.now(), bool(pressed), source))

    def heartbeat(self, source: str) -> None:
        """The controlling console is alive (the websocket sends these a few times per second)."""
        self._last_heartbeat = self.now()

    def connection_lost(self, source: str) -> None:
        """The controlling console's connection dropped: halts a hold-to-run step like a release."""
        self._commands.append(("connection_lost", self.now(), None, source))

    def emergency_stop(self, source: str) -> None:
        """Emergency stop, in every state: every robot holds, the steps are aborted, the session ends."""
        self._commands.append(("estop", self.now(), None, source))

    def abort(self, source: str) -> None:
        """Abort the session: every robot holds, the current and later steps are aborted."""
        self._commands.append(("abort", self.now(), None, source))

    def submit_input(self, kind: str, value: Any, source: str) -> concurrent.futures.Future:
        """Answer the awaited input (a ``click`` ``(u, v)`` on the left image, or a ``choice``).

        Returns a Future that resolves to ``("plan", plan_dict)`` when the program proposes a plan
        after it, or ``("refused", reason)`` when the program (or this check: a click off the image,
        an option not offered) refuses it. Raises :class:`InputRefused` at once, changing nothing,
        when no input of that kind is awaited, one is already being answered, an interlock is set
        or the session is finished; the Future raises it when the session ends before answering.
        """
        with self._lock:
            t = self.now()
            w = self._wait
            if self._ended:
                reason = "session is finished"
            elif self._interlock_reason():
                reason = self._interlock_reason()
            elif w is None or w.kind != "input" or w.effect.kind != kind:
                waiting = w is not None and w.kind == "input"
                awaited = f"a {w.effect.kind} is awaited" if waiting else "no input is awaited"
                reason = f"no {kind} is awaited now ({awaited}; phase {self._phase}); nothing was changed"
            elif self._input_future is not None:
                reason = f"a {kind} is already being answered; wait for its answer"
            else:
                reason = None
            if reason is not None:
                raise InputRefused(reason)
            fut: concurrent.futures.Future = concurrent.futures.Future()
            try:
                value = self._check_input(w.effect, value)
            except ValueError as e:
                self._input_error = str(e)
                self._emit("input_refused", t, data={"kind": kind, "value": _jsonable_value(value),
                                                     "source": source, "reason": str(e)})
                fut.set_result(("refused", str(e)))
                self._snapshot = self._build_snapshot(t)
                return fut
            self._input_future = fut
            self._commands.append(("input", t, Input(kind=kind, value=value, source=source, t=t), source))
            return fut

    def set_interlock(self, name: str, reason: str | None) -> None:
        """Set (``reason``) or clear (``None``) the interlock ``name``. While any is set nothing moves:
        hold-to-run halts, an executing acknowledge/automatic step is halted and the session
        interrupted (next tick), acknowledgements and inputs are refused with the reason."""
        if not name:
            raise ValueError("an interlock needs a name")
        with self._lock:
            t = self.now()
            was = self._interlocks.get(name)
            if reason is None:
                self._interlocks.pop(name, None)
            else:
                self._interlocks[name] = str(reason)
            if was != reason:
                self._emit("interlock", t, data={"name": name, "reason": reason, "set": reason is not None})
            self._snapshot = self._build_snapshot(t)

    # ------------------------------------------------------------------- tick
    def tick(self) -> None:
        """One control period: apply commands, safety checks, advance the program, step the rig."""
        if self._closed:
            raise RuntimeError("supervisor is closed")
        with self._lock:
            t = self.now()
            self._fresh.clear()
            self._apply_commands(t)
            self._check_heartbeat(t)
            self._check_faults(t)
            self._check_interlocks(t)
            self._check_plan(t)
            self._check_edit(t)
            self._drive(t)
        self.rig.step()
        with self._lock:
            t = self.now()
            if t - self._t_last_state >= self.config.state_period - 1e-12:
                self._world_state = self.rig.snapshot()
                self._t_last_state = t
            self._tool = self._tool_view()
            self._trace(t)
            self._live_render(t)
            self._snapshot = self._build_snapshot(t)
            events, self._pending = self._pending, []
            listeners = list(self._listeners)
        self._dispatch(events, listeners)

    def close(self) -> None:
        """End the session (interrupting what runs, without further measurements), release the rig
        and the renderer. Idempotent."""
        if self._closed:
            return
        with self._lock:
            t = self.now()
            self._closing = True
            if not self._ended:
                self._interrupt_session(t, "aborted", "session closed", step_reason="session closed")
            if self._program is not None:      # still waiting (e.g. measuring after an interruption)
                self._close_program(t, None)
            if not self._finished:
                self._end(t)
            self._snapshot = self._build_snapshot(t)
            events, self._pending = self._pending, []
            listeners = list(self._listeners)
            self._closed = True
        self._dispatch(events, listeners)
        if self._live is not None:
            self._live.cancel()
        with contextlib.suppress(Exception):  # closing is best effort; the worker may be gone
            self._executor.submit(self._close_renderer).result(timeout=10)
        self.rig.close()

    # ---------------------------------------------------------- perception worker
    def _render(self, state):
        return self._ensure_renderer().render(state)

    def _ensure_renderer(self):
        if self._renderer is None:
            make = getattr(self.rig, "make_renderer", None)
            if make is not None:
                self._renderer = make(process=self._render_in_process)
            elif self._render_in_process:
                from core.tasks.render_process import RenderProcess

                self._renderer = RenderProcess(self.rig.spec, visuals=self._visuals)
            else:
                from core.sim.render import StereoRenderer

                self._renderer = StereoRenderer(self.rig.spec, visuals=self._visuals)
        return self._renderer

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _live_job(self, state, left_only: bool = False):
        """The live view: while a step moves, only the left image (what the pages show), at a
        fraction of a stereo render's cost; the stereo pair otherwise (a click in the 3D view
        meets the measured depth)."""
        renderer = self._ensure_renderer()
        left = getattr(renderer, "render_left", None) if left_only else None
        return left(state) if left is not None else renderer.render(state)

    # ---------------------------------------------------------- the program (control thread)
    def _resume(self, t: float, value: Any = None, exc: BaseException | None = None) -> None:
        """Send ``value`` (or throw ``exc``) into the program; carry out what it yields until it waits or ends."""
        gen = self._program
        if gen is None:
            return
        for _ in range(MAX_EFFECTS_PER_RESUME):
            try:
                effect = gen.throw(exc) if exc is not None else gen.send(value)
            except StopIteration as stop:
                self._program_returned(t, stop.value)
                return
            except Interrupted as it:
                if it is self._interrupt:          # the program let the interruption through
                    self._program_returned(t, None)
                else:
                    self._program_failed(t, it)
                return
            except Exception as err:  # noqa: BLE001 - a failing program is a failed session, not a crash
                self._program_failed(t, err)
                return
            value, exc = None, None
            try:
                if self._carry_out(effect, t):
                    return
            except _BadEffect as bad:
                exc = bad.cause
            except _CloseProgram as why:
                self._close_program(t, str(why))
                return
            except Exception as err:  # noqa: BLE001 - e.g. the worker refused the job: thrown into the program
                exc = err
        self._program_failed(t, RuntimeError(f"the program yielded {MAX_EFFECTS_PER_RESUME} effects without waiting"))

    def _carry_out(self, effect: Any, t: float) -> bool:
        """Carry out one effect; True when the program now waits (perception, input, step)."""
        if self._interrupt is not None and isinstance(effect, (Run, AskInput, Propose)):
            raise _CloseProgram(f"the program yielded {type(effect).__name__} after the session was interrupted")
        if isinstance(effect, Perceive):
            if self._closing:
                raise _CloseProgram("")                # closing: end without further measurements
            ctx = PerceiveContext(self.rig.snapshot(), getattr(self.rig, "camera", None), self._render)
            self._phase, self._message = effect.phase, effect.label
            self._wait = _Wait("perceive", effect, future=self._executor.submit(effect.job, ctx), ctx=ctx)
            return True
        if isinstance(effect, AskInput):
            if self._input_future is not None:     # asked again without answering the last input
                self._answer_input(("refused", self._input_error or "the gesture asks again"))
            self._phase, self._message = "awaiting_input", effect.prompt
            self._wait = _Wait("input", effect)
            return True
        if isinstance(effect, Refuse):
            self._input_error = str(effect.reason)
            self._emit("input_refused", t, data={"reason": self._input_error})
            self._answer_input(("refused", self._input_error))
            return False
        if isinstance(effect, Propose):
            self._propose(effect, t)
            return False
        if isinstance(effect, Run):
            self._run(effect, t)
            return True
        if isinstance(effect, Record):
            if effect.kind in _RESERVED or not effect.kind:
                raise _BadEffect(ValueError(f"Record kind {effect.kind!r} is the supervisor's own; use another"))
            step = self._wait.step if self._wait is not None else None
            self._emit(effect.kind, t, step.id if step is not None else None, dict(effect.data), dict(effect.images))
            return False
        if isinstance(effect, Metrics):
            self._metrics.update(dict(effect.values))
            for f in effect.figures:
                self._measurements[f.label] = f.to_json()
            self._emit("metrics", t, None, dict(self._metrics), dict(effect.images))
            return False
        raise _BadEffect(TypeError(f"not an effect: {effect!r}"))

    def _propose(self, effect: Propose, t: float) -> None:
        if any(s.state is StepState.EXECUTING for s in self._steps):
            raise _BadEffect(RuntimeError("a new plan cannot be proposed while a step executes"))
        plan = effect.plan
        try:
            plan_dict, view = plan.to_dict(), plan.view()
        except Exception as err:  # noqa: BLE001 - the plan's own error, thrown back into the program
            raise _BadEffect(err) from err
        if not isinstance(view, PlanView):
            raise _BadEffect(TypeError(f"plan.view() must return a PlanView, got {type(view).__name__}"))
        for s in self._steps:
            if not s.state.terminal:
                self._transition(s, StepState.ABORTED, t, "superseded by a new plan")
        self._plan, self._plan_dict, self._view, self._view_json = plan, plan_dict, view, view.to_json()
        self._steps = list(effect.steps)
        self._executors, self._to_start, self._last_run = {}, set(), None
        self._recheck, self._recheck_steps = effect.recheck, frozenset(effect.recheck_steps or ())
        self._cancel_recheck()
        self._edit = effect.edit
        reply, self._edit_reply = self._edit_reply, None
        if reply is not None and not reply.done():   # the surgeon's edit, proposed in place of the plan
            reply.set_result(("plan", plan_dict))
        self._emit("plan", t, None, {"plan": plan_dict, "digest": plan.digest, "view": self._view_json,
                                     **dict(effect.data)})
        self._input_error = None
        self._answer_input(("plan", plan_dict))
        self._message = "plan ready"

    def _run(self, effect: Run, t: float) -> None:
        step = next((s for s in self._steps if s.id == effect.step_id), None)
        if step is None:
            known = ", ".join(s.id for s in self._steps) or "none proposed"
            raise _BadEffect(ValueError(f"Run: step {effect.step_id!r} is not a proposed step (steps: {known})"))
        if step.state is not StepState.PLANNED:
            raise _BadEffect(ValueError(f"Run: step {step.id!r} is {step.state.value}, not planned"))
        if step.kind is StepKind.AUTOMATIC and (self._last_run is None or self._last_run.state is not StepState.DONE):
            raise _BadEffect(RuntimeError(f"Run: automatic step {step.id!r} must follow a step of the same plan that "
                                          "is done (its acknowledgement covers it)"))
        for s in self._steps[: self._steps.index(step)]:
            if s.state is StepState.PLANNED:
                self._transition(s, StepState.ABORTED, t, f"skipped: step {step.id!r} ran instead")
        self._executors[step.id] = effect.executor
        self._last_run = step
        self._wait = _Wait("run", effect, step=step)
        if step.kind is StepKind.AUTOMATIC:
            self._transition(step, StepState.EXECUTING, t)
            self._to_start.add(step.id)
            self._fresh.add(step.id)
            self._phase, self._message = "executing", f"running step '{step.name}'"
            return
        self._transition(step, StepState.AWAITING_ACK, t)
        self._phase = "awaiting_ack"
        if step.kind is StepKind.ACKNOWLEDGE:
            self._message = f"acknowledge step '{step.name}'"
        else:
            self._message = f"hold the pedal to run step '{step.name}'"
            self._pedal_armed = False  # a press made before this step does not count

    def _drive(self, t: float) -> None:
        """Pick up what the program waits for, when it is there; tick the executing step once."""
        ticked = False
        while self._program is not None and self._wait is not None:
            w = self._wait
            if w.kind == "perceive":
                if not w.future.done():
                    return
                self._wait = None
                if w.ctx.frames:
                    self._latest_frame = w.ctx.frames[-1]
                try:
                    result = w.future.result()
                except Exception as err:  # noqa: BLE001 - thrown into the program
                    self._thrown = (err, _ERROR_SOURCE_PERCEPTION)
                    self._resume(t, exc=err)
                else:
                    self._resume(t, result)
            elif w.kind == "input":
                inp, self._input_received = self._input_received, None
                if inp is None:
                    return
                self._wait = None
                self._resume(t, inp)
            else:
                step = w.step
                if ticked or step.state is not StepState.EXECUTING or step.id in self._fresh or step.id in self._gate:
                    return
                ticked = True
                result = self._tick_step(step, t)
                if result is None:
                    return
                self._wait = None
                self._resume(t, result)

    def _tick_step(self, step: Step, t: float) -> StepResult | None:
        ex = self._executors[step.id]
        ctx = self._context(t)
        try:
            if step.id in self._to_start:
                self._to_start.discard(step.id)
                ex.start(ctx)
            status, reason = ex.tick(ctx)
        except Exception as err:  # noqa: BLE001 - a failing executor fails its step; the robots hold
            self._emit("error", t, step.id, {"where": f"executor of step {step.id!r}", "error": repr(err),
                                             "traceback": traceback.format_exc()})
            status, reason = "failed", f"executor error: {err!r}"
        self._moving = bool(getattr(ex, "moving", False))
        if self._moving:
            self._halt = None                 # moving again: the last halt is history (its event stays)
            self._t_moved = t                 # its motion ends one control period later
        if status == "running":
            return None
        self._moving = False
        if status == "done":
            self._transition(step, StepState.DONE, t, reason)
            return StepResult("done", reason)
        if status != "failed":
            reason = f"executor returned status {status!r} (expected running, done or failed)"
        self._hold_robots()
        self._transition(step, StepState.FAILED, t, reason)
        self._abort_remaining(t, f"step {step.id!r} failed")
        return StepResult("failed", reason)

    def _program_returned(self, t: float, value: Any) -> None:
        self._program, self._wait = None, None
        if isinstance(value, Outcome):
            self._metrics.update(dict(value.metrics))
        if self._interrupt is not None:
            outcome, message = self._interrupt.outcome, self._interrupt.reason
        elif isinstance(value, Outcome):
            outcome, message = value.outcome, value.message
        else:
            self._emit("error", t, None, {"where": "program",
                                         "error": f"the program returned {value!r}, not an Outcome"})
            outcome, message = "failed", "the gesture ended without an outcome"
        self._conclude(t, outcome, message)

    def _program_failed(self, t: float, err: BaseException) -> None:
        self._program, self._wait = None, None
        where = "program"
        if self._thrown is not None and self._thrown[0] is err:
            where = self._thrown[1]
        self._emit("error", t, None, {"where": where, "error": repr(err),
                                     "traceback": "".join(traceback.format_exception(err))})
        if self._interrupt is not None:
            self._conclude(t, self._interrupt.outcome, self._interrupt.reason)
        else:
            self._hold_robots()
            self._conclude(t, "failed", f"{'perception' if where == _ERROR_SOURCE_PERCEPTION else 'the gesture'} "
                                        f"failed: {err}")

    def _close_program(self, t: float, why: str | None) -> None:
        gen, self._program, self._wait = self._program, None, None
        if why:
            self._emit("error", t, None, {"where": "program", "error": why})
        with contextlib.suppress(Exception):
            gen.close()
        outcome = self._interrupt.outcome if self._interrupt is not None else "aborted"
        message = self._interrupt.reason if self._interrupt is not None else (why or "session closed")
        self._conclude(t, outcome, message)

    def _conclude(self, t: float, outcome: str, message: str) -> None:
        self._abort_remaining(t, f"session ended ({outcome})")
        self._refuse_edit(f"the session ended ({outcome})")
        self._answer_input(exc=InputRefused(f"the session ended ({outcome}) before answering"))
        self._outcome, self._message = outcome, message
        self._end(t)

    def _end(self, t: float) -> None:
        self._phase = "finished"
        self._finished = True
        self._moving = False
        self._emit("session_ended", t, None, {"outcome": self._outcome, "message": self._message,
                                             "metrics": dict(self._metrics)})

    def _answer_input(self, result: Any = None, exc: BaseException | None = None) -> None:
        fut, self._input_future = self._input_future, None
        if fut is None or fut.done():
            return
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(result)

    def _check_input(self, ask: AskInput, value: Any) -> Any:
        if ask.kind == "click":
            u, v = click_value(value)
            cam = getattr(self.rig, "camera", None)
            if cam is not None and not (0 <= u < cam.width and 0 <= v < cam.height):
                raise ValueError(f"click ({u:.1f}, {v:.1f}) px is off the left image ({cam.width}×{cam.height} px)")
            return (u, v)
        if value not in ask.options:
            raise ValueError(f"{value!r} is not one of the options ({', '.join(ask.options)})")
        return value

    # ---------------------------------------------------------- interruption (control thread)
    def _interrupt_session(self, t: float, outcome: str, reason: str, *, step_reason: str,
                           fail_current: bool = False) -> None:
        """Halt every robot; when the session is still running, end its steps and throw
        :class:`Interrupted` into the program (it may measure, then it returns)."""
        self._halt_all(t)
        if self._ended or self._program is None:
            return
        self._interrupt = Interrupted(outcome, reason)
        self._outcome, self._message = outcome, reason
        for s in self._steps:
            if s.state is StepState.EXECUTING and fail_current:
                self._transition(s, StepState.FAILED, t, step_reason)
        self._abort_remaining(t, step_reason)
        self._cancel_recheck()
        self._refuse_edit(f"the session was interrupted: {reason}")
        self._answer_input(exc=InputRefused(f"the session was interrupted: {reason}"))
        w, self._wait = self._wait, None
        if w is not None and w.future is not None:
            w.future.cancel()
        self._resume(t, exc=self._interrupt)

    def _halt_all(self, t: float) -> None:
        self._moving = False
        self._pedal_held = False
        self._pedal_armed = False
        step = self._running_step()
        if step is not None and step.state is StepState.EXECUTING:
            try:
                self._executors[step.id].halt(self._context(t))
            except Exception as err:  # noqa: BLE001 - the robots are held below regardless
                self._emit("error", t, step.id, {"where": f"halt of step {step.id!r}", "error": repr(err)})
        self._hold_robots()

    def _hold_robots(self) -> None:
        for name, robot in self._robots.items():
            try:
                robot.hold()
            except Exception as err:  # noqa: BLE001 - a faulted robot may refuse; hold the others
                self._emit("error", self.now(), None, {"where": f"hold of robot {name!r}", "error": repr(err)})

    # --------------------------------------------------------------- internals (control thread)
    def _emit(self, kind: str, t: float, step_id: str | None = None, data: dict | None = None,
              images: dict | None = None) -> None:
        self._pending.append(Event(kind=kind, t=float(t), step_id=step_id, data=data or {}, images=images or {}))

    def _dispatch(self, events: list[Event], listeners) -> None:
        for ev in events:
            for fn in listeners:
                try:
                    fn(ev)
                except Exception:  # noqa: BLE001 - a faulty listener must not stop the robot
                    traceback.print_exc()

    @property
    def _ended(self) -> bool:
        """The outcome is decided (``_finished`` follows once the program has returned)."""
        return self._outcome is not None

    def _interlock_reason(self) -> str | None:
        if not self._interlocks:
            return None
        held = "; ".join(f"interlock {k!r}: {v}" for k, v in self._interlocks.items())
        return f"{held} — nothing moves until it clears"

    def _running_step(self) -> Step | None:
        w = self._wait
        return w.step if w is not None and w.kind == "run" else None

    def _current(self) -> Step | None:
        step = self._running_step()
        if step is not None and not step.state.terminal:
            return step
        return next((s for s in self._steps if not s.state.terminal), None)

    def _transition(self, step: Step, to: StepState, t: float, reason: str = "") -> None:
        before, after = step.advance(to, t, reason)
        self._emit("step_state", t, step.id, {"from": before.value, "to": after.value, "reason": reason,
                                              "name": step.name, "kind": step.kind.value})

    def _abort_remaining(self, t: float, reason: str) -> None:
        for s in self._steps:
            if not s.state.terminal:
                self._transition(s, StepState.ABORTED, t, reason)

    def _accept_ack(self, step: Step, source: str, t: float) -> None:
        latency = t - (step.t_awaiting if step.t_awaiting is not None else t)
        step.ack = Acknowledgement(step_id=step.id, digest=step.digest, source=source, t=t, latency=latency)
        self._emit("ack", t, step.id, {"digest": step.digest, "source": source, "latency_s": latency})
        self._transition(step, StepState.EXECUTING, t)
        self._to_start.add(step.id)          # the control thread starts it (it owns the robots)
        self._phase = "executing"
        self._message = f"running step '{step.name}'"
        if self._recheck is not None and step.id in self._recheck_steps:
            self._gate.add(step.id)          # it moves once a recheck begun after this ack finds the scene unchanged
            self._message = f"re-checking the scene before step '{step.name}' moves"

    def _apply_commands(self, t: float) -> None:
        while self._commands:
            kind, t_cmd, value, source = self._commands.popleft()
            current = self._current()
            if kind == "pedal":
                self._emit("pedal", t, current.id if current else None,
                           {"pressed": value, "source": source, "t_command": t_cmd})
                if value:
                    self._pedal_held = True
                    step = self._running_step()
                    awaiting = (step is not None and step.kind is StepKind.HOLD_TO_RUN
                                and step.state is StepState.AWAITING_ACK and not self._ended)
                    refusal = self._interlock_reason()
                    if refusal is not None:          # no press counts while an interlock is set
                        self._pedal_armed = False
                        if awaiting:
                            self._emit("ack_refused", t, step.id, {"reason": refusal, "digest": step.digest,
                                                                   "source": source})
                        continue
                    self._pedal_armed = True
                    if awaiting:
                        self._accept_ack(step, source, t)
                else:
                    self._release("pedal released", t, source, event=False, cause="released")
            elif kind == "connection_lost":
                self._emit("connection_lost", t, None, {"source": source})
                self._release("connection lost", t, source, cause="connection_lost")
            elif kind == "estop":
                self._estopped = True
                self._set_halt("estop", f"emergency stop by {source}", source, t)
                self._emit("estop", t, current.id if current else None, {"source": source})
                self._interrupt_session(t, "emergency_stop", f"emergency stop by {source}",
                                        step_reason=f"emergency stop ({source})")
            elif kind == "abort":
                self._emit("abort", t, current.id if current else None, {"source": source})
                if not self._ended:
                    self._set_halt("aborted", f"aborted by {source}", source, t)
                    self._interrupt_session(t, "aborted", f"aborted by {source}", step_reason=f"aborted by {source}")
            elif kind == "rig":
                fn, fut = value
                try:
                    fut.set_result(fn(self.rig))
                    self._emit("sim", t, None, {"source": source, "what": getattr(fn, "__doc__", None) or repr(fn)})
                except Exception as err:  # noqa: BLE001 - the caller sees it; the session goes on
                    fut.set_exception(err)
            elif kind == "edit":
                digest, job, edit, reply = value
                if self._ended or getattr(self._plan, "digest", None) != digest or any(
                        s.state not in (StepState.PLANNED, StepState.AWAITING_ACK) for s in self._steps):
                    reason = "the plan changed before the edit was checked: nothing was changed"
                    self._emit("edit_refused", t, None, {"reason": reason, "digest": digest, "source": source})
                    reply.set_result(("refused", reason))
                    continue
                ctx = PerceiveContext(self.rig.snapshot(), getattr(self.rig, "camera", None), self._render)
                self._editing = (self._executor.submit(job, ctx), reply, digest, edit, source)
            elif kind == "input":
                w = self._wait
                if self._ended or w is None or w.kind != "input" or w.effect.kind != value.kind:
                    late = f"the {value.kind} came too late: no {value.kind} is awaited now"
                    self._answer_input(exc=InputRefused(late))
                    continue
                self._emit("input", t, None, {"kind": value.kind, "value": _jsonable_value(value.value),
                                              "source": value.source})
                self._input_received = value

    def _set_halt(self, cause: str, reason: str, source: str, t: float) -> None:
        self._halt = {"cause": cause, "reason": reason, "source": source, "t": t}

    def _release(self, reason: str, t: float, source: str, event: bool = True, *, cause: str) -> None:
        was_moving = self._moving
        self._pedal_held = False
        self._pedal_armed = False
        step = self._running_step()
        if step is not None and step.kind is StepKind.HOLD_TO_RUN and step.state is StepState.EXECUTING:
            self._executors[step.id].halt(self._context(t))
            self._moving = False
            if event or was_moving:
                self._set_halt(cause, reason, source, t)
                # t_last_motion: the tick whose motion was the last (the tool stopped one period after it)
                self._emit("halt", t, step.id, {"reason": reason, "source": source, "cause": cause,
                                                "t_last_motion": self._t_moved if was_moving else None})

    def _check_heartbeat(self, t: float) -> None:
        timeout = self.config.heartbeat_timeout
        if timeout is None or not self._pedal_held:
            return
        if self._heartbeat_stale(t):
            age = None if self._last_heartbeat is None else t - self._last_heartbeat
            self._emit("heartbeat_lost", t, None, {"age_s": age, "timeout_s": timeout})
            self._release("heartbeat missed", t, "supervisor", cause="heartbeat_lost")

    def _check_faults(self, t: float) -> None:
        new = []
        for name, robot in self._robots.items():
            if getattr(robot, "operating_state", "ENABLED") == "FAULT" and name not in self._faults:
                reason = str(getattr(robot, "fault_reason", None) or "robot fault")
                self._faults[name] = reason
                self._set_halt("fault", f"robot {name} fault: {reason}", name, t)
                self._emit("fault", t, None, {"robot": name, "reason": reason})
                new.append((name, reason))
        if new:
            message = "; ".join(f"robot {n} fault: {r}" for n, r in new)
            self._interrupt_session(t, "failed", message, step_reason=message, fail_current=True)

    def _view_fault(self, t: float, reason: str) -> None:
        """The live render failed (the render process died, say): supervision without a view is not
        supervision, so it is handled as a robot fault — halt, fail the step, end the session."""
        if VIEW_FAULT in self._faults or self._finished:
            return
        self._faults[VIEW_FAULT] = reason
        self._set_halt("fault", reason, VIEW_FAULT, t)
        self._emit("fault", t, None, {"robot": VIEW_FAULT, "reason": reason})
        self._interrupt_session(t, "failed", reason, step_reason=reason, fail_current=True)

    def _check_plan(self, t: float) -> None:
        """Stale plans: while a guarded step awaits its acknowledgement, run the plan's recheck every
        ``recheck_period``; after the acknowledgement hold the step until a recheck submitted since
        then finds the scene unchanged. A reason from the job withdraws the plan."""
        step = self._running_step()
        if self._recheck is None or self._ended or step is None or step.id not in self._recheck_steps:
            return
        gating = step.state is StepState.EXECUTING and step.id in self._gate
        watching = step.state is StepState.AWAITING_ACK
        if not (gating or watching):
            return
        f = self._recheck_future
        if f is not None:
            if not f.done():
                return
            self._recheck_future = None
            try:
                reason = f.result()
            except Exception as err:  # noqa: BLE001 - a scene that cannot be re-checked is not known to hold
                reason = f"the scene could not be re-checked: {err}"
            if reason:
                self._withdraw(t, str(reason))
                return
            if gating and self._recheck_gate:
                self._gate.discard(step.id)
                self._message = f"running step '{step.name}'"
                return
        period = self.config.recheck_period
        if gating or (period is not None and t - self._t_last_recheck >= period):
            ctx = PerceiveContext(self.rig.snapshot(), getattr(self.rig, "camera", None), self._render)
            self._t_last_recheck, self._recheck_gate = t, gating
            self._recheck_future = self._executor.submit(self._recheck, ctx)

    def _check_edit(self, t: float) -> None:
        """The surgeon's edit, once its re-planning job is done: refused (the reason answered, nothing
        changes) or accepted — the plan shown is withdrawn with the edited plan as its replacement."""
        if self._editing is None or not self._editing[0].done():
            return
        job, reply, digest, edit, source = self._editing
        self._editing = None
        try:
            plan = job.result()
        except Exception as err:  # noqa: BLE001 - the gesture's rules refuse the edit: the reason goes back
            reason = str(err) or type(err).__name__
            self._emit("edit_refused", t, None, {"reason": reason, "digest": digest, "edit": edit, "source": source})
            reply.set_result(("refused", reason))
            return
        if self._ended or getattr(self._plan, "digest", None) != digest or self._running_step() is None:
            reply.set_result(("refused", "the plan changed before the edit was checked: nothing was changed"))
            return
        new = str(getattr(plan, "digest", ""))
        self._emit("plan_edited", t, None, {"from_digest": digest, "to_digest": new, "edit": edit, "source": source})
        self._edit_reply = reply
        self._withdraw(t, f"edited by {source}", replacement=plan)
        if self._edit_reply is reply:               # the program did not propose the edited plan
            self._edit_reply = None
            if not reply.done():
                reply.set_result(("refused", "the gesture did not take the edited plan"))

    def _withdraw(self, t: float, reason: str, replacement: Any = None) -> None:
        """Withdraw the current plan (stale, or edited: ``replacement``): its steps aborted, its digest
        refused from now on, :class:`PlanWithdrawn` thrown into the program (which proposes the
        replacement, or perceives and proposes again)."""
        digest = str(getattr(self._plan, "digest", ""))
        self._withdrawn[digest] = reason
        if replacement is None:
            self._last_withdrawn = {"digest": digest, "reason": reason, "t": t}
            self._emit("plan_withdrawn", t, None, {"digest": digest, "reason": reason})
        self._abort_remaining(t, f"plan withdrawn: {reason}")
        self._recheck, self._recheck_steps, self._gate, self._edit = None, frozenset(), set(), None
        self._cancel_recheck()
        self._plan, self._plan_dict, self._view, self._view_json = None, None, None, None
        self._phase, self._message = "perceiving", f"plan withdrawn: {reason} — planning again"
        self._wait = None
        self._resume(t, exc=PlanWithdrawn(reason, digest, replacement))

    def _refuse_edit(self, reason: str) -> None:
        editing, self._editing = self._editing, None
        for reply in (editing[1] if editing else None, self._edit_reply):
            if reply is not None and not reply.done():
                reply.set_result(("refused", reason))
        self._edit_reply = None

    def _cancel_recheck(self) -> None:
        f, self._recheck_future = self._recheck_future, None
        if f is not None:
            f.cancel()
        self._gate = set()

    def _check_interlocks(self, t: float) -> None:
        reason = self._interlock_reason()
        if reason is None:
            return
        step = self._running_step()
        if step is None or step.state is not StepState.EXECUTING:
            self._pedal_armed = False
            return
        if step.kind is StepKind.HOLD_TO_RUN:
            if self._pedal_armed or self._moving:
                self._release(reason, t, "interlock", cause="interlock")
        else:
            self._set_halt("interlock", reason, "interlock", t)
            self._interrupt_session(t, "aborted", reason, step_reason=reason)

    def _context(self, t: float) -> ExecContext:
        T_base_cams = {}
        for name, robot in self._robots.items():
            T = getattr(robot, "T_cam_base_estimate", None)
            if T is not None:
                T_base_cams[name] = inv_T(np.asarray(T, dtype=float))
        return ExecContext(t=t, dt=self.control_period, may_move=self._may_move(t), robots=self._robots,
                           main=self._main, T_base_cams=T_base_cams, rig=self.rig, submit=self._submit_exec_job)

    def _submit_exec_job(self, job: Callable[[PerceiveContext], Any]) -> concurrent.futures.Future:
        """An executing step's perception job (``ExecContext.submit``): ``job(ctx)`` on the perception
        worker with the rig's state now; the frame it renders becomes the live image."""
        ctx = PerceiveContext(self.rig.snapshot(), getattr(self.rig, "camera", None), self._render)

        def run() -> Any:
            out = job(ctx)
            if ctx.frames:
                self._latest_frame = ctx.frames[-1]
            return out
        return self._executor.submit(run)

    def _may_move(self, t: float) -> bool:
        if (self._ended or self._estopped or self._interlocks or self._faults
                or not (self._pedal_held and self._pedal_armed)):
            return False
        return self.config.heartbeat_timeout is None or not self._heartbeat_stale(t)

    def _heartbeat_stale(self, t: float) -> bool:
        """Whether the last heartbeat would be older than ``heartbeat_timeout`` before the next tick:
        the tick at ``t`` moves the tool until ``t + control_period``, so it must not start on a
        heartbeat that expires meanwhile — the tool has stopped no later than one control period
        after the timeout (the tick that halts, ending at most at ``last + timeout + period``).
        ``heartbeat_margin`` earlier still, for what the server cannot see: the last heartbeat's
        delivery and a tick that runs late."""
        if self._last_heartbeat is None:
            return True
        limit = self.config.heartbeat_timeout - self.control_period - self.config.heartbeat_margin
        return t - self._last_heartbeat > max(limit, 0.0)

    def _trace(self, t: float) -> None:
        step = self._running_step()
        if step is None or step.state is not StepState.EXECUTING:
            return
        if t - self._t_last_trace < self.config.trace_period - 1e-12:
            return
        self._t_last_trace = t
        self._emit("trace", t, step.id, {"T_world_tool": self._tool["T_world_tool"],
                                         "T_cam_tool_estimate": self._tool["T_cam_tool_estimate"],
                                         "jaw": self._tool["jaw"], "moving": self._moving,
                                         "pedal_held": self._pedal_held, "setpoints_jp": self._setpoints()})

    def _setpoints(self) -> dict:
        """Every robot's commanded joints (``setpoint_jp``, CRTK), or None where it has none: what the
        ``trace`` shows of arms other than the main one (a two-arm gesture halts both)."""
        out = {}
        for name, robot in self._robots.items():
            sp = getattr(robot, "setpoint_jp", None)
            try:
                out[name] = None if sp is None else np.round(np.asarray(sp(), dtype=float).reshape(-1), 9).tolist()
            except Exception:  # noqa: BLE001 - a robot that cannot say (faulted) is shown as unknown
                out[name] = None
        return out

    def _live_render(self, t: float) -> None:
        period = self.config.live_frame_period
        if period is None or self._finished:
            return
        if self._live is not None:
            if not self._live.done():
                return
            live, self._live = self._live, None
            err = live.exception()
            if err is not None:               # the surgeon no longer sees the scene: a fault, as a robot's
                self._view_fault(t, f"the endoscope view failed ({type(err).__name__}: {err})")
                return
            self._latest_frame = live.result()
        perceiving = self._wait is not None and self._wait.kind == "perceive"
        if t - self._t_last_live >= period and not perceiving:
            self._t_last_live = t
            self._live = self._executor.submit(self._live_job, self.rig.snapshot(), self._moving)

    def _build_snapshot(self, t: float) -> SupervisorSnapshot:
        current = self._current()
        w = self._wait
        inp = None
        if w is not None and w.kind == "input":
            inp = {"kind": w.effect.kind, "prompt": w.effect.prompt,
                   "options": list(w.effect.options) if w.effect.options else None,
                   "error": self._input_error, "pending": self._input_future is not None}
        return SupervisorSnapshot(
            t=t, task=self.task_name, scene=self.scene_name, seed=self.seed, phase=self._phase,
            steps=tuple(s.view() for s in self._steps), current_step=current.id if current else None,
            plan=self._plan_dict, view=self._view_json, input=inp, message=self._message, tool=dict(self._tool),
            metrics=dict(self._metrics), measurements=tuple(self._measurements.values()),
            interlocks=dict(self._interlocks), faults=dict(self._faults),
            withdrawn=dict(self._last_withdrawn) if self._last_withdrawn else None, pedal_held=self._pedal_held,
            moving=self._moving, estopped=self._estopped, finished=self._finished, outcome=self._outcome,
            halt=None if self._halt is None else dict(self._halt))

    def _tool_view(self) -> dict:
        robot = self._robots[self._main]
        T_base_tool = np.asarray(robot.measured_cp(), dtype=float)
        T_cam_base = getattr(robot, "T_cam_base_estimate", None)
        T_cam_tool = None if T_cam_base is None else (np.asarray(T_cam_base) @ T_base_tool).round(6).tolist()
        T_world_base = getattr(robot, "T_world_base", None)
        T_world_tool = None if T_world_base is None else (np.asarray(T_world_base) @ T_base_tool).round(6).tolist()
        jaw = getattr(robot, "jaw", None)
        return {"robot": self._main, "T_cam_tool_estimate": T_cam_tool, "T_world_tool": T_world_tool,
                "jaw": None if jaw is None else float(np.asarray(jaw.measured_jp()).reshape(-1)[0])}


def _jsonable_edit(value: Any) -> Any:
    """An edit as it is stored in the session's events (a dict of numbers, lists and strings)."""
    if isinstance(value, dict):
        return {str(k): _jsonable_value(v) for k, v in list(value.items())[:16]}
    return _jsonable_value(value)


def _jsonable_value(value: Any) -> Any:
    if isinstance(value, (tuple, list, np.ndarray)):
        return [float(x) if isinstance(x, (int, float, np.number)) else str(x) for x in np.asarray(value).reshape(-1)]
    return value if isinstance(value, (str, int, float, bool)) or value is None else repr(value)


def run_inline(sup: Supervisor, until: Callable[[SupervisorSnapshot], bool], max_time: float) -> SupervisorSnapshot:
    """Tick ``sup`` until ``until(snapshot)`` or ``max_time`` simulated seconds pass (tests, benchmarks)."""
    n = int(np.ceil(max_time / sup.control_period))
    for _ in range(n):
        snap = sup.snapshot()
        if until(snap):
            return snap
        sup.tick()
    return sup.snapshot()
