"""Signing in: ``/`` (the console, or the login page), ``/review`` (likewise), ``/?token=…``, ``/login``,
``/logout``, ``/api/v1/whoami``.

``/?token=TOKEN`` (the URL ``assent serve`` prints) exchanges the token for a session cookie and
redirects to ``/`` (303), so the token leaves the address bar; a wrong token redirects to
``/login?failed=1``. The login page posts ``{"token": …}`` to ``/login``. Scripts skip all this and
send ``Authorization: Bearer TOKEN``.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from ..auth import COOKIE, clear_cookie, cookie_value, principal_of, query_token, session_cookie
from ..settings import WEB_DIR

router = APIRouter()


class LoginBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    token: str = Field(min_length=1, max_length=512, description="the operator or reviewer token")


def _secure(request: Request) -> bool:
    return request.url.scheme == "https"


def _login_page(status: int = 200) -> FileResponse:
    return FileResponse(WEB_DIR / "login.html", status_code=status, headers={"Cache-Control": "no-store"})


@router.get("/", include_in_schema=False)
def index(request: Request):
    auth = request.app.state.auth
    token = query_token(request.scope.get("query_string", b""))
    if token is not None:
        got = auth.login(token)
        if got is None:
            return RedirectResponse("/login?failed=1", status_code=303)
        resp = RedirectResponse("/", status_code=303)
        resp.headers["set-cookie"] = session_cookie(got[0], max_age=auth.session_ttl_s, secure=_secure(request))
        resp.headers["cache-control"] = "no-store"
        return resp
    if principal_of(request) is None:
        return _login_page(401)
    return FileResponse(WEB_DIR / "index.html", headers={"Cache-Control": "no-store"})


@router.get("/review", include_in_schema=False)
def review_page(request: Request):
    """The review page (sessions, analytics, timeline and replay): the login page until signed in."""
    if principal_of(request) is None:
        return _login_page(401)
    return FileResponse(WEB_DIR / "review.html", headers={"Cache-Control": "no-store"})


@router.get("/login", include_in_schema=False)
def login_page():
    return _login_page()


@router.post("/login", summary="Sign in: exchange a token for a session cookie", tags=["auth"],
             responses={401: {"description": "the token was not accepted"}})
def login(body: LoginBody, request: Request):
    auth = request.app.state.auth
    got = auth.login(body.token)
    if got is None:
        raise HTTPException(401, "the token was not accepted")
    resp = JSONResponse({"role": got[1]})
    resp.headers["set-cookie"] = session_cookie(got[0], max_age=auth.session_ttl_s, secure=_secure(request))
    return resp


@router.post("/logout", summary="Sign out (forget this page's session cookie)", tags=["auth"])
def logout(request: Request):
    request.app.state.auth.logout(cookie_value(request.headers.get("cookie", ""), COOKIE))
    resp = Response(status_code=204)
    resp.headers["set-cookie"] = clear_cookie(_secure(request))
    return resp


@router.get("/api/v1/whoami", summary="The signed-in role", tags=["auth"])
def whoami(request: Request):
    p = principal_of(request)
    if p is None:  # the middleware lets no one unauthenticated this far; defence in depth
        raise HTTPException(401, "authentication required")
    return {"role": p.role, "via": p.via}
