"""The console's API tests run the real ``core.tasks.supervisor.Supervisor`` — its ack/digest rule,
hold-to-run, heartbeats, emergency stop, inputs — on the fake rig and gesture of ``tests/fakes.py``
(no pybullet, no U-Net), so the HTTP and websocket paths are exercised quickly and for real.
The fake gesture asks for no click unless ``make_fake_gesture(..., click=True)``."""

from __future__ import annotations

from typing import Any

from core.tasks.supervisor import Supervisor
from tests.fakes import SCENES, FakeRig, ReachGesture

__all__ = ["SCENES", "TASK", "OTHER_SCENES", "fake_factory", "make_fake_gesture", "scene_task"]

TASK = "reach"
#: a scene of another gesture kind, for the "wrong task" checks
OTHER_SCENES = {"other-kind": "thread-grasp"}


def scene_task(name: str) -> str | None:
    return TASK if name in SCENES else OTHER_SCENES.get(name)


def make_fake_gesture(task: str, **config: Any) -> ReachGesture:
    if task != TASK:
        raise ValueError(f"unknown task {task!r}; known tasks: {TASK}")
    return ReachGesture(**{"click": False, **config})


def fake_factory(*, gesture: Any, scene: str, seed: int, **kwargs: Any) -> Supervisor:
    """What ``Settings.supervisor_factory`` does for real (``Supervisor.for_scene``), on the fake rig."""
    return Supervisor(gesture=gesture, rig=FakeRig(scene, seed, task=scene_task(scene) or TASK), **kwargs)
