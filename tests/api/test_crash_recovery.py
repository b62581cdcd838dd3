"""Issue 13 part 7: a real ``kill -9`` of a real ``assent serve`` in the middle of a hold-to-run
retraction step, driven through the websocket with a token; then a restart on the same store.

The restarted console must mark the session ``interrupted`` at its last event's time, keep every
event written before the kill (the pedal press, the traces of the moving tool) and the viser
recording up to its last checkpoint; neither server's log may contain the token.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from server.settings import DEFAULT_MODEL
from tests.api.test_security_live import _free_port

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
TOKEN = "crash-test-operator-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _serve(port: int, data: Path, log: Path) -> subprocess.Popen:
    env = {**os.environ, "ASSENT_OPERATOR_TOKEN": TOKEN}
    out = open(log, "ab")
    return subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--data-dir", str(data)],
                            cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)


def _wait(fn, timeout, what):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            v = fn()
            if v:
                return v
        except (httpx.HTTPError, OSError, KeyError, TypeError):
            pass
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _steps(base):
    snap = httpx.get(base + "/api/v1/live/status", headers=AUTH, timeout=10).json()["snapshot"] or {}
    return {s["id"]: s for s in snap.get("steps", [])}


# the killed server resets the websocket client's socket under its reader thread: expected here
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_kill_9_during_hold_to_run_then_restart(tmp_path):
    if not DEFAULT_MODEL.is_file():
        pytest.fail(f"the shipped flap model {DEFAULT_MODEL} is missing")
    from websockets.sync.client import connect

    port, data, log = _free_port(), tmp_path / "data", tmp_path / "server.log"
    base = f"http://127.0.0.1:{port}"
    proc = _serve(port, data, log)
    try:
        _wait(lambda: httpx.get(base + "/healthz", timeout=2).json()["status"] == "ok", 120, "the console")
        assert httpx.get(f"{base}/?token={TOKEN}", timeout=10).status_code == 303  # logged by uvicorn: redacted?
        sid = httpx.post(base + "/api/v1/sessions", json={"task": "retraction", "scene": "flap-left", "seed": 7},
                         headers=AUTH, timeout=300).json()["id"]
        _wait(lambda: _steps(base)["approach"]["state"] == "awaiting_ack", 300, "the plan")
        digest = _steps(base)["approach"]["digest"]
        r = httpx.post(f"{base}/api/v1/sessions/{sid}/acknowledge", json={"step_id": "approach", "digest": digest},
                       headers=AUTH, timeout=30)
        assert r.status_code == 200, r.text
        _wait(lambda: _steps(base)["retract"]["state"] == "awaiting_ack", 300, "the approach")

        stop = threading.Event()
        with connect(f"ws://127.0.0.1:{port}/api/v1/live", additional_headers=AUTH) as ws:
            ws.send(json.dumps({"type": "take_control"}))
            ws.send(json.dumps({"type": "heartbeat"}))
            ws.send(json.dumps({"type": "pedal", "pressed": True, "source": "pedal", "session_id": sid}))

            def beat():
                while not stop.wait(0.1):
                    ws.send(json.dumps({"type": "heartbeat"}))

            hb = threading.Thread(target=beat, daemon=True)
            hb.start()

            def moving():
                m = None
                while not (isinstance(m, dict) and m.get("type") == "state"):
                    raw = ws.recv(timeout=10)
                    m = json.loads(raw) if isinstance(raw, str) else None
                return m["snapshot"]["moving"] and m["snapshot"]["steps"][1]["state"] == "executing"

            _wait(moving, 60, "the tool moving under the held pedal")
            # the recording has been checkpointed at least once while the tool moves
            _wait(lambda: httpx.get(f"{base}/api/v1/sessions/{sid}/recording", headers=AUTH, timeout=5)
                  .status_code == 200, 60, "a recording checkpoint")
            time.sleep(1.0)
            assert moving()
            proc.send_signal(signal.SIGKILL)  # kill -9 in the middle of the hold-to-run step
            proc.wait(10)
            stop.set()
    finally:
        if proc.poll() is None:
            proc.kill()

    proc2 = _serve(port, data, log)
    try:
        _wait(lambda: httpx.get(base + "/healthz", timeout=2).json()["status"] == "ok", 120, "the restarted console")
        s = httpx.get(f"{base}/api/v1/sessions/{sid}", headers=AUTH, timeout=10).json()
        assert s["status"] == "ended" and s["outcome"] == "interrupted", s["status"]
        evs = httpx.get(f"{base}/api/v1/sessions/{sid}/events", headers=AUTH, timeout=10).json()["data"]
        kinds = [e["kind"] for e in evs]
        assert kinds[-1] == "session_interrupted" and "session_ended" not in kinds
        # (the 3D view's replay_started may come first: the recording starts as the session does)
        assert [k for k in kinds if k != "replay_started"][:2] == ["session_started", "detection"] and "ack" in kinds
        presses = [e for e in evs if e["kind"] == "pedal" and e["data"].get("pressed")]
        assert presses, "the pedal press before the kill was lost"
        traces = [e for e in evs if e["kind"] == "trace" and e["seq"] > presses[-1]["seq"]]
        assert len(traces) >= 10, "the traces of the moving tool before the kill were lost"
        assert [e["seq"] for e in evs] == list(range(1, len(evs) + 1))
        last = evs[-2]
        assert dt.datetime.fromisoformat(s["ended_at"]).replace(tzinfo=None) == \
            dt.datetime.fromisoformat(last["wall_time"]).replace(tzinfo=None)
        rec = httpx.get(f"{base}/api/v1/sessions/{sid}/recording", headers=AUTH, timeout=10)
        assert rec.status_code == 200 and len(rec.content) > 1000
        assert not list((data / "recordings").glob(".*.tmp")) and not list((data / "frames").rglob(".*.tmp"))
    finally:
        proc2.terminate()
        try:
            proc2.wait(30)
        except subprocess.TimeoutExpired:
            proc2.kill()
    text = log.read_text(errors="replace")
    assert "/?token=***" in text or "token=***" in text, "the login request was not logged at all"
    assert TOKEN not in text, "the token appears in the server log"


def test_serve_generates_a_token_and_prints_the_login_url(tmp_path):
    """No operator token given: ``assent serve`` prints a login URL with a fresh token (what
    ``make run`` shows); the token works, and uvicorn's access log shows the login request redacted."""
    import re

    port, log = _free_port(), tmp_path / "serve.log"
    env = {k: v for k, v in os.environ.items() if k not in ("ASSENT_OPERATOR_TOKEN", "ASSENT_REVIEWER_TOKEN")}
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--no-viser",
                             "--data-dir", str(tmp_path / "data")], cwd=REPO, env=env,
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    try:
        base = f"http://127.0.0.1:{port}"
        _wait(lambda: httpx.get(base + "/healthz", timeout=2).json()["status"] == "ok", 120, "the console")
        m = re.search(rf"open http://127\.0\.0\.1:{port}/\?token=([A-Za-z0-9_-]{{40,}})", log.read_text())
        assert m, log.read_text()[:500]
        token = m.group(1)
        assert httpx.get(base + "/api/v1/sessions", timeout=5).status_code == 401
        assert httpx.get(base + "/api/v1/sessions", headers={"Authorization": f"Bearer {token}"},
                         timeout=5).status_code == 200
        r = httpx.get(f"{base}/?token={token}", timeout=5)
        assert r.status_code == 303 and r.headers["location"] == "/"
        assert httpx.get(base + "/", headers={"Host": "evil.example"}, timeout=5).status_code == 400
        # the live websocket declines permessage-deflate (offered by this client as by browsers):
        # deflating every message once per page on the event loop starved the controller's release
        from websockets.sync.client import connect

        with connect(f"ws://127.0.0.1:{port}/api/v1/live", additional_headers={"Authorization": f"Bearer {token}"},
                     compression="deflate") as ws:
            assert json.loads(ws.recv(timeout=10))["type"] == "welcome"
            assert ws.response.headers.get("Sec-WebSocket-Extensions") is None, ws.response.headers
    finally:
        proc.terminate()
        proc.wait(30)
    text = log.read_text()
    assert text.count(token) == 1, "the token must appear once: in the printed login URL, never in a log line"
    assert "token=***" in text
