"""A scripted surgeon for tests and benchmarks: acknowledges what is shown, holds the pedal, clicks.

It reads only what a surgeon at the console sees (:meth:`Supervisor.snapshot`) and acts through
the same commands the console sends (acknowledge with the digest shown, pedal, heartbeat, input).
``reaction`` is the time (s) it waits before acknowledging a step; ``releases`` is a list of
``(t_release, t_press_again)`` intervals (s, session clock) during which it lets go of the pedal;
``click(snapshot)`` gives the pixel ``(u, v)`` it clicks when a click is asked for (None: it does
not click). Automatic steps need nothing from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass(kw_only=True)
class ScriptedSurgeon:
    source: str = "scripted"
    reaction: float = 0.25
    releases: list[tuple[float, float]] = field(default_factory=list)
    heartbeat_period: float = 0.05
    pedal_down: bool = False
    acks: list[tuple[str, str]] = field(default_factory=list)
    click: Callable[[Any], tuple[float, float] | None] | None = None
    answers: list = field(default_factory=list)
    _t_seen: dict = field(default_factory=dict)
    _t_heartbeat: float = -1e9

    def _released(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.releases)

    def act(self, sup) -> None:
        """Look at the console and do what the script says (call before each ``tick``)."""
        snap = sup.snapshot()
        t = snap.t
        if t - self._t_heartbeat >= self.heartbeat_period - 1e-12:
            sup.heartbeat(self.source)
            self._t_heartbeat = t
        if snap.finished:
            if self.pedal_down:
                sup.pedal(False, self.source)
                self.pedal_down = False
            return
        inp = snap.input
        if inp is not None and inp["kind"] == "click":
            if self.click is not None and not inp["pending"]:
                key = ("click", len(self.answers))      # each click (a refused one is followed by another)
                self._t_seen.setdefault(key, t)
                if t - self._t_seen[key] >= self.reaction:
                    uv = self.click(snap)
                    if uv is not None:
                        self.answers.append(sup.submit_input("click", uv, self.source))
            return
        step = next((s for s in snap.steps if s["id"] == snap.current_step), None)
        if step is None or step["kind"] == "automatic":
            return
        key = (step["id"], step["state"])
        self._t_seen.setdefault(key, t)
        waited = t - self._t_seen[key]
        if step["kind"] == "acknowledge":
            if step["state"] == "awaiting_ack" and waited >= self.reaction and (step["id"], step["digest"]) not in self.acks:
                sup.acknowledge(step["id"], step["digest"], self.source)
                self.acks.append((step["id"], step["digest"]))
            return
        # hold to run
        want = step["state"] in ("awaiting_ack", "executing") and not self._released(t) and (
            step["state"] == "executing" or waited >= self.reaction)
        if want and not self.pedal_down:
            sup.pedal(True, self.source)
            self.pedal_down = True
        elif not want and self.pedal_down:
            sup.pedal(False, self.source)
            self.pedal_down = False


def run_session(sup, surgeon: ScriptedSurgeon, max_time: float = 60.0, on_tick=None):
    """Tick ``sup`` with ``surgeon`` acting before each tick until the session finishes (or ``max_time``
    simulated seconds). ``on_tick(sup)`` is called after every tick. Returns the last snapshot."""
    n = int(round(max_time / sup.control_period))
    for _ in range(n):
        if sup.snapshot().finished:
            break
        surgeon.act(sup)
        sup.tick()
        if on_tick is not None:
            on_tick(sup)
    return sup.snapshot()
