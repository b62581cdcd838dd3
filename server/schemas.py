"""Pydantic models at the HTTP and websocket edge only (the domain uses frozen dataclasses).

Every string has a length limit and a character set (no NUL or other control characters), every
integer bounds: a request the database could not store, or a value that would overflow a 64-bit
column, is refused with 422 before anything runs.

Live websocket messages (:data:`WS_MESSAGES`) are validated the same way, strictly (``pressed``
must be a JSON boolean, unknown fields are refused). A message class says whether it *acts* on
the session (``acts``: the sender must hold control and name the running session in
``session_id``) and whether a reviewer may send it (``reviewer``). A new message type is one
more class registered in :data:`WS_MESSAGES`; the hub's generic checks then apply to it.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

#: printable text: no NUL, no other C0/C1 control characters
_TEXT = r"^[^\x00-\x1f\x7f-\x9f]*$"
#: identifiers: session ids, step ids
_ID = r"^[A-Za-z0-9][A-Za-z0-9_.:-]*$"

SessionId = Annotated[str, StringConstraints(min_length=1, max_length=32, pattern=_ID)]
StepId = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=_ID)]
Digest = Annotated[str, StringConstraints(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_-]+$")]
Source = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=_TEXT)]
Name = Annotated[str, StringConstraints(min_length=1, max_length=64, pattern=_ID)]
SceneName = Annotated[str, StringConstraints(min_length=1, max_length=128, pattern=_ID)]
#: a left-image pixel coordinate (finite, within ±10 000 px)
Pixel = Annotated[float, Field(ge=-10_000, le=10_000, allow_inf_nan=False)]
#: bounds of integers that reach the database (32-bit columns)
INT32_MAX = 2**31 - 1


class SessionCreate(BaseModel):
    """Start a session: ``{"task": "retraction", "scene": "flap-left", "seed": 7}``."""

    model_config = ConfigDict(extra="forbid")
    task: Name = Field(examples=["retraction"], description="gesture to run")
    scene: SceneName = Field(examples=["flap-left"], description="a name from GET /api/v1/scenes")
    seed: int = Field(ge=0, le=INT32_MAX, strict=True, examples=[7], description="scene seed (reproducible)")


class AckBody(BaseModel):
    """Acknowledge the step awaiting acknowledgement, naming the plan digest that was shown."""

    model_config = ConfigDict(extra="forbid")
    step_id: StepId
    digest: Digest
    source: Source = "api"


class PlanEditBody(BaseModel):
    """The surgeon's edit of the plan shown, before its first step is acknowledged: ``digest`` names
    the plan edited; ``edit`` what changes, per gesture — retraction ``{"GP_px": [u, v]}`` and/or
    ``{"direction_deg": a}``, thread grasping ``{"grasp_distance_mm": d}``, suturing ``{"entry_px": [u, v]}`` /
    ``{"exit_px": [u, v]}`` or ``{"e_in_mm": e}`` / ``{"e_out_mm": e}``, the reach fake
    ``{"target_px": [u, v]}`` (at most 8 fields, numbers or lists of at most 8 numbers)."""

    model_config = ConfigDict(extra="forbid")
    digest: Digest
    edit: dict[Annotated[str, StringConstraints(min_length=1, max_length=32, pattern=r"^[A-Za-z][A-Za-z0-9_]*$")],
               Annotated[float, Field(allow_inf_nan=False)]
               | Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(max_length=8)]] = Field(
        max_length=8, examples=[{"GP_px": [330.0, 250.0]}])
    source: Source = "api"


class DisturbBody(BaseModel):
    """Slide the scene's flap or thread by ``offset_mm`` (world x, y; mm, each within ±20)."""

    model_config = ConfigDict(extra="forbid")
    offset_mm: tuple[Annotated[float, Field(ge=-20, le=20, allow_inf_nan=False)],
                     Annotated[float, Field(ge=-20, le=20, allow_inf_nan=False)]]
    source: Source = "api"


class SourceBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    source: Source = "api"


class Listing(BaseModel):
    data: list[dict[str, Any]]
    count: int


class Problem(BaseModel):
    detail: str


# ------------------------------------------------------------------------ live websocket messages
class WsMessage(BaseModel):
    """Base of the live websocket's client → server messages (strict: no coercion, no extras)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    #: the session the page shows (required where the message acts; the page adds it to every message)
    session_id: SessionId | None = None
    #: acts on the session: the sender must hold control and name the running session
    acts: ClassVar[bool] = False
    #: a reviewer may send it
    reviewer: ClassVar[bool] = False


class TakeControl(WsMessage):
    type: Literal["take_control"]


class ReleaseControl(WsMessage):
    type: Literal["release_control"]
    #: why the page lets go (shown to the others), e.g. "the page was hidden during a moving step"
    reason: Source | None = None


class Heartbeat(WsMessage):
    type: Literal["heartbeat"]


class Pedal(WsMessage):
    """A press acts (and names the session); a release is always applied, whatever it names."""

    type: Literal["pedal"]
    pressed: bool
    source: Source = "console"
    step_id: StepId | None = None
    digest: Digest | None = None

    @property
    def acts_now(self) -> bool:
        return self.pressed


class Ack(WsMessage):
    acts: ClassVar[bool] = True
    type: Literal["ack"]
    step_id: StepId
    digest: Digest
    source: Source = "console"


class Estop(WsMessage):
    """Never refused for the session it names: it stops whatever runs on the robot."""

    reviewer: ClassVar[bool] = True
    type: Literal["estop"]
    source: Source = "key:Escape"


class Abort(WsMessage):
    acts: ClassVar[bool] = True
    type: Literal["abort"]
    source: Source = "console"


class InputMsg(WsMessage):
    """A click on the live left image (``uv``, pixels) or a choice among the offered options
    (``value``) while the gesture asks for one (``AskInput``)."""

    acts: ClassVar[bool] = True
    type: Literal["input"]
    kind: Literal["click", "choice"]
    uv: Annotated[list[Pixel], Field(min_length=2, max_length=2)] | None = None
    value: Name | None = None
    source: Source = "console"


#: message type → its model; the hub validates every message against it
WS_MESSAGES: dict[str, type[WsMessage]] = {
    "take_control": TakeControl, "release_control": ReleaseControl, "heartbeat": Heartbeat,
    "pedal": Pedal, "ack": Ack, "estop": Estop, "abort": Abort, "input": InputMsg,
}


def acts(msg: WsMessage) -> bool:
    """Whether this message acts on the session (needs control and the running session's id)."""
    return bool(getattr(msg, "acts_now", msg.acts))
