"""Who may use the console, and from where: tokens, roles, session cookies, Host and Origin checks.

- **Tokens and roles.** An *operator* token (starts sessions, takes control, acknowledges, clicks,
  holds to run, aborts) and an optional *reviewer* token (reads sessions, events, frames,
  recordings, watches the live view; may press the emergency stop, nothing else). Tokens are
  compared in constant time (:func:`hmac.compare_digest`, against every configured token, so the
  time does not tell which one nearly matched) and never logged (:class:`RedactTokens` scrubs
  ``token=…`` from uvicorn's access log).
- **Browsers** exchange the token once (``/?token=…`` or the login page's ``POST /login``) for an
  opaque session cookie (HttpOnly, SameSite=Strict, random, kept only in this process's memory;
  the token itself never sits in a cookie); ``/?token=`` then redirects to ``/`` so the token leaves
  the address bar and the history. **Scripts** send ``Authorization: Bearer TOKEN``.
- **Host allow-list** (DNS rebinding): a Host header outside the allowed names gets 400.
- **Same origin**: a websocket handshake or a state-changing request (anything but GET/HEAD/
  OPTIONS) whose ``Origin`` is not the console's own is refused (403); a cookie-authenticated one
  must carry its Origin (every browser sends it), a bearer-authenticated script may omit it.
- **Role gate**: a reviewer's state-changing request gets 403 except the emergency stop.
- **Size limit**: request bodies above ``max_body_bytes`` get 413 (the websocket's own limits are
  in :mod:`server.hub`).

All of it is one pure ASGI middleware (:class:`SecurityMiddleware`) in front of every route,
static file, the live websocket and the proxied viser websocket; :func:`principal_of` gives the
routes the authenticated :class:`Principal`.
"""

from __future__ import annotations

import hmac
import json
import logging
import re
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl, urlsplit

from starlette.exceptions import HTTPException

log = logging.getLogger(__name__)

OPERATOR, REVIEWER = "operator", "reviewer"
COOKIE = "assent_session"
#: loopback names allowed in the Host header by default (DNS rebinding protection)
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
#: paths anyone may fetch without signing in (exact) — the login page and its assets, liveness
PUBLIC_PATHS = frozenset({"/healthz", "/login", "/static/login.js", "/static/style.css", "/favicon.ico"})
#: state-changing requests a reviewer may make: the emergency stop, signing in and out
REVIEWER_ACTIONS = re.compile(r"^/api/v1/(?:sessions/[^/]+/)?emergency-stop$|^/log(?:in|out)$")
MIN_TOKEN_LENGTH = 16


class TokenError(ValueError):
    """A configured token is unusable (too short, or the same for both roles)."""


def new_token() -> str:
    """A fresh operator token: 32 random bytes, URL-safe (43 characters)."""
    return secrets.token_urlsafe(32)


def check_tokens(operator: str, reviewer: str | None) -> None:
    for role, tok in ((OPERATOR, operator), (REVIEWER, reviewer)):
        if tok is None:
            continue
        if len(tok) < MIN_TOKEN_LENGTH:
            raise TokenError(f"the {role} token must be at least {MIN_TOKEN_LENGTH} characters")
        if not tok.isprintable() or any(c.isspace() for c in tok):
            raise TokenError(f"the {role} token must be printable, without spaces")
    if reviewer is not None and hmac.compare_digest(operator.encode(), reviewer.encode()):
        raise TokenError("the operator and reviewer tokens must differ")


@dataclass(frozen=True)
class Principal:
    """An authenticated client: its role, how it signed in, and its login (the cookie session, or
    ``bearer:<role>`` for scripts) — the control lease is held per login."""

    role: str
    via: str          # "cookie" | "bearer"
    login: str

    @property
    def operator(self) -> bool:
        return self.role == OPERATOR

    def describe(self) -> str:
        return f"{self.role} ({'signed-in page' if self.via == 'cookie' else 'bearer token'})"


class Authenticator:
    """Tokens → roles, and the browser sessions handed out for them (in memory, bounded)."""

    def __init__(self, operator_token: str, reviewer_token: str | None = None, *,
                 session_ttl_s: float = 12 * 3600.0, max_sessions: int = 1024):
        check_tokens(operator_token, reviewer_token)
        self._tokens = [(OPERATOR, operator_token.encode())]
        if reviewer_token is not None:
            self._tokens.append((REVIEWER, reviewer_token.encode()))
        self.session_ttl_s = float(session_ttl_s)
        self._max = int(max_sessions)
        self._sessions: OrderedDict[str, tuple[str, float]] = OrderedDict()
        self._lock = threading.Lock()

    def role_of_token(self, token: str | None) -> str | None:
        """The role a token grants, or None; constant time in the token's content."""
        if not token or len(token) > 512:
            return None
        given = token.encode("utf-8", "replace")
        role = None
        for r, t in self._tokens:  # compare with every token: no early exit
            if hmac.compare_digest(given, t):
                role = r
        return role

    def login(self, token: str | None) -> tuple[str, str] | None:
        """A new session cookie value and its role for a valid token, else None."""
        role = self.role_of_token(token)
        if role is None:
            return None
        value = secrets.token_urlsafe(32)
        with self._lock:
            self._sessions[value] = (role, time.monotonic() + self.session_ttl_s)
            while len(self._sessions) > self._max:
                self._sessions.popitem(last=False)
        return value, role

    def logout(self, value: str | None) -> None:
        with self._lock:
            self._sessions.pop(value or "", None)

    def from_cookie(self, value: str | None) -> Principal | None:
        if not value or len(value) > 128:
            return None
        with self._lock:
            found = None
            for key, (role, expiry) in self._sessions.items():  # constant-time match on the value
                if hmac.compare_digest(key.encode(), value.encode("utf-8", "replace")):
                    found = (key, role, expiry)
            if found is None:
                return None
            key, role, expiry = found
            if time.monotonic() > expiry:
                self._sessions.pop(key, None)
                return None
        return Principal(role=role, via="cookie", login="cookie:" + key[:8])

    def from_headers(self, headers: dict[str, str]) -> Principal | None:
        """Bearer token first (scripts), then the session cookie (pages)."""
        authz = headers.get("authorization", "")
        if authz[:7].lower() == "bearer ":
            role = self.role_of_token(authz[7:].strip())
            return None if role is None else Principal(role=role, via="bearer", login="bearer:" + role)
        return self.from_cookie(cookie_value(headers.get("cookie", ""), COOKIE))


def cookie_value(header: str, name: str) -> str | None:
    for part in header.split(";"):
        k, _, v = part.strip().partition("=")
        if k == name:
            return v
    return None


def session_cookie(value: str, *, max_age: float, secure: bool) -> str:
    return (f"{COOKIE}={value}; Path=/; Max-Age={int(max_age)}; HttpOnly; SameSite=Strict"
            + ("; Secure" if secure else ""))


def clear_cookie(secure: bool) -> str:
    return f"{COOKIE}=; Path=/; Max-Age=0; HttpOnly; SameSite=Strict" + ("; Secure" if secure else "")


def split_host(host: str) -> str:
    """The name of a Host header without its port (``[::1]:8000`` → ``::1``), lower case."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:host.find("]")] if "]" in host else host
    if host.count(":") == 1:
        return host.split(":")[0]
    return host


def principal_of(conn: Any) -> Principal | None:
    """The Principal the middleware authenticated for this request / websocket (or None)."""
    return conn.scope.get("assent.principal")


# ---------------------------------------------------------------------------------- logging
_TOKEN_RE = re.compile(r"(?i)(token=)(?!%[sr])[^&\s\"']+")
_BEARER_RE = re.compile(r"(?i)(bearer\s+)(?!%[sr])[^\s\"']+")


class RedactTokens(logging.Filter):
    """Scrub ``token=…`` query values and bearer tokens from a log record (uvicorn's access log
    prints every request line with its query string)."""

    @staticmethod
    def redact(text: str) -> str:
        return _BEARER_RE.sub(r"\1***", _TOKEN_RE.sub(r"\1***", text))

    def filter(self, record: logging.LogRecord) -> bool:
        # redact in place, keeping the record's shape (uvicorn's access formatter unpacks its args)
        if isinstance(record.msg, str):
            record.msg = self.redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(self.redact(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: self.redact(v) if isinstance(v, str) else v for k, v in record.args.items()}
        if record.name != "uvicorn.access":  # a token split across message and arguments
            try:
                msg = record.getMessage()
            except Exception:  # a malformed record: leave it to the handler
                return True
            red = self.redact(msg)
            if red != msg:
                record.msg, record.args = red, ()
        return True


def install_log_redaction() -> None:
    """Attach :class:`RedactTokens` to uvicorn's loggers and to every root handler."""
    f = RedactTokens()
    for name in ("uvicorn.access", "uvicorn.error", "uvicorn", ""):
        logger = logging.getLogger(name)
        if f not in logger.filters:
            logger.addFilter(f)
        for h in logger.handlers:
            h.addFilter(f)


# ---------------------------------------------------------------------------------- middleware
SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"SAMEORIGIN"),
    (b"cross-origin-opener-policy", b"same-origin"),
    (b"cross-origin-resource-policy", b"same-origin"),
]
#: the console's own pages: scripts only from this origin
PAGE_CSP = (b"default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
            b"connect-src 'self'; frame-src 'self'; frame-ancestors 'self'; base-uri 'none'; form-action 'self'")
CSP_PATHS = frozenset({"/", "/login", "/review"})
#: pages that decide themselves what a visitor who has not signed in sees (the login page)
PAGES = frozenset({"/", "/review"})


class SecurityMiddleware:
    """Host allow-list, authentication, Origin checks, the reviewer gate and the body-size limit
    (see the module docstring), for HTTP and websockets alike."""

    def __init__(self, app, *, auth: Authenticator, allowed_hosts: tuple[str, ...], max_body_bytes: int = 64 * 1024):
        self.app = app
        self.auth = auth
        self.allowed_hosts = frozenset(split_host(h) for h in allowed_hosts)
        self.max_body_bytes = int(max_body_bytes)

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        path = scope.get("path", "")
        method = scope.get("method", "GET") if kind == "http" else "WEBSOCKET"
        host = headers.get("host", "")
        if split_host(host) not in self.allowed_hosts:
            shown = host[:80] + ("…" if len(host) > 80 else "")
            return await self._deny(scope, receive, send, 400,
                                    f"host {shown!r} is not an allowed name of this console "
                                    "(start it with --allowed-host NAME to add one)")
        principal = self.auth.from_headers(headers)
        changes_state = kind == "websocket" or method not in SAFE_METHODS
        if changes_state:
            origin = headers.get("origin")
            if origin is not None and not same_origin(origin, host):
                return await self._deny(scope, receive, send, 403,
                                        "cross-origin request refused: the Origin is not this console")
            if origin is None and headers.get("sec-fetch-site", "same-origin") not in ("same-origin", "none"):
                return await self._deny(scope, receive, send, 403, "cross-site request refused")
            if origin is None and principal is not None and principal.via == "cookie":
                return await self._deny(scope, receive, send, 403,
                                        "a signed-in page's request must carry its Origin header")
        if kind == "http":
            length = headers.get("content-length")
            if length is not None and (not length.isdigit() or int(length) > self.max_body_bytes):
                return await self._deny(scope, receive, send, 413,
                                        f"request body larger than {self.max_body_bytes} bytes refused")
        public = path in PUBLIC_PATHS or path in PAGES  # a page decides itself: the page or the login page
        if principal is None and not public:
            return await self._deny(scope, receive, send, 401,
                                    "authentication required: sign in at /login, or send Authorization: Bearer TOKEN")
        if (principal is not None and not principal.operator and changes_state and kind == "http"
                and not REVIEWER_ACTIONS.match(path)):
            return await self._deny(scope, receive, send, 403,
                                    "reviewers may read and watch, and press the emergency stop; nothing else")
        scope["assent.principal"] = principal
        if kind == "websocket":
            return await self.app(scope, receive, send)
        started = False
        inner = self._with_headers(send, path)

        async def tracking_send(msg):
            nonlocal started
            started = started or msg["type"] == "http.response.start"
            await inner(msg)
        try:
            await self.app(scope, self._limited(receive), tracking_send)
        except BodyTooLarge as e:
            if started:
                raise
            await self._deny(scope, receive, send, 413, str(e))

    def _limited(self, receive):
        seen = 0
        limit = self.max_body_bytes

        async def wrapped():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:  # a chunked body without Content-Length: cut it off here
                    raise BodyTooLarge(limit)
            return msg
        return wrapped

    @staticmethod
    def _with_headers(send, path: str):
        async def wrapped(msg):
            if msg["type"] == "http.response.start":
                hdrs = list(msg.get("headers", []))
                names = {k.lower() for k, _ in hdrs}
                hdrs += [(k, v) for k, v in SECURITY_HEADERS if k not in names]
                if path in CSP_PATHS and b"content-security-policy" not in names:
                    hdrs.append((b"content-security-policy", PAGE_CSP))
                if path.startswith("/api/") and b"cache-control" not in names:
                    hdrs.append((b"cache-control", b"no-store"))
                msg = {**msg, "headers": hdrs}
            await send(msg)
        return wrapped

    @staticmethod
    async def _deny(scope, receive, send, status: int, detail: str) -> None:
        body = json.dumps({"detail": detail}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                   *SECURITY_HEADERS]
        if status == 401:
            headers.append((b"www-authenticate", b'Bearer realm="assent"'))
        if scope["type"] == "http":
            await send({"type": "http.response.start", "status": status, "headers": headers})
            await send({"type": "http.response.body", "body": body})
            return
        # a websocket handshake: answer with the HTTP status where the server supports it
        if "websocket.http.response" in scope.get("extensions", {}):
            await send({"type": "websocket.http.response.start", "status": status, "headers": headers})
            await send({"type": "websocket.http.response.body", "body": body})
        else:
            await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})


class BodyTooLarge(HTTPException):
    """Raised inside the request body stream when it exceeds the limit: a 413 response."""

    def __init__(self, limit: int):
        super().__init__(413, f"request body larger than {limit} bytes refused")

    def __str__(self) -> str:
        return str(self.detail)


def same_origin(origin: str, host: str) -> bool:
    """``Origin`` names this console: http(s) and the same host:port as the Host header."""
    try:
        u = urlsplit(origin)
    except ValueError:
        return False
    if u.scheme not in ("http", "https") or not u.netloc or u.path not in ("", "/"):
        return False
    return _netloc(u.netloc, u.scheme) == _netloc(host, u.scheme)


def _netloc(netloc: str, scheme: str) -> str:
    netloc = netloc.strip().lower()
    default = ":443" if scheme == "https" else ":80"
    return netloc[: -len(default)] if netloc.endswith(default) else netloc


def query_token(query_string: bytes) -> str | None:
    for k, v in parse_qsl(query_string.decode("latin-1"), keep_blank_values=True):
        if k == "token":
            return v
    return None
