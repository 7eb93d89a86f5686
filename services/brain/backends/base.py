"""What every policy backend sees at a decision, and returns: text in the dialect's grammar."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from agentvln.shared.messages import CandidateWaypoint, RGBDFrame
from agentvln.shared.skills import SkillClient


@dataclass
class DecisionInput:
    instruction: str
    prompt: str  # the dialect's prompt; <image> marks history frames then the current frame
    images: list[np.ndarray]  # RGB: history frames, then the current one
    frame: RGBDFrame  # the current observation
    candidates: list[CandidateWaypoint]
    decision: int
    client: SkillClient  # privileged backends (oracle) may ask the simulator; VLM backends never do
    body: str = "sim"
    results: list[str] = field(default_factory=list)  # what earlier calls returned, as text
    system: str | None = None  # a system message (the tools dialect has one; the official prompt none)
    tools: list[dict] | None = None  # OpenAI tools (the tools dialect)


class Policy(Protocol):
    name: str

    async def decide(self, inp: DecisionInput) -> str:
        """The raw output, exactly as a model would produce it."""
        ...
