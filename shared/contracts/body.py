"""The body contract: what every body (simulator, real robot, replayed recording) answers.

``observe``, ``act`` and ``drive`` take and return these models, so the planner, perception and the
brain drive any body the same way; a body adds its own skills beside them (the simulator's
``reset`` and ``truth``).
"""

from __future__ import annotations

import time
from enum import Enum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Discriminator, Field, Tag, ValidationInfo, field_validator, model_validator

from agentvln.shared.contracts.fields import FiniteFloat
from agentvln.shared.messages import BodyGeometry, BodyState, CameraView, RGBDFrame

__all__ = ["ActMotion", "ActRequest", "ActResult", "BodyCommand", "BodyError", "BodyGeometry", "BodyState", "CameraView",
           "DriveOutcome", "DriveRequest", "DriveResult", "DrivenVelocity", "Observation", "ObserveRequest",
           "VelocityCommand", "observation"]


class BodyError(str, Enum):
    """Codes of the errors a body's skills reply with."""

    ESTOP = "estop"  # the e-stop is engaged (or was engaged during the motion)
    BUSY = "busy"  # another motion is running on this body
    NO_FRAME = "no_frame"  # no camera frame paired with a pose yet
    STALE_FRAME = "stale_frame"  # the newest frame is older than the body's limit
    NO_POSE = "no_pose"  # odometry gave no pose for the motion
    NO_INSTANCES = "no_instances"  # instance ids asked of a body without them (they are a simulator stand-in)
    END_OF_RECORDING = "end_of_recording"  # a replayed body has no recorded command left
    BAD_FRAME = "bad_frame"  # a replayed body asked for a frame it does not hold


class ObserveRequest(BaseModel):
    instances: bool = Field(default=False, description="also return per-pixel instance ids (simulator only)")
    depth: bool = Field(default=True, description="false: colour, pose and intrinsics only (what a VLM is shown)")
    seq: int | None = Field(default=None, ge=0, description="this frame, if the body still holds it (stale_frame "
                                                            "otherwise); default: the newest")

    @model_validator(mode="after")
    def _instances_need_depth(self) -> ObserveRequest:
        if self.instances and not self.depth:
            raise ValueError("instances come with the depth frame: drop depth=false or instances=true")
        return self


def _frame_kind(value: Any) -> str:
    """A frame with depth is an RGBDFrame; one without is a CameraView (``observe {"depth": false}``)."""
    has_depth = "depth" in value if isinstance(value, dict) else isinstance(value, RGBDFrame)
    return "rgbd" if has_depth else "view"


class Observation(BaseModel):
    frame: Annotated[Annotated[RGBDFrame, Tag("rgbd")] | Annotated[CameraView, Tag("view")],
                     Discriminator(_frame_kind)]
    state: BodyState
    categories: dict[int, str] | None = Field(default=None, description="instance id -> category, with instances")


def observation(frame: RGBDFrame, state: BodyState, request: ObserveRequest,
                categories: dict[int, str] | None = None) -> Observation:
    """What a body answers ``observe`` with: the frame, or only its colour view when depth is not wanted."""
    if not request.instances and frame.instance is not None:
        frame = frame.model_copy(update={"instance": None})
    return Observation(frame=frame if request.depth else frame.view(), state=state, categories=categories)


class ActRequest(BaseModel):
    """One primitive: a named action with the configured amount, or an explicit amount."""

    action: Literal["forward", "left", "right"] | None = Field(
        default=None, description="forward (default 0.25 m), left / right (default 15 degrees)")
    # bounded: the bounds refuse NaN and infinities too (every comparison with NaN is false)
    forward: float | None = Field(default=None, ge=-2.0, le=2.0, description="metres; negative backs up")
    turn: float | None = Field(default=None, ge=-180.0, le=180.0, description="degrees, positive to the left")

    @model_validator(mode="after")
    def _exactly_one(self) -> ActRequest:
        given = [v is not None for v in (self.action, self.forward, self.turn)]
        if sum(given) != 1:
            raise ValueError("give exactly one of action, forward, turn")
        return self


class ActResult(BaseModel):
    moved: float = Field(description="metres travelled")
    turned: float = Field(description="degrees turned, left positive")
    collided: bool = Field(description="the move was blocked (the body stopped short of the commanded amount)")
    state: BodyState


class DriveRequest(BaseModel):
    v: FiniteFloat = Field(description="forward velocity, m/s (clamped)")
    omega: FiniteFloat = Field(description="turn rate, rad/s, left positive (clamped)")


class VelocityCommand(DriveRequest):
    """One tick of velocity mode as a stream, put on ``<ns>/<robot>/body/velocity`` (JSON).

    The same command as `drive` without the round trip: a 10 Hz controller puts it and moves on, and
    the body's deadman covers silence. An e-stopped body ignores it (the sender sees the e-stop in the
    body's state and on the e-stop topic); a malformed one is logged and dropped.
    """

    seq: int = Field(ge=0, description="the sender's counter (recordings order by it)")
    stamp: float = Field(default_factory=time.time, description="sender's wall clock, seconds")
    commander: str | None = Field(default=None, max_length=64, pattern=r"^[A-Za-z0-9_\-.]+$",
                                  description="the sender's commander id: the body stops when its liveliness token "
                                              "<ns>/<robot>/commander/<id> goes")


class DriveResult(BaseModel):
    v: float
    omega: float
    clamped: bool
    deadman_s: float = Field(description="the body stops if no command arrives within this long")


# -- what a body publishes of the commands it executed (``body/command``) -----------------------

class ActMotion(BaseModel):
    """What an `act` did, as a replayed body answers it again."""

    moved: float = Field(description="metres travelled")
    turned: float = Field(description="degrees turned, left positive")
    collided: bool


class DrivenVelocity(DriveRequest):
    """A velocity command as the body received it: by `drive`, or from the velocity stream (with its ``seq``)."""

    seq: int | None = Field(default=None, ge=0, description="the stream's counter (none: a `drive` query)")


class DriveOutcome(BaseModel):
    """The velocity a body applied: the command after its gate clamped it."""

    v: float
    omega: float
    clamped: bool


_COMMAND_MODELS: dict[str, tuple[type[BaseModel], type[BaseModel]]] = {"act": (ActRequest, ActMotion),
                                                                       "drive": (DrivenVelocity, DriveOutcome)}


class BodyCommand(BaseModel):
    """A motion command a body executed, published on ``<ns>/<robot>/body/command``.

    Queries to a body's skills are invisible to other processes; this topic makes them recordable
    (``agentvln record``) and lets a replayed body answer with what the recorded body reported. The
    request and result models follow ``kind``: ``act`` an ActRequest and ActMotion, ``drive`` a
    DrivenVelocity and DriveOutcome.
    """

    seq: int = Field(ge=0, description="counter of the body that executed it")
    stamp: float = Field(default_factory=time.time)
    kind: Literal["act", "drive"]
    request: ActRequest | DrivenVelocity = Field(description="the skill request as the body received it")
    result: ActMotion | DriveOutcome = Field(description="what the body reported")

    @field_validator("request", "result", mode="before")
    @classmethod
    def _model_of_kind(cls, value: Any, info: ValidationInfo) -> Any:
        """Chosen by ``kind``: the two requests' fields are all optional, so a guess could pick the wrong one."""
        models = _COMMAND_MODELS.get(info.data.get("kind", ""))
        if models is None:
            return value
        model = models[0] if info.field_name == "request" else models[1]
        return value if isinstance(value, model) else model.model_validate(value)
