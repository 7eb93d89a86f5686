"""The brain's decision loop in-process, against a fake skill client: what each decision asks of the
other services, with the frame number carried from `observe` to the motion call."""

from __future__ import annotations

import asyncio
import json
import random
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel

from agentvln.services.brain.backends.replay import ReplayPolicy
from agentvln.services.brain.dialects.agentvln import (CONJUNCTIONS, PromptBuilder, actions_text, target_text,
                                                       waypoint_text)
from agentvln.services.brain.loop import Runner
from agentvln.services.brain.settings import BrainSettings
from agentvln.services.brain.tasks import EventPublisher
from agentvln.shared.contracts.body import ObserveRequest, observation
from agentvln.shared.contracts.brain import (DecisionRecord, NavigateCall, OfficialOutput, Refusal, StateRecord,
                                             TaskEvent)
from agentvln.shared.contracts.perception import PerceiveRequest, PerceiveResult
from agentvln.shared.contracts.perception import Answer, MeasureRequest
from agentvln.shared.contracts.planner import (MoveRequest, MoveResult, NavigateRequest, NavigateResult, RecoveryRecord,
                                               StopRequest, StopResult)
from agentvln.shared.messages import (BodyState, CameraIntrinsics, CameraView, CandidateWaypoint, Pose, RGBDFrame, SkillCall,
                                      Task,
                                      TaskState)
from agentvln.shared.skills import SkillDescription, SkillReplyError, SkillUnavailable, Tau
from agentvln.shared.skills.client import SkillRef

K = CameraIntrinsics.from_hfov(64, 48, 110.0)
CANDIDATES = [CandidateWaypoint(id=i, pixel=(10.0 + 20 * i, 40.0), world=(1.0 + i, 0.5, 0.0), distance=1.0 + i,
                                bearing=0.1 * i) for i in range(3)]


class FakeServices:
    """The brain's one seam: its skill client. Frames are numbered 100, 101, ...; `navigate` and `move`
    answer as the planner would, or with the refusal queued in ``refusals``."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, BaseModel]] = []
        self.seq = 99
        self.refusals: list[str] = []
        self.down: set[str] = set()  # services not serving (yet): no liveliness token, calls unanswered
        self.move_recoveries: list[RecoveryRecord] | None = None  # what the planner's move recovery ran

    async def list_skills(self, timeout: float = 1.0) -> list[SkillRef]:
        skills = ("sim/observe", "perception/perceive", "perception/measure", "planner/navigate", "planner/move",
                  "planner/stop")
        return [SkillRef(*name.split("/"), key=f"k/{name}") for name in skills if name.split("/")[0] not in self.down]

    async def call(self, skill: str, request: BaseModel, *, output: type[BaseModel] | None = None,
                   timeout: float = 0) -> Any:
        if skill.split("/")[0] in self.down:
            raise SkillUnavailable(f"no live skill {skill}")
        self.calls.append((skill, request))
        if skill == "sim/observe":
            assert isinstance(request, ObserveRequest)
            self.seq += 1
            frame = RGBDFrame(seq=self.seq, stamp=0.0, intrinsics=K, pose=Pose.from_planar(0.0, 0.0, 0.0, 1.25),
                              rgb=np.full((48, 64, 3), self.seq % 256, np.uint8), depth=np.ones((48, 64), np.float32))
            return observation(frame, BodyState(seq=self.seq, x=0.0, y=0.0, yaw=0.0), request)
        if skill == "perception/perceive":  # by number: the brain never sends the frame itself
            assert isinstance(request, PerceiveRequest) and request.frame is None and request.frame_seq == self.seq
            return PerceiveResult(candidates=CANDIDATES, source="depth", frame_seq=request.frame_seq, pose=(0, 0, 0),
                                  image_size=(64, 48), coordinates="", explored_m2=1.0)
        if self.refusals:
            code = self.refusals.pop(0)
            raise SkillReplyError(skill, code, f"refused: {code}")
        if skill == "planner/navigate":
            assert isinstance(request, NavigateRequest) and output is NavigateResult
            return NavigateResult(reason="reached", steps=4, path_length=1.0, final_distance=0.1, collisions=0,
                                  replans=0, goal=(1.0, 0.5))
        if skill == "planner/move":
            assert isinstance(request, MoveRequest) and output is MoveResult
            return MoveResult(executed=request.count, collisions=0, moved=0.25, turned=0.0, reason="done",
                              recoveries=self.move_recoveries)
        if skill == "planner/stop":
            assert isinstance(request, StopRequest) and output is StopResult
            return StopResult(stopped=False, estop=request.estop == "engage")
        if skill == "perception/measure":
            assert isinstance(request, MeasureRequest) and output is Answer
            return Answer(answered=True, answer=f"The pixel of frame {request.frame_seq} is 2.0 meters away.")
        raise AssertionError(skill)

    async def describe(self, skill: str) -> SkillDescription:
        service, name = skill.split("/")
        return SkillDescription(name=name, service=service, key=f"k/{skill}", description=f"{name} it.",
                                tau=Tau.PLANNING, input_schema={"type": "object", "properties": {}}, output_schema={},
                                cancellable=True)

    def motions(self) -> list[BaseModel]:
        return [r for s, r in self.calls if s.startswith("planner/")]


async def run(outputs: list[str], services: FakeServices, **settings_: Any) -> tuple[Task, list]:
    settings = BrainSettings(_env_file=None, robot="unit", event_frame_width=0, **settings_)  # type: ignore[call-arg]
    task = Task(task_id="t1", instruction="Walk past the sofa and stop by the plant.")
    events = EventPublisher(None, settings.keys)
    runner = Runner(task, ReplayPolicy(outputs), services, settings, events, PromptBuilder(),  # type: ignore[arg-type]
                    is_cancelled=lambda: False)
    await runner.run()
    return task, events.log["t1"]


async def test_each_motion_names_what_it_refers_to_and_the_frame_number_goes_through() -> None:
    services = FakeServices()
    task, events = await run([waypoint_text(CANDIDATES[1].pixel), target_text((30, 20)),
                              actions_text(["left", "left", "forward"]), "STOP"], services)
    assert task.state is TaskState.SUCCEEDED and task.reason == "stop" and task.decisions == 4
    waypoint, target, turn, forward = services.motions()
    assert waypoint == NavigateRequest(waypoint=CANDIDATES[1], max_steps=500)  # the candidate itself, not an id
    assert target.pixel == (30, 20) and target.frame_seq == 101  # the pixel of the second decision's frame
    assert turn == MoveRequest(action="left", count=2)  # the whole sequence, one move per run
    assert forward == MoveRequest(action="forward", count=1)
    assert task.steps == 4 + 4 + 2 + 1
    decisions = [e for e in events if e.kind == "decision"]
    records = [e.data for e in decisions]
    assert all(isinstance(d, DecisionRecord) for d in records)
    assert [d.frame_seq for d in records] == [100, 101, 102, 103]
    assert records[1].call.arguments == NavigateRequest(pixel=(30, 20), frame_seq=101, max_steps=496)
    assert json.loads(decisions[1].wire())["data"]["call"]["arguments"] == {"pixel": [30.0, 20.0], "frame_seq": 101,
                                                                            "max_steps": 496}  # nulls left out
    assert [d.stage for d in records] == ["global", "local", "correction", "stop"]


async def test_a_moves_recovery_primitives_count_as_steps_and_travel_in_the_decision_event() -> None:
    services = FakeServices()
    services.move_recoveries = [RecoveryRecord(behaviour="back_up", round=1, outcome="done", steps=1, moved=-0.25),
                                RecoveryRecord(behaviour="rotate", round=1, outcome="done", steps=2, turned=30.0)]
    task, events = await run([actions_text(["forward"] * 3), "STOP"], services)
    assert task.steps == 3 + 1 + 2
    first = next(e.data for e in events if e.kind == "decision")
    assert isinstance(first.result, MoveResult) and [r.behaviour for r in first.result.recoveries or []] == [
        "back_up", "rotate"]


async def test_a_refusal_is_recorded_for_the_next_decision_and_an_estop_ends_the_task() -> None:
    services = FakeServices()
    services.refusals = ["goal_in_obstacle", "estop"]
    task, events = await run([target_text((30, 20)), waypoint_text(CANDIDATES[0].pixel), "STOP"], services)
    assert task.state is TaskState.CANCELLED and task.reason == "estop" and task.decisions == 1
    first = next(e for e in events if e.kind == "decision")
    assert first.data.result == Refusal(error="goal_in_obstacle", detail="refused: goal_in_obstacle")


@pytest.mark.parametrize("raw", ["no grammar at all", "<frontiers_coord> (9999, 9999)"])
async def test_unusable_outputs_fall_back_as_the_official_code_does(raw: str) -> None:
    services = FakeServices()
    task, _ = await run([raw, "STOP"], services)
    (motion,) = services.motions()
    if raw.startswith("<frontiers"):  # a pixel outside the image: the candidate nearest it (not a refused navigate)
        assert motion == NavigateRequest(waypoint=CANDIDATES[2], max_steps=500)
    else:
        assert motion == MoveRequest(action="forward", count=1)
    assert task.state is TaskState.SUCCEEDED


def tool_call(name: str, **arguments: Any) -> str:
    return f'<tool_call>{{"name": "{name}", "arguments": {json.dumps(arguments)}}}</tool_call>'


async def test_the_tools_dialect_speaks_in_candidate_ids_and_the_brain_sends_what_they_name() -> None:
    services = FakeServices()
    outputs = [tool_call("perception__measure", pixel=[30, 20]), tool_call("planner__navigate", candidate=2),
               tool_call("planner__stop", estop="engage"),  # a halt, never the model's e-stop
               tool_call("planner__navigate", candidate=9),  # no such candidate: recorded, one FORWARD
               tool_call("done")]
    task, events = await run(outputs, services, dialect="tools")
    assert task.state is TaskState.SUCCEEDED and task.decisions == 4
    asked = next(r for s, r in services.calls if s == "perception/measure")
    assert asked.frame_seq == 100  # the question's pixel is in the decision's frame
    navigate, stop, fallback = services.motions()
    assert navigate == NavigateRequest(waypoint=CANDIDATES[2], max_steps=500)
    assert stop == StopRequest() and fallback == MoveRequest(action="forward", count=1)
    decisions = [e for e in events if e.kind == "decision"]
    (query,) = decisions[0].data.queries
    assert query.answer == "The pixel of frame 100 is 2.0 meters away."
    assert query.call == SkillCall(skill="perception/measure", arguments={"pixel": [30, 20]})  # as the model wrote it
    assert [d.data.stage for d in decisions] == ["global", "correction", "correction", "stop"]
    assert isinstance(decisions[0].data.parsed, SkillCall) and decisions[0].data.parsed.skill == "planner/navigate"


class DepthReader(ReplayPolicy):
    """A policy that reads depth (as rules and oracle do): the brain must observe the whole frame for it."""

    needs_depth = True

    def __init__(self, outputs: list[str]) -> None:
        super().__init__(outputs)
        self.frames: list[CameraView] = []

    async def decide(self, inp):  # noqa: ANN001, ANN201 - the Policy protocol's signature
        self.frames.append(inp.frame)
        return await super().decide(inp)


async def _run_depth_reader(needs_depth: bool, **settings: object) -> tuple[FakeServices, DepthReader]:
    """One task to its STOP with a policy that does or does not read depth, under these brain settings."""
    services = FakeServices()
    brain = BrainSettings(_env_file=None, robot="unit", event_frame_width=0, **settings)  # type: ignore[call-arg]
    policy = DepthReader(["STOP"])
    policy.needs_depth = needs_depth
    runner = Runner(Task(task_id="t1", instruction="Stop."), policy, services, brain,  # type: ignore[arg-type]
                    EventPublisher(None, brain.keys), PromptBuilder(), is_cancelled=lambda: False)
    await runner.run()
    return services, policy


@pytest.mark.parametrize("needs_depth", [False, True])
async def test_the_policy_is_shown_colour_only_unless_it_reads_depth(needs_depth: bool) -> None:
    services, policy = await _run_depth_reader(needs_depth)
    (observe,) = [r for s, r in services.calls if s == "sim/observe"]
    assert isinstance(observe, ObserveRequest) and not observe.encoded  # by default: exact, raw colour
    assert observe.depth is needs_depth and observe.depth_mode == ("float32" if needs_depth else "none")
    (frame,) = policy.frames
    assert isinstance(frame, RGBDFrame) is needs_depth and frame.seq == 100


@pytest.mark.parametrize("needs_depth", [False, True])
async def test_the_brain_fetches_the_encodings_its_settings_name_and_the_policy_gets_arrays(needs_depth: bool) -> None:
    services, policy = await _run_depth_reader(needs_depth, observe_rgb="jpeg", observe_jpeg_quality=70,
                                               observe_depth="uint16_mm_zstd")
    (observe,) = [r for s, r in services.calls if s == "sim/observe"]
    assert isinstance(observe, ObserveRequest) and observe.rgb == "jpeg" and observe.jpeg_quality == 70
    assert observe.depth_mode == ("uint16_mm_zstd" if needs_depth else "none")  # depth only for a depth reader
    (frame,) = policy.frames
    assert isinstance(frame, RGBDFrame) is needs_depth and isinstance(frame.rgb, np.ndarray)
    assert np.abs(frame.rgb.astype(int) - 100).max() <= 2  # the fake's flat grey frame 100, through JPEG
    if isinstance(frame, RGBDFrame):
        assert np.array_equal(frame.depth, np.ones((48, 64), np.float32))  # 1 m is exact in millimetres


async def test_every_event_is_its_kinds_record() -> None:
    services = FakeServices()
    _, events = await run([waypoint_text(CANDIDATES[1].pixel), "STOP"], services)
    started, navigate, stop, ended = events
    assert started.data == StateRecord(backend="replay")
    assert isinstance(ended.data, StateRecord) and ended.data.decisions == 2
    first = navigate.data
    assert isinstance(first, DecisionRecord)
    assert (first.decision, first.stage, first.frame_seq, first.steps) == (1, "global", 100, 4)  # navigate took 4
    assert isinstance(first.call, NavigateCall) and first.call.skill == "planner/navigate"
    assert isinstance(first.result, NavigateResult) and first.result.reason == "reached"
    assert first.latency is not None and first.parsed == OfficialOutput(kind="waypoint", pixel=(30, 40))
    assert first.queries is None and "queries" not in json.loads(navigate.wire())["data"]  # the official dialect asks none
    last = stop.data
    assert isinstance(last, DecisionRecord) and last.stage == "stop" and last.call is None and last.result is None
    for event in events:  # what a subscriber reads is what the brain held, record types included
        assert TaskEvent.model_validate_json(event.wire()) == event


async def test_a_task_waits_for_services_still_starting_then_runs() -> None:
    """A task submitted while the body and planner are not serving yet waits for them (and says so) instead
    of failing on its first observe."""
    services = FakeServices()
    services.down = {"sim", "planner"}
    settings = BrainSettings(_env_file=None, robot="unit", event_frame_width=0)  # type: ignore[call-arg]
    task = Task(task_id="t1", instruction="Stop.")
    events = EventPublisher(None, settings.keys)
    runner = Runner(task, ReplayPolicy(["STOP"]), services, settings, events, PromptBuilder(),  # type: ignore[arg-type]
                    is_cancelled=lambda: False)
    running = asyncio.create_task(runner.run())
    await wait_until(lambda: len(events.log.get("t1", [])) >= 2)
    services.down.discard("sim")  # the body comes first, the planner later
    await wait_until(lambda: len(events.log["t1"]) >= 3)
    assert not running.done() and task.state is TaskState.RUNNING
    services.down.clear()
    await asyncio.wait_for(running, 10)
    assert task.state is TaskState.SUCCEEDED, task.reason
    messages = [e.message for e in events.log["t1"]]
    assert messages[:3] == ["started", "waiting for sim/observe, planner/navigate, planner/move, planner/stop",
                            "waiting for planner/navigate, planner/move, planner/stop"]
    assert messages[3].startswith("services live after") and events.log["t1"][3].data.waited_s > 0
    assert [e.data.waiting_for for e in events.log["t1"][1:3]] == [
        ["sim/observe", "planner/navigate", "planner/move", "planner/stop"],
        ["planner/navigate", "planner/move", "planner/stop"]]


async def test_the_wait_is_bounded_and_a_cancel_ends_it() -> None:
    services = FakeServices()
    services.down = {"perception"}
    settings = BrainSettings(_env_file=None, robot="unit", event_frame_width=0,  # type: ignore[call-arg]
                             services_wait_s=0.5)
    task, events = await run(["STOP"], services, services_wait_s=0.5)
    assert task.state is TaskState.FAILED and task.reason == "error: perception/perceive not live after 0.5 s"
    assert [e.message for e in events][1] == "waiting for perception/perceive"
    assert not services.calls  # never observed: nothing was asked of a body with nobody to map it

    cancelled = False
    task = Task(task_id="t2", instruction="Stop.")
    publisher = EventPublisher(None, settings.keys)
    runner = Runner(task, ReplayPolicy(["STOP"]), services, settings.model_copy(update={"services_wait_s": 60.0}),
                    publisher, PromptBuilder(), is_cancelled=lambda: cancelled)  # type: ignore[arg-type]
    running = asyncio.create_task(runner.run())
    await wait_until(lambda: len(publisher.log.get("t2", [])) >= 2)
    cancelled = True
    await asyncio.wait_for(running, 5)
    assert task.state is TaskState.CANCELLED and task.reason == "cancelled"


async def wait_until(predicate: Any, timeout: float = 10.0) -> None:
    """Poll ``predicate`` on the event loop until it holds (the runner runs beside it)."""
    deadline = asyncio.get_running_loop().time() + timeout
    while not predicate():
        assert asyncio.get_running_loop().time() < deadline, "timed out"
        await asyncio.sleep(0.01)


@pytest.mark.parametrize("dialect", ["agentvln", "tools"])
async def test_record_inputs_writes_each_decisions_model_input_and_its_frames_losslessly(tmp_path, dialect: str) -> None:
    from agentvln.shared.model_input import ModelInput, read_frame

    outputs = ([actions_text(["forward"])] * 2 + ["STOP"] if dialect == "agentvln" else
               [tool_call("planner__move", action="forward", count=1)] * 2 + [tool_call("done")])
    task, _ = await run(outputs, FakeServices(), record_inputs=tmp_path, dialect=dialect)
    assert task.decisions == 3
    folder = tmp_path / "t1"
    inputs = [ModelInput.model_validate_json((folder / f"decision_{n:04d}.json").read_text()) for n in range(3)]
    assert [i.history for i in inputs] == [[], ["frames/00000100.png"], ["frames/00000100.png", "frames/00000101.png"]]
    shown = "_shown" if dialect == "tools" else ""  # the tools dialect's current frame has the markers drawn
    assert [i.current for i in inputs] == [f"frames/{s:08d}{shown}.png" for s in (100, 101, 102)]
    assert all(i.instruction == "Walk past the sofa and stop by the plant." and i.dialect == dialect for i in inputs)
    assert inputs[0].candidates == [(10, 40), (30, 40), (50, 40)]
    assert inputs[2].prompt.count("<image>") == 3 and (inputs[2].system is None) is (dialect == "agentvln")
    assert np.array_equal(read_frame(folder / "frames/00000101.png"), np.full((48, 64, 3), 101, np.uint8))
    # each input's answer beside it, and the task once: a recording is a training sample (dataset record)
    assert [(folder / f"decision_{n:04d}.output.txt").read_text() for n in range(3)] == outputs
    assert json.loads((folder / "task.json").read_text()) == {
        "task_id": "t1", "episode_id": None, "instruction": "Walk past the sofa and stop by the plant."}


@pytest.mark.parametrize(("conjunctions", "same"), [("task", True), ("run", False)])
async def test_conjunctions_run_on_across_tasks_or_start_afresh_with_each(conjunctions: str, same: bool) -> None:
    """``run`` (the official evaluation's): one sequence over the service's tasks; ``task``: each task's
    prompts are its own, whatever the service ran before (a recorded run and a deployment meet the same)."""
    settings = BrainSettings(_env_file=None, robot="unit", event_frame_width=0, conjunctions=conjunctions)  # type: ignore[call-arg]
    shared = PromptBuilder()  # the service's, as BrainState holds it
    prompts: list[list[str]] = []

    class Capture(ReplayPolicy):
        async def decide(self, inp: Any) -> Any:
            prompts[-1].append(inp.prompt)
            return await super().decide(inp)

    for n in range(2):  # two decisions each (the first two draws of seed 42 are the same; the third is not)
        task = Task(task_id=f"t{n}", instruction="Walk to the plant.")
        prompts.append([])
        runner = Runner(task, Capture([actions_text(["left"]), "STOP"]), FakeServices(), settings,  # type: ignore[arg-type]
                        EventPublisher(None, settings.keys), shared, is_cancelled=lambda: False)
        await runner.run()
    reference = random.Random(42)
    draws = [reference.choice(CONJUNCTIONS) for _ in range(4)]
    assert [p.endswith(f"{d}<image>.") for p, d in zip(prompts[0], draws, strict=False)] == [True, True]
    assert (prompts[1] == prompts[0]) is same
    if not same:  # the second task's prompts carry the sequence's third and fourth draws
        assert [p.endswith(f"{d}<image>.") for p, d in zip(prompts[1], draws[2:], strict=True)] == [True, True]
