"""The official AgentVLN prompt and output grammar (services/brain/README.md).

Byte-exact templates A (candidates visible) and B (none), the same conjunction draw
(``random.Random(42)`` per builder, continuing across episodes), history as ``<image>``
placeholders, and the official parser with its fallbacks - so a checkpoint trained on
AgentVLN-Instruct reads and writes exactly what it was trained on.
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass, field
from typing import Literal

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

    def build(self, instruction: str, candidates: list[tuple[float, float]], history_frames: int) -> str:
        """The user prompt; ``<image>`` marks where each history frame and then the current frame go."""
        template = TEMPLATE_A if candidates else TEMPLATE_B
        text = template.replace("<instruction>", instruction)
        if candidates:
            text = text.replace("<frontiers_coord>", format_coordinates(candidates), 1)
        if history_frames > 0:
            text = text.replace("<history>", IMAGE * history_frames)
        else:
            text = text.replace(_HISTORY_SENTENCE, "")
        return text.replace("<conjunction>", self.rng.choice(CONJUNCTIONS))


def sample_history(n: int, keep: int = 8) -> list[int]:
    """Indices of the past frames shown: all of them, or ``keep`` spread with first and latest kept."""
    if n <= keep:
        return list(range(n))
    import numpy as np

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
    """The index of the nearest candidate within ``radius`` px (the official 10 px snap), or None."""
    best, best_d = None, radius
    for i, (u, v) in enumerate(candidates):
        d = ((u - pixel[0]) ** 2 + (v - pixel[1]) ** 2) ** 0.5
        if d <= best_d:
            best, best_d = i, d
    return best


def waypoint_text(pixel: tuple[float, float]) -> str:
    return f"<frontiers_coord> ({int(pixel[0])}, {int(pixel[1])})"


def target_text(pixel: tuple[float, float]) -> str:
    return f"<target> ({int(pixel[0])}, {int(pixel[1])})"


def actions_text(actions: list[str]) -> str:
    names = {"forward": "FORWARD", "left": "TURN_LEFT", "right": "TURN_RIGHT"}
    return "<action> " + " ".join(names[a] for a in actions)
