"""The brain's contract: tasks (`submit`, `get`, `cancel`, `events`, `list`).

A task is a navigation instruction the brain runs to its end, one at a time; its events stream on
``<ns>/<robot>/task/<id>/event`` and `events` replays what a subscriber missed. ``Task``,
``TaskEvent`` and ``TaskOptions`` are in ``shared.messages`` (the gateway stores them too).
"""

from __future__ import annotations

import time
from enum import Enum
from typing import Annotated, Any, Literal

from pydantic import (BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationInfo, field_validator,
                      model_validator)

from agentvln.shared.contracts.fields import FiniteFloat
from agentvln.shared.contracts.planner import (MoveRequest, MoveResult, NavigateRequest, NavigateResult, StopRequest,
                                               StopResult)
from agentvln.shared.messages import SkillCall, Task, TaskOptions, TaskState


class BrainError(str, Enum):
    """Codes of the errors the brain's skills reply with."""

    UNKNOWN_TASK = "unknown_task"  # no such task, or its events are no longer kept
    QUEUE_FULL = "queue_full"  # max_queued tasks already wait
    BAD_OPTIONS = "bad_options"  # options the configured backend cannot run


MAX_SEQ = 10_000_000
"""Largest event ``seq`` (and step or decision count) a task may reach: a task runs at most 100 000
steps (``TaskOptions.max_steps``), so this leaves room; anything above it is refused on reading, and
it keeps every such number inside SQLite's 64-bit integers, ``last_seq + 1`` included."""
Count = Annotated[int, Field(ge=0, le=MAX_SEQ)]

__all__ = ["MAX_SEQ", "BrainError", "Count",
           "DecisionLatency", "DecisionRecord", "EventKind", "EventList", "EventsRequest", "ExecutedCall",
           "ExecutionRecord", "ListRequest", "StopRuleState",
           "MoveCall", "NavigateCall", "OfficialOutput", "ParsedOutput", "PerceptionQuery", "PlanarPose", "PlannerCall",
           "PlannerOutcome", "PolicyCallInfo", "Refusal", "StateRecord", "StopCall", "SubmitRequest", "Task", "TaskEvent",
           "TaskList", "TaskOptions", "TaskRef", "VisionCacheStats"]


class SubmitRequest(BaseModel):
    instruction: str = Field(min_length=1, max_length=4000,
                             description="kept verbatim (the official prompt inserts it as given, as training does)")
    episode_id: str | None = Field(default=None, max_length=128, description="recorded with the task (evaluation)")
    options: TaskOptions = Field(default_factory=TaskOptions)

    @field_validator("instruction")
    @classmethod
    def _not_blank(cls, value: str) -> str:
        """Refused when blank; never stripped: the model must read the words it was trained on."""
        if not value.strip():
            raise ValueError("the instruction is blank")
        return value


class TaskRef(BaseModel):
    task_id: str = Field(min_length=1, max_length=64)


class EventsRequest(BaseModel):
    task_id: str = Field(min_length=1, max_length=64)
    after: int = Field(default=-1, ge=-1, le=MAX_SEQ, description="return events with seq greater than this")
    limit: int = Field(default=1000, ge=1, le=10_000)


class EventList(BaseModel):
    task: Task
    events: list[TaskEvent]
    more: bool = Field(description="more events follow the last one returned")


class ListRequest(BaseModel):
    limit: int = Field(default=50, ge=1, le=1000)


class TaskList(BaseModel):
    tasks: list[Task]


# -- what task events carry (TaskEvent.data, by kind) -------------------------------------------

class DecisionLatency(BaseModel):
    """Where one decision's time went, seconds (the gateway's per-phase histograms)."""

    observe_s: float
    perceive_s: float
    policy_s: float
    skill_s: float = Field(description="the motion skill the decision dispatched")
    brain_s: float = Field(description="the brain's own work: prompts, parsing, bookkeeping")


class PlanarPose(BaseModel):
    """Where the camera stood, as a person reads a map: x, y and heading of the optical axis."""

    x: float
    y: float
    yaw: float


class NavigateCall(BaseModel):
    skill: str = Field(description="e.g. planner/navigate")
    arguments: NavigateRequest


class MoveCall(BaseModel):
    skill: str = Field(description="e.g. planner/move")
    arguments: MoveRequest


class StopCall(BaseModel):
    skill: str = Field(description="e.g. planner/stop")
    arguments: StopRequest


def _planner_skill(value: Any) -> str | None:
    """Which planner skill a call names: the last part of its key (the planner's service name is a setting)."""
    if isinstance(value, BaseModel):
        return {NavigateCall: "navigate", MoveCall: "move", StopCall: "stop"}.get(type(value))
    skill = value.get("skill") if isinstance(value, dict) else None
    return skill.rsplit("/", 1)[-1] if isinstance(skill, str) else None


PlannerCall = Annotated[Annotated[NavigateCall, Tag("navigate")] | Annotated[MoveCall, Tag("move")]
                        | Annotated[StopCall, Tag("stop")], Discriminator(_planner_skill)]
"""The planner call a decision dispatched: its key and the request as sent."""


class Refusal(BaseModel):
    """A skill's error reply as a decision records it: the call was refused and the robot did not move."""

    error: str = Field(description="the skill's error code, e.g. goal_in_obstacle")
    detail: str = ""


_OUTCOME_TAGS: dict[type[BaseModel], str] = {NavigateResult: "navigate", MoveResult: "move", StopResult: "stop",
                                             Refusal: "refused"}
_OUTCOME_KEYS = (("error", "refused"), ("goal", "navigate"), ("executed", "move"), ("stopped", "stop"))


def _outcome_kind(value: Any) -> str | None:
    """Which result a JSON object is, by the one field only it requires."""
    if isinstance(value, BaseModel):
        return _OUTCOME_TAGS.get(type(value))
    if isinstance(value, dict):
        return next((tag for key, tag in _OUTCOME_KEYS if key in value), None)
    return None


PlannerOutcome = Annotated[Annotated[NavigateResult, Tag("navigate")] | Annotated[MoveResult, Tag("move")]
                           | Annotated[StopResult, Tag("stop")] | Annotated[Refusal, Tag("refused")],
                           Discriminator(_outcome_kind)]
"""What a planner call came to: its skill's result, or the refusal."""


class OfficialOutput(BaseModel):
    """The ``agentvln`` dialect's reading of an output in the official grammar.

    ``unknown`` is a bare coordinate (executed like a waypoint); ``fail`` an unparseable output.
    """

    kind: Literal["stop", "waypoint", "target", "actions", "unknown", "fail"]
    pixel: tuple[float, float] | None = None
    actions: list[Literal["forward", "left", "right"]] = Field(default_factory=list)


def _parse_kind(value: Any) -> str | None:
    if isinstance(value, BaseModel):
        return {OfficialOutput: "official", SkillCall: "tool"}.get(type(value))
    if isinstance(value, dict):
        return "official" if "kind" in value else "tool" if "skill" in value else None
    return None


ParsedOutput = Annotated[Annotated[OfficialOutput, Tag("official")] | Annotated[SkillCall, Tag("tool")],
                         Discriminator(_parse_kind)]
"""A dialect's reading of the policy's output: the official grammar's, or the tools dialect's call."""


class PerceptionQuery(BaseModel):
    """One QD-PCoT question of the tools dialect and the answer the model was given."""

    call: SkillCall = Field(description="the tool call as parsed; its arguments are the model's, as it wrote them")
    answer: str


class VisionCacheStats(BaseModel):
    """The transformers backend's vision feature cache after a call."""

    frames: int
    max_frames: int
    hits: int
    misses: int
    evictions: int
    bytes: int


class PolicyCallInfo(BaseModel):
    """What producing one output took. The transformers backend fills the fields below; a backend of
    one's own may add JSON fields of its own (they are kept, and shown with the decision)."""

    model_config = ConfigDict(extra="allow")

    images: int | None = Field(default=None, description="images in the model input")
    encoded: int | None = Field(default=None, description="of those, encoded by the vision tower (cache misses)")
    new_tokens: int | None = None
    encode_s: float | None = None
    prepare_s: float | None = None
    generate_s: float | None = None
    cache: VisionCacheStats | None = None

    @model_validator(mode="after")
    def _json_extras(self) -> PolicyCallInfo:
        """Extras cross the network in every decision event: JSON values only, so the event always dumps."""
        from pydantic_core import to_jsonable_python

        for name, value in (self.model_extra or {}).items():
            try:
                to_jsonable_python(value)
            except Exception:  # PydanticSerializationError and the like: not JSON
                raise ValueError(f"policy_call.{name} is not a JSON value ({type(value).__name__})") from None
        return self


class ExecutedCall(BaseModel):
    """One planner call of a decision, in order, and why it was made."""

    why: Literal["output", "sequence", "fallback", "stop_rule"] = Field(
        description="output: what the output asked for; sequence: a later run of an action sequence; fallback: "
                    "after the output's goal could not be used; stop_rule: the stop rule's drive to its point")
    call: PlannerCall
    result: PlannerOutcome = Field(description="without the navigate's plan and the move's body state")


class StopRuleState(BaseModel):
    """The official consecutive-target stop rule after a decision (execution ``official``)."""

    points: list[tuple[FiniteFloat, FiniteFloat]] = Field(default_factory=list, max_length=64,
                                                          description="world (x, y) of the consecutive <target> "
                                                                      "outputs held, oldest first")
    fired: bool = Field(default=False, description="this decision's target made the rule fire")
    arrived: bool = Field(default=False, description="the drive to the rule's point ended: the task stops")


Fallback = Literal["unparseable", "out_of_image", "refused", "no_motion"]


class ExecutionRecord(BaseModel):
    """How a decision's output in the official grammar was executed (``agentvln`` dialect).

    ``paper``: one motion per decision, run to its own termination; ``official``: what the official
    evaluation does (services/brain/README.md, "Execution modes").
    """

    mode: Literal["paper", "official"]
    step_limit: int | None = Field(default=None, ge=1, description="the primitive budget the motion had "
                                                                   "(official: plan_interval)")
    actions: list[Literal["forward", "left", "right"]] | None = Field(
        default=None, description="the primitives executed from an action output, in order (the whole sequence, "
                                  "or its first step_limit)")
    snapped: int | None = Field(default=None, description="the candidate id the coordinate snapped to")
    snap_px: FiniteFloat | None = Field(default=None, ge=0, description="its distance from the output's pixel")
    goal_source: Literal["candidate", "pixel", "floor_ray"] | None = Field(
        default=None, description="how the coordinate became a goal: a candidate's waypoint, the pixel resolved "
                                  "by perception, or the brain's own floor-ray for a pixel outside the image")
    goal: tuple[FiniteFloat, FiniteFloat] | None = Field(default=None, description="the world goal driven to")
    fallback: Fallback | None = Field(default=None, description="why the motion is not what the output asked")
    fallback_detail: str | None = None
    stop_rule: StopRuleState | None = None
    calls: list[ExecutedCall] = Field(default_factory=list, max_length=1000,
                                      description="every planner call of the decision (``call`` is the first)")


class DecisionRecord(BaseModel):
    """The data of a ``decision`` event: the frame it was made on, what the policy said, what followed.

    The brain builds it; the gateway, `agentvln eval` and `agentvln navigate` read events through it.
    Fields added since the first releases have defaults, so stored events of older brains still read.
    """

    model_config = ConfigDict(validate_assignment=True)  # the brain fills it in as the decision goes

    decision: int = Field(ge=0, le=MAX_SEQ, description="the decision's number in its task, from 1")
    stage: Literal["global", "local", "correction", "stop"]
    frame_seq: int | None = Field(default=None, description="the body's frame number the decision was made on")
    steps: Count = Field(default=0, description="primitive steps the task has taken, this decision's motion included")
    candidates: list[tuple[float, float]] = Field(default_factory=list, description="the visual prompts' pixels")
    pose: PlanarPose | None = None
    image_size: tuple[int, int] | None = Field(default=None, description="(width, height) the pixels refer to")
    frame_jpeg: str | None = Field(default=None, description="a small base64 JPEG of the frame (the dashboard's)")
    prompt: str = Field(default="", description="the prompt's first 300 characters")
    raw: str = Field(default="", description="the policy's output, exactly")
    parsed: ParsedOutput | None = Field(default=None, description="the dialect's reading of it; none: unparseable")
    queries: list[PerceptionQuery] | None = Field(default=None, description="tools dialect: questions asked first")
    call: PlannerCall | None = Field(default=None, description="the planner call dispatched; none for STOP")
    result: PlannerOutcome | None = Field(default=None, description="its result (NavigateResult, MoveResult, "
                                                                   "StopResult) or the refusal, {error, detail}")
    latency: DecisionLatency | None = None
    policy_call: PolicyCallInfo | None = Field(default=None, description="what the policy's call took (a VLM: "
                                                                         "images encoded, cache hits, phases)")
    frame_url: str | None = Field(default=None, description="the gateway's: where it serves frame_jpeg, which it "
                                                            "stores apart")
    execution: ExecutionRecord | None = Field(default=None, description="agentvln dialect: how the output was "
                                                                        "executed (calls, snap, fallback, stop rule)")


SkillName = Annotated[str, Field(min_length=1, max_length=200)]


class StateRecord(BaseModel):
    """The data of a ``state`` event: the backend when a task starts, what it waits for before its first
    decision (services still starting), its totals when it ends."""

    backend: str | None = None
    waiting_for: list[SkillName] | None = Field(default=None, max_length=64, description="skills (service/skill) "
                                                "the task waits for before its first observe: not live yet")
    waited_s: FiniteFloat | None = Field(default=None, ge=0, description="how long the task waited for them")
    steps: Count | None = None
    decisions: Count | None = None
    seconds: FiniteFloat | None = None
    source: Literal["gateway"] | None = Field(default=None, description="gateway: the gateway wrote this event "
                                                                        "(the task's brain was gone)")


EventKind = Literal["state", "decision"]
_RECORDS: dict[str, type[BaseModel]] = {"state": StateRecord, "decision": DecisionRecord}


class TaskEvent(BaseModel):
    """One status event of a navigation task, published by the brain on ``task/<id>/event``.

    Its data is the kind's record: a ``state`` event's a StateRecord, a ``decision`` event's a
    DecisionRecord. The brain publishes it without null fields (``wire()``); reading fills them in.
    """

    task_id: str = Field(min_length=1, max_length=128)
    seq: int = Field(ge=0, le=MAX_SEQ, description="per-task sequence number; consumers resume from it")
    stamp: FiniteFloat = Field(default_factory=time.time)
    kind: EventKind
    state: TaskState | None = None
    message: str = ""
    data: DecisionRecord | StateRecord = Field(default_factory=StateRecord, description="the kind's record")

    @field_validator("data", mode="before")
    @classmethod
    def _record_of_kind(cls, value: Any, info: ValidationInfo) -> Any:
        """The record model is chosen by ``kind``, not guessed from the fields (both are mostly optional)."""
        model = _RECORDS.get(info.data.get("kind", ""))
        if model is None or isinstance(value, model):
            return value
        return model.model_validate(value)

    @model_validator(mode="after")
    def _kind_matches(self) -> TaskEvent:
        if not isinstance(self.data, _RECORDS[self.kind]):
            raise ValueError(f"a {self.kind} event's data is a {_RECORDS[self.kind].__name__}, "
                             f"not a {type(self.data).__name__}")
        return self

    def wire(self) -> str:
        """The JSON the brain publishes: null fields left out (a consumer reads them back as None)."""
        return self.model_dump_json(exclude_none=True)
