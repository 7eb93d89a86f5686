"""Scripted outputs, for tests: each decision returns the next string; then STOP."""

from __future__ import annotations

from typing import TYPE_CHECKING

from agentvln.services.brain.backends.base import DecisionInput, PolicyReply, backends

if TYPE_CHECKING:
    from agentvln.services.brain.settings import BrainSettings
    from agentvln.shared.messages import Task


class ReplayPolicy:
    name = "replay"
    needs_depth = False  # colour only, as a VLM is shown

    def __init__(self, outputs: list[str]) -> None:
        self.outputs = list(outputs)

    async def decide(self, inp: DecisionInput) -> PolicyReply:
        return PolicyReply(self.outputs.pop(0) if self.outputs else "STOP")


@backends.register("replay")
def _replay(settings: BrainSettings, task: Task) -> ReplayPolicy:
    """The task's scripted outputs (a task with ``options.replay`` gets this backend whatever it names)."""
    return ReplayPolicy(task.options.replay or [])
