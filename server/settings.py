"""Console settings (what ``assent serve`` passes to :func:`server.app.create_app`)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

REPO_ROOT = Path(__file__).resolve().parent.parent
WEB_DIR = REPO_ROOT / "web"
DEFAULT_MODEL = REPO_ROOT / "models" / "flap_unet.pt"


def _real_supervisor_factory(*, gesture: Any, scene: str, seed: int, **kwargs: Any) -> Any:
    from core.tasks.supervisor import Supervisor

    return Supervisor.for_scene(gesture, scene, seed, **kwargs)


def _real_tasks() -> tuple[str, ...]:
    from core.tasks.registry import gesture_names

    return gesture_names()


def _real_make_gesture(task: str, **config: Any) -> Any:
    from core.tasks.registry import make_gesture

    return make_gesture(task, **config)


def _real_scene_task(name: str) -> str | None:
    from core.sim.scenes import load_scene

    return load_scene(name).task


def _real_config(heartbeat_timeout: float) -> Any:
    from core.tasks.supervisor import SupervisorConfig

    return SupervisorConfig(heartbeat_timeout=heartbeat_timeout)


def _real_scenes() -> list[str]:
    from core.sim.scenes import list_scenes

    return list(list_scenes())


def _real_ack_refused() -> type[BaseException]:
    from core.tasks.supervisor import AckRefused

    return AckRefused


@dataclass(kw_only=True)
class Settings:
    """Where the store lives, which supervisor runs, and whether the 3D view starts.

    ``supervisor_factory`` (``factory(gesture=, scene=, seed=, executor=, clock=, config=)``),
    ``list_scenes``, ``scene_task``, ``make_gesture`` and ``ack_refused`` default to the real
    ``Supervisor.for_scene``, the scene files, the gesture registry and ``AckRefused``; they are
    injectable so the API can run on a fake rig and gesture (tests).
    """

    data_dir: Path = Path("data")
    database_url: str | None = None
    #: the gestures a session can run (default: ``core.tasks.registry``)
    tasks: tuple[str, ...] = field(default_factory=_real_tasks)
    #: weights for the gesture's model (its ``model_path`` setting); None: the gesture's shipped model
    model_path: Path | None = None
    viser: bool = True
    #: clock handed to the Supervisor: wall time, so ack latencies and heartbeat ages are real
    #: seconds (None = the simulated time)
    clock: Callable[[], float] | None = time.monotonic
    supervisor_factory: Callable[..., Any] = field(default=_real_supervisor_factory)
    list_scenes: Callable[[], list[str]] = field(default=_real_scenes)
    #: the gesture kind a scene is built for (``SceneSpec.task``)
    scene_task: Callable[[str], str | None] = field(default=_real_scene_task)
    #: builds a session's gesture: ``make_gesture(task, **config)`` (default: the registry)
    make_gesture: Callable[..., Any] = field(default=_real_make_gesture)
    ack_refused: Callable[[], type[BaseException]] = field(default=_real_ack_refused)
    start_timeout_s: float = 300.0
    #: hold-to-run halts when the controlling page's heartbeats (sent every 100 ms) stop for this
    #: long (s): ten missed heartbeats — a busy browser tab or a GIL-held render must not stop the
    #: tool spuriously; key release and a lost websocket stop it at once regardless
    heartbeat_timeout_s: float = 1.0
    #: builds the Supervisor's config from ``heartbeat_timeout_s`` (None: the Supervisor's default)
    supervisor_config: Callable[[float], Any] | None = field(default=_real_config)
    #: the operator's token (None: :func:`server.app.create_app` generates one; ``assent serve``
    #: prints the login URL). There is no way to run without authentication.
    operator_token: str | None = None
    #: the reviewer's token (None: no reviewer can sign in)
    reviewer_token: str | None = None
    #: names the Host header may carry (DNS rebinding): loopback, plus ``--allowed-host`` ones
    allowed_hosts: tuple[str, ...] = ("127.0.0.1", "localhost", "::1")
    #: largest request body (bytes): 413 above
    max_body_bytes: int = 64 * 1024
    #: browser sessions (cookies) expire after this long (s)
    session_ttl_s: float = 12 * 3600.0
    #: most live-websocket clients at once (the next handshake is refused)
    max_ws_clients: int = 256
    #: the simulator's own controls over the API (``POST …/sim/disturb``: slide the flap or the
    #: thread) for demonstrations and browser tests; off by default (``assent serve --sim-controls``)
    sim_controls: bool = False
