"""The POSMDP decision loop: observe, perceive, ask the policy, parse, dispatch one skill call, repeat.

Stages follow the paper: a waypoint choice is global path navigation (`navigate` to a candidate),
a target pixel is local target localization (`navigate` to the pixel, resolved by `pixel_to_world`),
fine-grained actions are self-correction (`move`), STOP ends the task. Unparseable output falls back
to one FORWARD, as the official code does.
"""

from __future__ import annotations

import base64
import contextlib
import math
import logging
import time
from typing import Any, TypeVar

import cv2
import numpy as np

from pydantic import BaseModel

from agentvln.services.brain.backends.base import DecisionInput, Outcome, Policy
from agentvln.services.brain.dialects import agentvln
from agentvln.services.brain.dialects import tools as tools_dialect
from agentvln.services.brain.settings import BrainSettings
from agentvln.services.brain.tasks import EventPublisher, Task
from agentvln.shared.contracts.body import BodyError, Observation, ObserveRequest
from agentvln.shared.contracts.perception import PerceiveRequest, PerceiveResult
from agentvln.shared.contracts.planner import (MoveRequest, MoveResult, NavigateRequest, NavigateResult, StopRequest,
                                               StopResult)
from agentvln.shared.messages import DEFAULT_GEOMETRY, CameraView, CandidateWaypoint, SkillCall, TaskState
from agentvln.shared.skills import SkillCallError, SkillClient, SkillReplyError, SkillTimeout, SkillUnavailable
from agentvln.shared.visual_prompt import MarkerStyle, draw_candidates, encode_image

log = logging.getLogger(__name__)
ResultT = TypeVar("ResultT", bound=BaseModel)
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
        self.results: list[Outcome] = []
        self.max_steps = task.options.max_steps or settings.max_steps
        self.max_seconds = task.options.max_seconds or settings.max_seconds
        self.dialect = task.options.dialect or settings.dialect
        self.tools: list[dict[str, Any]] | None = None
        self.last_dispatch_s = self.skill_s = self.policy_s = 0.0
        self.geometry = DEFAULT_GEOMETRY  # the body's, from each observation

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

    async def _call(self, skill: str, request: BaseModel, output: type[ResultT], timeout: float | None = None) -> Any:
        try:
            return await self.client.call(skill, request, output=output,
                                          timeout=timeout or self.settings.skill_timeout_s)
        except (SkillUnavailable, SkillTimeout) as exc:
            raise TaskEnded(TaskState.FAILED, f"error: {skill} did not answer ({exc})") from None

    async def _decide_once(self) -> None:
        """One decision on one frame: every call after `observe` names the frame it is about (``seq``)."""
        s = self.settings
        t0 = time.perf_counter()
        # the colour the policy is shown (depth only for a policy that reads it); perception maps the same
        # frame, by number, from what the body published: the frame crosses the network once
        observed: Observation = await self._call(
            f"{s.body}/observe", ObserveRequest(depth=self.policy.needs_depth), Observation)
        frame = observed.frame
        self.geometry = observed.state.geometry or self.geometry
        ta = time.perf_counter()
        perceived: PerceiveResult = await self._call(
            f"{s.perception}/perceive",
            PerceiveRequest(frame_seq=frame.seq, source=self.task.options.map_source or "depth"), PerceiveResult)
        tc = time.perf_counter()
        candidates = perceived.candidates
        shown = agentvln.sample_history(len(self.history), s.history_frames)
        history = [self.history[i] for i in shown]
        self.skill_s = tc - t0
        self.policy_s = 0.0
        if self.dialect == "agentvln":
            record = await self._agentvln_decision(frame, candidates, history)
        else:
            record = await self._tools_decision(frame, candidates, history)
        self.history.append(frame.rgb)  # after the call, as the official evaluation does
        self.task.decisions += 1
        total = time.perf_counter() - t0
        skill_s = self.skill_s + self.last_dispatch_s
        record["latency"] = {"observe_s": ta - t0, "perceive_s": tc - ta, "policy_s": self.policy_s,
                             "skill_s": self.last_dispatch_s, "brain_s": total - skill_s - self.policy_s}
        policy_call = getattr(self.policy, "last_call", None)  # the VLM's images encoded, cache hits, phases
        if policy_call:
            record["policy_call"] = dict(policy_call)
        self.events.publish(self.task, "decision", record["stage"], decision=self.task.decisions,
                            frame_seq=frame.seq, candidates=[list(c.pixel) for c in candidates], steps=self.task.steps,
                            pose=_planar_pose(frame), image_size=[frame.intrinsics.width, frame.intrinsics.height],
                            frame_jpeg=_thumbnail(frame.rgb, s.event_frame_width), **record)
        if record["stage"] == "stop":
            raise TaskEnded(TaskState.SUCCEEDED, "stop")

    async def _ask(self, inp: DecisionInput) -> str:
        started = time.perf_counter()
        try:
            return await self.policy.decide(inp)
        finally:
            self.policy_s += time.perf_counter() - started

    def _input(self, frame: CameraView, candidates: list[CandidateWaypoint], prompt: str, images: list[Any],
               **extra: Any) -> DecisionInput:
        return DecisionInput(instruction=self.task.instruction, prompt=prompt, images=images, frame=frame,
                             candidates=candidates, decision=self.task.decisions, client=self.client,
                             body=self.settings.body, results=list(self.results), geometry=self.geometry, **extra)

    async def _agentvln_decision(self, frame: CameraView, candidates: list[CandidateWaypoint],
                                 history: list[Any]) -> dict[str, Any]:
        prompt = self.builder.build(self.task.instruction, [c.pixel for c in candidates], len(history))
        raw = await self._ask(self._input(frame, candidates, prompt, [*history, frame.rgb]))
        parsed = agentvln.parse(raw)
        call, result = await self._dispatch(parsed, candidates, frame)
        return {"stage": STAGES[parsed.kind], "prompt": prompt[:300], "raw": raw,
                "parsed": {"kind": parsed.kind, "pixel": parsed.pixel, "actions": list(parsed.actions)},
                "call": call, "result": result}

    async def _tools_decision(self, frame: CameraView, candidates: list[CandidateWaypoint],
                              history: list[Any]) -> dict[str, Any]:
        """Tool calls, with up to ``qd_rounds`` perception questions answered before the motion (QD-PCoT)."""
        tools = await self._tool_list()
        images = [*history, draw_candidates(frame.rgb, candidates, MarkerStyle())]
        head = (f"These are your historical observations: {'<image>' * len(history)}. " if history else "")
        answers: list[str] = []
        queries: list[dict[str, Any]] = []
        call: SkillCall | None = None
        raw = ""
        for round_ in range(self.settings.qd_rounds + 1):
            text = tools_dialect.user_text(self.task.instruction, [(c.id, *c.pixel) for c in candidates], answers)
            prompt = f"{head}Current view: <image>.\n{text}"
            raw = await self._ask(self._input(frame, candidates, prompt, images, system=tools_dialect.SYSTEM,
                                              tools=tools))
            try:
                call = tools_dialect.parse_tool_call(raw)
            except tools_dialect.ToolParseError:
                call = None
                break
            if not call.skill.startswith("perception/") or round_ == self.settings.qd_rounds:
                break
            answer = await self._perception_answer(call, frame)
            answers.append(answer)
            queries.append({"call": call.model_dump(), "answer": answer})
        stage, dispatched, result = await self._dispatch_tool(call, candidates, frame)
        return {"stage": stage, "prompt": prompt[:300], "raw": raw, "queries": queries,
                "parsed": call.model_dump() if call else None, "call": dispatched, "result": result}

    async def _perception_answer(self, call: SkillCall, frame: CameraView) -> str:
        """A QD-PCoT question answered in words; a pixel in it refers to this decision's frame."""
        started = time.perf_counter()
        try:
            request, output = tools_dialect.perception_request(call, frame.seq)
            result = await self._call(call.skill, request, output)
        except tools_dialect.ToolArgumentError as exc:
            return f"error: bad arguments: {exc}"
        except SkillReplyError as exc:
            return f"error: {exc.code}: {exc.detail}"
        finally:
            self.skill_s += time.perf_counter() - started
        return tools_dialect.answer_text(result)

    async def _tool_list(self) -> list[dict[str, Any]]:
        if self.tools is None:
            found = []
            for qualified in tools_dialect.OFFERED:
                with contextlib.suppress(SkillCallError):
                    found.append(await self.client.describe(qualified))
            self.tools = tools_dialect.openai_tools(found)
        return self.tools

    async def _dispatch_tool(self, call: SkillCall | None, candidates: list[CandidateWaypoint],
                             frame: CameraView) -> tuple[str, dict[str, Any] | None, Any]:
        self.last_dispatch_s = 0.0
        if call is not None and call.skill == "done":
            return "stop", None, None
        if call is not None and call.skill == "planner/stop":  # halt: the e-stop is not the model's to latch
            skill = f"{self.settings.planner}/stop"
            return "correction", {"skill": skill, "arguments": {}}, await self._run_skill(skill, StopRequest())
        remaining = max(1, self.max_steps - self.task.steps)
        request: NavigateRequest | MoveRequest
        try:
            if call is None or call.skill.startswith("perception/"):
                raise tools_dialect.ToolArgumentError("no motion")
            request = tools_dialect.motion_request(call, candidates, frame.seq, remaining)
        except tools_dialect.ToolArgumentError as exc:
            if call is not None and not call.skill.startswith("perception/"):
                self.results.append(Outcome(skill=call.skill, error="bad_arguments"))
                log.info("task %s: %s %s: %s; moving forward", self.task.task_id, call.skill, call.arguments, exc)
            # unparseable, unusable, or still asking after the last round: the official fallback, one FORWARD
            request = MoveRequest(action="forward", count=1)
        skill = f"{self.settings.planner}/{'navigate' if isinstance(request, NavigateRequest) else 'move'}"
        stage = "correction" if isinstance(request, MoveRequest) else "global" if request.waypoint else "local"
        result = await self._run_skill(skill, request)
        return stage, {"skill": skill, "arguments": request.model_dump(mode="json", exclude_none=True)}, result

    async def _dispatch(self, parsed: agentvln.Parsed, candidates: list[CandidateWaypoint],
                        frame: CameraView) -> tuple[dict[str, Any] | None, Any]:
        s, remaining = self.settings, max(1, self.max_steps - self.task.steps)
        self.last_dispatch_s = 0.0
        if parsed.kind == "stop":
            return None, None
        request: NavigateRequest | MoveRequest
        if parsed.kind in ("waypoint", "unknown", "target"):
            assert parsed.pixel is not None
            index = agentvln.snap(parsed.pixel, [c.pixel for c in candidates]) if parsed.kind != "target" else None
            if index is not None:  # the waypoint as perceive offered it: the planner needs no copy of that reply
                request = NavigateRequest(waypoint=candidates[index], max_steps=remaining)
            else:  # a target pixel, resolved in the frame it was picked in
                request = NavigateRequest(pixel=parsed.pixel, frame_seq=frame.seq, max_steps=remaining)
            skill = f"{s.planner}/navigate"
        else:
            actions = list(parsed.actions) if parsed.kind == "actions" else ["forward"]  # the official fallback
            request = MoveRequest(action=actions[0], count=_run_length(actions))
            skill = f"{s.planner}/move"
        call = {"skill": skill, "arguments": request.model_dump(mode="json", exclude_none=True)}
        return call, await self._run_skill(skill, request)

    async def _run_skill(self, skill: str, request: NavigateRequest | MoveRequest | StopRequest) -> dict[str, Any]:
        """One motion skill call: steps counted, e-stop ends the task, refusals recorded and survived."""
        started = time.perf_counter()
        output = _RESULTS[type(request)]
        try:
            result: NavigateResult | MoveResult | StopResult = await self._call(skill, request, output)
        except SkillReplyError as exc:
            self.last_dispatch_s = time.perf_counter() - started
            if exc.code == BodyError.ESTOP:
                raise TaskEnded(TaskState.CANCELLED, "estop") from None
            self.results.append(Outcome(skill=skill, error=exc.code))
            return {"error": exc.code, "detail": exc.detail}
        self.last_dispatch_s = time.perf_counter() - started
        if isinstance(result, StopResult):
            steps, reason = 0, "stopped"
        else:
            steps, reason = (result.steps if isinstance(result, NavigateResult) else result.executed), result.reason
        self.task.steps += steps
        if reason == "estop":
            raise TaskEnded(TaskState.CANCELLED, "estop")
        self.results.append(Outcome(skill=skill, reason=reason, steps=steps))
        return result.model_dump(mode="json", exclude_none=True)


_RESULTS: dict[type[BaseModel], type[BaseModel]] = {NavigateRequest: NavigateResult, MoveRequest: MoveResult,
                                                     StopRequest: StopResult}
"""The result model of each planner request the loop sends."""


def _planar_pose(frame: CameraView) -> dict[str, float]:
    """Where the camera stood, as a person reads a map: x, y and heading of the optical axis."""
    rotation, t = frame.pose.rotation, frame.pose.translation
    return {"x": float(t[0]), "y": float(t[1]), "yaw": math.atan2(float(rotation[1, 2]), float(rotation[0, 2]))}


def _thumbnail(rgb: np.ndarray, width: int) -> str | None:
    """The frame the decision was made on, as a small base64 JPEG (what the dashboard shows)."""
    if width <= 0:
        return None
    height = max(1, round(rgb.shape[0] * width / rgb.shape[1]))
    small = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
    return base64.b64encode(encode_image(small, "jpeg", quality=75)).decode("ascii")


def _run_length(actions: list[str]) -> int:
    """Consecutive identical primitives from the start (the official chunks are 1-4 of one action)."""
    n = 1
    while n < len(actions) and actions[n] == actions[0]:
        n += 1
    return min(n, 20)
