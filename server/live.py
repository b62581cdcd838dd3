"""The live session: one control thread at a fixed rate, perception on one worker, events to the store.

Threads (design notes, The supervisory loop):

- the **control thread** builds the :class:`~core.tasks.supervisor.Supervisor` with the
  session's gesture through ``factory(gesture=…, scene=…, seed=…, executor=…)`` (so it owns the
  rig from the start) and calls ``supervisor.tick()`` every ``control_period`` with a
  sleep-until-deadline loop: the deadline advances by exactly one period per tick, so the mean
  period does not drift; when a tick overruns by more than a period the schedule restarts from
  now (counted in ``overruns``). The measured periods are kept for ``/api/v1/live/status`` and
  the session's metrics.
- the control thread runs at a higher scheduling priority (:data:`core.tasks.priority.CONTROL_NICE`)
  where the process may raise it (``nice`` records what it got);
- a single-worker ``ThreadPoolExecutor`` runs perception and rendering (its pybullet renderer is
  owned by that one worker thread); it is handed to the Supervisor.
- supervisor listeners run on the thread that emitted the event and only enqueue: to the store's
  writer thread, and to the websocket hub through ``notify`` (thread-safe).
- while the session runs no full garbage collection stops the process (:mod:`server.gc_hold`);
  the session's metrics say which collections ran (``gc``).

Nothing here waits on the network or the disk on the control thread.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from core.tasks import priority

from . import gc_hold
from .store import SessionStore, jsonable

log = logging.getLogger(__name__)

SupervisorFactory = Callable[..., Any]


@dataclass(frozen=True, kw_only=True)
class PeriodStats:
    """Measured control period (ms) over the last ticks."""

    target_ms: float
    mean_ms: float
    p99_ms: float
    max_ms: float
    ticks: int
    overruns: int
    #: the control thread's own CPU time per tick (ms, mean and p99): what a tick costs; the rest
    #: of a longer period is waiting (for a core, or for the GIL)
    tick_cpu_mean_ms: float = float("nan")
    tick_cpu_p99_ms: float = float("nan")


def snapshot_dict(snap: Any) -> dict:
    """The supervisor's snapshot as plain JSON types."""
    return jsonable(snap) if snap is not None else {}


def outcome_of(snap: dict) -> str:
    """'completed' when every step is done; else the first aborted/failed state; else 'ended'."""
    if snap.get("outcome"):
        return str(snap["outcome"])
    states = [s.get("state") for s in snap.get("steps", [])]
    if states and all(s == "done" for s in states):
        return "completed"
    for bad in ("failed", "aborted"):
        if bad in states:
            return bad
    if snap.get("message"):
        return "no_plan" if not states else "ended"
    return "ended"


class LiveSession:
    """One running supervisor with its control thread; see the module docstring."""

    def __init__(self, *, session_id: str, task: str, scene: str, seed: int, gesture: Any,
                 factory: SupervisorFactory, store: SessionStore,
                 notify: Callable[[dict], None] = lambda msg: None,
                 clock: Callable[[], float] | None = None,
                 on_ready: Callable[["LiveSession"], None] | None = None, config: Any = None,
                 start_timeout: float = 300.0):
        self.session_id, self.task, self.scene, self.seed = session_id, task, scene, seed
        self.store, self._notify, self.gesture = store, notify, gesture
        self.notify = notify  # to every page (thread-safe): e.g. the answer to a click in the 3D view
        # the worker may be started from the control thread: it must not inherit its priority
        self.executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="perception",
                                                              initializer=priority.set_thread_nice,
                                                              initargs=(priority.CONSOLE_NICE, "perception"))
        self._factory, self._clock = factory, clock
        self._on_ready, self._config = on_ready, config
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._periods: collections.deque[float] = collections.deque(maxlen=4000)
        self._ticks = 0
        self._overruns = 0
        self._tick_cpu: collections.deque[float] = collections.deque(maxlen=4000)
        self.nice: int | None = None  # the control thread's nice value
        self._lock = threading.Lock()
        self.supervisor: Any = None
        self.ended = threading.Event()
        self.outcome: str | None = None
        self._end_hooks: list[Callable[[LiveSession], None]] = []
        self._thread = threading.Thread(target=self._run, name=f"control-{session_id}", daemon=True)
        self._thread.start()
        if not self._ready.wait(start_timeout):
            self._stop.set()
            raise TimeoutError(f"the supervisor for scene {scene!r} did not start within {start_timeout:.0f} s")
        if self._start_error is not None:
            raise self._start_error

    # ---------------------------------------------------------------- control thread
    def _run(self) -> None:
        try:
            kwargs = dict(gesture=self.gesture, scene=self.scene, seed=self.seed, executor=self.executor)
            if self._clock is not None:
                kwargs["clock"] = self._clock
            if self._config is not None:
                kwargs["config"] = self._config
            sup = self._factory(**kwargs)
            sup.add_listener(self._on_event)
            self.supervisor = sup
            if self._on_ready is not None:  # e.g. the 3D view: attached before the first tick
                try:
                    self._on_ready(self)
                except Exception:
                    log.exception("on_ready hook failed")
        except BaseException as e:  # reported to the caller of __init__
            self._start_error = e
            self._ready.set()
            self.executor.shutdown(wait=False)
            return
        # the control loop before everything else on a busy machine (after the helpers above were
        # started: threads inherit the priority of the thread that starts them)
        self.nice = priority.thread_nice()
        if priority.set_thread_nice(priority.CONTROL_NICE, "control"):
            self.nice = priority.CONTROL_NICE
        gc_hold.hold()  # no full collection stops this thread while the session runs (server.gc_hold)
        self._ready.set()
        period = float(sup.control_period)
        deadline = time.perf_counter()
        last = None
        check_every = max(1, int(round(0.1 / period)))
        try:
            while not self._stop.is_set():
                now = time.perf_counter()
                if last is not None:
                    with self._lock:
                        self._periods.append(now - last)
                last = now
                c0 = time.thread_time()
                sup.tick()
                with self._lock:
                    self._tick_cpu.append(time.thread_time() - c0)
                self._ticks += 1
                if self._ticks % check_every == 0 and getattr(sup.snapshot(), "finished", False):
                    self._finish(outcome=None)
                    return
                deadline += period
                delay = deadline - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -period:
                    self._overruns += 1
                    deadline = time.perf_counter()
        except Exception as e:  # a bug below the supervisor's own error handling: recorded, the session fails
            log.exception("control loop failed")
            self.store.submit_event(self.session_id, kind="error", t=float(time.monotonic()), data={
                "where": "control loop", "error": repr(e), "traceback": traceback.format_exc()})
            self._finish(outcome="failed")
            return
        self._finish(outcome=self._stop_outcome)

    _stop_outcome: str | None = None

    def _finish(self, outcome: str | None) -> None:
        sup = self.supervisor
        snap = snapshot_dict(sup.snapshot()) if sup is not None else {}
        self.outcome = outcome or outcome_of(snap)
        metrics = dict(snap.get("metrics") or {})
        st = self.period_stats()
        metrics["control_period_ms"] = jsonable(st.__dict__)
        metrics["gc"] = gc_hold.pauses()  # the collections that ran while the session did
        try:
            self._end(metrics)
        finally:
            gc_hold.release()

    def _end(self, metrics: dict) -> None:
        sup = self.supervisor
        recording = None
        for hook in list(self._end_hooks):
            try:
                r = hook(self)
                if isinstance(r, (bytes, bytearray)):
                    recording = bytes(r)
            except Exception:
                log.exception("end hook failed")
        self.store.end_session(self.session_id, outcome=self.outcome, metrics=metrics, recording=recording)
        self.ended.set()
        self._notify({"type": "session_ended", "session_id": self.session_id, "outcome": self.outcome})
        try:
            sup.close()
        except Exception:
            log.exception("supervisor close failed")
        self.executor.shutdown(wait=False, cancel_futures=True)

    def add_checkpoint_hook(self, fn: Callable[["LiveSession"], bytes | None], period_s: float = 10.0) -> None:
        """``fn(session)`` returns the viser recording so far; it is called every ``period_s`` on a
        checkpoint thread (never the control thread) while the session runs, and the bytes are
        stored atomically with the session (``store.checkpoint_recording``): a crash keeps the
        recording up to the last checkpoint (the end hook stores the whole one)."""

        def loop() -> None:
            while not self.ended.wait(period_s):
                try:
                    data = fn(self)
                    if isinstance(data, (bytes, bytearray)) and not self.ended.is_set():
                        self.store.checkpoint_recording(self.session_id, bytes(data))
                except Exception:
                    log.exception("recording checkpoint failed")

        threading.Thread(target=loop, name=f"checkpoint-{self.session_id}", daemon=True).start()

    def add_end_hook(self, fn: Callable[["LiveSession"], bytes | None]) -> None:
        """``fn(session)`` runs on the control thread when the session ends; bytes it returns are
        stored as the session's viser recording."""
        self._end_hooks.append(fn)

    # ---------------------------------------------------------------- events
    def _on_event(self, ev: Any) -> None:
        images = dict(getattr(ev, "images", None) or {})
        data = dict(getattr(ev, "data", None) or {})
        kind, t, step_id = ev.kind, float(ev.t), getattr(ev, "step_id", None)
        self.store.submit_event(self.session_id, kind=kind, t=t, step_id=step_id, data=data, images=images)
        if kind != "trace":
            self._notify({"type": "event", "session_id": self.session_id, "kind": kind, "t": t,
                          "step_id": step_id, "data": jsonable(data)})

    # ---------------------------------------------------------------- control
    def stop(self, outcome: str = "stopped", timeout: float = 10.0) -> None:
        """Stop the control loop (after the current tick) and end the session."""
        if self.ended.is_set():
            return
        self._stop_outcome = outcome
        self._stop.set()
        self._thread.join(timeout)

    def period_stats(self) -> PeriodStats:
        with self._lock:
            p = np.array(self._periods, dtype=float) * 1e3
            c = np.array(self._tick_cpu, dtype=float) * 1e3
        target = float(getattr(self.supervisor, "control_period", float("nan"))) * 1e3
        if p.size == 0:
            return PeriodStats(target_ms=target, mean_ms=float("nan"), p99_ms=float("nan"),
                               max_ms=float("nan"), ticks=self._ticks, overruns=self._overruns)
        return PeriodStats(target_ms=target, mean_ms=float(p.mean()), p99_ms=float(np.percentile(p, 99)),
                           max_ms=float(p.max()), ticks=self._ticks, overruns=self._overruns,
                           tick_cpu_mean_ms=float(c.mean()) if c.size else float("nan"),
                           tick_cpu_p99_ms=float(np.percentile(c, 99)) if c.size else float("nan"))

    @property
    def running(self) -> bool:
        return not self.ended.is_set()
