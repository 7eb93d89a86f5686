"""The tools dialect: tools from describe schemas, and tool calls parsed from both wire forms."""

from __future__ import annotations

import json

import pytest

from agentvln.services.brain.dialects.tools import (
    ToolArgumentError,
    ToolParseError,
    motion_request,
    openai_tools,
    perception_request,
    parse_tool_call,
    qwen_tools_block,
    tool_name,
    user_text,
)
from agentvln.shared.contracts.perception import Answer, MeasureRequest, PixelRequest
from agentvln.shared.contracts.planner import MoveRequest
from agentvln.shared.messages import CandidateWaypoint, SkillCall
from agentvln.shared.skills import SkillDescription, Tau


def _described(service: str, name: str, properties: dict) -> SkillDescription:
    return SkillDescription(name=name, service=service, key=f"k/{service}/{name}", description=f"{name} it.",
                            tau=Tau.PLANNING, input_schema={"type": "object", "properties": properties},
                            output_schema={}, cancellable=True)


def test_tools_come_from_the_skills_describe_schemas() -> None:
    described = [_described("planner", "navigate", {"waypoint": {"type": "object"}, "frame_seq": {"type": "integer"}}),
                 _described("perception", "measure", {"question": {"type": "string"}, "frame_seq": {"type": "integer"}}),
                 _described("sim", "truth", {})]  # privileged: never offered
    tools = openai_tools(described)
    names = [t["function"]["name"] for t in tools]
    assert names == ["perception__measure", "planner__navigate", "done"]
    # the model picks by this decision's candidate ids and pixels; frame numbers are the brain's to fill
    assert tools[0]["function"]["parameters"]["properties"] == {"question": {"type": "string"}}
    navigate = tools[1]["function"]["parameters"]["properties"]
    assert {"candidate", "pixel"} <= set(navigate) and not {"waypoint", "frame_seq"} & set(navigate)
    assert tools[1]["function"]["description"] == "navigate it."
    block = qwen_tools_block(tools)
    listed = block.split("<tools>\n", 1)[1].split("\n</tools>", 1)[0].splitlines()
    assert [json.loads(line)["function"]["name"] for line in listed] == names and "<tool_call>" in block


def test_user_text_lists_candidates_and_answers() -> None:
    text = user_text("Stop at the sofa.", [(0, 320.4, 400.9), (1, 10, 20)], ["The sofa is 2.0 meters in front of you."])
    assert "0: (320, 400), 1: (10, 20)" in text and text.endswith("The sofa is 2.0 meters in front of you.")
    assert "none visible" in user_text("x", [], [])


@pytest.mark.parametrize(("raw", "skill", "args"), [
    ('<tool_call>{"name": "planner__navigate", "arguments": {"candidate": 2}}</tool_call>', "planner/navigate",
     {"candidate": 2}),
    ('thinking...\n<tool_call>\n{"name": "perception__measure", "arguments": "{\\"question\\": \\"how far?\\"}"}\n'
     '</tool_call>', "perception/measure", {"question": "how far?"}),
    ('<tool_call>{"name": "done", "arguments": {}}</tool_call>', "done", {}),
])
def test_qwen_tool_calls_parse(raw: str, skill: str, args: dict) -> None:
    call = parse_tool_call(raw)
    assert call.skill == skill and call.arguments == args


def test_openai_tool_calls_parse() -> None:
    calls = [{"id": "c1", "type": "function",
              "function": {"name": "planner__move", "arguments": json.dumps({"action": "left", "count": 2})}}]
    call = parse_tool_call(openai_calls=calls)
    assert call.skill == "planner/move" and call.arguments == {"action": "left", "count": 2}


@pytest.mark.parametrize("raw", [
    "STOP", "", "<tool_call>not json</tool_call>", '<tool_call>["a"]</tool_call>',
    '<tool_call>{"name": "sim__truth", "arguments": {}}</tool_call>',
    '<tool_call>{"name": 5, "arguments": {}}</tool_call>',
    '<tool_call>{"name": "planner__navigate", "arguments": "{oops"}</tool_call>',
])
def test_bad_tool_calls_are_parse_errors(raw: str) -> None:
    with pytest.raises(ToolParseError):
        parse_tool_call(raw)


def test_tool_names_are_openai_safe() -> None:
    assert tool_name("planner/navigate") == "planner__navigate"


CANDIDATES = [CandidateWaypoint(id=i, pixel=(100.0 * i, 400.0), world=(1.0 + i, 0.5, 0.0), distance=1.0 + i, bearing=0.1)
              for i in range(3)]


def test_a_candidate_id_becomes_the_waypoint_it_names_and_a_pixel_takes_the_frame_number() -> None:
    by_id = motion_request(SkillCall(skill="planner/navigate", arguments={"candidate": 2}), CANDIDATES, 41, 30)
    assert by_id.waypoint == CANDIDATES[2] and by_id.max_steps == 30 and by_id.frame_seq is None
    by_pixel = motion_request(SkillCall(skill="planner/navigate", arguments={"pixel": [320, 300], "max_steps": 5}),
                              CANDIDATES, 41, 30)
    assert by_pixel.pixel == (320, 300) and by_pixel.frame_seq == 41 and by_pixel.max_steps == 5
    move = motion_request(SkillCall(skill="planner/move", arguments={"action": "left", "count": 2}), CANDIDATES, 41, 30)
    assert move == MoveRequest(action="left", count=2)


@pytest.mark.parametrize(("skill", "arguments", "match"), [
    ("planner/navigate", {"candidate": 7}, "candidate 7 is not among this decision's 3"),
    ("planner/navigate", {}, "exactly one of candidate, pixel"),
    ("planner/navigate", {"candidate": 1, "pixel": [1, 2]}, "exactly one of candidate, pixel"),
    ("planner/move", {"action": "jump"}, "Input should be"),
    ("perception/measure", {"pixel": "here"}, None),
])
def test_tool_arguments_a_skill_cannot_take_are_a_clear_error(skill: str, arguments: dict, match: str | None) -> None:
    call = SkillCall(skill=skill, arguments=arguments)
    with pytest.raises(ToolArgumentError, match=match):
        perception_request(call, 41) if skill.startswith("perception/") else motion_request(call, CANDIDATES, 41, 30)


@pytest.mark.parametrize("pixel", [[640, 300], [-1, 10], [320, 480]])
def test_a_pixel_outside_the_image_is_refused_before_the_planner_and_falls_back_to_forward(pixel: list[int]) -> None:
    import numpy as np

    from agentvln.services.brain.dialects.base import View
    from agentvln.services.brain.dialects.tools import ToolsDialect

    call = SkillCall(skill="planner/navigate", arguments={"pixel": pixel})
    with pytest.raises(ToolArgumentError, match=r"is outside the 640x480 image"):
        motion_request(call, CANDIDATES, 41, 30, (640, 480))
    view = View(instruction="go", rgb=np.zeros((480, 640, 3), np.uint8), frame_seq=41, candidates=CANDIDATES,
                history=[], remaining_steps=30)
    plan = ToolsDialect(0).plan(call, view)
    assert plan.request == MoveRequest(action="forward", count=1) and plan.refused is not None
    assert plan.refused.error == "bad_arguments" and "outside the 640x480 image" in (plan.note or "")
    inside = ToolsDialect(0).plan(SkillCall(skill="planner/navigate", arguments={"pixel": [639, 479]}), view)
    assert inside.request is not None and inside.request.pixel == (639, 479)  # type: ignore[union-attr]


def test_questions_refer_to_the_decisions_frame() -> None:
    request, output = perception_request(SkillCall(skill="perception/measure",
                                                   arguments={"question": "How far is <320, 300>?", "frame_seq": 3}), 41)
    assert isinstance(request, MeasureRequest) and request.frame_seq == 41 and output is Answer
    request, _ = perception_request(SkillCall(skill="perception/pixel_to_world", arguments={"u": 1, "v": 2}), 41)
    assert isinstance(request, PixelRequest) and request.frame_seq == 41


def test_no_estop_argument_reaches_the_model() -> None:
    """planner/stop is offered as a plain halt: the model never sees (nor can pass) an e-stop release."""
    from agentvln.services.brain.dialects.base import View
    from agentvln.services.brain.dialects.tools import ToolsDialect
    from agentvln.services.planner.skills import skills as planner_skills

    stop = planner_skills["stop"]
    described = stop.describe("agentvln/robot0/skill/planner/stop")  # the planner's own, e-stop argument and all
    assert "estop" in json.dumps(described.input_schema) and "release" in described.description + json.dumps(
        described.input_schema)
    tools = openai_tools([described])
    offered = next(t for t in tools if t["function"]["name"] == "planner__stop")
    text = json.dumps(tools).lower()
    assert "estop" not in text and "e-stop" not in text and "release" not in text and "latch" not in text
    assert offered["function"]["parameters"] == {"type": "object", "properties": {}, "additionalProperties": False}
    view = View(instruction="go", rgb=None, frame_seq=0, candidates=[], history=[], remaining_steps=5)  # type: ignore[arg-type]
    plan = ToolsDialect(0).plan(SkillCall(skill="planner/stop", arguments={"estop": "release"}), view)
    assert plan.request is not None and plan.request.model_dump() == {"estop": None}
