"""The brain's skills: `submit`, `get`, `cancel`, `list` (tasks), served beside the decision loop."""

from __future__ import annotations

from agentvln.services.brain.backends.base import backends
from agentvln.services.brain.state import BrainState
from agentvln.shared.contracts.brain import (BrainError, EventList, EventsRequest, ListRequest, SubmitRequest, TaskList,
                                             TaskRef)
from agentvln.shared.messages import Task, TaskState
from agentvln.shared.skills import SkillContext, SkillError, SkillSet, Tau

skills = SkillSet("brain")


def _state(ctx: SkillContext) -> BrainState:
    return ctx.state  # type: ignore[no-any-return]


@skills.skill(tau=Tau.PLANNING)
async def submit(request: SubmitRequest, ctx: SkillContext) -> Task:
    """Queue a navigation instruction as a task; it runs when the body is free. Returns the task."""
    state = _state(ctx)
    if state.settings.backend == "replay" and request.options.replay is None:
        raise SkillError(BrainError.BAD_OPTIONS, "the replay backend needs options.replay (the scripted outputs)")
    if request.options.backend is not None and request.options.backend not in backends:
        raise SkillError(BrainError.BAD_OPTIONS, f"unknown backend {request.options.backend!r}; known: "
                                                 f"{', '.join(backends.names())}")
    try:
        return state.queue.new(request.instruction, request.options, request.episode_id)  # verbatim, as trained
    except OverflowError as exc:
        raise SkillError(BrainError.QUEUE_FULL, str(exc)) from None


@skills.skill(tau=Tau.PERCEPTION)
async def get(request: TaskRef, ctx: SkillContext) -> Task:
    """A task's state, reason, steps and decisions."""
    task = _state(ctx).queue.tasks.get(request.task_id)
    if task is None:
        raise SkillError(BrainError.UNKNOWN_TASK, f"no task {request.task_id!r}")
    return task


@skills.skill(tau=Tau.PLANNING)
async def cancel(request: TaskRef, ctx: SkillContext) -> Task:
    """Cancel a queued or running task (a running one stops the body through the planner)."""
    state = _state(ctx)
    task = state.queue.tasks.get(request.task_id)
    if task is None:
        raise SkillError(BrainError.UNKNOWN_TASK, f"no task {request.task_id!r}")
    if not task.state.terminal:
        await state.cancel(task)
    return task


@skills.skill(tau=Tau.PERCEPTION)
async def events(request: EventsRequest, ctx: SkillContext) -> EventList:
    """A task's events after a sequence number: how a subscriber that was away catches up."""
    state = _state(ctx)
    task = state.queue.tasks.get(request.task_id)
    found = state.events.since(request.task_id, request.after)
    if task is not None and found is None and task.state is TaskState.QUEUED:
        found = []  # waiting behind another task: known, with nothing to tell yet
    if task is None or found is None:
        raise SkillError(BrainError.UNKNOWN_TASK, f"no events kept for task {request.task_id!r}")
    return EventList(task=task, events=found[:request.limit], more=len(found) > request.limit)


@skills.skill(tau=Tau.PERCEPTION, name="list")
async def list_tasks(request: ListRequest, ctx: SkillContext) -> TaskList:
    """The most recent tasks, newest last."""
    return TaskList(tasks=list(_state(ctx).queue.tasks.values())[-request.limit:])
