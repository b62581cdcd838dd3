"""A small test double of ``core.tasks.supervisor.Supervisor`` for the console's API tests.

It keeps the Supervisor's interface and its safety rules (the real step state machine from
``core.tasks.steps``: ack only for the awaiting step with its digest, hold-to-run only while the
pedal is held after a fresh press, release / lost connection / stale heartbeat halt, emergency stop
in every state) but replaces the world, rendering and perception by a 2D tool position and a
synthetic image, so the HTTP and websocket paths are exercised quickly. It is a fake for tests,
not shipped.
"""

from __future__ import annotations

import hashlib
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from core.geometry.camera import StereoCameraModel, StereoFrame
from core.tasks.steps import AckRefused, Acknowledgement, Step, StepKind, StepState, ack_refusal
from core.tasks.supervisor import Event

SCENES = ["flap-bottom", "flap-left", "flap-right"]
CAMERA = StereoCameraModel(width=160, height=120, fx=216.0, fy=216.0, cx=80.0, cy=60.0, baseline=0.005)


@dataclass(frozen=True, kw_only=True)
class Snapshot:
    t: float
    phase: str
    steps: tuple
    current_step: str | None
    plan: dict | None
    message: str
    tool: dict
    metrics: dict
    pedal_held: bool
    moving: bool
    finished: bool
    outcome: str | None


@dataclass(frozen=True, kw_only=True)
class WorldState:
    time: float
    tool_xy: tuple


class FakeSupervisor:
    control_period = 0.005
    speed = 0.004  # m/s along the retraction (2.5 s to the end)
    heartbeat_timeout = 0.5

    def __init__(self, *, task, scene, seed, executor=None, clock=None, model_path=None):
        if scene not in SCENES:
            raise ValueError(f"unknown scene {scene!r}")
        self.t = 0.0
        self._clock = clock or (lambda: self.t)
        self._lock = threading.RLock()
        self._cmds: deque = deque()
        self._listeners: list = []
        self._pending: list[Event] = []
        self.x = 0.0  # tool travel along the retraction (m)
        self.x_final = 0.01
        self._held = self._armed = False
        self.interlocks: dict[str, str] = {}   # name → reason: nothing moves while any is set
        self._hb = None
        self._finished, self._outcome = False, None
        self._steps: list[Step] = []
        self._plan = None
        rng = np.random.default_rng(seed)
        img = rng.integers(0, 255, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8)
        self._frame = StereoFrame(left=img, right=img, camera=CAMERA)
        mask = np.zeros((CAMERA.height, CAMERA.width), bool)
        mask[:, :70] = True
        self._emit("session_started", data={"scene": scene, "seed": seed})
        fut = (executor.submit(self._perceive, mask) if executor is not None else None)
        self._perception = fut
        if fut is None:
            self._plan_ready(self._perceive(mask))

    def _perceive(self, mask):
        digest = hashlib.sha256(mask.tobytes()).hexdigest()[:16]
        plan = {"CT_px": [35.0, 60.0], "CB_px": [115.0, 60.0], "GP_px": [70.0, 60.0], "digest": digest,
                "approach_px": [80.0, 60.0], "final_px": [8.0, 60.0], "bounds_px": [8.0, 6.0, 152.0, 114.0],
                "display": {"depth_CT_mm": 92.0, "depth_CB_mm": 100.0}}
        return plan, mask

    def _plan_ready(self, result):
        plan, mask = result
        self._plan = plan
        self._emit("detection", data={"flap_pixels": int(mask.sum())}, images={"flap_mask": mask})
        self._emit("plan", data={"plan": plan, "digest": plan["digest"]}, images={"left": self._frame.left})
        self._steps = [Step(id="approach", name="approach", kind=StepKind.ACKNOWLEDGE, digest=plan["digest"]),
                       Step(id="retract", name="retract", kind=StepKind.HOLD_TO_RUN, digest=plan["digest"])]
        self._advance()

    # -- interface
    def now(self):
        return float(self._clock())

    def add_listener(self, fn):
        self._listeners.append(fn)

    def set_interlock(self, name, reason):
        """The contract's interlock: while any is set, acknowledgements are refused and nothing moves."""
        with self._lock:
            if reason is None:
                self.interlocks.pop(name, None)
            else:
                self.interlocks[name] = reason
                self._held = False

    def acknowledge(self, step_id, digest, source):
        with self._lock:
            reason = "session is finished" if self._finished else ack_refusal(self._steps, step_id, digest)
            if reason is None and self.interlocks:
                reason = "interlocked: " + "; ".join(self.interlocks.values())
            if reason:
                self._emit("ack_refused", step_id=step_id, data={"reason": reason, "source": source})
                raise AckRefused(reason)
            self._accept(next(s for s in self._steps if s.id == step_id), source)

    def pedal(self, pressed, source):
        self._cmds.append(("pedal", bool(pressed), source))

    def heartbeat(self, source):
        self._hb = self.now()

    def connection_lost(self, source):
        self._cmds.append(("lost", None, source))

    def emergency_stop(self, source):
        self._cmds.append(("estop", None, source))

    def abort(self, source):
        self._cmds.append(("abort", None, source))

    def tick(self):
        with self._lock:
            if self._perception is not None and self._perception.done():
                self._plan_ready(self._perception.result())
                self._perception = None
            while self._cmds:
                kind, value, source = self._cmds.popleft()
                self._emit(kind if kind != "lost" else "connection_lost", data={"pressed": value, "source": source})
                if kind == "pedal" and value:
                    self._held = self._armed = True
                    cur = self._current()
                    if cur is not None and cur.kind is StepKind.HOLD_TO_RUN and cur.state is StepState.AWAITING_ACK:
                        self._accept(cur, source)
                elif kind in ("pedal", "lost"):
                    self._held = self._armed = False
                elif kind in ("estop", "abort"):
                    self._held = False
                    for s in self._steps:
                        if not s.state.terminal:
                            self._transition(s, StepState.ABORTED)
                    self._end("emergency_stop" if kind == "estop" else "aborted")
            if self._held and (self._hb is None or self.now() - self._hb > self.heartbeat_timeout):
                self._held = False
                self._emit("heartbeat_lost")
            cur = self._current()
            if cur is not None and cur.state is StepState.EXECUTING and not self._finished:
                if cur.kind is StepKind.ACKNOWLEDGE:
                    self._transition(cur, StepState.DONE)
                elif self._held and self._armed and not self.interlocks:
                    self.x = min(self.x_final, self.x + self.speed * self.control_period)
                    if self.x >= self.x_final:
                        self._transition(cur, StepState.DONE)
            self._advance()
            self.t += self.control_period
            events, self._pending = self._pending, []
        for e in events:
            for fn in self._listeners:
                fn(e)

    def _current(self):
        return next((s for s in self._steps if not s.state.terminal), None)

    def _advance(self):
        cur = self._current()
        if self._steps and cur is None and not self._finished:
            self._emit("metrics", data={"visible_whole_before": 0.45, "visible_whole_after": 0.8})
            self._end("done")
        elif cur is not None and cur.state is StepState.PLANNED:
            self._transition(cur, StepState.AWAITING_ACK)
            if cur.kind is StepKind.HOLD_TO_RUN:
                self._armed = False

    def _accept(self, step, source):
        t = self.now()
        step.ack = Acknowledgement(step_id=step.id, digest=step.digest, source=source, t=t,
                                   latency=t - step.t_awaiting)
        self._emit("ack", step_id=step.id, data={"source": source, "latency_s": step.ack.latency,
                                                 "digest": step.digest})
        self._transition(step, StepState.EXECUTING)

    def _transition(self, step, to):
        before, after = step.advance(to, self.now())
        self._emit("step_state", step_id=step.id, data={"from": before.value, "to": after.value,
                                                        "name": step.name, "kind": step.kind.value})

    def _end(self, outcome):
        self._finished, self._outcome = True, outcome
        self._emit("session_ended", data={"outcome": outcome})

    def _emit(self, kind, step_id=None, data=None, images=None):
        self._pending.append(Event(kind=kind, t=self.now(), step_id=step_id, data=data or {}, images=images or {}))

    def snapshot(self):
        with self._lock:
            cur = self._current()
            moving = bool(cur and cur.kind is StepKind.HOLD_TO_RUN and cur.state is StepState.EXECUTING
                          and self._held and self._armed)
            return Snapshot(t=self.now(), phase="finished" if self._finished else "running",
                            steps=tuple(s.view() for s in self._steps), current_step=cur.id if cur else None,
                            plan=self._plan, message="", tool={"x": self.x, "T_cam_tool_estimate": [
                                [1.0, 0.0, 0.0, -self.x], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.1], [0.0, 0.0, 0.0, 1.0]]}, metrics={},
                            pedal_held=self._held, moving=moving, finished=self._finished, outcome=self._outcome)

    def world_state(self):
        return WorldState(time=self.t, tool_xy=(self.x, 0.0))

    def latest_frame(self):
        return self._frame

    def close(self):
        """Nothing to release: the fake owns no world or worker."""
