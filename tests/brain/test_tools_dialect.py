"""The tools dialect: tools from describe schemas, and tool calls parsed from both wire forms."""

from __future__ import annotations

import json

import pytest

from agentvln.services.brain.dialects.tools import (
    ToolParseError,
    openai_tools,
    parse_tool_call,
    qwen_tools_block,
    tool_name,
    user_text,
)
from agentvln.shared.skills import SkillDescription, Tau


def _described(service: str, name: str, properties: dict) -> SkillDescription:
    return SkillDescription(name=name, service=service, key=f"k/{service}/{name}", description=f"{name} it.",
                            tau=Tau.PLANNING, input_schema={"type": "object", "properties": properties},
                            output_schema={}, cancellable=True)


def test_tools_come_from_the_skills_describe_schemas() -> None:
    described = [_described("planner", "navigate", {"candidate": {"type": "integer"}}),
                 _described("perception", "measure", {"question": {"type": "string"}}),
                 _described("sim", "truth", {})]  # privileged: never offered
    tools = openai_tools(described)
    names = [t["function"]["name"] for t in tools]
    assert names == ["perception__measure", "planner__navigate", "done"]
    assert tools[1]["function"]["parameters"]["properties"]["candidate"] == {"type": "integer"}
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
