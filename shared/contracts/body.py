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
from agentvln.shared.frames import DepthEncoding, EncodedFrame, RGBEncoding, encode_frame
from agentvln.shared.messages import BodyGeometry, BodyState, CameraView, RGBDFrame

__all__ = ["ActMotion", "ActRequest", "ActResult", "BodyCommand", "BodyError", "BodyGeometry", "BodyState", "CameraView",
           "DriveOutcome", "DriveRequest", "DriveResult", "DrivenVelocity", "EncodedFrame", "Observation", "ObserveRequest",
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
    """What of the frame to send, and how: the defaults are the whole frame, exact (raw RGB, float32 depth).

    Across a link a consumer asks for less (docs/deployment.md): ``rgb="jpeg"`` for a VLM, depth as
    millimetres (``uint16_mm_png`` / ``uint16_mm_zstd``) or none. The reply is an ``EncodedFrame``
    whenever anything but raw colour and float32 depth is asked; ``Observation.decoded()`` gives arrays.
    """

    instances: bool = Field(default=False, description="also return per-pixel instance ids (simulator only)")
    depth: bool = Field(default=True, description="false: colour, pose and intrinsics only (what a VLM is shown)")
    seq: int | None = Field(default=None, ge=0, description="this frame, if the body still holds it (stale_frame "
                                                            "otherwise); default: the newest")
    rgb: RGBEncoding = Field(default="raw", description="colour as raw bytes (exact), jpeg (lossy, jpeg_quality) or "
                                                        "png (lossless)")
    jpeg_quality: int = Field(default=85, ge=1, le=100, description="with rgb=jpeg: the JPEG quality (85: the dataset's)")
    depth_encoding: DepthEncoding | None = Field(
        default=None, description="none, float32 metres (exact), uint16_mm_png or uint16_mm_zstd (millimetres, "
                                  "lossless at 1 mm; 0 = no reading); default: float32, or none with depth=false")

    @model_validator(mode="after")
    def _consistent(self) -> ObserveRequest:
        if not self.depth and self.depth_encoding not in (None, "none"):
            raise ValueError(f"depth=false asks for no depth, depth_encoding={self.depth_encoding} for some: "
                             "give one of them")
        if self.instances and self.depth_mode == "none":
            raise ValueError("instances come with the depth frame: drop depth=false or instances=true")
        return self

    @property
    def depth_mode(self) -> DepthEncoding:
        """The depth encoding asked for, ``depth`` and ``depth_encoding`` together."""
        if self.depth_encoding is not None:
            return self.depth_encoding
        return "float32" if self.depth else "none"

    @property
    def encoded(self) -> bool:
        """Whether the reply is an EncodedFrame (anything but raw colour with float32 or no depth)."""
        return self.rgb != "raw" or self.depth_mode not in ("float32", "none")


def _frame_kind(value: Any) -> str:
    """An EncodedFrame's colour is an encoded image; otherwise a frame with depth is an RGBDFrame, one
    without a CameraView (``observe {"depth": false}``)."""
    if isinstance(value, dict):
        rgb = value.get("rgb")
        if isinstance(rgb, dict) and "encoding" in rgb:
            return "encoded"
        return "rgbd" if "depth" in value else "view"
    if isinstance(value, EncodedFrame):
        return "encoded"
    return "rgbd" if isinstance(value, RGBDFrame) else "view"


class Observation(BaseModel):
    frame: Annotated[Annotated[RGBDFrame, Tag("rgbd")] | Annotated[CameraView, Tag("view")]
                     | Annotated[EncodedFrame, Tag("encoded")], Discriminator(_frame_kind)]
    state: BodyState
    categories: dict[int, str] | None = Field(default=None, description="instance id -> category, with instances")

    def decoded(self) -> RGBDFrame | CameraView:
        """The frame as arrays, whatever encoding it came in (ValueError on a malformed encoded frame)."""
        return self.frame.decode() if isinstance(self.frame, EncodedFrame) else self.frame


def observation(frame: RGBDFrame, state: BodyState, request: ObserveRequest,
                categories: dict[int, str] | None = None) -> Observation:
    """What a body answers ``observe`` with: the frame as the request asks for it (both bodies use this)."""
    if request.encoded:
        return Observation(frame=encode_frame(frame, request.rgb, request.depth_mode, request.jpeg_quality,
                                              instances=request.instances), state=state, categories=categories)
    if not request.instances and frame.instance is not None:
        frame = frame.model_copy(update={"instance": None})
    return Observation(frame=frame if request.depth_mode == "float32" else frame.view(), state=state,
                       categories=categories)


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
