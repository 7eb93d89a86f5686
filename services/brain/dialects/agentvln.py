"""The official AgentVLN prompt and output grammar (services/brain/README.md).

Byte-exact templates A (candidates visible) and B (none), the same conjunction draw
(``random.Random(42)`` per builder, continuing across episodes), history as ``<image>``
placeholders, and the official parser with its fallbacks. The prompt's text is what training
saw; the images, their pixel budgets and the truncation are ``shared/model_input.py``'s, which the
dataset export, ``agentvln train`` and the transformers backend share (the parity test checks
the token ids and pixel values of replayed training episodes are the export's).
"""

from __future__ import annotations

import math
import random
import re
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel

from agentvln.services.brain.dialects.base import Plan, Question, View
from agentvln.shared.contracts.brain import OfficialOutput
from agentvln.shared.contracts.planner import MoveRequest, NavigateRequest
from agentvln.shared.skills import SkillDescription

IMAGE = "<image>"
CONJUNCTIONS = ("Now observe: ", "Current view: ", "Looking ahead: ", "What you see now: ", "Your current observation: ")

TEMPLATE_A = " ".join([
    "You are an autonomous navigation assistant.",
    "Your task is to <instruction>.",
    "Where should you go next to stay on track?",
    "Select the most suitable waypoint coordinate from the following <frontiers_coord>.",
    "If no suitable coordinate is found, output the action command.",
    "If the destination is visible, output the coordinates of the target point directly.",
    "Please output STOP when you have successfully completed the task.",
    "These are your historical observations: <history>.",
    "<conjunction><image>.",
])
TEMPLATE_B = " ".join([
    "You are an autonomous navigation assistant.",
    "Your task is to <instruction>.",
    "Where should you go next to stay on track?",
    "Enter the action command directly.",
    "If you can see the endpoint, enter the coordinates of the target point.",
    "Please output STOP when you have successfully completed the task.",
    "These are your historical observations: <history>.",
    "<conjunction><image>.",
])
_HISTORY_SENTENCE = "These are your historical observations: <history>. "
_COORD = re.compile(r"\(\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*\)")
ACTION_TOKENS = {"FORWARD": "forward", "TURN_LEFT": "left", "TURN_RIGHT": "right", "STOP": "stop"}
SNAP_PX = 10.0


def format_coordinates(pixels: list[tuple[float, float]]) -> str:
    """``[(u1, v1), (u2, v2)]`` with integer pixels, as the official prompt writes them."""
    return "[" + ", ".join(f"({int(u)}, {int(v)})" for u, v in pixels) + "]"


@dataclass
class PromptBuilder:
    """One per evaluation run, like the official one: its conjunction sequence continues across episodes."""

    seed: int = 42
    rng: random.Random = field(init=False)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def draw(self) -> str:
        """The next conjunction of this builder's sequence."""
        return self.rng.choice(CONJUNCTIONS)

    def build(self, instruction: str, candidates: list[tuple[float, float]], history_frames: int,
              conjunction: str | None = None) -> str:
        """The user prompt; ``<image>`` marks where each history frame and then the current frame go.

        ``instruction`` goes in verbatim (the official code neither strips nor lower-cases it);
        ``conjunction`` a drawn one (default: the next draw).
        """
        template = TEMPLATE_A if candidates else TEMPLATE_B
        text = template.replace("<instruction>", instruction)
        if candidates:
            text = text.replace("<frontiers_coord>", format_coordinates(candidates), 1)
        if history_frames > 0:
            text = text.replace("<history>", IMAGE * history_frames)
        else:
            text = text.replace(_HISTORY_SENTENCE, "")
        return text.replace("<conjunction>", conjunction if conjunction is not None else self.draw())


def sample_history(n: int, keep: int = 8) -> list[int]:
    """Indices of the past frames shown: all of them, or ``keep`` spread with first and latest kept."""
    if n <= keep:
        return list(range(n))
    return [int(i) for i in np.linspace(0, n - 1, keep, dtype=int)]


Kind = Literal["stop", "waypoint", "target", "actions", "unknown", "fail"]


@dataclass(frozen=True)
class Parsed:
    """One parsed model output. ``unknown`` is a bare coordinate (executed like a waypoint); ``fail``
    is unparseable (the official fallback: one FORWARD)."""

    kind: Kind
    pixel: tuple[float, float] | None = None
    actions: tuple[str, ...] = ()
    raw: str = ""


def parse(text: str) -> Parsed:
    """The official parser (section 3.5), step for step."""
    raw = text
    text = text.strip()
    if text.upper() == "STOP" or text == "\u23f9":
        return Parsed("stop", raw=raw)
    for prefix, kind in (("<frontiers_coord>", "waypoint"), ("<target>", "target")):
        if text.startswith(prefix):
            m = _COORD.search(text[len(prefix):])
            if m:
                return Parsed(kind, pixel=(float(m.group(1)), float(m.group(2))), raw=raw)  # type: ignore[arg-type]
            return Parsed("fail", raw=raw)
    if text.startswith("<action>"):
        return _from_actions(_actions(text[len("<action>"):]), raw)
    m = _COORD.search(text)
    if m:
        return Parsed("unknown", pixel=(float(m.group(1)), float(m.group(2))), raw=raw)
    actions = _actions(text)
    if actions:
        return _from_actions(actions, raw)
    if "STOP" in text:
        return Parsed("stop", raw=raw)
    return Parsed("fail", raw=raw)


def _from_actions(actions: tuple[str, ...], raw: str) -> Parsed:
    """STOPs are dropped from an action sequence; a sequence of nothing but STOP stops."""
    if not actions:
        return Parsed("fail", raw=raw)
    if all(a == "stop" for a in actions):
        return Parsed("stop", raw=raw)
    return Parsed("actions", actions=actions, raw=raw)


def _actions(text: str) -> tuple[str, ...]:
    tokens = [t.rstrip(",;") for t in text.split()]
    mapped = tuple(ACTION_TOKENS[t] for t in tokens if t in ACTION_TOKENS)
    moving = tuple(a for a in mapped if a != "stop")
    return moving or mapped


def snap(pixel: tuple[float, float], candidates: list[tuple[float, float]], radius: float = SNAP_PX) -> int | None:
    """The index of the nearest candidate nearer than ``radius`` px (the official 10 px snap, strict), or None."""
    best, best_d = None, math.inf
    for i, (u, v) in enumerate(candidates):
        d = ((u - pixel[0]) ** 2 + (v - pixel[1]) ** 2) ** 0.5
        if d < best_d:
            best, best_d = i, d
    return best if best_d < radius else None


def waypoint_text(pixel: tuple[float, float]) -> str:
    return f"<frontiers_coord> ({int(pixel[0])}, {int(pixel[1])})"


def target_text(pixel: tuple[float, float]) -> str:
    return f"<target> ({int(pixel[0])}, {int(pixel[1])})"


def actions_text(actions: list[str]) -> str:
    names = {"forward": "FORWARD", "left": "TURN_LEFT", "right": "TURN_RIGHT"}
    return "<action> " + " ".join(names[a] for a in actions)


STAGES = {"waypoint": "global", "unknown": "global", "target": "local", "actions": "correction",
          "fail": "correction", "stop": "stop"}
"""The paper's stage of each parsed kind (an unparseable output's FORWARD is a correction)."""


class AgentVLNDialect:
    """The official grammar as a ``Dialect``: one prompt, one answer, no tools and no questions."""

    rounds = 0
    offered: tuple[str, ...] = ()
    asks_questions = False
    system = None

    def __init__(self, builder: PromptBuilder) -> None:
        self.builder = builder  # the service's: its conjunction draws continue across tasks

    def tools(self, described: list[SkillDescription]) -> list[dict[str, Any]] | None:
        return None

    def images(self, view: View) -> list[np.ndarray]:
        return [*view.history, view.rgb]

    def prompt(self, view: View, answers: list[str]) -> str:
        return self.builder.build(view.instruction, [c.pixel for c in view.candidates], len(view.history))

    def parse(self, raw: str) -> Parsed:
        return parse(raw)

    def question(self, parsed: Parsed, frame_seq: int) -> Question | None:
        return None

    def answer(self, result: BaseModel) -> str:
        raise NotImplementedError("the official grammar asks no questions")

    def plan(self, parsed: Parsed, view: View) -> Plan:
        """The output's first planner request: a waypoint snapped to its candidate, a target pixel in its frame,
        the actions' first run, or STOP. The loop executes the whole output with ``execution.Executor``
        (both execution modes, their fallbacks and the stop rule); this is the protocol's one-call view."""
        stage = STAGES[parsed.kind]
        if parsed.kind == "stop":
            return Plan(stage, None)
        if parsed.kind in ("waypoint", "unknown", "target"):
            assert parsed.pixel is not None
            index = snap(parsed.pixel, [c.pixel for c in view.candidates]) if parsed.kind != "target" else None
            if index is not None:  # the waypoint as perceive offered it: the planner needs no copy of that reply
                return Plan(stage, NavigateRequest(waypoint=view.candidates[index], max_steps=view.remaining_steps))
            # a target pixel, resolved in the frame it was picked in
            return Plan(stage, NavigateRequest(pixel=parsed.pixel, frame_seq=view.frame_seq,
                                               max_steps=view.remaining_steps))
        actions = list(parsed.actions) if parsed.kind == "actions" else ["forward"]  # the official fallback
        return Plan(stage, MoveRequest(action=actions[0], count=run_length(actions)))

    def described(self, parsed: Parsed) -> OfficialOutput:
        return OfficialOutput(kind=parsed.kind, pixel=parsed.pixel, actions=list(parsed.actions))  # type: ignore[arg-type]


def run_length(actions: list[str]) -> int:
    """Consecutive identical primitives from the start (the official chunks are 1-4 of one action)."""
    n = 1
    while n < len(actions) and actions[n] == actions[0]:
        n += 1
    return min(n, 20)
