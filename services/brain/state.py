"""What the brain holds: the task queue, the worker that runs tasks one at a time, the policy."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import zlib
from collections.abc import AsyncIterator

import zenoh

from agentvln.services.brain.backends.base import Policy
from agentvln.services.brain.backends.openai import OpenAIPolicy
from agentvln.services.brain.backends.oracle import OraclePolicy
from agentvln.services.brain.backends.random import RandomPolicy
from agentvln.services.brain.backends.replay import ReplayPolicy
from agentvln.services.brain.backends.rules import RulesPolicy
from agentvln.services.brain.dialects.agentvln import PromptBuilder
from agentvln.services.brain.loop import Runner
from agentvln.services.brain.settings import BrainSettings
from agentvln.services.brain.tasks import EventPublisher, Task, TaskQueue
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
        self._vlm: asyncio.Task[Policy] | None = None

    def load_vlm(self) -> asyncio.Task[Policy]:
        """The model, loaded once on a worker thread and kept for every task.

        Importing transformers and reading the weights take seconds (tens on a busy CPU); on the event
        loop they would stall every skill call, ``get`` and ``cancel`` included, for that long. A load that
        failed is retried by the next task that needs it.
        """
        if self._vlm is None or (self._vlm.done() and self._vlm.exception() is not None):
            self._vlm = asyncio.create_task(asyncio.to_thread(self._build_vlm), name="brain-load-model")
            self._vlm.add_done_callback(_log_load_failure)
        return self._vlm

    def _build_vlm(self) -> Policy:
        from agentvln.services.brain.backends.transformers_vlm import TransformersPolicy

        s = self.settings
        if s.model_path is None:
            raise ValueError("the transformers backend needs AGENTVLN_BRAIN_MODEL_PATH")
        started = time.perf_counter()
        policy = TransformersPolicy(s.model_path, s.device, history_max_pixels=s.history_max_pixels,
                                    vision_cache_frames=s.vision_cache_frames)
        log.info("model %s loaded on %s in %.1f s", s.model_path, policy.device, time.perf_counter() - started)
        return policy

    async def policy_for(self, task: Task) -> Policy:
        """A task with scripted outputs replays them, whatever the configured backend."""
        s = self.settings
        backend = task.options.backend or s.backend
        if task.options.replay is not None or backend == "replay":
            return ReplayPolicy(task.options.replay or [])
        if backend == "transformers":
            return await asyncio.shield(self.load_vlm())  # a cancelled task leaves the load running for the next
        if backend == "openai":
            key = s.openai_api_key.get_secret_value() if s.openai_api_key else None
            return OpenAIPolicy(s.openai_base_url, s.openai_model, key, s.openai_timeout_s, s.openai_retries)
        if backend == "rules":
            return RulesPolicy(perception=s.perception, ablations=frozenset(task.options.ablations or ()))
        if backend == "random":
            return RandomPolicy(task.options.seed if task.options.seed is not None else zlib.crc32(task.task_id.encode()))
        return OraclePolicy()

    async def cancel(self, task: Task) -> None:
        self.queue.cancelled.add(task.task_id)
        if task.state is TaskState.QUEUED:
            task.state, task.reason = TaskState.CANCELLED, "cancelled"
            self.events.publish(task, "state", "cancelled")
        elif self.queue.running == task.task_id:
            with contextlib.suppress(SkillCallError):  # stop the motion now, the loop ends at its check
                await self.client.call(f"{self.settings.planner}/stop", {}, timeout=5)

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
    if settings.backend == "transformers":
        state.load_vlm()  # the first task should not wait for the weights; a failure is logged when a task asks
    worker = asyncio.create_task(state.worker())
    try:
        yield state
    finally:
        worker.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await worker
