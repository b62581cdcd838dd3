"""server.gc_hold: while a session runs, what existed is frozen and no automatic full collection
runs; when it ends, everything is collectable again and a cycle made meanwhile is freed."""

from __future__ import annotations

import gc
import weakref

from server import gc_hold


class Node:
    def __init__(self):
        self.me = self  # a reference cycle: only the collector frees it


def test_a_session_holds_full_collections_and_its_end_frees_its_cycles():
    before = gc.get_threshold()
    assert not gc_hold.held() and gc.get_freeze_count() == 0, "a live session of another test still runs"
    gc_hold.hold()
    try:
        assert gc.get_freeze_count() > 1000                   # the modules and everything alive: frozen
        assert gc.get_threshold()[2] == gc_hold.HELD_THRESHOLD2
        gc_hold.hold()                                         # nested (a session starting as another ends)
        gc_hold.release()
        assert gc_hold.held() and gc.get_freeze_count() > 1000
        cycle = Node()
        ref = weakref.ref(cycle)
        gc.collect(1)                                          # it survives young collections: now old
        del cycle
        for _ in range(200_000):                               # plenty of gen-0/1 work: no gen-2 among it
            [Node() for _ in range(2)]
        assert gc_hold.pauses()["collections"][0] > 0 and gc_hold.pauses()["collections"][2] == 0
        assert ref() is not None                               # an old cycle waits for the session's end
    finally:
        gc_hold.release()
    assert not gc_hold.held() and gc.get_freeze_count() == 0 and gc.get_threshold() == before
    assert ref() is None                                      # the end's collection freed the cycle
    gc_hold.release()                                          # an extra release changes nothing
    assert gc.get_threshold() == before
