"""viser's bundled client served at ``/viser/`` and its websocket proxied at ``/viser``.

The client (``viser/client/build/index.html``, a single file) derives its websocket URL from the
page's own URL (``ws://<host>/viser`` for ``/viser/``), so serving it here and relaying that
websocket to the ViserServer bound to 127.0.0.1 on an internal port puts the 3D view on the
console's origin: one port serves everything and the console page can listen to keydown/keyup
inside the viser iframe. ``/viser/?playbackPath=/api/v1/sessions/<id>/recording`` replays a
stored session in the same client.

The client page gets two scripts of the console's own first: ``/static/viser-pace.js`` paces
viser's WebGL frame loop (react-three-fiber draws on every animation frame, 60 Hz; with software
WebGL that starved the page's key handling), and ``/static/viser-layout.js`` keeps viser's desktop
layout in the console's narrow 3D column (its mobile bottom sheet covered the view); see those files.

The websocket and the client files are authenticated and Origin-checked like every other route
(:class:`server.auth.SecurityMiddleware`); messages from the browser larger than
:data:`MAX_FROM_BROWSER` bytes are not relayed (viser's own server has no limits of its own).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from pathlib import Path

import viser
import websockets
from fastapi import APIRouter, HTTPException, WebSocket
from fastapi.responses import FileResponse, RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import connect as ws_connect

from ..auth import principal_of

log = logging.getLogger(__name__)
router = APIRouter()
#: largest message relayed from the browser to viser (camera and GUI updates are small)
MAX_FROM_BROWSER = 1 << 20
CLIENT_BUILD = Path(viser.__file__).resolve().parent / "client" / "build"
#: inserted at the top of viser's ``<head>``: run before viser's own script
PACE_SCRIPT = b'<script src="/static/viser-pace.js"></script><script src="/static/viser-layout.js"></script>'
_index: bytes | None = None


def client_index() -> bytes:
    """viser's ``index.html`` with :data:`PACE_SCRIPT` first in its head (read once)."""
    global _index
    if _index is None:
        html = (CLIENT_BUILD / "index.html").read_bytes()
        head = html.find(b"<head>")
        if head < 0:
            raise RuntimeError("viser's client index.html has no <head>: the pinned viser changed")
        _index = html[: head + 6] + PACE_SCRIPT + html[head + 6:]
    return _index


@router.get("/viser", include_in_schema=False)
def viser_redirect():
    return RedirectResponse("/viser/")


@router.get("/viser/", include_in_schema=False)
@router.get("/viser/{path:path}", include_in_schema=False)
def viser_client(path: str = "index.html"):
    target = (CLIENT_BUILD / (path or "index.html")).resolve()
    if CLIENT_BUILD.resolve() not in target.parents or not target.is_file():
        raise HTTPException(404, f"no such viser client file {path!r}")
    if target == (CLIENT_BUILD / "index.html").resolve():
        return Response(client_index(), media_type="text/html")
    return FileResponse(target)


@router.websocket("/viser")
async def viser_ws(ws: WebSocket):
    if principal_of(ws) is None:  # the middleware refuses these; defence in depth
        await ws.close(code=1008, reason="authentication required")
        return
    view = ws.app.state.console.view
    if view is None:
        await ws.close(code=1011, reason="the 3D view is disabled")
        return
    offered = ws.scope.get("subprotocols") or []
    proto = next((p for p in offered if p.startswith("viser-v")), None)
    await ws.accept(subprotocol=proto)
    url = f"ws://127.0.0.1:{view.port}"
    try:
        async with ws_connect(
                url, subprotocols=[proto] if proto else None, max_size=None, compression=None,
                open_timeout=10, ping_interval=None) as upstream:

            async def to_browser():
                async for m in upstream:
                    if isinstance(m, bytes):
                        await ws.send_bytes(m)
                    else:
                        await ws.send_text(m)

            async def to_viser():
                while True:
                    m = await ws.receive()
                    if m["type"] == "websocket.disconnect":
                        return
                    data = m.get("bytes") if m.get("bytes") is not None else m.get("text")
                    if data is None:
                        continue
                    if len(data) > MAX_FROM_BROWSER:
                        log.warning("viser proxy: a %d-byte message from the browser was not relayed", len(data))
                        continue
                    await upstream.send(data)

            tasks = [asyncio.create_task(to_browser()), asyncio.create_task(to_viser())]
            done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in pending:
                t.cancel()
            for t in done:
                if t.exception() and not isinstance(t.exception(), (WebSocketDisconnect,
                                                                    websockets.ConnectionClosed)):
                    log.warning("viser proxy: %r", t.exception())
    except (OSError, websockets.InvalidHandshake) as e:
        log.warning("viser proxy could not reach %s: %s", url, e)
    finally:
        with contextlib.suppress(Exception):
            await ws.close()
