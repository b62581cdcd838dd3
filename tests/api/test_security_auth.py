"""Issue 13 parts 1–2: authentication, roles, the session cookie, Host and Origin checks.

Each test tries to get past a check and asserts the refusal's code and that nothing changed.
"""

from __future__ import annotations

import json
import logging

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.app import create_app
from server.auth import Authenticator, RedactTokens, TokenError, same_origin
from tests.api.conftest import OPERATOR, OPERATOR_TOKEN, REVIEWER, REVIEWER_TOKEN, fake_settings, wait_for
from tests.api.console_fake import SCENES, TASK

BODY = {"task": TASK, "scene": SCENES[0], "seed": 7}
ORIGIN = {"Origin": "http://testserver"}


@pytest.fixture
def app(tmp_path):
    return create_app(fake_settings(tmp_path))


@pytest.fixture
def anon(app):
    """No credentials at all (a foreign script, or a browser that never signed in)."""
    with TestClient(app) as c:
        yield c


def _routes(app):
    """Every concrete URL the app serves (path parameters filled in)."""
    from server.routers import api, login, viser_proxy

    out = []
    for r in [*app.routes, *api.router.routes, *login.router.routes, *viser_proxy.router.routes]:
        path = getattr(r, "path", None)
        methods = getattr(r, "methods", None) or {"WEBSOCKET"}
        if path is None:
            continue
        url = (path.replace("{session_id}", "abc123def456").replace("{frame_id}", "1")
               .replace("{path:path}", "index.html"))
        for m in methods:
            if m != "HEAD":
                out.append((m, url))
    return out


def test_everything_but_healthz_and_login_is_401_without_a_token(app, anon):
    public = {"/healthz", "/login"}
    tried = 0
    for method, url in _routes(app):
        if method == "WEBSOCKET" or url in public:
            continue
        r = anon.request(method, url, json={} if method == "POST" else None)
        tried += 1
        if url in ("/", "/review"):  # the console and the review page: the login page until signed in
            assert r.status_code == 401 and "Sign in" in r.text, f"{url} must be the login page"
        else:
            assert r.status_code == 401, (method, url, r.status_code)
            assert r.headers["www-authenticate"].startswith("Bearer")
    assert tried >= 15
    for url in ("/static/app.js", "/static/index.html", "/openapi.json", "/docs", "/viser/", "/api/v1/live/mask.png"):
        assert anon.get(url).status_code == 401, url
    assert anon.get("/healthz").status_code == 200
    assert anon.get("/login").status_code == 200 and "token" in anon.get("/login").text
    for url in ("/api/v1/live", "/viser"):
        with pytest.raises(WebSocketDisconnect):
            with anon.websocket_connect(url) as ws:
                ws.receive_text()
    # nothing was started by any of it
    assert anon.get("/api/v1/sessions", headers=OPERATOR).json()["count"] == 0


def test_wrong_or_partial_tokens_are_401(anon):
    for tok in ("", "x", OPERATOR_TOKEN[:-1], OPERATOR_TOKEN + "x", OPERATOR_TOKEN.upper(), "a" * 10_000):
        r = anon.get("/api/v1/sessions", headers={"Authorization": f"Bearer {tok}"})
        assert r.status_code == 401, tok[:20]
        assert len(r.content) < 300
    assert anon.get("/api/v1/sessions", headers={"Authorization": f"Basic {OPERATOR_TOKEN}"}).status_code == 401
    assert anon.get("/api/v1/sessions", headers=OPERATOR).status_code == 200
    assert anon.get("/api/v1/whoami", headers=REVIEWER).json() == {"role": "reviewer", "via": "bearer"}


def test_tokens_are_checked_at_start():
    with pytest.raises(TokenError, match="at least"):
        Authenticator("short")
    with pytest.raises(TokenError, match="differ"):
        Authenticator(OPERATOR_TOKEN, OPERATOR_TOKEN)
    a = Authenticator(OPERATOR_TOKEN, REVIEWER_TOKEN)
    assert (a.role_of_token(OPERATOR_TOKEN), a.role_of_token(REVIEWER_TOKEN), a.role_of_token("nope" * 8)) == \
        ("operator", "reviewer", None)


def test_no_operator_token_generates_one(tmp_path):
    settings = fake_settings(tmp_path, operator_token=None)
    app = create_app(settings)
    assert settings.operator_token and len(settings.operator_token) >= 32
    with TestClient(app) as c:
        assert c.get("/api/v1/sessions").status_code == 401
        assert c.get("/api/v1/sessions", headers={"Authorization": f"Bearer {settings.operator_token}"}).status_code == 200


def test_login_url_exchanges_the_token_for_an_httponly_strict_cookie(anon):
    r = anon.get(f"/?token={OPERATOR_TOKEN}", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/"  # the token leaves the address bar
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and "Path=/" in cookie
    assert OPERATOR_TOKEN not in cookie  # an opaque session, not the token
    assert r.headers["referrer-policy"] == "no-referrer"
    page = anon.get("/")
    assert page.status_code == 200 and "app.js" in page.text
    assert "script-src 'self'" in page.headers["content-security-policy"]
    assert anon.get("/api/v1/whoami").json() == {"role": "operator", "via": "cookie"}
    # a cookie-authenticated state change must come from this origin
    assert anon.post("/api/v1/sessions", json=BODY).status_code == 403  # no Origin header
    assert anon.post("/api/v1/sessions", json=BODY, headers={"Origin": "http://evil.example"}).status_code == 403
    assert anon.get("/api/v1/sessions").json()["count"] == 0
    assert anon.post("/api/v1/sessions", json=BODY, headers=ORIGIN).status_code == 201
    # sign out: the cookie no longer works
    assert anon.post("/logout", headers=ORIGIN).status_code == 204
    assert anon.get("/api/v1/whoami").status_code == 401


def test_bad_login_url_and_login_page(anon):
    r = anon.get("/?token=wrong-token-wrong-token", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login?failed=1" and "set-cookie" not in r.headers
    assert anon.post("/login", json={"token": "wrong-token-wrong-token"}, headers=ORIGIN).status_code == 401
    assert anon.post("/login", json={"token": "x" * 100_000}, headers=ORIGIN).status_code in (413, 422)
    r = anon.post("/login", json={"token": REVIEWER_TOKEN}, headers=ORIGIN)
    assert r.status_code == 200 and r.json() == {"role": "reviewer"} and "HttpOnly" in r.headers["set-cookie"]
    assert anon.get("/api/v1/whoami").json()["role"] == "reviewer"


def test_reviewer_reads_and_stops_but_cannot_act(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    step = wait_for(lambda: next((s for s in (client.get("/api/v1/live/status").json()["snapshot"] or {})
                                  .get("steps", []) if s["state"] == "awaiting_ack"), None))
    for path in ("/api/v1/sessions", f"/api/v1/sessions/{sid}", f"/api/v1/sessions/{sid}/events",
                 f"/api/v1/sessions/{sid}/frames", "/api/v1/live/status", "/api/v1/scenes"):
        assert client.get(path, headers=REVIEWER).status_code == 200, path
    def states():
        return {s["id"]: s["state"] for s in client.get("/api/v1/live/status").json()["snapshot"]["steps"]}

    before = states()
    assert before[step["id"]] == "awaiting_ack"
    refused = [("/api/v1/sessions", BODY), (f"/api/v1/sessions/{sid}/acknowledge",
                                            {"step_id": step["id"], "digest": step["digest"]}),
               (f"/api/v1/sessions/{sid}/abort", {}), (f"/api/v1/sessions/{sid}/click", {"u": 1, "v": 2})]
    for path, body in refused:
        r = client.post(path, json=body, headers=REVIEWER)
        assert r.status_code == 403 and "reviewer" in r.json()["detail"], path
    assert states() == before                      # nothing moved on
    with client.websocket_connect("/api/v1/live", headers=REVIEWER) as ws:
        assert json.loads(ws.receive_text())["role"] == "reviewer"
        for msg in ({"type": "take_control"}, {"type": "ack", "step_id": step["id"], "digest": step["digest"],
                                               "session_id": sid}, {"type": "abort", "session_id": sid}):
            ws.send_text(json.dumps(msg))
            r = _recv(ws, "refused")
            assert "reviewer" in r["reason"], msg
        assert client.app.state.console.hub.controller is None
        ws.send_text(json.dumps({"type": "estop", "session_id": sid}))
        assert _recv(ws, "estop")["session_id"] == sid
    wait_for(lambda: client.get(f"/api/v1/sessions/{sid}").json()["status"] == "ended")
    assert client.get(f"/api/v1/sessions/{sid}").json()["outcome"] == "emergency_stop"


def test_reviewer_rest_estop(client):
    sid = client.post("/api/v1/sessions", json=BODY).json()["id"]
    r = client.post(f"/api/v1/sessions/{sid}/emergency-stop", json={"source": "review-desk"}, headers=REVIEWER)
    assert r.status_code == 200 and r.json()["session_id"] == sid
    wait_for(lambda: client.get(f"/api/v1/sessions/{sid}").json()["outcome"] == "emergency_stop")


def _recv(ws, kind, limit=200):
    for _ in range(limit):
        m = ws.receive()
        if m.get("text") is None:
            continue
        msg = json.loads(m["text"])
        if msg["type"] == kind:
            return msg
    raise AssertionError(f"no {kind!r} message")


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8000", "127.0.0.1.evil.example", "localhost.",
                                  "", "[::2]:80"])
def test_host_outside_the_allow_list_is_400(client, host):
    r = client.get("/api/v1/sessions", headers={"Host": host})
    assert r.status_code == 400 and "allowed" in r.json()["detail"]
    r = client.get("/healthz", headers={"Host": host})
    assert r.status_code == 400  # even the public liveness check: a rebinding page must not read it
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect("/api/v1/live", headers={"Host": host}) as ws:
            ws.receive_text()


def test_allowed_host_added(tmp_path):
    app = create_app(fake_settings(tmp_path, allowed_hosts=("127.0.0.1", "console.ward3.example")))
    with TestClient(app, base_url="http://console.ward3.example", headers=OPERATOR) as c:
        assert c.get("/api/v1/sessions").status_code == 200
        assert c.get("/api/v1/sessions", headers={"Host": "127.0.0.1:8000"}).status_code == 200
        assert c.get("/api/v1/sessions", headers={"Host": "testserver"}).status_code == 400


@pytest.mark.parametrize("origin", ["http://evil.example", "null", "http://testserver.evil.example",
                                    "https://testserver:444", "file://", "http://testserver/x"])
def test_foreign_origin_refused_on_websockets_and_state_changes(client, origin):
    r = client.post("/api/v1/sessions", json=BODY, headers={"Origin": origin})
    assert r.status_code == 403 and "origin" in r.json()["detail"].lower()
    assert client.get("/api/v1/sessions").json()["count"] == 0
    for url in ("/api/v1/live", "/viser"):
        with pytest.raises(WebSocketDisconnect):
            with client.websocket_connect(url, headers={"Origin": origin}) as ws:
                ws.receive_text()
    assert client.get("/api/v1/sessions", headers={"Origin": origin}).status_code == 200  # reads: CORS protects


def test_same_origin_websocket_with_cookie(anon):
    anon.get(f"/?token={OPERATOR_TOKEN}")
    with anon.websocket_connect("/api/v1/live", headers=ORIGIN) as ws:
        assert json.loads(ws.receive_text())["role"] == "operator"
    with pytest.raises(WebSocketDisconnect):  # a cookie alone, without Origin: refused
        with anon.websocket_connect("/api/v1/live") as ws:
            ws.receive_text()


def test_same_origin_rule():
    assert same_origin("http://127.0.0.1:8000", "127.0.0.1:8000")
    assert same_origin("http://localhost", "localhost:80") and same_origin("https://x.org", "x.org:443")
    for o in ("http://127.0.0.1:8001", "http://localhost:8000", "null", "ws://127.0.0.1:8000", "http://127.0.0.1:8000@evil"):
        assert not same_origin(o, "127.0.0.1:8000"), o


def test_tokens_are_redacted_from_log_lines():
    rec = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
                            ("127.0.0.1:5000", "GET", f"/?token={OPERATOR_TOKEN}&x=1", "1.1", 303), None)
    RedactTokens().filter(rec)
    line = rec.getMessage()
    assert OPERATOR_TOKEN not in line and "token=***&x=1" in line
    rec = logging.LogRecord("x", logging.INFO, __file__, 1, "Authorization: Bearer %s", (OPERATOR_TOKEN,), None)
    RedactTokens().filter(rec)
    assert OPERATOR_TOKEN not in rec.getMessage()
