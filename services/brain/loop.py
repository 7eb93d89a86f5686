"""The POSMDP decision loop: observe, perceive, ask the policy, parse, dispatch one skill call, repeat.

Stages follow the paper: a waypoint choice is global path navigation (`navigate` to a candidate),
a target pixel is local target localization (`navigate` to the pixel, resolved by `pixel_to_world`),
fine-grained actions are self-correction (`move`), STOP ends the task. Unparseable output falls back
to one FORWARD, as the official code does.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from agentvln.services.brain.backends.base import DecisionInput, Policy
from agentvln.services.brain.dialects import agentvln
from agentvln.services.brain.settings import BrainSettings
from agentvln.services.brain.tasks import EventPublisher, Task
from agentvln.shared.messages import CandidateWaypoint, RGBDFrame, TaskState
from agentvln.shared.skills import SkillCallError, SkillClient, SkillReplyError, SkillTimeout, SkillUnavailable

log = logging.getLogger(__name__)
STAGES = {"waypoint": "global", "unknown": "global", "target": "local", "actions": "correction",
          "fail": "correction", "stop": "stop"}


class TaskEnded(Exception):
    def __init__(self, state: TaskState, reason: str) -> None:
        super().__init__(reason)
        self.state = state
        self.reason = reason


class Runner:
    """Runs one task to its end; the brain runs one at a time."""

    def __init__(self, task: Task, policy: Policy, client: SkillClient, settings: BrainSettings,
                 events: EventPublisher, builder: agentvln.PromptBuilder, is_cancelled: Any) -> None:
        self.task, self.policy, self.client, self.settings = task, policy, client, settings
        self.events, self.builder, self.is_cancelled = events, builder, is_cancelled
        self.history: list[Any] = []
        self.results: list[str] = []
        self.max_steps = task.options.max_steps or settings.max_steps
        self.max_seconds = task.options.max_seconds or settings.max_seconds
        self.last_dispatch_s = 0.0

    async def run(self) -> None:
        task = self.task
        task.state, task.started = TaskState.RUNNING, time.time()
        self.events.publish(task, "state", "started", backend=self.policy.name)
        try:
            while True:
                self._check_budgets()
                await self._decide_once()
        except TaskEnded as end:
            task.state, task.reason = end.state, end.reason
        except SkillCallError as exc:
            task.state, task.reason = TaskState.FAILED, f"error: {exc}"
        except Exception as exc:  # a bug must end the task, not the brain
            log.exception("task %s failed", task.task_id)
            task.state, task.reason = TaskState.FAILED, f"error: {type(exc).__name__}: {exc}"
        task.finished = time.time()
        self.events.publish(task, "state", task.reason or "", steps=task.steps, decisions=task.decisions,
                            seconds=task.finished - (task.started or task.finished))

    def _check_budgets(self) -> None:
        t = self.task
        if self.is_cancelled():
            raise TaskEnded(TaskState.CANCELLED, "cancelled")
        if t.steps >= self.max_steps:
            raise TaskEnded(TaskState.FAILED, "budget: steps")
        if t.decisions >= self.settings.max_decisions:
            raise TaskEnded(TaskState.FAILED, "budget: decisions")
        if time.time() - (t.started or time.time()) > self.max_seconds:
            raise TaskEnded(TaskState.FAILED, "budget: time")

    async def _call(self, skill: str, request: dict[str, Any], timeout: float | None = None) -> Any:
        try:
            return await self.client.call(skill, request, timeout=timeout or self.settings.skill_timeout_s)
        except (SkillUnavailable, SkillTimeout) as exc:
            raise TaskEnded(TaskState.FAILED, f"error: {skill} did not answer ({exc})") from None

    async def _decide_once(self) -> None:
        s, task = self.settings, self.task
        t0 = time.perf_counter()
        observed = await self._call(f"{s.body}/observe", {})
        ta = time.perf_counter()
        frame = RGBDFrame.model_validate(observed["frame"])
        tb = time.perf_counter()
        perceived = await self._call(f"{s.perception}/perceive", {"frame": frame})
        tc = time.perf_counter()
        candidates = [CandidateWaypoint.model_validate(c) for c in perceived["candidates"]]
        pixels = [c.pixel for c in candidates]
        shown = agentvln.sample_history(len(self.history), s.history_frames)
        prompt = self.builder.build(task.instruction, pixels, len(shown))
        images = [self.history[i] for i in shown] + [frame.rgb]
        t1 = time.perf_counter()
        raw = await self.policy.decide(DecisionInput(
            instruction=task.instruction, prompt=prompt, images=images, frame=frame, candidates=candidates,
            decision=task.decisions, client=self.client, body=s.body, results=list(self.results)))
        t2 = time.perf_counter()
        self.history.append(frame.rgb)  # after the call, as the official evaluation does
        parsed = agentvln.parse(raw)
        task.decisions += 1
        call, result = await self._dispatch(parsed, candidates)
        t3 = time.perf_counter()
        skill_s = (ta - t0) + (tc - tb) + self.last_dispatch_s
        own_s = (t3 - t0) - skill_s - (t2 - t1)  # the brain's own work: parsing frames, prompts, bookkeeping
        self.events.publish(task, "decision", STAGES[parsed.kind], decision=task.decisions, stage=STAGES[parsed.kind],
                            prompt=prompt[:300], candidates=[list(p) for p in pixels], raw=raw,
                            parsed={"kind": parsed.kind, "pixel": parsed.pixel, "actions": list(parsed.actions)},
                            call=call, result=result, steps=task.steps,
                            latency={"observe_s": ta - t0, "perceive_s": tc - tb, "policy_s": t2 - t1,
                                     "skill_s": self.last_dispatch_s, "brain_s": own_s})
        if parsed.kind == "stop":
            raise TaskEnded(TaskState.SUCCEEDED, "stop")

    async def _dispatch(self, parsed: agentvln.Parsed, candidates: list[CandidateWaypoint]) -> tuple[dict | None, Any]:
        s, remaining = self.settings, max(1, self.max_steps - self.task.steps)
        self.last_dispatch_s = 0.0
        if parsed.kind == "stop":
            return None, None
        if parsed.kind in ("waypoint", "unknown", "target"):
            assert parsed.pixel is not None
            index = agentvln.snap(parsed.pixel, [c.pixel for c in candidates]) if parsed.kind != "target" else None
            goal = {"candidate": candidates[index].id} if index is not None else {"pixel": list(parsed.pixel)}
            call = {"skill": f"{s.planner}/navigate", "arguments": {**goal, "max_steps": remaining}}
        else:
            actions = list(parsed.actions) if parsed.kind == "actions" else ["forward"]  # the official fallback
            call = {"skill": f"{s.planner}/move", "arguments": {"action": actions[0], "count": _run_length(actions)}}
        started = time.perf_counter()
        try:
            result = await self._call(call["skill"], call["arguments"])
        except SkillReplyError as exc:
            self.last_dispatch_s = time.perf_counter() - started
            if exc.code == "estop":
                raise TaskEnded(TaskState.CANCELLED, "estop") from None
            self.results.append(f"{call['skill']} failed: {exc.code}")
            return call, {"error": exc.code, "detail": exc.detail}
        self.last_dispatch_s = time.perf_counter() - started
        self.task.steps += int(result.get("steps", result.get("executed", 0)))
        if result.get("reason") == "estop":
            raise TaskEnded(TaskState.CANCELLED, "estop")
        self.results.append(f"{call['skill']}: {result.get('reason')}")
        return call, result


def _run_length(actions: list[str]) -> int:
    """Consecutive identical primitives from the start (the official chunks are 1-4 of one action)."""
    n = 1
    while n < len(actions) and actions[n] == actions[0]:
        n += 1
    return min(n, 20)
