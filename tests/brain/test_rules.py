"""The rules brain's reading of instructions (the simulator's phrasings, and others)."""

from __future__ import annotations

import pytest

from agentvln.services.brain.backends.rules import mentioned_objects
from agentvln.services.sim.episodes import generate_split


@pytest.mark.parametrize(("instruction", "expected"), [
    ("Walk past the blue sofa, turn left into the kitchen and stop at the fridge.", ["sofa", "fridge"]),
    ("Go by the coffee table and wait beside the white refrigerator.", ["coffee_table", "fridge"]),
    ("Head for the couch, then stop in front of the potted plant.", ["sofa", "plant"]),
    ("Leave the bathroom; your goal is the washing machine in the kitchen.", ["washing_machine"]),
    ("Turn around. Pass the beds on your right and stop next to the bedside table.", ["bed", "nightstand"]),
    ("Just go somewhere nice.", []),
])
def test_objects_in_the_order_they_are_named(instruction: str, expected: list[str]) -> None:
    assert mentioned_objects(instruction) == expected


def test_the_goal_of_generated_instructions_is_found() -> None:
    """On the simulator's own episodes the last object named is the goal's category."""
    episodes = [e for _, eps in generate_split("val_unseen", 6, 5) for e in eps]
    hits = sum(mentioned_objects(e.instruction.instruction_text)[-1:] == [e.info["goal_category"]] for e in episodes)
    assert hits / len(episodes) >= 0.95
