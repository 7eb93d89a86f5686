"""What every policy backend sees at a decision, and returns: text in the dialect's grammar."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from agentvln.shared.messages import DEFAULT_GEOMETRY, BodyGeometry, CameraView, CandidateWaypoint, RGBDFrame
from agentvln.shared.skills import SkillClient


@dataclass(frozen=True)
class Outcome:
    """What one motion skill call came to, as later decisions see it (the rules backend reads it)."""

    skill: str
    reason: str | None = None  # the termination condition that fired (navigate: reached, blocked, ...)
    error: str | None = None  # the refusal's code, when the skill said no
    steps: int = 0

    @property
    def failed(self) -> bool:
        return self.error is not None

    def text(self) -> str:
        return f"{self.skill} failed: {self.error}" if self.error else f"{self.skill}: {self.reason}"


@dataclass
class DecisionInput:
    instruction: str
    prompt: str  # the dialect's prompt; <image> marks history frames then the current frame
    images: list[np.ndarray]  # RGB: history frames, then the current one
    frame: CameraView  # the current observation: an RGBDFrame for a policy that needs_depth
    candidates: list[CandidateWaypoint]
    decision: int
    client: SkillClient  # privileged backends (oracle) may ask the simulator; VLM backends never do
    body: str = "sim"
    results: list[Outcome] = field(default_factory=list)  # what earlier motion calls came to, oldest first
    system: str | None = None  # a system message (the tools dialect has one; the official prompt none)
    tools: list[dict] | None = None  # OpenAI tools (the tools dialect)
    geometry: BodyGeometry = DEFAULT_GEOMETRY  # the body's camera height, radius and steps (its state says)


def depth_of(frame: CameraView) -> np.ndarray:
    """The frame's depth, for a policy that declared ``needs_depth`` (the brain observed colour only otherwise)."""
    if not isinstance(frame, RGBDFrame):
        raise TypeError("this policy reads depth but does not declare needs_depth = True")
    return frame.depth


class Policy(Protocol):
    name: str
    needs_depth: bool  # the brain observes depth only for a policy that reads it (VLMs are shown colour)

    async def decide(self, inp: DecisionInput) -> str:
        """The raw output, exactly as a model would produce it."""
        ...
