"""The live websocket (``/api/v1/live``): control, pedal, heartbeat, and state pushed to the pages.

Who may connect: an authenticated page (session cookie) or script (``Authorization: Bearer``),
from this console's own Origin (:mod:`server.auth` checks the handshake). Reviewers watch and may
press the emergency stop; everything else they send is refused.

Protocol — client → server (JSON text, validated by :data:`server.schemas.WS_MESSAGES`; strict
types, no unknown fields, at most :data:`MAX_MESSAGE_CHARS` characters, flat values only):

``{"type": "take_control"}``, ``{"type": "release_control", "reason"?}``
    One client holds control at a time; the others watch. Control is taken explicitly; taking it
    from another client first releases that client's pedal (the tool stops). Operators only.
    Every page is told: ``{"type": "control", "holder", "from", "reason"}`` (the page that lost
    control reads ``from``); while nobody holds control the state's ``control.vacated`` says why
    (``{"reason", "t", "console"}``: released — with the page's ``reason`` —, or its connection lost).
``{"type": "pedal", "pressed": true|false, "source", "step_id", "digest", "session_id"}``
    The acknowledge/hold key, a USB pedal (a keyboard) or the button. A press while the step the
    page shows (``step_id`` + ``digest``) awaits acknowledgement acknowledges it; presses and
    releases always reach the supervisor's hold-to-run logic. A press needs control and the
    running session's ``session_id``; a **release is never refused** (stopping is always safe).
``{"type": "ack", "step_id", "digest", "source", "session_id"}``
    Acknowledge without holding (the Acknowledge button). Controller only.
``{"type": "heartbeat"}``
    Sent by the page every 100 ms; the controller's reach the supervisor, whose hold-to-run
    stops the tool when they stop arriving (``heartbeat_timeout``).
``{"type": "estop"}``
    Emergency stop, from any connected client (reviewers too), in every state; never refused for
    the session it names — it stops what runs on the robot, and the reply says which session.
``{"type": "abort", "session_id"}``
    Abort the session. Controller only.
``{"type": "input", "kind": "click", "uv": [u, v], "session_id"}``
    A click on the live left image (pixels) while the gesture asks for one. Controller only.
    Answered at once with ``input`` (taken) or ``refused``; the gesture's answer follows to every
    page as ``input_result`` (``result``: ``plan`` with its ``digest``, or ``refused`` with the reason).

A message that *acts* (press, ack, abort, and any message class with ``acts``) must come from the
control holder and name the running session; one naming another session is refused. While the
audit log cannot be written (:meth:`server.store.SessionStore.health`) such messages are refused too.

A refused command is answered with ``{"type": "refused", "reason", "for"}`` and changes nothing;
the connection and control stay. Binary frames, malformed, oversized or nested JSON, non-boolean
``pressed`` and unknown fields are refused the same way.

Server → client: ``welcome`` (client id, role; then the last camera frame, also after a session
ended), ``state`` (~10 Hz: session, snapshot, plan overlay,
control holder, measured control period, audit-log health), ``event`` (every supervisor event but
traces), ``control``, ``audit``, ``refused``, and binary messages: the live left camera image as
JPEG, each new frame as soon as it is rendered (:meth:`Hub._frame_loop`).

Fairness: every client has its own bounded send queue (:class:`Client`: urgent messages first,
then only the latest state and the latest frame) drained by its own sender task, so the broadcast
never waits on a client and a slow client gets fewer frames, not older ones. The event loop that
sends to every page is also the one that reads the controller's release, heartbeats and e-stop,
so it does no per-client work: a tick's state is encoded once (on a worker thread), in two
variants (the holder's and everyone else's), each camera frame is JPEG-encoded once, the holder's
queue is filled first, the others are offered :data:`SEND_SLICE` per loop turn, and the websocket
runs without permessage-deflate (``assent serve``):
deflating each message once per page is what had starved the controller behind 100 watchers. A client that stops
reading loses states and frames; after :data:`MAX_STALL_S` without a completed send it is
disconnected (the controller's connection loss stops the tool). Taking/releasing control and pedal presses are serialised by one
lock (``Hub.control_lock``), so a release can never be lost to a race with a press or a take.

A lost websocket of the controller calls ``supervisor.connection_lost``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from fastapi import WebSocket
from pydantic import ValidationError

from .auth import Principal, principal_of
from .schemas import WS_MESSAGES, acts

if TYPE_CHECKING:
    from .console import Console

log = logging.getLogger(__name__)

#: largest text message accepted (characters); larger ones are refused (the server's own frame
#: limit, ``ws_max_size`` in ``assent serve``, closes the connection above 1 MiB)
MAX_MESSAGE_CHARS = 8192
#: per-client queue of urgent messages (replies, events, control changes)
SEND_QUEUE = 256
#: a client with messages waiting and no successful send for this long (s) is disconnected: it
#: stopped reading (a busy browser tab that merely reads slowly loses states and frames instead)
MAX_STALL_S = 10.0
#: with more live clients than this, the pages that do not hold control get every
#: CROWD_STATE_EVERY-th state (5 Hz at the 10 Hz broadcast) and every CROWD_FRAME_EVERY-th camera
#: frame: on a small CPU a crowd of watchers must not starve the controller's stream
CROWD = 8
CROWD_STATE_EVERY = 2
CROWD_FRAME_EVERY = 5
#: how often the frame loop looks for a new camera frame (s): a frame goes out when it is rendered,
#: not at the next state tick (at the 10 Hz tick a 15 frame/s render reached the pages at ≤ 10/s)
FRAME_POLL_S = 0.02
#: the broadcast offers an event, a state or a frame to this many pages, then lets the event loop
#: poll its sockets before the next ones: 100 pages woken at once were a 15–45 ms burst of sends
#: that the controller's release and heartbeats waited behind
SEND_SLICE = 8
#: longest refusal reason sent back (characters)
MAX_REASON = 300


class Refusal(Exception):
    """A command that was not applied; the message is the reason."""


@dataclass(eq=False)
class Client:
    """One connected page and what is waiting to be sent to it (bounded).

    Three slots, sent in this order: *urgent* messages (replies, events, control changes; a deque
    of at most :data:`SEND_QUEUE`), the latest *state* and the latest camera *frame* — a newer
    state or frame replaces one not yet sent (counted as lost). A client that reads slowly gets
    fewer frames and states, never stale ones, and costs the server no more than it can take.
    """

    id: str
    ws: WebSocket
    principal: Principal | None
    urgent: collections.deque = field(default_factory=collections.deque)
    state: str | None = None
    frame: bytes | None = None
    ready: asyncio.Event = field(default_factory=asyncio.Event)
    dropped: int = 0              # total messages lost (replaced before they were sent, or overflow)
    sent: int = 0
    #: when the client last made progress (a send completed, or nothing was waiting)
    since: float = field(default_factory=time.monotonic)
    overflow: bool = False
    kicked: asyncio.Event = field(default_factory=asyncio.Event)
    sender: asyncio.Task | None = None

    @property
    def role(self) -> str | None:
        return None if self.principal is None else self.principal.role

    def pending(self) -> int:
        return len(self.urgent) + (self.state is not None) + (self.frame is not None)

    def offer(self, item: str | bytes, kind: str = "urgent", now: float | None = None) -> bool:
        """Queue ``item`` without waiting (``kind``: ``urgent``, ``state`` or ``frame``). False when
        the client is not reading: messages have waited :data:`MAX_STALL_S` without one completed
        send, or its urgent queue overflowed."""
        now = time.monotonic() if now is None else now
        if self.pending() == 0:
            self.since = now  # it had caught up
        if kind == "state" or kind == "frame":
            if getattr(self, kind) is not None:
                self.dropped += 1
            setattr(self, kind, item)
        elif len(self.urgent) >= SEND_QUEUE:
            self.dropped += 1
            self.overflow = True
        else:
            self.urgent.append(item)
        self.ready.set()
        return not self.overflow and now - self.since <= MAX_STALL_S

    def _next(self) -> str | bytes | None:
        if self.urgent:
            return self.urgent.popleft()
        for kind in ("state", "frame"):
            item = getattr(self, kind)
            if item is not None:
                setattr(self, kind, None)
                return item
        return None

    async def send_loop(self) -> None:
        while True:
            item = self._next()
            if item is None:
                self.ready.clear()
                await self.ready.wait()
                continue
            if isinstance(item, bytes):
                await self.ws.send_bytes(item)
            else:
                await self.ws.send_text(item)
            self.sent += 1
            self.since = time.monotonic()


#: the longest array a message field may hold (a click's uv has 2)
MAX_ARRAY = 8


def _nesting(text: str) -> int:
    """Deepest nesting of JSON objects/arrays in ``text`` (brackets inside strings ignored), found
    without parsing: a deeply nested message is refused before the parser could recurse on it."""
    depth = deepest = 0
    in_str = esc = False
    for ch in text:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > 2:
                    return deepest
        elif ch in "]}":
            depth -= 1
    return deepest


def _clip(text: str, n: int = MAX_REASON) -> str:
    text = str(text)
    return text if len(text) <= n else text[: n - 1] + "…"


class Hub:
    """Connected pages, the control holder, and the broadcast loop."""

    def __init__(self, console: "Console", *, rate_hz: float = 10.0):
        self.console = console
        self.clients: dict[str, Client] = {}
        self.controller: str | None = None
        #: the login (cookie session or bearer role) of the control holder: REST requests from
        #: that login count as the holder's (server.routers.api lease check)
        self.controller_login: str | None = None
        self.rate_hz = rate_hz
        self.max_clients = 256
        #: serialises take/release control and pedal presses/releases (see module docstring)
        self.control_lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: asyncio.Queue | None = None
        self._task: asyncio.Task | None = None
        self._frame_task: asyncio.Task | None = None
        self._frames_sent = 0
        self._stopping = False
        self._tick = 0
        self._last_frame: Any = None          # the live frame sent last (the supervisor's object)
        self._last_heartbeat: float | None = None
        self._interlocked_sup: Any = None
        #: gaps (s) between the controller's heartbeats as they reached the server
        self.heartbeat_gaps: collections.deque[float] = collections.deque(maxlen=600)
        #: clients disconnected for not reading (count)
        self.kicked = 0
        #: why nobody holds control, while nobody does: ``{"reason", "t", "console"}`` (wall time, s)
        self.vacated: dict | None = None
        #: the last camera frame sent (JPEG): a page that connects gets it at once
        self._last_jpeg: bytes | None = None

    # ------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stopping = False
        self._queue = asyncio.Queue()
        self._task = asyncio.create_task(self._broadcast_loop())
        self._frame_task = asyncio.create_task(self._frame_loop())

    async def stop(self) -> None:
        # Python 3.11's asyncio.wait_for can swallow a cancellation that arrives as its queue get
        # completes (gh-86296): the loop would run on and shutdown would wait for ever. So the loop
        # also checks a flag, and shutdown waits for it a bounded time.
        self._stopping = True
        tasks = {t for t in (self._task, self._frame_task) if t is not None}
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=5.0)
        for c in list(self.clients.values()):
            c.kicked.set()

    def forget_frame(self) -> None:
        """A new session: the last camera frame (sent to a page when it connects) is the old one's."""
        self._last_jpeg = None

    def notify(self, msg: dict) -> None:
        """Thread-safe: queue a message for every page."""
        loop, q = self._loop, self._queue
        if loop is None or q is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # loop closing
            loop.call_soon_threadsafe(q.put_nowait, msg)

    # ------------------------------------------------------------ audit log health
    def audit_health_changed(self, ok: bool, reason: str | None) -> None:
        """Store health listener (writer thread): interlock the robot while events cannot be
        written, lift it when they can; tell the pages."""
        self._apply_audit_interlock(ok, reason)
        self.notify({"type": "audit", "ok": ok, "reason": None if ok else _clip(reason or "")})

    def _apply_audit_interlock(self, ok: bool, reason: str | None) -> None:
        sup = self.console.supervisor()
        setter = getattr(sup, "set_interlock", None)
        if setter is None:
            return
        try:
            setter("audit_log", None if ok else f"the audit log cannot be written: {reason}")
            self._interlocked_sup = None if ok else sup
        except Exception:
            log.exception("set_interlock failed")

    def audit_refusal(self) -> str | None:
        h = self.console.store.health()
        if h["ok"]:
            return None
        return _clip(f"the audit log cannot be written ({h['last_error']}); nothing moves until it can "
                     "(the emergency stop still works)")

    # ------------------------------------------------------------ control lease
    def control_info(self, cid: str | None) -> dict:
        return self._control_info(cid is not None and cid == self.controller)

    def _control_info(self, you: bool) -> dict:
        gaps = list(self.heartbeat_gaps)
        return {"holder": self.controller, "you": you,
                "holder_who": self._who(self.controller), "vacated": self.vacated if self.controller is None else None,
                "clients": len(self.clients),
                "heartbeat_gap_ms_max": round(1e3 * max(gaps), 1) if gaps else None}

    def _who(self, cid: str | None) -> str | None:
        c = self.clients.get(cid) if cid is not None else None
        return c.principal.describe() if c is not None and c.principal is not None else None

    def lease_refusal(self, principal: Principal | None) -> str | None:
        """Why a REST action of ``principal`` must be refused while a page holds control, or None."""
        holder = self.controller
        if holder is None:
            return None
        if principal is not None and principal.login == self.controller_login:
            return None
        c = self.clients.get(holder)
        who = c.principal.describe() if c is not None and c.principal is not None else "a console"
        return (f"control is held by console {holder} ({who}); take control on that page, or wait "
                "until it releases control — nothing was changed")

    # ------------------------------------------------------------ sending
    def _offer(self, c: Client, item: str | bytes, kind: str = "urgent") -> None:
        if not c.offer(item, kind) and not c.kicked.is_set():
            log.warning("live websocket %s stopped reading (nothing sent for %.0f s, %d messages lost): "
                        "disconnecting it", c.id, MAX_STALL_S, c.dropped)
            self.kicked += 1
            c.kicked.set()

    def _state_texts(self, base: str) -> tuple[str, str]:
        """The state message for the control holder and for every other page: the shared part
        serialised once per tick, the two control views added (nothing is encoded per client)."""
        def text(you: bool) -> str:
            return base[:-1] + ', "control": ' + json.dumps(self._control_info(you)) + "}"

        return text(True), text(False)

    def _encode_state(self) -> str:
        """The shared part of this tick's state message (on a worker thread: off the event loop)."""
        return json.dumps({"type": "state", **self.console.live_state(), "audit": self.audit_view()})

    def _by_priority(self) -> list[Client]:
        """Every client, the control holder first: its sender task is woken first."""
        cs = list(self.clients.values())
        holder = self.clients.get(self.controller) if self.controller is not None else None
        if holder is not None:
            cs.remove(holder)
            cs.insert(0, holder)
        return cs

    async def _broadcast_loop(self) -> None:
        period = 1.0 / self.rate_hz
        assert self._queue is not None and self._loop is not None
        deadline = self._loop.time()
        while not self._stopping:
            try:
                # a fixed rate: the next state is due one period after the last one was due (not
                # after it was sent), so the time spent building and sending does not add up
                deadline += period
                if deadline < self._loop.time() - period:
                    deadline = self._loop.time() + period  # fell behind (a stall): start again from now
                while True:  # events first, as they come
                    timeout = deadline - self._loop.time()
                    if timeout <= 0:
                        break
                    try:
                        msg = await asyncio.wait_for(self._queue.get(), timeout)
                    except asyncio.TimeoutError:
                        break
                    text = json.dumps(msg)
                    await self._offer_sliced([(c, text) for c in self._by_priority()], "urgent")
                self._keep_audit_interlock()
                if not self.clients:
                    continue
                self._tick += 1
                crowd = len(self.clients) > CROWD
                # encoded once per tick, on a worker thread (the event loop only queues the result)
                base = await asyncio.to_thread(self._encode_state)
                mine, theirs = self._state_texts(base)
                await self._offer_sliced([(c, mine if c.id == self.controller else theirs)
                                          for c in self._by_priority() if c.id == self.controller
                                          or not crowd or self._tick % CROWD_STATE_EVERY == 0], "state")
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("broadcast loop")
                await asyncio.sleep(period)

    async def _frame_loop(self) -> None:
        """Each new camera frame to the pages as soon as the supervisor has rendered it: looked for
        every :data:`FRAME_POLL_S` (a comparison on the loop), JPEG-encoded once, on a worker
        thread (cv2 releases the GIL)."""
        while not self._stopping:
            try:
                await asyncio.sleep(FRAME_POLL_S)
                if not self.clients:
                    continue
                frame = self.console.live_frame()
                if frame is None or frame is self._last_frame:   # (the object, not its id: ids are reused)
                    continue
                data = await asyncio.to_thread(self.console.encode_jpeg, frame)
                self._last_frame, self._last_jpeg = frame, data
                self._frames_sent += 1
                crowd = len(self.clients) > CROWD
                await self._offer_sliced([(c, data) for c in self._by_priority() if not crowd
                                          or c.id == self.controller or self._frames_sent % CROWD_FRAME_EVERY == 0],
                                         "frame")
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("frame loop")
                await asyncio.sleep(1.0)

    async def _offer_sliced(self, items: list[tuple[Client, str | bytes]], kind: str) -> None:
        """Offer each page its item, :data:`SEND_SLICE` pages per event-loop turn (the holder, first
        in ``items``, in the first): the loop reads the sockets between slices."""
        for i in range(0, len(items), SEND_SLICE):
            if i:
                await asyncio.sleep(0)
            for c, item in items[i:i + SEND_SLICE]:
                if c.id in self.clients:
                    self._offer(c, item, kind)

    def audit_view(self) -> dict:
        h = self.console.store.health()
        return {"ok": h["ok"], "reason": None if h["ok"] else _clip(h["last_error"] or ""),
                "pending": h["pending"]}

    def _keep_audit_interlock(self) -> None:
        """A session started while the audit log fails gets the interlock too."""
        h = self.console.store.health()
        sup = self.console.supervisor()
        if not h["ok"] and sup is not None and sup is not self._interlocked_sup:
            self._apply_audit_interlock(False, h["last_error"])

    # ------------------------------------------------------------ one page
    async def serve(self, ws: WebSocket) -> None:
        principal = principal_of(ws)
        if principal is None:  # the middleware refuses these; defence in depth
            await ws.close(code=1008, reason="authentication required")
            return
        if len(self.clients) >= self.max_clients:
            await ws.close(code=1013, reason="too many live clients")
            return
        await ws.accept()
        c = Client(id=uuid.uuid4().hex[:8], ws=ws, principal=principal)
        self.clients[c.id] = c
        c.sender = asyncio.create_task(c.send_loop())
        self._offer(c, json.dumps({"type": "welcome", "client_id": c.id, "role": principal.role,
                                   "control": self.control_info(c.id)}))
        if self._last_jpeg is not None and self.console.live is not None:
            self._offer(c, self._last_jpeg, "frame")  # the current image at once, also after a session ended
        kicked = asyncio.ensure_future(c.kicked.wait())
        recv: asyncio.Future = asyncio.ensure_future(ws.receive())
        closed_by_page = False  # close code 1001 "going away": the browser closed or left the page
        try:
            while True:
                done, _ = await asyncio.wait({recv, kicked, c.sender}, return_when=asyncio.FIRST_COMPLETED)
                if kicked in done or c.sender in done:
                    break
                m = recv.result()
                if m["type"] == "websocket.disconnect":
                    closed_by_page = m.get("code") == 1001
                    break
                reply = await self._receive(c, m)
                if reply is not None:
                    self._offer(c, json.dumps(reply))
                recv = asyncio.ensure_future(ws.receive())
        except Exception:  # a page going away is normal; anything else is logged
            log.exception("live websocket %s", c.id)
        finally:
            for t in (recv, kicked, c.sender):
                t.cancel()
            # the sender must have stopped before the close frame is written (one writer at a time)
            with contextlib.suppress(asyncio.CancelledError, asyncio.TimeoutError, Exception):
                await asyncio.wait_for(asyncio.shield(c.sender), 1.0)
            self.clients.pop(c.id, None)
            self._drop_control(c.id, closed_by_page)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(ws.close(code=1008 if c.kicked.is_set() else 1000,
                                                reason="not reading" if c.kicked.is_set() else ""), 1.0)

    def _drop_control(self, cid: str, closed_by_page: bool) -> None:
        """The controller's websocket ended: control is vacant and the step halts. The reason says
        the page was closed when its browser said so (close code 1001, "going away", also when the
        page's own last message never left it), else that the connection was lost (a browser that
        tears a page down before its close frame leaves reads so too)."""
        with self.control_lock:
            if self.controller != cid:
                return
            self.controller = self.controller_login = None
            what = "page was closed" if closed_by_page else "page's connection was lost"
            self.vacated = {"reason": f"the controlling {what} (console {cid})",
                            "t": time.time(), "console": cid}
            sup = self.console.supervisor()
            if sup is not None:
                sup.connection_lost(f"websocket:{cid}")
        self.notify({"type": "control", "holder": None, "reason": self.vacated["reason"], "from": cid})

    async def _receive(self, c: Client, m: dict) -> dict | None:
        """Validate one websocket message and apply it; every refusal is a ``refused`` reply."""
        if m.get("bytes") is not None:
            return {"type": "refused", "reason": "binary messages are not accepted; send JSON text"}
        text = m.get("text") or ""
        if len(text) > MAX_MESSAGE_CHARS:
            return {"type": "refused", "reason": f"message of {len(text)} characters refused "
                                                 f"(at most {MAX_MESSAGE_CHARS})"}
        try:
            msg = self.validate(text)
        except Refusal as e:
            return {"type": "refused", "reason": _clip(str(e))}
        kind = msg["type"]
        try:
            if kind == "estop":  # never waits on anything: applied on the event loop at once
                return self.estop(c, msg)
            if kind == "heartbeat":
                return self.handle(c.id, msg)
            if kind == "pedal" and not msg["pressed"]:
                # a release is applied on the event loop at once (its critical section is a queue
                # append): no hop through the thread pool, which a loaded machine delays
                return self.dispatch(c.id, msg)
            return await asyncio.to_thread(self.dispatch, c.id, msg)
        except Refusal as e:
            return {"type": "refused", "reason": _clip(str(e)), "for": kind}

    @staticmethod
    def validate(text: str) -> dict:
        """Parse and check one message: a flat JSON object of a known ``type`` with exactly its fields
        (a field may be a short array of numbers or strings, e.g. a click's ``uv``; nothing deeper)."""
        if _nesting(text) > 2:
            raise Refusal("malformed message: nested objects and arrays are not accepted")
        try:
            raw = json.loads(text)
        except (ValueError, RecursionError) as e:
            raise Refusal(f"malformed message: not JSON ({_clip(str(e), 80)})") from None
        if not isinstance(raw, dict) or not isinstance(raw.get("type"), str):
            raise Refusal("malformed message: a message is a JSON object with a string 'type'")
        if any(isinstance(v, dict) or (isinstance(v, list) and (len(v) > MAX_ARRAY or any(
                isinstance(x, (dict, list)) for x in v))) for v in raw.values()):
            raise Refusal("malformed message: nested objects and arrays are not accepted "
                          f"(a field may be a flat array of at most {MAX_ARRAY} values)")
        model = WS_MESSAGES.get(raw["type"])
        if model is None:
            raise Refusal(f"unknown message type {_clip(raw['type'], 40)!r}; known: {', '.join(WS_MESSAGES)}")
        try:
            parsed = model.model_validate(raw)
        except ValidationError as e:
            errs = "; ".join(f"{'.'.join(str(x) for x in err['loc']) or 'message'}: {err['msg']}"
                             for err in e.errors()[:5])
            raise Refusal(f"malformed {raw['type']!r} message: {errs}") from None
        out = parsed.model_dump()
        out["_acts"] = acts(parsed)
        out["_reviewer"] = parsed.reviewer
        return out

    # ------------------------------------------------------------ commands
    def estop(self, c: Client, msg: dict) -> dict:
        sup = self.console.supervisor()
        if sup is None:
            return {"type": "refused", "reason": "no session is running: the robot is not moving", "for": "estop"}
        sup.emergency_stop(f"{msg.get('source') or 'key:Escape'}@{c.id}")
        live = self.console.live
        return {"type": "estop", "ok": True, "session_id": live.session_id if live is not None else None}

    def dispatch(self, cid: str, msg: dict) -> dict | None:
        """The generic checks (role, control, session, audit log) and then :meth:`handle`, under
        the control lock (runs on a worker thread, never on the control thread)."""
        c = self.clients.get(cid)
        principal = c.principal if c is not None else None
        kind = msg["type"]
        if principal is None or (not principal.operator and not msg.get("_reviewer")):
            raise Refusal("reviewers may watch and press the emergency stop; nothing else")
        with self.control_lock:
            if msg.get("_acts"):
                if self.controller != cid:
                    raise Refusal("this page does not hold control; take control first")
                live = self.console.live
                running = live.session_id if live is not None and live.running else None
                if running is None:
                    raise Refusal("no session is running; nothing was changed")
                if msg.get("session_id") is None:
                    raise Refusal(f"a {kind!r} message must name the session it acts on (session_id)")
                if msg["session_id"] != running:
                    raise Refusal(f"this message is for session {msg['session_id']}, but session {running} "
                                  "is running; nothing was changed")
                why = self.audit_refusal()
                if why is not None:
                    raise Refusal(why)
            return self.handle(cid, msg)

    def handle(self, cid: str, msg: dict) -> dict | None:
        """Apply one validated client command (generic checks done by :meth:`dispatch`)."""
        kind = msg["type"]
        sup = self.console.supervisor()
        source = f"{msg.get('source') or 'console'}@{cid}"
        if kind == "take_control":
            old = self.controller
            if old is not None and old != cid and sup is not None:
                sup.pedal(False, f"control taken from {old}")
            c = self.clients.get(cid)
            self.controller = cid
            self.controller_login = c.principal.login if c is not None and c.principal is not None else None
            self.vacated = None
            self._last_heartbeat = None
            taken = old is not None and old != cid
            self.notify({"type": "control", "holder": cid, "from": old if taken else None,
                         "reason": f"console {cid} ({self._who(cid) or 'a console'}) took control from console {old}"
                         if taken else f"console {cid} took control"})
            return {"type": "control", "holder": cid, "you": True}
        if kind == "release_control":
            if self.controller == cid:
                if sup is not None:
                    sup.pedal(False, source)
                self.controller = self.controller_login = None
                why = f"console {cid} released control"
                if msg.get("reason"):
                    why += f" ({msg['reason']})"
                self.vacated = {"reason": why, "t": time.time(), "console": cid}
                self.notify({"type": "control", "holder": None, "reason": why, "from": cid})
            return None
        if kind == "input":  # a click on the live image for a gesture that asks for one
            reply = self.console.input_message(msg, source, self.notify)
            if reply.get("type") == "refused":
                raise Refusal(reply["reason"])
            return reply
        if kind == "heartbeat":
            if self.controller != cid or sup is None:
                return None  # a watcher's heartbeat means nothing; not worth a refusal per 100 ms
            now = time.monotonic()
            if self._last_heartbeat is not None:
                self.heartbeat_gaps.append(now - self._last_heartbeat)
            self._last_heartbeat = now
            sup.heartbeat(f"websocket:{cid}")
            return None
        if kind == "pedal" and not msg["pressed"]:
            # a release is never refused: applied whenever this page holds control
            if self.controller == cid and sup is not None:
                sup.pedal(False, source)
            return None
        if sup is None:
            raise Refusal("no session is running; nothing was changed")
        if kind == "abort":
            sup.abort(source)
            return None
        if kind == "ack":
            return self._acknowledge(msg["step_id"], msg["digest"], source)
        if kind == "pedal":
            reply = None
            if msg.get("step_id") and msg.get("digest"):
                if self.console.step_state(msg["step_id"]) == "awaiting_ack":
                    reply = self._acknowledge(msg["step_id"], msg["digest"], source)
            sup.pedal(True, source)
            return reply
        raise Refusal(f"message type {kind!r} is not handled")

    def _acknowledge(self, step_id: str, digest: str, source: str) -> dict:
        from .console import Refused

        try:
            return self.console.acknowledge(step_id, digest, source)
        except Refused as e:
            raise Refusal(str(e)) from None
