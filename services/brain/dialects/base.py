"""What a dialect is to the decision loop: what to ask the model, how to read its answer, what follows.

The loop (``loop.Runner``) makes the skill calls, keeps the time and the budgets and publishes the
events; a dialect only builds the model input, parses the raw output and turns the parsed output
into a perception question (QD-PCoT) or the planner request of the decision. Two implement it:
``agentvln`` (the official prompt and grammar) and ``tools`` (skills as function tools).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import numpy as np
from pydantic import BaseModel

from agentvln.services.brain.backends.base import Outcome
from agentvln.shared.contracts.planner import MoveRequest, NavigateRequest, StopRequest
from agentvln.shared.contracts.brain import OfficialOutput
from agentvln.shared.messages import CandidateWaypoint, SkillCall
from agentvln.shared.skills import SkillDescription

ParsedT = TypeVar("ParsedT")


def in_image(pixel: tuple[float, float], width: int, height: int) -> bool:
    """Whether perception can resolve the pixel (its own bounds: pixel centres -0.5 .. size - 0.5)."""
    u, v = pixel
    return math.isfinite(u) and math.isfinite(v) and -0.5 <= u < width - 0.5 and -0.5 <= v < height - 0.5


@dataclass(frozen=True)
class View:
    """One decision as a dialect sees it: no frame object, only what goes into the prompt and requests."""

    instruction: str
    rgb: np.ndarray  # the current frame's colour
    frame_seq: int  # the frame a pixel the model picks belongs to
    candidates: list[CandidateWaypoint]
    history: list[np.ndarray]  # earlier frames shown, oldest first
    remaining_steps: int  # the task's primitive steps left (a navigate's default max_steps)


@dataclass(frozen=True)
class Question:
    """A perception question the model asked before moving: the call to make, or why none can be made."""

    skill: str
    asked: SkillCall  # the model's call, as the decision event's ``queries`` record it
    request: BaseModel | None = None
    output: type[BaseModel] | None = None
    error: str | None = None  # arguments the skill cannot take: this is the answer, no call is made


@dataclass(frozen=True)
class Plan:
    """The planner request a parsed output stands for (None: STOP, the task ends) and its stage."""

    stage: str  # global, local, correction, stop (services/brain/README.md)
    request: NavigateRequest | MoveRequest | StopRequest | None
    refused: Outcome | None = None  # a call whose arguments the planner could not take, recorded before the fallback
    note: str = ""  # why it was refused, for the log


class Dialect(Protocol[ParsedT]):
    rounds: int  # perception questions answered per decision before the motion (QD-PCoT; 0: none)
    offered: tuple[str, ...]  # skills described to the model as tools (none: the official grammar)
    asks_questions: bool  # its decision events carry ``queries`` (even an empty list)
    system: str | None  # the system message (the official prompt has none)

    def tools(self, described: list[SkillDescription]) -> list[dict[str, Any]] | None:
        """The tools the model is offered, from the live skills' descriptions (None: no tools)."""
        ...

    def images(self, view: View) -> list[np.ndarray]:
        """The images of the decision, history then current, in the prompt's ``<image>`` order."""
        ...

    def prompt(self, view: View, answers: list[str]) -> str:
        """The user prompt (``<image>`` where each image goes), given the answers to earlier questions."""
        ...

    def parse(self, raw: str) -> ParsedT:
        """The raw model output read in this dialect's grammar (an unparseable output included)."""
        ...

    def question(self, parsed: ParsedT, frame_seq: int) -> Question | None:
        """The perception question the output asks (None: it is the decision)."""
        ...

    def answer(self, result: BaseModel) -> str:
        """A perception result in the words the next prompt quotes."""
        ...

    def plan(self, parsed: ParsedT, view: View) -> Plan:
        """The planner request that follows the output, with the official fallbacks."""
        ...

    def described(self, parsed: ParsedT) -> OfficialOutput | SkillCall | None:
        """The parsed output as the decision event's ``parsed`` records it."""
        ...
