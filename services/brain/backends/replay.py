"""Scripted outputs, for tests: each decision returns the next string; then STOP."""

from __future__ import annotations

from agentvln.services.brain.backends.base import DecisionInput


class ReplayPolicy:
    name = "replay"
    needs_depth = False  # colour only, as a VLM is shown

    def __init__(self, outputs: list[str]) -> None:
        self.outputs = list(outputs)

    async def decide(self, inp: DecisionInput) -> str:
        return self.outputs.pop(0) if self.outputs else "STOP"
