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

import numpy as np
from pydantic import BaseModel, Field, ValidationError, model_validator

from agentvln.services.brain.backends.base import Outcome
from agentvln.services.brain.dialects.base import Plan, Question, View, in_image
from agentvln.shared.contracts.perception import Answer, MeasureRequest, PixelRequest, PixelResult
from agentvln.shared.contracts.planner import MoveRequest, NavigateRequest, StopRequest
from agentvln.shared.messages import CandidateWaypoint, SkillCall
from agentvln.shared.skills import SkillDescription
from agentvln.shared.visual_prompt import MarkerStyle, draw_candidates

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


class NavigateArguments(BaseModel):
    """What the model gives `planner/navigate`: a candidate id of this decision, or a pixel of its image.

    The brain turns it into the skill's request (the candidate's waypoint, the pixel with this
    decision's frame number): the model never sees frame numbers or world coordinates.
    """

    candidate: int | None = Field(default=None, ge=0, description="a numbered candidate waypoint in the current image")
    pixel: tuple[float, float] | None = Field(default=None, description="(u, v) of a visible target in the current image")
    max_steps: int | None = Field(default=None, ge=1, le=10_000)
    goal_radius: float | None = Field(default=None, gt=0.05, le=3.0)

    @model_validator(mode="after")
    def _one_goal(self) -> NavigateArguments:
        if (self.candidate is None) == (self.pixel is None):
            raise ValueError("give exactly one of candidate, pixel")
        return self


_DECISION_FIELDS = frozenset({"frame", "frame_seq"})
"""Request fields the brain fills from the decision itself, hidden from the model's tool schemas."""


STOP_TOOL_DESCRIPTION = "Halt now: the running motion ends at its next step."
"""What the model is told of planner/stop: the skill's own description and its e-stop argument are not
the model's (it neither latches nor releases the e-stop; only a person, through the gateway, releases it)."""


def _parameters(qualified: str, schema: dict[str, Any]) -> dict[str, Any]:
    if qualified == "planner/navigate":
        return NavigateArguments.model_json_schema()
    if qualified == "planner/stop":
        return {"type": "object", "properties": {}, "additionalProperties": False}
    properties = {k: v for k, v in (schema.get("properties") or {}).items() if k not in _DECISION_FIELDS}
    return {**schema, "properties": properties}


def openai_tools(descriptions: list[SkillDescription]) -> list[dict[str, Any]]:
    """The OpenAI `tools` list for the offered skills that are live, plus `done`."""
    tools = []
    for d in descriptions:
        qualified = f"{d.service}/{d.name}"
        if qualified in OFFERED:
            tools.append({"type": "function", "function": {
                "name": tool_name(qualified),
                "description": STOP_TOOL_DESCRIPTION if qualified == "planner/stop" else d.description,
                "parameters": _parameters(qualified, d.input_schema)}})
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


class ToolArgumentError(ValueError):
    """A parsed tool call whose arguments the skill cannot take (an unknown candidate, a missing field)."""


def _validated(model: type[BaseModel], arguments: dict[str, Any]) -> Any:
    try:
        return model.model_validate(arguments)
    except ValidationError as exc:
        raise ToolArgumentError("; ".join(e["msg"] for e in exc.errors())) from None


def motion_request(call: SkillCall, candidates: list[CandidateWaypoint], frame_seq: int,
                   remaining_steps: int, image_size: tuple[int, int] | None = None) -> NavigateRequest | MoveRequest:
    """The planner request a motion tool call stands for, in this decision's terms.

    A pixel outside the ``image_size`` (width, height) image is refused here, as any unusable argument (the
    decision falls back to one FORWARD, the refusal logged and kept in the task's results), rather than sent to
    the planner, whose perception would fail on it and leave the robot standing."""
    if call.skill == "planner/move":
        return _validated(MoveRequest, call.arguments)
    if call.skill != "planner/navigate":
        raise ToolArgumentError(f"{call.skill} is not a motion skill")
    args: NavigateArguments = _validated(NavigateArguments, call.arguments)
    budget = {"max_steps": args.max_steps or remaining_steps, "goal_radius": args.goal_radius}
    if args.pixel is not None:
        if image_size is not None and not in_image(args.pixel, *image_size):
            raise ToolArgumentError(f"pixel ({args.pixel[0]:g}, {args.pixel[1]:g}) is outside the "
                                    f"{image_size[0]}x{image_size[1]} image")
        return NavigateRequest(pixel=args.pixel, frame_seq=frame_seq, **budget)
    chosen = next((c for c in candidates if c.id == args.candidate), None)
    if chosen is None:
        raise ToolArgumentError(f"candidate {args.candidate} is not among this decision's {len(candidates)}")
    return NavigateRequest(waypoint=chosen, **budget)


def perception_request(call: SkillCall, frame_seq: int) -> tuple[BaseModel, type[BaseModel]]:
    """A QD-PCoT question's request (pixels in it refer to this decision's frame) and its result model."""
    arguments = {**{k: v for k, v in call.arguments.items() if k not in _DECISION_FIELDS}, "frame_seq": frame_seq}
    if call.skill == "perception/measure":
        return _validated(MeasureRequest, arguments), Answer
    if call.skill == "perception/pixel_to_world":
        return _validated(PixelRequest, arguments), PixelResult
    raise ToolArgumentError(f"{call.skill} is not a question this dialect asks")


def answer_text(result: BaseModel) -> str:
    """A perception result as the next prompt quotes it."""
    if isinstance(result, Answer):
        return result.answer
    if isinstance(result, PixelResult):
        return (f"that pixel is at world ({result.world[0]:.2f}, {result.world[1]:.2f}), {result.distance:.2f} m "
                f"away, bearing {result.bearing:.2f} rad")
    return result.model_dump_json()[:400]


class ToolsDialect:
    """Skills as function tools, with up to ``rounds`` perception questions answered before the motion (QD-PCoT)."""

    offered = OFFERED
    asks_questions = True
    system = SYSTEM

    def __init__(self, rounds: int) -> None:
        self.rounds = rounds

    def tools(self, described: list[SkillDescription]) -> list[dict[str, Any]] | None:
        return openai_tools(described)

    def images(self, view: View) -> list[np.ndarray]:
        """History as it was seen; the current frame with its candidates drawn and numbered."""
        return [*view.history, draw_candidates(view.rgb, view.candidates, MarkerStyle())]

    def prompt(self, view: View, answers: list[str]) -> str:
        head = f"These are your historical observations: {'<image>' * len(view.history)}. " if view.history else ""
        text = user_text(view.instruction, [(c.id, *c.pixel) for c in view.candidates], answers)
        return f"{head}Current view: <image>.\n{text}"

    def parse(self, raw: str) -> SkillCall | None:
        """The tool call, or None for an output that is not one (it falls back to one FORWARD)."""
        try:
            return parse_tool_call(raw)
        except ToolParseError:
            return None

    def question(self, parsed: SkillCall | None, frame_seq: int) -> Question | None:
        if parsed is None or not parsed.skill.startswith("perception/"):
            return None
        try:
            request, output = perception_request(parsed, frame_seq)
        except ToolArgumentError as exc:
            return Question(parsed.skill, parsed, error=str(exc))
        return Question(parsed.skill, parsed, request, output)

    def answer(self, result: BaseModel) -> str:
        return answer_text(result)

    def plan(self, parsed: SkillCall | None, view: View) -> Plan:
        """``done`` stops; planner/stop halts (the e-stop is not the model's to latch); a motion call becomes
        its request; anything else (unparseable, unusable, still asking after the last round) one FORWARD."""
        if parsed is not None and parsed.skill == "done":
            return Plan("stop", None)
        if parsed is not None and parsed.skill == "planner/stop":
            return Plan("correction", StopRequest())
        forward = MoveRequest(action="forward", count=1)
        if parsed is None or parsed.skill.startswith("perception/"):
            return Plan("correction", forward)
        try:
            size = (int(view.rgb.shape[1]), int(view.rgb.shape[0])) if view.rgb is not None else None
            request = motion_request(parsed, view.candidates, view.frame_seq, view.remaining_steps, size)
        except ToolArgumentError as exc:
            return Plan("correction", forward, refused=Outcome(skill=parsed.skill, error="bad_arguments"),
                        note=f"{parsed.skill} {parsed.arguments}: {exc}")
        if isinstance(request, MoveRequest):
            return Plan("correction", request)
        return Plan("global" if request.waypoint else "local", request)

    def described(self, parsed: SkillCall | None) -> SkillCall | None:
        return parsed
