"""REST API v1: scenes, sessions (start, list, review), acknowledge / click / abort / emergency stop, frames.

Every route needs an authenticated principal (:mod:`server.auth`). One router-level dependency,
:func:`guard`, applies to every route here, present and future: a state-changing request
(anything but GET/HEAD) needs the operator role and **the control lease** — while a page holds
control, only requests from that page's login may act (others get 409 naming the holder) — and a
writable audit log (503 otherwise). The emergency stop is exempt from all three: any
authenticated client may press it, whoever holds control, also when the database is down.
Path and query parameters are bounded (ids by length and character set, integers to 32 bits),
and no response carries a file-system path of the server (:func:`redact_paths`).
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from pathlib import Path as FsPath
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Response, WebSocket
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.requests import HTTPConnection

from ..auth import principal_of
from ..console import UV_LIMIT, Busy, Console, InputNotTaken, Refused, TaskMismatch, UnknownScene, check_uv
from ..review import FilterError, analytics, parse_filter, to_csv
from ..schemas import INT32_MAX, AckBody, Listing, PlanEditBody, Problem, SessionCreate, Source, SourceBody
from ..settings import REPO_ROOT
from ..store import sessions_summary

#: routes (by name) any authenticated client may call whoever holds control
STOP_ROUTES = frozenset({"emergency_stop", "emergency_stop_running"})

_KIND = re.compile(r"[a-z0-9_]{1,64}")
SessionPath = Annotated[str, Path(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:-]*$",
                                  description="session id")]


def guard(conn: HTTPConnection) -> None:
    """Role, control lease and audit log for every state-changing request (module docstring)."""
    if conn.scope["type"] != "http":
        return  # websockets: server.hub applies the same rules per message
    principal = principal_of(conn)
    if principal is None:
        raise HTTPException(401, "authentication required")
    method = conn.scope.get("method", "GET")
    route = conn.scope.get("route")
    if method in ("GET", "HEAD") or getattr(route, "name", None) in STOP_ROUTES:
        return
    if not principal.operator:
        raise HTTPException(403, "reviewers may read and watch, and press the emergency stop; nothing else")
    console: Console = conn.app.state.console
    why = console.hub.lease_refusal(principal)
    if why is not None:
        raise HTTPException(409, why)
    if getattr(route, "name", None) != "abort":  # aborting stops the robot: always allowed
        why = console.hub.audit_refusal()
        if why is not None:
            raise HTTPException(503, why, headers={"Retry-After": "2"})


router = APIRouter(prefix="/api/v1", dependencies=[Depends(guard)],
                   responses={401: {"model": Problem, "description": "not signed in"},
                              403: {"model": Problem, "description": "a reviewer, or another origin"}})

NOT_FOUND = {404: {"model": Problem, "description": "unknown session"}}
CONFLICT = {409: {"model": Problem, "description": "refused (control held by another console, or the "
                                                    "step/digest is not the one awaiting); nothing was changed"},
            503: {"model": Problem, "description": "the audit log cannot be written; nothing was changed"}}


def get_console(request: Request) -> Console:
    return request.app.state.console


def _path_roots() -> list[tuple[str, str]]:
    """Server paths that must not appear in a response → what they are shown as."""
    roots: dict[str, str] = {}
    for p, shown in ((REPO_ROOT, ""), (sys.prefix, "<python>/"), (sys.base_prefix, "<python>/"),
                     (sys.exec_prefix, "<python>/"), (tempfile.gettempdir(), "<tmp>/"),
                     (os.path.expanduser("~"), "<home>/")):
        if p and len(str(p)) > 1:
            roots[str(p).rstrip("/") + "/"] = shown
            roots[str(FsPath(p).resolve()).rstrip("/") + "/"] = shown
    return sorted(roots.items(), key=lambda kv: -len(kv[0]))


def redact_paths(x: Any, roots: list[tuple[str, str]]) -> Any:
    """``x`` with every server path prefix replaced (repo-relative paths stay, e.g. ``models/flap_unet.pt``)."""
    if isinstance(x, str):
        if "/" in x:
            for root, shown in roots:
                if root in x:
                    x = x.replace(root, shown)
        return x
    if isinstance(x, dict):
        return {k: redact_paths(v, roots) for k, v in x.items()}
    if isinstance(x, list):
        return [redact_paths(v, roots) for v in x]
    return x


def _roots(console: Console) -> list[tuple[str, str]]:
    data = str(FsPath(console.store.data_dir).resolve()).rstrip("/") + "/"
    return sorted([*_path_roots(), (data, "<data>/")], key=lambda kv: -len(kv[0]))


def _session_or_404(console: Console, session_id: str) -> dict:
    s = console.store.get_session(session_id)
    if s is None:
        raise HTTPException(404, f"unknown session {session_id!r}")
    return s


@router.get("/scenes", response_model=Listing, summary="Scenes a session can run, with the task each is built for")
def list_scenes(console: Console = Depends(get_console)):
    """Each scene's ``name`` and ``task`` (the gesture kind it is built for: a session of that
    scene must name that task)."""
    data = console.scenes()
    return {"data": data, "count": len(data)}


@router.post("/sessions", status_code=201, summary="Start a session",
             responses={404: {"model": Problem, "description": "unknown scene (names the known ones)"},
                        **CONFLICT, 422: {"description": "malformed body, unknown task, or a scene built for another task"}})
def create_session(body: SessionCreate, console: Console = Depends(get_console)):
    """Start a session on the one robot: builds the scene, detects, plans, and waits for the
    surgeon's acknowledgement.

    There is one robot: starting a session while another one is **executing** a step is refused
    with 409 (abort it or press the emergency stop first), and so is a start by anyone but the
    page holding control. A session that is only waiting for an acknowledgement is aborted and
    superseded by the new one. The task must be the one the scene is built for
    (``GET /api/v1/scenes``): anything else is refused with 422 and nothing starts.
    """
    if body.task not in console.settings.tasks:
        raise HTTPException(422, f"unknown task {body.task!r}; known tasks: {', '.join(console.settings.tasks)}")
    try:
        s = console.start_session(task=body.task, scene=body.scene, seed=body.seed)
    except UnknownScene as e:
        raise HTTPException(404, str(e.args[0])) from e
    except TaskMismatch as e:
        raise HTTPException(422, str(e)) from e
    except Busy as e:
        raise HTTPException(409, str(e)) from e
    return redact_paths(s, _roots(console))


_FILTER_DOC = {
    "task": "only sessions of this gesture (e.g. retraction, thread-grasp)",
    "gesture": "another name of task",
    "scene": "only sessions of this scene",
    "outcome": "only sessions with this outcome (done, failed, aborted, emergency_stop, interrupted, …; "
               "running for sessions that have not ended)",
    "from": "created at or after (ISO 8601 date or date-time, UTC unless an offset is given)",
    "to": "created before (a date alone: up to the end of that day)",
}


def _filter_of(request: Request, also: tuple[str, ...] = ()):
    """The request's session filter (server.review); unknown names or bad values → 422 naming them."""
    try:
        return parse_filter(request.query_params.multi_items(), also=also)
    except FilterError as e:
        raise HTTPException(422, str(e)) from e


@router.get("/sessions", response_model=Listing, summary="List sessions, newest first (filtered, paged)",
            responses={422: {"model": Problem, "description": "an unknown filter, a bad value or bad paging "
                                                              "(the reason names it)"}})
def list_sessions(request: Request, offset: int = Query(0, ge=0, le=INT32_MAX),
                  limit: int = Query(100, ge=1, le=1000),
                  task: str | None = Query(None, max_length=128, description=_FILTER_DOC["task"]),
                  gesture: str | None = Query(None, max_length=128, description=_FILTER_DOC["gesture"]),
                  scene: str | None = Query(None, max_length=128, description=_FILTER_DOC["scene"]),
                  outcome: str | None = Query(None, max_length=64, description=_FILTER_DOC["outcome"]),
                  from_: str | None = Query(None, alias="from", max_length=40, description=_FILTER_DOC["from"]),
                  to: str | None = Query(None, max_length=40, description=_FILTER_DOC["to"]),
                  console: Console = Depends(get_console)):
    """``count`` is the number of sessions matching the filters (all pages); ``data`` one page of
    them (``offset``, ``limit``)."""
    where = _filter_of(request, also=("offset", "limit"))
    data, count = console.store.list_sessions(offset=offset, limit=limit, where=where)
    return {"data": redact_paths(data, _roots(console)), "count": count}


@router.get("/analytics", summary="Figures per gesture and scene across sessions (JSON or CSV)",
            responses={200: {"content": {"text/csv": {}}, "description": "rows (JSON listing, or CSV with "
                                                                          "format=csv) and their columns"},
                       422: {"model": Problem, "description": "an unknown filter or a bad value (named)"}})
def get_analytics(request: Request,
                  format: str = Query("json", pattern="^(json|csv)$", description="json (default) or csv"),
                  task: str | None = Query(None, max_length=128, description=_FILTER_DOC["task"]),
                  gesture: str | None = Query(None, max_length=128, description=_FILTER_DOC["gesture"]),
                  scene: str | None = Query(None, max_length=128, description=_FILTER_DOC["scene"]),
                  outcome: str | None = Query(None, max_length=64, description=_FILTER_DOC["outcome"]),
                  from_: str | None = Query(None, alias="from", max_length=40, description=_FILTER_DOC["from"]),
                  to: str | None = Query(None, max_length=40, description=_FILTER_DOC["to"]),
                  console: Console = Depends(get_console)):
    """One row per gesture and scene (``scope: scene``) and one per gesture over all its scenes
    (``scope: gesture``): sessions, success rate, acknowledgement latency (median, p90, s), and the
    gesture's own figures (visible-background gain; grasp success, trials, E3; errors against ground
    truth such as suture parameter errors) as ``<figure>_mean``, ``_median``, ``_n``. ``columns``
    gives each column's unit. ``format=csv`` exports the same rows (see ``server.review``)."""
    where = _filter_of(request, also=("format",))
    sessions, acks = console.store.analytics_input(where)
    result = redact_paths(analytics(sessions, acks), _roots(console))
    if format == "csv":
        return Response(to_csv(result), media_type="text/csv; charset=utf-8",
                        headers={"Content-Disposition": 'attachment; filename="assent-analytics.csv"'})
    return result


@router.get("/sessions/{session_id}", responses=NOT_FOUND, summary="One session for review")
def get_session(session_id: SessionPath, console: Console = Depends(get_console)):
    """The session with scene, seed, versions (software, model sha256), every step (state
    history, plan digest), the plans, acknowledgements (source, latency in s), refused
    acknowledgements, outcome, metrics and its frames. ``outcome`` is ``interrupted`` for a
    session a crash left running (ended at its last event's time)."""
    s = sessions_summary(console.store, session_id)
    if s is None:
        raise HTTPException(404, f"unknown session {session_id!r}")
    live = console.live
    s["live"] = live is not None and live.session_id == session_id and live.running
    if s["recording_path"]:
        s["replay_url"] = f"/viser/?playbackPath=/api/v1/sessions/{session_id}/recording"
    s.pop("recording_path", None)
    return redact_paths(s, _roots(console))


@router.get("/sessions/{session_id}/events", response_model=Listing, responses=NOT_FOUND,
            summary="The session's append-only events")
def get_events(session_id: SessionPath,
               kind: list[str] | None = Query(None, description="only these kinds (at most 32, each ≤ 64 "
                                                                 "characters of a-z, 0-9, _)"),
               after: int = Query(0, ge=0, le=INT32_MAX, description="only events with seq > after"),
               limit: int = Query(10000, ge=1, le=100000), console: Console = Depends(get_console)):
    if kind is not None and (len(kind) > 32 or not all(_KIND.fullmatch(k) for k in kind)):
        raise HTTPException(422, "kind: at most 32 kinds, each 1–64 characters of a-z, 0-9 and _")
    _session_or_404(console, session_id)
    data = console.store.events(session_id, kinds=kind, after_seq=after, limit=limit)
    return {"data": redact_paths(data, _roots(console)), "count": len(data)}


def _live_command(console: Console, session_id: str):
    try:
        return console.require_live(session_id)
    except KeyError:
        raise HTTPException(404, f"unknown session {session_id!r}") from None
    except Refused as e:
        raise HTTPException(409, str(e)) from e


@router.post("/sessions/{session_id}/acknowledge", responses={**NOT_FOUND, **CONFLICT},
             summary="Acknowledge the step awaiting acknowledgement")
def acknowledge(session_id: SessionPath, body: AckBody, console: Console = Depends(get_console)):
    """Accepted only for the step that is awaiting acknowledgement and only with the digest of
    the plan that was shown; anything else is refused with 409 and the reason, and nothing moves."""
    _live_command(console, session_id)
    try:
        return console.acknowledge(body.step_id, body.digest, f"{body.source}", session_id=session_id)
    except Refused as e:
        raise HTTPException(409, str(e)) from e


# finiteness and bounds are checked by the endpoint (console.check_uv): a NaN echoed back in a
# validation error would not serialise as JSON
Pixel = Annotated[float, Field(allow_inf_nan=True, json_schema_extra={"minimum": -UV_LIMIT, "maximum": UV_LIMIT})]


class ClickBody(BaseModel):
    """A click on the live left image: ``{"uv": [u, v]}`` in pixels (u to the right, v down), finite
    and within ±10 000 px."""

    model_config = ConfigDict(extra="forbid")
    uv: tuple[Pixel, Pixel] = Field(examples=[[312.5, 240.0]], description="left-image pixel (u, v)")
    source: Source = "api"


@router.post("/sessions/{session_id}/click", responses={
    **NOT_FOUND, **CONFLICT, 422: {"model": Problem, "description": "the click was refused (the reason says why: "
                                                                  "off the image, nothing near it) or is malformed"}},
             summary="Answer the gesture's request for a click on the left image")
def click(session_id: SessionPath, body: ClickBody, console: Console = Depends(get_console)):
    """For a gesture that asks the surgeon to click (e.g. a thread's cut tip): answers with the plan
    made from the click (200), or refuses it with the reason (422); 409 when no click is awaited."""
    try:
        uv = check_uv(body.uv)
    except ValueError as e:
        raise HTTPException(422, str(e)) from e
    _live_command(console, session_id)
    try:
        return redact_paths(console.click(session_id, uv, body.source), _roots(console))
    except InputNotTaken as e:
        raise HTTPException(422, str(e)) from e
    except Refused as e:
        raise HTTPException(409, str(e)) from e


@router.post("/sessions/{session_id}/plan/edit", responses={
    **NOT_FOUND, **CONFLICT, 422: {"model": Problem, "description": "the edit was refused (the reason says why: "
                                                                  "off the flap's border, out of reach, …) or is malformed"}},
             summary="Edit the plan shown before acknowledging it")
def edit_plan(session_id: SessionPath, body: PlanEditBody, console: Console = Depends(get_console)):
    """Re-plans with the surgeon's edit under the gesture's own rules and answers with the edited
    plan (200: a new digest, which the acknowledgement must name; the session stores both plans and
    the edit), or the reason it refuses (422: nothing changes); 409 for a plan that is no longer the
    one shown or whose first step was already acknowledged."""
    _live_command(console, session_id)
    try:
        return redact_paths(console.edit_plan(session_id, body.digest, dict(body.edit), body.source), _roots(console))
    except InputNotTaken as e:
        raise HTTPException(422, str(e)) from e
    except Refused as e:
        raise HTTPException(409, str(e)) from e


@router.post("/sessions/{session_id}/abort", responses={**NOT_FOUND, **CONFLICT}, summary="Abort the session")
def abort(session_id: SessionPath, body: SourceBody | None = None, console: Console = Depends(get_console)):
    sup = _live_command(console, session_id)
    sup.abort((body or SourceBody()).source)
    return {"accepted": True}


def _estop(console: Console, source: str) -> dict | None:
    """Stop whatever runs (no database access: works when the database is down)."""
    live = console.live
    sup = console.supervisor()
    if sup is None or live is None:
        return None
    sup.emergency_stop(source)
    return {"accepted": True, "session_id": live.session_id}


@router.post("/sessions/{session_id}/emergency-stop", responses=NOT_FOUND,
             summary="Emergency stop: the tool holds, the step is aborted")
def emergency_stop(session_id: SessionPath, request: Request, body: SourceBody | None = None,
                   console: Console = Depends(get_console)):
    """Any authenticated client (reviewers too), whoever holds control. It stops what runs on the
    robot even when the named session is not the running one (the reply's ``session_id`` says
    which was stopped); with nothing running it answers 409 (404 for an unknown session)."""
    p = principal_of(request)
    source = f"{(body or SourceBody()).source}@{p.role if p else '?'}"
    live = console.live
    stopped = _estop(console, source)
    if stopped is not None:
        if live is not None and live.session_id != session_id:
            stopped["note"] = f"session {session_id} is not running; the running session {live.session_id} was stopped"
        return stopped
    _session_or_404(console, session_id)
    raise HTTPException(409, f"session {session_id} is not running: the robot is not moving")


@router.post("/emergency-stop", summary="Emergency stop of whatever runs on the robot",
             responses={409: {"model": Problem, "description": "nothing is running"}})
def emergency_stop_running(request: Request, body: SourceBody | None = None, console: Console = Depends(get_console)):
    p = principal_of(request)
    stopped = _estop(console, f"{(body or SourceBody()).source}@{p.role if p else '?'}")
    if stopped is None:
        raise HTTPException(409, "no session is running: the robot is not moving")
    return stopped


@router.get("/sessions/{session_id}/frames", response_model=Listing, responses=NOT_FOUND,
            summary="Key frames stored with the session")
def list_frames(session_id: SessionPath, console: Console = Depends(get_console)):
    _session_or_404(console, session_id)
    data = [{**{k: v for k, v in f.items() if k != "path"},
             "url": f"/api/v1/sessions/{session_id}/frames/{f['id']}"} for f in console.store.frames(session_id)]
    return {"data": data, "count": len(data)}


@router.get("/sessions/{session_id}/frames/{frame_id}", responses=NOT_FOUND, summary="Download a frame")
def get_frame(session_id: SessionPath, frame_id: int = Path(ge=1, le=INT32_MAX), console: Console = Depends(get_console)):
    _session_or_404(console, session_id)
    f = console.store.frame_file(session_id, frame_id)
    if f is None or not f[0].is_file():
        raise HTTPException(404, f"session {session_id!r} has no frame {frame_id}")
    return FileResponse(f[0], media_type=f[1])


@router.get("/sessions/{session_id}/recording", responses=NOT_FOUND,
            summary="The session's viser recording (replay: /viser/?playbackPath=this URL)")
def get_recording(session_id: SessionPath, console: Console = Depends(get_console)):
    _session_or_404(console, session_id)
    p = console.store.recording_file(session_id)
    if p is None or not p.is_file():
        raise HTTPException(404, f"session {session_id!r} has no recording (yet)")
    return FileResponse(p, media_type="application/octet-stream", filename=f"{session_id}.viser")


@router.get("/live/status", summary="The live session: snapshot, control holder, measured period, audit log")
def live_status(console: Console = Depends(get_console)):
    return redact_paths({**console.live_state(), "control": console.hub.control_info(None),
                         "audit": console.hub.audit_view()}, _roots(console))


@router.get("/live/mask.png", summary="A mask of the current plan's view as a translucent overlay")
def live_mask(id: str | None = Query(None, max_length=64, description="the mask primitive's id (default: the first)"),
              console: Console = Depends(get_console)):
    png = console.mask_png(id)
    if png is None:
        raise HTTPException(404, "no such mask in the current plan" if id else "the current plan has no mask")
    return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})


@router.websocket("/live")
async def live_ws(ws: WebSocket):
    """Pedal press/release, heartbeat, take control; state and the camera stream pushed (see server.hub)."""
    await ws.app.state.console.hub.serve(ws)
