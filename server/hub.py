"""The live websocket (``/api/v1/live``): control, pedal, heartbeat, and state pushed to the pages.

Protocol — client → server (JSON text):

``{"type": "take_control"}``, ``{"type": "release_control"}``
    One browser holds control at a time; the others watch. Control is taken explicitly; taking it
    from another browser first releases that browser's pedal (the tool stops).
``{"type": "pedal", "pressed": bool, "source": "key:Space" | "pedal" | "button", "step_id", "digest"}``
    The acknowledge/hold key (default Space or ``b``), a USB pedal (a keyboard), or the button.
    A press while the step the page shows (``step_id`` + ``digest``) awaits acknowledgement
    acknowledges it (the digest is the plan the surgeon was shown); the press and release are
    always forwarded to the supervisor's hold-to-run logic. Controller only.
``{"type": "ack", "step_id", "digest", "source"}``
    Acknowledge without holding (the Acknowledge button). Controller only.
``{"type": "heartbeat"}``
    Sent by the page every 100 ms; the controller's reach the supervisor, whose hold-to-run
    stops the tool when they stop arriving (``heartbeat_timeout``).
``{"type": "estop"}``
    Emergency stop, from any connected browser, controller or not, in every state.
``{"type": "abort"}``
    Abort the session. Controller only.
``{"type": "input", "kind": "click", "uv": [u, v], "session_id"}``
    A click on the live left image (pixels) while the gesture asks for one. Controller only.
    Answered at once with ``input`` (taken) or ``refused``; the gesture's answer follows to every
    page as ``input_result`` (``result``: ``plan`` with its ``digest``, or ``refused`` with the reason).

A lost websocket of the controller calls ``supervisor.connection_lost``.

Server → client: ``welcome`` (client id), ``state`` (~10 Hz: session, snapshot, plan overlay,
control holder, measured control period), ``event`` (every supervisor event but traces),
``refused`` (a command that was not applied, with the reason), and binary messages: the live
left camera image as JPEG (~10 Hz, only when a new frame exists).
"""

from __future__ import annotations

import asyncio
import contextlib
import collections
import json
import time
import logging
import uuid
from typing import TYPE_CHECKING

from fastapi import WebSocket, WebSocketDisconnect

if TYPE_CHECKING:
    from .console import Console

log = logging.getLogger(__name__)


class Hub:
    """Connected pages, the control holder, and the broadcast loop."""

    def __init__(self, console: "Console", *, rate_hz: float = 10.0):
        self.console = console
        self.clients: dict[str, WebSocket] = {}
        self.controller: str | None = None
        self.rate_hz = rate_hz
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: asyncio.Queue | None = None
        self._task: asyncio.Task | None = None
        self._last_frame_id: int | None = None
        self._last_heartbeat: float | None = None
        #: gaps (s) between the controller's heartbeats as they reached the server
        self.heartbeat_gaps: collections.deque[float] = collections.deque(maxlen=600)

    # ------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue()
        self._task = asyncio.create_task(self._broadcast_loop())

    async def stop(self) -> None:
        if self._task:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task

    def notify(self, msg: dict) -> None:
        """Thread-safe: queue a message for every page."""
        loop, q = self._loop, self._queue
        if loop is None or q is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # loop closing
            loop.call_soon_threadsafe(q.put_nowait, msg)

    # ------------------------------------------------------------ sending
    async def _send_all(self, text: str | None = None, data: bytes | None = None) -> None:
        for cid, ws in list(self.clients.items()):
            try:
                if text is not None:
                    await ws.send_text(text)
                else:
                    await ws.send_bytes(data)
            except Exception:
                pass  # its receive loop notices the disconnect

    def control_info(self, cid: str | None) -> dict:
        gaps = list(self.heartbeat_gaps)
        return {"holder": self.controller, "you": cid is not None and cid == self.controller,
                "clients": len(self.clients),
                "heartbeat_gap_ms_max": round(1e3 * max(gaps), 1) if gaps else None}

    async def _broadcast_loop(self) -> None:
        period = 1.0 / self.rate_hz
        assert self._queue is not None
        while True:
            try:
                deadline = self._loop.time() + period
                while True:  # events first, as they come
                    timeout = deadline - self._loop.time()
                    if timeout <= 0:
                        break
                    try:
                        msg = await asyncio.wait_for(self._queue.get(), timeout)
                    except asyncio.TimeoutError:
                        break
                    await self._send_all(text=json.dumps(msg))
                if not self.clients:
                    continue
                state = await asyncio.to_thread(self.console.live_state)
                for cid, ws in list(self.clients.items()):
                    with contextlib.suppress(Exception):
                        await ws.send_text(json.dumps({"type": "state", **state,
                                                       "control": self.control_info(cid)}))
                jpeg = await asyncio.to_thread(self.console.live_jpeg, self._last_frame_id)
                if jpeg is not None:
                    self._last_frame_id, data = jpeg
                    await self._send_all(data=data)
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("broadcast loop")
                await asyncio.sleep(period)

    # ------------------------------------------------------------ one page
    async def serve(self, ws: WebSocket) -> None:
        await ws.accept()
        cid = uuid.uuid4().hex[:8]
        self.clients[cid] = ws
        await ws.send_text(json.dumps({"type": "welcome", "client_id": cid, "control": self.control_info(cid)}))
        try:
            while True:
                text = await ws.receive_text()
                try:
                    msg = json.loads(text)
                    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
                        raise ValueError("a message is a JSON object with a string 'type'")
                except ValueError as e:
                    await ws.send_text(json.dumps({"type": "refused", "reason": f"malformed message: {e}"}))
                    continue
                if msg["type"] in ("heartbeat", "release_control") or (
                        msg["type"] == "pedal" and not (msg.get("pressed") and msg.get("step_id"))):
                    reply = self.handle(cid, msg)  # non-blocking: applied by the next tick
                else:  # may wait on the supervisor's lock (acknowledge): off the event loop
                    reply = await asyncio.to_thread(self.handle, cid, msg)
                if reply is not None:
                    await ws.send_text(json.dumps(reply))
        except Exception as e:  # a page going away is normal; anything else is logged
            if not isinstance(e, WebSocketDisconnect):
                log.exception("live websocket")
        finally:
            self.clients.pop(cid, None)
            if self.controller == cid:
                self.controller = None
                sup = self.console.supervisor()
                if sup is not None:
                    sup.connection_lost(f"websocket:{cid}")
                self.notify({"type": "control", "holder": None, "reason": f"connection of {cid} lost"})

    def handle(self, cid: str, msg: dict) -> dict | None:
        """Apply one client command (runs on a worker thread, never on the control thread)."""
        kind = msg["type"]
        sup = self.console.supervisor()
        source = f"{msg.get('source') or 'console'}@{cid}"
        if kind == "take_control":
            old = self.controller
            if old is not None and old != cid and sup is not None:
                sup.pedal(False, f"control taken from {old}")
            self.controller = cid
            self._last_heartbeat = None
            self.notify({"type": "control", "holder": cid})
            return {"type": "control", "holder": cid, "you": True}
        if kind == "release_control":
            if self.controller == cid:
                if sup is not None:
                    sup.pedal(False, source)
                self.controller = None
                self.notify({"type": "control", "holder": None})
            return None
        if kind == "estop":
            if sup is None:
                return {"type": "refused", "reason": "no session is running"}
            sup.emergency_stop(f"{msg.get('source') or 'key:Escape'}@{cid}")
            return {"type": "estop", "ok": True}
        if kind == "input":  # a click on the live image for a gesture that asks for one (controller only)
            if self.controller != cid:
                return {"type": "refused", "reason": "this page does not hold control; take control first"}
            return self.console.input_message(msg, source, self.notify)
        if kind not in ("pedal", "ack", "heartbeat", "abort"):
            return {"type": "refused", "reason": f"unknown message type {kind!r}"}
        if self.controller != cid:
            return {"type": "refused", "reason": "this page does not hold control; take control first"}
        if sup is None:
            return {"type": "refused", "reason": "no session is running"}
        if kind == "heartbeat":
            now = time.monotonic()
            if self._last_heartbeat is not None:
                self.heartbeat_gaps.append(now - self._last_heartbeat)
            self._last_heartbeat = now
            sup.heartbeat(f"websocket:{cid}")
            return None
        if kind == "abort":
            sup.abort(source)
            return None
        if kind == "ack":
            return self.console.acknowledge(str(msg.get("step_id")), str(msg.get("digest")), source)
        pressed = bool(msg.get("pressed"))
        reply = None
        if pressed and msg.get("step_id") and msg.get("digest"):
            if self.console.step_state(str(msg["step_id"])) == "awaiting_ack":
                reply = self.console.acknowledge(str(msg["step_id"]), str(msg["digest"]), source)
        sup.pedal(pressed, source)
        return reply
