"""Tasks: what `submit` creates, the queue they wait in, and the events they publish.

One task moves the body at a time. Others wait in FIFO order, up to ``max_queued``; beyond that
`submit` is refused with ``queue_full``.
"""

from __future__ import annotations

import asyncio
import time
import uuid
from collections import OrderedDict
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, Field

from agentvln.shared.keys import Keys
from agentvln.shared.messages import TaskEvent, TaskState


class TaskOptions(BaseModel):
    max_steps: int | None = Field(default=None, ge=1, le=100_000)
    max_seconds: float | None = Field(default=None, gt=0, le=86_400)
    replay: list[str] | None = Field(default=None, max_length=1000, description="scripted outputs (replay backend)")
    dialect: Literal["agentvln", "tools"] | None = Field(default=None, description="override the service's dialect")
    backend: Literal["rules", "oracle", "replay", "openai", "transformers"] | None = Field(
        default=None, description="override the service's backend (evaluation compares brains this way)")


class Task(BaseModel):
    task_id: str
    instruction: str
    state: TaskState = TaskState.QUEUED
    reason: str | None = Field(default=None, description="why it ended: stop, budget, cancelled, error: ...")
    created: float = Field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    steps: int = 0
    decisions: int = 0
    options: TaskOptions = Field(default_factory=TaskOptions)
    episode_id: str | None = None


class EventPublisher:
    """Numbered events on ``<ns>/<robot>/task/<id>/event``."""

    def __init__(self, session: zenoh.Session | None, keys: Keys) -> None:
        self.session = session
        self.keys = keys
        self._seq: dict[str, int] = {}

    def publish(self, task: Task, kind: str, message: str = "", **data: Any) -> TaskEvent:
        seq = self._seq.get(task.task_id, 0)
        self._seq[task.task_id] = seq + 1
        event = TaskEvent(task_id=task.task_id, seq=seq, kind=kind, state=task.state, message=message, data=data)
        if self.session is not None:
            self.session.put(self.keys.task_event(task.task_id), event.model_dump_json(), encoding="application/json")
        return event


class TaskQueue:
    def __init__(self, max_queued: int, keep_finished: int) -> None:
        self.max_queued = max_queued
        self.keep_finished = keep_finished
        self.tasks: OrderedDict[str, Task] = OrderedDict()
        self.waiting: asyncio.Queue[str] = asyncio.Queue()
        self.cancelled: set[str] = set()
        self.running: str | None = None

    def new(self, instruction: str, options: TaskOptions, episode_id: str | None) -> Task:
        queued = sum(1 for t in self.tasks.values() if t.state is TaskState.QUEUED)
        if queued >= self.max_queued + (0 if self.running else 1):
            raise OverflowError(f"{queued} tasks are already waiting (max_queued = {self.max_queued})")
        task = Task(task_id=uuid.uuid4().hex[:12], instruction=instruction, options=options, episode_id=episode_id)
        self.tasks[task.task_id] = task
        self.waiting.put_nowait(task.task_id)
        self._forget_old()
        return task

    def _forget_old(self) -> None:
        finished = [k for k, t in self.tasks.items() if t.state.terminal]
        for k in finished[:max(0, len(finished) - self.keep_finished)]:
            del self.tasks[k]
