"""The session store on PostgreSQL through a database URL (design notes, Sessions).

A throwaway PostgreSQL server (Debian's ``postgresql`` package, which ``make test`` installs) is
started for this module: ``initdb`` into a temporary directory, ``pg_ctl start`` on a free
loopback port, one database ``assent``. The API is then built on its URL with the same fake
supervisor as the SQLite API tests.
"""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import inspect, text

from server.app import create_app
from server.store import SessionStore, StoreError
from tests.api.conftest import OPERATOR, fake_settings, wait_for

BODY = {"task": "reach", "scene": "reach-a", "seed": 7}


def _pg_bin() -> Path:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not found or not (Path(found[-1]).parent / "pg_ctl").is_file():
        pytest.fail("PostgreSQL server binaries (initdb, pg_ctl) not found under /usr/lib/postgresql/*/bin/: "
                    "`make test` installs postgresql (Debian's package; as root: apt-get install postgresql)", pytrace=False)
    return Path(found[-1]).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _as_postgres(*cmd: str) -> list[str]:
    """initdb refuses to run as root: run the server's tools as the ``postgres`` system user."""
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else list(cmd)


@pytest.fixture(scope="module")
def pg_url():
    bindir = _pg_bin()
    root = Path(tempfile.mkdtemp(prefix="assent-pg-"))
    if os.geteuid() == 0:
        shutil.chown(root, "postgres", "postgres")
    pgdata, port = root / "data", _free_port()

    def run(*cmd: str) -> None:
        r = subprocess.run(_as_postgres(*cmd), capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            log = (root / "server.log").read_text() if (root / "server.log").exists() else ""
            pytest.fail(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr or r.stdout}\n{log}", pytrace=False)

    run(str(bindir / "initdb"), "-D", str(pgdata), "-U", "postgres", "-A", "trust", "-E", "UTF8", "--no-sync")
    run(str(bindir / "pg_ctl"), "-D", str(pgdata), "-l", str(root / "server.log"), "-w", "-t", "60",
        "-o", f"-h 127.0.0.1 -p {port} -k {root} -c fsync=off -c full_page_writes=off", "start")
    try:
        run(str(bindir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "assent")
        yield f"postgresql+psycopg://postgres@127.0.0.1:{port}/assent"
    finally:
        subprocess.run(_as_postgres(str(bindir / "pg_ctl"), "-D", str(pgdata), "-m", "fast", "-w", "stop"),
                       capture_output=True, timeout=120)
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture
def pg_client(pg_url, tmp_path):
    app = create_app(fake_settings(tmp_path, database_url=pg_url))
    with TestClient(app, headers=OPERATOR) as c:
        yield c


def live(client):
    return client.get("/api/v1/live/status").json()


def awaiting(client, step_id):
    snap = live(client)["snapshot"] or {}
    return next((s for s in snap.get("steps", []) if s["id"] == step_id and s["state"] == "awaiting_ack"), None)


def stored_until(client, sid, done):
    """The session's stored events (via the API) once ``done(events)`` holds: the supervisor hands
    its events to the store on its next tick, and the store writes them on its writer thread."""
    store = client.app.state.console.store

    def events():
        store.flush()
        evs = client.get(f"/api/v1/sessions/{sid}/events").json()["data"]
        return evs if done(evs) else None

    return wait_for(events)


def test_store_creates_its_schema_on_postgres(pg_url, tmp_path):
    store = SessionStore(tmp_path, pg_url)
    try:
        assert store.engine.dialect.name == "postgresql" and store.journal_mode() is None
        insp = inspect(store.engine)
        assert {"sessions", "events", "frames"} <= set(insp.get_table_names())
        assert {"id", "session_id", "seq", "kind", "t", "wall_time", "step_id", "data"} == {
            c["name"] for c in insp.get_columns("events")}
        assert not (tmp_path / "assent.db").exists()  # the database is the server, not a file here
    finally:
        store.close()


def test_session_lifecycle_through_http_on_postgres(pg_client):
    c = pg_client
    h = c.get("/healthz").json()
    assert h["database"] == "postgresql" and h["journal_mode"] is None
    count_before = c.get("/api/v1/sessions").json()["count"]  # the module shares one database
    r = c.post("/api/v1/sessions", json=BODY)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    step = wait_for(lambda: awaiting(c, "approach"))
    store = c.app.state.console.store
    events_before = stored_until(c, sid, lambda evs: any(
        e["kind"] == "step_state" and e["step_id"] == "approach" and e["data"]["to"] == "awaiting_ack"
        for e in evs))

    # refused acknowledgements: 409 with the reason, nothing moves, nothing is rewritten
    url = f"/api/v1/sessions/{sid}/acknowledge"
    r = c.post(url, json={"step_id": "approach", "digest": "0ld0ld"})
    assert r.status_code == 409 and "digest" in r.json()["detail"]
    r = c.post(url, json={"step_id": "retract", "digest": step["digest"]})
    assert r.status_code == 409 and "not awaiting" in r.json()["detail"]
    snap = live(c)["snapshot"]
    assert {s["id"]: s["state"] for s in snap["steps"]} == {"approach": "awaiting_ack", "descend": "planned",
                                                              "retract": "planned"}
    assert [row[3] for row in snap["tool"]["T_cam_tool_estimate"][:3]] == [0.0, 0.0, 0.06]  # where it started
    events_after = stored_until(c, sid, lambda evs: len(evs) >= len(events_before) + 2)
    assert events_after[: len(events_before)] == events_before
    assert [e["kind"] for e in events_after[len(events_before):]] == ["ack_refused", "ack_refused"]
    assert c.get(f"/api/v1/sessions/{sid}").json()["acknowledgements"] == []

    # accepted acknowledgement, then the emergency stop ends the session
    r = c.post(url, json={"step_id": "approach", "digest": step["digest"], "source": "button"})
    assert r.status_code == 200, r.text
    wait_for(lambda: awaiting(c, "retract"))
    c.post(f"/api/v1/sessions/{sid}/emergency-stop", json={"source": "test"})
    wait_for(lambda: c.get(f"/api/v1/sessions/{sid}").json()["status"] == "ended")
    store.flush()
    assert store.write_errors == []

    s = c.get(f"/api/v1/sessions/{sid}").json()
    assert (s["scene"], s["seed"], s["task"], s["outcome"]) == ("reach-a", 7, "reach", "emergency_stop")
    assert {st["id"]: st["state"] for st in s["steps"]} == {"approach": "done", "descend": "done", "retract": "aborted"}
    assert [a["source"] for a in s["acknowledgements"]] == ["button"] and s["acknowledgements"][0]["latency_s"] >= 0
    assert len(s["refused_acknowledgements"]) == 2
    assert s["ended_at"] >= s["created_at"]
    events = c.get(f"/api/v1/sessions/{sid}/events").json()["data"]
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "session_started" and "plan" in kinds and "estop" in kinds and kinds[-1] == "session_ended"
    assert [e["seq"] for e in events] == list(range(1, len(events) + 1))
    assert events[: len(events_after)] == events_after
    frames = c.get(f"/api/v1/sessions/{sid}/frames").json()["data"]
    png = c.get(next(f["url"] for f in frames if f["name"] == "target_mask"))
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    listing = c.get("/api/v1/sessions").json()
    assert listing["count"] == count_before + 1 and listing["data"][0]["id"] == sid


def test_events_are_append_only_on_postgres(pg_url, tmp_path):
    store = SessionStore(tmp_path, pg_url)
    again = SessionStore(tmp_path / "second", pg_url)  # a second console on the same store: idempotent
    try:
        sid = store.create_session(task="retraction", scene="flap-left", seed=1, versions={})
        store.submit_event(sid, kind="plan", t=0.0, data={"digest": "abc"})
        store.flush()
        for sql in (f"UPDATE events SET kind = 'x' WHERE session_id = '{sid}'",
                    f"DELETE FROM events WHERE session_id = '{sid}'", "TRUNCATE events CASCADE"):
            with pytest.raises(Exception, match="append-only"):
                with store.engine.begin() as c:
                    c.execute(text(sql))
        assert [(e["seq"], e["kind"], e["data"]) for e in store.events(sid)] == [(1, "plan", {"digest": "abc"})]
        with store.engine.connect() as c:
            triggers = c.execute(text("SELECT tgname FROM pg_trigger WHERE tgrelid = 'events'::regclass "
                                      "AND NOT tgisinternal ORDER BY tgname")).scalars().all()
        assert triggers == ["events_append_only", "events_no_truncate"]
    finally:
        again.close()
        store.close()


def test_unreachable_database_url_names_url_and_why(tmp_path):
    url = f"postgresql+psycopg://assent:s3cret-pw@127.0.0.1:{_free_port()}/assent"
    with pytest.raises(StoreError) as e:
        create_app(fake_settings(tmp_path, database_url=url))
    msg = str(e.value)
    assert "postgresql+psycopg://assent:***@127.0.0.1" in msg and "s3cret-pw" not in msg
    assert "refused" in msg.lower()


def test_missing_database_names_url_and_why(pg_url, tmp_path):
    url = pg_url.rsplit("/", 1)[0] + "/no_such_db"
    with pytest.raises(StoreError, match=r"no_such_db.*does not exist"):
        SessionStore(tmp_path, url)


def test_serve_refuses_unreachable_database_url(tmp_path, capsys):
    from server.cli import main

    url = f"postgresql+psycopg://assent:s3cret-pw@127.0.0.1:{_free_port()}/assent"
    assert main(["serve", "--port", "1", "--no-viser", "--data-dir", str(tmp_path / "data"),
                 "--database-url", url]) == 2
    err = capsys.readouterr().err
    assert "assent:***@127.0.0.1" in err and "s3cret-pw" not in err and "refused" in err.lower()


def test_long_strings_and_nul_fit_postgres_columns(pg_url, tmp_path):
    """PostgreSQL refuses over-long strings in VARCHAR(n) and NUL in text and JSON: the store fits
    what it writes, so such an event is written (not retried forever) and reads back cut and NUL-free."""
    store = SessionStore(tmp_path, pg_url)
    sid = store.create_session(task="t" * 500, scene="s\u0000" * 200, seed=1, versions={"x": "a\u0000b"})
    store.submit_event(sid, kind="k" * 300, t=0.0, step_id="p\u0000" * 300, data={"v": "nul\u0000here"})
    store.end_session(sid, outcome="error: " + "e" * 1000, metrics={"m": "x\u0000"})
    store.flush()
    assert store.health()["ok"] and not store.write_errors, store.write_errors
    s = store.get_session(sid)
    assert len(s["task"]) == 64 and len(s["scene"]) == 128 and len(s["outcome"]) == 64
    e = store.events(sid)[0]
    assert len(e["kind"]) == 64 and "\u0000" not in e["step_id"] and e["data"]["v"] == "nul\ufffdhere"
    store.close()
