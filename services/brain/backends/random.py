"""The floor of the benchmark: each decision picks uniformly among the valid outputs.

Valid outputs are STOP, each candidate waypoint, and one fine-grained action (FORWARD, TURN_LEFT,
TURN_RIGHT). Seeded, so a run can be repeated exactly.
"""

from __future__ import annotations

import random
import zlib
from typing import TYPE_CHECKING

from agentvln.services.brain.backends.base import DecisionInput, PolicyReply, backends
from agentvln.services.brain.dialects.agentvln import actions_text, waypoint_text

if TYPE_CHECKING:
    from agentvln.services.brain.settings import BrainSettings
    from agentvln.shared.messages import Task


class RandomPolicy:
    name = "random"
    needs_depth = False  # colour only, as a VLM is shown

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    async def decide(self, inp: DecisionInput) -> PolicyReply:
        choices = ["STOP", *(waypoint_text(c.pixel) for c in inp.candidates),
                   *(actions_text([a]) for a in ("forward", "left", "right"))]
        return PolicyReply(self.rng.choice(choices))


@backends.register("random")
def _random(settings: BrainSettings, task: Task) -> RandomPolicy:
    """Seeded by the task's seed, else by its id: a run repeats exactly, and tasks differ."""
    return RandomPolicy(task.options.seed if task.options.seed is not None else zlib.crc32(task.task_id.encode()))
