"""Issue 13 parts 3–4: the control lease over REST, messages naming their session, and a live
channel one client cannot break (refusals keep the connection and control, bad frames, bounded
send queues, the one control lock)."""

from __future__ import annotations

import asyncio
import json
import random
import socket
import sys
import threading
import time
from dataclasses import dataclass

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.auth import Principal
from server.hub import MAX_STALL_S, SEND_QUEUE, SEND_SLICE, Client, Hub, Refusal
from server.main import listen_socket
from server.routers import api
from tests.api.conftest import OPERATOR, OPERATOR_TOKEN, REVIEWER, fake_settings, wait_for
from tests.api.console_fake import SCENES, TASK

BODY = {"task": TASK, "scene": SCENES[0], "seed": 7}
ORIGIN = {"Origin": "http://testserver"}


def recv(ws, pred, limit=400):
    for _ in range(limit):
        m = ws.receive()
        if m.get("text") is None:
            continue
        msg = json.loads(m["text"])
        if pred(msg):
            return msg
    raise AssertionError("message not received")


def steps(client):
    snap = client.get("/api/v1/live/status").json()["snapshot"] or {}
    return {s["id"]: s for s in snap.get("steps", [])}


def awaiting(client, step_id):
    s = steps(client).get(step_id)
    return s if s is not None and s["state"] == "awaiting_ack" else None


@pytest.fixture
def page(client):
    """A signed-in browser page (cookie + Origin) sharing the app of ``client`` (a bearer script)."""
    c = TestClient(client.app, headers=ORIGIN)
    assert c.get(f"/?token={OPERATOR_TOKEN}").status_code == 200
    return c


def test_rest_obeys_the_control_lease(client, page):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    step = wait_for(lambda: awaiting(client, "approach"))
    with page.websocket_connect("/api/v1/live") as ws:
        cid = recv(ws, lambda m: m["type"] == "welcome")["client_id"]
        ws.send_text(json.dumps({"type": "take_control"}))
        recv(ws, lambda m: m["type"] == "control" and m.get("you"))
        ack = {"step_id": "approach", "digest": step["digest"]}
        actions = [(f"/api/v1/sessions/{sid}/acknowledge", ack), (f"/api/v1/sessions/{sid}/abort", {}),
                   ("/api/v1/sessions", BODY)]
        if any(getattr(r, "path", "").endswith("/click") for r in api.router.routes):  # the platform's click
            actions.append((f"/api/v1/sessions/{sid}/click", {"u": 3, "v": 4}))
        for path, body in actions:
            r = client.post(path, json=body)  # the bearer script is not the page holding control
            assert r.status_code == 409, (path, r.status_code)
            assert cid in r.json()["detail"] and "control" in r.json()["detail"]
        assert steps(client)["approach"]["state"] == "awaiting_ack" and client.app.state.console.live.session_id == sid
        # the page's own REST request (same login) is the holder's
        r = page.post(f"/api/v1/sessions/{sid}/acknowledge", json=ack)
        assert r.status_code == 200, r.text
        # e-stop always works, for anyone authenticated
        r = client.post(f"/api/v1/sessions/{sid}/emergency-stop", json={}, headers=REVIEWER)
        assert r.status_code == 200
    wait_for(lambda: client.get(f"/api/v1/sessions/{sid}").json()["outcome"] == "emergency_stop")
    assert client.app.state.console.hub.controller is None  # the page left: nobody holds control
    assert client.post("/api/v1/sessions", json=BODY).status_code == 201


def test_messages_must_name_the_running_session(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    step = wait_for(lambda: awaiting(client, "approach"))
    with client.websocket_connect("/api/v1/live") as ws:
        ws.send_text(json.dumps({"type": "take_control"}))
        recv(ws, lambda m: m["type"] == "control" and m.get("you"))
        ack = {"type": "ack", "step_id": "approach", "digest": step["digest"]}
        ws.send_text(json.dumps(ack))  # no session id
        assert "session_id" in recv(ws, lambda m: m["type"] == "refused")["reason"]
        ws.send_text(json.dumps({**ack, "session_id": "0123456789ab"}))  # another session
        r = recv(ws, lambda m: m["type"] == "refused")
        assert "0123456789ab" in r["reason"] and sid in r["reason"]
        ws.send_text(json.dumps({"type": "pedal", "pressed": True, "session_id": "0123456789ab"}))
        recv(ws, lambda m: m["type"] == "refused")
        assert steps(client)["approach"]["state"] == "awaiting_ack"
        assert not client.app.state.console.live.supervisor.snapshot().pedal_held
        # the same connection still holds control and acknowledges the right session
        ws.send_text(json.dumps({**ack, "session_id": sid}))
        assert recv(ws, lambda m: m["type"] in ("ack", "refused"))["type"] == "ack"
        # e-stop naming a stale session still stops the running one
        ws.send_text(json.dumps({"type": "estop", "session_id": "0123456789ab"}))
        assert recv(ws, lambda m: m["type"] == "estop")["session_id"] == sid
    wait_for(lambda: client.get(f"/api/v1/sessions/{sid}").json()["outcome"] == "emergency_stop")


BAD_FRAMES = [
    (b"\x00\x01binary", "binary"),
    ("not json", "not JSON"),
    ("[1, 2]", "JSON object"),
    ("[" * 5000 + "]" * 5000, "characters"),               # deeply nested and oversized
    ("[" * 2000 + "]" * 2000, "nested"),                     # deeply nested, within the size limit
    ('{"type": "heartbeat", "x": "[[[{{"}', "x"),              # brackets inside a string are not nesting
    (json.dumps({"type": "pedal", "pressed": {"a": [1]}}), "nested"),
    (json.dumps({"type": "pedal", "pressed": "true"}), "pressed"),
    (json.dumps({"type": "pedal", "pressed": 1}), "pressed"),
    (json.dumps({"type": "pedal", "pressed": None}), "pressed"),
    (json.dumps({"type": "pedal", "pressed": True, "speed": 9}), "speed"),
    (json.dumps({"type": "ack", "step_id": "approach", "digest": "x" * 5000}), "digest"),
    (json.dumps({"type": "ack", "step_id": "ap\u0000proach", "digest": "ab"}), "step_id"),
    (json.dumps({"type": "take_control", "as": "someone"}), "as"),
    (json.dumps({"type": "x" * 7000}), "unknown message type"),
    (json.dumps({"type": "pedal", "pressed": True, "source": "s" * 65}), "source"),
    (json.dumps({"kind": "pedal"}), "type"),
    ("{" + '"type": "heartbeat", ' * 300 + '"z": 1}', "z"),
]


def test_bad_frames_are_refused_and_the_connection_and_control_stay(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    step = wait_for(lambda: awaiting(client, "approach"))
    hub = client.app.state.console.hub
    with client.websocket_connect("/api/v1/live") as ws:
        cid = recv(ws, lambda m: m["type"] == "welcome")["client_id"]
        ws.send_text(json.dumps({"type": "take_control"}))
        recv(ws, lambda m: m["type"] == "control" and m.get("you"))
        for frame, why in BAD_FRAMES:
            ws.send_bytes(frame) if isinstance(frame, bytes) else ws.send_text(frame)
            r = recv(ws, lambda m: m["type"] == "refused")
            assert why.lower() in r["reason"].lower(), (str(frame)[:40], r["reason"])
            assert len(r["reason"]) <= 300  # no echo of the input
            assert hub.controller == cid
        # a refused acknowledgement (wrong digest) keeps the connection and control too
        ws.send_text(json.dumps({"type": "ack", "step_id": "approach", "digest": "0ld0ld", "session_id": sid}))
        assert "digest" in recv(ws, lambda m: m["type"] == "refused")["reason"]
        assert hub.controller == cid and steps(client)["approach"]["state"] == "awaiting_ack"
        ws.send_text(json.dumps({"type": "ack", "step_id": "approach", "digest": step["digest"], "session_id": sid}))
        assert recv(ws, lambda m: m["type"] in ("ack", "refused"))["type"] == "ack"


# ----------------------------------------------------------------------------- send queues
def test_a_client_that_stops_reading_loses_frames_then_is_disconnected():
    async def go():
        c = Client(id="slow", ws=None, principal=None)  # no sender: nothing is ever read
        t0 = c.since
        # 10 states and 10 frames a second for 12 s
        kept = [all([c.offer(f"state {i}", "state", now=t0 + i / 10), c.offer(b"jpeg %d" % i, "frame", now=t0 + i / 10)])
                for i in range(120)]
        return c, kept

    c, kept = asyncio.run(go())
    assert c.pending() == 2  # bounded: one state and one frame wait, never a backlog
    assert c.dropped == 2 * 119 and c.state == "state 119" and c.frame == b"jpeg 119"  # the newest, not stale ones
    n = int(MAX_STALL_S * 10)
    assert all(kept[: n + 1]) and not any(kept[n + 2:])  # then: disconnect it

    async def urgent():
        c = Client(id="slow", ws=None, principal=None)
        return c, [c.offer(f"event {i}") for i in range(SEND_QUEUE + 1)]

    c, kept = asyncio.run(urgent())
    assert all(kept[:SEND_QUEUE]) and not kept[SEND_QUEUE] and len(c.urgent) == SEND_QUEUE


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def served(tmp_path):
    """The console app under a real uvicorn server in a thread (real sockets, real back-pressure)."""
    import uvicorn

    app = create_app(fake_settings(tmp_path))
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", ws="websockets"))
    # as assent serve listens (a fixed send buffer), smaller so that the fake's small state messages
    # fill it within a second
    sock = listen_socket("127.0.0.1", port, send_buffer=8192)
    th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    wait_for(lambda: server.started)
    yield app, port
    server.should_exit = True
    th.join(15)


def _never_reading_socket(port: int) -> socket.socket:
    """A websocket handshake, then never a read (a tab frozen by a debugger, a stuck proxy)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall((f"GET /api/v1/live HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
               f"Authorization: Bearer {OPERATOR_TOKEN}\r\n\r\n").encode())
    return s


def test_a_stuck_client_never_delays_the_others(served):
    from websockets.sync.client import connect

    app, port = served
    hub = app.state.console.hub
    import httpx

    httpx.post(f"http://127.0.0.1:{port}/api/v1/sessions", json=BODY, headers=OPERATOR, timeout=10)
    stuck = _never_reading_socket(port)
    wait_for(lambda: len(hub.clients) == 1)
    gaps = []
    with connect(f"ws://127.0.0.1:{port}/api/v1/live", additional_headers=OPERATOR) as ws:
        last = None
        t_end = time.monotonic() + MAX_STALL_S + 15
        while time.monotonic() < t_end and hub.kicked == 0:
            m = ws.recv(timeout=5)
            if isinstance(m, str) and json.loads(m)["type"] == "state":
                now = time.monotonic()
                if last is not None:
                    gaps.append(now - last)
                last = now
        assert hub.kicked == 1, "the client that never reads was not disconnected"
        for _ in range(5):  # the reading client goes on
            while not (isinstance(m := ws.recv(timeout=5), str) and json.loads(m)["type"] == "state"):
                pass
    stuck.close()
    assert len(gaps) >= 5 and max(gaps) < 0.5, gaps


# ----------------------------------------------------------------------------- the control lock
class RecordingSupervisor:
    """Records every pedal command with who held control when it was applied."""

    def __init__(self, hub: Hub):
        self.hub, self.log, self.held = hub, [], False
        self.lock = threading.Lock()

    def pedal(self, pressed, source):
        with self.lock:
            self.log.append((bool(pressed), source, self.hub.controller))
            self.held = bool(pressed)

    def heartbeat(self, source):
        pass

    def connection_lost(self, source):
        self.pedal(False, source)

    def snapshot(self):
        return None


@dataclass
class _Live:
    session_id: str = "0123456789ab"
    running: bool = True


class _Store:
    def health(self):
        return {"ok": True, "last_error": None, "pending": 0}


class _Console:
    def __init__(self):
        self.store = _Store()
        self.hub = Hub(self)
        self.sup = RecordingSupervisor(self.hub)
        self.live = _Live()

    def supervisor(self, session_id=None):
        return self.sup

    def step_state(self, step_id):
        return None


def test_take_release_and_presses_are_serialised_many_times():
    """Two operators' pages race take-control / press / release; after each round, whoever holds
    control last released: the pedal must be up, and no press was applied for a page not holding control."""
    rng = random.Random(13)
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: races show (without the lock this fails)
    try:
        _race_rounds(rng, 150)
    finally:
        sys.setswitchinterval(interval)


def _race_rounds(rng, n):
    for _ in range(n):
        con = _Console()
        hub = con.hub
        for cid in ("a", "b"):
            hub.clients[cid] = Client(id=cid, ws=None, principal=Principal("operator", "cookie", "cookie:" + cid))
        barrier = threading.Barrier(2)

        def page(cid, seed):
            r = random.Random(seed)
            barrier.wait()
            for _ in range(12):
                for msg in ({"type": "take_control"},
                            {"type": "pedal", "pressed": True, "session_id": "0123456789ab", "_acts": True},
                            {"type": "pedal", "pressed": False}):
                    try:
                        hub.dispatch(cid, msg)
                    except Refusal:
                        pass
                    if r.random() < 0.3:
                        time.sleep(0)
            hub.dispatch(cid, {"type": "pedal", "pressed": False})

        ts = [threading.Thread(target=page, args=(cid, rng.random())) for cid in ("a", "b")]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        holder = hub.controller
        last_holder_cmds = [p for p, src, ctl in con.sup.log if src.endswith("@" + holder)]
        assert last_holder_cmds[-1] is False
        assert con.sup.held is False or con.sup.log[-1][2] != holder, con.sup.log[-5:]
        for pressed, src, ctl in con.sup.log:
            if pressed:
                assert src.endswith("@" + ctl), f"a press by {src} applied while {ctl} held control"


def test_the_broadcast_lets_the_loop_read_between_slices_of_pages():
    """A state for 40 pages is offered SEND_SLICE pages per event-loop turn, the controller in the
    first: what the loop reads meanwhile (the controller's release) waits for one slice, not 40 sends."""
    async def go():
        con = _Console()
        hub = con.hub
        for i in range(40):
            hub.clients[f"c{i}"] = Client(id=f"c{i}", ws=None, principal=None)
        hub.controller = "c39"
        seen = []

        async def probe():            # another callback of the loop: how many pages got the state before it ran
            while not seen or seen[-1] < 40:
                seen.append(sum(c.state is not None for c in hub.clients.values()))
                if hub.clients["c39"].state is None:
                    seen.append(-1)
                await asyncio.sleep(0)

        task = asyncio.create_task(probe())
        await hub._offer_sliced([(c, "state") for c in hub._by_priority()], "state")
        await task
        return seen

    seen = asyncio.run(go())
    assert 0 < seen[0] <= SEND_SLICE and -1 not in seen      # the first slice, with the controller
    assert seen[-1] == 40 and len(seen) >= 40 // SEND_SLICE


def test_a_vacancy_says_whether_the_page_closed_or_its_connection_was_lost(client, page):
    """Close code 1001 ("going away", what a browser sends for a closed page, even when the page's
    own last message never left it) reads "page was closed"; any other end, "connection was lost"."""
    hub = client.app.state.console.hub
    for code, words in ((1001, "page was closed"), (1011, "connection was lost")):
        with page.websocket_connect("/api/v1/live") as ws:
            cid = recv(ws, lambda m: m["type"] == "welcome")["client_id"]
            ws.send_text(json.dumps({"type": "take_control"}))
            recv(ws, lambda m: m["type"] == "control" and m.get("you"))
            ws.close(code)
        wait_for(lambda: hub.controller is None and (hub.vacated or {}).get("console") == cid)
        assert words in hub.vacated["reason"] and cid in hub.vacated["reason"], hub.vacated
