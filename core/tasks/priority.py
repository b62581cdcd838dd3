"""Scheduling priority of the console's threads: the control loop first, then what reads the surgeon.

On a small, shared machine the control thread (physics and the supervisor, 200 Hz), the thread
that reads the controlling page's release, heartbeats and emergency stop (the server's event
loop) and everything else (the renderer, the 3D view, other programs) compete for the same cores.
Linux schedules threads, not processes, by their nice value (−20 … 19; weight ≈ 1.25 per step), so
each thread of the console can be given its own: :data:`CONSOLE_NICE` for the server as a whole
(set on its main thread before it starts any other: the event loop that reads the controlling
page, the 3D view, the store's writer), :data:`CONTROL_NICE` for the control thread above it, and
:data:`RENDER_NICE` for the render process (the live image). Other programs on the machine (the
surgeon's browser, a batch job) keep the default 0. Threads inherit the nice
value of the thread that starts them: the control thread takes its priority only after it has
started its helpers, and the perception worker sets its own.

Lowering a priority (a higher nice value) is always allowed; raising one needs ``CAP_SYS_NICE``
(root, or ``docker run --cap-add SYS_NICE``; ``ulimit -e`` for a user). Without it the thread keeps
its priority and :func:`set_thread_nice` says so once in the log: the console works the same, only
with less margin on a loaded machine. ``ASSENT_NICE=0`` leaves every priority alone.
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)

#: the console's server process: its event loop, 3D view, store writer, workers
CONSOLE_NICE = -5
#: the control thread (Supervisor.tick at the control period): above everything else
CONTROL_NICE = -10
#: the render process (live view, perception images): the heaviest part of the console, it shares
#: the cores with the surgeon's page on the same machine as an equal (at −5 it starved chromium
#: enough on a loaded 2-core machine for the page to release a hold it could no longer watch)
RENDER_NICE = 0

_warned: set[str] = set()


def enabled() -> bool:
    return os.environ.get("ASSENT_NICE", "1") != "0" and hasattr(os, "setpriority") and hasattr(threading, "get_native_id")


def set_thread_nice(nice: int, what: str) -> bool:
    """Give the calling thread the nice value ``nice`` (Linux: per thread; threads it starts
    inherit it). True when it was set; False (logged once per ``what``) when not permitted."""
    if not enabled():
        return False
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, int(nice))
        return True
    except (PermissionError, OSError) as e:
        if what not in _warned:
            _warned.add(what)
            log.warning("the %s thread keeps its scheduling priority (nice %d refused: %s); on a loaded "
                        "machine give the console CAP_SYS_NICE", what, nice, e.strerror or e)
        return False


def thread_nice() -> int | None:
    """The calling thread's nice value (None where unknown)."""
    if not hasattr(os, "getpriority") or not hasattr(threading, "get_native_id"):
        return None
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
