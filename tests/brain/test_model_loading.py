"""The transformers model loads beside the brain's event loop, not on it."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

import zenoh

from agentvln.services.brain.backends.replay import ReplayPolicy
from agentvln.services.brain.settings import BrainSettings
from agentvln.services.brain.state import BrainState
from agentvln.shared.messages import Task, TaskOptions, TaskState


def brain(session: zenoh.Session, tmp_path: Path) -> BrainState:
    return BrainState(BrainSettings(backend="transformers", model_path=tmp_path, robot="unit"), session)


async def test_the_loop_keeps_running_while_the_model_loads(lone_session, tmp_path, monkeypatch) -> None:
    loaded = ReplayPolicy(["STOP"])
    loader_threads: list[int] = []

    def slow_build(self: BrainState, name: str) -> ReplayPolicy:
        loader_threads.append(threading.get_ident())
        time.sleep(1.0)  # what importing transformers and reading weights cost, or more on a busy CPU
        return loaded

    monkeypatch.setattr(BrainState, "_build_vlm", slow_build)
    state = brain(lone_session, tmp_path)
    load = state.load_vlm()
    ticks = 0
    while not load.done():  # the loop answers `get` / `cancel` in this time; here it counts its turns
        await asyncio.sleep(0.01)
        ticks += 1
    assert ticks >= 20 and loader_threads and loader_threads[0] != threading.get_ident()
    task = Task(task_id="t", instruction="go", options=TaskOptions())
    assert await state.policy_for(task) is loaded
    assert state.load_vlm() is load  # loaded once, kept for every task


async def test_a_failed_load_fails_the_task_and_the_next_task_retries(lone_session, tmp_path, monkeypatch) -> None:
    attempts: list[int] = []

    def failing_build(self: BrainState, name: str) -> ReplayPolicy:
        attempts.append(1)
        raise OSError("no config.json in the model folder")

    monkeypatch.setattr(BrainState, "_build_vlm", failing_build)
    state = brain(lone_session, tmp_path)
    worker = asyncio.create_task(state.worker())
    try:
        for task_id in ("a", "b"):
            task = state.queue.tasks[task_id] = Task(task_id=task_id, instruction="go")
            await state.queue.waiting.put(task_id)
            for _ in range(500):
                if task.state is not TaskState.QUEUED:
                    break
                await asyncio.sleep(0.01)
            assert task.state is TaskState.FAILED and "no config.json" in (task.reason or "")
    finally:
        worker.cancel()
    assert len(attempts) == 2


def test_torch_threads_caps_torch_s_cpu_threads_at_load(tmp_path, monkeypatch) -> None:
    """Set, the load caps torch's intra-op threads (a Jetson's cores are shared with the other services);
    unset, it leaves torch's default alone. The policy itself is not built here: that needs a model."""
    import torch

    from agentvln.services.brain.backends import transformers_vlm

    monkeypatch.setattr(transformers_vlm, "TransformersPolicy", lambda *a, **k: type("P", (), {"device": "cpu"})())
    monkeypatch.setattr(transformers_vlm, "resolve_budgets", lambda settings: transformers_vlm.InputBudgets())
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)  # not 1, whatever the test run's own setting: the cap must show
        transformers_vlm.load(BrainSettings(backend="transformers", model_path=tmp_path, robot="unit"))
        assert torch.get_num_threads() == 2
        transformers_vlm.load(BrainSettings(backend="transformers", model_path=tmp_path, robot="unit",
                                            torch_threads=1))
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
