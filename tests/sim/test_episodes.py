"""Episodes: the R2R-CE file format, deterministic generation, and instructions that tell the truth."""

from __future__ import annotations

import gzip
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from agentvln.services.sim.episodes import (
    Episode,
    from_habitat,
    generate_split,
    habitat_rotation_to_yaw,
    load_episodes,
    save_episodes,
    scene_for,
    to_habitat,
    yaw_to_habitat_rotation,
)
from agentvln.services.sim.instructions import LANDMARK_REACH, footprint_distance, goal_phrase
from agentvln.services.sim.navigation import NavGrid


@pytest.fixture(scope="module")
def generated() -> list[tuple[object, list[Episode]]]:
    return list(generate_split("val_unseen", 4, 6))


def test_habitat_conversion_round_trips() -> None:
    assert to_habitat(1.0, 2.0, 0.0) == [1.0, 0.0, -2.0]
    assert from_habitat(to_habitat(1.5, -2.5, 0.3)) == (1.5, -2.5, 0.3)
    for yaw in np.linspace(-3.1, 3.1, 13):
        assert habitat_rotation_to_yaw(yaw_to_habitat_rotation(float(yaw))) == pytest.approx(yaw, abs=1e-9)
    # Habitat's identity rotation faces -z, which is our +y
    assert habitat_rotation_to_yaw([0.0, 0.0, 0.0, 1.0]) == pytest.approx(math.pi / 2)


def test_episodes_have_the_r2r_ce_fields(generated, tmp_path: Path) -> None:
    episodes = [e for _, eps in generated for e in eps]
    assert len(episodes) >= 20
    path = tmp_path / "val_unseen.json.gz"
    save_episodes(path, episodes)
    raw = json.loads(gzip.decompress(path.read_bytes()))
    first = raw["episodes"][0]
    for key in ("episode_id", "scene_id", "start_position", "start_rotation", "goals", "reference_path",
                "info", "instruction"):
        assert key in first
    assert first["goals"][0]["radius"] == 3.0 and "geodesic_distance" in first["info"]
    assert first["instruction"]["instruction_text"]
    assert [e.model_dump() for e in load_episodes(path)] == [e.model_dump() for e in episodes]
    assert len({e.episode_id for e in episodes}) == len(episodes)


def test_same_seed_same_episodes() -> None:
    a = [e.model_dump() for _, eps in generate_split("val_seen", 2, 3) for e in eps]
    b = [e.model_dump() for _, eps in generate_split("val_seen", 2, 3) for e in eps]
    c = [e.model_dump() for _, eps in generate_split("train", 2, 3) for e in eps]
    assert a == b and a != c


def test_splits_use_the_right_scenes() -> None:
    train = {s.scene_id for s, _ in generate_split("train", 3, 1)}
    seen = {s.scene_id for s, _ in generate_split("val_seen", 3, 1)}
    unseen = {s.scene_id for s, _ in generate_split("val_unseen", 3, 1)}
    assert train == seen and not train & unseen


def test_geodesic_and_reference_path_agree(generated) -> None:
    for scene, episodes in generated:
        grid = NavGrid(scene)
        for e in episodes:
            x, y, _ = e.start
            geodesic = grid.geodesic((x, y), e.goal)
            assert geodesic == pytest.approx(e.info["geodesic_distance"], abs=1e-3)
            assert geodesic >= math.dist((x, y), e.goal) - 1e-6
            ref = e.reference
            assert ref[0] == pytest.approx((x, y), abs=1e-3) and ref[-1] == pytest.approx(e.goal, abs=1e-3)
            assert all(math.dist(a, b) <= 2.0 + 1e-3 for a, b in zip(ref, ref[1:], strict=False))
            assert 4.0 <= e.info["geodesic_distance"] <= 20.0


def test_every_landmark_named_is_beside_the_path(generated) -> None:
    for scene, episodes in generated:
        for e in episodes:
            ref = np.array(e.reference)
            dense = np.concatenate([np.linspace(a, b, 40) for a, b in zip(ref, ref[1:], strict=False)])
            text = e.instruction.instruction_text.lower()
            for mark in e.info["landmarks"]:
                obj = scene.object(mark["instance"])
                assert footprint_distance(obj, dense).min() <= LANDMARK_REACH + 1e-6, (e.episode_id, mark)
                assert obj.colour in text
            goal = scene.object(e.info["goal_instance"])
            phrase = goal_phrase(scene, goal)
            assert phrase is not None and phrase in text
            assert footprint_distance(goal, np.array([e.goal])).min() <= 0.6 + 1e-6


def test_goal_phrases_are_unambiguous(generated) -> None:
    for scene, _ in generated:
        for obj in scene.furniture:
            phrase = goal_phrase(scene, obj)
            if phrase is None:
                continue
            matching = [o for o in scene.furniture if goal_phrase(scene, o) == phrase]
            assert matching == [obj], phrase


def test_instructions_are_varied(generated) -> None:
    texts = [e.instruction.instruction_text for _, eps in generated for e in eps]
    openings = {" ".join(t.split()[:2]) for t in texts}
    assert len(set(texts)) == len(texts) and len(openings) >= 6


def test_scene_is_regenerated_from_the_episode(generated) -> None:
    scene, episodes = generated[0]
    assert scene_for(episodes[0]).model_dump_json() == scene.model_dump_json()
    odd = episodes[0].model_copy(update={"scene_id": f"data/scenes/{scene.scene_id}.glb"})
    assert odd.scene_key == scene.scene_id


@pytest.mark.parametrize(("content", "message"), [
    (b"{", "not (gzipped) JSON"),
    (b"\x1f\x8b\x08garbage", "not valid gzip"),
    (b'{"nope": []}', "malformed at episodes"),
    (b'{"episodes": [{"episode_id": 1}]}', "malformed at episodes.0"),
    (b'{"episodes": [{"episode_id": 1, "scene_id": "s", "start_position": [0, 0], "start_rotation": [0,0,0,1],'
     b' "goals": [{"position": [0,0,0]}], "instruction": {"instruction_text": "go"}}]}', "start_position"),
])
def test_malformed_episode_files_are_clear_errors(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.json"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=re.escape(message)):
        load_episodes(path)


def test_missing_episode_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot read episode file"):
        load_episodes(tmp_path / "missing.json.gz")
