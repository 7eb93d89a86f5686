"""What the brain holds: the task queue, the worker that runs tasks one at a time, the policy."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

import zenoh

from agentvln.services.brain.backends.base import Policy, backends
from agentvln.services.brain.dialects.agentvln import PromptBuilder
from agentvln.services.brain.loop import Runner
from agentvln.services.brain.settings import BrainSettings
from agentvln.services.brain.tasks import EventPublisher, Task, TaskQueue
from agentvln.shared.contracts.planner import StopRequest, StopResult
from agentvln.shared.messages import TaskState
from agentvln.shared.skills import SkillCallError, SkillClient

log = logging.getLogger(__name__)


class BrainState:
    def __init__(self, settings: BrainSettings, session: zenoh.Session) -> None:
        self.settings = settings
        self.client = SkillClient(session, settings.keys)
        self.queue = TaskQueue(settings.max_queued, settings.keep_finished)
        self.events = EventPublisher(session, settings.keys, settings.keep_event_tasks)
        self.builder = PromptBuilder()  # one per service: its conjunction draws continue across tasks
        self._models: dict[str, asyncio.Task[Policy]] = {}  # backend name -> its load

    def load_vlm(self, name: str | None = None) -> asyncio.Task[Policy]:
        """The model of a backend that ``load``s one (default: the configured backend), loaded once on a
        worker thread and kept for every task.

        Importing transformers and reading the weights take seconds (tens on a busy CPU); on the event
        loop they would stall every skill call, ``get`` and ``cancel`` included, for that long. A load that
        failed is retried by the next task that needs it.
        """
        name = name or self.settings.backend
        load = self._models.get(name)
        if load is None or (load.done() and load.exception() is not None):
            load = self._models[name] = asyncio.create_task(asyncio.to_thread(self._build_vlm, name),
                                                            name="brain-load-model")
            load.add_done_callback(_log_load_failure)
        return load

    def _build_vlm(self, name: str) -> Policy:
        loader = backends.resolve(name).load
        if loader is None:
            raise ValueError(f"backend {name!r} builds a policy per task: it has no model to load")
        return loader(self.settings)

    async def policy_for(self, task: Task) -> Policy:
        """The task's backend (its option, else the configured one); scripted outputs replay, whatever it names."""
        name = "replay" if task.options.replay is not None else task.options.backend or self.settings.backend
        backend = backends.resolve(name)
        if backend.load is not None:
            return await asyncio.shield(self.load_vlm(name))  # a cancelled task leaves the load running for the next
        assert backend.build is not None
        return backend.build(self.settings, task)

    async def cancel(self, task: Task) -> None:
        self.queue.cancelled.add(task.task_id)
        if task.state is TaskState.QUEUED:
            task.state, task.reason = TaskState.CANCELLED, "cancelled"
            self.events.publish(task, "state", "cancelled")
        elif self.queue.running == task.task_id:
            with contextlib.suppress(SkillCallError):  # stop the motion now, the loop ends at its check
                await self.client.call(f"{self.settings.planner}/stop", StopRequest(), output=StopResult, timeout=5)

    async def worker(self) -> None:
        while True:
            task_id = await self.queue.waiting.get()
            task = self.queue.tasks.get(task_id)
            if task is None or task.state is not TaskState.QUEUED:
                continue
            self.queue.running = task_id
            try:
                try:
                    policy = await self.policy_for(task)
                except Exception as exc:  # a model that cannot load fails the task, not the brain
                    log.exception("no policy for task %s", task_id)
                    task.state, task.reason = TaskState.FAILED, f"error: backend: {exc}"
                    self.events.publish(task, "state", task.reason)
                    continue
                runner = Runner(task, policy, self.client, self.settings, self.events, self.builder,
                                is_cancelled=lambda tid=task_id: tid in self.queue.cancelled)
                await runner.run()
            finally:
                self.queue.running = None


def _log_load_failure(load: asyncio.Task[Policy]) -> None:
    if not load.cancelled() and load.exception() is not None:
        log.error("the model did not load (tasks that need it fail until it does): %s", load.exception())


@contextlib.asynccontextmanager
async def brain_lifespan(settings: BrainSettings, session: zenoh.Session) -> AsyncIterator[BrainState]:
    state = BrainState(settings, session)
    if backends.resolve(settings.backend).load is not None:
        state.load_vlm()  # the first task should not wait for the weights; a failure is logged when a task asks
    worker = asyncio.create_task(state.worker())
    try:
        yield state
    finally:
        worker.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await worker
