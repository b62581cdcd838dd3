"""FastAPI app factory: ``create_app(settings)``.

Routes: ``/`` the console page (``web/``; the login page until signed in), ``/login``,
``/healthz``, ``/api/v1/…`` (REST + the live websocket, documented at ``/docs``), ``/viser/``
viser's client with its websocket proxied. Every one of them sits behind
:class:`server.auth.SecurityMiddleware` (Host allow-list, authentication, Origin, roles, body size).
"""

from __future__ import annotations

import contextlib
import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import SQLAlchemyError

from .auth import Authenticator, SecurityMiddleware, new_token
from .console import Console
from .routers import api, login, viser_proxy
from .settings import WEB_DIR, Settings
from .store import SessionStore

log = logging.getLogger(__name__)

#: most characters of a validation message sent back (refusals never echo a large input)
MAX_ERROR_CHARS = 200


def validation_detail(exc: RequestValidationError) -> list[dict]:
    """FastAPI's validation errors without the offending input (it could be megabytes, or a
    secret), each message cut to :data:`MAX_ERROR_CHARS`; at most 20 of them."""
    out = []
    for e in exc.errors()[:20]:
        loc = [str(x)[:64] for x in e.get("loc", ())]
        out.append({"loc": loc, "msg": str(e.get("msg", ""))[:MAX_ERROR_CHARS], "type": str(e.get("type", ""))[:64]})
    return out


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the console app. Opens the store now, so an unusable database path fails here
    with :class:`server.store.StoreError` naming the path and why. With no operator token in
    ``settings`` one is generated (``settings.operator_token`` then holds it)."""
    settings = settings or Settings()
    if not settings.operator_token:
        settings.operator_token = new_token()
    auth = Authenticator(settings.operator_token, settings.reviewer_token, session_ttl_s=settings.session_ttl_s)
    store = SessionStore(settings.data_dir, settings.database_url)
    recovered = store.recover_interrupted()
    console = Console(settings, store)
    hub = console.hub
    hub.max_clients = settings.max_ws_clients
    store.add_health_listener(hub.audit_health_changed)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        if settings.viser and console.view is None:
            from .view3d import View3D

            console.view = View3D()
        await hub.start()
        try:
            yield
        finally:
            await hub.stop()
            console.close()
            store.close()

    app = FastAPI(title="Assent console", version="0.1.0", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Supervisory console for autonomous surgical gestures: sessions, "
                              "acknowledgements, emergency stop, review. Live control: websocket "
                              "`/api/v1/live` (see `server.hub`). Every route but `/healthz` and `/login` "
                              "needs `Authorization: Bearer TOKEN` or the signed-in page's cookie; "
                              "reviewers may only read, watch and press the emergency stop (403).")
    app.state.console = console
    app.state.settings = settings
    app.state.auth = auth
    app.state.recovered = recovered

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        return JSONResponse({"detail": validation_detail(exc)}, status_code=422)

    @app.exception_handler(SQLAlchemyError)
    async def _db_down(request: Request, exc: SQLAlchemyError):
        log.error("session database error on %s %s: %s", request.method, request.url.path,
                  type(getattr(exc, "orig", None) or exc).__name__)
        return JSONResponse({"detail": "the session database is unavailable; nothing was changed "
                                       "(the emergency stop still works)"}, status_code=503,
                            headers={"Retry-After": "2"})

    @app.get("/healthz", tags=["health"], summary="Liveness, store and audit-log check")
    def healthz():
        """Public (no token). ``audit_log.ok`` is false while events cannot be written (they are
        retried; motion is refused meanwhile)."""
        try:
            journal = store.journal_mode()
            db_ok = True
        except SQLAlchemyError:
            journal, db_ok = None, False
        audit = store.health()
        return {"status": "ok" if db_ok and audit["ok"] else "degraded", "database": store.engine.dialect.name,
                "database_reachable": db_ok, "journal_mode": journal,
                "audit_log": {k: audit[k] for k in ("ok", "pending", "failing_for_s", "last_error", "retries")},
                "viser": console.view is not None, "live_session": console.live.session_id
                if console.live is not None and console.live.running else None}

    @app.get("/docs", include_in_schema=False)
    def docs():
        """The API reference, rendered from /openapi.json by the page itself (FastAPI's Swagger UI
        would load its scripts from a CDN: nothing is fetched from outside at run time)."""
        return FileResponse(WEB_DIR / "docs.html")

    app.include_router(login.router)
    app.include_router(api.router, tags=["api"])
    app.include_router(viser_proxy.router)
    app.mount("/static", StaticFiles(directory=WEB_DIR), name="static")
    app.add_middleware(SecurityMiddleware, auth=auth, allowed_hosts=tuple(settings.allowed_hosts),
                       max_body_bytes=settings.max_body_bytes)
    return app
