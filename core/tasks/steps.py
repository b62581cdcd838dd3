"""Steps of a supervised gesture and the rules that move them (design notes, "The supervisory loop").

A step goes ``planned → awaiting_ack → executing → done | aborted | failed``; nothing else (an
automatic step goes ``planned → executing`` directly). Three kinds:

- ``acknowledge``: runs to completion once the surgeon acknowledges it with the digest of the plan
  that was shown (pedal, key or button — the console turns each into :meth:`Supervisor.acknowledge`).
- ``hold_to_run``: moves only while the pedal is held. Its acknowledgement is a fresh pedal press
  (a press that started *after* the step began awaiting; a pedal still held from an earlier step
  does not count); release, a lost connection or a stale heartbeat halts it, and a new press
  resumes it.
- ``automatic``: runs as soon as the step before it is done, without an acknowledgement of its own:
  the acknowledgement of the step before it covers it (e.g. the grasp trials after an acknowledged
  approach). The supervisor runs one only when the step run before it in the same plan is done.

Only the step that is awaiting acknowledgement can be acknowledged, and only with the digest of
the plan the surgeon was shown: :func:`ack_refusal` says why anything else is refused.
``Step`` objects are owned by the supervisor's control thread; other threads see them only as the
dicts of :meth:`Step.view`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class StepState(str, Enum):
    PLANNED = "planned"
    AWAITING_ACK = "awaiting_ack"
    EXECUTING = "executing"
    DONE = "done"
    ABORTED = "aborted"
    FAILED = "failed"

    @property
    def terminal(self) -> bool:
        return self in (StepState.DONE, StepState.ABORTED, StepState.FAILED)


class StepKind(str, Enum):
    ACKNOWLEDGE = "acknowledge"
    HOLD_TO_RUN = "hold_to_run"
    AUTOMATIC = "automatic"


#: the only legal transitions (``planned → executing`` only for automatic steps, which never await
#: acknowledgement; see :meth:`Step.advance`)
TRANSITIONS: dict[StepState, frozenset[StepState]] = {
    StepState.PLANNED: frozenset({StepState.AWAITING_ACK, StepState.EXECUTING, StepState.ABORTED}),
    StepState.AWAITING_ACK: frozenset({StepState.EXECUTING, StepState.ABORTED}),
    StepState.EXECUTING: frozenset({StepState.DONE, StepState.ABORTED, StepState.FAILED}),
    StepState.DONE: frozenset(),
    StepState.ABORTED: frozenset(),
    StepState.FAILED: frozenset(),
}


class IllegalTransition(ValueError):
    """A step was asked to move along an edge the state machine does not have."""


class AckRefused(Exception):
    """An acknowledgement that was not applied; ``reason`` says why (the API answers 409 with it)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True, kw_only=True)
class Acknowledgement:
    """Who acknowledged a step, with which plan digest, when, and how long after it began awaiting (s)."""

    step_id: str
    digest: str
    source: str
    t: float
    latency: float


class Step:
    """One step of a gesture: an id, a kind, the digest of its plan, its state and its history."""

    def __init__(self, *, id: str, name: str, kind: StepKind, digest: str, description: str = "") -> None:
        if not id or not name:
            raise ValueError("a step needs a non-empty id and name")
        self.id = id
        self.name = name
        self.kind = StepKind(kind)
        self.digest = digest
        self.description = description
        self.state = StepState.PLANNED
        self.t_awaiting: float | None = None
        self.t_started: float | None = None
        self.t_ended: float | None = None
        self.ack: Acknowledgement | None = None
        self.reason = ""

    def advance(self, to: StepState, t: float, reason: str = "") -> tuple[StepState, StepState]:
        """Move to ``to`` at time ``t`` (s); returns ``(from, to)``. Raises :class:`IllegalTransition`."""
        to = StepState(to)
        automatic = self.kind is StepKind.AUTOMATIC
        if to not in TRANSITIONS[self.state] or (self.state is StepState.PLANNED and (
                (to is StepState.EXECUTING and not automatic) or (to is StepState.AWAITING_ACK and automatic))):
            raise IllegalTransition(f"step {self.id!r} ({self.kind.value}): {self.state.value} → {to.value} "
                                    "is not a legal transition")
        before, self.state = self.state, to
        if to is StepState.AWAITING_ACK:
            self.t_awaiting = t
        elif to is StepState.EXECUTING:
            self.t_started = t
        elif to.terminal:
            self.t_ended = t
            self.reason = reason
        return before, to

    def view(self) -> dict:
        """JSON-able view for snapshots and events."""
        ack = None
        if self.ack is not None:
            ack = {"source": self.ack.source, "t": self.ack.t, "latency_s": self.ack.latency,
                   "digest": self.ack.digest}
        return {"id": self.id, "name": self.name, "kind": self.kind.value, "state": self.state.value,
                "digest": self.digest, "description": self.description, "ack": ack, "reason": self.reason}


def ack_refusal(steps: list[Step], step_id: str, digest: str) -> str | None:
    """Why an acknowledgement of ``step_id`` with ``digest`` must be refused, or ``None`` if it is valid.

    Valid only for the step that is awaiting acknowledgement, and only with that step's plan digest.
    """
    by_id = {s.id: s for s in steps}
    waiting = [s for s in steps if s.state is StepState.AWAITING_ACK]
    if step_id not in by_id:
        known = ", ".join(by_id) or "none yet"
        return f"unknown step {step_id!r} (steps: {known})"
    step = by_id[step_id]
    if step.state is not StepState.AWAITING_ACK:
        now = f"; step {waiting[0].id!r} is awaiting acknowledgement" if waiting else ""
        return f"step {step_id!r} is {step.state.value}, not awaiting acknowledgement{now}"
    if digest != step.digest:
        return (f"plan digest {digest!r} is not the plan shown for step {step_id!r} "
                f"(current digest {step.digest!r}): acknowledge the current plan")
    return None
