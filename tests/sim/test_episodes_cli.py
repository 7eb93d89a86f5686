"""``agentvln episodes generate`` as a subprocess: the file it writes, and clear errors for bad arguments."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import pytest

from agentvln.services.sim.episodes import SUCCESS_RADIUS, load_episodes
from tests.support import run_cli


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("episodes") / "nested" / "val_unseen.json.gz"  # the folder is created
    done = run_cli("episodes", "generate", "--split", "val_unseen", "--scenes", "2", "--per-scene", "2",
                   "--out", str(out), timeout=120)
    assert done.returncode == 0, done.stderr
    return out, done.stderr


def test_generate_writes_an_r2r_ce_file(written: tuple[Path, str]) -> None:
    out, stderr = written
    raw = out.read_bytes()
    assert raw[:2] == b"\x1f\x8b"  # .json.gz is gzip
    data = json.loads(gzip.decompress(raw))
    assert set(data) == {"episodes"}
    episodes = data["episodes"]
    assert len(episodes) == 4 and f"wrote {len(episodes)} episodes from 2 scenes" in stderr
    assert len({e["episode_id"] for e in episodes}) == 4
    assert {e["scene_id"] for e in episodes} == {"apt1-500000", "apt1-500001"}  # val_unseen: held-out seeds
    for e in episodes:
        assert len(e["start_position"]) == 3 and e["start_position"][1] == 0.0  # Habitat y-up: the floor
        assert len(e["start_rotation"]) == 4 and math.isclose(math.hypot(*e["start_rotation"]), 1.0, abs_tol=1e-6)
        assert len(e["goals"]) == 1 and e["goals"][0]["radius"] == SUCCESS_RADIUS == 3.0
        assert len(e["goals"][0]["position"]) == 3
        assert len(e["reference_path"]) >= 2 and all(len(p) == 3 for p in e["reference_path"])
        assert math.dist(e["reference_path"][0], e["start_position"]) < 1e-6
        assert e["info"]["geodesic_distance"] > 0
        assert e["instruction"]["instruction_text"].strip()
    assert [e.episode_id for e in load_episodes(out)] == [e["episode_id"] for e in episodes]


def test_generate_is_deterministic_and_plain_json_works(written: tuple[Path, str], tmp_path: Path) -> None:
    out, _ = written
    again = tmp_path / "again.json"
    done = run_cli("episodes", "generate", "--split", "val_unseen", "--scenes", "2", "--per-scene", "2",
                   "--out", str(again), timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(again.read_text()) == json.loads(gzip.decompress(out.read_bytes()))
    shown = run_cli("episodes", "show", str(again), "--limit", "1")
    assert shown.returncode == 0 and json.loads(shown.stdout.splitlines()[0])["scene_id"] == "apt1-500000"


@pytest.mark.parametrize(("args", "message"), [
    (["--split", "test_unseen"], "unknown split 'test_unseen'"),
    (["--scenes", "0"], "--scenes"),
    (["--per-scene", "abc"], "--per-scene"),
    (["--radius", "2"], "--radius"),
])
def test_bad_arguments_are_clear_errors(tmp_path: Path, args: list[str], message: str) -> None:
    out = tmp_path / "never.json.gz"
    done = run_cli("episodes", "generate", "--scenes", "1", "--per-scene", "1", "--out", str(out), *args)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert message in done.stderr and "Traceback" not in done.stderr
    assert not out.exists()


def test_an_unwritable_output_is_a_clear_error(tmp_path: Path) -> None:
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    for out, message in ((not_a_folder / "x.json.gz", "is not a folder"), (tmp_path, "is a directory")):
        done = run_cli("episodes", "generate", "--scenes", "1", "--per-scene", "1", "--out", str(out))
        assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr, done.stderr
