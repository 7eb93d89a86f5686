"""The POSMDP decision loop: observe, perceive, ask the policy, parse, dispatch one skill call, repeat.

Stages follow the paper: a waypoint choice is global path navigation (`navigate` to a candidate),
a target pixel is local target localization (`navigate` to the pixel, resolved by `pixel_to_world`),
fine-grained actions are self-correction (`move`), STOP ends the task. Unparseable output falls back
to one FORWARD, as the official code does. How an output of the official grammar becomes planner
calls - the paper's one motion run to its termination, or the official evaluation's execution - is
``execution.Executor``'s (the ``execution`` setting).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import math
import logging
import time
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

from pydantic import BaseModel

from agentvln.services.brain.backends.base import DecisionInput, Outcome, Policy, PolicyReply
from agentvln.services.brain.dialects import agentvln
from agentvln.services.brain.dialects.base import Dialect, Plan, Question, View
from agentvln.services.brain.dialects.tools import ToolsDialect
from agentvln.services.brain.execution import Executor
from agentvln.services.brain.settings import BrainSettings
from agentvln.services.brain.tasks import EventPublisher, Task
from agentvln.shared.contracts.body import BodyError, Observation, ObserveRequest
from agentvln.shared.contracts.brain import (DecisionLatency, DecisionRecord, MoveCall, NavigateCall, PerceptionQuery,
                                             PlanarPose, PlannerCall, PlannerOutcome, PolicyCallInfo, Refusal,
                                             StateRecord, StopCall)
from agentvln.shared.contracts.perception import PerceiveRequest, PerceiveResult
from agentvln.shared.contracts.planner import (MoveRequest, MoveResult, NavigateRequest, NavigateResult, StopRequest,
                                               StopResult)
from agentvln.shared.messages import DEFAULT_GEOMETRY, CameraView, CandidateWaypoint, TaskState
from agentvln.shared.model_input import ModelInput, candidate_pixels
from agentvln.shared.skills import SkillCallError, SkillClient, SkillReplyError, SkillTimeout, SkillUnavailable
from agentvln.shared.visual_prompt import encode_image

log = logging.getLogger(__name__)
ResultT = TypeVar("ResultT", bound=BaseModel)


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
        self.history: list[tuple[int, np.ndarray]] = []  # (frame seq, colour) of every earlier decision
        self.results: list[Outcome] = []
        self.max_steps = task.options.max_steps or settings.max_steps
        self.max_seconds = task.options.max_seconds or settings.max_seconds
        dialect = task.options.dialect or settings.dialect
        if settings.conjunctions == "task":
            builder = agentvln.PromptBuilder(builder.seed)  # the task's own sequence, from its start
        self.dialect: Dialect[Any] = (agentvln.AgentVLNDialect(builder) if dialect == "agentvln"
                                      else ToolsDialect(settings.qd_rounds))
        self.tools: list[dict[str, Any]] | None = None
        self.described = False  # the offered skills' descriptions were asked for (once per task)
        self.policy_call: PolicyCallInfo | None = None  # the latest reply's, for the decision event
        self.last_dispatch_s = self.skill_s = self.policy_s = 0.0
        self.geometry = DEFAULT_GEOMETRY  # the body's, from each observation
        # the official grammar's outputs, executed in the paper's or the official way (stop rule state included)
        self.executor = Executor(settings, self._dispatch, self._remaining_steps, is_cancelled)
        self.stopping = False  # the decision's motion ended the task with STOP (the official stop rule)

    async def run(self) -> None:
        task = self.task
        task.state, task.started = TaskState.RUNNING, time.time()
        self.events.publish(task, "state", "started", StateRecord(backend=self.policy.name))
        try:
            await self._wait_for_services()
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
        self.events.publish(task, "state", task.reason or "", StateRecord(
            steps=task.steps, decisions=task.decisions, seconds=task.finished - (task.started or task.finished)))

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

    async def _wait_for_services(self) -> None:
        """Wait, bounded by ``services_wait_s``, until the skills each decision calls are live.

        A task submitted while its body, perception or planner is still starting (or being restarted
        by `agentvln up` or compose) would otherwise fail at once on its first ``observe``. The wait is
        told in state events (``waiting_for``, then ``waited_s``); a cancel ends it.
        """
        s = self.settings
        needed = [f"{s.body}/observe", f"{s.perception}/perceive",
                  *(f"{s.planner}/{name}" for name in ("navigate", "move", "stop"))]
        started = time.monotonic()
        missing = await self._not_live(needed)
        told: list[str] = []
        while missing:
            if missing != told:
                log.info("task %s waits for %s", self.task.task_id, ", ".join(missing))
                self.events.publish(self.task, "state", f"waiting for {', '.join(missing)}",
                                    StateRecord(waiting_for=missing))
                told = missing
            if self.is_cancelled():
                raise TaskEnded(TaskState.CANCELLED, "cancelled")
            if time.monotonic() - started >= s.services_wait_s:
                raise TaskEnded(TaskState.FAILED, f"error: {', '.join(missing)} not live after "
                                                  f"{s.services_wait_s:g} s")
            await asyncio.sleep(_WAIT_POLL_S)
            missing = await self._not_live(needed)
        if told:
            waited = time.monotonic() - started
            self.events.publish(self.task, "state", f"services live after {waited:.1f} s",
                                StateRecord(waited_s=waited))

    async def _not_live(self, skills: list[str]) -> list[str]:
        """Those of ``skills`` without a liveliness token (all of them when the router does not answer)."""
        try:
            live = {ref.qualified_name for ref in await self.client.list_skills(timeout=1.0)}
        except SkillCallError:
            live = set()
        return [name for name in skills if name not in live]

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
        needs_depth = self.policy.needs_depth
        observed: Observation = await self._call(
            f"{s.body}/observe", ObserveRequest(depth=needs_depth, rgb=s.observe_rgb, jpeg_quality=s.observe_jpeg_quality,
                                                depth_encoding=s.observe_depth if needs_depth else None), Observation)
        try:
            frame = observed.decoded()  # arrays again, whatever observe_rgb / observe_depth fetched
        except ValueError as exc:
            raise TaskEnded(TaskState.FAILED, f"error: {s.body}/observe sent a frame that does not decode ({exc})") from None
        self.geometry = observed.state.geometry or self.geometry
        ta = time.perf_counter()
        perceived: PerceiveResult = await self._call(
            f"{s.perception}/perceive",
            PerceiveRequest(frame_seq=frame.seq, source=self.task.options.map_source or "depth"), PerceiveResult)
        tc = time.perf_counter()
        candidates = perceived.candidates
        shown = [self.history[i] for i in agentvln.sample_history(len(self.history), s.history_frames)]
        self.skill_s = tc - t0
        self.policy_s = 0.0
        record = await self._decision(frame, candidates, shown)
        self.history.append((frame.seq, frame.rgb))  # after the call, as the official evaluation does
        self.task.decisions += 1
        total = time.perf_counter() - t0
        skill_s = self.skill_s + self.last_dispatch_s
        record.latency = DecisionLatency(observe_s=ta - t0, perceive_s=tc - ta, policy_s=self.policy_s,
                                         skill_s=self.last_dispatch_s, brain_s=total - skill_s - self.policy_s)
        record.policy_call = self.policy_call  # a VLM's images encoded, cache hits, phases
        record.decision, record.frame_seq, record.steps = self.task.decisions, frame.seq, self.task.steps
        record.candidates = [c.pixel for c in candidates]
        record.pose, record.image_size = _planar_pose(frame), (frame.intrinsics.width, frame.intrinsics.height)
        record.frame_jpeg = _thumbnail(frame.rgb, s.event_frame_width)
        self.events.publish(self.task, "decision", record.stage, record)
        if record.stage == "stop" or self.stopping:
            raise TaskEnded(TaskState.SUCCEEDED, "stop")

    async def _ask(self, inp: DecisionInput) -> str:
        started = time.perf_counter()
        try:
            reply: PolicyReply = await self.policy.decide(inp)
        finally:
            self.policy_s += time.perf_counter() - started
        self.policy_call = reply.call_info
        return reply.text

    def _input(self, frame: CameraView, candidates: list[CandidateWaypoint], prompt: str, images: list[Any],
               **extra: Any) -> DecisionInput:
        return DecisionInput(instruction=self.task.instruction, prompt=prompt, images=images, frame=frame,
                             candidates=candidates, decision=self.task.decisions, client=self.client,
                             body=self.settings.body, results=list(self.results), geometry=self.geometry, **extra)

    async def _decision(self, frame: CameraView, candidates: list[CandidateWaypoint],
                        shown: list[tuple[int, np.ndarray]]) -> DecisionRecord:
        """Ask the policy (and answer its perception questions, up to the dialect's rounds), then move.

        The dialect says what to ask and which planner request follows; this makes the calls.
        """
        d = self.dialect
        self.last_dispatch_s = 0.0
        view = View(instruction=self.task.instruction, rgb=frame.rgb, frame_seq=frame.seq, candidates=candidates,
                    history=[rgb for _, rgb in shown], remaining_steps=max(1, self.max_steps - self.task.steps))
        tools, images = await self._tool_list(), d.images(view)
        answers: list[str] = []
        queries: list[PerceptionQuery] = []
        for round_ in range(d.rounds + 1):
            prompt = d.prompt(view, answers)
            if self.settings.record_inputs is not None:
                await self._record_input(prompt, images, tools, frame.seq, [seq for seq, _ in shown], view, round_)
            raw = await self._ask(self._input(frame, candidates, prompt, images, system=d.system, tools=tools))
            if self.settings.record_inputs is not None:
                await self._record_output(raw, round_)
            parsed = d.parse(raw)
            question = d.question(parsed, frame.seq) if round_ < d.rounds else None
            if question is None:
                break
            answer = await self._answer(question)
            answers.append(answer)
            queries.append(PerceptionQuery(call=question.asked, answer=answer))
        if isinstance(d, agentvln.AgentVLNDialect):
            executed = await self.executor.execute(parsed, view, frame, self.geometry.camera_height)
            self.stopping = executed.stop
            first = executed.record.calls[0] if executed.record.calls else None
            record = DecisionRecord(decision=self.task.decisions, stage=executed.stage, prompt=prompt[:300], raw=raw,
                                    execution=executed.record)
            call, result = (first.call, first.result) if first else (None, None)
        else:
            plan = d.plan(parsed, view)
            call, result = await self._follow(plan)
            record = DecisionRecord(decision=self.task.decisions, stage=plan.stage, prompt=prompt[:300], raw=raw)
        if d.asks_questions:
            record.queries = queries
        record.parsed, record.call, record.result = d.described(parsed), call, result
        return record

    def _remaining_steps(self) -> int:
        return max(0, self.max_steps - self.task.steps)

    async def _record_input(self, prompt: str, images: list[np.ndarray], tools: list[dict[str, Any]] | None,
                            seq: int, history: list[int], view: View, round_: int) -> None:
        """The debug recording (``record_inputs``): the decision's ``ModelInput`` and its frames, lossless.

        What the model is shown, as the dataset export writes it: the recording is read back with the
        export's and the trainer's code (the parity test compares the token ids and pixel values).
        """
        d = self.dialect
        current = f"frames/{seq:08d}{'' if images[-1] is view.rgb else '_shown'}.png"
        inp = ModelInput(dialect="agentvln" if isinstance(d, agentvln.AgentVLNDialect) else "tools",
                         instruction=self.task.instruction, candidates=candidate_pixels([c.pixel for c in view.candidates]),
                         system=d.system, prompt=prompt, history=[f"frames/{s:08d}.png" for s in history],
                         current=current, tools=tools)
        folder, name = self._recording(round_)
        await asyncio.to_thread(_write_recording, folder, name, inp, list(zip(inp.frames, images, strict=True)))

    def _recording(self, round_: int) -> tuple[Path, str]:
        """This task's recording folder and the current decision's file stem in it."""
        folder = Path(self.settings.record_inputs or ".") / self.task.task_id
        return folder, f"decision_{self.task.decisions:04d}" + (f"_{round_}" if round_ else "")

    async def _record_output(self, raw: str, round_: int) -> None:
        """The policy's text for the recorded input (``<stem>.output.txt``) and, once, ``task.json`` (the task's
        id, episode and instruction): with them a recording is a training sample (``agentvln dataset record``)."""
        folder, name = self._recording(round_)
        await asyncio.to_thread(_write_output, folder, name, raw, self.task)

    async def _answer(self, question: Question) -> str:
        """A QD-PCoT question answered in words; a pixel in it refers to this decision's frame."""
        if question.error is not None:
            return f"error: bad arguments: {question.error}"
        assert question.request is not None and question.output is not None
        started = time.perf_counter()
        try:
            result = await self._call(question.skill, question.request, question.output)
        except SkillReplyError as exc:
            return f"error: {exc.code}: {exc.detail}"
        finally:
            self.skill_s += time.perf_counter() - started
        return self.dialect.answer(result)

    async def _tool_list(self) -> list[dict[str, Any]] | None:
        """The dialect's tools from the live skills' descriptions, asked for once per task."""
        if not self.described:
            found = []
            for qualified in self.dialect.offered:
                with contextlib.suppress(SkillCallError):
                    found.append(await self.client.describe(qualified))
            self.tools, self.described = self.dialect.tools(found), True
        return self.tools

    async def _follow(self, plan: Plan) -> tuple[PlannerCall | None, PlannerOutcome | None]:
        """The planner call a plan names (none for STOP), as the decision event records it, and its result."""
        if plan.refused is not None:
            self.results.append(plan.refused)
            log.info("task %s: %s; moving forward", self.task.task_id, plan.note)
        if plan.request is None:
            return None, None
        return await self._dispatch(plan.request)

    async def _dispatch(self, request: NavigateRequest | MoveRequest | StopRequest) -> tuple[PlannerCall, PlannerOutcome]:
        """One planner call, as the decision event records it, and its result."""
        skill = f"{self.settings.planner}/{_SKILLS[type(request)]}"
        call: PlannerCall = (NavigateCall(skill=skill, arguments=request) if isinstance(request, NavigateRequest) else
                             MoveCall(skill=skill, arguments=request) if isinstance(request, MoveRequest) else
                             StopCall(skill=skill, arguments=request))
        return call, await self._run_skill(skill, request)

    async def _run_skill(self, skill: str, request: NavigateRequest | MoveRequest | StopRequest) -> PlannerOutcome:
        """One motion skill call: steps counted, e-stop ends the task, refusals recorded and survived."""
        started = time.perf_counter()
        output = _RESULTS[type(request)]
        try:
            result: NavigateResult | MoveResult | StopResult = await self._call(skill, request, output)
        except SkillReplyError as exc:
            self.last_dispatch_s += time.perf_counter() - started
            if exc.code == BodyError.ESTOP:
                raise TaskEnded(TaskState.CANCELLED, "estop") from None
            self.results.append(Outcome(skill=skill, error=exc.code))
            return Refusal(error=exc.code, detail=exc.detail)
        self.last_dispatch_s += time.perf_counter() - started
        if isinstance(result, StopResult):
            steps, reason = 0, "stopped"
        else:
            steps, reason = (result.steps if isinstance(result, NavigateResult)  # its recoveries' included
                             else result.executed + sum(r.steps for r in result.recoveries or ())), result.reason
        self.task.steps += steps
        if reason == "estop":
            raise TaskEnded(TaskState.CANCELLED, "estop")
        self.results.append(Outcome(skill=skill, reason=reason, steps=steps))
        return result


_WAIT_POLL_S = 0.25
"""How often a waiting task asks which skills are live (one liveliness query through the router)."""
_RESULTS: dict[type[BaseModel], type[BaseModel]] = {NavigateRequest: NavigateResult, MoveRequest: MoveResult,
                                                     StopRequest: StopResult}
"""The result model of each planner request the loop sends."""
_SKILLS: dict[type[BaseModel], str] = {NavigateRequest: "navigate", MoveRequest: "move", StopRequest: "stop"}
"""The planner skill each request goes to."""


def _write_recording(folder: Path, name: str, inp: ModelInput, frames: list[tuple[str, np.ndarray]]) -> None:
    """A recorded decision: its input as JSON, each frame once, as PNG (lossless: the pixels the model saw)."""
    for ref, rgb in frames:
        path = folder / ref
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                raise OSError(f"cannot write {path}")
    (folder / f"{name}.json").write_text(inp.model_dump_json(indent=1))


def _write_output(folder: Path, name: str, raw: str, task: Task) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.output.txt").write_text(raw)
    if not (folder / "task.json").exists():  # written once, at the task's first answer
        (folder / "task.json").write_text(task.model_dump_json(include={"task_id", "episode_id", "instruction"},
                                                               indent=1))


def _planar_pose(frame: CameraView) -> PlanarPose:
    """Where the camera stood, as a person reads a map: x, y and heading of the optical axis."""
    rotation, t = frame.pose.rotation, frame.pose.translation
    return PlanarPose(x=float(t[0]), y=float(t[1]), yaw=math.atan2(float(rotation[1, 2]), float(rotation[0, 2])))


def _thumbnail(rgb: np.ndarray, width: int) -> str | None:
    """The frame the decision was made on, as a small base64 JPEG (what the dashboard shows)."""
    if width <= 0:
        return None
    height = max(1, round(rgb.shape[0] * width / rgb.shape[1]))
    small = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
    return base64.b64encode(encode_image(small, "jpeg", quality=75)).decode("ascii")
