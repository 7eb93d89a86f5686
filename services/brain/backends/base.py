"""What every policy backend sees at a decision, and returns: text in the dialect's grammar.

Backends register themselves in ``backends`` where they are defined (``@backends.register("name")``
on a factory), so a new backend is one new file in this folder; an installed package adds one with
an entry point of the ``agentvln.backends`` group, a setting with ``module:Name``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from agentvln.shared.contracts.brain import PolicyCallInfo
from agentvln.shared.messages import DEFAULT_GEOMETRY, BodyGeometry, CameraView, CandidateWaypoint, RGBDFrame, Task
from agentvln.shared.registry import Registry
from agentvln.shared.skills import SkillClient

if TYPE_CHECKING:
    from agentvln.services.brain.settings import BrainSettings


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


@dataclass(frozen=True)
class PolicyReply:
    """One decision's answer: the raw output, exactly as a model would produce it, and what producing it
    took (a VLM's images encoded, cache hits, phase times), which the decision event carries as ``policy_call``."""

    text: str
    call_info: PolicyCallInfo | None = None


def depth_of(frame: CameraView) -> np.ndarray:
    """The frame's depth, for a policy that declared ``needs_depth`` (the brain observed colour only otherwise)."""
    if not isinstance(frame, RGBDFrame):
        raise TypeError("this policy reads depth but does not declare needs_depth = True")
    return frame.depth


class Policy(Protocol):
    name: str
    needs_depth: bool  # the brain observes depth only for a policy that reads it (VLMs are shown colour)

    async def decide(self, inp: DecisionInput) -> PolicyReply:
        """The raw output for this decision, and what producing it took."""
        ...


TaskFactory = Callable[["BrainSettings", Task], Policy]
"""A policy for one task, from the brain's settings and the task (its options: seed, ablations, ...)."""
ModelLoader = Callable[["BrainSettings"], Policy]
"""A policy loaded once per service and kept for every task (a model's weights); it runs on a worker thread."""


@dataclass(frozen=True)
class Backend:
    """How the brain gets a backend's policy: built for each task, or loaded once (exactly one of the two)."""

    build: TaskFactory | None = None
    load: ModelLoader | None = None

    def __post_init__(self) -> None:
        if (self.build is None) == (self.load is None):
            raise ValueError("a backend has exactly one of build (per task) and load (once per service)")


def _backend(obj: Any) -> Backend:
    """A registered ``Backend`` as it is; a bare callable is a per-task factory."""
    if isinstance(obj, Backend):
        return obj
    if callable(obj):
        return Backend(build=obj)
    raise TypeError("is not a brain backend (a Backend, or a factory (settings, task) -> Policy)")


backends: Registry[Backend] = Registry("backend", _backend, group="agentvln.backends",
                                       package="agentvln.services.brain.backends")
"""Every policy backend by name: the modules of this folder register theirs when a name is first looked up."""
