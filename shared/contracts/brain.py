"""The brain's contract: tasks (`submit`, `get`, `cancel`, `events`, `list`).

A task is a navigation instruction the brain runs to its end, one at a time; its events stream on
``<ns>/<robot>/task/<id>/event`` and `events` replays what a subscriber missed. ``Task``,
``TaskEvent`` and ``TaskOptions`` are in ``shared.messages`` (the gateway stores them too).
"""

from __future__ import annotations

from enum import Enum

from pydantic import BaseModel, Field

from agentvln.shared.messages import Task, TaskEvent, TaskOptions


class BrainError(str, Enum):
    """Codes of the errors the brain's skills reply with."""

    UNKNOWN_TASK = "unknown_task"  # no such task, or its events are no longer kept
    QUEUE_FULL = "queue_full"  # max_queued tasks already wait
    BAD_OPTIONS = "bad_options"  # options the configured backend cannot run


__all__ = ["BrainError", "EventList", "EventsRequest", "ListRequest", "SubmitRequest", "Task", "TaskEvent", "TaskList",
           "TaskOptions", "TaskRef"]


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
