"""Issue 13 part 5: bounded inputs everywhere — lengths, integer bounds, NUL bytes, body size —
refusals that do not echo the input, and no server file-system path in any response."""

from __future__ import annotations

import json
import os
import sys

import pytest

from server.settings import REPO_ROOT
from tests.api.conftest import wait_for
from tests.api.console_fake import SCENES, TASK

BODY = {"task": TASK, "scene": SCENES[0], "seed": 7}
BIG = "A" * 1_000_000


def _awaiting(client):
    snap = client.get("/api/v1/live/status").json()["snapshot"] or {}
    return next((s for s in snap.get("steps", []) if s["state"] == "awaiting_ack"), None)


@pytest.mark.parametrize("path", [
    "/api/v1/sessions?offset=9223372036854775808", "/api/v1/sessions?offset=9223372036854775807",
    "/api/v1/sessions?offset=2147483648", "/api/v1/sessions?offset=-1", "/api/v1/sessions?limit=0",
    "/api/v1/sessions?limit=100000000000000000000", "/api/v1/sessions/abc/frames/9223372036854775808",
    "/api/v1/sessions/abc/frames/0", "/api/v1/sessions/abc/events?after=18446744073709551616",
    "/api/v1/sessions/a%00b", "/api/v1/sessions/" + "x" * 5000, "/api/v1/sessions/%2e%2e",
    "/api/v1/sessions/abc/events?kind=a%00b", "/api/v1/sessions/abc/events?" + "&".join(["kind=plan"] * 40),
    "/api/v1/sessions/abc/events?kind=" + "k" * 100,
])
def test_out_of_bounds_parameters_are_422_not_500(client, path):
    r = client.get(path)
    assert r.status_code == 422, (path[:80], r.status_code, r.text[:200])
    assert len(r.content) < 4000


@pytest.mark.parametrize("body", [
    {**BODY, "seed": 2**63}, {**BODY, "seed": 2**31}, {**BODY, "scene": "flap\u0000left"},
    {**BODY, "scene": "s" * 129}, {**BODY, "task": "t" * 65}, {**BODY, "scene": "../../etc/passwd"},
    {**BODY, "seed": 1.5}, {**BODY, "seed": True},
])
def test_bad_session_bodies_are_422_and_nothing_starts(client, body):
    r = client.post("/api/v1/sessions", json=body)
    assert r.status_code == 422, r.text[:200]
    assert client.get("/api/v1/sessions").json()["count"] == 0


def test_refusals_do_not_echo_megabytes_and_nothing_moves(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    step = wait_for(lambda: _awaiting(client))
    url = f"/api/v1/sessions/{sid}/acknowledge"
    half = "B" * 30_000  # within the body limit, beyond every field's
    for body in ({"step_id": half, "digest": step["digest"]}, {"step_id": "approach", "digest": half},
                 {"step_id": "approach", "digest": step["digest"], "source": half},
                 {"step_id": "approach", "digest": step["digest"], "source": "key\u0000Space"},
                 {"step_id": "appr\u0000oach", "digest": step["digest"]}):
        r = client.post(url, json=body)
        assert r.status_code == 422 and len(r.content) < 2000 and "BBBB" not in r.text
    r = client.post(url, content=json.dumps({"step_id": BIG, "digest": "x"}), headers={"content-type": "application/json"})
    assert r.status_code == 413 and len(r.content) < 300
    # a chunked body (no Content-Length) is cut off at the limit too
    r = client.post(url, content=iter([b'{"step_id": "', b"C" * 40_000, b"C" * 40_000, b'", "digest": "x"}']),
                    headers={"content-type": "application/json"})
    assert r.status_code == 413 and "CCCC" not in r.text
    assert _awaiting(client)["id"] == "approach"
    assert client.app.state.console.live.supervisor.snapshot().tool["T_cam_tool_estimate"][0][3] == 0.0


def test_no_response_reveals_server_paths(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    wait_for(lambda: _awaiting(client))
    client.post(f"/api/v1/sessions/{sid}/abort", json={})
    wait_for(lambda: client.get(f"/api/v1/sessions/{sid}").json()["status"] == "ended")
    store = client.app.state.console.store
    store.flush()
    # a session whose recorded versions name an absolute model path (as the real console's do)
    sid2 = store.create_session(task="retraction", scene="flap-left", seed=1, versions={
        "model": {"path": str(REPO_ROOT / "models" / "flap_unet.pt"), "sha256": "ab"}})
    store.submit_event(sid2, kind="error", t=0.0, data={
        "traceback": f'File "{REPO_ROOT}/core/tasks/supervisor.py", line 1\nFile "{sys.prefix}/lib/x.py"',
        "frames_dir": str(store.data_dir.resolve() / "frames")})
    store.flush()
    secret = [str(REPO_ROOT), str(store.data_dir.resolve()), sys.prefix, os.path.expanduser("~") + "/"]
    for url in ("/api/v1/sessions", f"/api/v1/sessions/{sid}", f"/api/v1/sessions/{sid2}",
                f"/api/v1/sessions/{sid2}/events", f"/api/v1/sessions/{sid}/events", f"/api/v1/sessions/{sid}/frames",
                "/api/v1/live/status", "/healthz"):
        text = client.get(url).text
        for s in secret:
            assert s not in text, (url, s)
    v = client.get(f"/api/v1/sessions/{sid2}").json()["versions"]["model"]
    assert v["path"] == "models/flap_unet.pt"  # repo-relative: still says which model


def test_store_fits_long_strings_and_nul_into_its_columns(tmp_path):
    from server.store import SessionStore

    store = SessionStore(tmp_path)
    sid = store.create_session(task="t" * 500, scene="s\u0000" * 200, seed=1, versions={"x": "a\u0000b"})
    store.submit_event(sid, kind="k" * 300, t=0.0, step_id="p" * 300, data={"v": "nul\u0000here"})
    store.end_session(sid, outcome="error: " + "e" * 1000, metrics={"m": "x\u0000"})
    store.flush()
    assert store.health()["ok"] and not store.write_errors
    s = store.get_session(sid)
    assert len(s["task"]) == 64 and len(s["scene"]) == 128 and "\u0000" not in s["scene"]
    assert len(s["outcome"]) == 64 and s["outcome"].startswith("error: ")
    e = store.events(sid)[0]
    assert len(e["kind"]) == 64 and len(e["step_id"]) == 64 and e["data"]["v"] == "nul\ufffdhere"
    store.close()
