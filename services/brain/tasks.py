"""Tasks: what `submit` creates, the queue they wait in, and the events they publish.

One task moves the body at a time. Others wait in FIFO order, up to ``max_queued``; beyond that
`submit` is refused with ``queue_full``.
"""

from __future__ import annotations

import asyncio
import uuid
from collections import OrderedDict

import zenoh

from agentvln.shared.contracts.brain import DecisionRecord, EventKind, StateRecord, TaskEvent
from agentvln.shared.keys import Keys
from agentvln.shared.messages import Task, TaskOptions, TaskState

__all__ = ["EventPublisher", "Task", "TaskOptions", "TaskQueue"]


class EventPublisher:
    """Numbered events on ``<ns>/<robot>/task/<id>/event``, kept for the last ``keep_tasks`` tasks.

    The log is what lets a subscriber that was away (a restarted gateway) fetch what it missed
    through the `events` skill: pub/sub alone drops whatever nobody was listening to.
    """

    def __init__(self, session: zenoh.Session | None, keys: Keys, keep_tasks: int = 64) -> None:
        self.session = session
        self.keys = keys
        self.keep_tasks = keep_tasks
        self.log: OrderedDict[str, list[TaskEvent]] = OrderedDict()

    def publish(self, task: Task, kind: EventKind, message: str = "",
                record: DecisionRecord | StateRecord | None = None) -> TaskEvent:
        """One event; its data is the kind's record (a state event's may be left out: an empty StateRecord)."""
        data = record if record is not None else StateRecord()
        events = self.log.get(task.task_id)
        if events is None:
            events = self.log[task.task_id] = []
            while len(self.log) > self.keep_tasks:
                self.log.popitem(last=False)
        event = TaskEvent(task_id=task.task_id, seq=len(events), kind=kind, state=task.state, message=message,
                          data=data)
        events.append(event)
        if self.session is not None:
            self.session.put(self.keys.task_event(task.task_id), event.wire(), encoding="application/json")
        return event

    def since(self, task_id: str, after: int) -> list[TaskEvent] | None:
        """Events with ``seq > after``; None when the task's log is not (or no longer) kept."""
        events = self.log.get(task_id)
        return None if events is None else events[max(0, after + 1):]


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
