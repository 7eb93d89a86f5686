"""The official prompt templates (exact strings) and the official parser."""

from __future__ import annotations

import random

import pytest

from agentvln.services.brain.dialects.agentvln import (
    CONJUNCTIONS,
    PromptBuilder,
    actions_text,
    format_coordinates,
    parse,
    sample_history,
    snap,
    target_text,
    waypoint_text,
)

INSTRUCTION = "Walk past the table and stop at the fridge"


def _first_conjunction() -> str:
    return random.Random(42).choice(CONJUNCTIONS)


def test_template_a_with_history_is_byte_exact() -> None:
    prompt = PromptBuilder().build(INSTRUCTION, [(320.0, 400.6), (101.2, 355.0)], history_frames=3)
    assert prompt == (
        "You are an autonomous navigation assistant. "
        "Your task is to Walk past the table and stop at the fridge. "
        "Where should you go next to stay on track? "
        "Select the most suitable waypoint coordinate from the following [(320, 400), (101, 355)]. "
        "If no suitable coordinate is found, output the action command. "
        "If the destination is visible, output the coordinates of the target point directly. "
        "Please output STOP when you have successfully completed the task. "
        "These are your historical observations: <image><image><image>. "
        f"{_first_conjunction()}<image>."
    )


def test_template_b_without_history_is_byte_exact() -> None:
    prompt = PromptBuilder().build(INSTRUCTION, [], history_frames=0)
    assert prompt == (
        "You are an autonomous navigation assistant. "
        "Your task is to Walk past the table and stop at the fridge. "
        "Where should you go next to stay on track? "
        "Enter the action command directly. "
        "If you can see the endpoint, enter the coordinates of the target point. "
        "Please output STOP when you have successfully completed the task. "
        f"{_first_conjunction()}<image>."
    )
    assert prompt.count("<image>") == 1


def test_template_a_without_history_drops_the_sentence() -> None:
    prompt = PromptBuilder().build("Go", [(1, 2)], history_frames=0)
    assert "historical" not in prompt and "from the following [(1, 2)]. If no suitable" in prompt


def test_conjunctions_continue_across_prompts_like_the_official_builder() -> None:
    builder, reference = PromptBuilder(), random.Random(42)
    for _ in range(10):
        expected = reference.choice(CONJUNCTIONS)
        assert builder.build("Go", [], 0).endswith(f"{expected}<image>.")


def test_history_sampling_keeps_first_and_latest() -> None:
    assert sample_history(5) == [0, 1, 2, 3, 4]
    picked = sample_history(30)
    assert len(picked) == 8 and picked[0] == 0 and picked[-1] == 29 and picked == sorted(picked)
    assert sample_history(0) == []


@pytest.mark.parametrize(("text", "kind", "pixel", "actions"), [
    ("STOP", "stop", None, ()),
    ("  stop \n", "stop", None, ()),
    ("\u23f9", "stop", None, ()),
    ("<frontiers_coord> (320, 401)", "waypoint", (320.0, 401.0), ()),
    ("<frontiers_coord>(12.5,-3)", "waypoint", (12.5, -3.0), ()),
    ("<target> (382, 410)", "target", (382.0, 410.0), ()),
    ("<action> FORWARD FORWARD", "actions", None, ("forward", "forward")),
    ("<action> TURN_LEFT, TURN_LEFT;", "actions", None, ("left", "left")),
    ("<action> STOP", "stop", None, ()),
    ("I think (200, 300) looks right", "unknown", (200.0, 300.0), ()),
    ("TURN_RIGHT please", "actions", None, ("right",)),
    ("we should STOP now", "stop", None, ()),
    ("<frontiers_coord> nowhere", "fail", None, ()),
    ("<action> forward", "fail", None, ()),  # tokens are case-sensitive
    ("", "fail", None, ()),
    ("\x00\x01 <<<<>>>> (((", "fail", None, ()),
    ("<target> (1e9999, 5)", "fail", None, ()),
])
def test_parser_follows_the_official_rules(text: str, kind: str, pixel: tuple | None, actions: tuple) -> None:
    parsed = parse(text)
    assert parsed.kind == kind and parsed.pixel == pixel and parsed.actions == actions


def test_builder_and_parser_agree() -> None:
    """What the oracle writes, the parser reads back."""
    assert parse(waypoint_text((320.7, 400.2))).pixel == (320.0, 400.0)
    assert parse(target_text((10, 20))).kind == "target"
    assert parse(actions_text(["left", "left", "left"])).actions == ("left", "left", "left")
    assert format_coordinates([(1.9, 2.1)]) == "[(1, 2)]"


def test_snap_to_a_candidate_within_10_px() -> None:
    candidates = [(100.0, 100.0), (300.0, 400.0)]
    assert snap((305, 405), candidates) == 1
    assert snap((311, 400), candidates) is None
    assert snap((100, 100), []) is None
