"""The control thread runs above the rest of the console, which runs above other work (issue 15:
control period p99 with the renderer busy); helpers it starts do not inherit its priority.

Raising a priority needs CAP_SYS_NICE: where the test process lacks it, the threads must keep the
priority they had (and the console still runs), which is what is checked then."""

from __future__ import annotations

import os
import threading

import pytest

from core.tasks import priority
from server.live import LiveSession
from server.store import SessionStore
from tests.api.console_fake import fake_factory, make_fake_gesture

pytestmark = pytest.mark.skipif(not priority.enabled(), reason="per-thread priorities are Linux-only")


def _in_thread(fn):
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("v", fn()))
    t.start()
    t.join()
    return out["v"]


def _may_raise() -> bool:
    def probe():
        base = priority.thread_nice()
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), base - 1)
            return True
        except OSError:
            return False
    return _in_thread(probe)


def test_set_thread_nice_is_per_thread_inherited_and_refused_without_the_capability(monkeypatch):
    base = priority.thread_nice()

    def lower_then_child():
        ok = priority.set_thread_nice(base + 3, "test")        # lowering is always allowed
        return ok, priority.thread_nice(), _in_thread(priority.thread_nice)

    assert _in_thread(lower_then_child) == (True, base + 3, base + 3)  # a thread it starts inherits it
    assert priority.thread_nice() == base                        # this thread is untouched

    raised = _in_thread(lambda: (priority.set_thread_nice(base - 2, "test"), priority.thread_nice()))
    assert raised == ((True, base - 2) if _may_raise() else (False, base))

    monkeypatch.setenv("ASSENT_NICE", "0")                       # switched off: nothing changes
    assert _in_thread(lambda: (priority.set_thread_nice(base + 4, "test"), priority.thread_nice())) == (False, base)


def test_control_thread_runs_above_its_perception_worker(tmp_path):
    store = SessionStore(tmp_path / "data")
    try:
        sid = store.create_session(task="reach", scene="reach-a", seed=1, versions={})
        base = priority.thread_nice()
        live = LiveSession(session_id=sid, task="reach", scene="reach-a", seed=1, gesture=make_fake_gesture("reach"),
                           factory=fake_factory, store=store)
        try:
            worker = live.executor.submit(priority.thread_nice).result(timeout=10)
            if _may_raise():
                assert live.nice == priority.CONTROL_NICE and worker == priority.CONSOLE_NICE
                assert live.nice < worker
            else:
                assert live.nice == base and worker >= base
        finally:
            live.stop()
    finally:
        store.close()
