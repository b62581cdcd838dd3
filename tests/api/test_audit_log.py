"""Issue 13 part 7 (store and console side): an audit log that cannot silently lose events.

A database that refuses writes (a real SQLite trigger aborting every INSERT into ``events``)
keeps the events queued and retried in order, shows in ``/healthz`` and the state stream, and
interlocks motion (REST 503, websocket refusals, the Supervisor's ``audit_log`` interlock); once it
accepts writes again everything queued is written with unbroken sequence numbers. A database that
is down entirely still lets anyone stop the robot. Sessions a crash left running are marked
``interrupted`` at their last event's time.
"""

from __future__ import annotations

import datetime as dt
import json

from sqlalchemy import create_engine

from server.store import SessionStore, write_atomic
from tests.api.conftest import REVIEWER, wait_for
from tests.api.console_fake import SCENES, TASK

BODY = {"task": TASK, "scene": SCENES[0], "seed": 7}


def _refuse_writes(store: SessionStore) -> None:
    with store.engine.begin() as c:
        c.exec_driver_sql("CREATE TRIGGER refuse_events BEFORE INSERT ON events "
                          "BEGIN SELECT RAISE(ABORT, 'disk quota exceeded'); END")


def _accept_writes(store: SessionStore) -> None:
    with store.engine.begin() as c:
        c.exec_driver_sql("DROP TRIGGER refuse_events")


def _text(ws) -> dict:
    """The next JSON message (camera frames skipped)."""
    while (m := ws.receive()).get("text") is None:
        pass
    return json.loads(m["text"])


def _awaiting(client):
    snap = client.get("/api/v1/live/status").json()["snapshot"] or {}
    return next((s for s in snap.get("steps", []) if s["state"] == "awaiting_ack"), None)


def test_store_retries_in_order_and_reports_health(tmp_path):
    store = SessionStore(tmp_path)
    store.retry_delays = (0.01, 0.05)
    changes = []
    store.add_health_listener(lambda ok, why: changes.append((ok, why)))
    sid = store.create_session(task="retraction", scene="flap-left", seed=1, versions={})
    store.submit_event(sid, kind="plan", t=0.0)
    store.flush()
    _refuse_writes(store)
    for i in range(5):
        store.submit_event(sid, kind="pedal", t=1.0 + i, data={"i": i})
    wait_for(lambda: not store.health()["ok"])
    h = store.health()
    assert "disk quota exceeded" in h["last_error"] and h["pending"] >= 4 and h["retries"] >= 1
    assert changes == [(False, h["last_error"])]
    assert [e["kind"] for e in store.events(sid)] == ["plan"]  # nothing written, nothing lost
    _accept_writes(store)
    store.flush()
    assert store.health()["ok"] and changes[-1] == (True, None)
    evs = store.events(sid)
    assert [e["seq"] for e in evs] == [1, 2, 3, 4, 5, 6] and [e["data"].get("i") for e in evs[1:]] == [0, 1, 2, 3, 4]
    store.close()


def test_closing_while_writes_fail_saves_what_is_unwritten(tmp_path):
    store = SessionStore(tmp_path)
    sid = store.create_session(task="retraction", scene="flap-left", seed=1, versions={})
    _refuse_writes(store)
    store.submit_event(sid, kind="estop", t=2.0, data={"source": "key:Escape"})
    wait_for(lambda: not store.health()["ok"])
    store.close(timeout=0.5)
    dumps = list(tmp_path.glob("unwritten-events-*.jsonl"))
    assert len(dumps) == 1
    rows = [json.loads(line) for line in dumps[0].read_text().splitlines()]
    assert rows[0]["kind"] == "estop" and rows[0]["session_id"] == sid and rows[0]["data"]["source"] == "key:Escape"


def test_motion_is_refused_while_the_audit_log_cannot_be_written(client):
    console = client.app.state.console
    store = console.store
    store.retry_delays = (0.01, 0.05)
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    step = wait_for(lambda: _awaiting(client))
    sup = console.live.supervisor
    store.flush()
    _refuse_writes(store)
    sup.pedal(False, "test")  # its event (the next tick) cannot be written
    wait_for(lambda: not client.get("/healthz").json()["audit_log"]["ok"])
    h = client.get("/healthz").json()
    assert h["status"] == "degraded" and "disk quota exceeded" in h["audit_log"]["last_error"]
    wait_for(lambda: "audit_log" in sup.snapshot().interlocks)  # the Supervisor's interlock (contract name)
    r = client.post(f"/api/v1/sessions/{sid}/acknowledge", json={"step_id": step["id"], "digest": step["digest"]})
    assert r.status_code == 503 and "audit log" in r.json()["detail"]
    with client.websocket_connect("/api/v1/live") as ws:
        ws.send_text(json.dumps({"type": "take_control"}))
        ws.send_text(json.dumps({"type": "ack", "step_id": step["id"], "digest": step["digest"], "session_id": sid}))
        for _ in range(200):
            m = _text(ws)
            if m["type"] == "state":
                assert m["audit"]["ok"] is False and "disk quota" in m["audit"]["reason"]  # the page's banner
            if m["type"] == "refused":
                assert "audit log" in m["reason"]
                break
        assert _awaiting(client)["id"] == "approach" and sup.snapshot().tool["T_cam_tool_estimate"][0][3] == 0.0
        _accept_writes(store)
        wait_for(lambda: client.get("/healthz").json()["audit_log"]["ok"])
        assert "audit_log" not in sup.snapshot().interlocks
        ws.send_text(json.dumps({"type": "ack", "step_id": step["id"], "digest": step["digest"], "session_id": sid}))
        while (m := _text(ws))["type"] not in ("ack", "refused"):
            pass
        assert m["type"] == "ack"
    store.flush()
    seqs = [e["seq"] for e in client.get(f"/api/v1/sessions/{sid}/events").json()["data"]]
    assert seqs == list(range(1, len(seqs) + 1))


def test_emergency_stop_works_with_the_database_down(client):
    console = client.app.state.console
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: _awaiting(client))
    store = console.store
    good = store.engine
    store.engine = create_engine("postgresql+psycopg://nobody@127.0.0.1:1/assent?connect_timeout=1")  # refused
    try:
        assert client.get(f"/api/v1/sessions/{sid}").status_code == 503
        r = client.post(f"/api/v1/sessions/{sid}/emergency-stop", json={}, headers=REVIEWER)
        assert r.status_code == 200 and r.json()["session_id"] == sid
        wait_for(lambda: console.live.supervisor.snapshot().outcome == "emergency_stop")
        with client.websocket_connect("/api/v1/live") as ws:  # a second press over the websocket
            ws.send_text(json.dumps({"type": "estop"}))
            while (m := _text(ws))["type"] not in ("estop", "refused"):
                pass
            assert m["type"] in ("estop", "refused")  # the session may already have ended
    finally:
        store.engine = good
    wait_for(lambda: client.get(f"/api/v1/sessions/{sid}").json()["status"] == "ended")
    assert client.get(f"/api/v1/sessions/{sid}").json()["outcome"] == "emergency_stop"


def test_crash_left_sessions_are_marked_interrupted_at_their_last_event(tmp_path):
    store = SessionStore(tmp_path)
    sid = store.create_session(task="retraction", scene="flap-left", seed=1, versions={})
    done = store.create_session(task="retraction", scene="flap-left", seed=2, versions={})
    for k in ("session_started", "plan", "ack", "pedal", "trace"):
        store.submit_event(sid, kind=k, t=1.0)
    store.end_session(done, outcome="done", metrics={})
    store.flush()
    last = store.events(sid)[-1]
    store._writer = None  # a crash: the process is gone, nothing more is written
    store.engine.dispose()

    again = SessionStore(tmp_path)
    # the dead console's pid: ours (an earlier process that had our pid, as after a restart)
    recovered = again.recover_interrupted()
    assert [r["id"] for r in recovered] == [sid]
    s = again.get_session(sid)
    assert s["status"] == "ended" and s["outcome"] == "interrupted"
    assert dt.datetime.fromisoformat(s["ended_at"]).replace(tzinfo=None) == \
        dt.datetime.fromisoformat(last["wall_time"]).replace(tzinfo=None)
    evs = again.events(sid)
    assert [e["kind"] for e in evs] == ["session_started", "plan", "ack", "pedal", "trace", "session_interrupted"]
    assert evs[-1]["seq"] == 6 and evs[-1]["data"]["last_event_seq"] == 5
    assert again.get_session(done)["outcome"] == "done"
    assert again.recover_interrupted() == []  # idempotent
    again.submit_event(sid, kind="note", t=9.0)  # later events continue the numbering
    again.flush()
    assert again.events(sid)[-1]["seq"] == 7
    again.close()


def test_frames_are_written_atomically(tmp_path):
    p = tmp_path / "frames" / "x.png"
    write_atomic(p, b"old")
    write_atomic(p, b"new" * 1000)
    assert p.read_bytes() == b"new" * 1000
    assert [f.name for f in p.parent.iterdir()] == ["x.png"]  # no temporary file left behind
