"""The `tools` dialect: the skills offered to a tool-calling VLM as function tools.

Tools are generated from the skills' own `describe` replies (name, description, input schema), so
what the model is told cannot drift from the code. Two wire forms: the OpenAI `tools` list (what
vLLM, SGLang, llama.cpp and Ollama accept) and Qwen2.5's `<tool_call>{"name": ..., "arguments":
...}</tool_call>` text. The parser reads either back into a `SkillCall`; anything else is a clear
parse failure.
"""

from __future__ import annotations

import json
import re
from typing import Any

from agentvln.shared.messages import SkillCall
from agentvln.shared.skills import SkillDescription

# The skills a navigating VLM may call, by their tool names (perception first: "perceive before act").
OFFERED = ("perception/measure", "perception/pixel_to_world", "planner/navigate", "planner/move", "planner/stop")
_TOOL_CALL = re.compile(r"<tool_call>\s*(\{.*?\})\s*</tool_call>", re.S)

SYSTEM = ("You are an autonomous navigation assistant controlling a robot with skills. Follow the user's "
          "instruction. The current image shows numbered candidate waypoints; call planner/navigate with a "
          "candidate id to move toward one, planner/navigate with a pixel to go to a visible target, "
          "planner/move for small corrections, perception/measure to ask a geometric question first when "
          "unsure, and finish by calling done when the task is complete.")

DONE_TOOL = {"type": "function", "function": {
    "name": "done", "description": "The instruction has been carried out: stop here.",
    "parameters": {"type": "object", "properties": {}}}}


def tool_name(qualified: str) -> str:
    """OpenAI tool names allow [a-zA-Z0-9_-]: 'planner/navigate' -> 'planner__navigate'."""
    return qualified.replace("/", "__")


def openai_tools(descriptions: list[SkillDescription]) -> list[dict[str, Any]]:
    """The OpenAI `tools` list for the offered skills that are live, plus `done`."""
    tools = []
    for d in descriptions:
        qualified = f"{d.service}/{d.name}"
        if qualified in OFFERED:
            tools.append({"type": "function", "function": {
                "name": tool_name(qualified), "description": d.description, "parameters": d.input_schema}})
    tools.sort(key=lambda t: OFFERED.index(t["function"]["name"].replace("__", "/")))
    return [*tools, DONE_TOOL]


def qwen_tools_block(tools: list[dict[str, Any]]) -> str:
    """Qwen2.5's tool preamble: the tools as JSON lines inside <tools></tools>."""
    lines = "\n".join(json.dumps(t, separators=(",", ":")) for t in tools)
    return ("# Tools\n\nYou may call one or more functions to assist with the user query.\n\n"
            "You are provided with function signatures within <tools></tools> XML tags:\n<tools>\n"
            f"{lines}\n</tools>\n\nFor each function call, return a json object with function name and arguments "
            "within <tool_call></tool_call> XML tags:\n<tool_call>\n{\"name\": <function-name>, \"arguments\": "
            "<args-json-object>}\n</tool_call>")


def user_text(instruction: str, candidates: list[tuple[int, float, float]], answers: list[str]) -> str:
    """The user turn: the instruction, the candidates (id and pixel), and QD-PCoT answers so far."""
    listed = ", ".join(f"{i}: ({int(u)}, {int(v)})" for i, u, v in candidates) or "none visible"
    text = f"Instruction: {instruction}\nCandidate waypoints (id: pixel): {listed}."
    for answer in answers:
        text += f"\nPerception answered: {answer}"
    return text


class ToolParseError(ValueError):
    pass


def parse_tool_call(text: str | None = None, openai_calls: list[dict[str, Any]] | None = None) -> SkillCall:
    """The first tool call, from OpenAI `tool_calls` or Qwen `<tool_call>` text."""
    if openai_calls:
        fn = openai_calls[0].get("function") or {}
        name, args = fn.get("name"), fn.get("arguments", "{}")
    else:
        m = _TOOL_CALL.search(text or "")
        if not m:
            raise ToolParseError("no <tool_call> in the output")
        try:
            body = json.loads(m.group(1))
        except json.JSONDecodeError as exc:
            raise ToolParseError(f"tool call is not JSON: {exc}") from None
        if not isinstance(body, dict):
            raise ToolParseError("tool call must be a JSON object")
        name, args = body.get("name"), body.get("arguments", {})
    if isinstance(args, str):
        try:
            args = json.loads(args or "{}")
        except json.JSONDecodeError as exc:
            raise ToolParseError(f"tool arguments are not JSON: {exc}") from None
    if not isinstance(name, str) or not isinstance(args, dict):
        raise ToolParseError("a tool call needs a string name and object arguments")
    qualified = name.replace("__", "/")
    if qualified != "done" and qualified not in OFFERED:
        raise ToolParseError(f"unknown tool {name!r}")
    return SkillCall(skill=qualified, arguments=args)
