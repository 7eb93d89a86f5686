"""The brain's contract: tasks (`submit`, `get`, `cancel`, `events`, `list`).

A task is a navigation instruction the brain runs to its end, one at a time; its events stream on
``<ns>/<robot>/task/<id>/event`` and `events` replays what a subscriber missed. ``Task``,
``TaskEvent`` and ``TaskOptions`` are in ``shared.messages`` (the gateway stores them too).
"""

from __future__ import annotations

from enum import Enum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, JsonValue

from agentvln.shared.messages import Task, TaskEvent, TaskOptions

JsonObject = dict[str, JsonValue]
"""A JSON object whose shape is another model's (a planner request or result, a dialect's parse)."""


class BrainError(str, Enum):
    """Codes of the errors the brain's skills reply with."""

    UNKNOWN_TASK = "unknown_task"  # no such task, or its events are no longer kept
    QUEUE_FULL = "queue_full"  # max_queued tasks already wait
    BAD_OPTIONS = "bad_options"  # options the configured backend cannot run


__all__ = ["BrainError", "DecisionLatency", "DecisionRecord", "EventList", "EventsRequest", "ListRequest", "PlanarPose",
           "PerceptionQuery", "PlannerCall", "StateRecord", "SubmitRequest", "Task", "TaskEvent", "TaskList", "TaskOptions",
           "TaskRef"]


class SubmitRequest(BaseModel):
    instruction: str = Field(min_length=1, max_length=4000)
    episode_id: str | None = Field(default=None, max_length=128, description="recorded with the task (evaluation)")
    options: TaskOptions = Field(default_factory=TaskOptions)


class TaskRef(BaseModel):
    task_id: str = Field(min_length=1, max_length=64)


class EventsRequest(BaseModel):
    task_id: str = Field(min_length=1, max_length=64)
    after: int = Field(default=-1, ge=-1, description="return events with seq greater than this")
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


class PlannerCall(BaseModel):
    skill: str = Field(description="e.g. planner/navigate")
    arguments: JsonObject = Field(description="the request as sent: a NavigateRequest, MoveRequest or StopRequest")


class PerceptionQuery(BaseModel):
    """One QD-PCoT question of the tools dialect and the answer the model was given."""

    call: JsonObject = Field(description="the tool call as parsed (a SkillCall)")
    answer: str


class DecisionRecord(BaseModel):
    """The data of a ``decision`` event: the frame it was made on, what the policy said, what followed.

    The brain builds it; the gateway, `agentvln eval` and `agentvln navigate` read events through it.
    Fields added since the first releases have defaults, so stored events of older brains still read.
    """

    model_config = ConfigDict(validate_assignment=True)  # the brain fills it in as the decision goes

    decision: int = Field(ge=0, description="the decision's number in its task, from 1")
    stage: Literal["global", "local", "correction", "stop"]
    frame_seq: int | None = Field(default=None, description="the body's frame number the decision was made on")
    steps: int = Field(default=0, description="primitive steps the task has taken, this decision's motion included")
    candidates: list[tuple[float, float]] = Field(default_factory=list, description="the visual prompts' pixels")
    pose: PlanarPose | None = None
    image_size: tuple[int, int] | None = Field(default=None, description="(width, height) the pixels refer to")
    frame_jpeg: str | None = Field(default=None, description="a small base64 JPEG of the frame (the dashboard's)")
    prompt: str = Field(default="", description="the prompt's first 300 characters")
    raw: str = Field(default="", description="the policy's output, exactly")
    parsed: JsonObject | None = Field(default=None, description="the dialect's reading of it; none: unparseable")
    queries: list[PerceptionQuery] | None = Field(default=None, description="tools dialect: questions asked first")
    call: PlannerCall | None = Field(default=None, description="the planner call dispatched; none for STOP")
    result: JsonObject | None = Field(default=None, description="its result (NavigateResult, MoveResult, StopResult) "
                                                                "or the refusal, {error, detail}")
    latency: DecisionLatency | None = None
    policy_call: JsonObject | None = Field(default=None, description="what the policy's call took (a VLM: images "
                                                                     "encoded, cache hits, phases)")


class StateRecord(BaseModel):
    """The data of a ``state`` event: the backend when a task starts, its totals when it ends."""

    backend: str | None = None
    steps: int | None = None
    decisions: int | None = None
    seconds: float | None = None
