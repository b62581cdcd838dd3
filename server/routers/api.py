"""REST API v1: scenes, sessions (start, list, review), acknowledge / click / abort / emergency stop, frames."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response, WebSocket
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from ..console import UV_LIMIT, Busy, Console, InputNotTaken, Refused, TaskMismatch, UnknownScene, check_uv
from ..schemas import AckBody, Listing, Problem, SessionCreate, SourceBody
from ..store import sessions_summary

router = APIRouter(prefix="/api/v1")

NOT_FOUND = {404: {"model": Problem, "description": "unknown session"}}
CONFLICT = {409: {"model": Problem, "description": "refused; nothing was changed"}}


def get_console(request: Request) -> Console:
    return request.app.state.console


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
                        409: {"model": Problem, "description": "a session is executing on the robot"},
                        **{422: {"description": "malformed body, unknown task, or a scene built for another task"}}})
def create_session(body: SessionCreate, console: Console = Depends(get_console)):
    """Start a session on the one robot: builds the scene, detects, plans, and waits for the
    surgeon's acknowledgement.

    There is one robot: starting a session while another one is **executing** a step is refused
    with 409 (abort it or press the emergency stop first). A session that is only waiting for an
    acknowledgement is aborted and superseded by the new one. The task must be the one the scene
    is built for (``GET /api/v1/scenes``): anything else is refused with 422 and nothing starts.
    """
    if body.task not in console.settings.tasks:
        raise HTTPException(422, f"unknown task {body.task!r}; known tasks: {', '.join(console.settings.tasks)}")
    try:
        return console.start_session(task=body.task, scene=body.scene, seed=body.seed)
    except UnknownScene as e:
        raise HTTPException(404, str(e.args[0])) from e
    except TaskMismatch as e:
        raise HTTPException(422, str(e)) from e
    except Busy as e:
        raise HTTPException(409, str(e)) from e


@router.get("/sessions", response_model=Listing, summary="List sessions, newest first")
def list_sessions(offset: int = Query(0, ge=0), limit: int = Query(100, ge=1, le=1000),
                  console: Console = Depends(get_console)):
    data, count = console.store.list_sessions(offset=offset, limit=limit)
    return {"data": data, "count": count}


@router.get("/sessions/{session_id}", responses=NOT_FOUND, summary="One session for review")
def get_session(session_id: str, console: Console = Depends(get_console)):
    """The session with scene, seed, versions (software, model sha256), every step (state
    history, plan digest), the plans, acknowledgements (source, latency in s), refused
    acknowledgements, outcome, metrics and its frames."""
    s = sessions_summary(console.store, session_id)
    if s is None:
        raise HTTPException(404, f"unknown session {session_id!r}")
    live = console.live
    s["live"] = live is not None and live.session_id == session_id and live.running
    if s["recording_path"]:
        s["replay_url"] = f"/viser/?playbackPath=/api/v1/sessions/{session_id}/recording"
    s.pop("recording_path", None)
    return s


@router.get("/sessions/{session_id}/events", response_model=Listing, responses=NOT_FOUND,
            summary="The session's append-only events")
def get_events(session_id: str, kind: list[str] | None = Query(None, description="only these kinds"),
               after: int = Query(0, ge=0, description="only events with seq > after"),
               limit: int = Query(10000, ge=1, le=100000), console: Console = Depends(get_console)):
    _session_or_404(console, session_id)
    data = console.store.events(session_id, kinds=kind, after_seq=after, limit=limit)
    return {"data": data, "count": len(data)}


def _live_command(console: Console, session_id: str):
    try:
        return console.require_live(session_id)
    except KeyError:
        raise HTTPException(404, f"unknown session {session_id!r}") from None
    except Refused as e:
        raise HTTPException(409, str(e)) from e


@router.post("/sessions/{session_id}/acknowledge", responses={**NOT_FOUND, **CONFLICT},
             summary="Acknowledge the step awaiting acknowledgement")
def acknowledge(session_id: str, body: AckBody, console: Console = Depends(get_console)):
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
    source: str = Field(default="api", min_length=1, max_length=64)


@router.post("/sessions/{session_id}/click", responses={
    **NOT_FOUND, **CONFLICT, 422: {"model": Problem, "description": "the click was refused (the reason says why: "
                                                                  "off the image, nothing near it) or is malformed"}},
             summary="Answer the gesture's request for a click on the left image")
def click(session_id: str, body: ClickBody, console: Console = Depends(get_console)):
    """For a gesture that asks the surgeon to click (e.g. a thread's cut tip): answers with the plan
    made from the click (200), or refuses it with the reason (422); 409 when no click is awaited."""
    try:
        uv = check_uv(body.uv)
    except ValueError as e:
        raise HTTPException(422, str(e)) from e
    _live_command(console, session_id)
    try:
        return console.click(session_id, uv, body.source)
    except InputNotTaken as e:
        raise HTTPException(422, str(e)) from e
    except Refused as e:
        raise HTTPException(409, str(e)) from e


@router.post("/sessions/{session_id}/abort", responses={**NOT_FOUND, **CONFLICT}, summary="Abort the session")
def abort(session_id: str, body: SourceBody | None = None, console: Console = Depends(get_console)):
    sup = _live_command(console, session_id)
    sup.abort((body or SourceBody()).source)
    return {"accepted": True}


@router.post("/sessions/{session_id}/emergency-stop", responses={**NOT_FOUND, **CONFLICT},
             summary="Emergency stop: the tool holds, the step is aborted")
def emergency_stop(session_id: str, body: SourceBody | None = None, console: Console = Depends(get_console)):
    sup = _live_command(console, session_id)
    sup.emergency_stop((body or SourceBody()).source)
    return {"accepted": True}


@router.get("/sessions/{session_id}/frames", response_model=Listing, responses=NOT_FOUND,
            summary="Key frames stored with the session")
def list_frames(session_id: str, console: Console = Depends(get_console)):
    _session_or_404(console, session_id)
    data = [{**{k: v for k, v in f.items() if k != "path"},
             "url": f"/api/v1/sessions/{session_id}/frames/{f['id']}"} for f in console.store.frames(session_id)]
    return {"data": data, "count": len(data)}


@router.get("/sessions/{session_id}/frames/{frame_id}", responses=NOT_FOUND, summary="Download a frame")
def get_frame(session_id: str, frame_id: int, console: Console = Depends(get_console)):
    _session_or_404(console, session_id)
    f = console.store.frame_file(session_id, frame_id)
    if f is None or not f[0].is_file():
        raise HTTPException(404, f"session {session_id!r} has no frame {frame_id}")
    return FileResponse(f[0], media_type=f[1])


@router.get("/sessions/{session_id}/recording", responses=NOT_FOUND,
            summary="The session's viser recording (replay: /viser/?playbackPath=this URL)")
def get_recording(session_id: str, console: Console = Depends(get_console)):
    _session_or_404(console, session_id)
    p = console.store.recording_file(session_id)
    if p is None or not p.is_file():
        raise HTTPException(404, f"session {session_id!r} has no recording (yet)")
    return FileResponse(p, media_type="application/octet-stream", filename=f"{session_id}.viser")


@router.get("/live/status", summary="The live session: snapshot, control holder, measured period")
def live_status(console: Console = Depends(get_console)):
    return {**console.live_state(), "control": console.hub.control_info(None)}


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
