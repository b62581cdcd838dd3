"""No full garbage collection while a session moves the robot: Python's gen-2 collection stops
every thread of the process, the control thread too, for as long as it walks the heap.

The console's heap after a session has started holds ~280 000 tracked objects (modules, torch,
the models, the world); a full collection walks all of them: 140–220 ms per collection on this
2-core machine, three of them in two retraction sessions (``docs/security.md``, "Garbage
collection"). While a session runs (:func:`hold`):

- everything alive when the session starts is moved to the permanent generation (``gc.freeze``):
  no collection walks it again;
- automatic gen-2 collections are held (its threshold raised); gen-0/1 collections of young
  objects go on (a few ms);

and when the last session ends (:func:`release`) the frozen objects return to the oldest
generation, the thresholds are restored and one full collection frees the ended session's
cycles, while nothing moves. :func:`pauses` reports the collections seen while held.
"""

from __future__ import annotations

import gc
import threading
import time

#: gen-2 threshold while held: "after this many gen-1 collections" (never, in a session's life)
HELD_THRESHOLD2 = 1 << 30

_lock = threading.Lock()
_holders = 0
_saved: tuple[int, int, int] | None = None
_started: dict[int, float] = {}
_longest_ms = [0.0, 0.0, 0.0]
_counts = [0, 0, 0]


def _watch(phase: str, info: dict) -> None:
    g = int(info.get("generation", 0))
    if phase == "start":
        _started[g] = time.perf_counter()
    elif g in _started:
        ms = (time.perf_counter() - _started.pop(g)) * 1e3
        _counts[g] += 1
        _longest_ms[g] = max(_longest_ms[g], ms)


def hold() -> None:
    """A session starts: freeze what exists, hold automatic full collections (nestable)."""
    global _holders, _saved
    with _lock:
        _holders += 1
        if _holders > 1:
            return
        gc.freeze()                  # no collection first (it would stop every thread ~150 ms): the
        #                              garbage frozen with the rest goes at the end's collection
        _saved = gc.get_threshold()
        gc.set_threshold(_saved[0], _saved[1], HELD_THRESHOLD2)
        _longest_ms[:] = [0.0, 0.0, 0.0]
        _counts[:] = [0, 0, 0]
        if _watch not in gc.callbacks:
            gc.callbacks.append(_watch)


def release() -> None:
    """A session ended: unfreeze, restore the thresholds and collect once (nothing moves now)."""
    global _holders, _saved
    with _lock:
        if _holders == 0:
            return
        _holders -= 1
        if _holders > 0:
            return
        if _watch in gc.callbacks:
            gc.callbacks.remove(_watch)
        gc.unfreeze()
        if _saved is not None:
            gc.set_threshold(*_saved)
            _saved = None
        gc.collect()


def held() -> bool:
    return _holders > 0


def pauses() -> dict:
    """Collections since the (outermost) :func:`hold`: count and longest pause (ms) per generation."""
    return {"collections": list(_counts), "longest_ms": [round(v, 2) for v in _longest_ms]}
