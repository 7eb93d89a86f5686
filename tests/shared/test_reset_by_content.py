"""``sim/reset`` by content: the episode itself, validated and size-bounded by the contract."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from agentvln.shared.contracts.episode import Episode, InstructionText
from agentvln.shared.contracts.sim import EPISODE_MAX_BYTES, ResetRequest

RECORD = {"episode_id": 7, "scene_id": "apt1-000003", "start_position": [1.0, 0.0, -2.0],
          "start_rotation": [0.0, 0.0, 0.0, 1.0], "goals": [{"position": [3.0, 0.0, -4.0]}],
          "instruction": {"instruction_text": "walk to the sofa"}}


def test_an_episode_by_content_round_trips_and_keeps_its_extra_fields() -> None:
    request = ResetRequest.model_validate({"episode": {**RECORD, "rxr_language": "en"}})
    again = ResetRequest.model_validate_json(request.model_dump_json())
    assert again.episode is not None and again.episode.goal == pytest.approx((3.0, 4.0))
    assert again.episode.model_dump()["rxr_language"] == "en"


@pytest.mark.parametrize("bad", [
    {"episode": {**RECORD, "goals": []}},  # validated as an episode
    {"episode": RECORD, "episodes_file": "x.json.gz"},  # no path with it
    {"episode": RECORD, "scene_id": "apt1-000003"},
    {"episode": RECORD, "episode_id": 8},  # an id that is not the episode's
    {"episode": {**RECORD, "instruction": {"instruction_text": "x" * EPISODE_MAX_BYTES}}},  # too large
])
def test_a_bad_or_oversized_episode_is_refused(bad: dict) -> None:
    with pytest.raises(ValidationError):
        ResetRequest.model_validate(bad)


def test_the_bound_is_on_the_whole_record_extra_fields_included() -> None:
    big = Episode.model_validate({**RECORD, "blob": "y" * EPISODE_MAX_BYTES})
    with pytest.raises(ValidationError, match="limit"):
        ResetRequest(episode=big)
    assert ResetRequest(episode=Episode.model_validate(RECORD), episode_id="7").episode is not None
    assert InstructionText(instruction_text="a").instruction_tokens == []
