"""The console's state: the store, the one live session (one rig), the hub and the 3D view.

It names no gesture: the task of a session comes from its scene (``SceneSpec.task``), the gesture
from the registry (``Settings.make_gesture``), the drawing of its plan from the plan's view.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import math
import threading
from typing import Any

import numpy as np

from core.versions import software_versions

from .hub import Hub
from .live import LiveSession, snapshot_dict
from .overlay import mask_png, plan_overlay
from .settings import Settings
from .store import SessionStore, jsonable

log = logging.getLogger(__name__)

#: a click's pixel coordinates must lie within ±this (px): anything else is not a pixel
UV_LIMIT = 10_000.0
#: how long a click waits for the gesture's answer (s)
INPUT_TIMEOUT_S = 60.0


class Busy(RuntimeError):
    """A session is executing a step: the one robot is in use."""


class UnknownScene(LookupError):
    def __init__(self, scene: str, known: list[str]):
        super().__init__(f"unknown scene {scene!r}; known scenes: {', '.join(known)}")
        self.known = known


class TaskMismatch(ValueError):
    """The scene is built for another gesture kind (422): the reason is the message."""


class Refused(RuntimeError):
    """A command that was not applied (409): the reason is the message."""


class InputNotTaken(ValueError):
    """An input the gesture (or the supervisor's check) refused (422): the reason is the message."""


class Console:
    def __init__(self, settings: Settings, store: SessionStore):
        self.settings, self.store = settings, store
        self.hub = Hub(self)
        self.view = None  # server.view3d.View3D when viser is enabled
        self.live: LiveSession | None = None
        self._lock = threading.Lock()
        self._masks: dict[str, bytes] = {}
        self._overlay_cache: tuple[str | None, dict | None] = (None, None)
        self._overlay_seq = 0

    # ------------------------------------------------------------ sessions
    def scene_names(self) -> list[str]:
        return sorted(self.settings.list_scenes())

    def scenes(self) -> list[dict]:
        """Every scene with the gesture kind it is built for (``{"name", "task"}``)."""
        out = []
        for name in self.scene_names():
            try:
                task = self.settings.scene_task(name)
            except Exception as e:  # noqa: BLE001 - a broken scene file is listed, not fatal
                log.warning("scene %s: %s", name, e)
                task = None
            out.append({"name": name, "task": task})
        return out

    def start_session(self, *, task: str, scene: str, seed: int) -> dict:
        known = self.scene_names()
        if scene not in known:
            raise UnknownScene(scene, known)
        kind = self.settings.scene_task(scene)
        if kind != task:
            raise TaskMismatch(f"scene {scene!r} is built for task {kind!r}, not {task!r}; start it with task "
                               f"{kind!r} or pick a {task!r} scene; nothing was started")
        with self._lock:
            old = self.live
            if old is not None and old.running:
                if self._executing(old):
                    raise Busy(f"session {old.session_id} is executing a step on the one robot; "
                               "wait for it to finish, abort it, or press the emergency stop")
            options = {"model_path": self.settings.model_path} if self.settings.model_path is not None else {}
            gesture = self.settings.make_gesture(task, **options)
            if old is not None and old.running:
                old.supervisor.abort("console: new session started")
                old.stop(outcome="superseded")
            models = dict(gesture.versions())
            versions = {"software": software_versions(), "models": models,
                        "model": next(iter(models.values()), None)}
            sid = self.store.create_session(task=task, scene=scene, seed=seed, versions=versions)
            self._masks = {}
            self._overlay_cache = (None, None)
            try:
                live = LiveSession(session_id=sid, task=task, scene=scene, seed=seed, gesture=gesture,
                                   factory=self.settings.supervisor_factory, store=self.store,
                                   notify=self.hub.notify, clock=self.settings.clock,
                                   on_ready=self.view.attach if self.view is not None else None,
                                   config=self.settings.supervisor_config(self.settings.heartbeat_timeout_s)
                                   if self.settings.supervisor_config is not None else None,
                                   start_timeout=self.settings.start_timeout_s)
            except Exception as e:
                self.store.end_session(sid, outcome=f"failed to start: {e}", metrics={})
                raise
            self.live = live
            self.hub.forget_frame()
        self.hub.notify({"type": "session_started", "session_id": sid, "scene": scene, "seed": seed, "task": task})
        return self.store.get_session(sid)

    @staticmethod
    def _executing(live: LiveSession) -> bool:
        snap = snapshot_dict(live.supervisor.snapshot())
        return any(s.get("state") == "executing" for s in snap.get("steps", []))

    def supervisor(self, session_id: str | None = None) -> Any:
        live = self.live
        if live is None or not live.running:
            return None
        if session_id is not None and live.session_id != session_id:
            return None
        return live.supervisor

    def require_live(self, session_id: str) -> Any:
        if self.store.get_session(session_id) is None:
            raise KeyError(session_id)
        sup = self.supervisor(session_id)
        if sup is None:
            raise Refused(f"session {session_id} is not running (it has ended); nothing was changed")
        return sup

    def step_state(self, step_id: str) -> str | None:
        sup = self.supervisor()
        if sup is None:
            return None
        for s in snapshot_dict(sup.snapshot()).get("steps", []):
            if s.get("id") == step_id:
                return s.get("state")
        return None

    def acknowledge(self, step_id: str, digest: str, source: str, session_id: str | None = None) -> dict:
        sup = self.supervisor(session_id) if session_id else self.supervisor()
        if sup is None:
            raise Refused("no session is running; nothing was changed")
        try:
            sup.acknowledge(step_id, digest, source)
        except self.settings.ack_refused() as e:
            reason = getattr(e, "reason", None) or str(e)
            raise Refused(reason) from e
        return {"type": "ack", "accepted": True, "step_id": step_id, "digest": digest, "source": source}

    def edit_plan(self, session_id: str, digest: str, edit: dict, source: str,
                  timeout: float = INPUT_TIMEOUT_S) -> dict:
        """The surgeon's edit of the plan shown: the edited plan (new digest, awaiting its
        acknowledgement), :class:`InputNotTaken` with the reason the gesture's rules refuse it (or the
        edit's form is wrong), :class:`Refused` when the plan cannot be edited now (an older digest, a
        step already acknowledged)."""
        from core.tasks.gesture import InputRefused

        sup = self.supervisor(session_id)
        if sup is None:
            raise Refused("no session is running; nothing was changed")
        try:
            fut = sup.edit_plan(digest, edit, source)
        except InputRefused as e:
            raise Refused(e.reason) from e
        except ValueError as e:
            raise InputNotTaken(str(e)) from e
        try:
            kind, body = fut.result(timeout=timeout)
        except concurrent.futures.TimeoutError:
            raise Refused(f"the gesture did not answer the edit within {timeout:.0f} s") from None
        if kind != "plan":
            raise InputNotTaken(str(body))
        return {"accepted": True, "plan": body, "digest": (body or {}).get("digest")}

    # ------------------------------------------------------------ inputs (a click on the left image)
    def submit_input(self, kind: str, value: Any, source: str, session_id: str | None = None
                     ) -> concurrent.futures.Future:
        """Hand an input to the live supervisor; the Future resolves to ``("plan", plan)`` or
        ``("refused", reason)``. Raises :class:`Refused` when no such input is awaited."""
        from core.tasks.gesture import InputRefused

        sup = self.supervisor(session_id) if session_id else self.supervisor()
        if sup is None:
            raise Refused("no session is running; nothing was changed")
        try:
            return sup.submit_input(kind, value, source)
        except InputRefused as e:
            raise Refused(e.reason) from e

    def click(self, session_id: str, uv: Any, source: str, timeout: float = INPUT_TIMEOUT_S) -> dict:
        """A click on the left image, answered by the gesture: the plan, or :class:`InputNotTaken`
        (the reason: off the image, nothing near it); :class:`Refused` when no click is awaited."""
        from core.tasks.gesture import InputRefused

        fut = self.submit_input("click", check_uv(uv), source, session_id=session_id)
        try:
            kind, body = fut.result(timeout=timeout)
        except InputRefused as e:
            raise Refused(e.reason) from e
        except concurrent.futures.TimeoutError:
            raise Refused(f"the gesture did not answer the click within {timeout:.0f} s") from None
        if kind != "plan":
            raise InputNotTaken(str(body))
        return {"accepted": True, "plan": body, "digest": (body or {}).get("digest")}

    def input_message(self, msg: dict, source: str, notify) -> dict:
        """The websocket ``{"type": "input", "kind": "click", "uv": [u, v], "session_id": …}`` (or
        ``"kind": "choice", "value": <one of the options>``): handed
        to the supervisor at once; its answer goes to every page as ``input_result`` (``notify``)."""
        live = self.live
        sid = msg.get("session_id")
        if live is None or not live.running or (sid is not None and sid != live.session_id):
            return {"type": "refused", "reason": f"session {sid} is not running; nothing was changed"
                    if sid else "no session is running"}
        kind = msg.get("kind")
        if kind not in ("click", "choice"):
            return {"type": "refused", "reason": f"unknown input kind {kind!r} (known: click, choice)"}
        try:
            if kind == "choice" and not msg.get("value"):
                raise ValueError("a choice input needs a value (one of the offered options)")
            value = check_uv(msg.get("uv")) if kind == "click" else str(msg["value"])
            fut = self.submit_input(kind, value, source, session_id=live.session_id)
        except (ValueError, Refused) as e:
            return {"type": "refused", "reason": str(e)}

        relay_answer(fut, notify, session_id=live.session_id, kind=kind, source=source)
        return {"type": "input", "accepted": True, "kind": kind, "pending": not fut.done()}

    def close(self) -> None:
        live = self.live
        if live is not None and live.running:
            with contextlib.suppress(Exception):
                live.supervisor.abort("console: server shutdown")
            live.stop(outcome="server_shutdown")
        if self.view is not None:
            self.view.close()

    # ------------------------------------------------------------ live state for the page
    def mask_png(self, mask_id: str | None = None) -> bytes | None:
        """The PNG of a mask of the current plan's view (the first when ``mask_id`` is None)."""
        masks = self._masks
        if mask_id is None:
            return next(iter(masks.values()), None)
        return masks.get(mask_id)

    def _overlay(self, sup: Any, digest: str | None, camera: Any) -> dict | None:
        cached_digest, cached = self._overlay_cache
        if cached_digest == digest and cached is not None:
            return cached
        view = getattr(sup, "view", None)
        if view is None:
            view = getattr(sup.snapshot(), "view", None)
        if view is None:
            return None
        self._overlay_seq += 1
        seq = self._overlay_seq
        masks = {}
        for m in (view.masks() if hasattr(view, "masks") else []):
            png = mask_png(m.array, m.color_rgba)
            if png is not None:
                masks[m.id] = png
        self._masks = masks
        overlay = plan_overlay(view, camera, mask_url=lambda i: f"/api/v1/live/mask.png?id={i}&v={seq}")
        self._overlay_cache = (digest, overlay)
        return overlay

    def live_state(self) -> dict:
        live = self.live
        if live is None:
            return {"session": None, "snapshot": None, "overlay": None, "camera": None, "period": None}
        sup = live.supervisor
        snap = snapshot_dict(sup.snapshot()) if sup is not None else {}
        frame = sup.latest_frame() if sup is not None else None
        cam_model = getattr(frame, "camera", None) or getattr(getattr(sup, "rig", None), "camera", None)
        camera = cam_model.to_dict() if hasattr(cam_model, "to_dict") else None
        plan = snap.get("plan")
        digest = plan.get("digest") if isinstance(plan, dict) else None
        # a plan's overlay belongs to the session it was made for: none once the session has ended
        overlay = self._overlay(sup, digest, cam_model) if plan and live.running else None
        return {"session": {"id": live.session_id, "scene": live.scene, "seed": live.seed,
                            "task": live.task, "running": live.running, "outcome": live.outcome},
                "snapshot": snap, "overlay": overlay, "camera": camera,
                "period": jsonable(live.period_stats().__dict__)}

    def live_frame(self):
        """The running (or last) session's latest live frame, or None: cheap, for the frame loop."""
        live = self.live
        if live is None or live.supervisor is None:
            return None
        return live.supervisor.latest_frame()

    @staticmethod
    def encode_jpeg(frame) -> bytes:
        """``frame``'s left image as JPEG (quality 80), what the pages show."""
        import cv2

        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.asarray(frame.left), cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, 80])
        if not ok:
            raise RuntimeError("the live image could not be JPEG-encoded")
        return buf.tobytes()


def check_uv(uv: Any) -> tuple[float, float]:
    """A pixel (u, v): two finite numbers within ±:data:`UV_LIMIT`; ValueError saying what is wrong."""
    if isinstance(uv, (str, bytes)) or not hasattr(uv, "__len__") or len(uv) != 2:
        raise ValueError(f"uv must be two numbers [u, v] (left-image pixels), got {uv!r}")
    try:
        u, v = float(uv[0]), float(uv[1])
    except (TypeError, ValueError):
        raise ValueError(f"uv must be two numbers [u, v] (left-image pixels), got {uv!r}") from None
    if not (math.isfinite(u) and math.isfinite(v)) or max(abs(u), abs(v)) > UV_LIMIT:
        raise ValueError(f"uv must be finite and within ±{UV_LIMIT:.0f} px, got [{u}, {v}]")
    return u, v


def relay_answer(fut: concurrent.futures.Future, notify, *, session_id: str, kind: str, source: str) -> None:
    """When the gesture answers an input, tell every page: ``{"type": "input_result", "result":
    "plan", "digest"}`` or ``{"result": "refused", "reason"}``."""

    def answered(f: concurrent.futures.Future) -> None:
        try:
            result, body = f.result()
            reply = ({"result": "plan", "digest": (body or {}).get("digest")} if result == "plan"
                     else {"result": "refused", "reason": str(body)})
        except Exception as e:  # noqa: BLE001 - InputRefused: the session ended before answering
            reply = {"result": "refused", "reason": getattr(e, "reason", str(e))}
        notify({"type": "input_result", "session_id": session_id, "kind": kind, "source": source, **reply})

    fut.add_done_callback(answered)
