"""The floor of the benchmark: each decision picks uniformly among the valid outputs.

Valid outputs are STOP, each candidate waypoint, and one fine-grained action (FORWARD, TURN_LEFT,
TURN_RIGHT). Seeded, so a run can be repeated exactly.
"""

from __future__ import annotations

import random

from agentvln.services.brain.backends.base import DecisionInput
from agentvln.services.brain.dialects.agentvln import actions_text, waypoint_text


class RandomPolicy:
    name = "random"
    needs_depth = False  # colour only, as a VLM is shown

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    async def decide(self, inp: DecisionInput) -> str:
        choices = ["STOP", *(waypoint_text(c.pixel) for c in inp.candidates),
                   *(actions_text([a]) for a in ("forward", "left", "right"))]
        return self.rng.choice(choices)
