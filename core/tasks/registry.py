"""The gestures a session can run: task name → the class that implements it (imported on demand).

The supervisor and the server name no gesture; they ask this registry. A gesture module is only
imported when a session of that task starts (its models load then), so listing the tasks is cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

#: task name → "module:Class" of its gesture (``core.tasks.gesture.Gesture``)
GESTURES: dict[str, str] = {
    "retraction": "core.tasks.retraction:RetractionGesture",
    "thread-grasp": "core.tasks.thread_grasp:ThreadGraspGesture",
    "suturing": "core.tasks.suturing:SuturingGesture",
}


def gesture_names() -> tuple[str, ...]:
    """The task names a session can run."""
    return tuple(GESTURES)


def gesture_class(name: str) -> type:
    """The gesture class of task ``name``; ValueError naming the known tasks for any other name."""
    if name not in GESTURES:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(GESTURES)}")
    module, _, cls = GESTURES[name].partition(":")
    return getattr(importlib.import_module(module), cls)


def make_gesture(name: str, **config: Any) -> Any:
    """A new gesture of task ``name`` built with ``config`` (its keyword settings, e.g. ``model_path``)."""
    return gesture_class(name)(**config)
